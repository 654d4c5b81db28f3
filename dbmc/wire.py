"""The state message wire format, defined once.

A state message (format version 2) is 48 bytes, little-endian (``struct``
format ``<4sIqddiId``):

| offset | type    | field                                                  |
|--------|---------|--------------------------------------------------------|
| 0      | 4 bytes | magic ``b"DBMC"``                                      |
| 4      | u32     | format version (``VERSION``)                           |
| 8      | i64     | round k                                                |
| 16     | f64     | sim time t (seconds)                                   |
| 24     | f64     | state x_i                                              |
| 32     | i32     | PPT epoch index (0 for the other protocols)            |
| 36     | u32     | node index in the run's config (``config.ids``)        |
| 40     | f64     | auxiliary state ``aux`` (CRF's v, BIS's τ; 0 for DBMC) |

Version 1 is the first 40 bytes alone (no ``aux``); ``decode`` still reads
it (``aux`` = 0), so do readers of old payloads (``DTYPE_V1``).

The node *id* travels in the key (``dbmc/<run>/state/<host>/<node>``); the index lets
a receiver check key and payload agree without a string lookup.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

MAGIC = b"DBMC"
VERSION = 2
_FMT = struct.Struct("<4sIqddiId")
_FMT_V1 = struct.Struct("<4sIqddiI")
SIZE = _FMT.size
SIZE_V1 = _FMT_V1.size
_NAMES = ["magic", "version", "round", "t", "x", "epoch", "node"]
_FORMATS = ["S4", "<u4", "<i8", "<f8", "<f8", "<i4", "<u4"]
_OFFSETS = [0, 4, 8, 16, 24, 32, 36]
#: The same layout as a numpy record, to check and read many messages at once.
DTYPE = np.dtype(
    {
        "names": [*_NAMES, "aux"],
        "formats": [*_FORMATS, "<f8"],
        "offsets": [*_OFFSETS, 40],
        "itemsize": SIZE,
    }
)
#: Version 1's record (no ``aux``), for payloads written before version 2.
DTYPE_V1 = np.dtype({"names": _NAMES, "formats": _FORMATS, "offsets": _OFFSETS, "itemsize": SIZE_V1})


class WireError(ValueError):
    """A message that does not parse; receivers drop and count it by ``reason``
    (``"non_finite"`` for a NaN or infinite state, aux or time, else ``"malformed"``)."""

    def __init__(self, message: str, reason: str = "malformed") -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True, slots=True)
class State:
    node: int
    round: int
    t: float
    x: float
    epoch: int = 0
    aux: float = 0.0


def encode(msg: State) -> bytes:
    return _FMT.pack(MAGIC, VERSION, msg.round, msg.t, msg.x, msg.epoch, msg.node, msg.aux)


def pack_into(buf: bytearray, node: int, round_: int, t: float, x: float, epoch: int, aux: float) -> None:
    """Fill a reusable ``SIZE``-byte buffer (the agents' hot path)."""
    _FMT.pack_into(buf, 0, MAGIC, VERSION, round_, t, x, epoch, node, aux)


def encode_many(
    node: np.ndarray, round_: int, t: float, x: np.ndarray, epoch: int, aux: np.ndarray
) -> bytes:
    """One round's state messages of many nodes, concatenated (``SIZE`` bytes
    each, in the order given): filled with numpy in one go, for a publisher
    to put a slice of each (what ``pack_into`` does one at a time)."""
    rec = np.zeros(len(node), dtype=DTYPE)
    rec["magic"], rec["version"], rec["round"], rec["t"] = MAGIC, VERSION, round_, t
    rec["x"], rec["epoch"], rec["node"], rec["aux"] = x, epoch, node, aux
    return rec.tobytes()


def decode(data: bytes | bytearray | memoryview) -> State:
    """Parse a state message (version 2, or version 1 with ``aux`` = 0);
    raises WireError for anything malformed, including a non-finite state,
    aux or time."""
    if len(data) == SIZE:
        magic, version, round_, t, x, epoch, node, aux = _FMT.unpack(data)
    elif len(data) == SIZE_V1:
        magic, version, round_, t, x, epoch, node = _FMT_V1.unpack(data)
        aux = 0.0
    else:
        raise WireError(f"state message has {len(data)} bytes, expected {SIZE}")
    if magic != MAGIC:
        raise WireError("state message has the wrong magic")
    want = VERSION if len(data) == SIZE else 1
    if version != want:
        raise WireError(f"state message of {len(data)} bytes has version {version}, this build reads {want}")
    if not (math.isfinite(x) and math.isfinite(t) and math.isfinite(aux)):
        raise WireError("state message carries NaN or infinity", "non_finite")
    if round_ < 0:
        raise WireError(f"state message has a negative round {round_}")
    return State(node, round_, t, x, epoch, aux)


def decode_many(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Parse concatenated version-2 state messages (``len(data)`` a multiple
    of ``SIZE``): the records (``DTYPE``) and, per record, whether ``decode``
    accepts it."""
    rec = np.frombuffer(data, dtype=DTYPE)
    ok = (rec["magic"] == MAGIC) & (rec["version"] == VERSION) & (rec["round"] >= 0)
    ok &= np.isfinite(rec["x"]) & np.isfinite(rec["t"]) & np.isfinite(rec["aux"])
    return rec, ok
