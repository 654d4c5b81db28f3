"""The JSON control messages between the processes of a run, defined once.

``dbmc.wire`` is the binary state of an agent; everything else a process
sends another is one of these frozen dataclasses:

    RunDescription  ctrl/config (no parameters)  the run, with its topology
    HostSlice       ctrl/config?host=H           what one agent host needs
    Start           ctrl/start                   t0 of round 0
    Stop            ctrl/stop                    why the run ended, states published
    TruthMessage    truth                        x* of a source set, from a round on
    EventMessage    event/<kind>                 a timeline event as it took effect
    HostStats       host/<H>/stats               an agent host's counters at its end
    Digest          host/<H>/digest              a burst of rounds of one host's agents:
                                                 error extremes, sampled states
    DigestTruth     ctrl/truth/<H>               a host's digest truths after a host died
    Claim           ctrl/claim (a reply)         the slice a ``--host auto`` host gets
    Rejoin          ctrl/rejoin (a reply)        a dead host's slice and its restart round
    Held            host/<H>/hold (a reply)      the round a held host stopped after
    HeardAnswer     recorder/heard (a reply)     what the recorder holds of some agents

Each is its fields alone: every field carries its spec (``dbmc.codec``:
type, bounds, wire name, whether the wire may leave it out), and the one
codec gives each class ``encode() -> bytes``, ``decode(bytes)``,
``to_obj()`` and ``from_obj(obj)``. ``decode`` checks every field and the
exact field set, and raises ``dbmc.codec.MessageError(field, problem)`` —
the only exception malformed input can raise — so a process drops and
counts what it cannot read instead of dying. A class's ``check`` adds what
one field says of another. An ``EventMessage``'s fields depend on its kind
(``EVENT_FIELDS``): a new kind of event is one more entry there, not a new
message type.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np

from dbmc.codec import (
    MAX_INT,
    MAX_ITEMS,
    OMIT,
    Bool,
    Counts,
    Float,
    Floats,
    Int,
    Ints,
    Json,
    List,
    Message,
    MessageError,
    Nested,
    Opt,
    Params,
    Row,
    Spec,
    Str,
    Table,
    Variant,
    join,
)
from dbmc.timeline import CLOCKS

FORMAT = 1
#: At most this many rounds in one digest (a host publishes one per burst).
MAX_DIGEST_ROUNDS = 4096


def _gain(params: dict[str, float | int | str]) -> object:
    from dbmc.gains import from_params

    return from_params(params)


def _perturbation(params: dict[str, float | int | str]) -> object:
    from dbmc.perturb import PerturbationSpec

    return PerturbationSpec(**params)  # type: ignore[arg-type]


_IDS = List(Str())
_U64 = Int(0, (1 << 64) - 1)
_GAIN = Params("a gain", _gain)
_PERTURBATION = Params("a perturbation", _perturbation)
_EDGE = Row((Int(0), Int(0), Float(0.0)), "an edge [i, j, weight]")
_POINT = Row((Float(), Float()), "a position [x, y]")
_NODE_X = Row((Int(0, MAX_ITEMS), Float()), "a pair [node, x]")
_ROUND_X = Row((Int(0), Float()), "a [round, x] pair")


# -- the run description (the orchestrator's ctrl/config) ---------------------
@dataclass(frozen=True)
class TimelineEntry(Message):
    """A planned event of the run: from ``round`` on, these sources / the perturbation on or off."""

    round: Annotated[int, Int(0)]
    t: Annotated[float, Float(0.0)]
    sources: Annotated[tuple[str, ...] | None, Opt(_IDS)] = None
    perturbation: Annotated[bool | None, Opt(Bool())] = None


@dataclass(frozen=True)
class RunDescription(Message, what="run description", head={"format": FORMAT}):
    """The run as every tool sees it: its topology (node ids, undirected edges
    ``(i, j, weight)`` by node index with i < j, positions or None) and what
    the error curves need, and the scenario it came from (plain data)."""

    run: Annotated[str, Str()]
    ids: Annotated[tuple[str, ...], _IDS]
    edges: Annotated[tuple[tuple[int, int, float], ...], List(_EDGE)]
    positions: Annotated[tuple[tuple[float, float], ...] | None, Opt(List(_POINT))]
    gain: Annotated[dict[str, float | int | str], _GAIN]
    dt: Annotated[float, Float(0.0)]
    rounds: Annotated[int, Int(0)]
    clock: Annotated[str, Str(CLOCKS)]
    speed: Annotated[float, Float(0.0)]
    sources: Annotated[tuple[str, ...], _IDS]
    timeline: Annotated[tuple[TimelineEntry, ...], List(Nested(TimelineEntry))]
    scenario: Annotated[dict[str, Any], Json(obj=True)] = field(default_factory=dict)
    #: The swarm's hosts, and each node's host (an index into ``hosts``): a
    #: state's key names it (``dbmc.keys.state``). Both empty: every node on
    #: ``h0`` (a description from before states were keyed by host).
    hosts: Annotated[tuple[str, ...], _IDS, OMIT] = ()
    host: Annotated[tuple[int, ...], Ints(0, MAX_ITEMS), OMIT] = ()

    def host_of(self) -> tuple[str, ...]:
        """Each node's host id, in the order of ``ids``."""
        if not self.host:
            return (self.hosts[0] if self.hosts else "h0",) * len(self.ids)
        return tuple(self.hosts[h] for h in self.host)

    def check(self, path: str) -> None:
        n = len(self.ids)
        if len(set(self.ids)) != n:
            raise MessageError(join(path, "ids"), "node ids repeat")
        if not all(h.isidentifier() for h in self.hosts) or len(set(self.hosts)) != len(self.hosts):
            raise MessageError(join(path, "hosts"), "not distinct host ids (h0, h1, ...)")
        if self.host and (len(self.host) != n or max(self.host) >= len(self.hosts)):
            raise MessageError(join(path, "host"), f"not one index into hosts per node ({n})")
        if self.positions is not None and len(self.positions) != n:
            raise MessageError(join(path, "positions"), f"{len(self.positions)} positions for {n} nodes")
        unknown = set(self.sources) - set(self.ids)
        if unknown:
            raise MessageError(join(path, "sources"), f"not nodes of the run: {', '.join(sorted(unknown))}")
        if not self.edges:
            return
        ends = np.array([e[:2] for e in self.edges], dtype=np.int64)
        bad = np.flatnonzero((ends >= n).any(axis=1) | (ends[:, 0] >= ends[:, 1]))
        for k in bad[:1].tolist():  # the first, named as a loop over them would
            i, j, _ = self.edges[k]
            where = join(join(path, "edges"), k)
            for end, v in enumerate((i, j)):
                if v >= n:
                    raise MessageError(join(where, end), f"{v} is outside [0, {n - 1}]")
            if i >= j:
                raise MessageError(where, f"edge ({i}, {j}) is not i < j")


