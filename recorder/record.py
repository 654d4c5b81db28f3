"""``python -m recorder`` / ``dbmc record``: record one run to MCAP and stream it to rerun.

    python -m recorder --connect tcp/127.0.0.1:7447 --run demo --out out/demo.mcap

1. Open a Zenoh client session on the router, subscribe to ``dbmc/<run>/**``.
2. Query the run's config (``ctrl/config``) and its truth (``truth``); open
   the MCAP writer (``--writer``) and, with ``--foxglove``, a Foxglove
   WebSocket server on the same channels; write the config, the truth and
   the graph rebuilt from the scenario.
3. Declare the liveliness token ``dbmc/<run>/recorder/alive``: the
   orchestrator starts the agents only then, so nothing is missed.
4. Write every message as it arrives; every ``--period`` wall seconds, send the
   rounds that are complete (or waited ``--max-wait``) to rerun in one batch.
   Answer ``recorder/heard`` (the orchestrator, when a host died) from the
   last ``HEARD`` rounds of every agent, once what had arrived is taken in.
5. Watch the orchestrator's token (``ctrl/orchestrator``): gone while the
   router is there, the run is over (reason ``orchestrator lost``); a router
   that went away and came back within ``--router-window`` is a gap, written
   as ``recorder/gap`` (wall times, seconds); with no window (the router is
   the orchestrator's own) a link back within ``RELINK_S`` goes on.
6. On ``ctrl/stop`` keep going until as many states were written as the agents
   published, or every node's last round is in (or ``--drain-timeout``; the
   shortfall is recorded as loss); on
   SIGINT/SIGTERM stop at once. Either way finish the MCAP (counts metadata,
   summary) and the .rrd, drop the token, exit 0.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
import zenoh

import net
from dbmc import keys, wire
from dbmc.codec import MessageError
from dbmc.errors import DbmcError
from dbmc.messages import EventMessage, Heard, RunDescription, Stop, TruthMessage, encode_heard
from dbmc_io import files
from dbmc_io import graph as graph_mod
from net import batch, security
from recorder.live import Batch
from recorder.mcaplog import McapLog
from recorder.stream import LiveView, RerunStream, Sinks, has_display
from recorder.writer import WRITERS

#: The orchestrator's token gone this long while the router is there: it is gone.
ORCHESTRATOR_GRACE_S = 1.5
#: With ``--router-window 0`` (the router is the orchestrator's own) the
#: router gone this long is the orchestrator gone: a link the router closed
#: (it cuts off a reader that stopped, e.g. a recorder stalled for a second)
#: reconnects well within it (measured: 20 ms), and the recording goes on.
RELINK_S = 1.0

#: Where ``--foxglove`` without a value serves: loopback, Foxglove's usual port.
FOXGLOVE_DEFAULT = "127.0.0.1:8765"
#: Samples buffered between Zenoh and this loop; when full, Zenoh pushes back
#: on the publishers (reliable, blocking congestion control) instead of dropping.
#: Small, with a small socket buffer (``RCVBUF``): what waits here is lag.
QUEUE = 1 << 12
RCVBUF = 64 * 1024
#: Samples taken off the queue at a time (see ``_take``).
BATCH = 1024
#: A rejected message is kept in ``recorder/rejected`` as its first HEAD bytes,
#: its length and the reason; after REJECT_CAP of them only the counts grow,
#: so a flood adds at most about REJECT_CAP * 700 bytes to the file.
HEAD = 256
REJECT_CAP = 1000
#: A state more than this many rounds ahead of the newest round seen from any
#: node cannot be a genuine one: in lockstep a node runs at most (hops × (delay
#: + 1)) rounds ahead of another, in realtime all tick on one clock.
AHEAD = 1024
#: For this long after the recorder's link to the router came back (the
#: orchestrator's token seen gone and back: the router cut off a recorder that
#: had stopped reading, or went away itself), one state may be any number of
#: rounds ahead: the states sent meanwhile are gone, and the swarm went on
#: without it. Without this, a gap of more than ``AHEAD`` rounds would refuse
#: every later state.
RESYNC_S = 2.0

#: Rounds of states kept per agent for ``recorder/heard``: when a host dies,
#: the orchestrator (following the digests) takes from here its agents' last
#: rounds and the states its digests did not cover: at most the burst under
#: way (a host sends a digest every 32 rounds, ``agent.host.DIGEST_ROUNDS``,
#: or sooner) and the one lost with its link, so 2 bursts; 4 leave room.
#: 16 bytes a round: 2 KB per agent.
HEARD = 4 * 32


def max_payload(n: int) -> int:
    """The largest non-state message of a run of ``n`` nodes can be (a truth:
    ~25 bytes of JSON per node; events and ctrl are far smaller); beyond it a
    payload is rejected unparsed."""
    return 64 * 1024 + 64 * n


def add_arguments(p: argparse.ArgumentParser) -> None:
    net.add_connect_arguments(p)
    p.add_argument("--run", default="demo", help="run id to record (default demo)")
    p.add_argument("--out", type=Path, metavar="RUN.mcap", help="MCAP file (default out/<run>.mcap)")
    p.add_argument(
        "--part",
        type=int,
        default=0,
        metavar="N",
        help="this is the N-th continuation of a run's recording (the orchestrator's --restart-recorder)",
    )
    add_writer_argument(p)
    add_foxglove_argument(p)
    add_rerun_arguments(p)
    t = p.add_argument_group("timing")
    t.add_argument(
        "--config-timeout",
        type=net.seconds,
        default=15.0,
        metavar="S",
        help="wait this long for the router and the run's config (default 15)",
    )
    t.add_argument(
        "--drain-timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="after ctrl/stop, wait this long for the last states (default 10)",
    )
    t.add_argument(
        "--idle-timeout",
        type=float,
        default=0.0,
        metavar="S",
        help="finish after this long without any message (default 0: never)",
    )
    t.add_argument(
        "--period",
        type=float,
        default=0.1,
        metavar="S",
        help="wall seconds between batches sent to rerun (default 0.1)",
    )
    t.add_argument(
        "--max-wait",
        type=float,
        default=0.3,
        metavar="S",
        help="send an incomplete round to rerun after this long (default 0.3)",
    )


def add_writer_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--writer",
        choices=WRITERS,
        default="foxglove",
        help="MCAP writer: foxglove-sdk's native one (default) or the pure-Python mcap package's",
    )


def add_foxglove_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--foxglove",
        nargs="?",
        const=FOXGLOVE_DEFAULT,
        metavar="HOST:PORT",
        help=f"serve the run live to Foxglove over WebSocket (default {FOXGLOVE_DEFAULT} when given "
        "without HOST:PORT)",
    )


def foxglove_address(value: str) -> tuple[str, int]:
    """``HOST:PORT`` of ``--foxglove``, checked."""
    host, sep, port = value.rpartition(":")
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise DbmcError(f"--foxglove {value!r}: give HOST:PORT, e.g. {FOXGLOVE_DEFAULT}")
    return host, int(port)


def start_foxglove(value: str, name: str, context: foxglove.Context, who: str) -> foxglove.WebSocketServer:
    """foxglove-sdk's WebSocket server on ``value`` (HOST:PORT) for ``context``'s channels."""
    host, port = foxglove_address(value)
    try:
        server = foxglove.start_server(name=name, host=host, port=port, context=context)
    except Exception as exc:  # the SDK raises its own error types for a busy or bad address
        raise DbmcError(f"--foxglove {value}: cannot serve there ({exc}); choose a free HOST:PORT") from None
    print(
        f"{who}: Foxglove live at ws://{host}:{server.port} (Foxglove: Open connection, "
        "Foxglove WebSocket)",
        file=sys.stderr,
        flush=True,
    )
    return server


def add_rerun_arguments(p: argparse.ArgumentParser) -> None:
    r = p.add_argument_group("rerun (default: --spawn with a display, else an .rrd beside the .mcap)")
    r.add_argument("--rrd", type=Path, metavar="PATH", help="write the rerun stream to this .rrd file")
    r.add_argument("--spawn", action="store_true", help="open the native rerun viewer")
    r.add_argument(
        "--connect-viewer",
        metavar="URL",
        help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    r.add_argument(
        "--serve-web", action="store_true", help="serve the web viewer on 127.0.0.1 (--web-port, --grpc-port)"
    )
    r.add_argument("--web-port", type=int, default=9090, help="web viewer HTTP port (default 9090)")
    r.add_argument("--grpc-port", type=int, default=9876, help="rerun gRPC port (default 9876)")
    r.add_argument("--no-rerun", action="store_true", help="no rerun stream at all, only the MCAP")
    p.add_argument("--force", action="store_true", help="replace output files that already exist")


def sinks_from(args: argparse.Namespace, default_rrd: Path | None) -> Sinks | None:
    """The rerun sinks the options ask for; the display-dependent default otherwise."""
    if args.no_rerun:
        return None
    s = Sinks(args.rrd, args.spawn, args.connect_viewer, args.serve_web, args.web_port, args.grpc_port)
    if s.spawn and not has_display():
        raise DbmcError(
            "--spawn needs a display (DISPLAY / WAYLAND_DISPLAY is not set); "
            "use --rrd PATH, --serve-web, or --connect-viewer URL instead"
        )
    if not s.any:
        if has_display():
            s.spawn = True
        else:
            s.rrd = default_rrd
    return s if s.any else None


def check_outputs(mcap: Path | None, sinks: Sinks | None, force: bool) -> None:
    """Refuse, before connecting, outputs that cannot be written or would
    replace a file without ``--force``."""
    if mcap is not None:
        files.check_output(mcap, "--out", force)
    if sinks is not None and sinks.rrd is not None:
        files.check_output(sinks.rrd, "--rrd", force)


def open_session(
    endpoint: str | Sequence[str], timeout: float, secure: Path | None = None
) -> zenoh.Session:
    """A client session on the run's router (the agents' helper, retrying),
    with the recorder's certificate if ``secure``."""
    return net.open_client(endpoint, timeout, rcvbuf=RCVBUF, secure=security.of(secure, "recorder"))


