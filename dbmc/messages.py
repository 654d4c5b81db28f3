"""The JSON control messages between the processes of a run, defined once.

``dbmc.wire`` is the binary state of an agent; everything else a process
sends another is one of these frozen dataclasses:

    RunDescription  ctrl/config (no parameters)  the run, with its topology
    HostSlice       ctrl/config?host=H           what one agent host needs
    Start           ctrl/start                   t0 of round 0
    Stop            ctrl/stop                    why the run ended, states published
    Truth           truth                        x* of a source set, from a round on
    Event           event/<kind>                 a timeline event as it took effect
    HostStats       host/<H>/stats               an agent host's counters at its end
    Digest          host/<H>/digest              a burst of rounds of one host's agents:
                                                 error extremes, sampled states
    Claim           ctrl/claim (a reply)         the slice a ``--host auto`` host gets
    Rejoin          ctrl/rejoin (a reply)        a dead host's slice and its restart round
    Held            host/<H>/hold (a reply)      the round a held host stopped after

Each has ``encode() -> bytes`` and ``decode(bytes)``. ``decode`` checks every
field (type, range, finite, size) and the exact field set, and raises
``MessageError(field, problem)`` — the only exception malformed input can
raise — so a process drops and counts what it cannot read instead of dying.
An ``Event``'s fields depend on its kind (``EVENT_FIELDS``): a new kind of
event is one more entry there, not a new message type.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

from dbmc.errors import DbmcError

FORMAT = 1

#: Bounds on what a message may hold: beyond them it is malformed, not big.
MAX_BYTES = 256 << 20
MAX_ITEMS = 1 << 24
MAX_STR = 256
MAX_INT = 1 << 53
MAX_JSON_DEPTH = 16

T = TypeVar("T")


class MessageError(DbmcError):
    """A control message that does not parse; ``field`` names where (dotted path)."""

    def __init__(self, field_: str, problem: str) -> None:
        super().__init__(f"{field_}: {problem}")
        self.field = field_
        self.problem = problem


# -- reading JSON values with checks -------------------------------------------
def _load(data: bytes, what: str) -> dict[str, Any]:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise MessageError(what, f"payload is {type(data).__name__}, not bytes")
    if len(data) > MAX_BYTES:
        raise MessageError(what, f"{len(data)} bytes, more than {MAX_BYTES}")
    try:
        obj = json.loads(bytes(data))  # NaN and Infinity parse; the field checks refuse them by name
    except (ValueError, RecursionError) as exc:
        raise MessageError(what, f"not JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise MessageError(what, f"a JSON {type(obj).__name__}, not an object")
    return obj


def _fields(d: Any, path: str, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> dict[str, Any]:
    """``d`` as an object holding every ``required`` field, maybe some ``optional``, nothing else."""
    if not isinstance(d, dict):
        raise MessageError(path or "message", f"a {type(d).__name__}, not an object")
    for name in required:
        if name not in d:
            raise MessageError(_join(path, name), "missing")
    allowed = set(required) | set(optional)
    for name in d:
        if name not in allowed:
            raise MessageError(_join(path, str(name)), "unknown field")
    return d


def _join(path: str, name: str | int) -> str:
    if isinstance(name, int):
        return f"{path}[{name}]"
    return f"{path}.{name}" if path else name


def _int(v: Any, path: str, lo: int = -MAX_INT, hi: int = MAX_INT) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise MessageError(path, f"{v!r:.40} is not an integer")
    if not lo <= v <= hi:
        raise MessageError(path, f"{v} is outside [{lo}, {hi}]")
    return v


def _float(v: Any, path: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise MessageError(path, f"{v!r:.40} is not a number")
    if isinstance(v, int) and abs(v) > MAX_INT:
        raise MessageError(path, f"{v} is too large")
    x = float(v)
    if not math.isfinite(x):
        raise MessageError(path, f"{x} is not finite")
    if not lo <= x <= hi:
        raise MessageError(path, f"{x} is outside [{lo}, {hi}]")
    return x


def _opt_float(v: Any, path: str) -> float | None:
    return None if v is None else _float(v, path)


def _bool(v: Any, path: str) -> bool:
    if not isinstance(v, bool):
        raise MessageError(path, f"{v!r:.40} is not true or false")
    return v


def _str(v: Any, path: str, choices: tuple[str, ...] = (), max_len: int = MAX_STR) -> str:
    if not isinstance(v, str):
        raise MessageError(path, f"{v!r:.40} is not a string")
    if len(v) > max_len:
        raise MessageError(path, f"a string of {len(v)} characters, more than {max_len}")
    if choices and v not in choices:
        raise MessageError(path, f"{v!r} is not one of {', '.join(choices)}")
    return v


def _list(v: Any, path: str, item: Callable[[Any, str], T], max_len: int = MAX_ITEMS) -> tuple[T, ...]:
    if not isinstance(v, list):
        raise MessageError(path, f"{v!r:.40} is not a list")
    if len(v) > max_len:
        raise MessageError(path, f"{len(v)} items, more than {max_len}")
    return tuple(item(x, _join(path, i)) for i, x in enumerate(v))


def _ids(v: Any, path: str) -> tuple[str, ...]:
    return _list(v, path, _str)


def _scalars(v: Any, path: str) -> dict[str, float | int | str]:
    """A flat object of names to numbers or strings (gain and perturbation parameters)."""
    if not isinstance(v, dict):
        raise MessageError(path, f"{v!r:.40} is not an object")
    if len(v) > 64:
        raise MessageError(path, f"{len(v)} entries, more than 64")
    out: dict[str, float | int | str] = {}
    for k, x in v.items():
        p = _join(path, k)
        _str(k, p)
        if isinstance(x, str):
            out[k] = _str(x, p, max_len=4096)
        elif isinstance(x, int) and not isinstance(x, bool):
            out[k] = _int(x, p)
        else:
            out[k] = _float(x, p)
    return out


def _json_value(v: Any, path: str, depth: int = 0) -> Any:
    """Any JSON value, bounded in depth and free of non-finite numbers (the scenario)."""
    if depth > MAX_JSON_DEPTH:
        raise MessageError(path, f"nested deeper than {MAX_JSON_DEPTH}")
    if isinstance(v, dict):
        for k, x in v.items():
            _json_value(x, _join(path, k), depth + 1)
    elif isinstance(v, list):
        for i, x in enumerate(v):
            _json_value(x, _join(path, i), depth + 1)
    elif isinstance(v, float) and not math.isfinite(v):
        raise MessageError(path, f"{v} is not finite")
    return v


def _gain(v: Any, path: str) -> dict[str, float | int | str]:
    from dbmc.gains import from_params

    params = _scalars(v, path)
    try:
        from_params(params)
    except Exception as exc:  # an 'expr:' TBG is evaluated while checked: it may fail any way
        raise MessageError(path, f"not a gain ({exc})") from None
    return params


def _perturbation(v: Any, path: str) -> dict[str, float | int | str]:
    from dbmc.perturb import PerturbationSpec

    params = _scalars(v, path)
    try:
        PerturbationSpec(**params)  # type: ignore[arg-type]
    except (DbmcError, ValueError, TypeError) as exc:
        raise MessageError(path, f"not a perturbation ({exc})") from None
    return params


def _dumps(obj: dict[str, Any]) -> bytes:
    return json.dumps(obj, allow_nan=False).encode()


# -- the run description (the orchestrator's ctrl/config) ---------------------
CLOCKS = ("lockstep", "realtime")


@dataclass(frozen=True)
class TimelineEntry:
    """A planned event of the run: from ``round`` on, these sources / the perturbation on or off."""

    round: int
    t: float
    sources: tuple[str, ...] | None = None
    perturbation: bool | None = None

    def to_obj(self) -> dict[str, Any]:
        return {
            "round": self.round,
            "t": self.t,
            "sources": None if self.sources is None else list(self.sources),
            "perturbation": self.perturbation,
        }

    @staticmethod
    def from_obj(v: Any, path: str) -> TimelineEntry:
        d = _fields(v, path, ("round", "t", "sources", "perturbation"))
        src = d["sources"]
        pert = d["perturbation"]
        return TimelineEntry(
            _int(d["round"], _join(path, "round"), 0),
            _float(d["t"], _join(path, "t"), 0.0),
            None if src is None else _ids(src, _join(path, "sources")),
            None if pert is None else _bool(pert, _join(path, "perturbation")),
        )


@dataclass(frozen=True)
class RunDescription:
    """The run as every tool sees it: its topology (node ids, undirected edges
    ``(i, j, weight)`` by node index with i < j, positions or None) and what
    the error curves need, and the scenario it came from (plain data)."""

    run: str
    ids: tuple[str, ...]
    edges: tuple[tuple[int, int, float], ...]
    positions: tuple[tuple[float, float], ...] | None
    gain: dict[str, float | int | str]
    dt: float
    rounds: int
    clock: str
    speed: float
    sources: tuple[str, ...]
    timeline: tuple[TimelineEntry, ...]
    scenario: dict[str, Any] = field(default_factory=dict)

    def to_obj(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "run": self.run,
            "ids": list(self.ids),
            "edges": [list(e) for e in self.edges],
            "positions": None if self.positions is None else [list(p) for p in self.positions],
            "gain": dict(self.gain),
            "dt": self.dt,
            "rounds": self.rounds,
            "clock": self.clock,
            "speed": self.speed,
            "sources": list(self.sources),
            "timeline": [e.to_obj() for e in self.timeline],
            "scenario": self.scenario,
        }

    def encode(self) -> bytes:
        return _dumps(self.to_obj())

    @staticmethod
    def decode(data: bytes) -> RunDescription:
        return RunDescription.from_obj(_load(data, "run description"))

    @staticmethod
    def from_obj(obj: Any) -> RunDescription:
        d = _fields(
            obj,
            "",
            ("format", "run", "ids", "edges", "positions", "gain", "dt", "rounds", "clock", "speed",
             "sources", "timeline", "scenario"),
        )
        _int(d["format"], "format", FORMAT, FORMAT)
        ids = _ids(d["ids"], "ids")
        n = len(ids)
        if len(set(ids)) != n:
            raise MessageError("ids", "node ids repeat")

        def edge(v: Any, path: str) -> tuple[int, int, float]:
            if not isinstance(v, list) or len(v) != 3:
                raise MessageError(path, "not an edge [i, j, weight]")
            i, j = _int(v[0], _join(path, 0), 0, n - 1), _int(v[1], _join(path, 1), 0, n - 1)
            if i >= j:
                raise MessageError(path, f"edge ({i}, {j}) is not i < j")
            return i, j, _float(v[2], _join(path, 2), 0.0)

        def point(v: Any, path: str) -> tuple[float, float]:
            if not isinstance(v, list) or len(v) != 2:
                raise MessageError(path, "not a position [x, y]")
            return _float(v[0], _join(path, 0)), _float(v[1], _join(path, 1))

        pos = d["positions"]
        positions = None if pos is None else _list(pos, "positions", point)
        if positions is not None and len(positions) != n:
            raise MessageError("positions", f"{len(positions)} positions for {n} nodes")
        sources = _ids(d["sources"], "sources")
        unknown = set(sources) - set(ids)
        if unknown:
            raise MessageError("sources", f"not nodes of the run: {', '.join(sorted(unknown))}")
        scenario = _json_value(d["scenario"], "scenario")
        if not isinstance(scenario, dict):
            raise MessageError("scenario", "not an object")
        return RunDescription(
            run=_str(d["run"], "run"),
            ids=ids,
            edges=_list(d["edges"], "edges", edge),
            positions=positions,
            gain=_gain(d["gain"], "gain"),
            dt=_float(d["dt"], "dt", 0.0),
            rounds=_int(d["rounds"], "rounds", 0),
            clock=_str(d["clock"], "clock", CLOCKS),
            speed=_float(d["speed"], "speed", 0.0),
            sources=sources,
            timeline=_list(d["timeline"], "timeline", TimelineEntry.from_obj),
            scenario=scenario,
        )


# -- one host's slice -----------------------------------------------------------
@dataclass(frozen=True)
class LinkIn:
    """One incoming link of an agent: from node ``source`` (index ``source_index``)."""

    source: str
    source_index: int
    weight: float
    delay: int
    jitter: int
    loss: float
    key: int

    def to_obj(self) -> dict[str, Any]:
        return {
            "from": self.source,
            "from_index": self.source_index,
            "weight": self.weight,
            "delay": self.delay,
            "jitter": self.jitter,
            "loss": self.loss,
            "key": self.key,
        }

    @staticmethod
    def from_obj(v: Any, path: str) -> LinkIn:
        d = _fields(v, path, ("from", "from_index", "weight", "delay", "jitter", "loss", "key"))
        j = lambda name: _join(path, name)  # noqa: E731
        return LinkIn(
            _str(d["from"], j("from")),
            _int(d["from_index"], j("from_index"), 0, MAX_ITEMS),
            _float(d["weight"], j("weight"), 0.0),
            _int(d["delay"], j("delay"), 0, 1 << 20),
            _int(d["jitter"], j("jitter"), 0, 1 << 20),
            _float(d["loss"], j("loss"), 0.0, 1.0),
            _int(d["key"], j("key"), 0, (1 << 64) - 1),
        )


@dataclass(frozen=True)
class AgentSlice:
    id: str
    index: int
    x0: float
    source: bool
    links: tuple[LinkIn, ...]

    def to_obj(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "index": self.index,
            "x0": self.x0,
            "source": self.source,
            "links": [lk.to_obj() for lk in self.links],
        }

    @staticmethod
    def from_obj(v: Any, path: str) -> AgentSlice:
        d = _fields(v, path, ("id", "index", "x0", "source", "links"))
        j = lambda name: _join(path, name)  # noqa: E731
        return AgentSlice(
            _str(d["id"], j("id")),
            _int(d["index"], j("index"), 0, MAX_ITEMS),
            _float(d["x0"], j("x0")),
            _bool(d["source"], j("source")),
            _list(d["links"], j("links"), LinkIn.from_obj),
        )


@dataclass(frozen=True)
class FlagChange:
    """From ``round`` on: which of the host's agents are sources (if given),
    the perturbation on or off (if given)."""

    round: int
    sources: tuple[str, ...] | None = None
    perturbation: bool | None = None

    def to_obj(self) -> dict[str, Any]:
        out: dict[str, Any] = {"round": self.round}
        if self.sources is not None:
            out["sources"] = list(self.sources)
        if self.perturbation is not None:
            out["perturbation"] = self.perturbation
        return out

    @staticmethod
    def from_obj(v: Any, path: str) -> FlagChange:
        d = _fields(v, path, ("round",), ("sources", "perturbation"))
        return FlagChange(
            _int(d["round"], _join(path, "round"), 0),
            None if d.get("sources") is None else _ids(d["sources"], _join(path, "sources")),
            None if d.get("perturbation") is None else _bool(d["perturbation"], _join(path, "perturbation")),
        )


@dataclass(frozen=True)
class FaultIn:
    """One scheduled fault as a host needs it: the ``[[timeline]]`` table
    (``dbmc.faults.FaultSpec.to_entry``), its round (and a burst's end
    round), the nodes it names (global indices), the host's incoming slots it
    touches (global slot indices), and the restart states of the host's
    restarted agents that the orchestrator computed (``[node, x]``)."""

    entry: dict[str, Any]
    round: int
    until: int
    nodes: tuple[int, ...]
    slots: tuple[int, ...]
    values: tuple[tuple[int, float], ...] = ()

    def to_obj(self) -> dict[str, Any]:
        return {
            "entry": self.entry,
            "round": self.round,
            "until": self.until,
            "nodes": list(self.nodes),
            "slots": list(self.slots),
            "values": [list(v) for v in self.values],
        }

    @staticmethod
    def from_obj(v: Any, path: str) -> FaultIn:
        d = _fields(v, path, ("entry", "round", "until", "nodes", "slots", "values"))
        j = lambda name: _join(path, name)  # noqa: E731
        if not isinstance(d["entry"], dict):
            raise MessageError(j("entry"), "not an object")

        def value(x: Any, p: str) -> tuple[int, float]:
            if not isinstance(x, list) or len(x) != 2:
                raise MessageError(p, "not a pair [node, x]")
            return _int(x[0], _join(p, 0), 0, MAX_ITEMS), _float(x[1], _join(p, 1))

        index = lambda x, p: _int(x, p, 0, MAX_INT)  # noqa: E731
        return FaultIn(
            _json_value(d["entry"], j("entry")),
            _int(d["round"], j("round"), 0),
            _int(d["until"], j("until"), 0),
            _list(d["nodes"], j("nodes"), index),
            _list(d["slots"], j("slots"), index),
            _list(d["values"], j("values"), value),
        )


@dataclass(frozen=True)
class HostFaults:
    """The fault schedule as one host sees it: the graph's size (node status
    is kept for every node), the global index of each of its incoming slots
    (in slice order), the burst seed, and the faults."""

    n: int
    n_slots: int
    seed: int
    slots: tuple[int, ...]
    faults: tuple[FaultIn, ...]

    def to_obj(self) -> dict[str, Any]:
        return {
            "n": self.n,
            "n_slots": self.n_slots,
            "seed": self.seed,
            "slots": list(self.slots),
            "faults": [f.to_obj() for f in self.faults],
        }

    @staticmethod
    def from_obj(v: Any, path: str) -> HostFaults:
        d = _fields(v, path, ("n", "n_slots", "seed", "slots", "faults"))
        j = lambda name: _join(path, name)  # noqa: E731
        return HostFaults(
            _int(d["n"], j("n"), 1, MAX_ITEMS),
            _int(d["n_slots"], j("n_slots"), 0, MAX_ITEMS),
            _int(d["seed"], j("seed"), 0, (1 << 64) - 1),
            _list(d["slots"], j("slots"), lambda x, p: _int(x, p, 0, MAX_ITEMS)),
            _list(d["faults"], j("faults"), FaultIn.from_obj),
        )


@dataclass(frozen=True)
class HostSlice:
    """What one agent host needs for its agents, and nothing global
    (``dbmc.runconfig.HostConfig`` is its compiled form)."""

    run: str
    gain: dict[str, float | int | str]
    dt: float
    rounds: int
    clock: str
    speed: float
    absolute: bool
    seed: int
    perturbation: dict[str, float | int | str]
    events: tuple[FlagChange, ...]
    agents: tuple[AgentSlice, ...]
    truths: tuple[TruthSlice, ...]  # x* of these agents per source set, in round order
    sample_every: int  # the digests carry the states of every such round and the last (0: none)
    faults: HostFaults | None = None  # None: the run has no scheduled faults
    digests: bool = True  # False: the orchestrator follows the states (orchestrator.collector), send none

    def to_obj(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "run": self.run,
            "gain": dict(self.gain),
            "dt": self.dt,
            "rounds": self.rounds,
            "clock": self.clock,
            "speed": self.speed,
            "absolute": self.absolute,
            "seed": self.seed,
            "perturbation": dict(self.perturbation),
            "events": [e.to_obj() for e in self.events],
            "agents": [a.to_obj() for a in self.agents],
            "truths": [t.to_obj() for t in self.truths],
            "sample_every": self.sample_every,
            **({} if self.faults is None else {"faults": self.faults.to_obj()}),
            "digests": self.digests,
        }

    def encode(self) -> bytes:
        return _dumps(self.to_obj())

    @staticmethod
    def decode(data: bytes) -> HostSlice:
        return HostSlice.from_obj(_load(data, "host slice"))

    @staticmethod
    def from_obj(obj: Any) -> HostSlice:
        d = _fields(
            obj,
            "",
            ("format", "run", "gain", "dt", "rounds", "clock", "speed", "absolute", "seed",
             "perturbation", "events", "agents", "truths", "sample_every", "digests"),
            ("faults",),
        )
        _int(d["format"], "format", FORMAT, FORMAT)
        return HostSlice(
            run=_str(d["run"], "run"),
            gain=_gain(d["gain"], "gain"),
            dt=_float(d["dt"], "dt", 0.0),
            rounds=_int(d["rounds"], "rounds", 0),
            clock=_str(d["clock"], "clock", CLOCKS),
            speed=_float(d["speed"], "speed", 0.0),
            absolute=_bool(d["absolute"], "absolute"),
            seed=_int(d["seed"], "seed", 0, (1 << 64) - 1),
            perturbation=_perturbation(d["perturbation"], "perturbation"),
            events=_list(d["events"], "events", FlagChange.from_obj),
            agents=_list(d["agents"], "agents", AgentSlice.from_obj),
            truths=_truth_slices(d["truths"], "truths", len(d["agents"])),
            sample_every=_int(d["sample_every"], "sample_every", 0),
            faults=None if "faults" not in d else HostFaults.from_obj(d["faults"], "faults"),
            digests=_bool(d["digests"], "digests"),
        )


@dataclass(frozen=True)
class TruthSlice:
    """x* of one host's agents (slice order) for the truth in force from
    ``round`` on; under faults (``dbmc.digest.truth_rows``) also the agents
    (positions in the slice) the error metrics do not count (``skip``: dead,
    crashed, frozen, unreachable; their x* is a placeholder 0) and those
    without a path to a live source (``far``: ``far_min``)."""

    round: int
    x_star: tuple[float, ...]
    skip: tuple[int, ...] = ()
    far: tuple[int, ...] = ()

    def to_obj(self) -> dict[str, Any]:
        extra = {k: list(v) for k, v in (("skip", self.skip), ("far", self.far)) if v}
        return {"round": self.round, "x_star": list(self.x_star), **extra}

    @staticmethod
    def from_obj(v: Any, path: str) -> TruthSlice:
        d = _fields(v, path, ("round", "x_star"), ("skip", "far"))
        x_star = _list(d["x_star"], _join(path, "x_star"), _float)

        def positions(name: str) -> tuple[int, ...]:
            where = _join(path, name)
            return _list(d.get(name, []), where, lambda x, w: _int(x, w, 0, max(0, len(x_star) - 1)))

        first = _int(d["round"], _join(path, "round"), 0)
        return TruthSlice(first, x_star, positions("skip"), positions("far"))


def _truth_slices(v: Any, path: str, n_agents: int, first: int = 0) -> tuple[TruthSlice, ...]:
    out = _list(v, path, TruthSlice.from_obj)
    if not out or out[0].round != first:
        raise MessageError(path, f"must start with the truth of round {first}")
    for i, t in enumerate(out):
        if len(t.x_star) != n_agents:
            where = _join(_join(path, i), "x_star")
            raise MessageError(where, f"{len(t.x_star)} values for {n_agents} agents")
        if i and t.round <= out[i - 1].round:
            raise MessageError(_join(_join(path, i), "round"), "not after the round before")
    return out


@dataclass(frozen=True)
class Claim:
    """The orchestrator's answer to a ``--host auto`` host: the slice it got."""

    host: str

    def encode(self) -> bytes:
        return _dumps({"host": self.host})

    @staticmethod
    def decode(data: bytes) -> Claim:
        d = _fields(_load(data, "claim"), "", ("host",))
        return Claim(_str(d["host"], "host"))