# -- one host's slice -----------------------------------------------------------
@dataclass(frozen=True)
class Agents(Message):
    """A host's agents and their incoming links as columns, each one base64
    string read by numpy (``Ints``, ``Floats``): a slice of 16,000 agents
    took seconds to write and read as one object per link. Agent ``a`` (row
    ``a`` of ``id``, ``index``, ``x0``, ``source``) has the incoming links
    ``indptr[a]`` to ``indptr[a + 1]``; link ``s`` comes from the sender
    ``column[s]`` (node ``senders[c]``, index ``sender_index[c]``, on host
    ``sender_host[c]``)."""

    id: Annotated[tuple[str, ...], _IDS]
    index: Annotated[tuple[int, ...], Ints(0, MAX_ITEMS)]
    x0: Annotated[tuple[float, ...], Floats(nan=False)]
    source: Annotated[tuple[int, ...], Ints(0, 1)]
    indptr: Annotated[tuple[int, ...], Ints(0, MAX_ITEMS)]
    senders: Annotated[tuple[str, ...], _IDS]
    sender_index: Annotated[tuple[int, ...], Ints(0, MAX_ITEMS)]
    sender_host: Annotated[tuple[str, ...], _IDS]
    column: Annotated[tuple[int, ...], Ints(0, MAX_ITEMS)]
    weight: Annotated[tuple[float, ...], Floats(lo=0.0, nan=False)]
    delay: Annotated[tuple[int, ...], Ints(0, 1 << 20)]
    jitter: Annotated[tuple[int, ...], Ints(0, 1 << 20)]
    loss: Annotated[tuple[float, ...], Floats(lo=0.0, hi=1.0, nan=False)]
    key: Annotated[tuple[int, ...], Ints(0, (1 << 64) - 1)]

    def check(self, path: str) -> None:
        n, links = len(self.id), len(self.column)
        for name in ("index", "x0", "source"):
            if len(getattr(self, name)) != n:
                raise MessageError(join(path, name), f"{len(getattr(self, name))} values for {n} agents")
        ptr = self.indptr
        if (
            len(ptr) != n + 1
            or ptr[0] != 0
            or ptr[-1] != links
            or any(b < a for a, b in itertools.pairwise(ptr))
        ):
            raise MessageError(join(path, "indptr"), f"not {n + 1} rising offsets from 0 to {links}")
        for name in ("weight", "delay", "jitter", "loss", "key"):
            if len(getattr(self, name)) != links:
                raise MessageError(join(path, name), f"{len(getattr(self, name))} values for {links} links")
        for name in ("sender_index", "sender_host"):
            if len(getattr(self, name)) != len(self.senders):
                raise MessageError(join(path, name), f"not one per sender ({len(self.senders)})")
        if not all(h.isidentifier() for h in set(self.sender_host)):
            raise MessageError(join(path, "sender_host"), "not host ids (h0, h1, ...): state keys name them")
        if links and max(self.column) >= len(self.senders):
            raise MessageError(join(path, "column"), f"names a sender past the {len(self.senders)} there are")


