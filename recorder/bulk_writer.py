"""The ``numpy`` MCAP writer: a round's states become MCAP records in one
numpy pass, not one call per message.

foxglove-sdk's writer takes one ``Channel.log`` call per message: about 3 µs
each with 500 state channels (``python -m bench recorder``, ``writer_msgs``),
about 10 with 4,000, a third to a half of a regional recorder's Python time
at 8,000-32,000 agents across the router line (docs/scale.md). Here a batch of fixed-size states is one
structured array of Message records (opcode, length, channel id, sequence,
log time, publish time, the ``STATE_SIZE`` bytes), appended to the open chunk
as bytes; the chunk's Message Index records are built from the same arrays.

The file is plain MCAP, as the specification (mcap.dev/spec) has it: magic,
Header, then in the data section the Metadata records as they come and zstd
Chunks of ``chunk_size`` uncompressed bytes (Schema and Channel records go in
the chunk open when they are made, before any message of theirs), each
followed by its Message Index records; at ``finish`` a Data End, the summary
(Schemas, Channels, Statistics, Chunk Indexes, Metadata Indexes, then a
Summary Offset per group) and the Footer with the summary's CRC. Every chunk
stores the CRC32 of its records (``dbmc_io.integrity`` checks them). Publish
time is what the caller gives (the sender's sim time), sequence 0, as the
``mcap`` writer writes them.
"""

from __future__ import annotations

import struct
import zlib
from typing import IO

import numpy as np
import zstandard
from mcap.opcode import Opcode
from mcap.writer import MCAP0_MAGIC as MAGIC

#: A Message record's fixed part: opcode, length, channel id, sequence, log time, publish time.
_MESSAGE_HEAD = 1 + 8 + 2 + 4 + 8 + 8
_ZSTD_LEVEL = 3


def _s(text: str) -> bytes:
    b = text.encode()
    return struct.pack("<I", len(b)) + b


def _b(data: bytes) -> bytes:
    return struct.pack("<I", len(data)) + data


def _map(pairs: dict[str, str]) -> bytes:
    body = b"".join(_s(k) + _s(v) for k, v in pairs.items())
    return struct.pack("<I", len(body)) + body