def query_json(session: zenoh.Session, key: str, timeout: float) -> list[Any]:
    out = []
    for reply in session.get(key, timeout=timeout):
        if reply.ok is not None:
            try:
                out.append(json.loads(reply.ok.payload.to_bytes()))
            except ValueError:
                continue
    return out


def fetch_config(session: zenoh.Session, run: str, timeout: float) -> tuple[RunDescription, str | None]:
    """The run's description and the orchestrator's session id (who replied)."""
    return net.fetch_from(
        session,
        keys.ctrl(run, "config"),
        RunDescription.decode,
        timeout,
        f"no config for run {run!r}",
        f"is the run started (dbmc launch --run-id {run}) and the run id right?",
    )


class PerRound:
    """Per round, over every state written whatever its timing: how many, the
    max and min of e = x − x* (NaN once a state had no truth yet) and max |x|.
    Written once at the finish (``recorder/rounds``): what ``dbmc info``
    needs of the states, exact, without decoding them."""

    def __init__(self) -> None:
        self.count = np.zeros(0, np.int64)
        self.max_e = np.zeros(0)
        self.min_e = np.zeros(0)
        self.x_abs_max = np.zeros(0)

    def add(self, rounds: np.ndarray, e: np.ndarray, x: np.ndarray) -> None:
        top = int(rounds.max()) + 1
        if top > len(self.count):
            grow = max(top, 2 * len(self.count)) - len(self.count)
            self.count = np.r_[self.count, np.zeros(grow, np.int64)]
            self.max_e = np.r_[self.max_e, np.full(grow, -np.inf)]
            self.min_e = np.r_[self.min_e, np.full(grow, np.inf)]
            self.x_abs_max = np.r_[self.x_abs_max, np.zeros(grow)]
        np.add.at(self.count, rounds, 1)
        with np.errstate(invalid="ignore"):  # NaN propagates: that round's e is not known
            np.maximum.at(self.max_e, rounds, e)
            np.minimum.at(self.min_e, rounds, e)
        np.maximum.at(self.x_abs_max, rounds, np.abs(x))

    def message(self) -> dict[str, Any]:
        """Rounds 0 .. the last one with a state; a round without any has count 0
        (and null extremes, as a round whose e is not known)."""
        k = int(np.flatnonzero(self.count)[-1]) + 1 if self.count.any() else 0

        def floats(a: np.ndarray) -> list[float | None]:
            return [v if np.isfinite(v) else None for v in a[:k].tolist()]

        return {
            "count": self.count[:k].tolist(),
            "max_e": floats(self.max_e),
            "min_e": floats(self.min_e),
            "x_abs_max": floats(self.x_abs_max),
        }


