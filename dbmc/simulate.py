"""The reference simulator: lockstep semantics of DESIGN.md over all nodes.

Round k is sim time k·Δ. Step k computes round k+1 from what every receiver
holds at step k (``dbmc.links.DelayLine``), the weights w(t_k) and Φ(t_k, Δ),
with the one kernel (``dbmc.kernel``). Timeline events apply at round
ceil(t/Δ): a source change pins the new sources to 0 from that round on and
re-bases the errors on the new truth; a perturbation event switches the
time-varying weights on or off. Scheduled faults (``dbmc.faults``) act at
their round by the rules of that module: closed slots are fed ``inf`` to
the same kernel, nodes that do not step keep their state (NaN once killed).
Every fault starts a segment whose truth is that of the live graph
(``dbmc.faults.live_truth``); its error metrics leave out killed, frozen and
unreachable nodes, and the smallest state of the unreachable ones is kept
per round (``far_min``: their count-to-infinity growth).

Recording: per round, the largest and smallest error (so V+, V−, max|e| and
every check use every round); full state vectors every ``stride`` rounds,
with ``stride`` chosen so they stay within a memory budget.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dbmc import faults as faults_mod
from dbmc import truth as truth_mod
from dbmc.faults import FaultSchedule, FaultState
from dbmc.gains import Gain
from dbmc.kernel import Kernel
from dbmc.links import DelayLine, Links
from dbmc.perturb import Perturbation, PerturbationSpec
from dbmc.topology import Topology
from dbmc.truth import Truth


def event_round(t: float, dt: float) -> int:
    """The round at which an event at sim time t takes effect."""
    return max(0, math.ceil(t / dt - 1e-9))


def n_rounds(duration: float, dt: float) -> int:
    return max(1, round(duration / dt))


def record_stride(rounds: int, n: int, budget_bytes: float) -> int:
    """Full states are kept every this many rounds (and at the last), so that
    they fit in ``budget_bytes``; agent hosts sample their digests by it."""
    return max(1, math.ceil((rounds + 1) * n * 8 / budget_bytes))


@dataclass(frozen=True)
class Event:
    """Timeline event at round ``round``: new source set and/or perturbation on/off."""

    round: int
    sources: tuple[str, ...] | None = None
    perturbation: bool | None = None


@dataclass(frozen=True, eq=False)
class Segment:
    """A stretch of the run with one source set, one perturbation state and
    one fault status; ``faults`` are the labels of the faults that began it."""

    start: int  # first round
    end: int  # last round (inclusive)
    sources: tuple[str, ...]
    truth: Truth
    perturbed: bool
    faults: tuple[str, ...] = ()
    dead: tuple[str, ...] = ()  # killed nodes (left out of the error metrics)
    frozen: tuple[str, ...] = ()  # frozen nodes (left out of the error metrics)
    unreachable: tuple[str, ...] = ()  # live nodes with no path to a live source (x* = inf)
    scaled: bool = False  # some weights stepped by a weights fault


@dataclass(frozen=True, eq=False)
class Result:
    topo: Topology
    gain: Gain
    dt: float
    x0: np.ndarray  # (n,) initial states
    max_e: np.ndarray  # (rounds+1,) max_i e_i per round
    min_e: np.ndarray  # (rounds+1,) min_i e_i per round
    rec_rounds: np.ndarray  # (T,) recorded rounds
    rec_x: np.ndarray  # (T, n) states at recorded rounds
    segments: tuple[Segment, ...]
    bounds: tuple[np.ndarray, np.ndarray] | None  # per-slot (w_min, w_max) when perturbed
    far_min: np.ndarray | None = None  # (rounds+1,) smallest unreachable state, NaN if none

    @property
    def rounds(self) -> int:
        return len(self.max_e) - 1

    @property
    def times(self) -> np.ndarray:
        return np.arange(len(self.max_e)) * self.dt

    @property
    def v_plus(self) -> np.ndarray:
        return np.maximum(0.0, self.max_e)

    @property
    def v_minus(self) -> np.ndarray:
        return np.maximum(0.0, -self.min_e)

    @property
    def max_abs(self) -> np.ndarray:
        return np.maximum(self.v_plus, self.v_minus) + 0.0  # + 0.0 turns -0.0 into 0.0


#: Graphs at least this large are stepped in a locality order (see below).
REORDER_MIN_NODES = 20_000


class Simulation:
    """All nodes stepped together; ``step()`` advances one round; ``x`` is the
    state in the topology's node order.

    Large graphs are stepped internally in a locality order
    (``Topology.locality_order``): the same minima over the same values, so
    the trajectory is bit for bit the one of the given order, but gathering
    neighbour states is cache-friendly.
    """

    def __init__(
        self,
        topo: Topology,
        gain: Gain,
        sources: Sequence[str],
        x0: np.ndarray,
        dt: float,
        links: Links | None = None,
        perturbation: PerturbationSpec | None = None,
        absolute: bool = False,
        reorder: bool | None = None,
        faults: FaultSchedule | None = None,
    ) -> None:
        self.topo, self.gain, self.dt, self.absolute = topo, gain, dt, absolute
        self.k = 0
        self.faults = faults or None
        if reorder is None:
            # Faults index nodes and slots in the topology's order: no reordering.
            reorder = topo.n >= REORDER_MIN_NODES and self.faults is None
        x0 = np.array(x0, dtype=np.float64)
        slot_map = None
        if reorder:
            order = topo.locality_order()
            inner, slot_map = topo.permuted(order)
            self._to_user = np.empty_like(order)
            self._to_user[order] = np.arange(len(order))
            self._x = x0[order]
            links = None if links is None else links.subset(slot_map)
        else:
            inner, self._to_user, self._x = topo, None, x0
        self._inner = inner
        self._x_user = np.empty(topo.n)
        self.kernel = Kernel(inner.indptr)
        ideal = links is None or links.ideal
        if ideal:
            self._history = self._x.reshape(1, -1)  # a view: round k is x itself
            self.delay_line = DelayLine(_ideal_links(inner), inner.src)
        else:
            self._history = np.empty((links.d_max + 1, inner.n))
            self.delay_line = DelayLine(links, inner.src)
        spec = perturbation or PerturbationSpec()
        self.perturbation = Perturbation(spec, inner.weight, inner.link_keys if spec.active else inner.weight)
        lo, hi = self.perturbation.bounds
        if slot_map is not None:
            lo, hi = np.empty_like(lo), np.empty_like(hi)
            lo[slot_map], hi[slot_map] = self.perturbation.bounds
        #: Per-slot (w_min, w_max) in the topology's slot order.
        self.weight_bounds = (lo, hi)
        self.perturbed = False
        self.set_sources(sources)
        self.fault_state: FaultState | None = None
        if self.faults is not None:
            assert not reorder, "faults need the topology's own order"
            self.fault_state = FaultState(self.faults, inner)
            # Per ring row, which nodes sent their state of that round.
            self._sent = np.ones(self._history.shape, dtype=bool)
            self._last = self._x.copy()
            self._w = np.empty(inner.n_slots)

    @property
    def x(self) -> np.ndarray:
        """The states in the topology's node order (a buffer when reordered)."""
        if self._to_user is None:
            return self._x
        return np.take(self._x, self._to_user, out=self._x_user)

    def set_sources(self, sources: Sequence[str]) -> None:
        self.sources = tuple(sources)
        self.source_index = np.flatnonzero(self._inner.mask(self.sources))
        self._x[self.source_index] = 0.0

    def weights(self, t: float) -> np.ndarray:
        """Per-slot weights at time t, in the internal slot order."""
        return self.perturbation.weights(t) if self.perturbed else self._inner.weight

    def apply_faults(self, k: int, x_star: np.ndarray) -> None:
        """Round k's faults (call before ``step`` of round k): note the last
        state of killed nodes, set restart states (drawn against ``x_star``,
        the truth in force), and empty the views of closed or reopened slots."""
        fs = self.fault_state
        assert fs is not None
        ap = fs.apply(k)
        self._last[ap.killed] = self._x[ap.killed]
        self._x[fs.crashed] = np.nan  # a crashed node's state of this round was never sent
        for f in ap.faults:
            if f.kind == "restart":
                now = self._x[f.nodes]
                last = np.where(np.isnan(now), self._last[f.nodes], now)
                self._x[f.nodes] = fs.restart_values(f, x_star, last)
                self._x[np.intersect1d(f.nodes, self.source_index)] = 0.0
        if ap.reset is not None:
            self.delay_line.reset(ap.reset)

    def _gate(self, r: int) -> np.ndarray:
        """Per slot, whether the message of sender round r may be delivered."""
        fs = self.fault_state
        assert fs is not None
        ok = fs.accepts(r)
        ok &= self._sent[r % len(self._sent)][self.delay_line.column]
        return ok

    def _step_faulty(self) -> None:
        fs = self.fault_state
        assert fs is not None
        k, dt = self.k, self.dt
        t = k * dt
        if self._history.base is not self._x:
            self._history[k % len(self._history)] = self._x
        self._sent[k % len(self._sent)] = fs.publishing
        w = self.weights(t)
        if fs.factor is not None:
            w = np.multiply(w, fs.factor, out=self._w)
        received = self.delay_line.advance_gated(k, self._history, self._gate)
        self.kernel.relax(w, received=received, absolute=self.absolute)
        hold = ~fs.live
        kept = self._x[hold]
        self.kernel.update(self._x, self.gain.phi(t, dt), self.source_index)
        self._x[hold] = kept
        self._x[fs.dead | fs.crashed] = np.nan
        self.k = k + 1

    def step(self) -> None:
        if self.fault_state is not None:
            self._step_faulty()
            return
        k, dt = self.k, self.dt
        t = k * dt
        if self._history.base is not self._x:
            self._history[k % len(self._history)] = self._x
        w = self.weights(t)
        row = self.delay_line.uniform_row(k, self._history)
        if row is not None:
            self.kernel.relax(w, states=row, column=self.delay_line.column, absolute=self.absolute)
        else:
            received = self.delay_line.advance(k, self._history)
            self.kernel.relax(w, received=received, absolute=self.absolute)
        self.kernel.update(self._x, self.gain.phi(t, dt), self.source_index)
        self.k = k + 1


