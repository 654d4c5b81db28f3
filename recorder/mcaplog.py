"""Writing a recording in the layout of ``dbmc_io.layout``: channels made on
first use, states encoded as CDR a batch at a time with numpy (``states``,
the hot path), chunks and flushes.

Chunks are zstd-compressed, ``CHUNK_SIZE`` bytes uncompressed, and flushed at
least every ``FLUSH_EVERY`` wall seconds: a recorder killed with SIGKILL
loses at most the one chunk in memory. A finished file ends with a
``dbmc.counts`` metadata record and the MCAP summary section.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import foxglove
import numpy as np

from dbmc import __version__
from dbmc_io.layout import (
    CDR_LE,
    FORMAT,
    META_COUNTS,
    META_RECORDING,
    SCHEMAS,
    STATE_DTYPE,
    STATE_MSG,
    STATE_SCHEMA,
    STATE_SIZE,
    relative,
    schema_for,
    topic,
)
from recorder.writer import SchemaDef, open_writer

LIBRARY = f"dbmc-recorder/{__version__}"
#: Uncompressed chunk size: about 3,000 state messages, the most a SIGKILL can lose.
CHUNK_SIZE = 256 * 1024
#: Wall seconds between forced chunk flushes, so a slow run also reaches the disk.
FLUSH_EVERY = 1.0


def sim_ns(t: float) -> int:
    return max(0, round(t * 1e9))


class McapLog:
    """Writes one recording. ``states()`` is the hot path (CDR); everything else is JSON.

    ``writer`` is one of ``recorder.writer.WRITERS``; ``context`` the
    foxglove-sdk context a live Foxglove server shares (foxglove writer only;
    with ``path`` None the messages go to that server alone). ``part``: 0 for
    a run's recording, n for its n-th continuation (``RUN.n.mcap``, written by
    a restarted recorder). ``region`` and ``hosts``: a regional recorder's
    (``dbmc record --hosts``), written in the metadata: the file is that
    region's part of the run's set (``dbmc_io.parts``)."""

    def __init__(
        self,
        path: Path | None,
        run: str,
        writer: str = "numpy",
        context: foxglove.Context | None = None,
        part: int = 0,
        region: str = "",
        hosts: tuple[str, ...] = (),
    ) -> None:
        self.path, self.run = path, run
        schemas: dict[str, SchemaDef] = {STATE_SCHEMA: ("ros2msg", STATE_MSG.encode())}
        schemas |= {name: ("jsonschema", json.dumps(s).encode()) for name, s in SCHEMAS.items()}
        self._w = open_writer(writer, path, schemas, CHUNK_SIZE, LIBRARY, context)
        self._channels: dict[str, Any] = {}
        self._states = np.full(0, None, dtype=object)  # node index -> its state channel (None: not yet)
        self._last_flush = time.monotonic()
        self.finished = False
        self._closed = False
        self._w.metadata(
            META_RECORDING,
            {
                "format": FORMAT,
                "run": run,
                "part": str(part),
                # A regional recorder's (dbmc record --hosts): its part of the run's set.
                **({"region": region, "hosts": ",".join(hosts)} if region else {}),
                "recorder": LIBRARY,
                "writer": writer,
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "log_time": "receive time, ns since the Unix epoch",
                "publish_time": "sim time of the sender, ns (receive time when a message has none)"
                if writer != "foxglove"
                else "= log time (foxglove-sdk's writer); the sim time is the message's t",
            },
        )

    def channel(self, key: str) -> Any:
        ch = self._channels.get(key)
        if ch is None:
            ch = self._channels[key] = self._w.channel(topic(key), schema_for(relative(topic(key), self.run)))
        return ch

    def state(
        self,
        key: str,
        index: int,
        recv_ns: int,
        round_: int,
        t: float,
        x: float,
        epoch: int,
        e: float | None,
        aux: float = 0.0,
    ) -> None:
        """One decoded state message (``e`` None: not known)."""
        self.states(
            [key],
            np.array([index]),
            recv_ns,
            np.array([round_]),
            np.array([t]),
            np.array([x]),
            np.array([epoch]),
            np.array([np.nan if e is None else e]),
            np.array([aux]),
        )

    def states(
        self,
        keys: list[str],
        index: np.ndarray,
        recv_ns: int,
        rounds: np.ndarray,
        t: np.ndarray,
        x: np.ndarray,
        epoch: np.ndarray,
        e: np.ndarray,
        aux: np.ndarray,
    ) -> None:
        """Many decoded states, ``keys[j]`` the key of node ``index[j]``'s
        channel (``e`` NaN: not known), encoded in one pass (``STATE_DTYPE``)."""
        rec = np.empty(len(index), STATE_DTYPE)
        rec["cdr"] = CDR_LE
        rec["index"], rec["epoch"], rec["round"] = index, epoch, rounds
        rec["t"], rec["x"], rec["e"], rec["aux"] = t, x, e, aux
        if len(index) and int(index.max()) >= len(self._states):
            grown = np.full(max(int(index.max()) + 1, 2 * len(self._states)), None, dtype=object)
            grown[: len(self._states)] = self._states
            self._states = grown
        chs = self._states[index]
        for j in np.flatnonzero(chs == None).tolist():  # noqa: E711 (elementwise: the nodes without a channel yet)
            i = int(index[j])  # a node twice in the batch gets its channel once
            chs[j] = self._states[i] if self._states[i] is not None else self._state_channel(keys[j], i)
        pub = np.maximum(0, np.rint(np.asarray(t, dtype=np.float64) * 1e9)).astype(np.int64)
        self._w.write_states(chs, recv_ns, rec.tobytes(), STATE_SIZE, pub)

    def _state_channel(self, key: str, index: int) -> Any:
        ch = self._states[index] = self.channel(key)
        return ch

    def message(self, key: str, recv_ns: int, obj: Any) -> None:
        """A JSON message (publish time = its ``t`` when it has one)."""
        t = obj.get("t") if isinstance(obj, dict) else None
        pub = sim_ns(t) if isinstance(t, int | float) and t == t else recv_ns
        self._w.write(self.channel(key), recv_ns, json.dumps(obj).encode(), pub)

    def flush(self) -> None:
        """Everything so far to the disk, as a complete chunk."""
        self._w.flush()
        self._last_flush = time.monotonic()

    def maybe_flush(self, now: float) -> None:
        if now - self._last_flush >= FLUSH_EVERY:
            self._w.flush()
            self._last_flush = now

    def finish(self, counts: dict[str, Any]) -> None:
        """Counts metadata, summary section, footer; the file is complete."""
        self._w.metadata(META_COUNTS, {k: json.dumps(v) for k, v in counts.items()})
        self._w.finish()
        self.finished = True

    def close(self) -> None:
        """Close without finishing (a crash path): the file stays readable up to its last chunk."""
        if not self.finished and not self._closed:
            self._closed = True
            self._w.abort()
