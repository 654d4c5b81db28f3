"""Damage in a recording: the record framing, every chunk's CRC, the summary's CRC and counts.

``check`` makes one pass over the file. It walks the data section record by
record (opcode, length) from the magic to ``DataEnd``; decompresses each
chunk and compares the crc32 of its records with the ``uncompressed_crc``
its writer stored (both of the recorder's writers store one); then checks
the footer's ``summary_crc`` over the summary section and, when that holds,
the summary's chunk index and per-channel message counts against the chunks
and message indexes the walk found. When the summary holds, the walk takes
each chunk's message indexes from its chunk index (where they lie, read with
numpy) rather than record by record: a chunk of a 500-node run has 500 of
them. Decompressing is what costs: ~0.05 s for a 200 KB test file, about a
second per 500 MB of states.

A damage names its byte offset and, where the summary says which channels
hold states, the rounds whose states it may have held: from the newest round
of the intact chunk before it to the oldest of the intact chunk after it
(states are written in arrival order, so a chunk holds a band of rounds).
A file that merely ends early (the recorder was killed, or the file was
cut) is a damage at the offset where it ends, its rounds left to the
caller, which knows the newest state read.
"""

from __future__ import annotations

import json
import mmap
import struct
import zlib
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zstandard
from mcap.opcode import Opcode
from mcap.writer import MCAP0_MAGIC

from dbmc_io.layout import STATE_DTYPE, STATE_SCHEMA, STATE_SIZE, is_state

_MAGIC = MCAP0_MAGIC
#: The footer record: opcode, length, summary start, summary offset start, summary CRC.
_FOOTER = struct.Struct("<BQQQI")
_KNOWN_OPCODES = {int(op) for op in Opcode}


@dataclass(frozen=True)
class Damage:
    """Something wrong in a recording, from byte ``offset``: ``what`` in one
    line; ``kind``: ``chunk`` (a CRC or decompression failure), ``framing``
    (a record header that makes no sense), ``end`` (the file ends early
    here; its rounds are the caller's: those after the newest state read),
    ``summary`` (the summary section or footer), ``counts`` (the summary
    disagrees with the data section); ``rounds``: the first and last round
    whose states it may hold (last None: to the end of the run), None when
    it holds no states or they are unknown here."""

    offset: int
    kind: str
    what: str
    rounds: tuple[int, int | None] | None = None

    def to_obj(self) -> dict[str, Any]:
        return {"offset": self.offset, "kind": self.kind, "what": self.what, "rounds": self.rounds}


@dataclass
class _Walk:
    chunks: list[tuple[int, bool]]  # (offset, intact) in file order
    index_counts: Counter[int]  # messages per channel, from the message indexes
    damage: list[Damage]
    data_end: int | None  # offset of the DataEnd record


def check(path: Path) -> list[Damage]:
    """Every damage found in the MCAP file at ``path``, in file order; an
    empty list for a whole, finished file."""
    with open(path, "rb") as f:
        if path.stat().st_size == 0:
            return [Damage(0, "end", "the file is empty")]
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
            return _check(m)


def _check(m: mmap.mmap) -> list[Damage]:
    summary = _summary(m)
    damage: list[Damage] = []
    if isinstance(summary, Damage):
        damage.append(summary)
        summary = None
    resync = sorted(summary["chunks"]) if summary else []
    walk = _walk(m, resync, summary["indexes"] if summary else {})
    damage = walk.damage + damage
    if summary is not None:
        damage += _against_summary(walk, summary)
        states = summary["states"]
        intact = [off for off, ok in walk.chunks if ok]
        damage = [_with_rounds(m, d, intact, states, summary["cdr"]) for d in damage]
    elif walk.data_end is not None and not damage:
        damage.append(Damage(walk.data_end, "summary", "the file has no summary section after its data"))
    if walk.data_end is None and not any(d.kind in ("end", "framing") for d in walk.damage):
        why = f"the file ends at byte {len(m)} without the end of its data section (not finished)"
        damage.append(Damage(len(m), "end", why))
    return sorted(damage, key=lambda d: d.offset)


