"""The MCAP layout of a DBMC recording, defined once: topics, schemas,
metadata names and the continuation files, for the recorder that writes it
and every reader (``dbmc_io.reader``, the orchestrator, ``dbmc info``).

Every message is JSON (message encoding ``json``) with a JSON Schema (schema
encoding ``jsonschema``), so Foxglove opens and plots a recording without
plugins and ``mcap`` readers decode it with ``JsonDecoderFactory``.

Topics are the Zenoh keys with a leading ``/`` (``/dbmc/<run>/state/<node>``),
one channel per key. A state's wire payload (``dbmc.wire``) becomes
``{"node", "index", "round", "t", "x", "epoch", "e"}`` on its node's channel;
JSON payloads (config, truth, events, control, host stats) are written as
received. The recorder adds ``/dbmc/<run>/recorder/{topology,errors,rejected}``
and, at a proper finish, ``recorder/rounds``.

Times: log time = receive time (ns since the Unix epoch, wall clock);
publish time: with the ``mcap`` writer the sender's sim time in ns (a
state's ``t``; a JSON message's ``t`` field when it has one, else the
receive time); foxglove-sdk's writer (the default) takes none and writes the
log time (see ``recorder.writer``). The sim time is always in the message.

A recording starts with a ``dbmc.recording`` metadata record; a finished
file ends with a ``dbmc.counts`` one and the MCAP summary section. A
recorder restarted during the run writes ``RUN.1.mcap``, ``RUN.2.mcap``, ...
beside ``RUN.mcap`` (``continuation``).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mcap.decoder import DecoderFactory
from mcap.records import Schema
from mcap.well_known import MessageEncoding

from dbmc import keys

FORMAT = "1"
#: Metadata records: written at the start, and at a proper finish.
META_RECORDING = "dbmc.recording"
META_COUNTS = "dbmc.counts"

_ANY = {"type": "object", "additionalProperties": True}
_NUM = {"type": "number"}
_INT = {"type": "integer"}
SCHEMAS: dict[str, dict[str, Any]] = {
    "dbmc.State": {
        "type": "object",
        "description": "An agent's state after round `round` (dbmc.wire decoded); e = x - x* of "
        "the source set in force at that round (null before any truth arrived).",
        "properties": {
            "node": {"type": "string"},
            "index": _INT,
            "round": _INT,
            "t": _NUM,
            "x": _NUM,
            "epoch": _INT,
            "e": {"type": ["number", "null"]},
        },
        "required": ["node", "index", "round", "t", "x", "epoch", "e"],
    },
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
        "written: how many, max and min of e = x - x*, max |x| (null: not known)",
        "properties": {
            "count": {"type": "array", "items": _INT},
            "max_e": {"type": "array", "items": {"type": ["number", "null"]}},
            "min_e": {"type": "array", "items": {"type": ["number", "null"]}},
            "x_abs_max": {"type": "array", "items": {"type": ["number", "null"]}},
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
        "state": "dbmc.State",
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


def continuation(path: Path, part: int) -> Path:
    """The ``part``-th continuation file of a recording: RUN.mcap -> RUN.<part>.mcap."""
    return path if part == 0 else path.with_name(f"{path.stem}.{part}{path.suffix}")
