"""The three MCAP writers a recording can be written with, behind one interface.

- ``numpy`` (the default): ``recorder.bulk_writer``, which makes a batch of
  states MCAP records in one numpy pass (``write_states``); it writes the
  publish time it is given (the sender's sim time) and sequence 0.
- ``foxglove`` (the default with ``--foxglove``): foxglove-sdk's native (Rust) writer,
  ``foxglove.open_mcap``, one ``foxglove.Channel`` per topic, fed bytes (the
  states' CDR, the rest's JSON) through the channel's native ``log`` (the
  Python wrapper's type checks skipped on the hot path). Its channels live in
  a ``foxglove.Context`` of their own, which a Foxglove WebSocket server
  (``--foxglove``) can share: every message logged goes to the file and to the
  live viewers alike. Its ``Channel.log`` takes no publish time and no
  sequence: it writes publish time = log time and numbers each channel's
  messages 1, 2, ...
- ``mcap``: the pure-Python ``mcap`` package's ``Writer``, the floor the
  benchmark compares against; publish time and sequence as ``numpy``'s.

A schema is (schema encoding, data): ``ros2msg`` channels carry ``cdr``
messages, ``jsonschema`` ones ``json``. All three write zstd chunks of
``chunk_size`` uncompressed bytes, a message index after each chunk, the
summary section (schemas, channels, statistics, chunk and metadata indexes)
on ``finish``; ``flush`` closes the open chunk
and puts it on the disk.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any, Protocol

import foxglove
import numpy as np
from foxglove.mcap import MCAPWriteOptions
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType
from mcap.writer import Writer as PyWriter

from dbmc.errors import DbmcError
from recorder.bulk_writer import BulkWriter

WRITERS = ("numpy", "foxglove", "mcap")
#: A schema's encoding -> its channels' message encoding.
_MESSAGE_ENCODING = {
    SchemaEncoding.ROS2: MessageEncoding.CDR,
    SchemaEncoding.JSONSchema: MessageEncoding.JSON,
}
#: A schema: (schema encoding, its data).
SchemaDef = tuple[str, bytes]


class Writer(Protocol):
    """What ``recorder.mcaplog.McapLog`` needs of a writer; a channel is an opaque handle."""

    kind: str

    def channel(self, topic: str, schema: str) -> Any: ...

    def write(self, ch: Any, log_ns: int, data: bytes, publish_ns: int) -> None: ...

    def write_states(
        self, chs: Sequence[Any], log_ns: int, data: bytes, size: int, publish_ns: np.ndarray
    ) -> None:
        """``len(chs)`` messages of ``size`` bytes, end to end in ``data``."""
        ...

    def metadata(self, name: str, values: dict[str, str]) -> None: ...

    def flush(self) -> None: ...

    def finish(self) -> None: ...

    def abort(self) -> None: ...


def _cannot_write(path: Path, exc: Exception) -> DbmcError:
    why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
    return DbmcError(f"cannot write the recording {path}: {why}; choose a writable --out path")


def _create(path: Path) -> IO[bytes]:
    """``path`` opened for writing, replacing what is there (closed by the writer's finish or abort)."""
    try:
        return open(path, "wb")
    except OSError as exc:
        raise _cannot_write(path, exc) from None


class FoxgloveWriter:
    """foxglove-sdk's writer; ``context`` is the one a live server may share.
    Without a ``path`` there is no file: the channels feed the context's
    other sinks alone (``dbmc replay --foxglove``)."""

    kind = "foxglove"

    def __init__(
        self, path: Path | None, schemas: dict[str, SchemaDef], chunk_size: int, context: foxglove.Context
    ) -> None:
        self.context = context
        opts = MCAPWriteOptions(chunk_size=chunk_size, profile="", compression_threads=0)
        self._w: foxglove.mcap.MCAPWriter | None = None
        if path is not None:
            try:
                self._w = foxglove.open_mcap(path, allow_overwrite=True, context=context, writer_options=opts)
            except Exception as exc:  # the SDK raises its own error types for I/O failures
                raise _cannot_write(path, exc) from None
        self._schemas = {
            name: foxglove.Schema(name=name, encoding=encoding, data=data)
            for name, (encoding, data) in schemas.items()
        }

    def channel(self, topic: str, schema: str) -> Any:
        sc = self._schemas[schema]
        ch = foxglove.Channel(
            topic, schema=sc, message_encoding=_MESSAGE_ENCODING[sc.encoding], context=self.context
        )
        return ch.base  # the native channel: log(bytes, log_time)

    def write(self, ch: Any, log_ns: int, data: bytes, publish_ns: int) -> None:
        ch.log(data, log_ns)

    def write_states(
        self, chs: Sequence[Any], log_ns: int, data: bytes, size: int, publish_ns: np.ndarray
    ) -> None:
        for j, ch in enumerate(chs):
            ch.log(data[j * size : (j + 1) * size], log_ns)

    def metadata(self, name: str, values: dict[str, str]) -> None:
        if self._w is not None:
            self._w.write_metadata(name, values)

    def flush(self) -> None:
        if self._w is not None:
            self._w.flush()

    def finish(self) -> None:
        if self._w is not None:
            self._w.close()

    def abort(self) -> None:
        # The SDK always ends the file with its summary; without dbmc.counts the
        # reader still reports it as not finished.
        self.finish()


class PyMcapWriter:
    """The ``mcap`` package's writer."""

    kind = "mcap"

    def __init__(self, path: Path, schemas: dict[str, SchemaDef], chunk_size: int, library: str) -> None:
        self._file = _create(path)
        self._w = PyWriter(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="", library=library)
        self._schema_ids = {
            name: (self._w.register_schema(name, encoding, data), _MESSAGE_ENCODING[encoding])
            for name, (encoding, data) in schemas.items()
        }

    def channel(self, topic: str, schema: str) -> int:
        sid, encoding = self._schema_ids[schema]
        return self._w.register_channel(topic, encoding, sid)

    def write(self, ch: int, log_ns: int, data: bytes, publish_ns: int) -> None:
        self._w.add_message(ch, log_ns, data, publish_ns)

    def write_states(
        self, chs: Sequence[int], log_ns: int, data: bytes, size: int, publish_ns: np.ndarray
    ) -> None:
        add = self._w.add_message
        for j, (ch, pub) in enumerate(zip(chs, publish_ns.tolist(), strict=True)):
            add(ch, log_ns, data[j * size : (j + 1) * size], pub)

    def metadata(self, name: str, values: dict[str, str]) -> None:
        self._w.add_metadata(name, values)

    def flush(self) -> None:
        self._w.flush()  # type: ignore[no-untyped-call]

    def finish(self) -> None:
        self._w.finish()
        self._file.close()

    def abort(self) -> None:
        if not self._file.closed:
            self._w.flush()  # type: ignore[no-untyped-call]
            self._file.close()


class NumpyWriter:
    """``recorder.bulk_writer``'s writer."""

    kind = "numpy"

    def __init__(self, path: Path, schemas: dict[str, SchemaDef], chunk_size: int, library: str) -> None:
        self._file = _create(path)
        self._w = BulkWriter(self._file, chunk_size, library)
        self._schema_ids = {
            name: (self._w.schema(name, encoding, data), _MESSAGE_ENCODING[encoding])
            for name, (encoding, data) in schemas.items()
        }

    def channel(self, topic: str, schema: str) -> int:
        sid, encoding = self._schema_ids[schema]
        return self._w.channel(topic, sid, encoding)

    def write(self, ch: int, log_ns: int, data: bytes, publish_ns: int) -> None:
        self._w.write(ch, log_ns, data, publish_ns)

    def write_states(
        self, chs: Sequence[int], log_ns: int, data: bytes, size: int, publish_ns: np.ndarray
    ) -> None:
        self._w.write_states(np.asarray(chs, np.uint16), log_ns, data, size, publish_ns)

    def metadata(self, name: str, values: dict[str, str]) -> None:
        self._w.metadata(name, values)

    def flush(self) -> None:
        self._w.flush()

    def finish(self) -> None:
        self._w.finish()
        self._file.close()

    def abort(self) -> None:
        if not self._file.closed:
            self._w.abort()
            self._file.close()


def open_writer(
    kind: str,
    path: Path | None,
    schemas: dict[str, SchemaDef],
    chunk_size: int,
    library: str,
    context: foxglove.Context | None = None,
) -> Writer:
    """A writer of ``kind`` (one of ``WRITERS``) on ``path``, replacing what is
    there (None: no file, foxglove only); ``library`` names the writing program
    in the header (``numpy``, ``mcap``; foxglove-sdk writes its own name there)."""
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
    if kind == "foxglove":
        return FoxgloveWriter(path, schemas, chunk_size, context or foxglove.Context())
    if kind == "numpy" and path is not None:
        return NumpyWriter(path, schemas, chunk_size, library)
    if kind == "mcap" and path is not None:
        return PyMcapWriter(path, schemas, chunk_size, library)
    raise DbmcError(f"--writer {kind!r}: choose one of {', '.join(WRITERS)}")
