"""How the run is followed: from every state, or from the hosts' digests, behind one interface.

The strategy is chosen once, at the start (``choose``), by the rule of
``orchestrator.collector``: digests, unless a host's death becomes faults
that only the states would show (no recorder of ours that stays to be asked
for them: none, or one the run may lose), or the clock is realtime. The run
loop, the host-death handling and the rejoin protocol talk to it through
``Follow`` only; ``StateFollow`` is here, ``DigestFollow`` in
``orchestrator.follow_digests``.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from dbmc import digest as digest_mod
from dbmc import keys, runconfig
from dbmc.faults import FaultSchedule, PublishPlan
from dbmc.scenario import Prepared
from dbmc.trajectory import Trajectory
from orchestrator.collector import Collector, StateCollector
from orchestrator.follow_digests import DigestFollow

if TYPE_CHECKING:
    from orchestrator.control import ControlPlane
    from orchestrator.swarm import Options


class Follow(Protocol):
    """What the orchestrator does differently when it follows states or digests."""

    collector: Collector
    by_digest: bool  # the hosts send digests (their slices say so)
    every: int  # the stride of the states the digests carry (0: none)
    from_recording: bool  # the recorded rounds' states are read from our recording after the run
    feed_key: str  # what the feed subscribes to
    feed_depth: int  # its channel's depth

    def connect(self, control: ControlPlane) -> None:
        """The control plane is up: queries and publishers from now on."""
        ...

    def truth_rows(self, schedule: FaultSchedule) -> list[digest_mod.Row] | None:
        """The digests' truth rows under ``schedule`` (None: the truth messages')."""
        ...

    def last_rounds(self, h: str) -> dict[int, int]:
        """Per agent of dead host h (node index), the last round the router forwarded from it."""
        ...

    def after_death(self, h: str, last: Mapping[int, int], schedule: FaultSchedule, live: list[str]) -> None:
        """Host h died (``last``: its agents' last rounds) and ``schedule`` holds its faults now."""
        ...

    def after_rejoin(self, h: str, r: int, schedule: FaultSchedule, live: list[str]) -> None:
        """Host h's agents restart at round r; ``schedule`` holds the restart now."""
        ...

    def dead_published(self, h: str) -> int:
        """States dead host h published up to its death."""
        ...

    def unreported(self, h: str) -> int:
        """States host h published by what was seen of it (it sent no stats)."""
        ...

    def states_seen(self) -> int | None:
        """States published so far as the orchestrator knows: those it took
        in, or those the hosts' digests covered (None: unknown)."""
        ...

    def refetch(self, now: float, progressed: float, skip: Collection[str]) -> list[Any]:
        """Messages lost on the way asked for again (hosts in ``skip`` not asked)."""
        ...

    def counts(self) -> dict[str, int]:
        """What was taken in, for the outcome."""
        ...


class StateFollow:
    """Every state on ``state/*/*`` (``orchestrator.collector.StateCollector``)."""

    by_digest = False
    every = 0
    from_recording = False
    feed_depth = 1 << 16

    def __init__(self, p: Prepared, run: str, hosts: dict[str, np.ndarray], traj: Trajectory) -> None:
        self.p, self.hosts = p, hosts
        self.feed_key = keys.states(run)
        self.states = StateCollector(
            {
                k: i
                for i, k in enumerate(keys.state_keys(run, runconfig.host_of(hosts, p.topo.n), p.topo.ids))
            },
            traj,
            p.rounds,
            hold=p.scenario.run.clock == "realtime",
            plan=PublishPlan(p.faults, p.topo.n, p.rounds) if p.faults else None,
        )
        self.collector: Collector = self.states

    def connect(self, control: ControlPlane) -> None:
        """Nothing to ask or publish: the states come by themselves."""

    def truth_rows(self, schedule: FaultSchedule) -> list[digest_mod.Row] | None:
        return None

    def last_rounds(self, h: str) -> dict[int, int]:
        """What the collector saw last from each agent."""
        return {int(i): int(self.states.last[i]) for i in self.hosts[h]}

    def after_death(self, h: str, last: Mapping[int, int], schedule: FaultSchedule, live: list[str]) -> None:
        self._replan(schedule)

    def after_rejoin(self, h: str, r: int, schedule: FaultSchedule, live: list[str]) -> None:
        self._replan(schedule)

    def _replan(self, schedule: FaultSchedule) -> None:
        self.states.set_plan(PublishPlan(schedule, self.p.topo.n, self.p.rounds))

    def dead_published(self, h: str) -> int:
        return int(self.states.seen[self.hosts[h]].sum())

    def unreported(self, h: str) -> int:
        return int(self.states.seen[self.hosts[h]].sum())

    def states_seen(self) -> int | None:
        return self.states.states

    def refetch(self, now: float, progressed: float, skip: Collection[str]) -> list[Any]:
        """A state lost is lost: states are not asked for again."""
        return []

    def counts(self) -> dict[str, int]:
        return self.states.counts()


def choose(
    p: Prepared, opts: Options, hosts: dict[str, np.ndarray], traj: Trajectory, grace: float
) -> Follow:
    """The strategy for this run, by the rule of ``orchestrator.collector``."""
    steady = opts.record is not None and not (opts.recorder_optional or opts.restart_recorder)
    if opts.on_host_failure == "stop" or (steady and p.scenario.run.clock == "lockstep"):
        # States of the recorded rounds from the digests only when no recording of ours has them.
        return DigestFollow(p, opts.run, hosts, traj, sampled=opts.record is None, grace=grace)
    return StateFollow(p, opts.run, hosts, traj)
