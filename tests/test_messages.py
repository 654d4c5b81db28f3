"""The control messages (``dbmc.messages``): every type round-trips, and
every malformed form raises ``MessageError`` naming the field — nothing else."""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import math
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbmc import codec
from dbmc import messages as m

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
nonneg = st.floats(min_value=0.0, max_value=1e12, allow_nan=False)
positive = st.floats(min_value=1e-6, max_value=1e6, allow_nan=False)
counts = st.integers(min_value=0, max_value=10**12)
names = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), min_size=1, max_size=12)
id_sets = st.lists(names, max_size=6, unique=True).map(tuple)

gains = st.one_of(
    st.builds(lambda eta: {"kind": "nominal", "eta": eta}, positive),
    st.builds(lambda ts, d: {"kind": "ppt", "Ts": ts, "delta": d, "tbg": "poly6"}, positive, positive),
    st.builds(
        lambda tb, h, g: {"kind": "pt", "Tbar": tb, "h": h, "gamma": g}, positive, st.integers(2, 5), positive
    ),
)
flags = st.one_of(st.none(), st.booleans())


@st.composite
def run_descriptions(draw: Any) -> m.RunDescription:
    ids = draw(st.lists(names, min_size=2, max_size=8, unique=True).map(tuple))
    n = len(ids)
    pairs = draw(st.lists(st.tuples(st.integers(0, n - 2), st.integers(1, n - 1)), max_size=10))
    edges = tuple((min(i, j), max(i, j), draw(nonneg)) for i, j in pairs if i != j)
    pos = draw(st.one_of(st.none(), st.lists(st.tuples(finite, finite), min_size=n, max_size=n).map(tuple)))
    sources = tuple(draw(st.lists(st.sampled_from(ids), max_size=2, unique=True)))
    entry = st.builds(m.TimelineEntry, counts, nonneg, st.one_of(st.none(), id_sets), flags)
    timeline = tuple(draw(st.lists(entry, max_size=3)))
    scenario = draw(st.dictionaries(names, st.one_of(st.integers(-5, 5), names, st.booleans()), max_size=3))
    return m.RunDescription(
        draw(names),
        ids,
        edges,
        pos,
        draw(gains),
        draw(positive),
        draw(counts),
        draw(st.sampled_from(m.CLOCKS)),
        draw(positive),
        sources,
        timeline,
        scenario,
    )


@st.composite
def agents(draw: Any) -> m.Agents:
    """A host's agents as columns: each agent with up to 3 incoming links."""
    n = draw(st.integers(0, 3))
    counts = draw(st.lists(st.integers(0, 3), min_size=n, max_size=n))
    links = sum(counts)
    senders = tuple(draw(st.lists(names, min_size=1 if links else 0, max_size=3)))
    col = st.integers(0, max(0, len(senders) - 1))

    def column(spec: Any, size: int) -> tuple[Any, ...]:
        return tuple(draw(st.lists(spec, min_size=size, max_size=size)))

    return m.Agents(
        column(names, n),
        column(st.integers(0, 1000), n),
        column(finite, n),
        column(st.integers(0, 1), n),
        tuple(int(x) for x in itertools.accumulate([0, *counts])),
        senders,
        column(st.integers(0, 1000), len(senders)),
        column(st.sampled_from(["h0", "h1"]), len(senders)),
        column(col, links),
        column(nonneg, links),
        column(st.integers(0, 50), links),
        column(st.integers(0, 50), links),
        column(st.floats(0.0, 1.0), links),
        column(st.integers(0, 2**64 - 1), links),
    )


flag_changes = st.builds(m.FlagChange, counts, st.one_of(st.none(), id_sets), flags)


@st.composite
def host_slices(draw: Any) -> m.HostSlice:
    ags = draw(agents())
    starts = sorted(set(draw(st.lists(st.integers(1, 10**6), max_size=2))))
    x_star = st.lists(finite, min_size=len(ags.id), max_size=len(ags.id)).map(tuple)
    truths = tuple(m.TruthSlice(k, draw(x_star)) for k in [0, *starts])
    return m.HostSlice(
        draw(names),
        draw(gains),
        draw(positive),
        draw(counts),
        draw(st.sampled_from(m.CLOCKS)),
        draw(positive),
        draw(st.booleans()),
        draw(st.integers(0, 2**64 - 1)),
        {"kind": "none", "low": 1.0, "high": 1.0},
        tuple(draw(st.lists(flag_changes, max_size=3))),
        ags,
        truths,
        draw(st.integers(1, 1000)),
    )