@dataclass(frozen=True)
class FlagChange(Message):
    """From ``round`` on: which of the host's agents are sources (if given),
    the perturbation on or off (if given)."""

    round: Annotated[int, Int(0)]
    sources: Annotated[tuple[str, ...] | None, Opt(_IDS), OMIT] = None
    perturbation: Annotated[bool | None, Opt(Bool()), OMIT] = None


@dataclass(frozen=True)
class FaultIn(Message):
    """One scheduled fault as a host needs it: the ``[[timeline]]`` table
    (``dbmc.faults.FaultSpec.to_entry``), its round (and a burst's end
    round), the nodes it names (global indices), the host's incoming slots it
    touches (global slot indices), and the restart states of the host's
    restarted agents that the orchestrator computed (``[node, x]``)."""

    entry: Annotated[dict[str, Any], Json(obj=True)]
    round: Annotated[int, Int(0)]
    until: Annotated[int, Int(0)]
    nodes: Annotated[tuple[int, ...], List(Int(0, MAX_INT))]
    slots: Annotated[tuple[int, ...], List(Int(0, MAX_INT))]
    values: Annotated[tuple[tuple[int, float], ...], List(_NODE_X)] = ()


@dataclass(frozen=True)
class HostFaults(Message):
    """The fault schedule as one host sees it: the graph's size (node status
    is kept for every node), the global index of each of its incoming slots
    (in slice order), the burst seed, and the faults."""

    n: Annotated[int, Int(1, MAX_ITEMS)]
    n_slots: Annotated[int, Int(0, MAX_ITEMS)]
    seed: Annotated[int, _U64]
    slots: Annotated[tuple[int, ...], List(Int(0, MAX_ITEMS))]
    faults: Annotated[tuple[FaultIn, ...], List(Nested(FaultIn))]


