"""The reference simulator: lockstep semantics of docs/scenarios.md over all nodes.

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
unreachable nodes, and the smallest state of the unreachable ones is
followed (its value at the segment's ends: their count-to-infinity growth).

Recording, in memory that does not grow with the run's length: per round,
the largest and smallest error are folded into each segment's figures
(``dbmc.segstats``: every check and summary figure uses every round) and into
the error series (per round while it fits in what the recorded states leave
of the budget, else per block of rounds: their largest and smallest); full
state vectors every ``stride`` rounds, with ``stride`` chosen so they stay
within the budget.
"""

from __future__ import annotations

import bisect
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dbmc import checks, segstats, sizes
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


#: The error series may keep this many points whatever the budget.
SERIES_MIN_POINTS = sizes.SERIES_FLOOR
#: Rounds buffered before they are folded into the figures and the series.
CHUNK = 4096


def series_block(rounds: int, n: int, budget_bytes: float) -> int:
    """Rounds per point of the error series: 1 while every round's point
    (``sizes.SERIES`` bytes with what an output derives from it) fits in what
    the recorded states leave of ``budget_bytes`` (room for at least
    ``SERIES_MIN_POINTS`` points), else the fewest that fit."""
    stride = record_stride(rounds, n, budget_bytes)
    states = (rounds // stride + 2) * n * 8
    points = max(SERIES_MIN_POINTS, int((budget_bytes - states) // sizes.SERIES))
    return max(1, math.ceil((rounds + 1) / points))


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
    """A run: its segments with their figures (what the summary and checks
    use, from every round), the error series and the recorded states."""

    topo: Topology
    gain: Gain
    dt: float
    x0: np.ndarray  # (n,) initial states
    max_e: np.ndarray  # (P,) max_i e_i per round, or per block of ``block`` rounds the largest
    min_e: np.ndarray  # (P,) min_i e_i per round, or per block the smallest
    rec_rounds: np.ndarray  # (T,) recorded rounds
    rec_x: np.ndarray  # (T, n) states at recorded rounds
    segments: tuple[Segment, ...]
    bounds: tuple[np.ndarray, np.ndarray] | None  # per-slot (w_min, w_max) when perturbed
    figures: tuple[segstats.SegmentFigures, ...]  # per segment
    rounds: int  # the last round
    scale: float  # max(1, max_i |x_i(0)|): the checks' float slack is relative to it
    band_scale: float  # the same over the known x(0) (NaN left out): the default bands'
    block: int = 1  # rounds per point of the error series

    @property
    def times(self) -> np.ndarray:
        """Sim time of each series point (of its block's first round)."""
        return np.arange(0, len(self.max_e) * self.block, self.block) * self.dt

    @property
    def v_plus(self) -> np.ndarray:
        return np.maximum(0.0, self.max_e)

    @property
    def v_minus(self) -> np.ndarray:
        return np.maximum(0.0, -self.min_e)

    @property
    def max_abs(self) -> np.ndarray:
        return np.maximum(self.v_plus, self.v_minus) + 0.0  # + 0.0 turns -0.0 into 0.0

    @property
    def e_max0(self) -> float:
        """max_i e_i(0)."""
        return self.figures[0].max_e_start

    @property
    def min_e0(self) -> float:
        """min_i e_i(0)."""
        return self.figures[0].min_e_start

    @property
    def final_max_abs(self) -> float:
        """max_i |e_i| at the last round."""
        return self.figures[-1].final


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
        #: The links' largest delay in rounds (the V± checks' window).
        self.lag = 0 if links is None else links.d_max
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
    extremes against the truth of the current source set, folded into each
    segment's figures and into the error series, states every ``stride``
    rounds (chosen from a memory budget), and the segments. Its memory does
    not grow with the run's length: the states and the series stay within
    ``budget_bytes``, the figures and buffers take a fixed amount.

    Used by the reference simulator and by anything that collects what a
    swarm published, so both are checked by the same code. Rounds must be
    added in order 0, 1, ..., ``rounds``. ``band``: a settle band measured
    besides the default ones (``dbmc.summary.summary``'s ``band``); ``x0``:
    the initial states the run starts from, for the checks' float slack and
    the default bands when round 0 comes without its states (a swarm
    followed by its digests).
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
        band: float | None = None,
        x0: np.ndarray | None = None,
        lag: int = 0,
    ) -> None:
        self.topo, self.gain, self.dt, self.rounds = topo, gain, dt, rounds
        self._lag = lag  # the links' largest delay in rounds: the window of the V± checks
        self._fstate = FaultState(faults, topo) if faults else None
        self._fault_rounds = _fault_rounds(faults)
        self._faulted = False
        self._meta: dict[str, Any] = {}
        self._counted: np.ndarray | None = None
        self._far: np.ndarray | None = None
        self._entered = -1
        self.stride = stride = record_stride(rounds, topo.n, budget_bytes)
        self.rec_rounds = np.unique(np.r_[np.arange(0, rounds + 1, stride), rounds])
        self.rec_x = np.full((len(self.rec_rounds), topo.n), np.nan)
        #: Rounds per point of the error series.
        self.block = series_block(rounds, topo.n, budget_bytes)
        self._s_max = np.full(rounds // self.block + 1, -np.inf)
        self._s_min = np.full(rounds // self.block + 1, np.inf)
        # Rounds not folded in yet: max_e, min_e, the smallest unreachable state.
        self._buf = np.empty((3, min(CHUNK, rounds + 1)))
        self._n_buf = 0
        self._ring = min(segstats.TAIL_RING, rounds + 1)
        self.by_round: dict[int, list[Event]] = {}
        for ev in events:
            self.by_round.setdefault(ev.round, []).append(ev)
        self._truths: dict[tuple[str, ...], Truth] = {}
        self.sources = tuple(sources)
        self.perturbed = False
        self._event_rounds = self._changes()
        self.truth = self.truth_for(self.sources)
        self.segments: list[Segment] = []
        self._figures: list[segstats.SegmentFigures] = []
        self._tracker = segstats.SegmentTracker(0, self._ring, lag)
        self._seg_start = 0
        self._bounds = bounds
        self._band = band
        self._x0_hint = None if x0 is None else np.array(x0, dtype=np.float64)
        self.scale = self.band_scale = 1.0
        self._e = np.empty(topo.n)
        self._r = 0
        self.next_round = 0
        self.x0: np.ndarray | None = None

    def _changes(self) -> list[int]:
        """The rounds whose events change the source set or the perturbation."""
        out, state = [], (self.sources, self.perturbed)
        for k in sorted(self.by_round):
            new_sources, new_pert = state
            for ev in self.by_round[k]:
                if ev.sources is not None:
                    new_sources = tuple(ev.sources)
                if ev.perturbation is not None:
                    new_pert = ev.perturbation
            if (new_sources, new_pert) != state:
                out.append(k)
            state = (new_sources, new_pert)
        return out

    def _planned_end(self, start: int) -> int:
        """The last round of the segment from ``start``, as the events and the
        fault schedule known now have it."""
        ends = [self.rounds + 1]
        for rounds in (self._event_rounds, self._fault_rounds):
            i = bisect.bisect_right(rounds, start)
            if i < len(rounds):
                ends.append(rounds[i])
        return min(ends) - 1

    def add_faults(self, faults: FaultSchedule) -> None:
        """Take ``faults`` as the run's schedule from the next round on (faults
        announced during a swarm run: a host's death). Faults before that
        round must be the ones already applied."""
        fs = FaultState(faults, self.topo)
        for k in range(self.next_round):
            fs.apply(k)
        self._fstate = fs
        self._fault_rounds = _fault_rounds(faults)
        tr = self._tracker
        if tr.began:
            # The segment may now end earlier: watch its new tail if not begun
            # yet (else the tail comes from the tracker's ring).
            self._fold()
            tr.watch(segstats.tail_start(tr.start, self._planned_end(tr.start)))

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
                self._fold()
                self._figures.append(self._tracker.figures(k - 1))
                self.segments.append(
                    Segment(self._seg_start, k - 1, self.sources, self.truth, self.perturbed, **self._meta)
                )
                self._seg_start = k
                self._meta = {}
                self._tracker = segstats.SegmentTracker(k, self._ring, self._lag)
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
        self._keep(k, x)
        self._push(max_e, min_e, np.nan if far is None or self._far is None else far)

    def _keep(self, k: int, x: np.ndarray | None) -> None:
        if k == 0:
            self.x0 = np.full(self.topo.n, np.nan) if x is None else np.array(x, dtype=np.float64)
            self._scales(self.x0 if x is not None or self._x0_hint is None else self._x0_hint)
        if self._r < len(self.rec_rounds) and self.rec_rounds[self._r] == k:
            if x is not None:
                self.rec_x[self._r] = x
            self._r += 1
        self.next_round = k + 1

    def _scales(self, x0: np.ndarray) -> None:
        """The checks' and the default bands' scale from x(0) (a hint's
        sources in force at round 0 are at 0, as the run pins them)."""
        if x0 is self._x0_hint:
            x0 = x0.copy()
            x0[self.topo.mask(self.sources)] = 0.0
        a = np.abs(x0)
        self.scale = max(1.0, float(np.max(a)))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # no known state at all: scale 1
            self.band_scale = max(1.0, float(np.nanmax(a)))

    def _push(self, max_e: float, min_e: float, far: float) -> None:
        i = self._n_buf
        self._buf[0, i], self._buf[1, i], self._buf[2, i] = max_e, min_e, far
        self._n_buf = i + 1
        if self._n_buf == self._buf.shape[1]:
            self._fold()

    def _fold(self) -> None:
        """The buffered rounds into the segment's figures and the series."""
        m = self._n_buf
        if not m:
            return
        max_e, min_e = self._buf[0, :m], self._buf[1, :m]
        a = self._tracker.next
        self._tracker.fold(max_e, min_e, self._buf[2, :m], self._begin)
        if self.block == 1:
            self._s_max[a : a + m] = max_e
            self._s_min[a : a + m] = min_e
        else:
            j = np.arange(a, a + m) // self.block
            starts = np.flatnonzero(np.r_[True, j[1:] != j[:-1]])
            at = j[starts]
            self._s_max[at] = np.maximum(self._s_max[at], np.maximum.reduceat(max_e, starts))
            self._s_min[at] = np.minimum(self._s_min[at], np.minimum.reduceat(min_e, starts))
        self._n_buf = 0

    def _begin(self, tr: segstats.SegmentTracker) -> None:
        """A segment's first round is in: its default band and what its
        checks will ask for (``dbmc.checks.watches``)."""
        end = self._planned_end(tr.start)
        seg = Segment(tr.start, end, self.sources, self.truth, self.perturbed, **self._meta)
        max_e, _, max_abs = tr.first
        bounds, scale = self._bounds, self.band_scale
        tr.band = checks.segment_band(self.gain, seg, bounds, self.topo, scale, max_e, max_abs)
        bands, rounds = checks.watches(self.gain, seg, self.dt, self.scale, max_e)
        for b in (tr.band, *bands, *(() if self._band is None else (self._band,))):
            tr.track_band(b)
        for k0 in (segstats.tail_start(seg.start, seg.end), *rounds):
            tr.watch(k0)

    def add(self, k: int, x: np.ndarray) -> None:
        """Round k's states (after the events of round k took effect)."""
        self.enter(k)
        if self._counted is None:
            np.subtract(x, self.truth.x_star, out=self._e)
            max_e, min_e = self._e.max(), self._e.min()
        else:
            with np.errstate(invalid="ignore"):
                np.subtract(x, self.truth.x_star, out=self._e)
            c = self._counted
            # Nobody left to count (every node killed, frozen or cut off): no error.
            max_e = np.max(self._e, where=c, initial=-np.inf) if c.any() else 0.0
            min_e = np.min(self._e, where=c, initial=np.inf) if c.any() else 0.0
        far = np.min(x[self._far]) if self._far is not None else np.nan
        self._keep(k, x)
        self._push(max_e, min_e, far)

    def result(self, partial: bool = False) -> Result:
        """The run as a Result: every round added, or with ``partial`` the
        rounds added so far (a run that stopped early; None-free only once
        round 0 is in)."""
        assert self.x0 is not None and (partial or self.next_round == self.rounds + 1), "rounds missing"
        last = self.next_round - 1
        self._fold()
        segments = (
            *self.segments,
            Segment(self._seg_start, last, self.sources, self.truth, self.perturbed, **self._meta),
        )
        perturbed = any(s.perturbed for s in segments)
        kept = self.rec_rounds <= last
        points = last // self.block + 1
        return Result(
            self.topo,
            self.gain,
            self.dt,
            self.x0,
            self._s_max[:points],
            self._s_min[:points],
            self.rec_rounds[kept],
            self.rec_x[kept],
            segments,
            self._bounds if perturbed else None,
            (*self._figures, self._tracker.figures(last)),
            last,
            self.scale,
            self.band_scale,
            self.block,
        )


def _fault_rounds(faults: FaultSchedule | None) -> list[int]:
    """The rounds at which a fault acts (each starts a segment), in order."""
    return sorted({f.round for f in faults.faults}) if faults else []


def run(
    sim: Simulation,
    rounds: int,
    events: Sequence[Event] = (),
    budget_bytes: float = 256e6,
    progress: Callable[[int], None] | None = None,
    band: float | None = None,
) -> Result:
    """Run ``rounds`` steps from the simulation's current state, applying
    ``events``; ``progress(k)`` is called every few hundred rounds; ``band``:
    a settle band to measure besides the default ones."""
    traj = Trajectory(
        sim.topo,
        sim.gain,
        sim.dt,
        sim.sources,
        rounds,
        events,
        budget_bytes,
        sim.weight_bounds,
        sim.faults,
        band,
        lag=sim.lag,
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


def reference(p: Any, progress: Callable[[int], None] | None = None, band: float | None = None) -> Result:
    """Run the reference simulator on a ``dbmc.scenario.Prepared`` scenario
    (``band``: a settle band to measure besides the default ones)."""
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
    return run(sim, p.rounds, p.events, sc.run.record_budget_mb * 1e6, progress, band)
