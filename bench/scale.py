"""Scale measurements for docs/scale.md:
``python -m bench scale [N ...]`` (default 500, 2,000, 8,000, 32,000).

Each size is the paper's PPT experiment at the paper's density (an RGG of
4 km × 1 km per 500 nodes, edges within 0.25 km), lockstep, link delay 1,
recorded, across the three-namespace line of ``tests.netns``: the
orchestrator, the recorder and router A in A, agent host h0 in B on router B,
h1 in C on router C. Every figure is per round and *marginal*: the size runs
twice, for R1 and R2 rounds, and the difference is divided by R2 - R1, so
start-up (declarations, liveliness tokens, config) cancels out. One mesh
serves every size, after a discarded warm-up run: the first run on fresh
routers moved megabytes more at start-up than later ones (measured here: 3.1
against 0.13 MB over A -> B for the same 10-round run), which swamped the
difference.

- states/round: published (n); deliveries/round: samples handed to hosts
  (own and remote), collector and recorder; remote: those that crossed routers;
- wire bytes/round: both directions of both veth links (what machines exchange);
- router bytes/round: what each router sends and receives (its veth links and
  its clients on its namespace's loopback);
- host CPU per agent-round (both hosts' process CPU); recorder bytes per state
  (MCAP growth).

Needs root for the namespaces; says why it is skipped otherwise.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from bench._size import size
from tests import netns

SIZES = size((500, 2000, 8000, 32000), (100,))
DT = 0.01


def rounds_for(n: int) -> tuple[int, int]:
    """R1 < R2 for size n: the work grows with n, so fewer rounds at large n."""
    return (20, 220) if n <= 500 else (10, 70) if n <= 2000 else (5, 25) if n <= 8000 else (2, 5)


def counters(m: netns.Mesh) -> dict[str, int]:
    """Byte counters of every link and loopback of the mesh."""
    lo = {ns: netns.lo_bytes(m, ns) for ns in "ABC"}
    ab, ba = m.tx_bytes("A", "B"), m.tx_bytes("B", "A")
    ac, ca = m.tx_bytes("A", "C"), m.tx_bytes("C", "A")
    return {
        "wire": ab + ba + ac + ca,
        "router A": lo["A"] + ab + ba + ac + ca,
        "router B": lo["B"] + ab + ba,
        "router C": lo["C"] + ac + ca,
    }


def one(m: netns.Mesh, n: int, rounds: int, out: Path) -> dict[str, Any]:
    """One recorded run of ``rounds`` rounds at size n, and its counts."""
    flags = [
        *("--set", f"graph.n={n}", "--set", f"graph.width={4.0 * n / 500}", "--set", "graph.max_tries=1000"),
        *("--set", "links.delay=1", "--dt", str(DT), "--duration", str(rounds * DT)),
        *("--record", str(out), "--startup-timeout", "1500"),
    ]
    before = counters(m)
    doc = m.swarm(f"scale{n}r{rounds}", netns.SPREAD, *flags, timeout=2400)
    after = counters(m)
    hosts = doc["hosts"].values()
    return {
        **{k: after[k] - before[k] for k in after},
        "sent": sum(h["sent"] for h in hosts),
        "delivered": sum(h["received"] for h in hosts) + 2 * sum(h["sent"] for h in hosts),
        "remote": sum(h["received_remote"] for h in hosts),
        "cpu_s": sum(h["cpu_s"] for h in hosts),
        "mcap": out.stat().st_size,
        "run_s": doc["run_s"],
        "edges": doc["summary"]["edges"],
    }


def measure(m: netns.Mesh, n: int, tmp: Path) -> dict[str, float]:
    r1, r2 = rounds_for(n)
    a = one(m, n, r1, tmp / f"{n}a.mcap")
    b = one(m, n, r2, tmp / f"{n}b.mcap")
    d = {k: (b[k] - a[k]) / (r2 - r1) for k in a}
    return {
        "n": n,
        "edges": a["edges"],
        "states": d["sent"],
        "delivered": d["delivered"],
        "remote": d["remote"],
        "wire": d["wire"],
        "router A": d["router A"],
        "router B": d["router B"],
        "router C": d["router C"],
        "cpu_us": d["cpu_s"] / n * 1e6,
        "mcap_b": d["mcap"] / n,
        "ms_round": d["run_s"] * 1e3,
    }


HEAD = (
    ("n", "{:,.0f}"),
    ("edges", "{:,.0f}"),
    ("states", "{:,.0f}"),
    ("delivered", "{:,.0f}"),
    ("remote", "{:,.0f}"),
    ("wire", "{:,.0f}"),
    ("router A", "{:,.0f}"),
    ("router B", "{:,.0f}"),
    ("router C", "{:,.0f}"),
    ("cpu_us", "{:.1f}"),
    ("mcap_b", "{:.1f}"),
    ("ms_round", "{:.1f}"),
)


def growth(rows: list[dict[str, float]]) -> str:
    """The exponent b of each column ~ n^b (least squares on log-log), where all are positive."""
    n = np.log([r["n"] for r in rows])
    out = []
    for h, _ in HEAD[1:]:
        col = np.array([r[h] for r in rows], dtype=float)
        if np.all(col > 0):
            out.append(f"{h} n^{np.polyfit(n, np.log(col), 1)[0]:.2f}")
    return ", ".join(out)


def main(argv: list[str] | None = None) -> None:
    reason = netns.unavailable()
    if reason:
        print(f"  skipped: network namespaces unavailable ({reason})")
        return
    sizes = [int(a) for a in argv] if argv else list(SIZES)
    print("  per round (marginal); bytes on the wire = both veth links, both ways; cpu_us = host CPU")
    print("  per agent-round; mcap_b = recorder bytes per state; ms_round = wall per round (2 hosts)")
    print("  | " + " | ".join(h for h, _ in HEAD) + " |")
    print("  |" + "---|" * len(HEAD))
    with tempfile.TemporaryDirectory() as tmp, netns.Mesh() as m:
        one(m, 500, 5, Path(tmp) / "warm-up.mcap")
        rows = []
        for n in sizes:
            rows.append(measure(m, n, Path(tmp)))
            print("  | " + " | ".join(f.format(rows[-1][h]) for h, f in HEAD) + " |", flush=True)
    if len(rows) > 1:
        print(f"  growth with n: {growth(rows)}")


if __name__ == "__main__":
    main(sys.argv[1:])
