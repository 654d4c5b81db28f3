"""Graph builders for the paper's scenarios and parsers for user graph files.

Every graph is an undirected ``networkx.Graph`` whose nodes are strings (the
ids exactly as the user wrote them, or "1".."n" for the builders), whose edges
carry a positive float ``weight`` and whose nodes may carry ``pos = (x, y)``.
Parsers take the file's *text*; reading the file is the caller's business.
"""

from __future__ import annotations

import io
import json
import math
import re
from collections.abc import Iterable

import networkx as nx
import numpy as np
from scipy.spatial import cKDTree

from dbmc.errors import DbmcError

#: Node ids become Zenoh key chunks (``dbmc/<run>/state/<host>/<node>``).
NODE_ID_PATTERN = re.compile(r"^[A-Za-z0-9_.\-:@+=]+$")


def random_geometric(
    n: int,
    width: float = 4.0,
    height: float = 1.0,
    radius: float = 0.25,
    seed: int = 0,
    max_tries: int = 100,
) -> nx.Graph:
    """Random geometric graph: ``n`` nodes uniform in a ``width`` x ``height``
    field, an edge between nodes closer than ``radius``, weight = distance.

    Positions are re-drawn (from one seeded stream) until the graph is
    connected, at most ``max_tries`` times. O(n + |E|) per try (k-d tree).
    """
    if n < 2:
        raise DbmcError(f"random geometric graph needs n >= 2 nodes, got n={n}")
    if width <= 0 or height <= 0 or radius <= 0:
        raise DbmcError(
            f"random geometric graph needs width, height, radius > 0, "
            f"got width={width}, height={height}, radius={radius}"
        )
    rng = np.random.default_rng(seed)
    for _ in range(max_tries):
        pos = rng.uniform(0.0, 1.0, size=(n, 2)) * np.array([width, height])
        pairs = cKDTree(pos).query_pairs(radius, output_type="ndarray")
        if len(pairs) < n - 1:
            continue
        u, v = pairs[:, 0], pairs[:, 1]
        w = np.linalg.norm(pos[u] - pos[v], axis=1)
        ids = [str(i + 1) for i in range(n)]
        g = nx.Graph()
        g.add_nodes_from((ids[i], {"pos": (float(pos[i, 0]), float(pos[i, 1]))}) for i in range(n))
        g.add_weighted_edges_from(
            (ids[a], ids[b], float(c)) for a, b, c in zip(u.tolist(), v.tolist(), w.tolist(), strict=True)
        )
        if nx.is_connected(g):
            return g
    raise DbmcError(
        f"no connected random geometric graph with n={n}, field {width}x{height}, "
        f"radius {radius} in {max_tries} tries (seed {seed}); raise the radius or n, "
        f"or allow more tries"
    )


def line(n: int, spacing: float = 1.0) -> nx.Graph:
    """Path graph "1" - "2" - ... - "n" with equal weights ``spacing``;
    the paper puts the source at "1"."""
    if n < 2:
        raise DbmcError(f"line graph needs n >= 2 nodes, got n={n}")
    g = nx.Graph()
    g.add_nodes_from((str(i + 1), {"pos": (i * spacing, 0.0)}) for i in range(n))
    g.add_weighted_edges_from((str(i + 1), str(i + 2), float(spacing)) for i in range(n - 1))
    return g


def grid(rows: int, cols: int, spacing: float = 1.0) -> nx.Graph:
    """4-neighbour grid, nodes "1".."rows*cols" row by row, weights ``spacing``."""
    if rows < 1 or cols < 1 or rows * cols < 2:
        raise DbmcError(f"grid needs at least 2 nodes, got {rows}x{cols}")
    g = nx.Graph()

    def nid(r: int, c: int) -> str:
        return str(r * cols + c + 1)

    for r in range(rows):
        for c in range(cols):
            g.add_node(nid(r, c), pos=(c * spacing, r * spacing))
            if c + 1 < cols:
                g.add_edge(nid(r, c), nid(r, c + 1), weight=float(spacing))
            if r + 1 < rows:
                g.add_edge(nid(r, c), nid(r + 1, c), weight=float(spacing))
    return g


def _number(value: object, where: str, what: str = "weight") -> float:
    """A number as written: booleans and nulls are not numbers (``float(True)`` is 1.0)."""
    if isinstance(value, bool) or value is None:
        raise DbmcError(f"{where}: {what} {value!r} is not a number; give a number")
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise DbmcError(f"{where}: {what} {value!r} is not a number; give a number") from None


def _position(value: object, where: str) -> tuple[float, float]:
    """A node position (x, y): two finite numbers."""
    if not isinstance(value, list | tuple) or len(value) < 2:
        raise DbmcError(f"{where}: position {value!r} must be a list [x, y] of two numbers")
    x, y = (_number(v, where, "position coordinate") for v in value[:2])
    if not (math.isfinite(x) and math.isfinite(y)):
        raise DbmcError(f"{where}: position {value!r} must be finite numbers")
    return x, y


