"""What the orchestrator serves on ``dbmc/<run>/ctrl/config``, built once
(the message types are ``dbmc.messages``).

- ``describe(p, run)``: the run's public description, for the recorder and
  other tools: the topology (ids, edges, positions), gain, Δ, rounds,
  timeline, scenario.
- ``host_slice(p, run, agents, truths, sample_every)``: what one agent host
  needs for the agents it hosts, and nothing global: per agent its incoming
  links (neighbour id, weight, delay, jitter, loss, link key), x(0), source
  flag, the gain schedule, the flag changes that concern its agents, and
  for its digests x* of its agents per source set and the sampling stride.
- ``HostConfig.from_slice``: the host side, compiled to the arrays that
  ``dbmc.kernel``, ``dbmc.links`` and ``dbmc.perturb`` step with.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dbmc import faults as faults_mod
from dbmc import skew
from dbmc.errors import DbmcError
from dbmc.faults import Fault, FaultSchedule, Owned
from dbmc.gains import Gain, from_params
from dbmc.links import Links
from dbmc.messages import (
    Agents,
    EventMessage,
    FaultIn,
    FlagChange,
    HostClocks,
    HostFaults,
    HostSlice,
    RunDescription,
    TimelineEntry,
    TruthMessage,
    TruthSlice,
)
from dbmc.perturb import PerturbationSpec

if TYPE_CHECKING:  # annotations only: agent hosts import this module without networkx
    from dbmc.scenario import Prepared
    from dbmc.topology import Topology
    from dbmc.truth import Truth


def timeline(p: Prepared) -> tuple[TimelineEntry, ...]:
    dt = p.scenario.run.dt
    return tuple(
        TimelineEntry(e.round, e.round * dt, None if e.sources is None else tuple(e.sources), e.perturbation)
        for e in p.events
    )


def edges(topo: Topology) -> tuple[tuple[int, int, float], ...]:
    """Undirected edges (i, j, w) with i < j, from the slots."""
    keep = topo.src < topo.dst
    return tuple(
        (int(i), int(j), float(w))
        for i, j, w in zip(topo.src[keep], topo.dst[keep], topo.weight[keep], strict=True)
    )


def truth_message(k: int, dt: float, sources: tuple[str, ...], tr: Truth) -> TruthMessage:
    """The truth of ``sources`` (``dbmc.truth``), in effect from round k on."""
    return TruthMessage(k, k * dt, tuple(sources), tuple(tr.x_star.tolist()), int(tr.diameter), tr.zeta)


def event_messages(e: TimelineEntry) -> list[EventMessage]:
    """What the timeline entry announces once it took effect: one event per change."""
    out = []
    if e.sources is not None:
        out.append(EventMessage(e.round, e.t, "sources", {"sources": e.sources}))
    if e.perturbation is not None:
        out.append(EventMessage(e.round, e.t, "perturbation", {"on": e.perturbation}))
    return out


def describe(p: Prepared, run: str, hosts: Mapping[str, Sequence[int]]) -> RunDescription:
    """The run as every tool sees it; ``hosts``: each host's agents (node indices)."""
    sc, topo = p.scenario, p.topo
    host = host_index(hosts, topo.n)
    return RunDescription(
        run=run,
        ids=tuple(topo.ids),
        edges=edges(topo),
        positions=None if topo.pos is None else tuple((float(x), float(y)) for x, y in topo.pos),
        gain=p.gain.params(),
        dt=sc.run.dt,
        rounds=p.rounds,
        clock=sc.run.clock,
        speed=sc.run.speed,
        sources=tuple(p.truth.sources),
        timeline=timeline(p),
        scenario=sc.to_dict(),
        hosts=tuple(hosts),
        host=tuple(host.tolist()),
    )


def host_index(hosts: Mapping[str, Sequence[int]], n: int) -> np.ndarray:
    """Each of the ``n`` nodes' host, an index into ``hosts`` (each host's agents, node indices)."""
    host = np.full(n, -1, dtype=np.int64)
    for k, agents in enumerate(hosts.values()):
        host[np.asarray(agents, dtype=np.int64)] = k
    if (host < 0).any():
        raise DbmcError(f"node index {int(np.argmax(host < 0))} is on no host")
    return host