def _record(op: Opcode, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def _message_dtype(size: int) -> np.dtype:
    return np.dtype(
        [
            ("op", "u1"),
            ("len", "<u8"),
            ("ch", "<u2"),
            ("seq", "<u4"),
            ("log", "<u8"),
            ("pub", "<u8"),
            ("data", f"V{size}"),
        ]
    )


#: A Message Index record's head: opcode, length, channel id, its array's length in bytes.
_INDEX_HEAD = np.dtype([("op", "u1"), ("len", "<u8"), ("ch", "<u2"), ("alen", "<u4")])
#: One with a single entry (log time, offset).
_INDEX_ONE = np.dtype([*((f, _INDEX_HEAD[f]) for f in _INDEX_HEAD.names), ("log", "<u8"), ("off", "<u8")])
_INDEX_PAIR = np.dtype([("log", "<u8"), ("off", "<u8")])
_CHANNEL_OFFSET = np.dtype([("ch", "<u2"), ("off", "<u8")])
_CHANNEL_COUNT = np.dtype([("ch", "<u2"), ("n", "<u8")])


class BulkWriter:
    """An MCAP file written as above on ``file`` (the caller's to close);
    ``write_states`` is the hot path."""

    def __init__(self, file: IO[bytes], chunk_size: int, library: str) -> None:
        self._f = file
        self._chunk_size = chunk_size
        self._zstd = zstandard.ZstdCompressor(level=_ZSTD_LEVEL)
        self._pos = 0
        self._schemas: list[bytes] = []
        self._channels: list[bytes] = []
        self._meta_index: list[bytes] = []
        self._chunk_index: list[bytes] = []
        self._counts = np.zeros(1 << 16, np.uint64)  # messages per channel id
        self._spans: list[tuple[int, int]] = []  # each chunk's first and last log time, if it holds messages
        self._dtypes: dict[int, np.dtype] = {}
        self._parts: list[bytes] = []  # the open chunk's records
        self._len = 0
        self._idx: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # its messages: channel, log, offset
        self._out(MAGIC + _record(Opcode.HEADER, _s("") + _s(library)))

    # -- the data section ---------------------------------------------------------
    def schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        rec = _record(Opcode.SCHEMA, struct.pack("<H", sid) + _s(name) + _s(encoding) + _b(data))
        self._schemas.append(rec)
        self._add(rec)
        return sid

    def channel(self, topic: str, schema_id: int, message_encoding: str) -> int:
        cid = len(self._channels) + 1
        if cid > 0xFFFF:
            raise ValueError(f"an MCAP file holds at most 65,535 channels; {topic} would be one more")
        body = struct.pack("<HH", cid, schema_id) + _s(topic) + _s(message_encoding) + _map({})
        rec = _record(Opcode.CHANNEL, body)
        self._channels.append(rec)
        self._add(rec)
        return cid

    def write(self, ch: int, log_ns: int, data: bytes, publish_ns: int) -> None:
        length = _MESSAGE_HEAD - 9 + len(data)
        head = struct.pack("<BQHIQQ", Opcode.MESSAGE, length, ch, 0, log_ns, publish_ns)
        at = np.array([self._len], np.uint64)
        self._add(head + data, (np.array([ch], np.uint16), np.array([log_ns], np.uint64), at))

    def write_states(
        self, chs: np.ndarray, log_ns: int, data: bytes, size: int, publish_ns: np.ndarray
    ) -> None:
        """``len(chs)`` messages of ``size`` bytes each, ``data`` their bytes
        end to end, all logged at ``log_ns``, message j on channel ``chs[j]``
        published at ``publish_ns[j]``: one record array, one append."""
        n = len(chs)
        if not n:
            return
        dt = self._dtypes.get(size) or self._dtypes.setdefault(size, _message_dtype(size))
        rec = np.empty(n, dt)
        rec["op"] = Opcode.MESSAGE
        rec["len"] = _MESSAGE_HEAD - 9 + size
        rec["ch"] = chs
        rec["seq"] = 0
        rec["log"] = log_ns
        rec["pub"] = publish_ns
        rec["data"] = np.frombuffer(data, f"V{size}", count=n)
        at = np.uint64(self._len) + np.arange(n, dtype=np.uint64) * np.uint64(dt.itemsize)
        self._add(rec.tobytes(), (np.asarray(chs, np.uint16), np.full(n, log_ns, np.uint64), at))

    def metadata(self, name: str, values: dict[str, str]) -> None:
        rec = _record(Opcode.METADATA, _s(name) + _map(values))
        self._meta_index.append(
            _record(Opcode.METADATA_INDEX, struct.pack("<QQ", self._pos, len(rec)) + _s(name))
        )
        self._out(rec)

    def flush(self) -> None:
        """The open chunk closed and on the disk."""
        self._close_chunk()
        self._f.flush()

    def finish(self) -> None:
        """Data End, the summary and the footer: the file is complete."""
        self._close_chunk()
        self._out(_record(Opcode.DATA_END, struct.pack("<I", 0)))
        start = self._pos
        groups = [
            (Opcode.SCHEMA, b"".join(self._schemas)),
            (Opcode.CHANNEL, b"".join(self._channels)),
            (Opcode.STATISTICS, self._statistics()),
            (Opcode.CHUNK_INDEX, b"".join(self._chunk_index)),
            (Opcode.METADATA_INDEX, b"".join(self._meta_index)),
        ]
        summary, offsets = bytearray(), bytearray()
        for op, body in groups:
            if body:
                offsets += _record(
                    Opcode.SUMMARY_OFFSET, struct.pack("<BQQ", op, start + len(summary), len(body))
                )
                summary += body
        offsets_at = start + len(summary)
        # The summary CRC covers the summary section, its offsets and the footer up to the CRC itself.
        summary += offsets + struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, start, offsets_at)
        self._out(bytes(summary) + struct.pack("<I", zlib.crc32(summary)) + MAGIC)
        self._f.flush()

    def abort(self) -> None:
        """The open chunk written, without a summary: the file is readable up
        to its last chunk, and not finished."""
        self.flush()

    # -- chunks -------------------------------------------------------------------
    def _add(self, data: bytes, messages: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> None:
        """Records onto the open chunk; ``messages``: the (channel, log time,
        offset in the chunk) of those that are messages. A chunk that reached
        ``chunk_size`` is closed."""
        self._parts.append(data)
        self._len += len(data)
        if messages is not None:
            self._idx.append(messages)
        if self._len >= self._chunk_size:
            self._close_chunk()

    def _close_chunk(self) -> None:
        if not self._parts:
            return
        records = b"".join(self._parts)
        if self._idx:
            chs = np.concatenate([c for c, _, _ in self._idx])
            logs = np.concatenate([lg for _, lg, _ in self._idx])
            at = np.concatenate([a for _, _, a in self._idx])
            start, end = int(logs.min()), int(logs.max())
            self._spans.append((start, end))
        else:
            chs, logs, at = np.zeros(0, np.uint16), np.zeros(0, np.uint64), np.zeros(0, np.uint64)
            start = end = 0
        compressed = self._zstd.compress(records)
        body = struct.pack("<QQQI", start, end, len(records), zlib.crc32(records)) + _s("zstd")
        chunk = _record(Opcode.CHUNK, body + struct.pack("<Q", len(compressed)) + compressed)
        chunk_at = self._pos
        self._parts, self._len, self._idx = [], 0, []
        self._out(chunk)
        index_at = self._pos
        index, offsets = self._message_indexes(chs, logs, at, index_at)
        self._out(index)
        self._counts += np.bincount(chs, minlength=len(self._counts)).astype(np.uint64)
        self._chunk_index.append(
            _record(
                Opcode.CHUNK_INDEX,
                struct.pack("<QQQQ", start, end, chunk_at, len(chunk))
                + struct.pack("<I", offsets.nbytes)
                + offsets.tobytes()
                + struct.pack("<Q", len(index))
                + _s("zstd")
                + struct.pack("<QQ", len(compressed), len(records)),
            )
        )

    def _message_indexes(
        self, chs: np.ndarray, logs: np.ndarray, at: np.ndarray, index_at: int
    ) -> tuple[bytes, np.ndarray]:
        """A chunk's Message Index records, one per channel in id order, and
        the (channel, file offset) of each for its Chunk Index; built with
        numpy whatever the messages per channel (a chunk across two rounds
        holds two of some nodes)."""
        order = np.lexsort((at, chs))
        chs, logs, at = chs[order], logs[order], at[order]
        uniq, first, counts = np.unique(chs, return_index=True, return_counts=True)
        offsets = np.empty(len(uniq), _CHANNEL_OFFSET)
        offsets["ch"] = uniq
        if (counts == 1).all():  # a message per channel (the usual chunk): one record array
            one = np.empty(len(uniq), _INDEX_ONE)
            one["op"], one["len"], one["ch"], one["alen"] = Opcode.MESSAGE_INDEX, 2 + 4 + 16, uniq, 16
            one["log"], one["off"] = logs, at
            offsets["off"] = index_at + np.arange(len(uniq), dtype=np.uint64) * np.uint64(_INDEX_ONE.itemsize)
            return one.tobytes(), offsets
        head = np.empty(len(uniq), _INDEX_HEAD)
        head["op"], head["ch"] = Opcode.MESSAGE_INDEX, uniq
        head["alen"] = counts * _INDEX_PAIR.itemsize
        head["len"] = 2 + 4 + head["alen"]
        sizes = _INDEX_HEAD.itemsize + counts * _INDEX_PAIR.itemsize
        starts = np.cumsum(sizes) - sizes
        out = np.empty(int(sizes.sum()), np.uint8)
        out[(starts[:, None] + np.arange(_INDEX_HEAD.itemsize)).ravel()] = head.view(np.uint8)
        pairs = np.empty(len(chs), _INDEX_PAIR)
        pairs["log"], pairs["off"] = logs, at
        group = np.repeat(np.arange(len(uniq)), counts)
        pair_at = (
            starts[group] + _INDEX_HEAD.itemsize + (np.arange(len(chs)) - first[group]) * _INDEX_PAIR.itemsize
        )
        out[(pair_at[:, None] + np.arange(_INDEX_PAIR.itemsize)).ravel()] = pairs.view(np.uint8)
        offsets["off"] = index_at + starts
        return out.tobytes(), offsets

    def _statistics(self) -> bytes:
        used = np.flatnonzero(self._counts)
        counts = np.empty(len(used), _CHANNEL_COUNT)
        counts["ch"], counts["n"] = used, self._counts[used]
        lo = min((a for a, _ in self._spans), default=0)
        hi = max((b for _, b in self._spans), default=0)
        body = struct.pack(
            "<QHIIIIQQ",
            int(self._counts.sum()),
            len(self._schemas),
            len(self._channels),
            0,
            len(self._meta_index),
            len(self._chunk_index),
            lo,
            hi,
        )
        return _record(Opcode.STATISTICS, body + struct.pack("<I", counts.nbytes) + counts.tobytes())

    # -- the file -----------------------------------------------------------------
    def _out(self, data: bytes) -> None:
        self._f.write(data)
        self._pos += len(data)
