"""Reference simulator semantics: delays, events, decimated recording,
locality reordering, and the paper's PPT setting."""

from __future__ import annotations

import numpy as np
import pytest

from dbmc import checks, gains, truth
from dbmc.graphs import line, random_geometric
from dbmc.links import build_links
from dbmc.perturb import PerturbationSpec
from dbmc.simulate import Simulation, reference, run
from dbmc.timeline import TimelineEvent
from dbmc.topology import compile_graph
from dbmc.trajectory import SERIES_MIN_POINTS
from tests.helpers import prepared


def test_constant_delay_on_a_line_matches_a_hand_computed_recursion() -> None:
    topo = compile_graph(line(4))
    x0 = np.array([0.0, 5.0, 6.0, 7.0])
    d = 2
    phi = gains.Nominal(1.0).phi(0, 0.5)
    sim = Simulation(topo, gains.Nominal(1.0), ["1"], x0, 0.5, build_links(topo, delay=d))
    res = run(sim, 12)
    hist = [x0.copy()]
    for k in range(12):
        x = hist[-1].copy()
        if k >= d:
            old = hist[k - d]
            for i in (1, 2, 3):
                m = min(old[j] + 1.0 for j in (i - 1, i + 1) if 0 <= j < 4)
                x[i] = m + (hist[-1][i] - m) * phi
        hist.append(x)
    np.testing.assert_array_equal(res.rec_x, np.array(hist))


def test_reordering_changes_nothing_bit_for_bit() -> None:
    topo = compile_graph(random_geometric(400, 2.0, 1.0, 0.2, seed=7))
    tr = truth.compute(topo, ("1",))
    x0 = tr.x_star + np.random.default_rng(1).uniform(0, 5, topo.n)
    links = build_links(topo, delay=1, jitter=2, loss=0.1, seed=3)
    pert = PerturbationSpec("sinusoid", 0.9, 1.1, seed=2)
    events = [TimelineEvent(0, None, True), TimelineEvent(60, ("20",), None), TimelineEvent(120, None, False)]
    runs = []
    for reorder in (False, True):
        sim = Simulation(topo, gains.PPT(1.0, 1e-3), ["1"], x0, 0.02, links, pert, reorder=reorder)
        runs.append(run(sim, 200, events))
    a, b = runs
    np.testing.assert_array_equal(a.rec_x, b.rec_x)
    np.testing.assert_array_equal(a.max_e, b.max_e)
    np.testing.assert_array_equal(a.bounds[0], b.bounds[0])


@pytest.mark.slow
def test_recording_stays_within_the_memory_budget() -> None:
    topo = compile_graph(line(50))
    sim = Simulation(topo, gains.Nominal(2.0), ["1"], np.full(50, 100.0), 0.01)
    budget = 50 * 8 * 101  # room for about 100 state vectors
    res = run(sim, 20_000, budget_bytes=budget)
    assert res.rec_x.nbytes <= budget + 2 * 50 * 8
    assert res.rec_rounds[0] == 0 and res.rec_rounds[-1] == 20_000
    # The states fill the budget: the error series keep their floor of points,
    # each the envelope of its block of rounds (what every round gives).
    assert SERIES_MIN_POINTS / 2 < len(res.max_e) <= SERIES_MIN_POINTS and res.block > 1
    sim = Simulation(topo, gains.Nominal(2.0), ["1"], np.full(50, 100.0), 0.01)
    full = run(sim, 20_000)
    assert full.block == 1 and len(full.max_e) == 20_001
    cut = np.arange(0, 20_001, res.block)
    np.testing.assert_array_equal(res.max_e, np.maximum.reduceat(full.max_e, cut))
    np.testing.assert_array_equal(res.min_e, np.minimum.reduceat(full.min_e, cut))
    np.testing.assert_array_equal(res.times, full.times[cut])


def test_source_change_pins_new_sources_and_reconverges() -> None:
    topo = compile_graph(line(10))
    sim = Simulation(topo, gains.Nominal(5.0), ["1"], np.arange(10.0), 0.05)
    res = run(sim, 800, [TimelineEvent(400, ("10",), None)])
    assert res.max_abs[399] < 1e-6
    assert res.max_e[400] > 1.0  # re-based on the new truth
    assert res.rec_x[-1][9] == 0.0
    np.testing.assert_allclose(res.rec_x[-1], 9.0 - np.arange(10.0), atol=1e-6)


def test_paper_ppt_setting_passes_its_checks() -> None:
    p = prepared({"protocol": {"kind": "ppt", "Ts": 4.0, "delta": 1e-4}, "run": {"duration": 70.0}})
    res = reference(p)
    cks = {c.name: c for c in checks.theorem_checks(res)}
    assert all(c.passed is not False for c in cks.values())
    assert cks["PPT bound after (D-1)Ts"].passed is True
    assert p.topo.n == 500 and p.truth.diameter > 5


def test_perturbed_nominal_stays_in_the_envelope() -> None:
    p = prepared(
        {
            "graph": {"n": 150, "width": 1.0, "height": 1.0, "radius": 0.2},
            "protocol": {"kind": "nominal", "eta": 20.0},
            "initial": {"kind": "uniform"},
            "perturbation": {"kind": "sinusoid", "low": 0.9, "high": 1.1},
            "run": {"duration": 30.0},
        }
    )
    res = reference(p)
    env = {c.name: c for c in checks.theorem_checks(res)}
    c = env["perturbed: steady |e| within weight envelope (segment 0)"]
    assert c.passed is True and 0 < c.measured < c.bound
    assert checks.u_inf(res) == pytest.approx(0.1 * float(np.max(res.topo.weight)))