@dataclass(frozen=True)
class TruthSlice(Message):
    """x* of one host's agents (slice order) for the truth in force from
    ``round`` on; under faults (``dbmc.digest.truth_rows``) also the agents
    (positions in the slice) the error metrics do not count (``skip``: dead,
    crashed, frozen, unreachable; their x* is a placeholder 0) and those
    without a path to a live source (``far``: ``far_min``)."""

    round: Annotated[int, Int(0)]
    x_star: Annotated[tuple[float, ...], List(Float())]
    skip: Annotated[tuple[int, ...], List(Int(0)), OMIT] = ()
    far: Annotated[tuple[int, ...], List(Int(0)), OMIT] = ()

    def check(self, path: str) -> None:
        hi = max(0, len(self.x_star) - 1)
        for name in ("skip", "far"):
            for i, x in enumerate(getattr(self, name)):
                if x > hi:
                    raise MessageError(join(join(path, name), i), f"{x} is outside [0, {hi}]")


def _check_truths(truths: tuple[TruthSlice, ...], path: str, n_agents: int, first: int) -> None:
    """``truths`` start at round ``first``, go up in round, each of ``n_agents`` values."""
    if not truths or truths[0].round != first:
        raise MessageError(path, f"must start with the truth of round {first}")
    for i, t in enumerate(truths):
        if len(t.x_star) != n_agents:
            raise MessageError(join(join(path, i), "x_star"), f"{len(t.x_star)} values for {n_agents} agents")
        if i and t.round <= truths[i - 1].round:
            raise MessageError(join(join(path, i), "round"), "not after the round before")


@dataclass(frozen=True)
class HostClocks(Message):
    """The run's host clocks as a host needs them (``dbmc.skew``): the
    ``[clocks]`` table, the clock timeline entries, the host of each row of
    the model, and this host's row (checked as a scenario's when compiled)."""

    spec: Annotated[dict[str, Any], Json(obj=True)]
    changes: Annotated[tuple[dict[str, Any], ...], List(Json(obj=True))]
    hosts: Annotated[tuple[str, ...], List(Str())]
    row: Annotated[int, Int(0)]


@dataclass(frozen=True)
class HostSlice(Message, what="host slice", head={"format": FORMAT}):
    """What one agent host needs for its agents, and nothing global
    (``dbmc.runconfig.HostConfig`` is its compiled form)."""

    run: Annotated[str, Str()]
    gain: Annotated[dict[str, float | int | str], _GAIN]
    dt: Annotated[float, Float(0.0)]
    rounds: Annotated[int, Int(0)]
    clock: Annotated[str, Str(CLOCKS)]
    speed: Annotated[float, Float(0.0)]
    absolute: Annotated[bool, Bool()]
    seed: Annotated[int, _U64]
    perturbation: Annotated[dict[str, float | int | str], _PERTURBATION]
    events: Annotated[tuple[FlagChange, ...], List(Nested(FlagChange))]
    agents: Annotated[Agents, Nested(Agents)]
    # x* of these agents per source set, in round order
    truths: Annotated[tuple[TruthSlice, ...], List(Nested(TruthSlice))]
    # the digests carry the states of every such round and the last (0: none)
    sample_every: Annotated[int, Int(0)]
    # None: the run has no scheduled faults
    faults: Annotated[HostFaults | None, Nested(HostFaults), OMIT] = None
    # False: the orchestrator follows the states (orchestrator.collector), send none
    digests: Annotated[bool, Bool()] = True
    # None: every host's clock is the orchestrator's
    clocks: Annotated[HostClocks | None, Nested(HostClocks), OMIT] = None

    def check(self, path: str) -> None:
        _check_truths(self.truths, join(path, "truths"), len(self.agents.id), 0)


@dataclass(frozen=True)
class Claim(Message, what="claim"):
    """The orchestrator's answer to a ``--host auto`` host: the slice it got."""

    host: Annotated[str, Str()]


