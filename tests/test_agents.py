"""The agent set stepped without Zenoh (``agent.agents.AgentSet``): fed the
states the sets publish, it reproduces the reference simulator exactly."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from agent.agents import AgentSet
from dbmc import runconfig, scenario, wire
from dbmc.messages import HostSlice
from dbmc.runconfig import HostConfig
from dbmc.simulate import reference
from dbmc.topology import split
from tests.helpers import hosts_of, prepared


def agents_scenario(**links: Any) -> dict[str, Any]:
    """PPT on a 24-node RGG with these links, a perturbation and a source change."""
    return {
        "name": "agents-test",
        "seed": 4,
        "graph": {"kind": "rgg", "n": 24, "seed": 3, "width": 1.0, "height": 1.0, "radius": 0.4},
        "protocol": {"kind": "ppt", "Ts": 0.25},
        "links": links,
        "perturbation": {"kind": "sinusoid", "low": 0.9, "high": 1.1},
        "run": {"duration": 1.5, "dt": 0.01, "record_budget_mb": 100.0},
        "timeline": [{"t": 0.7, "sources": ["5"]}, {"t": 0.3, "perturbation": True}],
    }


def agent_sets(p: scenario.Prepared, groups: list[np.ndarray]) -> list[AgentSet]:
    """One set per group, from the slice the orchestrator would serve (through its encoding)."""
    truths = [runconfig.truth_message(0, p.scenario.run.dt, tuple(p.truth.sources), p.truth)]
    host_of = hosts_of(p, groups)
    slices = [runconfig.host_slice(p, "t", g.tolist(), truths, 1, host_of=host_of).encode() for g in groups]
    return [AgentSet(HostConfig.from_slice(HostSlice.decode(s))) for s in slices]


def run_swarm(p: scenario.Prepared, sets: list[AgentSet], seed: int) -> np.ndarray:
    """Lockstep without transport: every published state goes to every other
    set that listens to its sender, in publish order per sender; the sets step in
    a shuffled order whenever they are ready. Returns x by (round, node)."""
    rng = np.random.default_rng(seed)
    n, rounds = p.topo.n, p.rounds
    seen = np.full((rounds + 1, n), np.nan)
    col_of = [{s: c for c, s in enumerate(a.cfg.senders)} for a in sets]
    inbox: list[tuple[list[int], list[bytes]]] = [([], []) for _ in sets]

    def puts(a: AgentSet) -> list[tuple[int, Any]]:
        own = sets.index(a)  # a set keeps its own agents' states itself

        def put(node: str) -> Any:
            def deliver(buf: bytes) -> None:
                msg = wire.decode(bytes(buf))
                seen[msg.round, msg.node] = msg.x
                for j, cols in enumerate(col_of):
                    if j != own and node in cols:
                        inbox[j][0].append(cols[node])
                        inbox[j][1].append(bytes(buf))

            return deliver

        return [(i, put(nid)) for i, nid in enumerate(a.cfg.ids)]

    outs = [puts(a) for a in sets]
    for a, out in zip(sets, outs, strict=True):
        a.apply_events(0)
        a.publish(out)
    while any(a.k < rounds for a in sets):
        progressed = False
        for j in rng.permutation(len(sets)).tolist():
            a = sets[j]
            cols, datas = inbox[j]
            inbox[j] = ([], [])
            a.take(cols, datas)
            if a.k < rounds and a.ready():
                a.step_lockstep()
                a.publish(outs[j])
                progressed = True
        assert progressed or any(inbox[j][0] for j in range(len(sets))), "the sets wait for each other"
    return seen


@pytest.mark.slow
@pytest.mark.parametrize("hosts", [24, 3, 1], ids=["K=1", "3 sets", "one set"])
def test_agent_sets_reproduce_the_reference(hosts: int) -> None:
    p = prepared(agents_scenario(delay=2, jitter=2, loss=0.1))
    ref = reference(p)
    assert len(ref.rec_rounds) == p.rounds + 1
    sets = agent_sets(p, split(p.topo, hosts))
    assert len(sets) == hosts
    seen = run_swarm(p, sets, seed=hosts)
    assert np.array_equal(seen, ref.rec_x)
    assert sum(a.sent for a in sets) == p.topo.n * (p.rounds + 1)
    assert all(a.dropped.total() == 0 for a in sets)


def test_a_set_steps_only_once_every_sender_is_in() -> None:
    p = prepared(agents_scenario(delay=0))
    a = agent_sets(p, split(p.topo, 2))[0]
    states = [wire.encode(wire.State(int(node), 0, 0.0, 1.0, 0)) for node in a.cfg.sender_index]
    a.take(list(range(len(states) - 1)), states[:-1])
    assert not a.ready()
    a.take([len(states) - 1], states[-1:])
    assert a.ready()


def test_bad_payloads_are_dropped_and_counted() -> None:
    p = prepared(agents_scenario(delay=1))
    (a,) = agent_sets(p, split(p.topo, 1))
    node = int(a.cfg.sender_index[0])
    good = wire.encode(wire.State(node, 0, 0.0, 1.0, 0))
    a.take([0, 0, 0], [b"short", wire.encode(wire.State(node + 1, 1, 0.01, 1.0, 0)), good])
    a.take([0], [good])
    assert a.dropped["malformed"] == 1 and a.dropped["index_mismatch"] == 1
    assert a.dropped["out_of_sequence"] == 1
    assert a.used == 1 and a.received == 4
