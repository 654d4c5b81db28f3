"""Digests (``agent.digester``) combined by the orchestrator's collector
(``orchestrator.collector``) give the reference simulator's trajectory bit
for bit, whatever the interleaving of the hosts' digests; what a collector
must not believe is dropped and counted."""

from __future__ import annotations

from typing import Any

import numpy as np

from agent.digester import Digester
from dbmc import keys, runconfig, scenario
from dbmc.messages import Digest, HostSlice
from dbmc.result import Result
from dbmc.runconfig import HostConfig
from dbmc.simulate import Simulation, reference
from dbmc.topology import split
from dbmc.trajectory import Trajectory
from orchestrator.collector import DigestCollector
from orchestrator.swarm import truth_messages
from tests.helpers import hosts_of, prepared


def digests_scenario(budget_mb: float) -> dict[str, Any]:
    """PPT on a 30-node RGG with delays, a source change and this record budget."""
    return {
        "name": "digests-test",
        "seed": 4,
        "graph": {"kind": "rgg", "n": 30, "seed": 3, "width": 1.0, "height": 1.0, "radius": 0.4},
        "sources": ["1"],
        "protocol": {"kind": "ppt", "Ts": 0.25},
        "initial": {"kind": "overestimate"},
        "links": {"delay": 1, "jitter": 1},
        "run": {"duration": 1.0, "dt": 0.01, "record_budget_mb": budget_mb},
        "timeline": [{"t": 0.4, "sources": ["9"]}],
    }


def every_round(p: scenario.Prepared) -> np.ndarray:
    """(rounds + 1, n) states of the reference run, every round."""
    sc = p.scenario
    sim = Simulation(p.topo, p.gain, p.truth.sources, p.x0, sc.run.dt, p.links, sc.perturbation)
    out = np.empty((p.rounds + 1, p.topo.n))
    by_round = {e.round: e for e in p.events}
    for k in range(p.rounds + 1):
        if k in by_round and by_round[k].sources is not None:
            sim.set_sources(by_round[k].sources)
        out[k] = sim.x
        if k < p.rounds:
            sim.step()
    return out


def trajectory(p: scenario.Prepared) -> Trajectory:
    sc = p.scenario
    budget = sc.run.record_budget_mb * 1e6
    return Trajectory(p.topo, p.gain, sc.run.dt, p.truth.sources, p.rounds, p.events, budget)


def host_digests(p: scenario.Prepared, groups: list[np.ndarray], burst: int) -> dict[str, list[bytes]]:
    """Each host's digests, from the slice the orchestrator would serve."""
    traj = trajectory(p)
    truths = truth_messages(p, traj)
    xs = every_round(p)
    out: dict[str, list[bytes]] = {}
    host_of = hosts_of(p, groups)
    for h, g in enumerate(groups):
        sl = runconfig.host_slice(p, "t", g.tolist(), truths, traj.stride, host_of=host_of)
        dg = Digester(HostConfig.from_slice(HostSlice.decode(sl.encode())), f"h{h}")
        msgs = out[f"h{h}"] = []
        for k in range(p.rounds + 1):
            dg.add(k, xs[k, g])
            if dg.pending == burst or k == p.rounds:
                msgs.append(dg.take().encode())  # type: ignore[union-attr]
    return out


def collect(
    p: scenario.Prepared, groups: list[np.ndarray], digests: dict[str, list[bytes]], seed: int
) -> DigestCollector:
    """The digests fed to a collector, the hosts' streams interleaved at random."""
    col = DigestCollector({f"h{h}": g for h, g in enumerate(groups)}, trajectory(p), p.rounds, True)
    rng = np.random.default_rng(seed)
    queues = {h: list(m) for h, m in digests.items()}
    while any(queues.values()):
        h = rng.choice([h for h, q in queues.items() if q])
        col.add(keys.host("t", h, "digest"), queues[h].pop(0))
    return col


def assert_bitwise(got: Result, ref: Result) -> None:
    assert np.array_equal(got.rec_rounds, ref.rec_rounds)
    assert np.array_equal(got.rec_x, ref.rec_x)
    assert np.array_equal(got.max_e, ref.max_e) and np.array_equal(got.min_e, ref.min_e)
    assert np.array_equal(got.x0, ref.x0)
    assert [s.sources for s in got.segments] == [s.sources for s in ref.segments]


