"""The run followed for the summary: from the hosts' digests, or from every state.

The rule (also in docs/swarm.md, "Digests"):

- ``DigestCollector``, the default: every host publishes, per burst of
  rounds, on ``host/<H>/digest``, per round the largest and smallest error of
  its agents against the truth in force (under faults the truth rows of
  ``dbmc.digest``: who is counted, who is unreachable), and its agents'
  states at the rounds ``dbmc.trajectory.Trajectory`` records (none when our
  recorder runs: they are read back from the recording). Round k is
  complete once every host's digest covering k is in; its global extremes
  are the max and min of the hosts' (exact: max and min combine). The
  orchestrator takes no state: the recorder is the only process that takes
  every state. A host's death (``rewind``, ``fill``, ``retire``): the
  rounds from its first crash round on are taken again, from the live hosts'
  digests under the new truth version and, for the dead host, from digests
  the orchestrator makes of the recorder's states.
- ``StateCollector``, when a host's death may become faults and there is no
  recorder of ours that stays to be asked for the dead agents' last states
  (``--no-record``, an external recorder, ``--recorder-optional``,
  ``--restart-recorder``), or the clock is realtime: every state on
  ``state/<host>/<node>`` with the fault-aware ``Trajectory`` and the faults'
  ``PublishPlan``; the hosts send no digests.

Either way complete rounds go, in order, into the ``Trajectory``, so a
swarm is checked by the same code as the reference simulator.

StateCollector: round k is complete once every node's state of round k is in
(``dbmc.rounds.RoundAssembler`` without a wait). Under the realtime clock a
node skips the ticks it missed: its state at a skipped round is the one it
last published (sample and hold). Memory stays bounded: only rounds some
node has reached and not every node has are pending.

DigestCollector: a digest that does not parse, names another host than its
key, a truth version never sent, rounds past the run, or the wrong samples
is dropped and counted by reason; one that starts after the host's next
round waits (at most ``AHEAD`` of them) while the missing rounds are asked
for again (``gaps``); rounds a later truth version superseded, or already
taken, are counted as ``superseded`` or ``duplicate``.
"""

from __future__ import annotations

from collections import Counter
from typing import Protocol

import numpy as np

from dbmc import keys, wire
from dbmc.codec import MessageError
from dbmc.faults import PublishPlan
from dbmc.messages import Digest
from dbmc.rounds import RoundAssembler
from dbmc.trajectory import Trajectory
from net import batch


class Collector(Protocol):
    """What the run loop asks of either collector."""

    dropped: Counter[str]

    @property
    def next(self) -> int:
        """The next round to hand to the trajectory."""
        ...

    @property
    def done(self) -> bool:
        """Every round of the run assembled."""
        ...

    @property
    def frontier(self) -> int:
        """The round after the newest the hosts are known to have reached
        (``ctrl/round``: the recorder's far-ahead window is anchored there)."""
        ...

    def add_many(self, keys: list[str], payloads: list[bytes]) -> None:
        """Messages as received, in order."""
        ...

    def counts(self) -> dict[str, int]:
        """What was taken in, for the outcome."""
        ...

    def missing(self, ids: list[str]) -> str:
        """What round ``next`` still waits for."""
        ...