#: How a refusal on ctrl/rejoin that may pass ends (the host is not yet
#: declared dead, its kill not yet in effect, another host rejoining): the
#: rejoining host asks again until its ``--config-timeout``.
REJOIN_LATER = "ask again in a moment"


@dataclass(frozen=True)
class Rejoin(Message, what="rejoin"):
    """The orchestrator's answer to a dead host's new process: its slice
    (its schedule holds the restart fault, with the restart states) and the
    round ``round`` its agents restart at (realtime: and the run's ``t0``)."""

    round: Annotated[int, Int(0)]
    slice: Annotated[HostSlice, Nested(HostSlice)]
    t0: Annotated[float, Float(0.0), OMIT] = 0.0  # realtime: the run's start (``Start.t0``)


@dataclass(frozen=True)
class Held(Message, what="held"):
    """A host's answer on ``host/<H>/hold``: it holds after round ``round``
    (or, released, goes on from it)."""

    host: Annotated[str, Str()]
    round: Annotated[int, Int(0)]


# -- start, stop --------------------------------------------------------------
@dataclass(frozen=True)
class Start(Message, what="start"):
    """Round 0 is at wall time ``t0`` (Unix seconds; the realtime clock ticks from it)."""

    t0: Annotated[float, Float(0.0)]


@dataclass(frozen=True)
class EpochStart(Message, what="epoch start"):
    """PPT epoch ``epoch`` starts at the orchestrator's round ``round``
    (``clocks.sync = announced``, on ``keys.epoch``)."""

    epoch: Annotated[int, Int(1)]
    round: Annotated[int, Int(0)]


@dataclass(frozen=True)
class Stop(Message, what="stop"):
    """The run is over (``reason``); the agents published ``published`` states in all."""

    reason: Annotated[str, Str()]
    published: Annotated[int, Int(0)]
    #: The same per host (a regional recorder counts its own hosts' states: ``dbmc record --hosts``).
    hosts: Annotated[dict[str, Any], Json(obj=True), OMIT] = field(default_factory=dict)


# -- truth ------------------------------------------------------------------------
@dataclass(frozen=True)
class TruthMessage(Message, what="truth"):
    """x* of the source set ``sources``, in effect from ``round`` (sim time
    ``t``) on (``dbmc.truth.Truth`` is the truth itself)."""

    round: Annotated[int, Int(0)]
    t: Annotated[float, Float(0.0)]
    sources: Annotated[tuple[str, ...], _IDS]
    x_star: Annotated[tuple[float, ...], List(Float())]
    diameter: Annotated[int, Int(0)]
    zeta: Annotated[float | None, Opt(Float())]


# -- timeline events ---------------------------------------------------------------
#: The keys a fault's ``[[timeline]]`` table may hold (``dbmc.faults``).
_FAULT_KINDS = ("kill", "restart", "cut", "heal", "partition", "heal_partition", "freeze", "thaw", "loss",
                "weights", "crash")  # fmt: skip
_FAULT_KEYS = (*_FAULT_KINDS, "state", "directed", "until", "links")
#: Each field an event may carry, and how it is read.
EVENT_FIELD_SPECS: dict[str, Spec] = {
    "sources": _IDS,
    "on": Bool(),
    "nodes": _IDS,
    "links": List(Row((Str(), Str()), "a link [from, to]")),
    "value": Float(),
    "fault": Table(("t",), _FAULT_KEYS),
}
#: Event kind -> the fields it carries (exactly these). A new kind is a new entry.
EVENT_FIELDS: dict[str, tuple[str, ...]] = {
    "sources": ("sources",),
    "perturbation": ("on",),
    # A scheduled fault, or a host failure the orchestrator turned into one:
    # its [[timeline]] table (dbmc.faults.FaultSpec.to_entry), so a recording
    # replays it (dbmc simulate --replay-faults).
    **{kind: ("fault",) for kind in _FAULT_KINDS},
}


