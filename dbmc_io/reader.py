"""Reading a recording back: every message, or only what the summary needs.

``read`` makes one streaming pass with the non-seeking ``mcap`` stream
reader, so a file whose recorder was killed reads up to its last complete
chunk; such a file is reported as not finished (no ``dbmc.counts``
metadata, no footer). ``read_summary`` reads a finished file's summary
section (statistics: messages per channel; the metadata index) and, through
the chunk and message indexes, only the messages of the channels that are
neither states nor live errors (config, truth, events, control,
``recorder/rounds``, ...): it decompresses only the chunks that hold one
and parses only those records, so it takes a fraction of a second where
decoding 3 million states takes a minute. Missing, empty, foreign (not MCAP) and non-DBMC MCAP files are
``DbmcError``s.

``read_set`` reads a recording with its continuations: a recorder restarted
during the run (``dbmc launch --restart-recorder``) writes ``RUN.1.mcap``,
``RUN.2.mcap``, ... (``dbmc_io.layout.continuation``; metadata ``part`` 1,
2, ...), read as one recording whose states are all of theirs and whose end
is the last part's.
"""

from __future__ import annotations

import dataclasses
import io
import json
import struct
from array import array
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import FOOTER_SIZE
from mcap.records import (
    Channel,
    Chunk,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)
from mcap.stream_reader import MAGIC_SIZE, CRCValidationError, StreamReader, get_chunk_data_stream
from tqdm import tqdm

from dbmc.codec import MessageError
from dbmc.errors import DbmcError
from dbmc.messages import RunDescription
from dbmc_io import files
from dbmc_io.layout import META_COUNTS, META_RECORDING, continuation, relative

try:
    from zstandard import ZstdError
except ImportError:  # zstandard is a dependency; the fallback only keeps the except clause valid
    ZstdError = ValueError  # type: ignore[misc,assignment]


@dataclass
class Other:
    """A non-state message, in file order."""

    rel: str  # topic relative to the run root, e.g. "truth", "event/sources"
    log_ns: int
    obj: Any


@dataclass
class Recording:
    path: Path
    run: str
    describe: RunDescription
    meta: dict[str, str]
    counts: dict[str, Any] | None
    finished: bool
    problem: str | None  # why the file is not finished
    library: str
    truths: list[dict[str, Any]] = field(default_factory=list)
    topology: dict[str, Any] | None = None
    channels: Counter[str] = field(default_factory=Counter)
    others: list[Other] = field(default_factory=list)
    #: The ``recorder/rounds`` message of a proper finish (per-round counts and extremes).
    rounds: dict[str, Any] | None = None
    #: False when only the summary was read (``read_summary``): the state arrays are empty.
    decoded: bool = True
    #: State channels with messages (``read_summary``; ``read`` leaves it to the states).
    state_channels: int | None = None
    # States, one entry per message, in file order.
    index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    round: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    x: np.ndarray = field(default_factory=lambda: np.zeros(0))
    epoch: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    log_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    parts: list[str] = field(default_factory=list)  # continuation files read with it (read_set)
    gaps: list[dict[str, Any]] = field(default_factory=list)  # router outages (recorder/gap)

    @property
    def n(self) -> int:
        return len(self.describe.ids)

    @property
    def ids(self) -> list[str]:
        return list(self.describe.ids)


#: The per-state arrays of a ``Recording``.
STATE_COLUMNS = ("index", "round", "t", "x", "epoch", "log_ns")


def has_continuation(path: Path) -> bool:
    """Whether a continuation file (``RUN.1.mcap``) lies beside ``path``."""
    return continuation(path, 1).exists()