class Recorder:
    """One recording: the MCAP log and the live view; ``on_sample`` is the hot path."""

    def __init__(
        self,
        run: str,
        describe: RunDescription,
        log: McapLog,
        live: LiveView,
        orchestrator: str | None = None,
    ) -> None:
        self.run, self.describe, self.log, self.live = run, describe, log, live
        # The orchestrator's session id: ctrl/* stamped by any other is refused
        # (``net.sent_by``); None (a recording fed by hand) accepts any.
        self.orchestrator = orchestrator
        self.ids: list[str] = list(describe.ids)
        self.n = len(self.ids)
        self.rounds = live.rounds
        self.rounds_planned = describe.rounds
        self.state_prefix = keys.state_prefix(run)
        self.key_index = {keys.state(run, node): i for i, node in enumerate(self.ids)}
        self.event_prefix = keys.event_prefix(run)
        self.truth_key = keys.truth(run)
        self.stop_key = keys.ctrl(run, "stop")
        # Control messages and events: only the orchestrator's are recorded.
        self.ctrl_prefix = (keys.ctrl(run, ""), keys.event_prefix(run))
        self.errors_key = keys.recorder(run, "errors")
        self.rejected_key = keys.recorder(run, "rejected")
        self.max_payload = max_payload(self.n)
        self.last = np.full(self.n, -1, dtype=np.int64)  # newest round accepted per node
        self.newest = -1  # newest round accepted from any node
        self.relinked_at: float | None = None  # when the link came back (``RESYNC_S``), set by the watch
        self.states = 0
        self.malformed = 0  # rejected messages, of every reason
        self.rejected: dict[str, int] = {}
        # Log times of the first and last state written: the wall span dbmc info shows.
        self.first_state_ns: int | None = None
        self.last_state_ns: int | None = None
        self.per_round = PerRound()
        self.rounds_key = f"{keys.run_root(run)}/recorder/rounds"
        # Process CPU time (all threads) as the first burst of samples came in and
        # after the latest one: what recording cost, apart from waiting for messages.
        self.cpu_first: float | None = None
        self.cpu_last = 0.0
        self.stop: Stop | None = None
        self.last_message = time.monotonic()
        self.taken = np.zeros(self.n, dtype=np.int64)  # states accepted per node
        self.ring_r = np.full((self.n, HEARD), -1, dtype=np.int64)  # per node, round of slot k % HEARD
        self.ring_x = np.zeros((self.n, HEARD))

    def _hear(self, nodes: np.ndarray | int, r: np.ndarray | int, x: np.ndarray | float) -> None:
        """States accepted (one, or a burst's): counted and kept in the ring ``heard`` answers from."""
        np.add.at(self.taken, nodes, 1)
        self.ring_r[nodes, r % HEARD] = r
        self.ring_x[nodes, r % HEARD] = x

    def heard(self, agents: list[int], first: int) -> bytes:
        """The answer to ``recorder/heard``: per agent (node index) its last
        round, how many states were taken, and those of rounds >= ``first``
        still in the ring."""
        out = []
        for i in agents:
            r = self.ring_r[i]
            keep = np.flatnonzero(r >= first)
            keep = keep[np.argsort(r[keep])]
            out.append(Heard(i, int(self.last[i]), int(self.taken[i]), tuple(r[keep].tolist()),
                             tuple(self.ring_x[i, keep].tolist())))
        return encode_heard(out)

    def on_sample(self, key: str, payload: bytes, recv_ns: int, now: float) -> None:
        self.last_message = now
        if key.startswith(self.state_prefix):
            self.on_state(key, payload, recv_ns, now)
            return
        if len(payload) > self.max_payload:
            why = f"larger than any message of the run ({self.max_payload} bytes)"
            self.bad(key, payload, recv_ns, "too_large", why)
            return
        try:
            obj = json.loads(payload)
        except ValueError:
            self.bad(key, payload, recv_ns, "malformed", "not JSON")
            return
        t: float | None = None
        try:
            if key == self.truth_key:
                truth = TruthMessage.decode(payload)
                if not self.live.truths.add(truth.to_obj()):
                    return
            elif key == self.stop_key:
                self.stop = Stop.decode(payload)
            elif key.startswith(self.event_prefix):
                t = EventMessage.decode(payload).t
        except (MessageError, ValueError) as exc:
            self.bad(key, payload, recv_ns, "malformed", f"bad message: {exc}")
            return
        self.log.message(key, recv_ns, obj)
        if key.startswith(self.event_prefix) or key == self.stop_key:
            self.live.event(t, f"{keys.rel_of(self.run, key)}: {json.dumps(obj)}")

    def on_samples(
        self,
        keys_: list[str],
        payloads: list[bytes],
        recv_ns: int,
        now: float,
        arrived: float | None = None,
    ) -> None:
        """Samples as received, in order; a stretch of well-formed states goes
        in one pass (``dbmc.wire.decode_many``), anything else one by one.
        ``now``: when they were taken in; ``arrived``: when they reached the
        router (``arrival``), for the rerun lag (default ``now``)."""
        self.last_message = time.monotonic()
        if self.cpu_first is None:
            self.cpu_first = time.process_time()
        idx = [self.key_index.get(k, -1) for k in keys_]
        j, n = 0, len(keys_)
        while j < n:
            if idx[j] < 0:
                self.on_sample(keys_[j], payloads[j], recv_ns, now)
                j += 1
                continue
            end = j + 1
            while end < n and idx[end] >= 0:
                end += 1
            self._state_run(keys_[j:end], idx[j:end], payloads[j:end], recv_ns, now, arrived)
            j = end
        self.cpu_last = time.process_time()

    def _state_run(
        self,
        keys_: list[str],
        idx: list[int],
        payloads: list[bytes],
        recv_ns: int,
        now: float,
        arrived: float | None,
    ) -> None:
        rec = batch.decode(payloads)
        nodes = np.array(idx, dtype=np.int64)
        r = None if rec is None else rec["round"].astype(np.int64)
        if (
            rec is None
            or r is None
            or not np.array_equal(rec["node"], nodes)
            or r.max() > min(self.rounds_planned, self.newest + AHEAD)
            or batch.in_sequence(nodes, r, self.last, step=False) is None
        ):
            for key, payload in zip(keys_, payloads, strict=True):
                self.on_state(key, payload, recv_ns, now, arrived)
            return
        np.maximum.at(self.last, nodes, r)
        self.newest = max(self.newest, int(r.max()))
        x = rec["x"]
        self._hear(nodes, r, x)
        e = self.live.truths.errors(r, nodes, x)
        self.log.states(keys_, self.ids, nodes, recv_ns, r, rec["t"], x, rec["epoch"], e)
        self._state_time(recv_ns)
        self.per_round.add(r, e, x)
        self.rounds.add_many(nodes, r, x, now, arrived)
        self.states += len(idx)

    def on_state(
        self, key: str, payload: bytes, recv_ns: int, now: float, arrived: float | None = None
    ) -> None:
        try:
            s = wire.decode(payload)
        except wire.WireError as exc:
            self.bad(key, payload, recv_ns, exc.reason, str(exc))
            return
        i = s.node
        refused = self.refuse(key, i, s.round, now)
        if refused is not None:
            self.bad(key, payload, recv_ns, *refused)
            return
        if s.round > self.newest + AHEAD:
            self.relinked_at = None  # the newest round is known again
        self.last[i] = s.round
        self.newest = max(self.newest, s.round)
        self._hear(i, s.round, s.x)
        ts = self.live.truths.at(s.round)
        e = None if ts is None else s.x - ts.values[i]
        self.log.state(key, self.ids[i], i, recv_ns, s.round, s.t, s.x, s.epoch, e)
        self._state_time(recv_ns)
        self.per_round.add(np.array([s.round]), np.array([np.nan if e is None else e]), np.array([s.x]))
        self.rounds.add(i, s.round, s.x, now, arrived)
        self.states += 1

    def refuse(self, key: str, i: int, k: int, now: float) -> tuple[str, str] | None:
        """Why a well-formed state of node index ``i``, round ``k``, on ``key``
        cannot belong to the run (reason, explanation), or None; ``now``:
        when it was taken in (``RESYNC_S``)."""
        if self.key_index.get(key) != i:
            return "index_mismatch", f"payload's node index {i} is not node {keys.node_of_state_key(key)!r}"
        if k > self.rounds_planned:
            return "beyond_run", f"round {k} > the run's last round {self.rounds_planned}"
        resyncing = self.relinked_at is not None and now - self.relinked_at < RESYNC_S
        if k > self.newest + AHEAD and not resyncing:
            return "far_ahead", f"round {k} > {AHEAD} rounds beyond the newest seen ({self.newest})"
        if k <= self.last[i]:
            return "duplicate", f"round {k} after round {self.last[i]} of this node (a second publisher?)"
        return None

    def _state_time(self, recv_ns: int) -> None:
        first, last = self.first_state_ns, self.last_state_ns
        self.first_state_ns = recv_ns if first is None else min(first, recv_ns)
        self.last_state_ns = recv_ns if last is None else max(last, recv_ns)

    def bad(self, key: str, payload: bytes, recv_ns: int, reason: str, why: str) -> None:
        """Count a rejected message; keep its head in ``recorder/rejected`` (the first REJECT_CAP)."""
        self.malformed += 1
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        if self.malformed <= REJECT_CAP:
            self.log.message(
                self.rejected_key,
                recv_ns,
                {
                    "key": key,
                    "reason": reason,
                    "error": why,
                    "length": len(payload),
                    "head_hex": payload[:HEAD].hex(),
                },
            )

    def tick(self, now: float, everything: bool = False) -> None:
        """Periodic work: a batch of rounds to rerun and to ``recorder/errors``, MCAP flushes."""
        b = self.live.tick(now, everything)
        if b is not None:
            log_errors(self.log, self.errors_key, b)
        self.log.maybe_flush(now)

    def counts(self, reason: str) -> dict[str, Any]:
        published = None if self.stop is None else self.stop.published
        if published is not None and published < self.states:
            # Every state written here is a genuine, unique state of the run's
            # nodes, so at least that many were published: the orchestrator's
            # count is a lower bound when a host died unseen (its states after
            # its last digest), and is raised to what is known.
            published = self.states
        return {
            "finished": True,
            "reason": reason,
            "published": published,
            "states": self.states,
            "malformed": self.malformed,
            "rejected": dict(sorted(self.rejected.items())),
            "lost": None if not isinstance(published, int) else max(0, published - self.states),
            "late_for_stream": self.rounds.late,
            "state_log_ns": None
            if self.first_state_ns is None
            else [self.first_state_ns, self.last_state_ns],
            "cpu_s": None if self.cpu_first is None else round(self.cpu_last - self.cpu_first, 3),
            **self.live.lag_stats(),
        }