def test_combined_digests_are_the_reference_bit_for_bit() -> None:
    for budget_mb, burst in ((100.0, 7), (0.005, 1), (0.005, 32)):
        p = prepared(digests_scenario(budget_mb))
        groups = split(p.topo, 3)
        digests = host_digests(p, groups, burst)
        col = collect(p, groups, digests, seed=burst)
        assert col.done and not col.dropped and col.digests == sum(map(len, digests.values()))
        ref = reference(p)
        assert (len(ref.rec_rounds) < p.rounds) == (budget_mb < 1)  # the small budget samples
        assert_bitwise(col.traj.result(), ref)


def test_digests_it_must_not_believe_are_dropped_and_counted() -> None:
    p = prepared(digests_scenario(100.0))
    groups = split(p.topo, 2)
    digests = host_digests(p, groups, 10)
    col = DigestCollector({f"h{h}": g for h, g in enumerate(groups)}, trajectory(p), p.rounds, True)
    first = Digest.decode(digests["h0"][0])
    bad = {
        "malformed": (keys.host("t", "h0", "digest"), b"{}"),
        "unknown_host": (keys.host("t", "h7", "digest"), digests["h0"][0]),
        "host_mismatch": (keys.host("t", "h1", "digest"), digests["h0"][0]),
        "out_of_sequence": (  # past the run's last round
            keys.host("t", "h0", "digest"),
            Digest("h0", p.rounds, first.max_e, first.min_e, ()).encode(),
        ),
        "bad_samples": (
            keys.host("t", "h0", "digest"),
            Digest("h0", 0, first.max_e, first.min_e, first.samples[1:]).encode(),
        ),
    }
    for key, payload in bad.values():
        col.add(key, payload)
    assert dict(col.dropped) == dict.fromkeys(bad, 1)
    assert col.next == 0 and col.digests == 0
    # One after a missing one waits, and says which rounds to ask its host for again.
    col.add(keys.host("t", "h0", "digest"), digests["h0"][1])
    assert col.gaps() == {"h0": (0, len(first.max_e))} and col.digests == 0
    for h, msgs in digests.items():
        for m in msgs:
            col.add(keys.host("t", h, "digest"), m)
    assert col.done and not col.gaps()
    assert dict(col.dropped) == {**dict.fromkeys(bad, 1), "duplicate": 1}  # h0's second, given twice
    assert_bitwise(col.traj.result(), reference(p))


FAULTS = [
    {"t": 0.2, "kill": ["3", "4"]},
    {"t": 0.3, "freeze": ["7"]},
    {"t": 0.35, "cut": [["1", "2"]]},
    {"t": 0.5, "thaw": ["7"]},
    {"t": 0.6, "restart": ["3", "4"], "state": "uniform"},
    {"t": 0.7, "partition": [["1", "2", "5"], ["9", "10", "11"]]},
    {"t": 0.8, "heal_partition": True},
]


def faulty(n_groups: int) -> tuple[scenario.Prepared, list[np.ndarray]]:
    p = prepared(
        {
            "name": "digests-faults",
            "seed": 4,
            "graph": {"kind": "line", "n": 12},
            "sources": ["1"],
            "protocol": {"kind": "ppt", "Ts": 0.25},
            "initial": {"kind": "overestimate"},
            "links": {"delay": 1},
            "run": {"duration": 1.0, "dt": 0.01},
            "timeline": FAULTS,
        }
    )
    return p, split(p.topo, n_groups)


def states_with_faults(p: scenario.Prepared) -> np.ndarray:
    """(rounds + 1, n) states of the reference run with its faults, every round."""
    from dbmc.simulate import run

    sc = p.scenario
    sim = Simulation(
        p.topo, p.gain, p.truth.sources, p.x0, sc.run.dt, p.links, sc.perturbation, faults=p.faults
    )
    out = np.empty((p.rounds + 1, p.topo.n))
    step = sim.step

    def keep() -> None:
        out[k_of[0]] = sim.x
        k_of[0] += 1
        step()

    k_of = [0]
    sim.step = keep  # type: ignore[method-assign]
    run(sim, p.rounds)
    out[p.rounds] = sim.x
    return out


