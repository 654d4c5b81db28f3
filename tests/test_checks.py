"""The theorem checks fail on trajectories that break the theorems, and
settle times are measured as defined."""

from __future__ import annotations

import numpy as np
import pytest

from dbmc import checks, gains
from dbmc.graphs import line
from dbmc.timeline import TimelineEvent
from dbmc.topology import compile_graph
from dbmc.trajectory import Trajectory

TOPO = compile_graph(line(4))  # x* = 0, 1, 2, 3; D(G) = 4
XS = np.array([0.0, 1.0, 2.0, 3.0])


def result_of(errors: list[list[float]], gain: gains.Gain, dt: float = 1.0, events=()):  # type: ignore[no-untyped-def]
    traj = Trajectory(TOPO, gain, dt, ("1",), len(errors) - 1, events)
    for k, e in enumerate(errors):
        traj.add(k, XS + np.array(e))
    return traj.result()


def by_name(res) -> dict[str, checks.Check]:  # type: ignore[no-untyped-def]
    return {c.name: c for c in checks.theorem_checks(res)}


def test_a_rising_v_plus_fails() -> None:
    res = result_of([[0, 2, 1, 1], [0, 1, 1, 1], [0, 1, 1.5, 1]], gains.Nominal(1.0))
    c = by_name(res)
    assert c["V+ non-increasing"].passed is False
    assert c["V+ non-increasing"].measured == pytest.approx(0.5)
    assert c["V- non-increasing"].passed is True


def test_a_falling_min_fails_v_minus_and_overestimate_invariance() -> None:
    res = result_of([[0, 1, 1, 1], [0, 0.5, -0.25, 1]], gains.Nominal(1.0))
    c = by_name(res)
    assert c["V- non-increasing"].passed is False
    assert c["overestimates stay overestimates"].passed is False


def test_ppt_bound_violation_fails_and_holding_passes() -> None:
    delta = 0.01
    gain = gains.PPT(1.0, delta)
    bound = checks.ppt_bound(4, delta, 1.0)
    good = [[0, 1, 1, 1]] + [[0, 0, 0, 0.5 * bound]] * 5
    assert by_name(result_of(good, gain))["PPT bound after (D-1)Ts"].passed is True
    bad = [*good[:4], [0, 0, 0, 2 * bound], *good[5:]]
    c = by_name(result_of(bad, gain))["PPT bound after (D-1)Ts"]
    assert c.passed is False and c.measured == pytest.approx(2 * bound)
    short = good[:3]
    assert by_name(result_of(short, gain))["PPT bound after (D-1)Ts"].passed is None


def test_pt_not_exact_after_tbar_fails() -> None:
    gain = gains.PT(2.0, 2, 1.0)
    assert by_name(result_of([[0, 1, 1, 1], [0, 0.1, 0, 0], [0, 0, 0, 0]], gain))["PT exact at Tbar"].passed
    c = by_name(result_of([[0, 1, 1, 1], [0, 0.1, 0, 0], [0, 0, 1e-6, 0]], gain))["PT exact at Tbar"]
    assert c.passed is False


def test_source_change_rebases_the_errors_and_splits_segments() -> None:
    # At round 2 the source moves to node "4": x* becomes 3, 2, 1, 0.
    events = [TimelineEvent(2, ("4",), None)]
    xs_new = np.array([3.0, 2.0, 1.0, 0.0])
    traj = Trajectory(TOPO, gains.Nominal(1.0), 1.0, ("1",), 3, events)
    traj.add(0, XS + 1)
    traj.add(1, XS)
    traj.add(2, xs_new + 0.5)
    traj.add(3, xs_new)
    res = traj.result()
    assert [(s.start, s.end, s.sources) for s in res.segments] == [(0, 1, ("1",)), (2, 3, ("4",))]
    assert res.max_e.tolist() == [1.0, 0.0, 0.5, 0.0]


def test_settle_time() -> None:
    t = np.arange(6.0)
    assert checks.settle_time(t, np.array([5, 3, 0.5, 2, 0.1, 0.1]), 1.0) == 4.0
    assert checks.settle_time(t, np.array([0.5] * 6), 1.0) == 0.0
    assert checks.settle_time(t, np.array([5, 3, 0.5, 2, 0.1, 3]), 1.0) is None