def build(
    nodes: Iterable[str],
    edges: Iterable[tuple[str, str, float, str]],
    pos: dict[str, tuple[float, float]] | None = None,
) -> nx.Graph:
    """Build and check a graph from node ids and ``(u, v, weight, where)`` edges,
    ``where`` naming the edge's place in the input for error messages.

    Rejects self-loops, weights that are not finite and > 0, duplicate
    edges with different weights (an exact duplicate is accepted once; u->v
    and v->u of a directed file are one undirected edge, so they must agree),
    and weights whose sum overflows (a path length could be infinite).
    """
    g = nx.Graph()
    total = 0.0
    written: dict[tuple[str, str], tuple[str, str]] = {}  # edge -> the direction it was first given in
    for node in nodes:
        g.add_node(check_node_id(node))
    for u, v, w, where in edges:
        u, v = check_node_id(u), check_node_id(v)
        if u == v:
            raise DbmcError(f"{where}: self-loop on node {u!r}; remove the edge {u!r}-{u!r}")
        if not math.isfinite(w):
            raise DbmcError(f"{where}: edge {u!r}-{v!r} has weight {w}; weights must be finite and > 0")
        if w <= 0:
            raise DbmcError(f"{where}: edge {u!r}-{v!r} has weight {w}; weights must be > 0")
        if g.has_edge(u, v):
            old = g.edges[u, v]["weight"]
            if old != w:
                if written[min(u, v), max(u, v)] == (v, u):
                    raise DbmcError(
                        f"{where}: duplicate edge {u!r}-{v!r} with weights {old} and {w} (reciprocal "
                        f"directions); DBMC's graph is undirected: give both directions one weight"
                    )
                raise DbmcError(f"{where}: duplicate edge {u!r}-{v!r} with weights {old} and {w}; keep one")
            continue
        total += w
        if math.isinf(total):
            raise DbmcError(
                f"{where}: edge {u!r}-{v!r} (weight {w}) makes the weights add up past the largest "
                f"float, so path lengths could be infinite; scale the weights down"
            )
        g.add_edge(u, v, weight=float(w))
        written[min(u, v), max(u, v)] = (u, v)
    for node, p in (pos or {}).items():
        if node in g:
            g.nodes[node]["pos"] = (float(p[0]), float(p[1]))
    return g


def check_node_id(node: object) -> str:
    """Node ids are used as Zenoh key chunks, so they are non-empty strings
    without '/', '*', '$', '?', '#' or spaces."""
    s = str(node)
    if not NODE_ID_PATTERN.match(s):
        raise DbmcError(
            f"node id {s!r} cannot be used: ids may contain letters, digits and _ . - : @ + = "
            f"only (they become Zenoh key chunks); rename the node"
        )
    return s


def parse_edgelist(text: str, name: str = "edge list") -> nx.Graph:
    """Weighted edge list: one edge ``u v weight`` a line (spaces, tabs or
    commas), '#' starts a comment; a line with a single id declares a node."""
    nodes: list[str] = []
    edges: list[tuple[str, str, float, str]] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        body = raw.split("#", 1)[0].strip()
        if not body:
            continue
        parts = [p for p in re.split(r"[,\s]+", body) if p]
        where = f"{name}, line {lineno}"
        if len(parts) == 1:
            nodes.append(parts[0])
        elif len(parts) == 3:
            u, v, w = parts
            nodes += [u, v]
            edges.append((u, v, _number(w, where), where))
        else:
            raise DbmcError(
                f"{where}: expected 'u v weight', got {raw.strip()!r}; "
                f"every edge needs two node ids and a weight"
            )
    return build(dict.fromkeys(nodes), edges)


def parse_graphml(text: str, name: str = "GraphML") -> nx.Graph:
    """GraphML with a ``weight`` edge attribute (``d0``-style keys resolved by
    networkx); node attributes ``x`` and ``y`` become positions."""
    try:
        mg = nx.read_graphml(io.BytesIO(text.encode()), force_multigraph=True)
    except Exception as exc:  # networkx raises several types for bad XML
        raise DbmcError(f"{name}: not a readable GraphML file ({exc})") from None
    # A directed file's u->v and v->u are one undirected edge: both go to
    # ``build``, which checks their weights agree (converting to an undirected
    # multigraph first kept only one of them).
    edges = []
    for k, (u, v, data) in enumerate(mg.edges(data=True)):
        where = f"{name}, edge {k + 1} ({u}-{v})"
        if "weight" not in data:
            raise DbmcError(f"{where}: no 'weight' attribute; every edge needs a positive weight")
        edges.append((str(u), str(v), _number(data["weight"], where), where))
    pos = {
        str(n): _position([d["x"], d["y"]], f"{name}, node {n!r}")
        for n, d in mg.nodes(data=True)
        if "x" in d and "y" in d
    }
    return build([str(n) for n in mg.nodes], edges, pos)


