"""Link model semantics (delay, jitter, loss) and bounded perturbations."""

from __future__ import annotations

import numpy as np
import pytest

from dbmc import counter_rng
from dbmc.errors import DbmcError
from dbmc.graphs import random_geometric
from dbmc.links import DelayLine, LinkOverride, Links, build_links
from dbmc.perturb import Perturbation, PerturbationSpec
from dbmc.topology import compile_graph

TOPO = compile_graph(random_geometric(60, 1.0, 1.0, 0.3, seed=2))


def history_of(rounds: int, n: int) -> np.ndarray:
    """State of sender j at round r = 1000 r + j: every value names its origin."""
    return np.array([[1000.0 * r + j for j in range(n)] for r in range(rounds)])


def replay(links: Links, rounds: int) -> list[np.ndarray]:
    hist = history_of(rounds, TOPO.n)
    dl = DelayLine(links, TOPO.src)
    return [dl.advance(k, hist).copy() for k in range(rounds)]


def test_constant_delay_delivers_round_k_minus_d() -> None:
    views = replay(build_links(TOPO, delay=3), 10)
    for k, v in enumerate(views):
        if k < 3:
            assert np.all(np.isinf(v))
        else:
            assert np.array_equal(v, 1000.0 * (k - 3) + TOPO.src)


def test_per_link_override_delays_one_direction() -> None:
    a, b = TOPO.ids[TOPO.src[0]], TOPO.ids[TOPO.dst[0]]
    links = build_links(TOPO, delay=0, overrides=[LinkOverride(a, b, delay=2, both=False)])
    views = replay(links, 6)
    assert views[5][0] == 1000.0 * 3 + TOPO.src[0]
    assert views[5][1] == 1000.0 * 5 + TOPO.src[1]


def test_loss_keeps_the_last_delivered_state_and_is_seeded() -> None:
    links = build_links(TOPO, delay=1, loss=0.3, seed=5)
    views = replay(links, 40)
    rounds_held = np.array([(v - TOPO.src) / 1000.0 for v in views[1:]])
    rounds_held[~np.isfinite(rounds_held)] = -1
    lost = np.array([links.lost_at(r) for r in range(39)])
    assert 0.2 < lost.mean() < 0.4
    for k in range(1, 40):
        r = k - 1
        expect_new = ~lost[r]
        held = rounds_held[k - 1]
        assert np.all(held[expect_new] == r)
        prev = rounds_held[k - 2] if k >= 2 else np.full(TOPO.n_slots, -1.0)
        assert np.all(held[~expect_new] == prev[~expect_new])
    again = replay(build_links(TOPO, delay=1, loss=0.3, seed=5), 40)
    assert all(np.array_equal(a, b, equal_nan=True) for a, b in zip(views, again, strict=True))


def test_jitter_holds_the_newest_arrived_message() -> None:
    links = build_links(TOPO, delay=1, jitter=3, seed=9)
    views = replay(links, 30)
    d = np.array([links.delay_at(r) for r in range(30)])
    assert d.min() == 1 and d.max() == 4
    for k in range(30):
        arrived = [(r, d[r]) for r in range(k + 1)]
        for s in range(0, TOPO.n_slots, 7):
            rs = [r for r, dd in arrived if r + dd[s] <= k]
            expect = 1000.0 * max(rs) + TOPO.src[s] if rs else np.inf
            assert views[k][s] == expect


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"delay": -1}, "delay"), ({"loss": 1.0}, "probability"), ({"jitter": 1.5}, "whole number")],
)
def test_bad_link_parameters(kwargs: dict, message: str) -> None:  # type: ignore[type-arg]
    with pytest.raises(DbmcError, match=message):
        build_links(TOPO, **kwargs)


def test_override_of_a_missing_edge_is_an_error() -> None:
    with pytest.raises(DbmcError, match="no node 'nope'"):
        build_links(TOPO, overrides=[LinkOverride("nope", "1", delay=1)])


@pytest.mark.parametrize("kind", ["sinusoid", "piecewise"])
def test_perturbations_are_bounded_asymmetric_seeded_and_subsettable(kind: str) -> None:
    spec = PerturbationSpec(kind, low=0.8, high=1.2, period_min=2.0, period_max=9.0, hold=0.7, seed=4)
    p = Perturbation(spec, TOPO.weight, TOPO.link_keys)
    ws = np.array([p.weights(t).copy() for t in np.linspace(0, 30, 301)])
    assert np.all(ws >= 0.8 * TOPO.weight - 1e-15) and np.all(ws <= 1.2 * TOPO.weight + 1e-15)
    assert ws.min(axis=0).min() < 0.85 * TOPO.weight.max()
    # Slot j->i and slot i->j of one edge differ.
    rev = {(int(s), int(d)): k for k, (s, d) in enumerate(zip(TOPO.src, TOPO.dst, strict=True))}
    back = np.array([rev[(int(d), int(s))] for s, d in zip(TOPO.src, TOPO.dst, strict=True)])
    assert np.mean(np.abs(ws[:, back] - ws) > 1e-9) > 0.9
    sub = np.arange(5, TOPO.n_slots, 3)
    q = Perturbation(spec, TOPO.weight[sub], TOPO.link_keys[sub])
    assert np.array_equal(q.weights(12.3), p.weights(12.3)[sub])
    other = Perturbation(PerturbationSpec(kind, 0.8, 1.2, 2.0, 9.0, 0.7, seed=5), TOPO.weight, TOPO.link_keys)
    assert not np.array_equal(other.weights(12.3), p.weights(12.3))


def test_sinusoid_is_continuous_and_piecewise_is_constant_on_holds() -> None:
    sin = Perturbation(PerturbationSpec("sinusoid", 0.9, 1.1, 5.0, 50.0), TOPO.weight, TOPO.link_keys)
    a, b = sin.weights(3.0).copy(), sin.weights(3.0 + 1e-6).copy()
    assert np.max(np.abs(a - b)) < 1e-6
    pw = Perturbation(PerturbationSpec("piecewise", 0.9, 1.1, hold=1.0), TOPO.weight, TOPO.link_keys)
    assert np.array_equal(pw.weights(2.1).copy(), pw.weights(2.9))
    assert not np.array_equal(pw.weights(2.9).copy(), pw.weights(3.1))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"kind": "wobble"},
        {"kind": "sinusoid", "low": 0.0, "high": 1.1},
        {"kind": "sinusoid", "low": 1.2, "high": 1.1},
        {"kind": "piecewise", "low": 0.9, "high": 1.1, "hold": 0.0},
    ],
)
def test_bad_perturbations(kwargs: dict) -> None:  # type: ignore[type-arg]
    with pytest.raises(DbmcError):
        PerturbationSpec(**kwargs)


def test_counter_rng_is_uniform_and_keyed() -> None:
    keys = TOPO.link_keys
    u = np.concatenate([counter_rng.uniform(1, keys, r, 1) for r in range(200)])
    assert u.min() >= 0.0 and u.max() < 1.0 and abs(u.mean() - 0.5) < 0.01
    assert not np.array_equal(counter_rng.uniform(1, keys, 0, 1), counter_rng.uniform(1, keys, 0, 2))