@st.composite
def digests(draw: Any) -> m.Digest:
    first = draw(counts)
    lo = draw(st.lists(finite, min_size=1, max_size=6))
    gaps = draw(st.lists(nonneg, min_size=len(lo), max_size=len(lo)))
    hi = [a + g for a, g in zip(lo, gaps, strict=True)]
    k = len(lo)
    rounds = sorted(set(draw(st.lists(st.integers(first, first + k - 1), max_size=3))))
    samples = tuple(m.Sample(r, tuple(draw(st.lists(finite, max_size=4)))) for r in rounds)
    return m.Digest(draw(names), first, tuple(hi), tuple(lo), samples)


starts = st.builds(m.Start, nonneg)
stops = st.builds(m.Stop, names, counts)
truths = st.builds(
    m.TruthMessage,
    counts,
    nonneg,
    id_sets,
    st.lists(finite, max_size=8).map(tuple),
    counts,
    st.one_of(st.none(), finite),
)
events = st.one_of(
    st.builds(lambda k, t, s: m.EventMessage(k, t, "sources", {"sources": s}), counts, nonneg, id_sets),
    st.builds(
        lambda k, t, on: m.EventMessage(k, t, "perturbation", {"on": on}), counts, nonneg, st.booleans()
    ),
)
host_stats = st.builds(
    m.HostStats,
    names,
    counts,
    counts,
    counts,
    counts,
    counts,
    counts,
    st.dictionaries(names, counts, max_size=5),
    counts,
    counts,
    nonneg,
    nonneg,
    nonneg,
    names,
)
STRATEGIES = {
    m.RunDescription: run_descriptions(),
    m.HostSlice: host_slices(),
    m.Digest: digests(),
    m.Claim: st.builds(m.Claim, names),
    m.Rejoin: st.builds(m.Rejoin, counts, host_slices()),
    m.Held: st.builds(m.Held, names, counts),
    m.Start: starts,
    m.Stop: stops,
    m.TruthMessage: truths,
    m.EventMessage: events,
    m.HostStats: host_stats,
}
TYPES = list(STRATEGIES)


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.__name__)
def test_round_trip(cls: type) -> None:
    @settings(max_examples=60, deadline=None)
    @given(STRATEGIES[cls])
    def check(msg: Any) -> None:
        assert cls.decode(msg.encode()) == msg

    check()


GAIN = {"kind": "nominal", "eta": 1.0}
EXAMPLES: dict[type, Any] = {
    m.RunDescription: m.RunDescription(
        "r",
        ("a", "b"),
        ((0, 1, 1.0),),
        ((0.0, 0.0), (1.0, 0.5)),
        GAIN,
        0.01,
        10,
        "lockstep",
        1.0,
        ("a",),
        (m.TimelineEntry(5, 0.05, ("b",), None),),
        {"name": "x"},
    ),
    m.HostSlice: m.HostSlice(
        "r",
        GAIN,
        0.01,
        10,
        "lockstep",
        1.0,
        False,
        3,
        {"kind": "none"},
        (m.FlagChange(5, ("a",)),),
        m.Agents(
            ("a",), (0,), (2.0,), (1,), (0, 1), ("b",), (1,), ("h1",), (0,), (1.0,), (1,), (0,), (0.0,), (9,)
        ),
        (m.TruthSlice(0, (0.0,)), m.TruthSlice(5, (1.5,))),
        4,
    ),
    m.Digest: m.Digest("h0", 4, (1.0, 0.5), (-0.5, 0.0), (m.Sample(4, (2.0, 1.0)),)),
    m.Claim: m.Claim("h1"),
    m.Held: m.Held("h0", 120),
    m.Start: m.Start(1.5),
    m.Stop: m.Stop("done", 12),
    m.TruthMessage: m.TruthMessage(0, 0.0, ("a",), (0.0, 1.0), 1, 0.5),
    m.EventMessage: m.EventMessage(5, 0.05, "sources", {"sources": ("b",)}),
    m.HostStats: m.HostStats("h0", 2, 10, 22, 40, 20, 40, {"malformed": 0}, 0, 0, 50.0, 0.25, 1.0, "done"),
}