#: How a refusal on ctrl/rejoin that may pass ends (the host is not yet
#: declared dead, its kill not yet in effect, another host rejoining): the
#: rejoining host asks again until its ``--config-timeout``.
REJOIN_LATER = "ask again in a moment"


@dataclass(frozen=True)
class Rejoin:
    """The orchestrator's answer to a dead host's new process: its slice
    (its schedule holds the restart fault, with the restart states) and the
    round ``round`` its agents restart at."""

    round: int
    slice: HostSlice

    def encode(self) -> bytes:
        return _dumps({"round": self.round, "slice": self.slice.to_obj()})

    @staticmethod
    def decode(data: bytes) -> Rejoin:
        d = _fields(_load(data, "rejoin"), "", ("round", "slice"))
        try:
            piece = HostSlice.from_obj(d["slice"])
        except MessageError as exc:  # named by its path in this message
            raise MessageError(f"slice.{exc.field}" if exc.field else "slice", exc.problem) from None
        return Rejoin(_int(d["round"], "round", 0), piece)


@dataclass(frozen=True)
class Held:
    """A host's answer on ``host/<H>/hold``: it holds after round ``round``
    (or, released, goes on from it)."""

    host: str
    round: int

    def encode(self) -> bytes:
        return _dumps({"host": self.host, "round": self.round})

    @staticmethod
    def decode(data: bytes) -> Held:
        d = _fields(_load(data, "held"), "", ("host", "round"))
        return Held(_str(d["host"], "host"), _int(d["round"], "round", 0))


