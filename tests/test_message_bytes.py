"""The wire form of every control message, pinned: the JSON bytes each
encodes to are the ones recordings and the other processes hold, so a change
in the codec (``dbmc.codec``) must not change one byte. The literals were
made by the hand-written encoders the codec replaced."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest

from dbmc import messages as m
from dbmc.codec import Ints, MessageError

GAIN = {"kind": "ppt", "Ts": 2.5, "delta": 0.1, "tbg": "poly6"}
FAULT = {"t": 1.5, "kill": ["3", "4"], "until": 2.0}


def instances() -> dict[str, Any]:
    """One instance of every message class (and of each optional form)."""
    entry = m.TimelineEntry(5, 0.05, ("b",), None)
    entry2 = m.TimelineEntry(9, 0.09, None, True)
    agents = m.Agents(
        ("a", "c"), (0, 2), (-2.0, 1e-07), (1, 0), (0, 1, 1),
        ("b\u00e9",), (1,), ("h1",), (0,), (0.5,), (2,), (1,), (0.25,), (2**64 - 1,),
    )  # fmt: skip
    agents2 = m.Agents(("c",), (2,), (1e-07,), (0,), (0, 0), (), (), (), (), (), (), (), (), ())
    flag = m.FlagChange(5, ("a",))
    flag2 = m.FlagChange(7, None, False)
    flag3 = m.FlagChange(8)
    fault_in = m.FaultIn({"t": 0.5, "restart": ["a"], "state": "initial"}, 50, 50, (0, 2), (1,), ((0, 1.25),))
    fault_in2 = m.FaultIn({"t": 0.2, "loss": 0.5, "links": [["a", "b"]]}, 20, 30, (), (0, 1))
    host_faults = m.HostFaults(3, 2, 12345678901234567890, (1, 4), (fault_in, fault_in2))
    truth_slice = m.TruthSlice(0, (0.0, 1.5))
    truth_slice2 = m.TruthSlice(50, (0.0, 0.0), (1,), (0,))
    host_slice = m.HostSlice(
        "run-1",
        GAIN,
        0.01,
        100,
        "realtime",
        2.0,
        True,
        7,
        {"kind": "piecewise", "low": 0.5, "high": 1.5, "hold": 2, "seed": 4},
        (flag, flag2, flag3),
        agents,
        (truth_slice, truth_slice2),
        4,
        host_faults,
        False,
    )
    host_slice2 = m.HostSlice(
        "r",
        {"kind": "nominal", "eta": 1.0},
        0.01,
        10,
        "lockstep",
        1.0,
        False,
        3,
        {"kind": "none"},
        (),
        agents2,
        (m.TruthSlice(0, (3.0,)),),
        0,
    )
    sample = m.Sample(4, (2.0, math.nan, -1.5))
    heard = m.Heard(3, 41, 40, (39, 40, 41), (0.5, math.nan, 0.25))
    return {
        "TimelineEntry": entry,
        "RunDescription": m.RunDescription(
            "r\u00fcn",
            ("a", "b", "c"),
            ((0, 1, 1.0), (1, 2, 0.5)),
            ((0.0, 0.0), (1.0, 0.5), (2.0, -1e16)),
            GAIN,
            0.01,
            10,
            "lockstep",
            1.0,
            ("a",),
            (entry, entry2),
            {"name": "x", "graph": {"kind": "line", "n": 3}, "list": [1, 2.5, None, True]},
            ("h0", "h1"),
            (0, 1, 0),
        ),
        "RunDescription_nopos": m.RunDescription(
            "r",
            ("a", "b"),
            (),
            None,
            {"kind": "nominal", "eta": 1.0},
            0.5,
            0,
            "realtime",
            3.0,
            (),
            (),
        ),
        "Agents": agents,
        "FlagChange": flag2,
        "FaultIn": fault_in,
        "HostFaults": host_faults,
        "HostSlice": host_slice,
        "HostSlice_plain": host_slice2,
        "TruthSlice": truth_slice2,
        "Claim": m.Claim("h1"),
        "Rejoin": m.Rejoin(50, host_slice),
        "Held": m.Held("h0", 120),
        "Start": m.Start(1765000000.123456),
        "EpochStart": m.EpochStart(3, 1200),
        "HostClocks": m.HostClocks(
            {"sync": "announced", "offset_ms": 1.5, "hosts": {"h1": {"drift_ppm": 50.0}}},
            ({"t": 2.0, "clock": "h1", "offset_ms": -3.0},),
            ("h0", "h1"),
            1,
        ),
        "Stop": m.Stop("rounds done", 12000),
        "Stop_hosts": m.Stop("rounds done", 12000, {"h0": 7000, "h1": 5000}),
        "TruthMessage": m.TruthMessage(0, 0.0, ("a",), (0.0, 1.0, 2.5), 2, 0.5),
        "TruthMessage_nozeta": m.TruthMessage(30, 0.3, (), (), 0, None),
        "EventMessage_sources": m.EventMessage(5, 0.05, "sources", {"sources": ("b", "c")}),
        "EventMessage_perturbation": m.EventMessage(6, 0.06, "perturbation", {"on": False}),
        "EventMessage_fault": m.EventMessage(150, 1.5, "kill", {"fault": FAULT}),
        "HostStats": m.HostStats(
            "h0", 2, 10, 22, 40, 20, 40, {"malformed": 0, "late": 3}, 1, 2, 50.5, 0.25, 1.0, "done"
        ),
        "Sample": sample,
        "Digest": m.Digest("h0", 4, (1.0, 0.5), (-0.5, 0.0), (m.Sample(4, (2.0, 1.0)),)),
        "Digest_full": m.Digest("h1", 4, (1.0, 0.5, 0.0), (-0.5, 0.0, 0.0), (sample,), 2, (6,), ((4, -3.5),)),
        "DigestTruth": m.DigestTruth("h0", 2, 50, (truth_slice2, m.TruthSlice(60, (1.0, 2.0)))),
        "Heard": heard,
    }


EXPECTED: dict[str, bytes] = {
    "TimelineEntry": b'{"round": 5, "t": 0.05, "sources": ["b"], "perturbation": null}',
    "RunDescription": (
        b'{"format": 1, "run": "r\\u00fcn", "ids": ["a", "b", "c"], "edges": [[0, 1, 1.0], [1, 2, 0.5'
        b']], "positions": [[0.0, 0.0], [1.0, 0.5], [2.0, -1e+16]], "gain": {"kind": "ppt", "Ts": 2.'
        b'5, "delta": 0.1, "tbg": "poly6"}, "dt": 0.01, "rounds": 10, "clock": "lockstep", "speed": '
        b'1.0, "sources": ["a"], "timeline": [{"round": 5, "t": 0.05, "sources": ["b"], "perturbatio'
        b'n": null}, {"round": 9, "t": 0.09, "sources": null, "perturbation": true}], "scenario": {"'
        b'name": "x", "graph": {"kind": "line", "n": 3}, "list": [1, 2.5, null, true]}, "hosts": ["h'
        b'0", "h1"], "host": "AAAAAAAAAAABAAAAAAAAAAAAAAAAAAAA"}'
    ),
    "RunDescription_nopos": (
        b'{"format": 1, "run": "r", "ids": ["a", "b"], "edges": [], "positions": null, "gain": {"kin'
        b'd": "nominal", "eta": 1.0}, "dt": 0.5, "rounds": 0, "clock": "realtime", "speed": 3.0, "so'
        b'urces": [], "timeline": [], "scenario": {}}'
    ),
    "Agents": (
        b'{"id": ["a", "c"], "index": "AAAAAAAAAAACAAAAAAAAAA==", "x0": "AAAAAAAAAMBIr7ya8td6Pg==", '
        b'"source": "AQAAAAAAAAAAAAAAAAAAAA==", "indptr": "AAAAAAAAAAABAAAAAAAAAAEAAAAAAAAA", "sende'
        b'rs": ["b\\u00e9"], "sender_index": "AQAAAAAAAAA=", "sender_host": ["h1"], "column": "AAAAAA'
        b'AAAAA=", "weight": "AAAAAAAA4D8=", "delay": "AgAAAAAAAAA=", "jitter": "AQAAAAAAAAA=", "los'
        b's": "AAAAAAAA0D8=", "key": "//////////8="}'
    ),
    "FlagChange": b'{"round": 7, "perturbation": false}',
    "FaultIn": (
        b'{"entry": {"t": 0.5, "restart": ["a"], "state": "initial"}, "round": 50, "until": 50, '
        b'"nodes": [0, 2], "slots": [1], "values": [[0, 1.25]]}'
    ),
    "HostFaults": (
        b'{"n": 3, "n_slots": 2, "seed": 12345678901234567890, "slots": [1, 4], '
        b'"faults": [{"entry": {"t": 0.5, "restart": ["a"], "state": "initial"}, "round": 50, '
        b'"until": 50, "nodes": [0, 2], "slots": [1], "values": [[0, 1.25]]}, {"entry": {"t": 0.2, '
        b'"loss": 0.5, "links": [["a", "b"]]}, "round": 20, "until": 30, "nodes": [], "slots": [0, 1], '
        b'"values": []}]}'
    ),
    "HostSlice": (
        b'{"format": 1, "run": "run-1", "gain": {"kind": "ppt", "Ts": 2.5, "delta": 0.1, "tbg": "pol'
        b'y6"}, "dt": 0.01, "rounds": 100, "clock": "realtime", "speed": 2.0, "absolute": true, "see'
        b'd": 7, "perturbation": {"kind": "piecewise", "low": 0.5, "high": 1.5, "hold": 2, "seed": 4'
        b'}, "events": [{"round": 5, "sources": ["a"]}, {"round": 7, "perturbation": false}, {"round'
        b'": 8}], "agents": {"id": ["a", "c"], "index": "AAAAAAAAAAACAAAAAAAAAA==", "x0": "AAAAAAAAA'
        b'MBIr7ya8td6Pg==", "source": "AQAAAAAAAAAAAAAAAAAAAA==", "indptr": "AAAAAAAAAAABAAAAAAAAAAE'
        b'AAAAAAAAA", "senders": ["b\\u00e9"], "sender_index": "AQAAAAAAAAA=", "sender_host": ["h1"],'
        b' "column": "AAAAAAAAAAA=", "weight": "AAAAAAAA4D8=", "delay": "AgAAAAAAAAA=", "jitter": "A'
        b'QAAAAAAAAA=", "loss": "AAAAAAAA0D8=", "key": "//////////8="}, "truths": [{"round": 0, "x_s'
        b'tar": [0.0, 1.5]}, {"round": 50, "x_star": [0.0, 0.0], "skip": [1], "far": [0]}], "sample_'
        b'every": 4, "faults": {"n": 3, "n_slots": 2, "seed": 12345678901234567890, "slots": [1, 4],'
        b' "faults": [{"entry": {"t": 0.5, "restart": ["a"], "state": "initial"}, "round": 50, "unti'
        b'l": 50, "nodes": [0, 2], "slots": [1], "values": [[0, 1.25]]}, {"entry": {"t": 0.2, "loss"'
        b': 0.5, "links": [["a", "b"]]}, "round": 20, "until": 30, "nodes": [], "slots": [0, 1], "va'
        b'lues": []}]}, "digests": false}'
    ),
    "HostSlice_plain": (
        b'{"format": 1, "run": "r", "gain": {"kind": "nominal", "eta": 1.0}, "dt": 0.01, "rounds": 1'
        b'0, "clock": "lockstep", "speed": 1.0, "absolute": false, "seed": 3, "perturbation": {"kind'
        b'": "none"}, "events": [], "agents": {"id": ["c"], "index": "AgAAAAAAAAA=", "x0": "SK+8mvLX'
        b'ej4=", "source": "AAAAAAAAAAA=", "indptr": "AAAAAAAAAAAAAAAAAAAAAA==", "senders": [], "sen'
        b'der_index": "", "sender_host": [], "column": "", "weight": "", "delay": "", "jitter": "", '
        b'"loss": "", "key": ""}, "truths": [{"round": 0, "x_star": [3.0]}], "sample_every": 0, "dig'
        b'ests": true}'
    ),
    "TruthSlice": b'{"round": 50, "x_star": [0.0, 0.0], "skip": [1], "far": [0]}',
    "Claim": b'{"host": "h1"}',
    "Rejoin": (
        b'{"round": 50, "slice": {"format": 1, "run": "run-1", "gain": {"kind": "ppt", "Ts": 2.5, "d'
        b'elta": 0.1, "tbg": "poly6"}, "dt": 0.01, "rounds": 100, "clock": "realtime", "speed": 2.0,'
        b' "absolute": true, "seed": 7, "perturbation": {"kind": "piecewise", "low": 0.5, "high": 1.'
        b'5, "hold": 2, "seed": 4}, "events": [{"round": 5, "sources": ["a"]}, {"round": 7, "perturb'
        b'ation": false}, {"round": 8}], "agents": {"id": ["a", "c"], "index": "AAAAAAAAAAACAAAAAAAA'
        b'AA==", "x0": "AAAAAAAAAMBIr7ya8td6Pg==", "source": "AQAAAAAAAAAAAAAAAAAAAA==", "indptr": "'
        b'AAAAAAAAAAABAAAAAAAAAAEAAAAAAAAA", "senders": ["b\\u00e9"], "sender_index": "AQAAAAAAAAA=",'
        b' "sender_host": ["h1"], "column": "AAAAAAAAAAA=", "weight": "AAAAAAAA4D8=", "delay": "AgAA'
        b'AAAAAAA=", "jitter": "AQAAAAAAAAA=", "loss": "AAAAAAAA0D8=", "key": "//////////8="}, "trut'
        b'hs": [{"round": 0, "x_star": [0.0, 1.5]}, {"round": 50, "x_star": [0.0, 0.0], "skip": [1],'
        b' "far": [0]}], "sample_every": 4, "faults": {"n": 3, "n_slots": 2, "seed": 123456789012345'
        b'67890, "slots": [1, 4], "faults": [{"entry": {"t": 0.5, "restart": ["a"], "state": "initia'
        b'l"}, "round": 50, "until": 50, "nodes": [0, 2], "slots": [1], "values": [[0, 1.25]]}, {"en'
        b'try": {"t": 0.2, "loss": 0.5, "links": [["a", "b"]]}, "round": 20, "until": 30, "nodes": ['
        b'], "slots": [0, 1], "values": []}]}, "digests": false}}'
    ),
    "Held": b'{"host": "h0", "round": 120}',
    "Start": b'{"t0": 1765000000.123456}',
    "Stop": b'{"reason": "rounds done", "published": 12000}',
    "Stop_hosts": b'{"reason": "rounds done", "published": 12000, "hosts": {"h0": 7000, "h1": 5000}}',
    "TruthMessage": (
        b'{"round": 0, "t": 0.0, "sources": ["a"], "x_star": [0.0, 1.0, 2.5], "diameter": 2, "zeta": 0.5}'
    ),
    "TruthMessage_nozeta": (
        b'{"round": 30, "t": 0.3, "sources": [], "x_star": [], "diameter": 0, "zeta": null}'
    ),
    "EventMessage_sources": b'{"round": 5, "t": 0.05, "kind": "sources", "sources": ["b", "c"]}',
    "EventMessage_perturbation": b'{"round": 6, "t": 0.06, "kind": "perturbation", "on": false}',
    "EventMessage_fault": (
        b'{"round": 150, "t": 1.5, "kind": "kill", "fault": {"t": 1.5, "kill": ["3", "4"], "until": 2.0}}'
    ),
    "HostStats": (
        b'{"host": "h0", "agents": 2, "rounds": 10, "sent": 22, "received": 40, "received_remote": 20, '
        b'"used": 40, "dropped": {"malformed": 0, "late": 3}, "malformed_ctrl": 1, "missed_ticks": 2, '
        b'"peak_rss_mb": 50.5, "cpu_s": 0.25, "wall_s": 1.0, "reason": "done"}'
    ),
    "Sample": b'{"round": 4, "x": "AAAAAAAAAEAAAAAAAAD4fwAAAAAAAPi/"}',
    "Digest": (
        b'{"host": "h0", "round": 4, "max_e": [1.0, 0.5], "min_e": [-0.5, 0.0], '
        b'"samples": [{"round": 4, "x": "AAAAAAAAAEAAAAAAAADwPw=="}]}'
    ),
    "Digest_full": (
        b'{"host": "h1", "round": 4, "max_e": [1.0, 0.5, 0.0], "min_e": [-0.5, 0.0, 0.0], '
        b'"samples": [{"round": 4, "x": "AAAAAAAAAEAAAAAAAAD4fwAAAAAAAPi/"}], "version": 2, "empty": [6], '
        b'"far": [[4, -3.5]]}'
    ),
    "DigestTruth": (
        b'{"host": "h0", "version": 2, "round": 50, "truths": [{"round": 50, "x_star": [0.0, 0.0], '
        b'"skip": [1], "far": [0]}, {"round": 60, "x_star": [1.0, 2.0]}]}'
    ),
    "EpochStart": b'{"epoch": 3, "round": 1200}',
    "HostClocks": (
        b'{"spec": {"sync": "announced", "offset_ms": 1.5, "hosts": {"h1": {"drift_ppm": 50.0}}}, '
        b'"changes": [{"t": 2.0, "clock": "h1", "offset_ms": -3.0}], "hosts": ["h0", "h1"], "row": 1}'
    ),
    "Heard": (
        b'{"agents": [{"index": 3, "last": 41, "count": 40, "rounds": [39, 40, 41], "x": [0.5, null, '
        b'0.25]}, {"index": 0, "last": -1, "count": 0, "rounds": [], "x": []}]}'
    ),
}
NESTED = (
    "TimelineEntry",
    "Agents",
    "FlagChange",
    "FaultIn",
    "HostFaults",
    "HostClocks",
    "TruthSlice",
    "Sample",
)


def wire(name: str, msg: Any) -> bytes:
    if name == "Heard":
        return m.encode_heard([msg, m.Heard(0, -1, 0, (), ())])
    if name in NESTED:  # written inside others; pinned alone too
        return json.dumps(msg.to_obj(), allow_nan=False).encode()
    return bytes(msg.encode())


@pytest.mark.parametrize("name", list(EXPECTED))
def test_every_message_encodes_to_the_pinned_bytes(name: str) -> None:
    assert wire(name, instances()[name]) == EXPECTED[name]


@pytest.mark.parametrize("name", [n for n in EXPECTED if n not in NESTED and n != "Heard"])
def test_the_pinned_bytes_decode_to_the_message(name: str) -> None:
    msg = instances()[name]
    args = (2,) if name == "DigestTruth" else ()
    assert repr(type(msg).decode(EXPECTED[name], *args)) == repr(msg)


def digest_with(x: str) -> bytes:
    """A digest whose one sample's x is the JSON text ``x``."""
    head = '{"host": "h1", "round": 4, "max_e": [1.0], "min_e": [-0.5], '
    return (head + f'"samples": [{{"round": 4, "x": {x}}}]}}').encode()