EXAMPLES[m.Rejoin] = m.Rejoin(7, EXAMPLES[m.HostSlice])


def example(cls: type) -> dict[str, Any]:
    """One valid message of ``cls`` as its JSON object."""
    msg = EXAMPLES[cls]
    assert cls.decode(msg.encode()) == msg
    return json.loads(msg.encode())


def wrong_value(v: Any) -> Any:
    """A value of another JSON type than ``v``."""
    return 7 if isinstance(v, str) else "seven"


def raises_on(cls: type, data: bytes, field: str | None = None) -> codec.MessageError:
    with pytest.raises(codec.MessageError) as info:
        cls.decode(data)
    if field is not None:
        assert info.value.field == field or info.value.field.startswith((field + ".", field + "[")), (
            info.value.field,
            field,
        )
    return info.value


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.__name__)
def test_malformed_forms_name_the_field(cls: type) -> None:
    obj = example(cls)
    for data in (b"", b"not json", b"[1, 2]", b'"text"', b"\xff\xfe", b"{" * 100000):
        raises_on(cls, data)
    raises_on(cls, json.dumps({**obj, "extra": 1}).encode(), "extra")
    for name, value in obj.items():
        rest = {k: v for k, v in obj.items() if k != name}
        raises_on(cls, json.dumps(rest).encode(), name)
        raises_on(cls, json.dumps({**obj, name: wrong_value(value)}).encode(), name)
        if isinstance(value, int | float) and not isinstance(value, bool):
            raises_on(cls, json.dumps({**obj, name: 10**30}).encode(), name)
            for constant in ("NaN", "Infinity", "-Infinity"):
                text = json.dumps({**obj, name: 0.5}).replace(": 0.5", f": {constant}")
                raises_on(cls, text.encode(), name)


def test_nested_fields_are_named_by_their_path() -> None:
    obj = example(m.HostSlice)
    columns = m.Agents.from_obj(obj["agents"])
    bad = dataclasses.replace(columns, weight=(-1.0,)).to_obj()
    err = raises_on(m.HostSlice, json.dumps({**obj, "agents": bad}).encode())
    assert err.field == "agents.weight[0]"
    two = dataclasses.replace(columns, delay=(1, 2)).to_obj()
    assert raises_on(m.HostSlice, json.dumps({**obj, "agents": two}).encode()).field == "agents.delay"
    past = dataclasses.replace(columns, column=(3,)).to_obj()
    assert raises_on(m.HostSlice, json.dumps({**obj, "agents": past}).encode()).field == "agents.column"
    ptr = dataclasses.replace(columns, indptr=(1, 1)).to_obj()
    assert raises_on(m.HostSlice, json.dumps({**obj, "agents": ptr}).encode()).field == "agents.indptr"
    key = dataclasses.replace(columns, sender_host=("h1/*",)).to_obj()  # no host id: a key wildcard
    assert raises_on(m.HostSlice, json.dumps({**obj, "agents": key}).encode()).field == "agents.sender_host"
    obj["agents"] = {**obj["agents"], "x0": "not base64!"}
    assert raises_on(m.HostSlice, json.dumps(obj).encode()).field == "agents.x0"
    obj = example(m.RunDescription)
    obj["edges"] = [[0, 5, 1.0]]
    assert raises_on(m.RunDescription, json.dumps(obj).encode()).field == "edges[0][1]"
    ev = {"round": 1, "t": 0.1, "kind": "sources", "on": True}
    assert raises_on(m.EventMessage, json.dumps(ev).encode()).field == "sources"
    ev = {"round": 1, "t": 0.1, "kind": "meteor", "sources": []}
    assert raises_on(m.EventMessage, json.dumps(ev).encode()).field == "kind"
    gain = {**example(m.HostSlice), "gain": {"kind": "ppt", "Ts": -1.0, "delta": 0.1}}
    assert raises_on(m.HostSlice, json.dumps(gain).encode()).field == "gain"
    ids = {**example(m.RunDescription), "ids": ["a", "a"]}
    assert raises_on(m.RunDescription, json.dumps(ids).encode()).field == "ids"


