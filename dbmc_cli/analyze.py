"""``dbmc analyze``: the truth quantities of a graph and source set."""

from __future__ import annotations

import argparse
import json
from typing import Any

from dbmc_cli import report
from dbmc_io import scenario_args


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "analyze",
        help="print x*, true parents, D(G), layers, zeta and the expISS window",
        description="Compute the ground truth of docs/theory.md §1 for a graph (or scenario) and sources.",
    )
    scenario_args.add_scenario_arguments(p)
    p.add_argument("--nodes", type=int, default=20, help="list at most this many nodes (default 20)")
    p.add_argument("--json", action="store_true", help="print everything as JSON")
    return p


def run(args: argparse.Namespace) -> int:
    p = scenario_args.load(args, run=False)
    tr, topo = p.truth, p.topo
    layers = tr.layers(topo)
    data = {
        "n": topo.n,
        "edges": topo.n_edges,
        "sources": list(tr.sources),
        "diameter": tr.diameter,
        "zeta": tr.zeta,
        "gain_window": list(tr.gain_window),
        "layer_sizes": [len(layer) for layer in layers],
        "nodes": [
            {
                "id": nid,
                "x_star": float(tr.x_star[i]),
                "parents": tr.parents(topo, nid),
                "layer": int(tr.level[i]),
            }
            for i, nid in enumerate(topo.ids)
        ],
    }
    if args.json:
        print(json.dumps(data, indent=2))
        return 0
    print(f"  n = {data['n']}, |E| = {data['edges']}, sources = {', '.join(tr.sources)}")
    print(f"  effective diameter D(G) = {tr.diameter}")
    z = "zeta undefined (no non-parent neighbours)" if tr.zeta is None else report.zeta_text(tr.zeta)
    print(f"  {z}; expISS gain window 1 < eta < 1 + {tr.gain_window[1] - 1.0:.3g}")
    print(f"  layer sizes |F_0..F_{tr.diameter - 1}| = {data['layer_sizes']}")
    print(f"  {'node':>10}  {'x*':>14}  {'layer':>5}  true parents")
    for row in data["nodes"][: args.nodes]:
        print(f"  {row['id']:>10}  {row['x_star']:>14.9g}  {row['layer']:>5}  {', '.join(row['parents'])}")
    if topo.n > args.nodes:
        print(f"  ... {topo.n - args.nodes} more (--nodes N or --json for all)")
    return 0
