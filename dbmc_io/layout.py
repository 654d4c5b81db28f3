"""The MCAP layout of a DBMC recording, defined once: topics, schemas,
metadata names and the continuation files, for the recorder that writes it
and every reader (``dbmc_io.reader``, the orchestrator, ``dbmc info``).

A state is a fixed-size binary record, ``STATE_MSG`` (ROS 2 ``.msg`` text,
schema encoding ``ros2msg``, schema name ``STATE_SCHEMA``) serialised as
little-endian CDR (message encoding ``cdr``, the rosbag2 convention):
``STATE_SIZE`` = 52 bytes, the 4-byte encapsulation header then the fields in
``STATE_MSG``'s order, each aligned to its size counted from the end of the
header as CDR wants (``STATE_DTYPE`` reads them with numpy; the order puts the
two 4-byte fields first, so there is no padding). Foxglove and
``mcap_ros2.decoder.DecoderFactory`` decode it as it is. Every other message is
JSON (message encoding ``json``) with a JSON Schema (schema encoding
``jsonschema``); ``mcap`` readers decode those with ``JsonDecoderFactory``.
Recordings of ``FORMAT`` 1 hold states as JSON objects (schema ``dbmc.State``,
``{"node", "index", "round", "t", "x", "epoch", "e"}``); ``is_state`` knows both.

Topics are the Zenoh keys with a leading ``/``
(``/dbmc/<run>/state/<host>/<node>``; ``state/<node>`` before 2026-12-18),
one channel per key: a state on its node's channel; JSON payloads (config,
truth, events, control, host stats) are written as received. The recorder
adds ``/dbmc/<run>/recorder/{topology,errors,rejected}`` and, at a proper
finish, ``recorder/rounds``.

Times: log time = receive time (ns since the Unix epoch, wall clock);
publish time: with the ``numpy`` (the default) and ``mcap`` writers the
sender's sim time in ns (a state's ``t``; a JSON message's ``t`` field when
it has one, else the receive time); foxglove-sdk's writer takes none and
writes the log time (see ``recorder.writer``). The sim time is always in the message.

A recording starts with a ``dbmc.recording`` metadata record; a finished
file ends with a ``dbmc.counts`` one and the MCAP summary section. A
recorder restarted during the run writes ``RUN.1.mcap``, ``RUN.2.mcap``, ...
beside ``RUN.mcap`` (``continuation``). With one recorder per region
(``dbmc record --hosts``), each writes ``RUN.<region>.mcap`` (``region_part``)
whose ``dbmc.recording`` metadata names its ``region`` and ``hosts``; the set
of them is the run's recording (``dbmc_io.parts``).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from mcap.decoder import DecoderFactory
from mcap.records import Schema
from mcap.well_known import MessageEncoding

from dbmc import keys
from dbmc.errors import DbmcError

#: 2: states as CDR (``STATE_MSG``); 1: states as JSON (read still).
FORMAT = "2"
#: Metadata records: written at the start, and at a proper finish.
META_RECORDING = "dbmc.recording"
META_COUNTS = "dbmc.counts"

#: MCAP channel ids are 16-bit: one file holds at most 65,535 channels. The
#: states take one each (a node's topic), so a file holds the states of at
#: most this many nodes, the rest kept for the JSON topics (control, events,
#: each host's stats). foxglove-sdk's writer drops a message whose channel
#: it cannot add (``TooManyChannels``), measured at 100,000 nodes: 65,531
#: state channels, 379,159 of 1,100,000 states not in the file.
MAX_STATE_CHANNELS = 65_535 - 1_024


def check_state_channels(nodes: int, what: str) -> None:
    """Refuse a recording of more nodes than ``MAX_STATE_CHANNELS`` (``what``
    names it), saying what to do instead."""
    if nodes > MAX_STATE_CHANNELS:
        raise DbmcError(
            f"{what} would hold the states of {nodes:,} nodes, one MCAP channel each, and a file "
            f"holds at most {MAX_STATE_CHANNELS:,}: record with one recorder per router "
            f"(dbmc launch --recorders per-router --region ..., each part its region's nodes), "
            f"or run with --no-record"
        )


#: The state message: its schema's name and ``ros2msg`` text, its CDR bytes as numpy reads them.
STATE_SCHEMA = "dbmc/msg/State"
STATE_MSG = """\
# An agent's state after round `round` (dbmc.wire decoded), written by the dbmc recorder.
uint32 index   # the node's index in the run's config (ctrl/config ids); its id is in the topic
int32 epoch    # PPT epoch index (0 for nominal and PT)
int64 round    # round k
float64 t      # sim time (s)
float64 x      # the state x_i
float64 e      # x - x* of the source set in force at that round; NaN before any truth arrived
float64 aux    # the protocol's auxiliary state (0 where it has none)
"""
#: CDR encapsulation header: representation CDR_LE (0x0001, big-endian), options 0.
CDR_LE = b"\x00\x01\x00\x00"
STATE_DTYPE = np.dtype(
    {
        "names": ["cdr", "index", "epoch", "round", "t", "x", "e", "aux"],
        "formats": ["S4", "<u4", "<i4", "<i8", "<f8", "<f8", "<f8", "<f8"],
        # CDR aligns each field to its size from offset 4 (the end of the header).
        "offsets": [0, 4, 8, 12, 20, 28, 36, 44],
        "itemsize": 52,
    }
)
STATE_SIZE = STATE_DTYPE.itemsize
#: The state schema of ``FORMAT`` 1 recordings (JSON states).
STATE_SCHEMA_JSON = "dbmc.State"


def is_state(schema: str) -> bool:
    """Whether channels of schema ``schema`` carry states (this format's or ``FORMAT`` 1's)."""
    return schema in (STATE_SCHEMA, STATE_SCHEMA_JSON)


_ANY = {"type": "object", "additionalProperties": True}
_NUM = {"type": "number"}
_INT = {"type": "integer"}
#: The JSON Schemas of every other channel.
SCHEMAS: dict[str, dict[str, Any]] = {
    "dbmc.Config": {**_ANY, "description": "dbmc.messages.RunDescription, with the topology"},
    "dbmc.Truth": {
        "type": "object",
        "description": "Ground truth of one source set, in force from round `round` on",
        "properties": {
            "round": _INT,
            "t": _NUM,
            "sources": {"type": "array", "items": {"type": "string"}},
            "x_star": {"type": "array", "items": _NUM},
            "diameter": _INT,
            "zeta": {"type": ["number", "null"]},
        },
        "required": ["round", "sources", "x_star"],
    },
    "dbmc.Event": {**_ANY, "description": "A timeline event (source change, perturbation)"},
    "dbmc.Control": {**_ANY, "description": "An orchestrator control message (start, stop, ...)"},
    "dbmc.HostStats": {**_ANY, "description": "An agent host's statistics"},
    "dbmc.Message": {**_ANY, "description": "Any other JSON message under dbmc/<run>/"},
    "dbmc.Topology": {
        "type": "object",
        "description": "The compiled graph: ids in config order, undirected edges [i, j, w] (i < j)",
        "properties": {
            "ids": {"type": "array", "items": {"type": "string"}},
            "edges": {"type": "array", "items": {"type": "array", "items": _NUM}},
            "positions": {"type": ["array", "null"]},
        },
        "required": ["ids", "edges"],
    },
    "dbmc.Errors": {
        "type": "object",
        "description": "Per round, as sent to the live view: V+, V-, max |e|, max e and min e "
        "over the nodes heard from (`nodes` states of that round, of n)",
        "properties": {
            "round": _INT,
            "t": _NUM,
            "v_plus": _NUM,
            "v_minus": _NUM,
            "max_abs": _NUM,
            "max_e": _NUM,
            "min_e": _NUM,
            "nodes": _INT,
        },
        "required": ["round", "t", "v_plus", "v_minus", "max_abs", "max_e", "min_e", "nodes"],
    },
    "dbmc.Rounds": {
        "type": "object",
        "description": "Written once at the finish: per round k (index k), over every state "
        "written: how many, max and min of e = x - x*, max |x|, how many changed from the round "
        "before (null: not known)",
        "properties": {
            "count": {"type": "array", "items": _INT},
            "max_e": {"type": "array", "items": {"type": ["number", "null"]}},
            "min_e": {"type": "array", "items": {"type": ["number", "null"]}},
            "x_abs_max": {"type": "array", "items": {"type": ["number", "null"]}},
            "changes": {"type": "array", "items": {"type": ["integer", "null"]}},
        },
        "required": ["count", "max_e", "min_e", "x_abs_max"],
    },
    "dbmc.Rejected": {
        "type": "object",
        "description": "A message on a DBMC key the recorder rejected: malformed, too large, "
        "or a state that cannot belong to the run (beyond its rounds, far ahead, a duplicate)",
        "properties": {
            "key": {"type": "string"},
            "reason": {"type": "string"},
            "error": {"type": "string"},
            "length": {"type": "integer"},
            "head_hex": {"type": "string", "description": "the first 256 bytes, hex"},
        },
        "required": ["key", "reason", "error", "length", "head_hex"],
    },
}


def topic(key: str) -> str:
    return "/" + key


def relative(topic_name: str, run: str) -> str:
    """``/dbmc/<run>/state/7`` -> ``state/7``: a channel's name within its run."""
    try:
        return keys.rel_of(run, topic_name.removeprefix("/"))
    except ValueError:
        return topic_name


