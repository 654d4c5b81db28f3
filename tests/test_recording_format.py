"""The states' encoding in a recording (``dbmc_io.layout``: ros2msg + cdr) and
the two ways ``dbmc_io.reader`` reads them back: the official ROS 2 decoder
reads every state the recorder wrote, the bulk path gives what the
per-message path gives (finished, stopped, unfinished and continued files),
and a recording of the old layout (``FORMAT`` 1, JSON states) still reads."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from dbmc import keys
from dbmc_io.layout import META_RECORDING, STATE_DTYPE, STATE_SCHEMA, STATE_SIZE, JsonDecoderFactory
from recorder.feed import Feed, reference_feed
from recorder.ingest import Recorder
from recorder.mcaplog import McapLog
from recorder.stream import LiveView
from recorder.viewer import rerun_cli
from tests.helpers import ENV, feed_scenario, prepared, read_both_ways

RUN = "fmt"


@pytest.fixture(scope="module")
def feed() -> Feed:
    """12 nodes, 200 rounds, a source change at round 100: ~2,400 states, a few chunks."""
    return reference_feed(prepared(feed_scenario(n=12, duration=2.0, change=1.0)), RUN)


def record(
    path: Path,
    feed: Feed,
    writer: str = "foxglove",
    part: int = 0,
    rounds: range | None = None,
    end: bool = True,
) -> Path:
    """``feed``'s rounds (all, or ``rounds``) through the recorder's ingest
    into ``path``, the first truth after round 3's states (so some states
    have no error); finished, or closed as a crash leaves it."""
    log = McapLog(path, RUN, writer, part=part)
    log.message(keys.ctrl(RUN, "config"), 1, feed.describe.to_obj())
    rec = Recorder(RUN, feed.describe, log, LiveView(feed.describe, None, 0.1, 0.3))
    for k in rounds or range(len(feed.x)):
        if k == 4:
            for truth in feed.truths:
                rec.on_sample(keys.truth(RUN), truth.encode(), 1, 0.0)
        burst = [(feed.state_keys[i], pl) for i, pl in feed.payloads(k)]
        rec.on_samples([key for key, _ in burst], [pl for _, pl in burst], 1000 + k, k / 100)
        rec.tick(k / 100)
    if end:
        log.message(rec.rounds_key, 2, rec.per_round.message())
        log.finish(rec.counts("done"))
    else:
        log.close()
    return path


@pytest.mark.parametrize("writer", ["numpy", "foxglove", "mcap"])
def test_every_state_decodes_with_the_official_decoder_as_the_reader_reads_it(
    tmp_path: Path, feed: Feed, writer: str
) -> None:
    path = record(tmp_path / "r.mcap", feed, writer)
    got: list[tuple[int, int, float, float, float]] = []
    with open(path, "rb") as f:
        for schema, channel, _, d in make_reader(
            f, decoder_factories=[Ros2DecoderFactory(), JsonDecoderFactory()]
        ).iter_decoded_messages(log_time_order=False):
            assert schema is not None
            if schema.name == STATE_SCHEMA:
                assert schema.encoding == SchemaEncoding.ROS2
                assert channel.message_encoding == MessageEncoding.CDR
                assert channel.topic == "/" + feed.state_keys[d.index]
                got.append((d.round, d.index, d.x, d.e, d.aux))
    rec = read_both_ways(path)
    decoded = np.array(got).T  # in file order, as the reader's columns
    for row, col in zip(decoded, ("round", "index", "x", "e", "aux"), strict=True):
        np.testing.assert_array_equal(row, getattr(rec, col), err_msg=col)
    x = np.full_like(feed.x, np.nan)
    x[rec.round, rec.index] = rec.x
    np.testing.assert_array_equal(x, feed.x)  # every state, bit for bit
    before = rec.round < 4
    assert np.isnan(rec.e[before]).all() and not np.isnan(rec.e[~before]).any()
    x_star = np.array([feed.truths[1 if k >= feed.truths[1].round else 0].x_star for k in rec.round[~before]])
    rows = np.arange(len(x_star))
    np.testing.assert_array_equal(rec.e[~before], rec.x[~before] - x_star[rows, rec.index[~before]])
    assert (rec.aux == 0).all() and rec.finished
    assert rec.meta["format"] == "2"


def test_a_state_is_a_fixed_size_cdr_record() -> None:
    assert STATE_SIZE == 52 and STATE_DTYPE.itemsize == STATE_SIZE
    # CDR aligns a field to its size from the end of the 4-byte header.
    for name in STATE_DTYPE.names[1:]:
        dt, off = STATE_DTYPE.fields[name][:2]
        assert (off - 4) % dt.itemsize == 0, name


def test_the_bulk_path_reads_what_the_per_message_path_reads(tmp_path: Path, feed: Feed) -> None:
    """A finished file (bulk), one closed without its counts (foxglove-sdk still
    writes a summary: bulk, not finished), one without a summary (the mcap
    writer's crash path: per message), and a continuation set."""
    assert read_both_ways(record(tmp_path / "done.mcap", feed)).bulk
    stopped = read_both_ways(record(tmp_path / "stopped.mcap", feed, end=False))
    assert stopped.bulk and not stopped.finished and "did not finish" in (stopped.problem or "")
    cut = read_both_ways(record(tmp_path / "cut.mcap", feed, "mcap", end=False))
    assert not cut.bulk and not cut.finished and len(cut.round) > 0
    record(tmp_path / "set.mcap", feed, rounds=range(0, 120), end=False)
    record(tmp_path / "set.1.mcap", feed, part=1, rounds=range(120, len(feed.x)))
    both = read_both_ways(tmp_path / "set.mcap")
    assert both.parts and both.finished and len(both.round) == feed.x.size


def test_a_recording_of_the_old_json_layout_reads(tmp_path: Path, feed: Feed) -> None:
    """FORMAT 1: states as JSON objects (schema dbmc.State, jsonschema), written
    here by hand with the mcap library as the recorder of that layout did."""
    path = tmp_path / "old.mcap"
    ids = feed.describe.ids
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="dbmc-recorder/old")
        w.add_metadata(META_RECORDING, {"format": "1", "run": RUN, "part": "0"})
        any_sid = w.register_schema("dbmc.Config", SchemaEncoding.JSONSchema, b"{}")
        truth_sid = w.register_schema("dbmc.Truth", SchemaEncoding.JSONSchema, b"{}")
        state_sid = w.register_schema("dbmc.State", SchemaEncoding.JSONSchema, b'{"type": "object"}')
        cfg = w.register_channel("/" + keys.ctrl(RUN, "config"), MessageEncoding.JSON, any_sid)
        w.add_message(cfg, 1, json.dumps(feed.describe.to_obj()).encode(), 1)
        truth = w.register_channel("/" + keys.truth(RUN), MessageEncoding.JSON, truth_sid)
        w.add_message(truth, 2, json.dumps(feed.truths[0].to_obj()).encode(), 2)
        chans = [
            w.register_channel(f"/dbmc/{RUN}/state/{node}", MessageEncoding.JSON, state_sid) for node in ids
        ]
        for k in range(len(feed.x)):
            for i, x in enumerate(feed.x[k].tolist()):
                e = None if k < 2 else x - feed.truths[0].x_star[i]
                obj = {"node": ids[i], "index": i, "round": k, "t": k * feed.dt, "x": x, "epoch": 0, "e": e}
                w.add_message(chans[i], 1000 + k, json.dumps(obj).encode(), k)
        w.add_metadata("dbmc.counts", {"finished": "true", "states": str(feed.x.size)})
        w.finish()
    rec = read_both_ways(path)
    assert not rec.bulk and rec.finished and rec.meta["format"] == "1" and len(rec.round) == feed.x.size
    x = np.full_like(feed.x, np.nan)
    x[rec.round, rec.index] = rec.x
    np.testing.assert_array_equal(x, feed.x)
    assert np.isnan(rec.e[rec.round < 2]).all() and not np.isnan(rec.e[rec.round >= 2]).any()
    assert (rec.aux == 0).all() and rec.channels["state/*"] == feed.x.size


@pytest.mark.slow
def test_reruns_mcap_loader_decodes_the_states(tmp_path: Path, feed: Feed) -> None:
    """rerun's MCAP loader (``rerun mcap convert``) decodes the states with its
    ROS 2 reflection layer (fields as components; no plot of its own), the
    JSON channels as raw messages."""
    path = record(tmp_path / "r.mcap", feed)
    rrd = tmp_path / "r.rrd"
    rerun = rerun_cli()
    convert = [rerun, "mcap", "convert", str(path), "-o", str(rrd)]
    done = subprocess.run(convert, capture_output=True, text=True, timeout=300, env=ENV)
    assert done.returncode == 0, done.stderr
    stats = subprocess.run(
        [rerun, "rrd", "stats", str(rrd)], capture_output=True, text=True, timeout=300, env=ENV
    )
    assert stats.returncode == 0, stats.stderr
    assert "dbmc.msg.State:message" in stats.stdout
    assert "/" + feed.state_keys[0] in stats.stdout