def test_a_sample_written_as_a_list_of_numbers_still_decodes() -> None:
    (sample,) = m.Digest.decode(digest_with("[2.0, null]")).samples
    assert sample.x[0] == 2.0 and math.isnan(sample.x[1])


@pytest.mark.parametrize(
    ("x", "problem"),
    [
        ('"AAAA"', "not a multiple of 8"),
        ('"not base64!"', "not base64"),
        ('"AAAAAAAA8H8="', "infinite"),
        ("7", "neither"),
    ],
)
def test_a_bad_sample_is_refused_naming_the_field(x: str, problem: str) -> None:
    with pytest.raises(MessageError, match=rf"samples\[0\]\.x.*{problem}"):
        m.Digest.decode(digest_with(x))


def test_the_pinned_heard_answer_decodes() -> None:
    got = m.decode_heard(EXPECTED["Heard"])
    assert repr(got) == repr((instances()["Heard"], m.Heard(0, -1, 0, (), ())))
    assert math.isnan(got[0].x[1])


def test_every_message_class_is_pinned() -> None:
    classes = {type(x).__name__ for x in instances().values()}
    declared = {k for k, v in vars(m).items() if isinstance(v, type) and v.__module__ == m.__name__}
    assert declared <= classes | {"HeardAnswer"}  # the "Heard" bytes are a HeardAnswer (encode_heard)