# -- start, stop --------------------------------------------------------------
@dataclass(frozen=True)
class Start:
    """Round 0 is at wall time ``t0`` (Unix seconds; the realtime clock ticks from it)."""

    t0: float

    def encode(self) -> bytes:
        return _dumps({"t0": self.t0})

    @staticmethod
    def decode(data: bytes) -> Start:
        d = _fields(_load(data, "start"), "", ("t0",))
        return Start(_float(d["t0"], "t0", 0.0))


@dataclass(frozen=True)
class Stop:
    """The run is over (``reason``); the agents published ``published`` states in all."""

    reason: str
    published: int

    def encode(self) -> bytes:
        return _dumps({"reason": self.reason, "published": self.published})

    @staticmethod
    def decode(data: bytes) -> Stop:
        d = _fields(_load(data, "stop"), "", ("reason", "published"))
        return Stop(_str(d["reason"], "reason"), _int(d["published"], "published", 0))


# -- truth ------------------------------------------------------------------------
@dataclass(frozen=True)
class Truth:
    """x* of the source set ``sources``, in effect from ``round`` (sim time ``t``) on."""

    round: int
    t: float
    sources: tuple[str, ...]
    x_star: tuple[float, ...]
    diameter: int
    zeta: float | None

    def to_obj(self) -> dict[str, Any]:
        return {
            "round": self.round,
            "t": self.t,
            "sources": list(self.sources),
            "x_star": list(self.x_star),
            "diameter": self.diameter,
            "zeta": self.zeta,
        }

    def encode(self) -> bytes:
        return _dumps(self.to_obj())

    @staticmethod
    def decode(data: bytes) -> Truth:
        return Truth.from_obj(_load(data, "truth"))

    @staticmethod
    def from_obj(obj: Any) -> Truth:
        d = _fields(obj, "", ("round", "t", "sources", "x_star", "diameter", "zeta"))
        return Truth(
            _int(d["round"], "round", 0),
            _float(d["t"], "t", 0.0),
            _ids(d["sources"], "sources"),
            _list(d["x_star"], "x_star", _float),
            _int(d["diameter"], "diameter", 0),
            _opt_float(d["zeta"], "zeta"),
        )