def schema_for(rel: str) -> str:
    """The schema of a channel, from its name relative to the run root."""
    head = rel.split("/", 1)[0]
    if rel == "ctrl/config":
        return "dbmc.Config"
    if rel == "recorder/topology":
        return "dbmc.Topology"
    if rel == "recorder/errors":
        return "dbmc.Errors"
    if rel == "recorder/rounds":
        return "dbmc.Rounds"
    if rel in ("recorder/rejected", "recorder/malformed"):  # its name in older recordings
        return "dbmc.Rejected"
    return {
        "state": STATE_SCHEMA,
        "truth": "dbmc.Truth",
        "event": "dbmc.Event",
        "ctrl": "dbmc.Control",
        "host": "dbmc.HostStats",
    }.get(head, "dbmc.Message")


class JsonDecoderFactory(DecoderFactory):
    """Decodes ``json`` messages for ``mcap`` readers (the library has none built in)."""

    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any] | None:
        if message_encoding == MessageEncoding.JSON:
            return json.loads
        return None


def region_part(path: Path, region: str) -> Path:
    """A region's part of a recording (one recorder per router): RUN.mcap -> RUN.<region>.mcap.
    Region names are their hosts joined by ``+`` (``h0+h1``), never a number,
    so a part's continuations (``continuation``: RUN.h0+h1.1.mcap) do not clash."""
    return path.with_name(f"{path.stem}.{region}{path.suffix}")


def continuation(path: Path, part: int) -> Path:
    """The ``part``-th continuation file of a recording: RUN.mcap -> RUN.<part>.mcap."""
    return path if part == 0 else path.with_name(f"{path.stem}.{part}{path.suffix}")
