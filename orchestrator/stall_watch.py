"""Watching a run for rounds that stopped coming (``StallWatch``).

The run loop tells it when rounds complete (``progressed``); every check it
fails the run, naming what is missing, when

- every agent host has finished but some rounds never arrived for
  ``STALL_S`` (they are lost for good), or
- a lockstep run with every host alive completed no round for the stall
  timeout (``--stall-timeout``), or ``STALL_ROUNDS`` times its slowest round
  so far if that is longer: the hosts wait for states that will never come
  (lost on a link between routers that closed, docs/scale.md), and the run
  would wait for ever. Not while the router is away or a host rejoins.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from orchestrator.procs import SwarmFailed

if TYPE_CHECKING:
    from dbmc.scenario import Prepared
    from orchestrator.collector import Collector
    from orchestrator.hosts import Roster
    from orchestrator.rejoin_protocol import RejoinProtocol
    from orchestrator.router import RouterWatch

#: Once every host has sent its stats, rounds still missing after this long
#: are lost for good.
STALL_S = 5.0
#: The stall timeout's default, and the multiple of the slowest round that
#: stretches it (above).
STALL_TIMEOUT_S = 120.0
STALL_ROUNDS = 20


class StallWatch:
    """When the run last completed a round, its slowest round so far, and the two checks."""

    def __init__(
        self,
        p: Prepared,
        collector: Collector,
        roster: Roster,
        router: RouterWatch,
        rejoins: RejoinProtocol,
        timeout: float,
        now: float,
    ) -> None:
        self.p, self.collector, self.roster = p, collector, roster
        self.router, self.rejoins, self.timeout = router, rejoins, timeout
        self.at = now  # when the last round completed (or the run began)
        self.slowest = 0.0  # the longest wait for a round so far

    def progressed(self, now: float, rounds: int) -> None:
        """``rounds`` more rounds completed at ``now``."""
        self.slowest = max(self.slowest, (now - self.at) / rounds)
        self.at = now

    def check(self, now: float) -> None:
        """Fail the run if either stall above holds at ``now``."""
        idle = now - self.at
        self._check_lost(idle)
        self._check_stuck(idle)

    def _check_lost(self, idle: float) -> None:
        if not self.roster.finished() or idle < STALL_S:
            return
        col = self.collector
        raise SwarmFailed(
            f"every agent host finished, but {col.missing(list(self.p.topo.ids))}; "
            f"collector dropped {dict(col.dropped)}; stats from {sorted(self.roster.stats)}"
        )

    def _check_stuck(self, idle: float) -> None:
        limit = max(self.timeout, STALL_ROUNDS * self.slowest)
        if (
            idle < limit
            or self.p.scenario.run.clock != "lockstep"
            or self.router.away
            or self.rejoins.rejoining
        ):
            return
        roster = self.roster
        if roster.finished() or not all(h in roster.alive for h in roster.live()):
            return  # _check_lost's case, or a host's death being settled
        col = self.collector
        raise SwarmFailed(
            f"no round completed for {idle:.0f} s with every agent host alive "
            f"({col.missing(list(self.p.topo.ids))}; {self.p.rounds} rounds): the lockstep hosts wait for "
            f"states that will not come (lost on a link that closed, e.g. between two routers: "
            f"docs/scale.md); --stall-timeout S waits longer (now {self.timeout:g} s)"
        )