# -- timeline events ---------------------------------------------------------------
def _links(v: Any, path: str) -> tuple[tuple[str, str], ...]:
    def link(x: Any, p: str) -> tuple[str, str]:
        if not isinstance(x, list) or len(x) != 2:
            raise MessageError(p, "not a link [from, to]")
        return _str(x[0], _join(p, 0)), _str(x[1], _join(p, 1))

    return _list(v, path, link)


#: Each field an event may carry, and how it is read.
EVENT_FIELD_TYPES: dict[str, Callable[[Any, str], Any]] = {
    "sources": _ids,
    "on": _bool,
    "nodes": _ids,
    "links": _links,
    "value": _float,
    "fault": lambda v, p: _json_value(_fields(v, p, ("t",), _FAULT_KEYS), p),
}
#: The keys a fault's ``[[timeline]]`` table may hold (``dbmc.faults``).
_FAULT_KINDS = ("kill", "restart", "cut", "heal", "partition", "heal_partition", "freeze", "thaw", "loss",
                "weights", "crash")
_FAULT_KEYS = (*_FAULT_KINDS, "state", "directed", "until", "links")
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
class Event:
    """A timeline event of ``kind`` as it took effect at ``round`` (sim time
    ``t``); ``fields`` holds what ``EVENT_FIELDS[kind]`` names."""

    round: int
    t: float
    kind: str
    fields: dict[str, Any]

    def __post_init__(self) -> None:
        _check_event(self.kind, self.fields)

    def to_obj(self) -> dict[str, Any]:
        out: dict[str, Any] = {"round": self.round, "t": self.t, "kind": self.kind}
        for k, v in self.fields.items():
            out[k] = [list(x) if isinstance(x, tuple) else x for x in v] if isinstance(v, tuple) else v
        return out

    def encode(self) -> bytes:
        return _dumps(self.to_obj())

    @staticmethod
    def decode(data: bytes) -> Event:
        d = _load(data, "event")
        kind = _str(_fields(d, "", ("round", "t", "kind"), tuple(EVENT_FIELD_TYPES))["kind"], "kind",
                    tuple(EVENT_FIELDS))
        _fields(d, "", ("round", "t", "kind", *EVENT_FIELDS[kind]))
        return Event(
            _int(d["round"], "round", 0),
            _float(d["t"], "t", 0.0),
            kind,
            {name: EVENT_FIELD_TYPES[name](d[name], name) for name in EVENT_FIELDS[kind]},
        )