def host_of(hosts: Mapping[str, Sequence[int]], n: int) -> tuple[str, ...]:
    """Each of the ``n`` nodes' host id (``hosts``: each host's agents): what its state's key names."""
    names = list(hosts)
    return tuple(names[k] for k in host_index(hosts, n).tolist())


def restart_states(p: Prepared) -> dict[int, dict[int, float]]:
    """Per restart fault (its index in ``p.faults``), the restart state of
    each node it restarts, computed as the reference simulator does
    (``FaultState.restart_values`` against the live truth in force): every
    state but ``last``, which a host takes from its own agent."""
    sched = p.faults
    wanted = [i for i, f in enumerate(sched.faults) if f.kind == "restart" and f.spec.state != "last"]
    if not wanted:
        return {}
    index = {id(f): i for i, f in enumerate(sched.faults)}
    fs = faults_mod.FaultState(sched, p.topo)
    sources = tuple(p.truth.sources)
    changes = {e.round: tuple(e.sources) for e in p.events if e.sources is not None}
    nan = np.full(p.topo.n, np.nan)
    out: dict[int, dict[int, float]] = {}
    for k in range(max(f.round for f in sched.faults) + 1):
        sources = changes.get(k, sources)
        ap = fs.apply(k)
        for f in ap.faults:
            if index[id(f)] in wanted:
                x_star = faults_mod.live_truth(p.topo, sources, fs).x_star
                values = fs.restart_values(f, x_star, nan[f.nodes])
                out[index[id(f)]] = dict(zip(f.nodes.tolist(), values.tolist(), strict=True))
    return out


def host_faults(p: Prepared, agents: list[int], restarts: dict[int, dict[int, float]]) -> HostFaults:
    """The fault schedule as the host of ``agents`` needs it (``restarts``: ``restart_states(p)``)."""
    topo = p.topo
    slots = np.concatenate([np.arange(topo.indptr[i], topo.indptr[i + 1]) for i in agents]).astype(np.int64)
    mine = set(agents)
    out = []
    for i, f in enumerate(p.faults.faults):
        values = restarts.get(i, {})
        out.append(
            FaultIn(
                f.spec.to_entry(),
                f.round,
                f.until,
                tuple(f.nodes.tolist()),
                tuple(np.intersect1d(f.slots, slots).tolist()),
                tuple((n, x) for n, x in values.items() if n in mine),
            )
        )
    return HostFaults(topo.n, topo.n_slots, p.faults.draw.seed, tuple(slots.tolist()), tuple(out))


def host_slice(
    p: Prepared,
    run: str,
    agents: list[int],
    truths: Sequence[TruthMessage],
    sample_every: int,
    restarts: dict[int, dict[int, float]] | None = None,
    digests: bool = True,
    rows: Sequence[TruthSlice] | None = None,
    *,
    host_of: Sequence[str],
) -> HostSlice:
    """Config of one agent host; ``agents`` are node indices it hosts;
    ``truths`` the run's truth messages (each sliced to these agents);
    ``sample_every`` the stride of the states the digests carry (see
    ``orchestrator.collector``); ``restarts``: ``restart_states(p)``,
    computed here when not given; ``digests``: whether the host sends
    digests at all (not when the orchestrator follows the states); ``rows``:
    the digests' truths for these agents under faults (``dbmc.digest.slices``),
    instead of ``truths`` sliced; ``host_of``: each node's host id (``host_of``),
    which its senders' state keys name."""
    topo, sc = p.topo, p.scenario
    # An event tells a host only which of *its* agents are sources from then on.
    flag_events = tuple(
        FlagChange(
            e.round,
            None if e.sources is None else tuple(topo.ids[i] for i in agents if topo.ids[i] in e.sources),
            e.perturbation,
        )
        for e in p.events
    )
    table = agent_table(p, agents, host_of)
    return HostSlice(
        run=run,
        gain=p.gain.params(),
        dt=sc.run.dt,
        rounds=p.rounds,
        clock=sc.run.clock,
        speed=sc.run.speed,
        absolute=sc.protocol.absolute,
        seed=p.links.seed,
        perturbation=sc.perturbation.params(),
        events=flag_events,
        agents=table,
        truths=tuple(rows)
        if rows is not None
        else tuple(TruthSlice(t.round, tuple(t.x_star[i] for i in agents)) for t in truths),
        sample_every=sample_every,
        # Always sent: a host's death during the run becomes faults for the others.
        faults=host_faults(p, agents, restart_states(p) if restarts is None else restarts),
        digests=digests,
        clocks=host_clocks(p, agents),
    )