def _ideal_links(topo: Topology) -> Links:
    z = np.zeros(topo.n_slots, dtype=np.int64)
    return Links(z, z, np.zeros(topo.n_slots), np.zeros(topo.n_slots, dtype=np.uint64), 0)


class Trajectory:
    """Accumulates a run round by round into a ``Result``: per-round error
    extremes against the truth of the current source set, states every
    ``stride`` rounds (chosen from a memory budget), and the segments.

    Used by the reference simulator and by anything that collects what a
    swarm published, so both are checked by the same code. Rounds must be
    added in order 0, 1, ..., ``rounds``.
    """

    def __init__(
        self,
        topo: Topology,
        gain: Gain,
        dt: float,
        sources: Sequence[str],
        rounds: int,
        events: Sequence[Event] = (),
        budget_bytes: float = 256e6,
        bounds: tuple[np.ndarray, np.ndarray] | None = None,
        faults: FaultSchedule | None = None,
    ) -> None:
        self.topo, self.gain, self.dt, self.rounds = topo, gain, dt, rounds
        self._fstate = FaultState(faults, topo) if faults else None
        self._faulted = False
        self._meta: dict[str, Any] = {}
        self._counted: np.ndarray | None = None
        self._far: np.ndarray | None = None
        self.far_min = np.full(rounds + 1, np.nan) if faults else None
        self._entered = -1
        self.stride = stride = record_stride(rounds, topo.n, budget_bytes)
        self.rec_rounds = np.unique(np.r_[np.arange(0, rounds + 1, stride), rounds])
        self.rec_x = np.full((len(self.rec_rounds), topo.n), np.nan)
        self.max_e = np.empty(rounds + 1)
        self.min_e = np.empty(rounds + 1)
        self.by_round: dict[int, list[Event]] = {}
        for ev in events:
            self.by_round.setdefault(ev.round, []).append(ev)
        self._truths: dict[tuple[str, ...], Truth] = {}
        self.sources = tuple(sources)
        self.perturbed = False
        self.truth = self.truth_for(self.sources)
        self.segments: list[Segment] = []
        self._seg_start = 0
        self._bounds = bounds
        self._e = np.empty(topo.n)
        self._r = 0
        self.next_round = 0
        self.x0: np.ndarray | None = None

    def add_faults(self, faults: FaultSchedule) -> None:
        """Take ``faults`` as the run's schedule from the next round on (faults
        announced during a swarm run: a host's death). Faults before that
        round must be the ones already applied."""
        fs = FaultState(faults, self.topo)
        for k in range(self.next_round):
            fs.apply(k)
        self._fstate = fs
        if self.far_min is None:
            self.far_min = np.full(self.rounds + 1, np.nan)

    def truth_for(self, sources: tuple[str, ...]) -> Truth:
        if sources not in self._truths:
            self._truths[sources] = truth_mod.compute(self.topo, sources)
        return self._truths[sources]

    def events_at(self, k: int) -> list[Event]:
        return self.by_round.get(k, [])

    def enter(self, k: int) -> Truth:
        """Apply round k's events and faults (once per round, in order) and
        return the truth in force from round k; ``add`` calls it too."""
        if self._entered == k:
            return self.truth
        assert k == self.next_round, f"round {k} entered out of order (expected {self.next_round})"
        self._entered = k
        new_sources, new_pert = self.sources, self.perturbed
        for ev in self.events_at(k):
            if ev.sources is not None:
                new_sources = tuple(ev.sources)
            if ev.perturbation is not None:
                new_pert = ev.perturbation
        applied = self._fstate.apply(k) if self._fstate is not None else None
        fault_now = applied is not None and bool(applied.faults)
        if (new_sources, new_pert) != (self.sources, self.perturbed) or fault_now:
            if k > self._seg_start:
                self.segments.append(
                    Segment(self._seg_start, k - 1, self.sources, self.truth, self.perturbed, **self._meta)
                )
                self._seg_start = k
                self._meta = {}
            self.sources, self.perturbed = new_sources, new_pert
            self._faulted |= fault_now
            if self._faulted:
                self._enter_faults(applied)
            else:
                self.truth = self.truth_for(new_sources)
        return self.truth

    def _enter_faults(self, applied: faults_mod.Applied | None) -> None:
        """The segment's live truth and who its error metrics count."""
        fs = self._fstate
        assert fs is not None
        ids = np.array(self.topo.ids, dtype=object)
        self.truth = faults_mod.live_truth(self.topo, self.sources, fs)
        far = np.isinf(self.truth.x_star)  # killed nodes have NaN, not inf
        counted = fs.live & ~far
        self._counted = None if counted.all() else counted
        self._far = far if far.any() else None
        labels = tuple(f.label for f in applied.faults) if applied is not None else ()
        self._meta = {
            "faults": (*self._meta.get("faults", ()), *labels),
            "dead": tuple(ids[fs.dead | fs.crashed]),
            "frozen": tuple(ids[fs.frozen]),
            "unreachable": tuple(ids[far]),
            "scaled": fs.factor is not None,
        }

    @property
    def counted(self) -> np.ndarray | None:
        """The nodes the current segment's error metrics count (None: all)."""
        return self._counted

    @property
    def far(self) -> np.ndarray | None:
        """The nodes of the current fault segment without a path to a live
        source (``far_min``), None if there are none."""
        return self._far

    def add_extremes(
        self, k: int, max_e: float, min_e: float, x: np.ndarray | None = None, far: float | None = None
    ) -> None:
        """Round k known by its error extremes (max and min of x − x* over the
        nodes the segment counts): combined from the hosts' digests
        (``orchestrator.collector``) or a recording's per-round rounds
        (``recorder.info``). ``x``: round k's states if known, kept when k is a
        recorded round; without them that row of ``rec_x`` (and x(0) at round
        0) stays NaN, for the caller to fill. ``far``: the smallest state of
        the fault segment's unreachable nodes (``far_min``), if known."""
        self.enter(k)
        self.max_e[k], self.min_e[k] = max_e, min_e
        if far is not None and self._far is not None:
            assert self.far_min is not None
            self.far_min[k] = far
        self._keep(k, x)

    def _keep(self, k: int, x: np.ndarray | None) -> None:
        if k == 0:
            self.x0 = np.full(self.topo.n, np.nan) if x is None else np.array(x, dtype=np.float64)
        if self._r < len(self.rec_rounds) and self.rec_rounds[self._r] == k:
            if x is not None:
                self.rec_x[self._r] = x
            self._r += 1
        self.next_round = k + 1

    def add(self, k: int, x: np.ndarray) -> None:
        """Round k's states (after the events of round k took effect)."""
        self.enter(k)
        if self._counted is None:
            np.subtract(x, self.truth.x_star, out=self._e)
            self.max_e[k], self.min_e[k] = self._e.max(), self._e.min()
        else:
            with np.errstate(invalid="ignore"):
                np.subtract(x, self.truth.x_star, out=self._e)
            c = self._counted
            # Nobody left to count (every node killed, frozen or cut off): no error.
            self.max_e[k] = np.max(self._e, where=c, initial=-np.inf) if c.any() else 0.0
            self.min_e[k] = np.min(self._e, where=c, initial=np.inf) if c.any() else 0.0
        if self._far is not None:
            assert self.far_min is not None
            self.far_min[k] = np.min(x[self._far])
        self._keep(k, x)

    def result(self, partial: bool = False) -> Result:
        """The run as a Result: every round added, or with ``partial`` the
        rounds added so far (a run that stopped early; None-free only once
        round 0 is in)."""
        assert self.x0 is not None and (partial or self.next_round == self.rounds + 1), "rounds missing"
        last = self.next_round - 1
        segments = [
            *(s for s in self.segments if s.end <= last),
            Segment(self._seg_start, last, self.sources, self.truth, self.perturbed, **self._meta),
        ]
        perturbed = any(s.perturbed for s in segments)
        kept = self.rec_rounds <= last
        return Result(
            self.topo,
            self.gain,
            self.dt,
            self.x0,
            self.max_e[: last + 1],
            self.min_e[: last + 1],
            self.rec_rounds[kept],
            self.rec_x[kept],
            tuple(segments),
            self._bounds if perturbed else None,
            None if self.far_min is None else self.far_min[: last + 1],
        )