def _check_event(kind: str, fields_: dict[str, Any]) -> None:
    want = EVENT_FIELDS.get(kind)
    if want is None:
        raise MessageError("kind", f"{kind!r} is not one of {', '.join(EVENT_FIELDS)}")
    if set(fields_) != set(want):
        raise MessageError("fields", f"a {kind} event carries {', '.join(want)}, not {', '.join(fields_)}")


# -- host stats ----------------------------------------------------------------------
@dataclass(frozen=True)
class HostStats:
    """An agent host's counters at its end (``dbmc launch`` prints one row per host)."""

    host: str
    agents: int
    rounds: int
    sent: int
    received: int
    received_remote: int
    used: int
    dropped: dict[str, int]
    malformed_ctrl: int
    missed_ticks: int
    peak_rss_mb: float
    cpu_s: float  # the host's CPU time from ctrl/start to its end
    wall_s: float
    reason: str

    def to_obj(self) -> dict[str, Any]:
        return {
            "host": self.host,
            "agents": self.agents,
            "rounds": self.rounds,
            "sent": self.sent,
            "received": self.received,
            "received_remote": self.received_remote,
            "used": self.used,
            "dropped": dict(self.dropped),
            "malformed_ctrl": self.malformed_ctrl,
            "missed_ticks": self.missed_ticks,
            "peak_rss_mb": self.peak_rss_mb,
            "cpu_s": self.cpu_s,
            "wall_s": self.wall_s,
            "reason": self.reason,
        }

    def encode(self) -> bytes:
        return _dumps(self.to_obj())

    @staticmethod
    def decode(data: bytes) -> HostStats:
        counts = ("agents", "rounds", "sent", "received", "received_remote", "used", "malformed_ctrl",
                  "missed_ticks")
        names = ("host", *counts, "dropped", "peak_rss_mb", "cpu_s", "wall_s", "reason")
        d = _fields(_load(data, "host stats"), "", names)
        dropped = d["dropped"]
        if not isinstance(dropped, dict) or len(dropped) > 64:
            raise MessageError("dropped", "not an object of at most 64 counts")
        return HostStats(
            host=_str(d["host"], "host"),
            dropped={_str(k, "dropped"): _int(v, _join("dropped", k), 0) for k, v in dropped.items()},
            peak_rss_mb=_float(d["peak_rss_mb"], "peak_rss_mb", 0.0),
            cpu_s=_float(d["cpu_s"], "cpu_s", 0.0),
            wall_s=_float(d["wall_s"], "wall_s", 0.0),
            reason=_str(d["reason"], "reason"),
            **{name: _int(d[name], name, 0) for name in counts},
        )


