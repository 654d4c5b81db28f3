"""``orchestrator.stall_watch``: when a run whose rounds stopped coming fails,
and when it is left to go on (the swarm-level case, a host SIGSTOPped, is
tests/test_crashes.py's)."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import pytest

from orchestrator.procs import SwarmFailed
from orchestrator.stall_watch import STALL_ROUNDS, STALL_S, StallWatch


def watch(
    clock: str = "lockstep", finished: bool = False, alive: tuple[str, ...] = ("h0", "h1"), **kw: Any
) -> Any:
    """A watch over stand-ins for the run's parts: two hosts, a collector
    missing round 7 of node a."""
    p = SimpleNamespace(
        scenario=SimpleNamespace(run=SimpleNamespace(clock=clock)), topo=SimpleNamespace(ids=["a"])
    )
    p.rounds = 100
    col = SimpleNamespace(missing=lambda ids: "no digest of round 7 arrived from host(s) h1", dropped={})
    roster = SimpleNamespace(
        finished=lambda: finished,
        alive=set(alive),
        live=lambda: ["h0", "h1"],
        stats={"h0": {}} if finished else {},
    )
    router = SimpleNamespace(away=kw.get("away", False))
    rejoins = SimpleNamespace(rejoining=kw.get("rejoining", False))
    return StallWatch(p, col, roster, router, rejoins, timeout=10.0, now=0.0)  # type: ignore[arg-type]


def test_a_lockstep_run_with_every_host_alive_fails_after_the_timeout_naming_what_is_missing() -> None:
    w = watch()
    w.check(9.9)
    with pytest.raises(SwarmFailed, match=r"no round completed for 10 s .*round 7 .*from host\(s\) h1"):
        w.check(10.0)


def test_the_timeout_stretches_to_twenty_of_the_slowest_rounds() -> None:
    w = watch()
    w.progressed(2.0, 1)  # one round took 2 s: the limit is STALL_ROUNDS × 2 s
    w.check(2.0 + 2.0 * STALL_ROUNDS - 0.1)
    with pytest.raises(SwarmFailed):
        w.check(2.0 + 2.0 * STALL_ROUNDS)


@pytest.mark.parametrize(
    "kw",
    [{"clock": "realtime"}, {"away": True}, {"rejoining": True}, {"alive": ("h0",)}],
    ids=["realtime", "router-away", "a-host-rejoining", "a-death-being-settled"],
)
def test_no_stuck_failure_while_the_run_may_still_go_on(kw: dict[str, Any]) -> None:
    watch(**kw).check(1000.0)


def test_rounds_missing_once_every_host_finished_fail_after_STALL_S() -> None:
    w = watch(finished=True)
    w.check(STALL_S - 0.1)
    with pytest.raises(SwarmFailed, match=r"every agent host finished, but no digest of round 7"):
        w.check(STALL_S)