class StateCollector:
    """Rounds from every state on ``state/*/*`` (no recorder of ours to ask when a host dies, or realtime)."""

    def __init__(
        self,
        index: dict[str, int],
        traj: Trajectory,
        rounds: int,
        hold: bool,
        plan: PublishPlan | None = None,
    ) -> None:
        """``index``: state key -> node index; ``hold``: fill skipped rounds
        (realtime); ``plan``: the rounds each node publishes under scheduled
        faults (a node skips the others)."""
        self.index, self.traj, self.n_rounds, self.hold, self.plan = index, traj, rounds, hold, plan
        n = len(index)
        self.n = n
        self.last = np.full(n, -1, dtype=np.int64)
        self.last_x = np.zeros(n)
        self.rounds = RoundAssembler(n, plan=plan)  # complete rounds only: no max_wait
        self.states = 0
        self.seen = np.zeros(n, dtype=np.int64)  # states taken in, per node
        self.dropped: Counter[str] = Counter()
        self.until: int | None = None  # no round from it on is assembled (``pause``)

    @property
    def next(self) -> int:
        """The next round to hand to the trajectory."""
        return self.rounds.next

    @property
    def done(self) -> bool:
        return self.rounds.next > self.n_rounds

    @property
    def frontier(self) -> int:
        """The next round to assemble: the states are not stamped, so only
        a round every node reached is the run's."""
        return self.rounds.next

    def add(self, key: str, payload: bytes) -> None:
        """One state message as received (anything invalid is counted, not kept)."""
        i = self.index.get(key)
        if i is None:
            self.dropped["unknown_key"] += 1
            return
        try:
            msg = wire.decode(payload)
        except wire.WireError as exc:
            self.dropped[exc.reason] += 1
            return
        r, prev = msg.round, int(self.last[i])
        if msg.node != i:
            self.dropped["index_mismatch"] += 1
            return
        follows = prev + 1 if self.plan is None else self.plan.next_round(i, prev)
        if r <= prev or r > self.n_rounds or (not self.hold and r != follows):
            self.dropped["out_of_sequence"] += 1
            return
        self.states += 1
        self.seen[i] += 1
        if self.hold:  # the node skipped these ticks (the rounds the plan has it publish)
            for q in range(prev + 1, r):
                if self.plan is None or self.plan.publishes(q)[i]:
                    self.rounds.add(i, q, float(self.last_x[i]), 0.0)
        self.rounds.add(i, r, msg.x, 0.0)
        self.last[i], self.last_x[i] = r, msg.x
        self._flush()

    def add_many(self, keys: list[str], payloads: list[bytes]) -> None:
        """Messages as received, in order: in one go when all are valid and
        every node's rounds follow on one by one (lockstep; realtime when no
        tick was skipped in them), else one by one."""
        rec = batch.decode(payloads)
        if rec is not None:
            idx = np.array([self.index.get(k, -1) for k in keys])
            r = rec["round"]
            order = None
            if np.array_equal(rec["node"], idx) and int(r.max()) <= self.n_rounds:
                order = batch.in_sequence(idx, r, self.last, step=True)
            if order is not None:
                self.rounds.add_many(idx, r.astype(np.int64), rec["x"], 0.0)
                np.maximum.at(self.last, idx, r)
                if self.hold:  # each node's newest state, which a skipped tick holds
                    s = idx[order]
                    newest = np.r_[s[1:] != s[:-1], True]
                    self.last_x[s[newest]] = rec["x"][order][newest]
                np.add.at(self.seen, idx, 1)
                self.states += len(idx)
                self._flush()
                return
        for key, payload in zip(keys, payloads, strict=True):
            self.add(key, payload)

    def set_plan(self, plan: PublishPlan) -> None:
        """Faults announced during the run (a host died): assemble rounds by
        the new plan from now on, and hand over what it completes."""
        self.plan = self.rounds.plan = plan
        self._flush()

    def pause(self, until: int | None) -> None:
        """Assemble no round from ``until`` on (None: every round again, and
        what is complete is handed over): under the realtime clock a
        rejoin's restart at ``until`` is not in the plan yet, and the live
        hosts are not held before it."""
        self.until = until
        self._flush()

    def counts(self) -> dict[str, int]:
        return {"states": self.states}

    def missing(self, ids: list[str]) -> str:
        """What round ``next`` still waits for."""
        late = [ids[i] for i in np.flatnonzero(self.last < self.next)]
        return (
            f"round {self.next} never arrived from {len(late)} agent(s): "
            f"{', '.join(late[:10])}{' ...' if len(late) > 10 else ''}"
        )

    def _flush(self) -> None:
        for row in self.rounds.pop(0.0, until=self.until):
            self.traj.add(row.round, row.x)