def log_errors(log: McapLog, key: str, b: Batch) -> None:
    """A batch of rounds as ``recorder/errors`` messages, one a round."""
    recv_ns = time.time_ns()
    with np.errstate(invalid="ignore"):
        max_e, min_e = np.nanmax(b.e, axis=1), np.nanmin(b.e, axis=1)
    for j in range(len(b.rounds)):
        log.message(
            key,
            recv_ns,
            {
                "round": int(b.rounds[j]),
                "t": float(b.t[j]),
                "v_plus": float(b.v_plus[j]),
                "v_minus": float(b.v_minus[j]),
                "max_abs": float(b.max_abs[j]),
                "max_e": float(max_e[j]),
                "min_e": float(min_e[j]),
                "nodes": int(b.nodes[j]),
            },
        )


class Signals:
    """SIGINT and SIGTERM, once installed, only ask the loop to finish."""

    def __init__(self) -> None:
        self.caught: list[str] = []
        self._old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def _on(self, signum: int, _frame: object) -> None:
        self.caught.append(signal.Signals(signum).name)

    def install(self) -> None:
        for s in self._old:
            signal.signal(s, self._on)

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def record(args: argparse.Namespace) -> int:
    run: str = args.run
    out: Path = args.out or Path("out") / f"{run}.mcap"
    if args.foxglove:
        foxglove_address(args.foxglove)
        if args.writer != "foxglove":
            raise DbmcError("--foxglove serves what the foxglove writer logs; drop --writer mcap")
    sinks = sinks_from(args, out.with_suffix(".rrd"))
    check_outputs(out, sinks, args.force)
    signals = Signals()
    session = open_session(args.connect, args.config_timeout, args.secure)
    try:
        return _record(session, run, out, sinks, args, signals)
    finally:
        session.close()
        signals.restore()


