"""The recorder's ingest: each message of a run as it arrives, checked,
written to the MCAP log and handed to the live view (``Recorder``; its
``on_samples`` is the hot path), and the rounds the live view completes
written as ``recorder/errors`` (``log_errors``)."""

from __future__ import annotations

import itertools
import json
import time
from typing import Any

import numpy as np

from dbmc import keys, wire
from dbmc.codec import MessageError
from dbmc.messages import EventMessage, RunDescription, Stop, TruthMessage
from net import batch
from recorder.live import Batch
from recorder.mcaplog import McapLog
from recorder.stream import LiveView
from recorder.summaries import HeardRing, PerRound

#: A rejected message is kept in ``recorder/rejected`` as its first HEAD bytes,
#: its length and the reason; after REJECT_CAP of them only the counts grow,
#: so a flood adds at most about REJECT_CAP * 700 bytes to the file.
HEAD = 256
REJECT_CAP = 1000
#: A state more than this many rounds ahead of the round the run is at cannot
#: be a genuine one: in lockstep a node runs at most (hops × (delay + 1))
#: rounds ahead of another, in realtime all tick on one clock. The run's
#: round is the orchestrator's (``ctrl/round``: what the hosts' digests
#: reached, published every tenth of a second, stamped; a replacement
#: recorder asks for it before it takes a state), never the newest state
#: seen: a flood of states 50 rounds ahead would walk a window anchored
#: there forward without end (5,313 forgeries recorded, the real states
#: refused as duplicates). Until the orchestrator has said (a recording fed
#: by hand, the first tenth of a second), the newest round seen stands in.
#: Between its messages the run goes on: the window moves on from the last
#: one at twice the fastest pace the orchestrator's rounds have gone
#: (``PACE_MIN_S``), so an orchestrator starved of CPU for a second, while
#: a small lockstep run does thousands of rounds, refuses no genuine state.
#: And a word of the orchestrator is old when it comes (``LAG_S``).
AHEAD = 1024
#: How old the orchestrator's round may be when it reaches the recorder: it is
#: what the hosts' digests reached when the orchestrator took them in, and on a
#: busy machine those queue behind its CPU while the hosts run on (a lockstep
#: run of 30 agents, a host killed and rejoined: 3,900 genuine states refused
#: at a window without it). The window reaches this many seconds of the run's
#: pace further, at most ``LAG_MAX`` rounds; a flood still cannot walk it.
LAG_S = 2.0
LAG_MAX = 4 * AHEAD
#: Two ``ctrl/round`` messages closer than this (a burst after a stall) say
#: nothing of the run's pace.
PACE_MIN_S = 0.05
#: For this long after the recorder's link to the router came back (the
#: orchestrator's token seen gone and back: the router cut off a recorder that
#: had stopped reading, or went away itself), one state may be any number of
#: rounds ahead: the states sent meanwhile are gone, and the swarm went on
#: without it. Without this, a gap of more than ``AHEAD`` rounds would refuse
#: every later state.
RESYNC_S = 2.0


def max_payload(n: int) -> int:
    """The largest non-state message of a run of ``n`` nodes can be (a truth:
    ~25 bytes of JSON per node; events and ctrl are far smaller); beyond it a
    payload is rejected unparsed."""
    return 64 * 1024 + 64 * n


