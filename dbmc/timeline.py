"""A run's timeline in rounds: when a sim time takes effect, how many rounds
a run has, and the timeline events (source changes, perturbation on/off) as
every runner applies them.

Round k is sim time k·Δ; an event at sim time t acts at round ceil(t/Δ)
(a scheduled fault too, ``dbmc.faults``), before step k.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: The clocks a run's time may follow: ``lockstep`` (round k waits for the
#: states it needs) or ``realtime`` (every host ticks on its own).
CLOCKS = ("lockstep", "realtime")


def event_round(t: float, dt: float) -> int:
    """The round at which an event at sim time t takes effect: the first
    round at or after t (a tolerance of 1e-9 rounds absorbs float error)."""
    return max(0, math.ceil(t / dt - 1e-9))


def n_rounds(duration: float, dt: float) -> int:
    """The last round of a run of ``duration`` sim seconds (at least 1)."""
    return max(1, round(duration / dt))


@dataclass(frozen=True)
class TimelineEvent:
    """Timeline event at round ``round``: new source set and/or perturbation on/off."""

    round: int
    sources: tuple[str, ...] | None = None
    perturbation: bool | None = None