def run(
    sim: Simulation,
    rounds: int,
    events: Sequence[Event] = (),
    budget_bytes: float = 256e6,
    progress: Callable[[int], None] | None = None,
) -> Result:
    """Run ``rounds`` steps from the simulation's current state, applying
    ``events``; ``progress(k)`` is called every few hundred rounds."""
    traj = Trajectory(
        sim.topo, sim.gain, sim.dt, sim.sources, rounds, events, budget_bytes, sim.weight_bounds, sim.faults
    )
    every = max(1, min(500, rounds // 200))
    for k in range(rounds + 1):
        for ev in traj.events_at(k):
            if ev.sources is not None:
                sim.set_sources(ev.sources)
            if ev.perturbation is not None:
                sim.perturbed = ev.perturbation
        truth = traj.enter(k)
        if sim.fault_state is not None:
            sim.apply_faults(k, truth.x_star)
        traj.add(k, sim.x)
        if k < rounds:
            sim.step()
        if progress is not None and (k % every == 0 or k == rounds):
            progress(k)
    return traj.result()


def reference(p: Any, progress: Callable[[int], None] | None = None) -> Result:
    """Run the reference simulator on a ``dbmc.scenario.Prepared`` scenario."""
    sc = p.scenario
    sim = Simulation(
        p.topo,
        p.gain,
        p.truth.sources,
        p.x0,
        sc.run.dt,
        p.links,
        sc.perturbation,
        sc.protocol.absolute,
        faults=p.faults,
    )
    return run(sim, p.rounds, p.events, sc.run.record_budget_mb * 1e6, progress)
