"""The ``recorder/topology`` message of a recording, and the run's graph from it.

The orchestrator's run description (``dbmc.messages.RunDescription``) holds
the node ids, the undirected edges ``(i, j, weight)`` and the positions; the
recorder writes them on ``recorder/topology`` as well, so a recording is
self-contained. ``dbmc info`` builds the graph from that topology and
never needs the scenario's files.
"""

from __future__ import annotations

from typing import Any

import networkx as nx

from dbmc import graphs
from dbmc.messages import RunDescription


def to_message(desc: RunDescription) -> dict[str, Any]:
    """The ``recorder/topology`` message: the description's topology."""
    obj = desc.to_obj()
    return {k: obj[k] for k in ("ids", "edges", "positions")}


def from_message(msg: dict[str, Any]) -> nx.Graph:
    """The graph of a ``recorder/topology`` message (compiles to the run's Topology)."""
    ids = [str(s) for s in msg["ids"]]
    edges = [
        (ids[int(i)], ids[int(j)], float(w), f"recorded edge {n}") for n, (i, j, w) in enumerate(msg["edges"])
    ]
    pos = msg.get("positions")
    return graphs.build(ids, edges, None if pos is None else dict(zip(ids, map(tuple, pos), strict=True)))