def _record(
    session: zenoh.Session,
    run: str,
    out: Path,
    sinks: Sinks | None,
    args: argparse.Namespace,
    signals: Signals,
) -> int:
    sub = session.declare_subscriber(keys.everything(run), zenoh.handlers.FifoChannel(QUEUE))
    describe, orchestrator = fetch_config(session, run, args.config_timeout)
    watch = OrchestratorWatch(session, args.router_window)
    orch = session.liveliness().declare_subscriber(
        keys.ctrl(run, "orchestrator"), watch.on_token, history=True
    )
    context = foxglove.Context()
    server = start_foxglove(args.foxglove, f"dbmc {run}", context, "recorder") if args.foxglove else None
    try:
        log = McapLog(out, run, args.writer, context, args.part)
    except DbmcError:
        if server is not None:
            server.stop()
        raise
    now_ns = time.time_ns()
    log.message(keys.ctrl(run, "config"), now_ns, describe.to_obj())
    log.message(keys.recorder(run, "topology"), now_ns, graph_mod.to_message(describe))
    stream = RerunStream(sinks, run, describe) if sinks is not None else None
    rec = Recorder(run, describe, log, LiveView(describe, stream, args.period, args.max_wait), orchestrator)
    watch.recorder = rec
    ok = False
    token = None
    try:
        for obj in query_json(session, keys.truth(run), 2.0):
            rec.on_sample(keys.truth(run), json.dumps(obj).encode(), time.time_ns(), time.monotonic())
        log.flush()
        # From here on a signal finishes the file properly.
        signals.install()
        heard = session.declare_queryable(keys.recorder(run, "heard"), zenoh.handlers.FifoChannel(64))
        token = session.liveliness().declare_token(keys.recorder_alive(run))
        if stream is not None:
            for url, hint in zip(stream.urls, stream.hints, strict=True):
                print(f"recorder: web viewer at {url}\nrecorder: {hint}", file=sys.stderr, flush=True)
        reason = _loop(sub, rec, args, signals.caught, watch, heard)
        rec.tick(time.monotonic(), everything=True)
        rec.live.settle_events()
        counts = rec.counts(reason)
        log.message(rec.rounds_key, time.time_ns(), rec.per_round.message())
        log.finish(counts)
        ok = True
    finally:
        if not ok:
            log.close()
        if stream is not None:
            stream.close(ok)
            stream.stop_viewer()
        if token is not None:
            token.undeclare()
            heard.undeclare()
        orch.undeclare()
        if server is not None:
            server.stop()
        sub.undeclare()
    _report(out, sinks, counts)
    return 0


