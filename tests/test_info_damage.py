"""``dbmc info`` finds a damaged recording by default:
flipped bytes in a chunk, random bytes written into the middle, a file cut
short and a zeroed summary are each named with their byte offset and the
rounds they affect, and exit 1; ``--verify`` exits 1 on the same files.

The recordings are written in the test, without processes: the recorder's
``Recorder`` and ``McapLog`` fed a reference-simulator run, as the recorder
process does (config, truth, states, ``recorder/rounds``, counts)."""

from __future__ import annotations

import random
import struct
import zlib
from pathlib import Path

import pytest

from dbmc import keys, scenario
from dbmc_cli.main import main as cli_main
from dbmc_io import integrity
from recorder import info
from recorder.feed import reference_feed
from recorder.mcaplog import McapLog
from recorder.record import Recorder
from recorder.stream import LiveView

RUN = "dmg"


def record(path: Path, writer: str = "mcap", claim: int = 0) -> Path:
    """A finished recording of a 20-node run of 800 rounds (6 chunks);
    ``claim``: states its recorder says it wrote beyond those it did."""
    sc = scenario.from_dict(
        {
            "name": "damage-test",
            "graph": {"kind": "rgg", "n": 20, "seed": 3, "width": 1.0, "height": 1.0, "radius": 0.4},
            "protocol": {"kind": "ppt", "Ts": 0.25},
            "run": {"duration": 8.0, "dt": 0.01},
        }
    )
    feed = reference_feed(scenario.prepare(sc, scenario.build_graph(sc.graph)), RUN)
    log = McapLog(path, RUN, writer)
    log.message(keys.ctrl(RUN, "config"), 1, feed.describe.to_obj())
    rec = Recorder(RUN, feed.describe, log, LiveView(feed.describe, None, 0.1, 0.3))
    for truth in feed.truths:
        rec.on_sample(keys.truth(RUN), truth.encode(), 1, 0.0)
    for k in range(len(feed.x)):
        for i, payload in feed.payloads(k):
            rec.on_sample(feed.state_keys[i], payload, 1000 + k, k / 100)
    rec.tick(1e9, everything=True)
    log.message(rec.rounds_key, 2, rec.per_round.message())
    counts = rec.counts("done")
    log.finish({**counts, "states": counts["states"] + claim})
    return path