def _walk(m: mmap.mmap, resync: list[int], indexes: dict[int, tuple[np.ndarray, int]]) -> _Walk:
    """The data section record by record; on broken framing, on from the
    next chunk the summary indexes (``resync``), if any. ``indexes``: chunk
    offset -> (its message index offsets, the byte length of its message
    indexes), from the summary: after such a chunk the walk counts them there
    and jumps past them."""
    out = _Walk([], Counter(), [], None)
    indexed = np.zeros(1 << 16, dtype=np.int64)  # messages per channel id, from the chunk indexes
    size = len(m)
    if m[: len(_MAGIC)] != _MAGIC:
        out.damage.append(Damage(0, "framing", "the file does not start with the MCAP magic"))
    pos = len(_MAGIC)
    while pos < size:
        if pos + 9 > size:
            out.damage.append(Damage(pos, "end", f"the file ends inside a record header at byte {pos}"))
            break
        op = m[pos]
        end = pos + 9 + int.from_bytes(m[pos + 1 : pos + 9], "little")
        if op not in _KNOWN_OPCODES or (end > size and resync and resync[-1] > pos):
            later = [off for off in resync if off > pos]
            if not later:
                out.damage.append(
                    Damage(pos, "framing", f"broken record framing at byte {pos}: the rest is unreadable")
                )
                break
            out.damage.append(
                Damage(
                    pos,
                    "framing",
                    f"broken record framing at bytes {pos}-{later[0]}: unreadable up to the next chunk",
                )
            )
            pos = later[0]
            continue
        if end > size:
            out.damage.append(
                Damage(pos, "end", f"the file ends at byte {size}, inside a record that began at byte {pos}")
            )
            break
        if op == Opcode.CHUNK:
            why = _chunk_problem(m[pos + 9 : end])
            out.chunks.append((pos, why is None))
            if why is not None:
                out.damage.append(Damage(pos, "chunk", f"the chunk at byte {pos} is damaged: {why}"))
            skip = _index_counts(m, end, indexes.get(pos), indexed)
            if skip:
                pos = end + skip
                continue
        elif op == Opcode.MESSAGE_INDEX:
            channel, length = struct.unpack_from("<HI", m, pos + 9)
            out.index_counts[channel] += length // 16  # (log time, offset) pairs
        elif op == Opcode.DATA_END:
            out.data_end = pos
            break
        pos = end
    for channel in np.flatnonzero(indexed).tolist():
        out.index_counts[channel] += int(indexed[channel])
    return out


#: A message index record's head: opcode, record length, channel id, byte length of its entries.
_INDEX_HEAD = np.dtype([("op", "u1"), ("length", "<u8"), ("channel", "<u2"), ("entries", "<u4")])