def test_oversized_payloads_are_refused_unread(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(codec, "MAX_BYTES", 64)
    assert raises_on(m.Start, json.dumps({"t0": 1.0, "pad": "x" * 64}).encode()).field == "start"
    long_id = {**example(m.Stop), "reason": "x" * (codec.MAX_STR + 1)}
    monkeypatch.undo()
    assert raises_on(m.Stop, json.dumps(long_id).encode()).field == "reason"


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=20,
)


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.__name__)
def test_anything_else_raises_only_message_error(cls: type) -> None:
    keys_ = list(example(cls))

    @settings(max_examples=80, deadline=None)
    @given(st.dictionaries(st.sampled_from(keys_), json_values, max_size=len(keys_)) | st.binary(max_size=40))
    def check(v: Any) -> None:
        data = v if isinstance(v, bytes) else json.dumps(v).encode()
        with contextlib.suppress(codec.MessageError):
            cls.decode(data)

    check()


def big_description(n_edges: int = 600) -> dict[str, Any]:
    """A run description of 1,000 nodes and ``n_edges`` edges (past
    ``codec._BULK_ROWS``: read a column at a time), as its JSON object."""
    obj = example(m.RunDescription)
    obj["ids"] = [f"n{i}" for i in range(1000)]
    obj["positions"] = None
    obj["sources"], obj["timeline"] = ["n0"], []
    obj["edges"] = [[i, i + 1 + i % 7, 0.5 + i / 1000] for i in range(n_edges)]
    return obj


@pytest.mark.parametrize(
    ("row", "field"),
    [
        ([3, True, 1.0], "edges[300][1]"),  # a bool is no integer
        ([3, 4.0, 1.0], "edges[300][1]"),  # nor is a float
        ([3, 2000, 1.0], "edges[300][1]"),  # outside the nodes
        ([-1, 4, 1.0], "edges[300][0]"),
        ([2**70, 4, 1.0], "edges[300][0]"),  # past int64
        ([3, 4, -1.0], "edges[300][2]"),  # a negative weight
        ([3, 4, "1"], "edges[300][2]"),
        ([3, 4, None], "edges[300][2]"),
        ([3, 4, 2**70], "edges[300][2]"),  # too large
        ([3, 4, math.nan], "edges[300][2]"),  # JSON's NaN, which Python's json reads
        ([3, 4, math.inf], "edges[300][2]"),
        ([3, 4], "edges[300]"),  # not three items
        ({"i": 3}, "edges[300]"),
        ([4, 3, 1.0], "edges[300]"),  # not i < j: the description's own check
    ],
)
def test_many_edges_read_a_column_at_a_time_name_the_first_bad_one_as_row_by_row(
    row: list[Any], field: str
) -> None:
    obj = big_description()
    obj["edges"][300] = row
    if row not in ([3, 2000, 1.0], [4, 3, 1.0]):  # those two are the description's check, past the codec
        assert codec._number_rows(m._EDGE, obj["edges"]) is None  # left to the row-by-row read
    assert raises_on(m.RunDescription, json.dumps(obj).encode()).field == field


def test_many_edges_read_a_column_at_a_time_are_what_row_by_row_reads() -> None:
    obj = big_description()
    obj["edges"][10] = [10, 11, 2]  # an integer weight is read as a float
    got = m.RunDescription.decode(json.dumps(obj).encode())
    want = tuple(codec.Row.read(codec.List(m._EDGE).item, e, "e") for e in obj["edges"])
    assert got.edges == want and type(got.edges[10][2]) is float
    assert codec._number_rows(m._EDGE, obj["edges"]) == want  # the column-at-a-time read took them
    assert m.RunDescription.decode(got.encode()) == got