def test_digests_under_scheduled_faults_are_the_state_path_bit_for_bit() -> None:
    """The truth in force and the counted nodes of every fault segment (the
    rows of dbmc.digest.truth_rows) give, combined, the extremes, the
    unreachable growth and the summary of the states' trajectory."""
    from dbmc.digest import slices, truth_rows
    from dbmc.summary import summary

    p, groups = faulty(3)
    xs = states_with_faults(p)
    rows = truth_rows(p, p.faults)
    traj = Trajectory(
        p.topo,
        p.gain,
        p.scenario.run.dt,
        p.truth.sources,
        p.rounds,
        p.events,
        100e6,
        None,
        p.faults,
        lag=p.links.d_max,
    )
    col = DigestCollector({f"h{h}": g for h, g in enumerate(groups)}, traj, p.rounds, True)
    truths = truth_messages(p, traj)
    host_of = hosts_of(p, groups)
    for h, g in enumerate(groups):
        sl = runconfig.host_slice(
            p, "t", g.tolist(), truths, traj.stride, rows=slices(rows, g), host_of=host_of
        )
        dg = Digester(HostConfig.from_slice(HostSlice.decode(sl.encode())), f"h{h}")
        for k in range(p.rounds + 1):
            dg.add(k, xs[k, g])
            if dg.pending == 9 or k == p.rounds:
                col.add(keys.host("t", f"h{h}", "digest"), dg.take().encode())  # type: ignore[union-attr]
    assert col.done and not col.dropped
    ref = reference(p)
    got = col.traj.result()
    assert np.array_equal(got.max_e, ref.max_e) and np.array_equal(got.min_e, ref.min_e)
    # The unreachable nodes' smallest state at each segment's ends (the growth), NaN where none.
    far = [[(f.far_start, f.far_end) for f in r.figures] for r in (got, ref)]
    assert any(not np.isnan(a) for a, _ in far[1]), "a segment with unreachable nodes"
    assert np.array_equal(np.array(far[0]), np.array(far[1]), equal_nan=True)
    assert np.array_equal(np.isnan(got.rec_x), np.isnan(ref.rec_x))
    assert summary(p, got) == summary(p, ref)


def test_a_lost_digest_is_asked_for_again_and_nothing_is_lost() -> None:
    """A digest lost on the way (a router outage): the later ones wait, the
    collector names the rounds missing (``gaps``), the host digests them again
    from the states it keeps (``Digester.since``), and the run is whole."""
    p = prepared(digests_scenario(100.0))
    groups = split(p.topo, 2)
    traj = trajectory(p)
    truths = truth_messages(p, traj)
    xs = every_round(p)
    col = DigestCollector({f"h{h}": g for h, g in enumerate(groups)}, trajectory(p), p.rounds, True)
    diggers = []
    host_of = hosts_of(p, groups)
    for h, g in enumerate(groups):
        sl = runconfig.host_slice(p, "t", g.tolist(), truths, traj.stride, host_of=host_of)
        diggers.append(Digester(HostConfig.from_slice(HostSlice.decode(sl.encode())), f"h{h}"))
    lost = 0
    for k in range(p.rounds + 1):
        for h, g in enumerate(groups):
            dg = diggers[h]
            dg.add(k, xs[k, g])
            if dg.pending == 10 or k == p.rounds:
                msg = dg.take()
                assert msg is not None
                if h == 0 and msg.round == 30:
                    lost += 1  # never arrives
                else:
                    col.add(keys.host("t", f"h{h}", "digest"), msg.encode())
        for h, (first, to) in col.gaps().items():
            again = diggers[int(h[1:])].since(first, to)
            assert again is not None and (again.round, again.round + len(again.max_e)) == (first, to)
            col.add(keys.host("t", h, "digests"), again.encode())
    assert lost == 1 and col.done and not col.dropped and not col.gaps()
    assert_bitwise(col.traj.result(), reference(p))
    # Rounds not digested yet are not made up.
    assert diggers[0].since(p.rounds + 1) is None and diggers[0].since(-1) is None


def test_the_recorder_keeps_the_rounds_a_dead_hosts_digests_can_miss() -> None:
    """``recorder/heard`` must hold what a dead host's digests did not cover:
    the burst under way and the one lost with its link."""
    from agent.digests import DIGEST_ROUNDS
    from recorder.summaries import HEARD

    assert HEARD >= 2 * DIGEST_ROUNDS