def _index_counts(m: mmap.mmap, at: int, index: tuple[np.ndarray, int] | None, counts: np.ndarray) -> int:
    """The message indexes after the chunk that ends at ``at``, as its chunk
    index gives them (``index``), counted into ``counts`` (by channel id): the
    bytes they take, or 0 when they are not where it says (the walk then reads
    them one by one)."""
    if index is None or not len(index[0]):
        return 0
    offsets, length = index
    if offsets.min() < at or offsets.max() + _INDEX_HEAD.itemsize > min(len(m), at + length):
        return 0
    buf = np.frombuffer(m, dtype=np.uint8)
    heads = buf[offsets[:, None] + np.arange(_INDEX_HEAD.itemsize)].view(_INDEX_HEAD).ravel()
    if np.any(heads["op"] != Opcode.MESSAGE_INDEX) or np.any(heads["length"] != heads["entries"] + 6):
        return 0
    np.add.at(counts, heads["channel"], heads["entries"] // 16)  # (log time, offset) pairs
    return int(length)


def _chunk_problem(body: bytes) -> str | None:
    """Why a chunk record's body is not what its writer wrote, or None."""
    try:
        raw = _chunk_records(body)
    except (zstandard.ZstdError, struct.error, ValueError) as exc:
        return f"it does not decompress ({exc})"
    stored = struct.unpack_from("<I", body, 24)[0]
    if stored and zlib.crc32(raw) != stored:
        return "its CRC does not match its records"
    return None


def _chunk_records(body: bytes) -> bytes:
    """A chunk record's body (after opcode and length) -> its records, uncompressed."""
    size = struct.unpack_from("<Q", body, 16)[0]
    clen = struct.unpack_from("<I", body, 28)[0]
    compression = bytes(body[32 : 32 + clen])
    rlen = struct.unpack_from("<Q", body, 32 + clen)[0]
    data = bytes(body[40 + clen : 40 + clen + rlen])
    if compression == b"zstd":
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == b"":
        return data
    raise ValueError(f"compression {compression.decode(errors='replace')!r} is not one dbmc writes")


def _summary(m: mmap.mmap) -> dict[str, Any] | Damage | None:
    """The summary's chunk offsets, channel counts and state channels; None
    when the file has no footer or no summary; a Damage when its CRC fails."""
    size = len(m)
    at = size - len(_MAGIC) - _FOOTER.size
    if at < len(_MAGIC) or m[size - len(_MAGIC) :] != _MAGIC or m[at] != Opcode.FOOTER:
        return None
    _, _, start, offsets_start, crc = _FOOTER.unpack_from(m, at)
    if start == 0:
        return None
    if not len(_MAGIC) <= start < at:
        return Damage(at, "summary", f"the footer at byte {at} points outside the file")
    if crc and zlib.crc32(m[start : at + 1 + 8 + 8 + 8]) != crc:
        return Damage(
            start, "summary", f"the summary section (bytes {start}-{at}) is damaged: its CRC does not match"
        )
    out: dict[str, Any] = {
        "chunks": set(),
        "counts": None,
        "chunk_count": None,
        "states": set(),
        "cdr": set(),
        "indexes": {},
    }
    schemas: dict[int, str] = {}  # schema id -> name
    channel_schema: dict[int, int] = {}
    pos, end = start, offsets_start or at
    while pos + 9 <= end:
        op = m[pos]
        body = m[pos + 9 : pos + 9 + int.from_bytes(m[pos + 1 : pos + 9], "little")]
        pos += 9 + len(body)
        if op == Opcode.CHUNK_INDEX:
            # start and end time, chunk offset, chunk length, message index map, its length
            offset = struct.unpack_from("<Q", body, 16)[0]
            out["chunks"].add(offset)
            size = struct.unpack_from("<I", body, 32)[0]
            entries = np.frombuffer(
                body, dtype=[("channel", "<u2"), ("offset", "<u8")], count=size // 10, offset=36
            )
            index_length = struct.unpack_from("<Q", body, 36 + size)[0]
            out["indexes"][offset] = (entries["offset"].astype(np.int64), index_length)
        elif op == Opcode.SCHEMA:
            sid, nlen = struct.unpack_from("<HI", body, 0)
            schemas[sid] = bytes(body[6 : 6 + nlen]).decode(errors="replace")
        elif op == Opcode.CHANNEL:
            cid, sid = struct.unpack_from("<HH", body, 0)
            channel_schema[cid] = sid
        elif op == Opcode.STATISTICS:
            # messages u64, schemas u16, channels u32, attachments u32, metadata u32, chunks u32,
            # start and end time u64, then the map of channel id u16 -> count u64
            out["chunk_count"] = struct.unpack_from("<I", body, 22)[0]
            n = struct.unpack_from("<I", body, 42)[0] // 10
            out["counts"] = {
                cid: c for cid, c in (struct.unpack_from("<HQ", body, 46 + 10 * i) for i in range(n))
            }
    out["states"] = {cid for cid, sid in channel_schema.items() if is_state(schemas.get(sid, ""))}
    out["cdr"] = {cid for cid, sid in channel_schema.items() if schemas.get(sid) == STATE_SCHEMA}
    return out


def _against_summary(walk: _Walk, summary: dict[str, Any]) -> list[Damage]:
    """Where the summary's chunk index and counts disagree with the data section."""
    out: list[Damage] = []
    found = {off for off, _ in walk.chunks}
    for off in sorted(set(summary["chunks"]) - found):
        out.append(
            Damage(off, "counts", f"the summary indexes a chunk at byte {off} that the data section lacks")
        )
    at = walk.data_end or 0
    for off in sorted(found - set(summary["chunks"])):
        out.append(Damage(off, "counts", f"the chunk at byte {off} is not in the summary's chunk index"))
    if summary["chunk_count"] is not None and summary["chunk_count"] != len(walk.chunks):
        why = f"the summary counts {summary['chunk_count']} chunks, the data section holds {len(walk.chunks)}"
        out.append(Damage(at, "counts", why))
    counts = summary["counts"]
    # Message indexes in a stretch of broken framing are unread: their counts are unknown.
    unread = any(d.kind == "framing" for d in walk.damage)
    if (
        counts is not None
        and not unread
        and {c: n for c, n in counts.items() if n} != dict(+walk.index_counts)
    ):
        said, indexed = sum(counts.values()), walk.index_counts.total()
        why = f"the summary counts {said} messages, the chunks' message indexes {indexed}"
        out.append(Damage(at, "counts", why))
    return out


def _with_rounds(m: mmap.mmap, d: Damage, intact: list[int], states: set[int], cdr: set[int]) -> Damage:
    """``d`` with the rounds of the intact chunks around it, when it lies in the data section."""
    if d.kind not in ("chunk", "framing") or not states:
        return d
    before = [off for off in intact if off < d.offset]
    after = [off for off in intact if off > d.offset]
    lo = max(_rounds(m, before[-1], states, cdr), default=0) if before else 0
    hi = min(_rounds(m, after[0], states, cdr), default=None) if after else None
    return Damage(d.offset, d.kind, d.what, (lo, hi))


def _rounds(m: mmap.mmap, offset: int, states: set[int], cdr: set[int]) -> list[int]:
    """The rounds of the state messages in the intact chunk at ``offset``
    (channels ``cdr``: CDR states, the other ``states`` ones JSON)."""
    length = int.from_bytes(m[offset + 1 : offset + 9], "little")
    raw = _chunk_records(m[offset + 9 : offset + 9 + length])
    out: list[int] = []
    pos = 0
    while pos + 9 <= len(raw):
        op, n = raw[pos], int.from_bytes(raw[pos + 1 : pos + 9], "little")
        channel = int.from_bytes(raw[pos + 9 : pos + 11], "little")
        if op == Opcode.MESSAGE and channel in cdr and n == 22 + STATE_SIZE:
            out.append(int(np.frombuffer(raw, STATE_DTYPE, 1, pos + 9 + 22)["round"][0]))
        elif op == Opcode.MESSAGE and channel in states:
            out.append(json.loads(raw[pos + 9 + 22 : pos + 9 + n])["round"])
        pos += 9 + n
    return out