# -- digests ----------------------------------------------------------------------
#: At most this many rounds in one digest (a host publishes one per burst).
MAX_DIGEST_ROUNDS = 4096


@dataclass(frozen=True)
class Sample:
    """The states of one host's agents (slice order) at a sampled round."""

    round: int
    x: tuple[float, ...]

    def to_obj(self) -> dict[str, Any]:
        # A killed agent's state is NaN; JSON has no NaN: null stands for it.
        return {"round": self.round, "x": [None if v != v else v for v in self.x]}

    @staticmethod
    def from_obj(v: Any, path: str) -> Sample:
        d = _fields(v, path, ("round", "x"))
        x = _list(d["x"], _join(path, "x"), lambda v, w: math.nan if v is None else _float(v, w))
        return Sample(_int(d["round"], _join(path, "round"), 0), x)


@dataclass(frozen=True)
class Digest:
    """Rounds ``round`` .. ``round + len(max_e) - 1`` of one host's agents:
    per round the largest and smallest error x - x* (truth in force), and the
    states at the sampled rounds among them. The orchestrator combines the
    hosts' digests of a round into the round's global extremes (exact: max
    and min of the hosts' max and min)."""

    host: str
    round: int
    max_e: tuple[float, ...]
    min_e: tuple[float, ...]
    samples: tuple[Sample, ...]
    #: The host's truth version (``DigestTruth``): 0 as sliced, one more per
    #: update a host's death brought.
    version: int = 0
    #: Rounds (absolute) in which the host counted no agent (their max_e and min_e are 0, not used).
    empty: tuple[int, ...] = ()
    #: (round, smallest state of the host's unreachable agents) where it has any (``far_min``).
    far: tuple[tuple[int, float], ...] = ()

    def to_obj(self) -> dict[str, Any]:
        extra: dict[str, Any] = {"version": self.version} if self.version else {}
        if self.empty:
            extra["empty"] = list(self.empty)
        if self.far:
            extra["far"] = [list(f) for f in self.far]
        return {
            "host": self.host,
            "round": self.round,
            "max_e": list(self.max_e),
            "min_e": list(self.min_e),
            "samples": [x.to_obj() for x in self.samples],
            **extra,
        }

    def encode(self) -> bytes:
        return _dumps(self.to_obj())

    @staticmethod
    def decode(data: bytes) -> Digest:
        required = ("host", "round", "max_e", "min_e", "samples")
        d = _fields(_load(data, "digest"), "", required, ("version", "empty", "far"))
        first = _int(d["round"], "round", 0)
        max_e = _list(d["max_e"], "max_e", _float, MAX_DIGEST_ROUNDS)
        min_e = _list(d["min_e"], "min_e", _float, MAX_DIGEST_ROUNDS)
        if not max_e or len(min_e) != len(max_e):
            raise MessageError("min_e", f"{len(min_e)} rounds, max_e {len(max_e)}: not the same, or none")
        if any(lo > hi for lo, hi in zip(min_e, max_e, strict=True)):
            raise MessageError("min_e", "above max_e in some round")
        samples = _list(d["samples"], "samples", Sample.from_obj, MAX_DIGEST_ROUNDS)
        for i, x in enumerate(samples):
            if not first <= x.round < first + len(max_e):
                where = _join(_join("samples", i), "round")
                raise MessageError(where, f"{x.round} is not a round of this digest")
        last = first + len(max_e) - 1
        empty = _list(d.get("empty", []), "empty", lambda v, w: _int(v, w, first, last), MAX_DIGEST_ROUNDS)

        def far(v: Any, w: str) -> tuple[int, float]:
            if not isinstance(v, list) or len(v) != 2:
                raise MessageError(w, f"{v!r:.40} is not a [round, x] pair")
            return _int(v[0], _join(w, 0), first, last), _float(v[1], _join(w, 1))

        return Digest(
            _str(d["host"], "host"),
            first,
            max_e,
            min_e,
            samples,
            _int(d.get("version", 0), "version", 0),
            empty,
            _list(d.get("far", []), "far", far, MAX_DIGEST_ROUNDS),
        )


