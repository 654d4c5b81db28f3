"""Mesh benchmark: the 500-node lockstep swarm through one router
vs through the three-router line, in the same run.

Both arrangements use the same three network namespaces (``tests.netns``):
the orchestrator and router A in namespace A, two agent hosts.

- one router: both hosts in A, on router A;
- three routers: host h0 in B on router B, h1 in C on router C, routers B
  and C peered with A (a line), so every state between the hosts crosses
  three routers and two veth links, and every state to the orchestrator two.

Runs alternate (one, three, one, three, ...) so both see the same machine;
the figure is agent-rounds per second (n × rounds / time from start to the
last round), median of ``REPEAT``. Needs root for the namespaces; says why it
is skipped otherwise.
"""

from __future__ import annotations

import statistics

from bench._size import size
from tests import netns

REPEAT = size(3, 1)
FLAGS = ["--duration", size("5", "1"), "--set", "links.delay=1", "--no-record"]  # 500 rounds of Δ = 0.01
ARRANGEMENTS = {"one router (A)": {"h0": "A", "h1": "A"}, "three routers (B-A-C)": netns.SPREAD}


def main() -> None:
    reason = netns.unavailable()
    if reason:
        print(f"  skipped: network namespaces unavailable ({reason})")
        return
    rates: dict[str, list[float]] = {name: [] for name in ARRANGEMENTS}
    with netns.Mesh() as m:
        for rep in range(REPEAT):
            for i, (name, hosts) in enumerate(ARRANGEMENTS.items()):
                doc = m.swarm(f"bmesh{rep}x{i}", hosts, *FLAGS)
                s = doc["summary"]
                rates[name].append(s["n"] * s["rounds"] / doc["run_s"])
    print(f"  500-node PPT, lockstep, {FLAGS[1]} sim s, 2 hosts; median of {REPEAT} interleaved runs")
    base = statistics.median(rates["one router (A)"])
    for name, got in rates.items():
        mid = statistics.median(got)
        runs = ", ".join(f"{r:,.0f}" for r in got)
        print(f"    {name:<22} {mid:>9,.0f} agent-rounds/s  ({mid / base:.0%}; runs: {runs})")