class Recorder:
    """One recording: the MCAP log and the live view; ``on_sample`` is the hot path."""

    def __init__(
        self,
        run: str,
        describe: RunDescription,
        log: McapLog,
        live: LiveView,
        orchestrator: str | None = None,
        since: int | None = None,
        region: tuple[tuple[str, ...], list[int]] | None = None,
    ) -> None:
        """``since``: the newest round of the run as the orchestrator says (a
        replacement recorder's, ``ctrl/round``): the far-ahead window starts
        there, not at round -1. ``region``: a regional recorder's hosts and
        their agents' node indices (``recorder.region``): its counts are theirs."""
        self.run, self.describe, self.log, self.live = run, describe, log, live
        # The orchestrator's session id: ctrl/* stamped by any other is refused
        # (``net.sent_by``); None (a recording fed by hand) accepts any.
        self.orchestrator = orchestrator
        self.ids: list[str] = list(describe.ids)
        self.n = len(self.ids)
        self.rounds = live.rounds
        self.rounds_planned = describe.rounds
        self.state_prefix = keys.state_prefix(run)
        self.key_index = {k: i for i, k in enumerate(keys.state_keys(run, describe.host_of(), self.ids))}
        self.event_prefix = keys.event_prefix(run)
        self.truth_key = keys.truth(run)
        self.stop_key = keys.ctrl(run, "stop")
        self.round_key = keys.ctrl(run, "round")
        # Control messages and events: only the orchestrator's are recorded.
        self.ctrl_prefix = (keys.ctrl(run, ""), keys.event_prefix(run))
        self.errors_key = keys.recorder(run, "errors")
        self.rejected_key = keys.recorder(run, "rejected")
        self.max_payload = max_payload(self.n)
        self.last = np.full(self.n, -1, dtype=np.int64)  # newest round accepted per node
        self.hosts: tuple[str, ...] | None = None if region is None else region[0]
        # The nodes whose states this recorder takes: every node, or its region's.
        self.mine = np.arange(self.n) if region is None else np.asarray(region[1], dtype=np.int64)
        self.newest = -1 if since is None else since  # newest round accepted from any node
        self.anchor = since  # the run's newest round as the orchestrator says (``AHEAD``), once it did
        self.anchor_at: float | None = None  # when the anchor last moved (``on_sample``'s clock)
        self.pace = 0.0  # the fastest the orchestrator's round went, rounds per second
        self.relinked_at: float | None = None  # when the link came back (``RESYNC_S``), set by the watch
        self.bridged = -1  # the round of the last state that bridged such a gap: the window goes on from it
        self.states = 0
        self.resent = 0  # copies of states already recorded, the same value (a host's republish)
        self.malformed = 0  # rejected messages, of every reason
        self.rejected: dict[str, int] = {}
        # Per reason, the lowest and highest round of the states refused for it:
        # where the orchestrator's message points (foreign states at rounds ...).
        self.rejected_rounds: dict[str, list[int]] = {}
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
        self.heard_ring = HeardRing(self.n)

    def heard(self, agents: list[int], first: int) -> bytes:
        """The answer to ``recorder/heard`` (``HeardRing.answer``)."""
        return self.heard_ring.answer(agents, first, self.last)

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
        if key == self.round_key:  # the run's round (``AHEAD``), not part of the recording
            try:
                k = round_of(payload)
            except ValueError as exc:
                self.bad(key, payload, recv_ns, "malformed", f"bad message: {exc}")
                return
            self.move_anchor(k - 1, now)
            return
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
        idx = list(map(self.key_index.get, keys_, itertools.repeat(-1)))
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
            or r.max() > self.horizon(now)
            or batch.in_sequence(nodes, r, self.last, step=False) is None
        ):
            for key, payload in zip(keys_, payloads, strict=True):
                self.on_state(key, payload, recv_ns, now, arrived)
            return
        np.maximum.at(self.last, nodes, r)
        self.newest = max(self.newest, int(r.max()))
        x = rec["x"]
        self.heard_ring.hear(nodes, r, x)
        e = self.live.truths.errors(r, nodes, x)
        aux = rec["aux"] if "aux" in wire.DTYPE.names else np.zeros(len(idx))
        self.log.states(keys_, nodes, recv_ns, r, rec["t"], x, rec["epoch"], e, aux)
        self._state_time(recv_ns)
        self.per_round.add(r, e, x, self.heard_ring.before(nodes, r))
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
        # The key's own index first: a payload's node index may be out of range (``refuse`` names it).
        again = self.key_index.get(key) == i and s.round <= self.last[i]
        if again and self.heard_ring.holds(i, s.round, s.x):
            # A host republishes its last rounds after a router outage (receivers
            # drop what they have): the same state again, not another publisher's.
            self.resent += 1
            return
        refused = self.refuse(key, i, s.round, now)
        if refused is not None:
            lo_hi = self.rejected_rounds.setdefault(refused[0], [s.round, s.round])
            lo_hi[0], lo_hi[1] = min(lo_hi[0], s.round), max(lo_hi[1], s.round)
            self.bad(key, payload, recv_ns, *refused)
            return
        if s.round > self.horizon(now):
            self.relinked_at = None  # the newest round is known again
            self.bridged = s.round
        self.last[i] = s.round
        self.newest = max(self.newest, s.round)
        self.heard_ring.hear(i, s.round, s.x)
        ts = self.live.truths.at(s.round)
        e = None if ts is None else s.x - ts.values[i]
        self.log.state(key, i, recv_ns, s.round, s.t, s.x, s.epoch, e, getattr(s, "aux", 0.0))
        self._state_time(recv_ns)
        one, k = np.array([i]), np.array([s.round])
        before = self.heard_ring.before(one, k)
        self.per_round.add(k, np.array([np.nan if e is None else e]), np.array([s.x]), before)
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
        horizon = self.horizon(now)
        if k > horizon and not resyncing:
            at = "the newest seen" if self.anchor is None else "the run's, as the orchestrator says"
            return "far_ahead", f"round {k} > round {horizon}, {AHEAD} rounds beyond {at} and its pace since"
        if k <= self.last[i]:
            return "duplicate", f"round {k} after round {self.last[i]} of this node (a second publisher?)"
        return None

    def move_anchor(self, k: int, now: float) -> None:
        """The orchestrator says the run is at round ``k`` (at ``now``)."""
        if self.anchor is not None and self.anchor_at is not None and k > self.anchor:
            dt = now - self.anchor_at
            if dt >= PACE_MIN_S:
                self.pace = max(self.pace, (k - self.anchor) / dt)
        if self.anchor is None or k > self.anchor:
            self.anchor, self.anchor_at = k, now

    def horizon(self, now: float | None = None) -> int:
        """The newest round a state of the run can have at ``now`` (``AHEAD``,
        ``LAG_S``; without ``now``, as of the orchestrator's last word)."""
        if self.anchor is None:
            return min(self.rounds_planned, self.newest + AHEAD)
        since = 0.0 if now is None or self.anchor_at is None else max(0.0, now - self.anchor_at)
        ahead = self.anchor + int(min(self.pace * LAG_S, LAG_MAX) + 2.0 * self.pace * since)
        return min(self.rounds_planned, max(ahead, self.bridged) + AHEAD)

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

    def published(self) -> int | None:
        """States published, as ``ctrl/stop`` says: a regional recorder's, its
        hosts' (None: no ctrl/stop yet, or one without its hosts' counts)."""
        if self.stop is None:
            return None
        if self.hosts is None:
            return self.stop.published
        got = [self.stop.hosts.get(h) for h in self.hosts]
        return sum(got) if all(isinstance(v, int) for v in got) else None  # type: ignore[arg-type]

    def complete(self) -> bool:
        """Every node's (of this recorder's) last round is in."""
        return len(self.mine) == 0 or int(self.last[self.mine].min()) >= self.describe.rounds

    def counts(self, reason: str) -> dict[str, Any]:
        published = self.published()
        if published is not None and published < self.states:
            # Every state written here is a genuine, unique state of the run's
            # nodes, so at least that many were published: the orchestrator's
            # count is a lower bound when a host died unseen (its states after
            # its last digest), and is raised to what is known.
            published = self.states
        lost = None if not isinstance(published, int) else max(0, published - self.states)
        # A duplicate is a second state of one node's round: one of the two is
        # another publisher's, and it may be the one recorded. So up to that
        # many states in the file may stand in for lost ones of the hosts'.
        shadowed = min(self.rejected.get("duplicate", 0), self.states)
        return {
            "finished": True,
            "reason": reason,
            "published": published,
            "states": self.states,
            "malformed": self.malformed,
            "resent": self.resent,
            "rejected": dict(sorted(self.rejected.items())),
            "rejected_rounds": dict(sorted(self.rejected_rounds.items())),
            # The ctrl/stop taken, as sent: the orchestrator checks it is the one it sent.
            "stop": None if self.stop is None else self.stop.to_obj(),
            "lost": lost,
            "lost_at_most": None if lost is None else lost + shadowed,
            "late_for_stream": self.rounds.late,
            "state_log_ns": None
            if self.first_state_ns is None
            else [self.first_state_ns, self.last_state_ns],
            "cpu_s": None if self.cpu_first is None else round(self.cpu_last - self.cpu_first, 3),
            **self.live.lag_stats(),
        }


def round_of(payload: bytes) -> int:
    """The round of a ``ctrl/round`` message or answer (``{"round": K}``: the
    next round the orchestrator expects); ValueError if it is not one."""
    try:
        k = json.loads(payload)["round"]
    except (ValueError, KeyError, TypeError):
        raise ValueError("not {round: K}") from None
    if not isinstance(k, int) or isinstance(k, bool) or k < 0:
        raise ValueError(f"round {k!r} is not a round")
    return k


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