@dataclass(frozen=True)
class EventMessage(Message, what="event"):
    """A timeline event of ``kind`` as it took effect at ``round`` (sim time
    ``t``); ``fields`` holds what ``EVENT_FIELDS[kind]`` names, written into
    the message itself (the simulator's ``TimelineEvent`` is a planned one)."""

    round: Annotated[int, Int(0)]
    t: Annotated[float, Float(0.0)]
    kind: Annotated[str, Str(tuple(EVENT_FIELDS))]
    fields: Annotated[dict[str, Any], Variant("kind", EVENT_FIELDS, EVENT_FIELD_SPECS)]

    def __post_init__(self) -> None:
        want = EVENT_FIELDS.get(self.kind)
        if want is None:
            raise MessageError("kind", f"{self.kind!r} is not one of {', '.join(EVENT_FIELDS)}")
        if set(self.fields) != set(want):
            raise MessageError(
                "fields", f"a {self.kind} event carries {', '.join(want)}, not {', '.join(self.fields)}"
            )


# -- host stats ----------------------------------------------------------------------
@dataclass(frozen=True)
class HostStats(Message, what="host stats"):
    """An agent host's counters at its end (``dbmc launch`` prints one row per host)."""

    host: Annotated[str, Str()]
    agents: Annotated[int, Int(0)]
    rounds: Annotated[int, Int(0)]
    sent: Annotated[int, Int(0)]
    received: Annotated[int, Int(0)]
    received_remote: Annotated[int, Int(0)]
    used: Annotated[int, Int(0)]
    dropped: Annotated[dict[str, int], Counts()]
    malformed_ctrl: Annotated[int, Int(0)]
    missed_ticks: Annotated[int, Int(0)]
    peak_rss_mb: Annotated[float, Float(0.0)]
    cpu_s: Annotated[float, Float(0.0)]  # the host's CPU time from ctrl/start to its end
    wall_s: Annotated[float, Float(0.0)]
    reason: Annotated[str, Str()]
    # Realtime: states used after a tick due to use them (``agent.clocks``), and those lost by reason.
    late: Annotated[int, Int(0), OMIT] = 0
    lost: Annotated[dict[str, int], Counts(), OMIT] = field(default_factory=dict)


# -- digests ----------------------------------------------------------------------
@dataclass(frozen=True)
class Sample(Message):
    """The states of one host's agents (slice order) at a sampled round (a
    killed agent's NaN among them), as base64 float64 (``codec.Floats``; a
    list of numbers with null for NaN, as written before 2026-12-17, still
    reads): a sampled round of thousands of agents cost the host and the
    orchestrator more as JSON numbers than the round itself."""

    round: Annotated[int, Int(0)]
    x: Annotated[tuple[float, ...], Floats()]