def read_set(path: Path, progress: bool = False) -> Recording:
    """``path`` and the continuation files of the same run beside it, as one
    recording: every part's states and messages in order, the end (counts,
    finished) of the last part."""
    first = read(path, progress)
    parts = [first]
    while continuation(path, len(parts)).exists():
        rec = read(continuation(path, len(parts)), progress)
        if rec.run != first.run or rec.meta.get("part") != str(len(parts)):
            break
        parts.append(rec)
    if len(parts) == 1:
        return first
    last = parts[-1]
    return dataclasses.replace(
        first,
        counts=last.counts,
        finished=last.finished,
        problem=last.problem,
        channels=sum((r.channels for r in parts), Counter()),
        others=[o for r in parts for o in r.others],
        rounds=None,
        parts=[str(r.path) for r in parts],
        gaps=[g for r in parts for g in r.gaps],
        **{k: np.concatenate([getattr(r, k) for r in parts]) for k in STATE_COLUMNS},
    )


def _not_dbmc(path: Path, why: str) -> DbmcError:
    return DbmcError(
        f"{path} is an MCAP file but not a DBMC recording ({why}); give a file written by "
        f"dbmc record or dbmc launch"
    )


def _check(path: Path) -> None:
    files.check_input(path, "recording", "give a .mcap recording (dbmc record / dbmc launch)")
    with open(path, "rb") as f:
        magic = f.read(8)
        if len(magic) < 8 or magic[1:5] != b"MCAP":
            raise DbmcError(f"{path} is not an MCAP file; give a .mcap recording from dbmc record")


def read(path: Path, progress: bool = False) -> Recording:
    """The whole recording; DbmcError for anything that is not a readable DBMC
    recording. ``progress``: a progress bar on stderr (by bytes read) when
    the pass takes over a second and stderr is a terminal."""
    _check(path)
    with open(path, "rb") as raw:
        if not progress:
            return _read(path, raw)
        with tqdm.wrapattr(
            raw,
            "read",
            total=path.stat().st_size,
            desc=f"reading {path.name}",
            delay=1.0,
            disable=None,
            leave=False,
        ) as f:
            return _read(path, f)


def _read(path: Path, f: Any) -> Recording:
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}  # id -> (relative topic, schema name)
    meta: dict[str, str] | None = None
    counts: dict[str, Any] | None = None
    describe: RunDescription | None = None
    footer = False
    problem: str | None = None
    library = ""
    run = ""
    cols = {k: array("q") for k in ("index", "round", "epoch", "log_ns")}
    fcols = {k: array("d") for k in ("t", "x")}
    rec_truths: list[dict[str, Any]] = []
    topology = None
    counter: Counter[str] = Counter()
    others: list[Other] = []
    gaps: list[dict[str, Any]] = []
    per_round = None
    # validate_crcs: a damaged chunk ends the pass as damage, not as a message that does not parse.
    reader = StreamReader(f, record_size_limit=1 << 30, validate_crcs=True)
    try:
        for r in reader.records:
            if isinstance(r, Message):
                rel, schema = channels[r.channel_id]
                if schema == "dbmc.State":
                    s = json.loads(r.data)
                    cols["index"].append(s["index"])
                    cols["round"].append(s["round"])
                    cols["epoch"].append(s["epoch"])
                    cols["log_ns"].append(r.log_time)
                    fcols["t"].append(s["t"])
                    fcols["x"].append(s["x"])
                    counter["state/*"] += 1
                    continue
                obj = json.loads(r.data)
                counter[rel] += 1
                if rel == "ctrl/config" and describe is None:
                    try:
                        describe = RunDescription.from_obj(obj)
                    except MessageError as exc:
                        raise _not_dbmc(
                            path, f"its run description does not parse ({exc}); recorded by an older dbmc?"
                        ) from None
                elif rel == "truth":
                    rec_truths.append(obj)
                elif rel == "recorder/topology":
                    topology = obj
                elif rel == "recorder/gap":
                    gaps.append(obj)
                if rel == "recorder/rounds":
                    per_round = obj
                if not rel.startswith("recorder/"):
                    others.append(Other(rel, r.log_time, obj))
            elif isinstance(r, Schema):
                schemas[r.id] = r.name
            elif isinstance(r, Channel):
                if meta is None:
                    raise _not_dbmc(path, "no dbmc.recording metadata before its channels")
                channels[r.id] = (relative(r.topic, run), schemas.get(r.schema_id, ""))
            elif isinstance(r, Metadata):
                if r.name == META_RECORDING:
                    meta = dict(r.metadata)
                    run = meta.get("run", "")
                elif r.name == META_COUNTS:
                    counts = {k: json.loads(v) for k, v in r.metadata.items()}
            elif isinstance(r, Footer):
                footer = True
            elif isinstance(r, Header):
                library = r.library
    except (McapError, CRCValidationError, struct.error, ZstdError, EOFError) as exc:
        problem = f"the file ends early or is damaged ({type(exc).__name__}: {exc})"
    except (KeyError, ValueError, TypeError) as exc:
        raise _not_dbmc(path, f"a message does not follow the DBMC layout: {exc}") from None
    if meta is None:
        if problem:
            raise DbmcError(f"{path}: {problem}, before anything of a recording could be read")
        raise _not_dbmc(path, "no dbmc.recording metadata")
    if describe is None:
        raise DbmcError(
            f"{path}: the recording has no run config"
            + (f"; {problem}" if problem else "")
            + " (was the recorder killed right after starting?)"
        )
    if problem is None and (not footer or counts is None):
        problem = "the recorder did not finish the file (no dbmc.counts metadata)"
    out = Recording(
        path,
        run,
        describe,
        meta,
        counts,
        problem is None,
        problem,
        library,
        rec_truths,
        topology,
        counter,
        others,
        rounds=per_round,
    )
    out.gaps = gaps
    for k, v in cols.items():
        setattr(out, k, np.frombuffer(v, dtype=np.int64).copy() if len(v) else np.zeros(0, np.int64))
    for k, v in fcols.items():
        setattr(out, k, np.frombuffer(v, dtype=np.float64).copy() if len(v) else np.zeros(0))
    return out