def test_a_hosts_death_rewinds_refills_and_retires_bit_for_bit() -> None:
    """What the orchestrator does on the digest path when a host dies: the
    live hosts' digests went past the dead agents' first crash round under
    the old truth; ``rewind`` drops those rounds, the live hosts digest them
    again under the new truth (``Digester.retruth``), the dead host's rounds
    its digests missed come as a digest made from its states (``fill``), and
    it counts nothing after (``retire``): the reference with those faults,
    bit for bit, and the superseded digests counted."""
    import dataclasses

    from dbmc.digest import Truths, digest, from_round, slices, truth_rows
    from dbmc.faults import Fault, FaultSchedule, crash_faults
    from dbmc.summary import summary
    from dbmc.timeline import event_round

    p, groups = faulty(3)
    p = dataclasses.replace(p, faults=FaultSchedule())  # the death alone
    dt = p.scenario.run.dt
    dead = groups[1]
    last = {int(i): 40 + j % 2 for j, i in enumerate(dead)}  # two crash rounds: 41 and 42
    kill_round = max(last.values()) + p.links.d_max + 2
    specs = crash_faults(p.topo.ids, last, kill_round, dt)
    new = [
        Fault(s, event_round(s.t, dt), np.array([p.topo.index[n] for n in s.nodes]), np.zeros(0, np.int64))
        for s in specs
    ]
    died = dataclasses.replace(p, faults=FaultSchedule(tuple(new), p.faults.draw))
    xs = states_with_faults(died)
    before, after = truth_rows(p, p.faults), truth_rows(died, died.faults)
    # As the orchestrator makes it: x(0) for the scale (no states read back), the delay window.
    traj = Trajectory(
        p.topo, p.gain, dt, p.truth.sources, p.rounds, p.events, 100e6, x0=p.x0, lag=p.links.d_max
    )
    col = DigestCollector({f"h{h}": g for h, g in enumerate(groups)}, traj, p.rounds, False)
    diggers = {}
    host_of = hosts_of(p, groups)
    for h, g in enumerate(groups):
        sl = runconfig.host_slice(
            p,
            "t",
            g.tolist(),
            truth_messages(p, traj),
            0,
            rows=slices(before, g),
            host_of=host_of,
        )
        diggers[f"h{h}"] = Digester(HostConfig.from_slice(HostSlice.decode(sl.encode())), f"h{h}")

    def run_to(h: str, k: int) -> None:
        dg, g = diggers[h], groups[int(h[1:])]
        while dg.next <= k:
            dg.add(dg.next, xs[dg.next, g])
            if dg.pending == 8:
                col.add(keys.host("t", h, "digest"), dg.take().encode())  # type: ignore[union-attr]

    run_to("h1", 33)  # its last digest: rounds up to 31
    run_to("h0", 60)
    run_to("h2", 55)  # ahead of the crash rounds, under the old truth
    assert col.next == 32 and col.frontier == 56  # h0's digests: rounds up to 55
    c = min(last.values()) + 1
    traj.add_faults(died.faults)  # as the orchestrator's HostDeaths.died
    col.rewind(1, c)
    assert col.frontier == 56  # where the hosts are (ctrl/round), not what is assembled again
    for h in ("h0", "h2"):
        dg, g = diggers[h], groups[int(h[1:])]
        left = dg.take()
        if left is not None:
            col.add(keys.host("t", h, "digest"), left.encode())  # old version: superseded from c on
        dg.retruth(1, c, from_round(slices(after, g), c))
        col.add(keys.host("t", h, "digest"), dg.take().encode())  # type: ignore[union-attr]
    first, end = col.host_next["h1"], max(last.values()) + 1
    states = [np.where([r <= last[int(i)] for i in dead], xs[r, dead], np.nan) for r in range(first - 1, end)]
    col.fill(digest("h1", first, states[1:], Truths.of(slices(after, dead), len(dead)), 1, prev=states[0]))
    col.retire("h1", end)
    run_to("h0", p.rounds)
    run_to("h2", p.rounds)
    for h in ("h0", "h2"):
        rest = diggers[h].take()
        if rest is not None:
            col.add(keys.host("t", h, "digest"), rest.encode())
    assert col.done and col.dropped["superseded"] >= 1 and set(col.dropped) == {"superseded"}
    ref = reference(died)
    got = dataclasses.replace(traj.result(), x0=p.x0)  # as the orchestrator's, without samples
    assert np.array_equal(got.max_e, ref.max_e) and np.array_equal(got.min_e, ref.min_e)
    assert summary(died, got) == summary(died, ref)
