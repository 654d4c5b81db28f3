"""``python -m recorder`` / ``dbmc record``: record one run to MCAP and stream it to rerun.

    python -m recorder --connect tcp/127.0.0.1:7447 --run demo --out out/demo.mcap

1. Open a Zenoh client session on the router, subscribe to ``dbmc/<run>/**``
   (with ``--hosts``, one region's: its hosts' agents' state keys and the
   run's control messages, ``recorder.region``, once the config is in).
2. Query the run's config (``ctrl/config``), a continuation (``--part N``)
   the round the run is at (``ctrl/round``), and its truth (``truth``); open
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
import zenoh

import net
from dbmc import keys
from dbmc.errors import DbmcError
from dbmc.messages import RunDescription
from dbmc_io import graph as graph_mod
from dbmc_io import layout
from net import batch, security
from recorder import region
from recorder.foxglove_server import start_foxglove
from recorder.ingest import Recorder, round_of
from recorder.mcaplog import McapLog
from recorder.options import add_arguments, check_outputs, foxglove_address, sinks_from
from recorder.stream import LiveView, RerunStream, Sinks
from recorder.watch import RecorderWatch

#: Samples buffered between Zenoh and this loop; when full, Zenoh pushes back
#: on the publishers (reliable, blocking congestion control) instead of dropping.
#: Small, with a small socket buffer (``RCVBUF``): what waits here is lag.
QUEUE = 1 << 12
RCVBUF = 64 * 1024
#: Samples taken off the queue at a time (see ``_take``).
BATCH = 1024


def open_session(endpoint: str | Sequence[str], timeout: float, secure: Path | None = None) -> zenoh.Session:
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


def fetch_round(session: zenoh.Session, run: str, orchestrator: str | None, timeout: float) -> int:
    """The round the orchestrator has followed the run to (``ctrl/round``),
    from the orchestrator's session only: a replacement recorder's far-ahead
    window starts there, and another session's answer (which could move it)
    is skipped, not fatal."""
    return net.fetch_from(
        session,
        keys.ctrl(run, "round"),
        _round_of,
        timeout,
        f"no round from the orchestrator of run {run!r}",
        "is the run still live?",
        replier=orchestrator,
    )[0]


def _round_of(payload: bytes) -> int:
    try:
        return round_of(payload)
    except ValueError as exc:
        raise DbmcError(str(exc)) from None


def fetch_config(
    session: zenoh.Session, run: str, timeout: float, region: str = ""
) -> tuple[RunDescription, str | None]:
    """The run's description and the orchestrator's session id (who
    replied). The query is stamped: the orchestrator believes the
    ``recorder/heard`` answers of the session that asked (``ControlPlane``;
    on its ``region``'s agents, for a regional recorder)."""
    return net.fetch_from(
        session,
        keys.recorder_config_selector(run, region),
        RunDescription.decode,
        timeout,
        f"no config for run {run!r}",
        f"is the run started (dbmc launch --run-id {run}) and the run id right?",
        net.own_stamp(session, keys.recorder(run, "heard")),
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
    hosts = None if args.hosts is None else region.parse_hosts(args.hosts)
    default = f"{run}.mcap" if hosts is None else f"{run}.{region.name(hosts)}.mcap"
    out: Path = args.out or Path("out") / default
    if args.foxglove:
        foxglove_address(args.foxglove)
        if args.writer not in (None, "foxglove"):
            raise DbmcError(f"--foxglove serves what the foxglove writer logs; drop --writer {args.writer}")
    args.writer = args.writer or ("foxglove" if args.foxglove else "numpy")
    sinks = sinks_from(args, out.with_suffix(".rrd"))
    check_outputs(out, sinks, args.force)
    signals = Signals()
    session = open_session(args.connect, args.config_timeout, args.secure)
    try:
        return _record(session, run, out, sinks, args, signals, hosts)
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
    hosts: tuple[str, ...] | None,
) -> int:
    sub: Any = None
    if hosts is None:
        sub = session.declare_subscriber(keys.everything(run), zenoh.handlers.FifoChannel(QUEUE))
    name = "" if hosts is None else region.name(hosts)
    describe, orchestrator = fetch_config(session, run, args.config_timeout, name)
    mine = None
    if hosts is None:
        layout.check_state_channels(len(describe.ids), f"the recording of run {run!r}")
    else:  # a region: nothing is sent before its token is up (the agents wait for ctrl/start)
        mine = (hosts, region.agents_of(describe, hosts))
        layout.check_state_channels(len(mine[1]), f"the recording of region {name} of run {run!r}")
        sub = region.RegionSubscriber(session, run, hosts)
    # A replacement (a continuation) joins a run well under way: its far-ahead
    # window starts where the orchestrator says the run is.
    since = fetch_round(session, run, orchestrator, args.config_timeout) - 1 if args.part else None
    watch = RecorderWatch(session, args.router_window)
    orch = session.liveliness().declare_subscriber(
        keys.ctrl(run, "orchestrator"), watch.on_token, history=True
    )
    context = foxglove.Context()
    server = start_foxglove(args.foxglove, f"dbmc {run}", context, "recorder") if args.foxglove else None
    try:
        part_of: dict[str, Any] = {} if hosts is None else {"region": region.name(hosts), "hosts": hosts}
        log = McapLog(out, run, args.writer, context, args.part, **part_of)
    except DbmcError:
        if server is not None:
            server.stop()
        raise
    now_ns = time.time_ns()
    log.message(keys.ctrl(run, "config"), now_ns, describe.to_obj())
    log.message(keys.recorder(run, "topology"), now_ns, graph_mod.to_message(describe))
    stream = RerunStream(sinks, run, describe) if sinks is not None else None
    live = LiveView(describe, stream, args.period, args.max_wait)
    rec = Recorder(run, describe, log, live, orchestrator, since, mine)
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
        token = session.liveliness().declare_token(keys.recorder_alive(run, name))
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


def _loop(
    sub: Any,
    rec: Recorder,
    args: argparse.Namespace,
    signalled: list[str],
    watch: RecorderWatch,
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
            published = rec.published()
            if rec.complete() or (published is not None and rec.states >= published):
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
    if c["lost"] is not None and c["lost_at_most"] > c["lost"]:
        dup = c["rejected"]["duplicate"]
        lost += f" and up to {c['lost_at_most']} ({dup} duplicates: another publisher's states may stand in)"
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
