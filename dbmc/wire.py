"""The state message wire format, defined once.

A state message is 40 bytes, little-endian (``struct`` format ``<4sIqddiI``):

| offset | type    | field                                             |
|--------|---------|---------------------------------------------------|
| 0      | 4 bytes | magic ``b"DBMC"``                                 |
| 4      | u32     | format version (``VERSION``)                      |
| 8      | i64     | round k                                           |
| 16     | f64     | sim time t (seconds)                              |
| 24     | f64     | state x_i                                         |
| 32     | i32     | PPT epoch index (0 for nominal and PT)            |
| 36     | u32     | node index in the run's config (``config.ids``)   |

The node *id* travels in the key (``dbmc/<run>/state/<node>``); the index lets
a receiver check key and payload agree without a string lookup.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

MAGIC = b"DBMC"
VERSION = 1
_FMT = struct.Struct("<4sIqddiI")
SIZE = _FMT.size
#: The same layout as a numpy record, to check and read many messages at once.
DTYPE = np.dtype(
    {
        "names": ["magic", "version", "round", "t", "x", "epoch", "node"],
        "formats": ["S4", "<u4", "<i8", "<f8", "<f8", "<i4", "<u4"],
        "offsets": [0, 4, 8, 16, 24, 32, 36],
        "itemsize": SIZE,
    }
)


class WireError(ValueError):
    """A message that does not parse; receivers drop and count it by ``reason``
    (``"non_finite"`` for a NaN or infinite state or time, else ``"malformed"``)."""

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


def encode(msg: State) -> bytes:
    return _FMT.pack(MAGIC, VERSION, msg.round, msg.t, msg.x, msg.epoch, msg.node)


def pack_into(buf: bytearray, node: int, round_: int, t: float, x: float, epoch: int) -> None:
    """Fill a reusable ``SIZE``-byte buffer (the agents' hot path)."""
    _FMT.pack_into(buf, 0, MAGIC, VERSION, round_, t, x, epoch, node)


def decode(data: bytes | bytearray | memoryview) -> State:
    """Parse a state message; raises WireError for anything malformed,
    including a non-finite state or time."""
    if len(data) != SIZE:
        raise WireError(f"state message has {len(data)} bytes, expected {SIZE}")
    magic, version, round_, t, x, epoch, node = _FMT.unpack(data)
    if magic != MAGIC:
        raise WireError("state message has the wrong magic")
    if version != VERSION:
        raise WireError(f"state message version {version}, this build reads {VERSION}")
    if not (math.isfinite(x) and math.isfinite(t)):
        raise WireError("state message carries NaN or infinity", "non_finite")
    if round_ < 0:
        raise WireError(f"state message has a negative round {round_}")
    return State(node, round_, t, x, epoch)


def decode_many(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Parse concatenated state messages (``len(data)`` a multiple of ``SIZE``):
    the records (``DTYPE``) and, per record, whether ``decode`` accepts it."""
    rec = np.frombuffer(data, dtype=DTYPE)
    ok = (rec["magic"] == MAGIC) & (rec["version"] == VERSION) & (rec["round"] >= 0)
    ok &= np.isfinite(rec["x"]) & np.isfinite(rec["t"])
    return rec, ok