@dataclass(frozen=True)
class Digest(Message, what="digest"):
    """Rounds ``round`` .. ``round + len(max_e) - 1`` of one host's agents:
    per round the largest and smallest error x - x* (truth in force), and the
    states at the sampled rounds among them. The orchestrator combines the
    hosts' digests of a round into the round's global extremes (exact: max
    and min of the hosts' max and min)."""

    host: Annotated[str, Str()]
    round: Annotated[int, Int(0)]
    max_e: Annotated[tuple[float, ...], List(Float(), MAX_DIGEST_ROUNDS)]
    min_e: Annotated[tuple[float, ...], List(Float(), MAX_DIGEST_ROUNDS)]
    samples: Annotated[tuple[Sample, ...], List(Nested(Sample), MAX_DIGEST_ROUNDS)]
    #: The host's truth version (``DigestTruth``): 0 as sliced, one more per
    #: update a host's death brought.
    version: Annotated[int, Int(0), OMIT] = 0
    #: Rounds (absolute) in which the host counted no agent (their max_e and min_e are 0, not used).
    empty: Annotated[tuple[int, ...], List(Int(0), MAX_DIGEST_ROUNDS), OMIT] = ()
    #: (round, smallest state of the host's unreachable agents) where it has any (``far_min``).
    far: Annotated[tuple[tuple[int, float], ...], List(_ROUND_X, MAX_DIGEST_ROUNDS), OMIT] = ()
    #: Per round, how many of the host's agents changed state from the round
    #: before (-1: unknown, the round before not kept); empty: none known.
    changes: Annotated[tuple[int, ...], List(Int(-1), MAX_DIGEST_ROUNDS), OMIT] = ()

    def check(self, path: str) -> None:
        first, k = self.round, len(self.max_e)
        if not k or len(self.min_e) != k:
            problem = f"{len(self.min_e)} rounds, max_e {k}: not the same, or none"
            raise MessageError(join(path, "min_e"), problem)
        if any(lo > hi for lo, hi in zip(self.min_e, self.max_e, strict=True)):
            raise MessageError(join(path, "min_e"), "above max_e in some round")
        if self.changes and len(self.changes) != k:
            raise MessageError(join(path, "changes"), f"{len(self.changes)} rounds, max_e {k}: not the same")
        for i, x in enumerate(self.samples):
            if not first <= x.round < first + k:
                where = join(join(join(path, "samples"), i), "round")
                raise MessageError(where, f"{x.round} is not a round of this digest")
        last = first + k - 1
        rounds = [(join(join(path, "empty"), i), r) for i, r in enumerate(self.empty)]
        rounds += [(join(join(join(path, "far"), i), 0), r) for i, (r, _) in enumerate(self.far)]
        for where, r in rounds:
            if not first <= r <= last:
                raise MessageError(where, f"{r} is outside [{first}, {last}]")


@dataclass(frozen=True)
class DigestTruth(Message, what="digest truth"):
    """The orchestrator to one host (``ctrl/truth/<H>``), when a host's death
    changed the truth in force from round ``round`` on: the host's digest
    truths (``TruthSlice``) from that round on (the first at ``round``; the
    earlier ones stand) under version ``version``. The host digests again,
    under it, every round from ``round`` it has already digested
    (``agent.digester``)."""

    host: Annotated[str, Str()]
    version: Annotated[int, Int(1)]
    round: Annotated[int, Int(0)]
    truths: Annotated[tuple[TruthSlice, ...], List(Nested(TruthSlice))]

    @classmethod
    def decode(cls, data: bytes, n_agents: int) -> DigestTruth:  # type: ignore[override]
        """The message, its truths checked against the host's ``n_agents``."""
        msg = super().decode(data)
        _check_truths(msg.truths, "truths", n_agents, msg.round)
        return msg


# -- the recorder's answer on recorder/heard ---------------------------------------
@dataclass(frozen=True)
class Heard(Message):
    """What the recorder holds of one agent (``recorder/heard``): the last
    round it took in (-1: none), how many states, and its states of the
    rounds asked for that its ring still holds (``rounds`` ascending; a
    killed agent's NaN as null)."""

    index: Annotated[int, Int(0)]
    last: Annotated[int, Int(-1)]
    count: Annotated[int, Int(0)]
    rounds: Annotated[tuple[int, ...], List(Int(0))]
    x: Annotated[tuple[float, ...], List(Float(nan=True))]

    def check(self, path: str) -> None:
        if len(self.x) != len(self.rounds):
            raise MessageError(join(path, "x"), f"{len(self.x)} states for {len(self.rounds)} rounds")


@dataclass(frozen=True)
class HeardAnswer(Message, what="recorder/heard answer"):
    agents: Annotated[tuple[Heard, ...], List(Nested(Heard))]


def encode_heard(items: list[Heard]) -> bytes:
    """The recorder's answer on ``recorder/heard``."""
    return HeardAnswer(tuple(items)).encode()


def decode_heard(data: bytes) -> tuple[Heard, ...]:
    return HeardAnswer.decode(data).agents