class OrchestratorWatch:
    """The orchestrator's liveliness token as the recorder sees it. The
    callback only notes the change; ``check`` (on the loop's thread) says
    when the run is over and writes the gaps of a router outage."""

    def __init__(self, session: zenoh.Session, window: float) -> None:
        self.session, self.window = session, window
        self.changes: list[tuple[bool, float, int]] = []  # (up, monotonic, wall ns)
        self.recorder: Recorder | None = None  # told when the link came back (``RESYNC_S``)
        self.seen_down = False
        self.gone: float | None = None
        self.gone_ns = 0
        self.router_back: float | None = None
        self.outage = False

    def on_token(self, sample: zenoh.Sample) -> None:
        """Noted for ``check``; the token back after it went (the link came
        back) re-bases the recorder's far-ahead rule at once, on this thread,
        before the states sent since are taken in."""
        up, now = sample.kind == zenoh.SampleKind.PUT, time.monotonic()
        if up and self.seen_down and self.recorder is not None:
            self.recorder.relinked_at = now
        self.seen_down = not up
        self.changes.append((up, now, time.time_ns()))

    def check(self, rec: Recorder, now: float) -> str | None:
        """Why the recording ends (None: it goes on)."""
        while self.changes:
            up, at, at_ns = self.changes.pop(0)
            if not up and self.gone is None:
                self.gone, self.gone_ns, self.router_back, self.outage = at, at_ns, None, False
            elif up and self.gone is not None:
                if self.outage:
                    secs = round((at_ns - self.gone_ns) / 1e9, 3)
                    gap = {"from_ns": self.gone_ns, "to_ns": at_ns, "s": secs}
                    rec.log.message(keys.recorder(rec.run, "gap"), at_ns, gap)
                    rec.live.event(None, f"router gap of {gap['s']} s")
                self.gone = None
        if self.gone is None:
            return None
        if net.router_connected(self.session):
            if self.router_back is None:
                self.router_back = now
            return "orchestrator lost" if now - self.router_back > ORCHESTRATOR_GRACE_S else None
        self.outage, self.router_back = True, None
        if now - self.gone < (self.window or RELINK_S):
            return None
        if self.window == 0:
            return "orchestrator lost"
        return f"router lost for {self.window:g} s (--router-window)"