def read_summary(path: Path) -> Recording | None:
    """A finished recording without its states (``decoded`` False), from the
    summary section and the non-state channels; None when the file has no
    usable summary (not finished: ``read`` it). DbmcError as ``read``."""
    _check(path)
    with open(path, "rb") as f:
        try:
            return _read_summary(path, f)
        except (McapError, struct.error, ZstdError, EOFError, OSError, KeyError, ValueError, IndexError):
            return None  # no usable summary: the full pass reads what there is, or says what is wrong


#: A chunk index's map of message index offsets: (channel id u16, file offset u64) entries.
_INDEX_ENTRY = np.dtype([("channel", "<u2"), ("offset", "<u8")])


@dataclass
class _Summary:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    statistics: Statistics | None = None
    metadata: list[MetadataIndex] = field(default_factory=list)
    chunks: list[tuple[int, np.ndarray]] = field(default_factory=list)  # (chunk offset, its index map)


def _summary_section(f: Any) -> _Summary | None:
    """The summary section's records; chunk indexes parsed with numpy. The
    ``mcap`` reader's ``get_summary`` parses each chunk index's map of one
    message index offset per channel field by field: 1,661 chunks x 500
    channels took it ~1 s of the demo file's ``dbmc info``, this ~0.05 s."""
    f.seek(-(FOOTER_SIZE + MAGIC_SIZE), io.SEEK_END)
    if f.read(1) != bytes([Opcode.FOOTER]):
        return None
    f.read(8)
    footer = Footer.read(ReadDataStream(f))
    if footer.summary_start == 0:
        return None
    end = footer.summary_offset_start or f.seek(0, io.SEEK_END) - FOOTER_SIZE - MAGIC_SIZE
    f.seek(footer.summary_start)
    buf = f.read(end - footer.summary_start)
    out = _Summary()
    pos = 0
    while pos + 9 <= len(buf):
        op, length = buf[pos], int.from_bytes(buf[pos + 1 : pos + 9], "little")
        body = buf[pos + 9 : pos + 9 + length]
        pos += 9 + length
        if op == Opcode.CHUNK_INDEX:
            # start time, end time, chunk start offset, chunk length (u64 each), map byte length (u32)
            n = int.from_bytes(body[32:36], "little") // _INDEX_ENTRY.itemsize
            entries = np.frombuffer(body, dtype=_INDEX_ENTRY, count=n, offset=36)
            out.chunks.append((int.from_bytes(body[16:24], "little"), entries))
            continue
        stream = ReadDataStream(io.BytesIO(body))
        if op == Opcode.SCHEMA:
            sc = Schema.read(stream)
            out.schemas[sc.id] = sc
        elif op == Opcode.CHANNEL:
            ch = Channel.read(stream)
            out.channels[ch.id] = ch
        elif op == Opcode.STATISTICS:
            out.statistics = Statistics.read(stream)
        elif op == Opcode.METADATA_INDEX:
            out.metadata.append(MetadataIndex.read(stream))
    return out


