"""Reference simulator and truth benchmarks.

Per-step cost of the reference simulator against the bare floor, one
``np.minimum.reduceat`` pass over the same edge array, measured side by side
(interleaved repetitions, median of each) on the paper's 500-node graph and
on a 200,000-node RGG with about 2.5 million directed edges; target: step
≤ 2× floor on the large graph. Also the truth (x*, parents, layers, ζ)
against networkx's multi-source Dijkstra alone, and peak memory.
"""

from __future__ import annotations

import resource
import statistics
import time

import networkx as nx
import numpy as np

from bench._size import size
from dbmc import gains, graphs, truth
from dbmc.simulate import Simulation
from dbmc.topology import compile_graph

GRAPHS = {
    "paper 500-node RGG": dict(n=500, width=4.0, height=1.0, radius=0.25, seed=1),
    # Same radius, 400x the nodes and about 400x the area: mean degree ~12.
    size("200k-node RGG", "2k-node RGG"): size(
        dict(n=200_000, width=112.0, height=28.0, radius=0.25, seed=1, max_tries=40),
        dict(n=2_000, width=11.2, height=2.8, radius=0.25, seed=1, max_tries=40),
    ),
}
#: Steps timed per median, and medians per figure.
REPS, ROUNDS = size(400, 5), size(5, 1)


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def median_time(fn, repeat: int) -> float:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def measure(name: str, kw: dict) -> None:  # type: ignore[type-arg]
    g = graphs.random_geometric(**kw)
    topo = compile_graph(g)
    tr = truth.compute(topo, ("1",))
    x0 = tr.x_star + np.random.default_rng(0).uniform(0.0, 10.0, topo.n)
    sim = Simulation(topo, gains.PPT(4.0, 1e-4), ("1",), x0, 0.01)
    values = topo.weight + 1.0
    starts = topo.indptr[:-1].astype(np.intp)
    out = np.empty(topo.n)
    reps = REPS if topo.n < 10_000 else 20
    floors, steps = [], []
    for _ in range(ROUNDS):  # interleaved, so both see the same machine load
        floors.append(median_time(lambda: np.minimum.reduceat(values, starts, out=out), reps))
        steps.append(median_time(sim.step, reps))
    floor, step = statistics.median(floors), statistics.median(steps)
    t_truth = median_time(lambda: truth.compute(topo, ("1",)), 3)
    t_nx = median_time(lambda: nx.multi_source_dijkstra_path_length(g, {"1"}), 3)
    print(
        f"{name:<20} {topo.n:>8} {topo.n_slots:>9} {floor * 1e3:>9.3f} {step * 1e3:>9.3f} "
        f"{step / floor:>6.2f} {t_truth * 1e3:>9.1f} {t_nx * 1e3:>15.1f} {t_truth / t_nx:>6.2f} "
        f"{peak_mb():>8.0f}",
        flush=True,
    )


def main() -> None:
    print(
        f"{'graph':<20} {'n':>8} {'slots':>9} {'floor ms':>9} {'step ms':>9} {'ratio':>6} "
        f"{'truth ms':>9} {'nx dijkstra ms':>15} {'ratio':>6} {'peak MB':>8}"
    )
    for name, kw in GRAPHS.items():
        measure(name, kw)
    print(
        "ratio = reference step / floor (target <= 2 on the large graph); "
        "truth ratio = full truth / networkx Dijkstra distances alone; peak MB = process max RSS"
    )


if __name__ == "__main__":
    main()