def parse_node_link(text: str, name: str = "node-link JSON") -> nx.Graph:
    """networkx node-link JSON: ``nodes`` (with ``id``, optional ``pos`` or
    ``x``/``y``) and ``links`` or ``edges`` (``source``, ``target``, ``weight``)."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DbmcError(f"{name}: not valid JSON ({exc})") from None
    if not isinstance(data, dict) or "nodes" not in data:
        raise DbmcError(f"{name}: expected an object with 'nodes' and 'links' (networkx node-link)")
    field = "links" if "links" in data else "edges"
    links = data.get(field, [])
    for key, value in (("nodes", data["nodes"]), (field, links)):
        if not isinstance(value, list):
            raise DbmcError(f"{name}: '{key}' must be a list, got {type(value).__name__}")
    nodes, pos = [], {}
    for k, nd in enumerate(data["nodes"]):
        where = f"{name}, node {k + 1}"
        if not isinstance(nd, dict) or "id" not in nd:
            raise DbmcError(f"{where} has no 'id'")
        if not isinstance(nd["id"], str | int) or isinstance(nd["id"], bool):
            raise DbmcError(f"{where}: id {nd['id']!r} must be a string or a whole number")
        nid = str(nd["id"])
        nodes.append(nid)
        if "pos" in nd:
            pos[nid] = _position(nd["pos"], where)
        elif "x" in nd and "y" in nd:
            pos[nid] = _position([nd["x"], nd["y"]], where)
    declared = set(nodes)
    edges = []
    for k, lk in enumerate(links):
        where = f"{name}, {field[:-1]} {k + 1}"
        if not isinstance(lk, dict) or "source" not in lk or "target" not in lk:
            raise DbmcError(f"{where}: needs 'source' and 'target'")
        if "weight" not in lk:
            raise DbmcError(f"{where}: no 'weight'; every edge needs a positive weight")
        for end in ("source", "target"):
            if str(lk[end]) not in declared:
                raise DbmcError(f"{where}: {end} {lk[end]!r} is not in 'nodes'; declare it or fix the id")
        edges.append((str(lk["source"]), str(lk["target"]), _number(lk["weight"], where), where))
    return build(nodes, edges, pos)


PARSERS = {
    ".graphml": parse_graphml,
    ".xml": parse_graphml,
    ".json": parse_node_link,
    ".txt": parse_edgelist,
    ".edges": parse_edgelist,
    ".edgelist": parse_edgelist,
    ".csv": parse_edgelist,
    ".tsv": parse_edgelist,
}


def parse(text: str, suffix: str, name: str) -> nx.Graph:
    """Parse graph text by file suffix (see ``PARSERS``)."""
    parser = PARSERS.get(suffix.lower())
    if parser is None:
        raise DbmcError(f"{name}: unknown graph format {suffix!r}; use one of {', '.join(sorted(PARSERS))}")
    return parser(text, name)


def check_sources(g: nx.Graph, sources: Iterable[str]) -> tuple[str, ...]:
    """Check Assumption 1 (connected, sources non-empty and not all nodes,
    every source a node) and return the sources as a tuple in graph order."""
    src = [str(s) for s in sources]
    if not src:
        raise DbmcError("the source set is empty; name at least one source node (e.g. --sources 1)")
    unknown = [s for s in src if s not in g]
    if unknown:
        sample = ", ".join(list(map(str, g.nodes))[:5])
        raise DbmcError(
            f"unknown source id(s) {', '.join(map(repr, unknown))}; the graph's nodes are {sample}, ..."
        )
    chosen = set(src)
    if len(chosen) >= g.number_of_nodes():
        raise DbmcError("every node is a source, so there is nothing to compute; leave at least one node out")
    if not nx.is_connected(g):
        reach = set().union(*(nx.node_connected_component(g, s) for s in chosen))
        lost = [n for n in g.nodes if n not in reach]
        comps = nx.number_connected_components(g)
        if lost:
            shown = ", ".join(map(repr, lost[:10])) + (" ..." if len(lost) > 10 else "")
            raise DbmcError(
                f"the graph is not connected ({comps} components): {len(lost)} node(s) cannot "
                f"reach a source: {shown}; add edges or a source in their component"
            )
        raise DbmcError(
            f"the graph is not connected ({comps} components); DBMC assumes a connected graph: "
            f"add edges between the components"
        )
    return tuple(n for n in g.nodes if n in chosen)