def agent_table(p: Prepared, agents: list[int], host_of: Sequence[str]) -> Agents:
    """The columns of ``agents`` (node indices) and their incoming links, the
    senders numbered in the order they first appear (``host_of``: each node's host id)."""
    topo, lk = p.topo, p.links
    rows = np.asarray(agents, dtype=np.int64)
    lo, hi = topo.indptr[rows].astype(np.int64), topo.indptr[rows + 1].astype(np.int64)
    counts = hi - lo
    indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    slots = np.repeat(lo, counts) + (np.arange(int(indptr[-1])) - np.repeat(indptr[:-1], counts))
    src = topo.src[slots].astype(np.int64)
    nodes, first, inverse = np.unique(src, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # senders by first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    ids, sources = topo.ids, p.truth.sources
    return Agents(
        id=tuple(ids[i] for i in agents),
        index=tuple(rows.tolist()),
        x0=tuple(p.x0[rows].tolist()),
        source=tuple(int(ids[i] in sources) for i in agents),
        indptr=tuple(indptr.tolist()),
        senders=tuple(ids[int(j)] for j in nodes[order]),
        sender_index=tuple(nodes[order].tolist()),
        sender_host=tuple(host_of[int(j)] for j in nodes[order]),
        column=tuple(rank[inverse.reshape(-1)].tolist()),
        weight=tuple(topo.weight[slots].astype(np.float64).tolist()),
        delay=tuple(lk.delay[slots].tolist()),
        jitter=tuple(lk.jitter[slots].tolist()),
        loss=tuple(lk.loss[slots].astype(np.float64).tolist()),
        key=tuple(topo.link_keys[slots].tolist()),
    )


def host_clocks(p: Prepared, agents: list[int]) -> HostClocks | None:
    """The clock model as the host of ``agents`` builds it again (its row: its agents' host)."""
    if p.clocks is None or p.clock_rows is None:
        return None
    rows = np.unique(p.clock_rows[agents])
    if len(rows) != 1:
        raise DbmcError(f"agents {agents[:4]}... are on {len(rows)} clock hosts; a host has one clock")
    changes = tuple(e.clock.to_entry() for e in p.scenario.timeline if e.clock is not None)
    return HostClocks(p.scenario.clocks.to_dict(), changes, p.clocks.hosts, int(rows[0]))


@dataclass(frozen=True, eq=False)
class HostConfig:
    """A host's slice compiled to arrays. Agents are ``ids`` (order of the
    slice); their incoming slots are ``indptr`` ranges; ``column[slot]`` is the
    slot's sender in ``senders`` (the distinct neighbour ids)."""

    run: str
    ids: tuple[str, ...]
    index: np.ndarray  # (K,) node index of each hosted agent
    x0: np.ndarray
    is_source: np.ndarray  # (K,) bool at round 0
    indptr: np.ndarray
    senders: tuple[str, ...]
    sender_index: np.ndarray  # (S,) node index of each sender
    sender_hosts: tuple[str, ...]  # (S,) each sender's host id (its state's key names it)
    column: np.ndarray  # (slots,) sender column per slot
    weight: np.ndarray
    links: Links
    gain: Gain
    dt: float
    rounds: int
    clock: str
    speed: float
    absolute: bool
    perturbation: PerturbationSpec
    events: tuple[FlagChange, ...]
    truths: tuple[TruthSlice, ...]  # the digests' truth in force, from round 0 (``dbmc.digest``)
    sample_every: int
    #: Scheduled faults (None: none): the host's schedule, its incoming slots
    #: (also for faults announced during the run), and the restart states the
    #: orchestrator computed, per fault, node -> x.
    faults: FaultSchedule | None = None
    owned: Owned | None = None
    restarts: dict[Fault, dict[int, float]] | None = None
    digests: bool = True  # send digests (``HostSlice.digests``)
    #: The hosts' clocks (None: the orchestrator's) and this host's row in them.
    clocks: skew.Clocks | None = None
    clock_row: int = 0

    @staticmethod
    def from_slice(d: HostSlice) -> HostConfig:
        t = d.agents
        indptr = np.array(t.indptr, dtype=np.int64)
        column = np.array(t.column, dtype=np.int64)
        sender_index = np.array(t.sender_index, dtype=np.int64)
        links = Links(
            np.array(t.delay, dtype=np.int64),
            np.array(t.jitter, dtype=np.int64),
            np.array(t.loss, dtype=np.float64),
            np.array(t.key, dtype=np.uint64),
            d.seed,
        )
        return HostConfig(
            run=d.run,
            ids=t.id,
            index=np.array(t.index, dtype=np.int64),
            x0=np.array(t.x0, dtype=np.float64),
            is_source=np.array(t.source, dtype=bool),
            indptr=indptr,
            senders=t.senders,
            sender_index=sender_index,
            sender_hosts=t.sender_host,
            column=column,
            weight=np.array(t.weight, dtype=np.float64),
            links=links,
            gain=from_params(d.gain),
            dt=d.dt,
            rounds=d.rounds,
            clock=d.clock,
            speed=d.speed,
            absolute=d.absolute,
            perturbation=PerturbationSpec(**d.perturbation),  # type: ignore[arg-type]
            events=d.events,
            truths=d.truths,
            sample_every=d.sample_every,
            digests=d.digests,
            **_clocks_of(d),
            **_faults_of(d, sender_index[column], indptr, links.keys),
        )


def _clocks_of(d: HostSlice) -> dict[str, object]:
    """``HostConfig``'s clock fields from the slice (checked as a scenario's); a
    realtime host takes announced epochs in as they arrive."""
    c = d.clocks
    if c is None:
        return {}
    try:
        spec = skew.ClocksSpec(**c.spec)
    except TypeError:
        raise DbmcError(f"host slice: clocks {sorted(c.spec)} are not the keys of [clocks]") from None
    spec.validate()
    changes = [skew.from_entry(f"clock change {i} of the host slice", e) for i, e in enumerate(c.changes)]
    if not c.row < len(c.hosts):
        raise DbmcError(f"host slice: clock row {c.row} of {len(c.hosts)} hosts")
    dynamic = d.clock == "realtime"
    model = skew.Clocks(spec, changes, from_params(d.gain), d.dt, d.rounds, c.hosts, d.seed, dynamic)
    return {"clocks": model, "clock_row": c.row}


def _faults_of(d: HostSlice, src: np.ndarray, indptr: np.ndarray, keys: np.ndarray) -> dict[str, object]:
    """``HostConfig``'s fault fields from the slice (each entry checked as a scenario's)."""
    hf = d.faults
    if hf is None:
        return {}
    slots = np.array(hf.slots, dtype=np.int64)
    if len(slots) != len(src):
        raise DbmcError(f"host slice: {len(slots)} fault slots for {len(src)} incoming links")
    dst = np.repeat(np.array(d.agents.index, dtype=np.int64), np.diff(indptr))
    specs, restarts = [], []
    for i, f in enumerate(hf.faults):
        spec = faults_mod.from_entry(f"fault {i} of the host slice", f.entry)
        nodes, owned = np.array(f.nodes, dtype=np.int64), np.array(f.slots, dtype=np.int64)
        specs.append((spec, f.round, f.until, nodes, owned))
        restarts.append(dict(f.values))
    sched = faults_mod.host_schedule(specs, hf.seed)
    return {
        "faults": sched if sched else None,
        "owned": Owned(hf.n, hf.n_slots, slots, src, dst, keys),
        "restarts": dict(zip(sched.faults, restarts, strict=True)),
    }