def test_a_description_of_before_states_were_keyed_by_host_puts_every_node_on_h0() -> None:
    """A recording's description written before ``hosts`` and ``host``
    (format 2 recordings of 2026) still reads: every node on ``h0``."""
    old = b'{"format": 1, "run": "r", "ids": ["a", "b"], "edges": [], "positions": null, "gain": ' + (
        b'{"kind": "nominal", "eta": 1.0}, "dt": 0.5, "rounds": 0, "clock": "realtime", "speed": 3.0, '
        b'"sources": [], "timeline": [], "scenario": {}}'
    )
    assert m.RunDescription.decode(old).host_of() == ("h0", "h0")


@pytest.mark.parametrize(
    ("hosts", "host", "problem"),
    [
        (["h0", "h0"], (), "distinct host ids"),
        (["h/0"], (), "distinct host ids"),
        (["h0"], (0, 1), "one index"),
    ],
)
def test_a_description_with_bad_hosts_is_refused(
    hosts: list[str], host: tuple[int, ...], problem: str
) -> None:
    """Hosts that repeat or are no key chunk, or a ``host`` column not one per node."""
    obj = json.loads(EXPECTED["RunDescription_nopos"]) | {"hosts": hosts}
    if host:
        obj["host"] = Ints(0).write(host)
    with pytest.raises(m.MessageError, match=problem):
        m.RunDescription.from_obj(obj)
