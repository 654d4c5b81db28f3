"""What a run is as the checks and the summary read it: its segments (one
source set, one perturbation state, one fault status each) with their
figures from every round (``dbmc.segstats``), its error series and its
recorded states. The reference simulator and a followed swarm both end in a
``Result`` (``dbmc.trajectory.Trajectory.result``), so both are checked by
the same code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbmc.gains import Gain
from dbmc.segstats import SegmentFigures
from dbmc.topology import Topology
from dbmc.truth import Truth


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
    figures: tuple[SegmentFigures, ...]  # per segment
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
