"""Property-based checks of docs/theory.md §4 on random connected graphs, with the
reference simulator and the checks that `dbmc simulate` reports."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbmc import checks, gains, truth
from dbmc.simulate import Simulation, run
from dbmc.topology import compile_graph
from tests.helpers import connected_graphs

pytestmark = pytest.mark.slow

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def simulate(g: nx.Graph, sources: tuple[str, ...], gain: gains.Gain, x0: np.ndarray, dt: float, T: float):  # type: ignore[no-untyped-def]
    topo = compile_graph(g)
    tr = truth.compute(topo, sources)
    sim = Simulation(topo, gain, sources, x0(tr.x_star) if callable(x0) else x0, dt)
    return tr, run(sim, round(T / dt))


def overestimates(seed: int, a: float = 10.0):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    return lambda xs: xs + rng.uniform(0.0, a, len(xs))


@SETTINGS
@given(connected_graphs(), st.integers(0, 2**31), st.sampled_from([0.01, 0.05, 0.2]))
def test_ppt_bound_monotone_and_overestimates(case, seed: int, dt: float) -> None:  # type: ignore[no-untyped-def]
    g, sources = case
    delta, ts = 1e-3, 1.0
    tr, res = simulate(g, sources, gains.PPT(ts, delta), overestimates(seed), dt, ts * 16)
    scale = max(1.0, float(np.max(np.abs(res.x0))))
    assert np.all(np.diff(res.v_plus) <= 1e-12 * scale)
    assert np.all(np.diff(res.v_minus) <= 1e-12 * scale)
    assert np.all(res.min_e >= -1e-12 * scale), "overestimates must stay overestimates"
    bound = checks.ppt_bound(tr.diameter, delta, float(res.max_e[0]))
    k0 = round((tr.diameter - 1) * ts / dt)
    assert np.all(res.max_abs[k0:] <= bound + 1e-12 * scale)
    by_check = {c.name: c for c in checks.theorem_checks(res)}
    assert by_check["PPT bound after (D-1)Ts"].passed


@SETTINGS
@given(connected_graphs(), st.integers(0, 2**31), st.integers(3, 6), st.sampled_from([0.5, 1.0, 5.0]))
def test_pt_exact_at_tbar(case, seed: int, h: int, gamma: float) -> None:  # type: ignore[no-untyped-def]
    g, sources = case
    tbar, dt = 1.0, 1e-3
    _, res = simulate(g, sources, gains.PT(tbar, h, gamma), overestimates(seed), dt, tbar + 0.1)
    k = round(tbar / dt)
    assert np.all(res.max_abs[k:] <= 1e-9)
    assert np.all(np.diff(res.v_plus) <= 1e-12 * max(1.0, float(np.max(res.x0))))


@SETTINGS
@given(connected_graphs(), st.integers(0, 2**31))
def test_nominal_converges_from_any_nonnegative_start(case, seed: int) -> None:  # type: ignore[no-untyped-def]
    g, sources = case
    x0 = np.random.default_rng(seed).uniform(0.0, 10.0, g.number_of_nodes())
    _, res = simulate(g, sources, gains.Nominal(2.0), x0, 0.05, 150.0)
    assert np.all(np.diff(res.v_plus) <= 1e-12 * 10)
    assert np.all(np.diff(res.v_minus) <= 1e-12 * 10)
    assert res.max_abs[-1] <= 1e-6


@SETTINGS
@given(connected_graphs(), st.integers(0, 2**31))
def test_absolute_variant_tolerates_negative_initial_states(case, seed: int) -> None:  # type: ignore[no-untyped-def]
    g, sources = case
    x0 = np.random.default_rng(seed).uniform(-10.0, 10.0, g.number_of_nodes())
    topo = compile_graph(g)
    sim = Simulation(topo, gains.Nominal(2.0), sources, x0, 0.05, absolute=True)
    res = run(sim, 3000)
    assert np.all(res.rec_x[-1] >= 0.0)
    assert res.max_abs[-1] <= 1e-6
