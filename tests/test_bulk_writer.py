"""The ``numpy`` MCAP writer (``recorder.bulk_writer``) writes plain MCAP:
the official ``mcap`` reader gets every message back, in order, with the
times and bytes written; every Message Index record points at a message of
its channel with its log time; the summary's statistics count what is there;
the integrity check finds nothing wrong; a file aborted mid-run keeps its
closed chunks."""

from __future__ import annotations

import contextlib
import io
import struct
from pathlib import Path

import numpy as np
import pytest
import zstandard
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from dbmc_io import integrity
from recorder.bulk_writer import BulkWriter

SIZE = 52


def written(chunk_size: int, rounds: int, n: int) -> tuple[bytes, list[tuple[int, int, int, bytes]]]:
    """A file of ``rounds`` batches of ``n`` states (and a JSON message every
    tenth round), and what went in: (channel, log time, publish time, data)."""
    buf = io.BytesIO()
    w = BulkWriter(buf, chunk_size, "test")
    sid = w.schema("S", "ros2msg", b"uint8[52] b")
    jid = w.schema("J", "jsonschema", b"{}")
    w.metadata("dbmc.recording", {"run": "bw"})
    chs = [w.channel(f"/s/{i}", sid, "cdr") for i in range(n)]
    ev = w.channel("/event", jid, "json")
    rng = np.random.default_rng(5)
    want = []
    for k in range(rounds):
        data = rng.integers(0, 256, n * SIZE, dtype=np.uint8).tobytes()
        order = rng.permutation(n)
        pub = (np.arange(n) + 1000 * k).astype(np.int64)
        w.write_states(np.array(chs)[order], 10_000 + k, data, SIZE, pub)
        want += [(chs[order[j]], 10_000 + k, int(pub[j]), data[j * SIZE : (j + 1) * SIZE]) for j in range(n)]
        if k % 10 == 0:
            w.write(ev, 10_000 + k, b'{"k": %d}' % k, 7)
            want.append((ev, 10_000 + k, 7, b'{"k": %d}' % k))
    w.metadata("dbmc.counts", {"states": str(rounds * n)})
    w.finish()
    return buf.getvalue(), want


@pytest.mark.parametrize(
    ("chunk_size", "rounds", "n"),
    [(256 * 1024, 40, 500), (4096, 30, 50), (64, 5, 3)],
    ids=["a-message-per-channel-per-chunk", "many-per-channel-per-chunk", "a-chunk-per-batch"],
)
def test_the_official_reader_gets_back_every_message_and_the_indexes_point_at_them(
    chunk_size: int, rounds: int, n: int
) -> None:
    data, want = written(chunk_size, rounds, n)
    reader = make_reader(io.BytesIO(data))
    got = [(m.channel_id, m.log_time, m.publish_time, m.data) for _, _, m in reader.iter_messages()]
    assert sorted(got, key=lambda m: m[1]) == sorted(want, key=lambda m: m[1])
    assert got == want  # in log time, each batch in the order written
    summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    st = summary.statistics
    assert st.message_count == len(want) and st.channel_count == n + 1 and st.schema_count == 2
    assert sum(st.channel_message_counts.values()) == len(want)
    assert st.message_start_time == 10_000 and st.message_end_time == 10_000 + rounds - 1
    assert st.metadata_count == 2 and [m.name for m in reader.iter_metadata()] == [
        "dbmc.recording",
        "dbmc.counts",
    ]
    indexed = 0
    for ci in summary.chunk_indexes:
        at = ci.chunk_start_offset
        (size,) = struct.unpack_from("<I", data, at + 9 + 28)
        assert data[at + 9 + 32 : at + 9 + 32 + size] == b"zstd"
        start = at + 9 + 32 + size + 8
        body = zstandard.ZstdDecompressor().decompress(data[start : at + ci.chunk_length])
        assert len(body) == ci.uncompressed_size
        for ch, where in ci.message_index_offsets.items():
            op, length, cid, alen = struct.unpack_from("<BQHI", data, where)
            assert (op, cid, length) == (0x07, ch, 2 + 4 + alen)
            for j in range(alen // 16):
                log, off = struct.unpack_from("<QQ", data, where + 15 + 16 * j)
                mop, _, mch, _, mlog = struct.unpack_from("<BQHIQ", body, off)
                assert (mop, mch, mlog) == (0x05, ch, log)
                indexed += 1
    assert indexed == len(want)


def test_a_file_it_finished_has_no_damage_and_an_aborted_one_keeps_its_chunks(tmp_path: Path) -> None:
    data, _ = written(4096, 30, 50)
    path = tmp_path / "whole.mcap"
    path.write_bytes(data)
    assert integrity.check(path) == []
    with open(tmp_path / "cut.mcap", "wb") as f:
        w = BulkWriter(f, 4096, "test")
        sid = w.schema("S", "ros2msg", b"uint8[52] b")
        chs = np.array([w.channel(f"/s/{i}", sid, "cdr") for i in range(50)])
        for k in range(10):
            w.write_states(chs, k, bytes(50 * SIZE), SIZE, np.zeros(50, np.int64))
        w.abort()
    got = []
    with open(tmp_path / "cut.mcap", "rb") as f, contextlib.suppress(EndOfFile):  # no footer: it ends early
        got += StreamReader(f).records
    assert sum(type(r).__name__ == "Message" for r in got) == 500  # every batch in a closed chunk
    assert not any(type(r).__name__ in ("Footer", "Statistics") for r in got)  # not finished
