"""Graph builders and file parsers: ids preserved, errors name the problem."""

from __future__ import annotations

import io
import json

import networkx as nx
import pytest

from dbmc import graphs
from dbmc.errors import DbmcError


def test_random_geometric_graph_is_connected_seeded_and_weighted_by_distance() -> None:
    a = graphs.random_geometric(300, 4.0, 1.0, 0.25, seed=3)
    b = graphs.random_geometric(300, 4.0, 1.0, 0.25, seed=3)
    c = graphs.random_geometric(300, 4.0, 1.0, 0.25, seed=4)
    assert nx.is_connected(a)
    assert sorted(a.edges(data="weight")) == sorted(b.edges(data="weight"))
    assert sorted(a.edges) != sorted(c.edges)
    for u, v, w in a.edges(data="weight"):
        (x1, y1), (x2, y2) = a.nodes[u]["pos"], a.nodes[v]["pos"]
        assert w == pytest.approx(((x1 - x2) ** 2 + (y1 - y2) ** 2) ** 0.5)
        assert w <= 0.25
    for _, (x, y) in a.nodes(data="pos"):
        assert 0 <= x <= 4.0 and 0 <= y <= 1.0
    assert list(a.nodes)[:3] == ["1", "2", "3"]


def test_random_geometric_graph_gives_up_with_a_clear_error() -> None:
    with pytest.raises(DbmcError, match=r"no connected random geometric graph.*raise the radius"):
        graphs.random_geometric(200, 10.0, 10.0, 0.05, seed=0, max_tries=3)


def test_line_and_grid() -> None:
    g = graphs.line(5)
    assert list(g.edges) == [("1", "2"), ("2", "3"), ("3", "4"), ("4", "5")]
    h = graphs.grid(3, 4)
    assert h.number_of_nodes() == 12 and h.number_of_edges() == 3 * 3 + 2 * 4


def sample() -> nx.Graph:
    g = nx.Graph()
    g.add_node("alpha", x=0.0, y=1.0)
    g.add_node("n-2", x=1.0, y=1.0)
    g.add_node("007", x=2.0, y=0.0)
    g.add_edge("alpha", "n-2", weight=1.5)
    g.add_edge("n-2", "007", weight=0.25)
    return g


def test_graphml_keeps_ids_weights_and_positions() -> None:
    buf = io.BytesIO()
    nx.write_graphml(sample(), buf)
    g = graphs.parse(buf.getvalue().decode(), ".graphml", "g.graphml")
    assert list(g.nodes) == ["alpha", "n-2", "007"]
    assert g.edges["alpha", "n-2"]["weight"] == 1.5
    assert g.nodes["007"]["pos"] == (2.0, 0.0)


def test_node_link_json_keeps_ids() -> None:
    data = nx.node_link_data(sample(), edges="links")
    g = graphs.parse(json.dumps(data), ".json", "g.json")
    assert list(g.nodes) == ["alpha", "n-2", "007"]
    assert g.edges["n-2", "007"]["weight"] == 0.25


def test_edge_list_with_comments_and_commas() -> None:
    g = graphs.parse("# a graph\n a b 1.0\nb,c,2\n\nlonely  # an isolated node\n", ".txt", "g.txt")
    assert list(g.nodes) == ["a", "b", "c", "lonely"]
    assert g.edges["b", "c"]["weight"] == 2.0


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("a b 1\nb b 1\n", "line 2: self-loop on node 'b'"),
        ("a b 0\n", "line 1: edge 'a'-'b' has weight 0.0; weights must be > 0"),
        ("a b -1\n", "weights must be > 0"),
        ("a b nan\n", "weight nan; weights must be finite"),
        ("a b inf\n", "weight inf; weights must be finite"),
        ("a b 1\nb a 2\n", "line 2: duplicate edge 'b'-'a' with weights 1.0 and 2.0"),
        ("a b heavy\n", "weight 'heavy' is not a number"),
        ("a b 1 2\n", "line 1: expected 'u v weight'"),
        ("a/b c 1\n", "node id 'a/b' cannot be used"),
    ],
)
def test_bad_edge_lists(text: str, message: str) -> None:
    with pytest.raises(DbmcError, match=message.replace("(", r"\(").replace(")", r"\)")):
        graphs.parse(text, ".txt", "g.txt")


def test_exact_duplicate_edge_is_accepted_once() -> None:
    g = graphs.parse("a b 1\nb a 1\n", ".txt", "g.txt")
    assert g.number_of_edges() == 1


def test_unknown_format_and_broken_files() -> None:
    with pytest.raises(DbmcError, match=r"unknown graph format '\.xyz'"):
        graphs.parse("", ".xyz", "g.xyz")
    with pytest.raises(DbmcError, match="not a readable GraphML"):
        graphs.parse("<graphml", ".graphml", "g.graphml")
    with pytest.raises(DbmcError, match=r"not valid JSON"):
        graphs.parse("{", ".json", "g.json")
    with pytest.raises(DbmcError, match="no 'weight'"):
        graphs.parse('{"nodes": [{"id": 1}, {"id": 2}], "links": [{"source": 1, "target": 2}]}', ".json", "g")


@pytest.mark.parametrize(
    ("sources", "message"),
    [
        ([], "the source set is empty"),
        (["zz"], "unknown source id\\(s\\) 'zz'"),
        (["a", "b", "c", "d"], "every node is a source"),
    ],
)
def test_source_set_errors(sources: list[str], message: str) -> None:
    g = graphs.parse("a b 1\nb c 1\nc d 1\n", ".txt", "g.txt")
    with pytest.raises(DbmcError, match=message):
        graphs.check_sources(g, sources)


def test_disconnected_graph_names_the_nodes_that_cannot_reach_a_source() -> None:
    g = graphs.parse("a b 1\nc d 1\n", ".txt", "g.txt")
    with pytest.raises(DbmcError, match="2 node\\(s\\) cannot reach a source: 'c', 'd'"):
        graphs.check_sources(g, ["a"])
    with pytest.raises(DbmcError, match="not connected \\(2 components\\)"):
        graphs.check_sources(g, ["a", "c"])
