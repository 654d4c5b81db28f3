"""The run's timeline as it takes effect: rounds taken in, their events announced, faults added.

Round k's timeline events (source changes, perturbations) and scheduled
faults are announced on ``event/<kind>`` once the collector has assembled
round k. Faults a host's death or a rejoin adds during the run join the
schedule and the trajectory here, and are announced by their part at once
(never again with their round).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from dbmc import runconfig
from dbmc.faults import Fault, FaultSchedule
from dbmc.messages import EventMessage, TimelineEntry

if TYPE_CHECKING:
    from dbmc.scenario import Prepared
    from dbmc.trajectory import Trajectory
    from orchestrator.collector import Collector
    from orchestrator.control import ControlPlane


class Timeline:
    """The schedule in force, and what of it has been announced."""

    def __init__(self, p: Prepared, traj: Trajectory, collector: Collector, control: ControlPlane) -> None:
        self.p, self.traj, self.collector, self.control = p, traj, collector, control
        self.dt = p.scenario.run.dt
        self.schedule = p.faults
        self._dynamic: set[int] = set()  # id() of faults added during the run, announced by their part

    def take(self, samples: list[Any]) -> int:
        """Digests or states into the collector; announce the events of the rounds it completed."""
        col = self.collector
        before = col.next
        col.add_many([str(x.key_expr) for x in samples], [x.payload.to_bytes() for x in samples])
        for k in range(before, col.next):
            self._announce(k)
        return len(samples)

    def _announce(self, k: int) -> None:
        """Events of round k took effect (the collector has assembled round k)."""
        for ev in self.traj.events_at(k):
            sources = None if ev.sources is None else tuple(ev.sources)
            for msg in runconfig.event_messages(TimelineEntry(k, k * self.dt, sources, ev.perturbation)):
                self.control.put_event(msg)
        for f in self.schedule.at(k):
            if id(f) not in self._dynamic:
                self.put(f)

    def add(self, faults: Sequence[Fault]) -> FaultSchedule:
        """Faults decided during the run join the schedule and the trajectory; the new schedule."""
        self._dynamic.update(id(f) for f in faults)
        self.schedule = self.schedule.with_faults(faults)
        self.traj.add_faults(self.schedule)
        return self.schedule

    def put(self, f: Fault) -> None:
        """Fault f announced on ``event/<kind>`` now."""
        self.control.put_event(EventMessage(f.round, f.round * self.dt, f.kind, {"fault": f.spec.to_entry()}))