class DigestCollector:
    """Rounds from the hosts' digests on ``host/*/digest``."""

    #: Digests kept per host while an earlier one is missing (asked for again meanwhile).
    AHEAD = 256

    def __init__(self, hosts: dict[str, np.ndarray], traj: Trajectory, rounds: int, sampled: bool) -> None:
        """``hosts``: host id -> the node indices of its agents (its slice order);
        ``sampled``: the digests carry the states of the trajectory's recorded rounds."""
        self.hosts, self.traj, self.n_rounds = hosts, traj, rounds
        self.host_next = dict.fromkeys(hosts, 0)  # per host, the next round its digest must start at
        self.max_e = np.full(rounds + 1, -np.inf)
        self.min_e = np.full(rounds + 1, np.inf)
        self.far_min = np.full(rounds + 1, np.inf)
        self.count = np.zeros(rounds + 1, dtype=np.int64)  # hosts heard from, per round
        self.changes = np.zeros(rounds + 1)  # agents that changed state, per round (``Digest.changes``)
        self.unknown = np.zeros(rounds + 1, dtype=np.int64)  # hosts whose changes are unknown, per round
        self.samples: dict[int, np.ndarray] = {}
        self.sampled = set(traj.rec_rounds.tolist()) if sampled else set()
        self.next = 0  # the next round to hand to the trajectory
        self.digests = 0
        self.dropped: Counter[str] = Counter()
        self.version = 0  # the truth version in force (one more per host death)
        self.cuts: dict[int, int] = {}  # version -> the round its truth differs from
        self.ahead: dict[str, list[Digest]] = {h: [] for h in hosts}
        self.retired: dict[str, int] = {}  # dead host -> the round it counts nothing from
        # The round after the newest any host's digest covered, whatever became of
        # the digest (taken, kept for later, superseded): where the hosts are.
        self.reached = 0

    @property
    def done(self) -> bool:
        return self.next > self.n_rounds

    @property
    def frontier(self) -> int:
        """The round after the newest any host's digest covered (``reached``:
        digests of the sessions that hold the hosts' slices,
        ``Roster.screen_digests``). Not the rounds assembled: after a host's
        death those lag the hosts by as long as the death takes to settle
        (the rounds from its crash are digested again), while the hosts go on."""
        return max(self.next, self.reached)

    def late(self) -> list[str]:
        """The hosts whose digest of round ``next`` has not arrived."""
        return [h for h, k in self.host_next.items() if k <= self.next and h not in self.retired]

    def gaps(self) -> dict[str, tuple[int, int]]:
        """Per host with a digest missing before the ones kept: the rounds
        (from, to) to ask it for again (``host/<H>/digests``)."""
        return {h: (self.host_next[h], q[0].round) for h, q in self.ahead.items() if q}

    def add(self, key: str, payload: bytes) -> None:
        """One digest as received (anything invalid is counted, not kept)."""
        host = keys.host_of_stats_key(key)
        if host not in self.hosts:
            self.dropped["unknown_host"] += 1
            return
        try:
            d = Digest.decode(payload)
        except MessageError:
            self.dropped["malformed"] += 1
            return
        if d.host != host:
            self.dropped["host_mismatch"] += 1
        elif d.version > self.version:
            self.dropped["unknown_version"] += 1
        elif d.round + len(d.max_e) > self.n_rounds + 1:
            self.dropped["out_of_sequence"] += 1
        else:
            self.reached = max(self.reached, d.round + len(d.max_e))
            self._take(host, d)

    def _take(self, host: str, d: Digest) -> None:
        """A digest that parsed: in sequence, its rounds still valid (a later
        truth version supersedes the rounds from its cut on) go in; one that
        comes after a missing one waits (``gaps``)."""
        a, b = d.round, d.round + len(d.max_e)
        valid = min([b, *(c for v, c in self.cuts.items() if v > d.version)])
        nxt = self.host_next[host]
        if a > nxt:
            q = self.ahead[host]
            if len(q) >= self.AHEAD:
                self.dropped["out_of_sequence"] += 1
                return
            q.append(d)
            q.sort(key=lambda x: x.round)
            return
        if valid <= nxt:
            self.dropped["superseded" if valid < b else "duplicate"] += 1
            return
        lo = nxt
        want = [k for k in range(lo, valid) if k in self.sampled]
        got = [s for s in d.samples if lo <= s.round < valid]
        agents = self.hosts[host]
        if [s.round for s in got] != want or any(len(s.x) != len(agents) for s in got):
            self.dropped["bad_samples"] += 1
            return
        self.digests += 1
        i, j = lo - a, valid - a
        mx = np.array(d.max_e[i:j])
        mn = np.array(d.min_e[i:j])
        counted = np.ones(j - i, dtype=bool)
        counted[[k - lo for k in d.empty if lo <= k < valid]] = False
        np.maximum(self.max_e[lo:valid], np.where(counted, mx, -np.inf), out=self.max_e[lo:valid])
        np.minimum(self.min_e[lo:valid], np.where(counted, mn, np.inf), out=self.min_e[lo:valid])
        for k, f in d.far:
            if lo <= k < valid:
                self.far_min[k] = min(self.far_min[k], f)
        self.count[lo:valid] += 1
        ch = np.array(d.changes[i:j] if d.changes else [-1] * (j - i))
        self.changes[lo:valid] += np.maximum(ch, 0)
        self.unknown[lo:valid] += ch < 0
        self.host_next[host] = valid
        for s in got:
            x = self.samples.setdefault(s.round, np.full(self.traj.topo.n, np.nan))
            x[agents] = s.x
        self._flush()
        q = self.ahead[host]
        while q and q[0].round <= self.host_next[host]:
            self._take(host, q.pop(0))

    def add_many(self, keys: list[str], payloads: list[bytes]) -> None:
        """Digests as received, in order."""
        for key, payload in zip(keys, payloads, strict=True):
            self.add(key, payload)

    def rewind(self, version: int, k: int) -> None:
        """A host's death changed the truth from round k on (``version``):
        every host's rounds from k are taken again, from digests of that
        version (the hosts digest them again) or ``fill``. Round k is not
        assembled yet: it waits for the dead host's agents."""
        assert k >= self.next, f"rewind to round {k}, already assembled up to {self.next - 1}"
        self.version = version
        self.cuts[version] = k
        self.max_e[k:], self.min_e[k:], self.far_min[k:], self.count[k:] = -np.inf, np.inf, np.inf, 0
        self.changes[k:], self.unknown[k:] = 0.0, 0
        for r in [r for r in self.samples if r >= k]:
            del self.samples[r]
        for h in self.hosts:
            self.host_next[h] = min(self.host_next[h], k)
            self.ahead[h] = [d for d in self.ahead[h] if d.version == version]
        for r in self.retired.values():
            self.count[max(r, k) :] += 1

    def fill(self, d: Digest) -> None:
        """A digest the orchestrator made of a dead host's states (the
        recorder's) for the rounds its own digests did not cover."""
        self._take(d.host, d)

    def retire(self, host: str, k: int) -> None:
        """A dead host counts nothing from round k on (its agents crashed)."""
        assert self.host_next[host] >= k, f"host {host} retired at {k}, covered up to {self.host_next[host]}"
        self.retired[host] = k
        self.count[k:] += 1
        self.ahead[host] = []
        self._flush()

    def unretire(self, host: str, version: int, k: int) -> None:
        """A retired host's agents restart at round k (a rejoin) under truth
        ``version``: it counts again from k, its digests from k wanted."""
        assert host in self.retired, f"host {host} is not retired"
        del self.retired[host]
        self.host_next[host] = k
        self.rewind(version, k)

    def counts(self) -> dict[str, int]:
        return {"digests": self.digests}

    def missing(self, ids: list[str]) -> str:
        """What round ``next`` still waits for."""
        return f"no digest of round {self.next} arrived from host(s) {', '.join(self.late())}"

    def _flush(self) -> None:
        n_hosts = len(self.hosts)
        while self.next <= self.n_rounds and self.count[self.next] == n_hosts:
            k = self.next
            hi, lo = float(self.max_e[k]), float(self.min_e[k])
            if hi == -np.inf:  # nobody counted in round k (every node killed, frozen or cut off)
                hi = lo = 0.0
            far = float(self.far_min[k]) if self.far_min[k] < np.inf else None
            changes = None if self.unknown[k] else float(self.changes[k])
            self.traj.add_extremes(k, hi, lo, self.samples.pop(k, None), far, changes)
            self.next = k + 1