def _loop(
    sub: Any,
    rec: Recorder,
    args: argparse.Namespace,
    signalled: list[str],
    watch: OrchestratorWatch,
    heard: Any,
) -> str:
    """Receive until stopped; returns why."""
    stop_deadline: float | None = None
    while True:
        if not _take(sub, rec):
            time.sleep(0.002)
        _answer_heard(heard, sub, rec)
        now = time.monotonic()
        rec.tick(now)
        gone = None if rec.stop is not None else watch.check(rec, now)
        if gone is not None:
            deadline = now + 2.0
            while _take(sub, rec) and time.monotonic() < deadline:
                continue
            return gone
        if signalled:
            deadline = now + 2.0
            while _take(sub, rec) and time.monotonic() < deadline:
                continue  # what Zenoh already delivered still goes in the file
            return signalled[0]
        if rec.stop is not None:
            if stop_deadline is None:
                stop_deadline = now + args.drain_timeout
            # Every node's last round in: nothing more can come (each
            # publisher's states arrive in order), whatever was lost before.
            complete = rec.last.min() >= rec.describe.rounds
            if complete or rec.states >= rec.stop.published:
                return rec.stop.reason
            if now >= stop_deadline:
                return f"{rec.stop.reason} (drain timeout)"
        if args.idle_timeout > 0 and now - rec.last_message >= args.idle_timeout:
            return "idle"


