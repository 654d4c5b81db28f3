"""Truth quantities (docs/theory.md §1) on hand-built graphs with known answers, and
against networkx's multi-source Dijkstra on random graphs."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings

from dbmc import truth
from dbmc.topology import compile_graph
from tests.helpers import connected_graphs


def graph(edges: list[tuple[str, str, float]]) -> nx.Graph:
    g = nx.Graph()
    g.add_weighted_edges_from(edges)
    return g


def x_star(topo, tr) -> dict[str, float]:  # type: ignore[no-untyped-def]
    return {nid: float(tr.x_star[i]) for i, nid in enumerate(topo.ids)}


def test_two_sources_and_a_tie_between_two_true_parents() -> None:
    g = graph([("a", "b", 1.0), ("b", "c", 1.0), ("c", "d", 1.0), ("d", "e", 1.0)])
    topo = compile_graph(g)
    tr = truth.compute(topo, ("a", "e"))
    assert x_star(topo, tr) == {"a": 0.0, "b": 1.0, "c": 2.0, "d": 1.0, "e": 0.0}
    assert sorted(tr.parents(topo, "c")) == ["b", "d"]
    assert tr.parents(topo, "b") == ["a"]
    assert tr.parents(topo, "a") == []
    assert tr.diameter == 3
    assert [sorted(layer) for layer in tr.layers(topo)] == [["a", "e"], ["b", "d"], ["c"]]
    # c's neighbours are all true parents; b: x*_b / (x*_c + w_bc) = 1/3.
    assert tr.zeta == pytest.approx(1.0 / 3.0)
    assert tr.gain_window == (1.0, pytest.approx(3.0))


def test_longest_shortest_path_is_not_the_fewest_hop_path() -> None:
    # t is reached by s-t (one hop, 2.0) and s-u-t (two hops, 1.0 + 1.0): both
    # shortest, so t's longest true-parent chain s, u, t has 3 nodes.
    g = graph([("s", "t", 2.0), ("s", "u", 1.0), ("u", "t", 1.0), ("t", "v", 0.5)])
    topo = compile_graph(g)
    tr = truth.compute(topo, ("s",))
    assert x_star(topo, tr) == {"s": 0.0, "t": 2.0, "u": 1.0, "v": 2.5}
    assert sorted(tr.parents(topo, "t")) == ["s", "u"]
    assert tr.level[topo.index["t"]] == 2
    assert tr.level[topo.index["v"]] == 3
    assert tr.diameter == 4
    # u: neighbour t is not its parent: 1 / (2 + 1); t: v is not: 2 / (2.5 + 0.5).
    assert tr.zeta == pytest.approx(2.0 / 3.0)


def test_near_tie_is_not_a_tie() -> None:
    g = graph([("s", "t", 2.0 + 1e-9), ("s", "u", 1.0), ("u", "t", 1.0)])
    topo = compile_graph(g)
    tr = truth.compute(topo, ("s",))
    assert tr.parents(topo, "t") == ["u"]


def test_line_graph_diameter_is_n() -> None:
    from dbmc.graphs import line

    topo = compile_graph(line(50))
    tr = truth.compute(topo, ("1",))
    assert tr.diameter == 50
    assert tr.x_star[-1] == 49.0
    assert tr.zeta == pytest.approx(48.0 / 50.0)  # node 49: 48 / (49 + 1)


def test_zeta_undefined_when_every_neighbour_is_a_parent() -> None:
    topo = compile_graph(graph([("s", "a", 1.0)]))
    tr = truth.compute(topo, ("s",))
    assert tr.zeta is None
    assert tr.gain_window == (1.0, float("inf"))


@settings(max_examples=60, deadline=None)
@given(connected_graphs())
def test_truth_matches_networkx_and_definitions(case: tuple[nx.Graph, tuple[str, ...]]) -> None:
    g, sources = case
    topo = compile_graph(g)
    tr = truth.compute(topo, sources)
    ref = nx.multi_source_dijkstra_path_length(g, set(sources))
    np.testing.assert_allclose(tr.x_star, [ref[v] for v in topo.ids], rtol=0, atol=1e-12)
    # P(i) by definition; layers by the longest true-parent chain.
    level: dict[str, int] = {}
    for v in sorted(topo.ids, key=lambda v: ref[v]):
        par = [u for u in g[v] if v not in sources and abs(ref[u] + g[u][v]["weight"] - ref[v]) <= 1e-9]
        assert sorted(tr.parents(topo, v)) == sorted(par)
        level[v] = 0 if v in sources else 1 + max(level[u] for u in par)
    assert [level[v] for v in topo.ids] == tr.level.tolist()
    assert tr.diameter == 1 + max(level.values())
    ratios = [
        ref[v] / (ref[u] + g[u][v]["weight"])
        for v in topo.ids
        if v not in sources
        for u in g[v]
        if u not in tr.parents(topo, v)
    ]
    assert tr.zeta == (pytest.approx(max(ratios)) if ratios else None)