@pytest.fixture(scope="module")
def whole(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    return record(tmp_path_factory.mktemp("rec") / "whole.mcap").read_bytes()


def chunk_offsets(data: bytes) -> list[int]:
    """The chunks' byte offsets, by walking the records."""
    out, pos = [], 8
    while data[pos] != 0x0F:  # DataEnd
        if data[pos] == 0x06:
            out.append(pos)
        pos += 9 + int.from_bytes(data[pos + 1 : pos + 9], "little")
    return out


def info_of(path: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, str]:
    code = cli_main(["info", str(path), *extra])
    return code, capsys.readouterr().out


@pytest.mark.parametrize("writer", ["numpy", "mcap", "foxglove"])
def test_a_whole_recording_has_no_damage_and_exits_0(
    tmp_path: Path, writer: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = record(tmp_path / "r.mcap", writer)
    assert integrity.check(path) == []
    code, out = info_of(path, capsys)
    assert code == 0 and "DAMAGED" not in out
    assert info.load(path)["recording"]["damage"] == []


@pytest.mark.parametrize("writer", ["numpy", "mcap", "foxglove"])
def test_flipped_bytes_in_a_chunk_are_found_with_offset_and_rounds(
    tmp_path: Path, writer: str, capsys: pytest.CaptureFixture[str]
) -> None:
    data = bytearray(record(tmp_path / "r.mcap", writer).read_bytes())
    chunk = chunk_offsets(bytes(data))[1]
    for i in range(chunk + 200, chunk + 264):
        data[i] ^= 0xFF
    path = tmp_path / "flipped.mcap"
    path.write_bytes(data)
    (d,) = integrity.check(path)
    assert d.kind == "chunk" and d.offset == chunk and f"byte {chunk}" in d.what
    lo, hi = d.rounds  # type: ignore[misc]
    assert 0 < lo < hi < 800  # the band of rounds between the intact chunks around it
    code, out = info_of(path, capsys)
    assert code == 1 and f"DAMAGED             the chunk at byte {chunk}" in out
    assert f"rounds {lo}-{hi}" in out
    assert info_of(path, capsys, "--verify")[0] == 1


def test_random_bytes_in_the_middle_are_found(
    tmp_path: Path, whole: bytes, capsys: pytest.CaptureFixture[str]
) -> None:
    """The issue's case: 4 KB of random bytes in the middle of a finished file."""
    data = bytearray(whole)
    mid = len(data) // 2
    data[mid : mid + 4096] = random.Random(1).randbytes(4096)
    path = tmp_path / "random.mcap"
    path.write_bytes(data)
    found = integrity.check(path)
    assert found and all(d.kind in ("chunk", "framing") for d in found)
    assert found[0].offset <= mid + 4096
    code, out = info_of(path, capsys)
    assert code == 1 and "DAMAGED" in out
    assert info_of(path, capsys, "--verify")[0] == 1


def test_a_truncated_file_names_where_it_ends_and_the_rounds_lost(
    tmp_path: Path, whole: bytes, capsys: pytest.CaptureFixture[str]
) -> None:
    chunk = chunk_offsets(whole)[2]
    path = tmp_path / "cut.mcap"
    path.write_bytes(whole[: chunk + 300])
    (d,) = integrity.check(path)
    assert d.kind == "end" and d.offset == chunk and f"ends at byte {chunk + 300}" in d.what
    s = info.load(path)
    (damage,) = s["recording"]["damage"]
    first_lost = damage["rounds"][0]
    assert first_lost > 0 and damage["rounds"][1] == s["rounds_planned"]
    assert first_lost == s["states"]["rounds_recorded"]  # the rounds after the newest state read
    code, out = info_of(path, capsys)
    assert code == 1 and "NOT FINISHED" in out and f"rounds {first_lost}-800" in out
    # Cut at a record boundary (as a recorder killed between two chunks leaves it): still not whole.
    path.write_bytes(whole[:chunk])
    (d,) = integrity.check(path)
    assert d.kind == "end" and "not finished" in d.what
    assert info_of(path, capsys)[0] == 1


def test_a_zeroed_summary_is_found_and_the_states_still_read(
    tmp_path: Path, whole: bytes, capsys: pytest.CaptureFixture[str]
) -> None:
    footer = len(whole) - 8 - 29
    start = struct.unpack_from("<Q", whole, footer + 9)[0]
    data = bytearray(whole)
    data[start:footer] = bytes(footer - start)
    path = tmp_path / "zeroed.mcap"
    path.write_bytes(data)
    (d,) = integrity.check(path)
    assert d.kind == "summary" and d.offset == start and d.rounds is None
    s = info.load(path)
    assert s["states"]["recorded"] == 20 * 801  # every state is in the data section
    code, out = info_of(path, capsys)
    assert code == 1 and "the summary section" in out and "is damaged" in out


def test_a_summary_whose_counts_disagree_with_the_chunks_is_named(tmp_path: Path, whole: bytes) -> None:
    """A summary rewritten consistently (its CRC recomputed) but with a chunk
    index dropped: the chunk index no longer matches the data section."""
    footer = len(whole) - 8 - 29
    start, offsets_start = struct.unpack_from("<QQ", whole, footer + 9)
    pos, kept, dropped = start, bytearray(), False
    while pos < offsets_start:
        length = int.from_bytes(whole[pos + 1 : pos + 9], "little")
        if whole[pos] == 0x08 and not dropped:  # the first chunk index
            dropped = True
        else:
            kept += whole[pos : pos + 9 + length]
        pos += 9 + length
    # The summary offsets' records point into the old layout: left out.
    body = bytes(kept)
    foot = struct.pack("<BQQQ", 0x02, 20, start, 0)
    crc = zlib.crc32(body + foot)
    path = tmp_path / "index.mcap"
    path.write_bytes(whole[:start] + body + foot + struct.pack("<I", crc) + whole[-8:])
    found = integrity.check(path)
    assert found and all(d.kind == "counts" for d in found)
    assert f"byte {chunk_offsets(whole)[0]} is not in the summary's chunk index" in found[0].what


@pytest.mark.parametrize("verify", [False, True])
def test_fewer_states_than_the_recorder_wrote_is_a_mismatch(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], verify: bool
) -> None:
    path = record(tmp_path / "claims.mcap", claim=3)
    assert integrity.check(path) == []  # the bytes are whole: only the counts disagree
    code, out = info_of(path, capsys, *(["--verify"] if verify else []))
    assert code == 1 and "the file holds 16020 states, its recorder counted 16023 written" in out