@dataclass(frozen=True)
class DigestTruth:
    """The orchestrator to one host (``ctrl/truth/<H>``), when a host's death
    changed the truth in force from round ``round`` on: the host's digest
    truths (``TruthSlice``) from that round on (the first at ``round``; the
    earlier ones stand) under version ``version``. The host digests again,
    under it, every round from ``round`` it has already digested
    (``agent.digester``)."""

    host: str
    version: int
    round: int
    truths: tuple[TruthSlice, ...]

    def encode(self) -> bytes:
        return _dumps(
            {
                "host": self.host,
                "version": self.version,
                "round": self.round,
                "truths": [t.to_obj() for t in self.truths],
            }
        )

    @staticmethod
    def decode(data: bytes, n_agents: int) -> DigestTruth:
        d = _fields(_load(data, "digest truth"), "", ("host", "version", "round", "truths"))
        first = _int(d["round"], "round", 0)
        truths = _truth_slices(d["truths"], "truths", n_agents, first)
        return DigestTruth(_str(d["host"], "host"), _int(d["version"], "version", 1), first, truths)


@dataclass(frozen=True)
class Heard:
    """What the recorder holds of one agent (``recorder/heard``): the last
    round it took in (-1: none), how many states, and its states of the
    rounds asked for that its ring still holds (``rounds`` ascending)."""

    index: int
    last: int
    count: int
    rounds: tuple[int, ...]
    x: tuple[float, ...]

    def to_obj(self) -> dict[str, Any]:
        return {"index": self.index, "last": self.last, "count": self.count, "rounds": list(self.rounds),
                "x": list(self.x)}

    @staticmethod
    def from_obj(v: Any, path: str) -> Heard:
        d = _fields(v, path, ("index", "last", "count", "rounds", "x"))
        rounds = _list(d["rounds"], _join(path, "rounds"), lambda r, w: _int(r, w, 0))
        # A killed agent's state is NaN on the wire; JSON has no NaN: null stands for it.
        x = _list(d["x"], _join(path, "x"), lambda v, w: math.nan if v is None else _float(v, w))
        if len(x) != len(rounds):
            raise MessageError(_join(path, "x"), f"{len(x)} states for {len(rounds)} rounds")
        return Heard(_int(d["index"], _join(path, "index"), 0), _int(d["last"], _join(path, "last"), -1),
                     _int(d["count"], _join(path, "count"), 0), rounds, x)


def encode_heard(items: list[Heard]) -> bytes:
    """The recorder's answer on ``recorder/heard`` (NaN states as null)."""
    objs = [h.to_obj() for h in items]
    for o in objs:
        o["x"] = [None if v != v else v for v in o["x"]]
    return _dumps({"agents": objs})


def decode_heard(data: bytes) -> tuple[Heard, ...]:
    d = _fields(_load(data, "recorder/heard answer"), "", ("agents",))
    return _list(d["agents"], "agents", Heard.from_obj)