def _read_summary(path: Path, f: Any) -> Recording | None:
    summary = _summary_section(f)
    if summary is None or summary.statistics is None or not summary.chunks:
        return None
    metas: dict[str, dict[str, str]] = {}
    for mi in summary.metadata:
        f.seek(mi.offset + 9)
        m = Metadata.read(ReadDataStream(f))
        metas[m.name] = dict(m.metadata)
    meta = metas.get(META_RECORDING)
    if meta is None:
        raise _not_dbmc(path, "no dbmc.recording metadata")
    if META_COUNTS not in metas:
        return None
    run = meta.get("run", "")
    channels = {
        cid: (relative(ch.topic, run), summary.schemas[ch.schema_id].name if ch.schema_id else "")
        for cid, ch in summary.channels.items()
    }
    # Channel id -> read it: neither states nor the live errors (a message every
    # --period, so in most chunks; recorder/rounds holds what info needs of them).
    wanted = np.zeros(max(channels, default=0) + 1, dtype=bool)
    skip = ("dbmc.State", "dbmc.Errors")
    wanted[[cid for cid, (_, schema) in channels.items() if schema not in skip]] = True
    found: list[tuple[int, int, Message]] = []  # (chunk offset, offset in chunk, message)
    for chunk_offset, entries in summary.chunks:
        hits = entries[wanted[entries["channel"]]]
        if not len(hits):
            continue
        offsets: list[int] = []
        for index_offset in hits["offset"].tolist():
            f.seek(index_offset + 9)  # past the record's opcode and length
            offsets += [off for _, off in MessageIndex.read(ReadDataStream(f)).records]
        f.seek(chunk_offset + 9)
        stream, _ = get_chunk_data_stream(Chunk.read(ReadDataStream(f)))
        for off in sorted(offsets):
            stream.read(off - stream.count)
            stream.read1()
            found.append((chunk_offset, off, Message.read(stream, stream.read8())))
    found.sort(key=lambda m: (m[0], m[1]))
    f.seek(0)
    header = next(StreamReader(f).records)
    counter: Counter[str] = Counter()
    for cid, c in summary.statistics.channel_message_counts.items():
        rel, schema = channels[cid]
        if c:
            counter["state/*" if schema == "dbmc.State" else rel] += c
    out = Recording(
        path,
        run,
        None,  # type: ignore[arg-type]  # the run description, set below once read
        meta,
        {k: json.loads(v) for k, v in metas[META_COUNTS].items()},
        True,
        None,
        header.library if isinstance(header, Header) else "",
        channels=counter,
        decoded=False,
    )
    out.state_channels = sum(
        1
        for cid, c in summary.statistics.channel_message_counts.items()
        if c and channels[cid][1] == "dbmc.State"
    )
    describe = None
    for _, _, m in found:
        rel = channels[m.channel_id][0]
        obj = json.loads(m.data)
        if rel == "ctrl/config" and describe is None:
            describe = obj
        elif rel == "truth":
            out.truths.append(obj)
        elif rel == "recorder/topology":
            out.topology = obj
        elif rel == "recorder/rounds":
            out.rounds = obj
        elif rel == "recorder/gap":
            out.gaps.append(obj)
        if not rel.startswith("recorder/"):
            out.others.append(Other(rel, m.log_time, obj))
    if describe is None:
        return None
    try:
        out.describe = RunDescription.from_obj(describe)
    except MessageError as exc:
        why = f"its run description does not parse ({exc}); recorded by an older dbmc?"
        raise _not_dbmc(path, why) from None
    return out