def _answer_heard(heard: Any, sub: Any, rec: Recorder) -> None:
    """Queries on ``recorder/heard``, answered once what had already arrived
    is taken in (for at most a second: the answer says how far it got)."""
    query = heard.try_recv()
    while query is not None:
        deadline = time.monotonic() + 1.0
        while _take(sub, rec) and time.monotonic() < deadline:
            continue
        try:
            agents = [int(a) for a in (query.parameters.get("agents") or "").split(",") if a]
            first = int(query.parameters.get("from") or "0")
            if not agents or not all(0 <= i < rec.n for i in agents):
                raise ValueError
        except ValueError:
            query.reply_err(f"give agents=I,J,.. (node indices below {rec.n}) and from=K (a round)")
        else:
            query.reply(query.key_expr, rec.heard(agents, first))
        query.drop()  # the final reply: the asker need not wait for its timeout
        query = heard.try_recv()


def _take(sub: Any, rec: Recorder) -> int:
    """Handle up to ``BATCH`` queued samples; how many there were.

    Taking them off the queue in a burst, then handling them, wakes a
    publisher blocked on the full queue once a burst instead of once a
    message; the samples of a burst share one receive time (log time) and one
    arrival time (the first's, for the rerun lag)."""
    samples = batch.drain(sub, BATCH)
    if samples:
        recv_ns, now = time.time_ns(), time.monotonic()
        keys_ = [str(sample.key_expr) for sample in samples]
        payloads = [sample.payload.to_bytes() for sample in samples]
        if rec.orchestrator is not None and any(k.startswith(rec.ctrl_prefix) for k in keys_):
            foreign = {
                j
                for j, k in enumerate(keys_)
                if k.startswith(rec.ctrl_prefix) and not net.sent_by(samples[j], rec.orchestrator)
            }
            for j in sorted(foreign):
                rec.bad(keys_[j], payloads[j], recv_ns, "foreign_ctrl", "not sent by the run's orchestrator")
            keys_ = [k for j, k in enumerate(keys_) if j not in foreign]
            payloads = [d for j, d in enumerate(payloads) if j not in foreign]
        rec.on_samples(keys_, payloads, recv_ns, now, arrival(samples[0]))
    return len(samples)


def arrival(sample: zenoh.Sample) -> float:
    """When ``sample`` reached the router, on this process's monotonic clock: a
    Zenoh router stamps every sample it forwards (its wall clock; the same
    clock when router and recorder share a machine). What waited in queues
    since then counts in the rerun lag. Without a stamp: now."""
    now = time.monotonic()
    ts = sample.timestamp
    if ts is None:
        return now
    return now - max(0.0, time.time() - ts.get_time().timestamp())


def _report(out: Path, sinks: Sinks | None, c: dict[str, Any]) -> None:
    lost = "unknown (no ctrl/stop)" if c["lost"] is None else str(c["lost"])
    lag = "-" if c["rerun_lag_max_s"] is None else f"{c['rerun_lag_max_s']:.3f} s"
    why = ", ".join(f"{k} {v}" for k, v in c["rejected"].items())
    print(
        f"recorder: {c['states']} states (published {c['published']}, lost {lost}, rejected "
        f"{c['malformed']}{f': {why}' if why else ''}) -> {out}; stopped: {c['reason']}; "
        f"rerun lag max {lag}",
        file=sys.stderr,
    )
    if sinks is not None and sinks.rrd is not None:
        print(f"recorder: rerun stream -> {sinks.rrd}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m recorder", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return record(args)
    except DbmcError as exc:
        print(f"recorder: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("recorder: interrupted before the recording started", file=sys.stderr)
        return 130
