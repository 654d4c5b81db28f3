"""The recorder against real Zenoh: an embedded router on a free loopback
port, a publisher that serves a reference-simulator run exactly as a
lockstep swarm publishes it (config and truth queryables, truth, events,
wire-format states, stop), and the recorder as its own process.

Round trip (MCAP read back with the mcap library equals what was
published, errors equal the core's), the .rrd's entities (rerun's CLI),
SIGINT/SIGTERM/SIGKILL, bad input, replay (republished and recorded again:
same info), the web viewer on loopback.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
from mcap.reader import NonSeekingReader, make_reader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import Writer
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

import net
from dbmc import keys, summary
from dbmc.messages import decode_heard
from dbmc.simulate import reference
from dbmc_cli.main import main as cli_main
from dbmc_io import reader
from dbmc_io.layout import STATE_DTYPE, STATE_SCHEMA, JsonDecoderFactory
from recorder.feed import Feed, Publisher, publish_feed, reference_feed
from recorder.viewer import rerun_cli
from tests.helpers import ENV, dbmc, feed_scenario, prepared, read_both_ways, refused, wait_gone

# --- fixtures: router, processes, the reference run --------------------------------------


@pytest.fixture(scope="module")
def router() -> Iterator[tuple[zenoh.Session, str]]:
    session, endpoint = net.open_router()
    try:
        yield session, endpoint
    finally:
        session.close()


class Procs:
    """Processes a test starts, each in its own group, always reaped."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[str]] = []

    def start(self, *args: str) -> subprocess.Popen[str]:
        p = subprocess.Popen(
            [sys.executable, *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=ENV,
            start_new_session=True,
        )
        self.procs.append(p)
        return p

    def reap(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            p.communicate(timeout=30)


@pytest.fixture
def procs() -> Iterator[Procs]:
    ps = Procs()
    try:
        yield ps
    finally:
        ps.reap()


def recorder(procs: Procs, endpoint: str, run: str, out: Path, *extra: str) -> subprocess.Popen[str]:
    return procs.start("-m", "recorder", "--connect", endpoint, "--run", run, "--out", str(out), *extra)


def finish(p: subprocess.Popen[str], timeout: float = 60) -> str:
    _, err = p.communicate(timeout=timeout)
    assert p.returncode == 0, err
    return err


def wait_recorded(session: zenoh.Session, run: str, k: int, rec: subprocess.Popen[str]) -> None:
    """Until the recorder of ``run`` took node 0's state of round ``k``, as it
    answers on ``recorder/heard`` (at most 60 s)."""
    deadline = time.monotonic() + 60
    while True:
        assert rec.poll() is None and time.monotonic() < deadline, f"the recorder never took round {k}"
        replies = [r.ok for r in session.get(keys.heard_selector(run, [0], k), timeout=5.0) if r.ok]
        if replies and decode_heard(replies[0].payload.to_bytes())[0].last >= k:
            return
        time.sleep(0.05)


class Background:
    """``publish_feed`` on a thread, stopped and joined by ``end()``."""

    def __init__(self, pub: Publisher, feed: Feed, round_period: float) -> None:
        self.cancel = threading.Event()
        self.thread = threading.Thread(target=publish_feed, args=(pub, feed, round_period, self.cancel))
        self.thread.start()

    def end(self) -> None:
        self.cancel.set()
        self.thread.join(timeout=30)
        assert not self.thread.is_alive()


def states_by_round(path: Path, n: int, rounds: int) -> tuple[np.ndarray, dict[str, Any]]:
    """x[k, i] from the MCAP via the mcap library's seeking reader, the states
    decoded by the official ROS 2 decoder; NaN where absent."""
    x = np.full((rounds + 1, n), np.nan)
    seen: dict[str, Any] = {"publish_ok": True, "e": [], "encodings": set(), "topics": {}}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[Ros2DecoderFactory(), JsonDecoderFactory()])
        for schema, channel, message, d in reader.iter_decoded_messages():
            assert schema is not None
            seen["encodings"].add((schema.encoding, channel.message_encoding))
            if schema.name == STATE_SCHEMA:
                assert seen["topics"].setdefault(d.index, channel.topic) == channel.topic
                assert np.isnan(x[d.round, d.index]), "duplicate state"
                x[d.round, d.index] = d.x
                # The default (numpy) writer's publish time is the sender's sim time.
                seen["publish_ok"] &= message.publish_time == round(d.t * 1e9)
                seen["e"].append((d.round, d.index, d.x, d.e))
    return x, seen


# --- a recorded run shared by several tests -------------------------------------------------


@pytest.fixture(scope="module")
def recorded(router: tuple[zenoh.Session, str], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    session, endpoint = router
    tmp = tmp_path_factory.mktemp("rec")
    p = prepared(feed_scenario())
    feed = reference_feed(p, "rt")
    out, rrd = tmp / "rt.mcap", tmp / "rt.rrd"
    procs = Procs()
    pub = Publisher(session, "rt", feed.describe, feed.truths)
    try:
        rec = recorder(procs, endpoint, "rt", out, "--rrd", str(rrd))
        pub.wait_recorder(30)
        publish_feed(pub, feed)
        err = finish(rec)
    finally:
        pub.close()
        procs.reap()
    return {"p": p, "feed": feed, "out": out, "rrd": rrd, "stderr": err, "published": pub.published}


@pytest.mark.swarm
def test_round_trip_reproduces_the_published_trajectory(recorded: dict[str, Any]) -> None:
    p, feed = recorded["p"], recorded["feed"]
    x, seen = states_by_round(recorded["out"], p.topo.n, p.rounds)
    np.testing.assert_array_equal(x, feed.x)  # every state, bit for bit
    assert seen["publish_ok"], "publish time is the state's sim time (the numpy writer)"
    assert seen["encodings"] == {
        (SchemaEncoding.ROS2, MessageEncoding.CDR),
        (SchemaEncoding.JSONSchema, MessageEncoding.JSON),
    }
    assert seen["topics"] == {i: "/" + key for i, key in enumerate(feed.state_keys)}
    # e = x − x* of the source set in force at that round (re-based at the change).
    change = feed.truths[1].round
    for k, i, xv, e in seen["e"]:
        truth = feed.truths[1] if k >= change else feed.truths[0]
        assert e == xv - truth.x_star[i]
    assert f"published {recorded['published']}, lost 0" in recorded["stderr"]
    counts = reader.read(recorded["out"]).counts
    assert counts is not None and counts["cpu_s"] > 0  # the recorder's cost, for the bench


@pytest.mark.swarm
def test_info_matches_the_core_checks(recorded: dict[str, Any]) -> None:
    r = dbmc("info", str(recorded["out"]), "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    core = summary.summary(recorded["p"], reference(recorded["p"]))
    for key in ("checks", "settle_time", "final_max_abs_error", "segments", "diameter", "e_max0"):
        assert s[key] == core[key], key
    assert s["checks_failed"] == 0 and s["checks_passed"] >= 5
    n, rounds = recorded["p"].topo.n, recorded["p"].rounds
    assert s["states"] == {
        "published": n * (rounds + 1),
        "recorded": n * (rounds + 1),
        "malformed": 0,
        "rejected": {},
        "lost": 0,
        "rounds_recorded": rounds + 1,
        "missing": 0,
        "duplicates": 0,
    }
    assert s["channels"]["state/*"] == n * (rounds + 1) and s["state_channels"] == n
    assert s["channels"]["truth"] == 2 and s["channels"]["event/sources"] == 1
    assert s["channels"]["recorder/errors"] == rounds + 1
    assert s["recording"]["finished"] and s["recording"]["reason"] == "done"
    text = dbmc("info", str(recorded["out"]))
    assert text.returncode == 0 and "finished" in text.stdout and "theorem checks" in text.stdout
    assert "decoding every state" not in text.stderr  # the fast path: summary and recorder/rounds


@pytest.mark.swarm
def test_info_from_the_summary_equals_info_from_every_state(recorded: dict[str, Any]) -> None:
    """The fast path (summary section, metadata, recorder/rounds) gives what
    decoding every state gives, to the bit; per-round figures that cannot
    stand in for the states (here: a round short of one state) are refused."""
    from dbmc_io import rebuild
    from recorder import info

    path = recorded["out"]
    fast, full = info.load(path), info.load(path, verify=True)
    assert reader.read_summary(path) is not None
    assert fast == full
    rec = reader.read_summary(path)
    n, rounds = recorded["p"].topo.n, recorded["p"].rounds
    assert rec is not None and not rec.decoded and rec.rounds is not None
    assert rec.rounds["count"] == [n] * (rounds + 1)
    rec.rounds["count"][7] -= 1
    assert rebuild.from_rounds(rec, rebuild.prepared(rec)) == "some rounds lack states or have duplicates"
    r = dbmc("info", str(path), "--verify", "--json")
    assert r.returncode == 0 and json.loads(r.stdout) == json.loads(dbmc("info", str(path), "--json").stdout)


def test_blueprint_has_no_node_legend_and_a_lag_panel_only_live() -> None:
    from recorder.stream import blueprint

    def views(live: bool) -> list[Any]:
        root = blueprint(True, "km", live).root_container
        return [v for column in root.contents for v in column.contents]

    live, replay = views(True), views(False)
    assert "/recorder" in [v.origin for v in live]
    assert "/recorder" not in [v.origin for v in replay]
    e_view = next(v for v in replay if v.origin == "/errors/e")
    assert e_view.properties["PlotLegend"].visible.as_arrow_array().to_pylist() == [False]
    assert all("[km]" in v.name for v in replay if v.origin != "/events")


@pytest.mark.swarm
def test_info_exits_1_when_a_theorem_check_failed(router: tuple[zenoh.Session, str], tmp_path: Path) -> None:
    # PT with h = 2 and a coarse Δ = 0.05 is not exact at T̄: its one check fails.
    session, endpoint = router
    data: dict[str, Any] = {
        "name": "pt-coarse",
        "graph": {"kind": "rgg", "n": 40, "seed": 3, "width": 1.0, "height": 1.0, "radius": 0.3},
        "protocol": {"kind": "pt", "Tbar": 1.0, "h": 2, "gamma": 1.0},
        "run": {"duration": 1.5, "dt": 0.05},
    }
    feed = reference_feed(prepared(data), "ptc")
    out = tmp_path / "ptc.mcap"
    procs = Procs()
    pub = Publisher(session, "ptc", feed.describe, feed.truths)
    try:
        rec = recorder(procs, endpoint, "ptc", out)
        pub.wait_recorder(30)
        publish_feed(pub, feed)
        finish(rec)
    finally:
        pub.close()
        procs.reap()
    r = dbmc("info", str(out))
    assert r.returncode == 1, r.stdout + r.stderr
    assert "1 failed" in r.stdout and "PT exact at Tbar" in r.stdout
    assert dbmc("info", str(out), "--json").returncode == 1


@pytest.mark.swarm
def test_rrd_holds_the_expected_entities(recorded: dict[str, Any]) -> None:
    rrd = recorded["rrd"]
    assert not rrd.with_name(rrd.name + ".part").exists()
    verify = subprocess.run(
        [rerun_cli(), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120, env=ENV
    )
    assert verify.returncode == 0, verify.stderr
    stats = subprocess.run(
        [rerun_cli(), "rrd", "stats", str(rrd)], capture_output=True, text=True, timeout=120, env=ENV
    )
    assert stats.returncode == 0, stats.stderr
    for entity in (
        "/errors/e",
        "/errors/v_plus",
        "/errors/v_minus",
        "/errors/max_abs",
        "/errors/bound",
        "/errors/log10/max_abs",
        "/errors/log10/settle",
        "/graph/nodes",
        "/graph/edges",
        "/graph/sources",
        "/events",
        "/recorder/lag",
        "/viewport",
    ):
        assert f"{entity}:" in stats.stdout, entity


@pytest.mark.swarm
def test_replay_republished_and_recorded_again_gives_the_same_info(
    recorded: dict[str, Any], router: tuple[zenoh.Session, str], procs: Procs, tmp_path: Path
) -> None:
    _, endpoint = router
    again, rrd = tmp_path / "again.mcap", tmp_path / "replay.rrd"
    rec = recorder(procs, endpoint, "again", again, "--no-rerun")
    rp = procs.start(
        "-m",
        "dbmc_cli",
        "replay",
        str(recorded["out"]),
        "--fast",
        "--republish",
        "again",
        "--connect",
        endpoint,
        "--wait-recorder",
        "30",
        "--rrd",
        str(rrd),
    )
    finish(rp)
    finish(rec)
    a = json.loads(dbmc("info", str(recorded["out"]), "--json").stdout)
    b = json.loads(dbmc("info", str(again), "--json").stdout)
    assert b["recording"]["run"] == "again" and b["recording"]["finished"]
    a.pop("recording"), b.pop("recording")
    assert a == b
    x, _ = states_by_round(again, recorded["p"].topo.n, recorded["p"].rounds)
    np.testing.assert_array_equal(x, recorded["feed"].x)
    stats = subprocess.run(
        [rerun_cli(), "rrd", "stats", str(rrd)], capture_output=True, text=True, timeout=120, env=ENV
    )
    assert stats.returncode == 0 and "/errors/e:" in stats.stdout


@pytest.mark.swarm
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_finishes_the_file(
    sig: signal.Signals, router: tuple[zenoh.Session, str], procs: Procs, tmp_path: Path
) -> None:
    session, endpoint = router
    run = f"sig{int(sig)}"
    p = prepared(feed_scenario(n=20, duration=20.0, change=None))
    feed = reference_feed(p, run)
    out = tmp_path / "s.mcap"
    pub = Publisher(session, run, feed.describe, feed.truths)
    bg = None
    try:
        rec = recorder(procs, endpoint, run, out, "--rrd", str(tmp_path / "s.rrd"))
        pub.wait_recorder(30)
        bg = Background(pub, feed, round_period=0.002)
        wait_recorded(session, run, 100, rec)  # well into the run
        os.killpg(rec.pid, sig)
        err = finish(rec)
    finally:
        if bg is not None:
            bg.end()
        pub.close()
    assert sig.name in err
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()  # the seeking reader needs a finished file
    assert summary is not None and summary.statistics is not None
    s = json.loads(dbmc("info", str(out), "--json").stdout)
    assert s["recording"]["finished"] and s["recording"]["reason"] == sig.name
    got = s["states"]["recorded"]
    assert 0 < got < feed.x.size and s["states"]["duplicates"] == 0
    x, _ = states_by_round(out, p.topo.n, p.rounds)
    have = ~np.isnan(x)
    np.testing.assert_array_equal(x[have], feed.x[have])
    assert (tmp_path / "s.rrd").exists()


@pytest.mark.swarm
def test_sigkill_leaves_a_file_readable_to_its_last_chunk(
    router: tuple[zenoh.Session, str], procs: Procs, tmp_path: Path
) -> None:
    session, endpoint = router
    p = prepared(feed_scenario(n=30, duration=30.0, change=None))
    feed = reference_feed(p, "kill")
    out = tmp_path / "k.mcap"
    pub = Publisher(session, "kill", feed.describe, feed.truths)
    bg = None
    try:
        rec = recorder(procs, endpoint, "kill", out, "--no-rerun")
        pub.wait_recorder(30)
        bg = Background(pub, feed, round_period=0.001)
        deadline = time.monotonic() + 60
        while out.stat().st_size < 150_000:  # several chunks on the disk
            assert time.monotonic() < deadline and rec.poll() is None
            time.sleep(0.05)
        os.killpg(rec.pid, signal.SIGKILL)
        rec.communicate(timeout=30)
    finally:
        if bg is not None:
            bg.end()
        pub.close()
    read = 0
    # The mcap writer's file ends mid-record; foxglove-sdk's in a chunk it had
    # begun on the disk with a placeholder length (filled in when the chunk closes).
    with open(out, "rb") as f, pytest.raises((EndOfFile, RecordLengthLimitExceeded)):
        reader = NonSeekingReader(f, decoder_factories=[Ros2DecoderFactory(), JsonDecoderFactory()])
        for schema, _, _, d in reader.iter_decoded_messages(log_time_order=False):
            if schema is not None and schema.name == STATE_SCHEMA:
                assert d.x == feed.x[d.round, d.index]
                read += 1
    assert read > 1000
    r = dbmc("info", str(out))  # not finished: its end is missing, so exit 1, with what it holds
    assert r.returncode == 1, r.stderr
    assert "NOT FINISHED" in r.stdout and "DAMAGED" in r.stdout and "Traceback" not in r.stderr
    s = json.loads(dbmc("info", str(out), "--json").stdout)
    assert not s["recording"]["finished"] and s["states"]["recorded"] == read
    assert len(read_both_ways(out).round) == read


@pytest.mark.swarm
def test_bad_files_get_a_clear_error(
    recorded: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    whole = recorded["out"].read_bytes()
    (tmp_path / "text.mcap").write_text("hello, not a recording\n")
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "stub.mcap").write_bytes(whole[:20])
    with open(tmp_path / "foreign.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", SchemaEncoding.JSONSchema, b'{"type":"object"}')
        cid = w.register_channel("/imu", MessageEncoding.JSON, sid)
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
    cases = {
        "missing.mcap": "no such file",
        "text.mcap": "not an MCAP file",
        "empty.mcap": "empty",
        "stub.mcap": "before anything of a recording could be read",
        "foreign.mcap": "not a DBMC recording",
    }
    for name, words in cases.items():
        for cmd in ("info", "replay", "view"):
            extra = ["--serve-web"] if cmd == "view" else ["--no-rerun"] if cmd == "replay" else []
            # In process: an uncaught exception (a traceback) would fail the test right here.
            assert cli_main([cmd, str(tmp_path / name), *extra]) == 2, (cmd, name)
            err = capsys.readouterr().err
            assert f"dbmc {cmd}: error:" in err and words in err, (cmd, name, err)
    # Truncated in the middle: read up to the damage, reported as not finished.
    (tmp_path / "half.mcap").write_bytes(whole[: len(whole) // 2])
    r = dbmc("info", str(tmp_path / "half.mcap"), "--json")
    assert r.returncode == 1, r.stderr
    s = json.loads(r.stdout)
    assert not s["recording"]["finished"] and "ends early" in s["recording"]["problem"]
    assert 0 < s["states"]["recorded"] < recorded["feed"].x.size


@pytest.mark.swarm
def test_malformed_messages_are_kept_and_counted(
    router: tuple[zenoh.Session, str], procs: Procs, tmp_path: Path
) -> None:
    session, endpoint = router
    p = prepared(feed_scenario(n=10, duration=0.5, change=None))
    feed = reference_feed(p, "bad")
    out = tmp_path / "b.mcap"
    pub = Publisher(session, "bad", feed.describe, feed.truths)
    try:
        rec = recorder(procs, endpoint, "bad", out, "--no-rerun")
        pub.wait_recorder(30)
        session.put("dbmc/bad/state/3", b"garbage")
        session.put("dbmc/bad/event/sources", b"{not json")
        publish_feed(pub, feed)
        finish(rec)
    finally:
        pub.close()
    s = json.loads(dbmc("info", str(out), "--json").stdout)
    assert s["channels"]["recorder/rejected"] == 2
    assert s["states"]["recorded"] == feed.x.size and s["states"]["lost"] == 0


@pytest.mark.swarm
def test_serve_web_on_loopback(recorded: dict[str, Any], procs: Procs) -> None:
    web, grpc = net.free_port(), net.free_port()
    rp = procs.start(
        "-m",
        "dbmc_cli",
        "replay",
        str(recorded["out"]),
        "--fast",
        "--serve-web",
        "--web-port",
        str(web),
        "--grpc-port",
        str(grpc),
        "--keep-serving",
    )
    assert rp.stderr is not None
    deadline = time.monotonic() + 60
    lines = []
    while not any("serving until Ctrl-C" in line for line in lines):
        assert time.monotonic() < deadline and rp.poll() is None, lines
        lines.append(rp.stderr.readline())
    assert any(f"http://127.0.0.1:{web}/" in line for line in lines)
    with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as resp:
        assert resp.status == 200
    os.killpg(rp.pid, signal.SIGINT)
    rp.communicate(timeout=30)


@pytest.mark.swarm
def test_user_mistakes_get_clear_errors(
    router: tuple[zenoh.Session, str], in_tmp: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """In this process (``refused``: exit 2, one error line), without a display."""
    _, endpoint = router
    tmp_path = in_tmp
    x = str(tmp_path / "x.mcap")
    line = refused(capsys, "record", "--spawn", "--connect", endpoint, "--run", "x", "--out", x)
    assert "needs a display" in line
    line = refused(
        capsys,
        "record",
        "--connect",
        endpoint,
        "--run",
        "nobody",
        "--out",
        str(tmp_path / "n.mcap"),
        "--config-timeout",
        "1",
    )
    assert "no config for run 'nobody'" in line
    assert not (tmp_path / "n.mcap").exists()
    assert "no such file" in refused(capsys, "view", str(tmp_path / "x.rrd"))
    out = str(tmp_path / "w.mcap")
    for bad, why in (
        (("--foxglove", "nowhere"), "give HOST:PORT"),
        (("--foxglove", "--writer", "mcap"), "drop --writer mcap"),
    ):
        line = refused(
            capsys, "record", "--connect", endpoint, "--run", "w", "--out", out, "--no-rerun", *bad
        )
        assert why in line, line


@pytest.mark.parametrize("writer", ["numpy", "foxglove", "mcap"])
def test_batched_handling_writes_what_one_by_one_handling_writes(tmp_path: Path, writer: str) -> None:
    """``Recorder.on_samples`` (the recorder's loop) and ``on_sample`` per message give
    the same MCAP messages, counts and live rounds, across a truth change, states
    before any truth, rounds out of order, a malformed and a foreign message; with
    either writer, each writing the publish time it documents."""
    from recorder.ingest import Recorder
    from recorder.mcaplog import McapLog
    from recorder.stream import LiveView

    p = prepared(feed_scenario(n=30, duration=1.0, change=0.5))
    feed = reference_feed(p, "eq")
    first, second = feed.truths
    rng = np.random.default_rng(7)
    msgs: list[tuple[str, bytes]] = []
    for k in range(len(feed.x)):
        batch = [(feed.state_keys[i], pl) for i, pl in feed.payloads(k)]
        batch = [batch[j] for j in rng.permutation(len(batch))]
        # Each truth arrives amid the states of the round it applies from.
        for truth, at in ((first, 10), (second, 15)):
            if k == truth.round:
                batch.insert(at, (keys.truth("eq"), truth.encode()))
        msgs.extend(batch)
        if k == 10:
            msgs.append((feed.state_keys[4], b"garbage"))
            msgs.append((keys.state("eq", "h0", "not-a-node"), batch[0][1]))
    # Swap neighbouring rounds' states, as two hosts' interleaving would.
    msgs[200], msgs[260] = msgs[260], msgs[200]

    def run(path: Path, batched: bool) -> tuple[list[tuple[str, bytes, int]], dict[str, Any], Any]:
        log = McapLog(path, "eq", writer)
        rec = Recorder("eq", feed.describe, log, LiveView(feed.describe, None, 0.1, 0.3))
        for j in range(0, len(msgs), 37):
            burst = msgs[j : j + 37]
            recv_ns, now = 1_000_000 + j, float(j)
            if batched:
                rec.on_samples([k for k, _ in burst], [d for _, d in burst], recv_ns, now)
            else:
                for key, data in burst:
                    rec.on_sample(key, data, recv_ns, now)
        rows = rec.rounds.pop(1e9, everything=True)
        log.finish(rec.counts("done"))
        with open(path, "rb") as f:
            out = [
                (c.topic, m.data, m.publish_time, m.log_time)
                for _, c, m in make_reader(f).iter_messages(log_time_order=False)
            ]
        counts = {k: v for k, v in rec.counts("done").items() if k != "cpu_s"}  # a timing
        return out, counts, [(r.round, r.nodes, r.x.tolist()) for r in rows]

    one, counts_one, rows_one = run(tmp_path / "one.mcap", batched=False)
    many, counts_many, rows_many = run(tmp_path / "many.mcap", batched=True)
    assert len(one) > feed.x.size
    assert many == one
    # The swap puts two nodes' rounds out of their own order: the late one of each is refused.
    assert counts_many == counts_one and counts_one["malformed"] == 4
    assert counts_one["rejected"] == {"duplicate": 2, "index_mismatch": 1, "malformed": 1}
    assert rows_many == rows_one
    decoded = np.frombuffer(b"".join(d for t, d, *_ in one if "/state/" in t), STATE_DTYPE)
    assert np.isnan(decoded["e"]).any() and not np.isnan(decoded["e"]).all()  # before and after a truth
    pub = [
        (pt, lt, float(s))
        for (t, _, pt, lt), s in zip((m for m in one if "/state/" in m[0]), decoded["t"], strict=True)
    ]
    if writer != "foxglove":
        assert all(pt == round(st * 1e9) for pt, _, st in pub)  # the sender's sim time
    else:
        assert all(pt == lt for pt, lt, _ in pub)  # foxglove-sdk: publish time = log time


def test_arrival_is_when_the_router_stamped_the_sample(router: tuple[zenoh.Session, str]) -> None:
    """The rerun lag counts from the router's stamp: a sample left in the
    queue for a while arrived that long ago."""
    from recorder.record import arrival

    _, endpoint = router
    with net.open_client(endpoint, 10) as pub_s, net.open_client(endpoint, 10) as sub_s:
        sub = sub_s.declare_subscriber("lagtest/x", zenoh.handlers.FifoChannel(16))
        pub = pub_s.declare_publisher("lagtest/x")
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching:  # the subscription reaches the router
            assert time.monotonic() < deadline, "the subscription never reached the router"
            time.sleep(0.01)
        pub.put(b"1")
        sample = sub.try_recv()
        while sample is None and time.monotonic() < deadline:
            time.sleep(0.01)
            sample = sub.try_recv()
        assert sample is not None and sample.timestamp is not None
        time.sleep(0.4)  # left in the queue
        waited = time.monotonic() - arrival(sample)
        assert 0.35 <= waited < 5.0


@pytest.mark.swarm
def test_view_stopped_by_sigterm_takes_its_viewer_along(recorded: dict[str, Any], procs: Procs) -> None:
    import psutil

    web, grpc = net.free_port(), net.free_port()
    vp = procs.start(
        "-m", "dbmc_cli", "view", str(recorded["rrd"]), "--serve-web", "--web-port", str(web),
        "--grpc-port", str(grpc),
    )  # fmt: skip
    assert vp.stderr is not None
    deadline = time.monotonic() + 60
    line = ""
    while "web viewer at" not in line:
        assert time.monotonic() < deadline and vp.poll() is None, line
        line = vp.stderr.readline()
    viewers = [c.pid for c in psutil.Process(vp.pid).children(recursive=True)]
    assert viewers, "the rerun viewer runs as a child of dbmc view"
    vp.send_signal(signal.SIGTERM)
    vp.communicate(timeout=30)
    assert wait_gone(viewers) == []


def port_open(port: int) -> bool:
    import socket

    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


@pytest.mark.swarm
def test_view_killed_by_sigkill_leaves_no_viewer_listening(tmp_path: Path, procs: Procs) -> None:
    """SIGKILL runs no handler: the kernel kills the rerun server with its
    parent (``recorder.viewer.start``), and its ports close."""
    import psutil
    import rerun as rr

    rrd = tmp_path / "tiny.rrd"
    rec = rr.RecordingStream("tiny")
    rec.save(str(rrd))
    rec.log("x", rr.Scalars(1.0))
    rec.flush()
    rec.disconnect()
    web, grpc = net.free_port(), net.free_port()
    vp = procs.start(
        "-m", "dbmc_cli", "view", str(rrd), "--serve-web", "--web-port", str(web), "--grpc-port", str(grpc)
    )
    assert vp.stderr is not None
    deadline = time.monotonic() + 60
    line = ""
    while "web viewer at" not in line:
        assert time.monotonic() < deadline and vp.poll() is None, line
        line = vp.stderr.readline()
    viewers = [c.pid for c in psutil.Process(vp.pid).children(recursive=True)]
    assert viewers and port_open(web) and port_open(grpc)
    vp.kill()
    vp.wait(timeout=30)
    try:
        gone = time.monotonic() + 15
        while port_open(web) or port_open(grpc):
            assert time.monotonic() < gone, "the rerun server still listens after dbmc view was killed"
            time.sleep(0.05)
        assert wait_gone(viewers) == []
    finally:
        for pid in viewers:
            with contextlib.suppress(psutil.NoSuchProcess):
                psutil.Process(pid).kill()


# The series colours of recorder.stream's blueprint: V+ red, the bound orange.
V_PLUS, BOUND = (220, 60, 60), (240, 160, 0)


@pytest.mark.swarm
def test_view_serve_web_prints_the_url_that_loads_the_recording(
    recorded: dict[str, Any], procs: Procs
) -> None:
    from tests import browser

    exe = browser.find()
    if exe is None:
        pytest.skip("no chromium on PATH (`make browser` installs it with apt-get when run as root)")
    web, grpc = net.free_port(), net.free_port()
    vp = procs.start(
        "-m", "dbmc_cli", "view", str(recorded["rrd"]), "--serve-web", "--web-port", str(web),
        "--grpc-port", str(grpc),
    )  # fmt: skip
    assert vp.stderr is not None
    deadline = time.monotonic() + 60
    lines = [""]
    while "from another machine" not in lines[-1]:
        assert time.monotonic() < deadline and vp.poll() is None, lines
        lines.append(vp.stderr.readline())
    url = lines[-2].split("web viewer at ", 1)[1].split()[0]
    assert url == f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
    assert f"ssh -L {web}:127.0.0.1:{web} -L {grpc}:127.0.0.1:{grpc}" in lines[-1]
    assert not any("INFO" in line for line in lines), "rerun's own log lines stay out of dbmc's output"

    def plotted(img: np.ndarray) -> bool:
        return browser.pixels_near(img, V_PLUS) > 100 and browser.pixels_near(img, BOUND) > 50

    def shown(page: str, until_plotted: bool) -> np.ndarray:
        """The page's pixels below the top bar, once both curves are drawn (the
        viewer streams the recording in, so one can show before the other), or
        after 90 s; the welcome screen after 15 s."""
        end = time.monotonic() + (90 if until_plotted else 15)
        while True:
            time.sleep(2)
            img = chrome.screenshot(page)[40:]
            if time.monotonic() > end or (until_plotted and plotted(img)):
                return img

    chrome = browser.Chromium(exe)
    try:
        loaded = shown(chrome.open(url), until_plotted=True)
        welcome = shown(chrome.open(f"http://127.0.0.1:{web}/"), until_plotted=False)
    finally:
        chrome.close()
        os.killpg(vp.pid, signal.SIGINT)
        vp.communicate(timeout=30)
    # The printed URL shows the recording's curves; the bare address, rerun's
    # welcome screen (rendered: many colours, none of the curves').
    assert plotted(loaded), (browser.pixels_near(loaded, V_PLUS), browser.pixels_near(loaded, BOUND))
    assert len(np.unique(welcome.reshape(-1, 3), axis=0)) > 100, "the welcome screen rendered"
    assert browser.pixels_near(welcome, V_PLUS) == 0 and browser.pixels_near(welcome, BOUND) == 0


@pytest.mark.swarm
def test_foxglove_client_receives_live_states(
    router: tuple[zenoh.Session, str], procs: Procs, tmp_path: Path
) -> None:
    """``--foxglove`` serves foxglove-sdk's WebSocket server on loopback: a
    client of its protocol (subprotocol ``foxglove.sdk.v1``, the message
    layout of ``foxglove.websocket.v1``) sees the run's channels
    advertised, subscribes to a state channel and to ``recorder/errors``,
    and receives live messages whose states (CDR records, as in the file)
    are the published ones."""
    from websockets.sync.client import connect
    from websockets.typing import Subprotocol

    SDK_WS = Subprotocol("foxglove.sdk.v1")
    session, endpoint = router
    run = "fox"
    p = prepared(feed_scenario(n=20, duration=30.0, change=None))
    feed = reference_feed(p, run)
    port = net.free_port()
    pub = Publisher(session, run, feed.describe, feed.truths)
    bg = None
    try:
        fox = ("--foxglove", f"127.0.0.1:{port}")
        rec = recorder(procs, endpoint, run, tmp_path / "f.mcap", "--no-rerun", *fox)
        pub.wait_recorder(30)
        bg = Background(pub, feed, round_period=0.01)
        with connect(f"ws://127.0.0.1:{port}", subprotocols=[SDK_WS], open_timeout=10) as ws:
            want = ("/" + feed.state_keys[3], f"/dbmc/{run}/recorder/errors")
            got: dict[int, list[dict[str, Any]]] = {0: [], 1: []}
            subscribed: set[str] = set()
            notes: list[str] = []  # the server's status messages, for a failure's message
            deadline = time.monotonic() + 60
            while len(got[0]) < 20 or len(got[1]) < 3:
                assert time.monotonic() < deadline, (
                    f"received {len(got[0])} states, {len(got[1])} errors; subscribed {subscribed}; {notes}"
                )
                msg = ws.recv(timeout=10)
                if isinstance(msg, bytes):
                    if msg[0] == 1:  # opcode 1: message data (subscription id, log time, payload)
                        sub_id = int.from_bytes(msg[1:5], "little")
                        if sub_id == 0:  # a state: its CDR record, as in the MCAP file
                            (r,) = np.frombuffer(msg[13:], STATE_DTYPE)
                            state = {name: r[name].item() for name in ("index", "round", "x")}
                            got[0].append(state)
                        else:
                            got[1].append(json.loads(msg[13:]))
                    continue
                d = json.loads(msg)
                if d["op"] == "status":
                    notes.append(str(d.get("message")))
                if d["op"] != "advertise":
                    continue
                for c in d["channels"]:  # subscribe to each wanted channel once it is advertised
                    if c["topic"] in want and c["topic"] not in subscribed:
                        sub = {"id": want.index(c["topic"]), "channelId": c["id"]}
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))
                        subscribed.add(c["topic"])
        for s in got[0]:
            assert s["index"] == 3 and s["x"] == feed.x[s["round"], 3]
        assert [s["round"] for s in got[0]] == sorted(s["round"] for s in got[0])
        assert all(e["nodes"] == p.topo.n for e in got[1])
        bg.end()
        bg = None
        os.killpg(rec.pid, signal.SIGINT)
        finish(rec)
    finally:
        if bg is not None:
            bg.end()
        pub.close()


def test_far_ahead_states_are_taken_only_just_after_the_link_came_back(tmp_path: Path) -> None:
    """A gap of more than AHEAD rounds (the router cut the recorder off) is
    bridged only within RESYNC_S of the link's return (``relinked_at``, set
    by the orchestrator watch), by the first state after it; a state far
    ahead at any other time is refused."""
    from dbmc import wire
    from recorder.ingest import AHEAD, RESYNC_S, Recorder
    from recorder.mcaplog import McapLog
    from recorder.stream import LiveView

    p = prepared(feed_scenario(n=3, duration=30.0, change=None))
    feed = reference_feed(p, "gap")

    def recorder_(name: str) -> Recorder:
        log = McapLog(tmp_path / f"{name}.mcap", "gap", "mcap")
        return Recorder("gap", feed.describe, log, LiveView(feed.describe, None, 0.1, 0.3))

    def put(rec: Recorder, rounds: range, now: float) -> None:
        for k in rounds:
            for i, payload in feed.payloads(k):
                rec.on_sample(feed.state_keys[i], payload, 1_000_000 + k, now)

    before, after = range(51), range(50 + AHEAD + 100, 50 + AHEAD + 200)
    for relinked, now in ((None, 10.0), (10.0, 10.0 + RESYNC_S / 2), (10.0, 10.0 + 2 * RESYNC_S)):
        rec = recorder_(f"gap{relinked}-{now}")
        put(rec, before, 0.0)
        rec.relinked_at = relinked
        put(rec, after, now)
        bridged = relinked is not None and now - relinked < RESYNC_S
        assert rec.states == 3 * (len(before) + (len(after) if bridged else 0))
        assert rec.rejected == ({} if bridged else {"far_ahead": 3 * len(after)})
        if bridged:  # the newest round is known again: a forgery far ahead of it is refused
            k = after[-1] + AHEAD + 1
            rec.on_sample(feed.state_keys[0], wire.encode(wire.State(0, k, k * 0.01, 0.0)), 0, now)
            assert rec.rejected == {"far_ahead": 1}
        rec.log.close()


@pytest.mark.parametrize("batched", [False, True])
def test_a_flood_ahead_cannot_walk_a_window_anchored_to_the_orchestrators_round(
    tmp_path: Path, batched: bool
) -> None:
    """Forged states for every node 50 rounds ahead, then steps of 1,000:
    each within 1,024 rounds of the one before. Once the orchestrator said
    the run's round (``ctrl/round``), the window is anchored there: the far
    steps are refused, and the real states the near one shadowed are
    counted as duplicates at their rounds."""
    import json as json_

    from dbmc import wire
    from recorder.ingest import AHEAD, Recorder
    from recorder.mcaplog import McapLog
    from recorder.stream import LiveView

    p = prepared(feed_scenario(n=3, duration=40.0, change=None))
    feed = reference_feed(p, "fa")
    rec = Recorder(
        "fa",
        feed.describe,
        McapLog(tmp_path / "fa.mcap", "fa", "mcap"),
        LiveView(feed.describe, None, 0.1, 0.3),
        orchestrator="orch",
    )

    def put(states: list[tuple[int, bytes]]) -> None:
        keys_ = [feed.state_keys[i] for i, _ in states]
        payloads = [d for _, d in states]
        if batched:
            rec.on_samples(keys_, payloads, 1, 0.0)
        else:
            for k_, d in zip(keys_, payloads, strict=True):
                rec.on_sample(k_, d, 1, 0.0)

    for k in range(11):
        put(list(feed.payloads(k)))
    rec.on_sample(keys.ctrl("fa", "round"), json_.dumps({"round": 11}).encode(), 1, 0.0)
    assert rec.horizon() == 10 + AHEAD
    for k in (60, 1060, 2060, 3060):  # a value no genuine state has (a source's 0 would be its own copy)
        put([(i, wire.encode(wire.State(i, k, k * 0.01, -1.0))) for i in range(3)])
    for k in range(11, 70):
        put(list(feed.payloads(k)))
    assert rec.rejected == {"duplicate": 3 * 50, "far_ahead": 3 * 3}
    assert rec.counts("done")["rejected_rounds"] == {"duplicate": [11, 60], "far_ahead": [1060, 3060]}
    assert rec.states == 3 * 11 + 3 + 3 * 9  # the near forgeries are in; the far ones are not
    rec.log.close()


@pytest.mark.parametrize("batched", [False, True])
def test_recorder_heard_gives_each_agents_last_round_count_and_recent_states(
    tmp_path: Path, batched: bool
) -> None:
    """``recorder/heard`` (what the orchestrator asks when a host dies on the
    digest path): per agent asked, its last round, the states taken, and its
    states from the round asked among the last ``HEARD`` rounds, in order."""
    from recorder.ingest import Recorder
    from recorder.mcaplog import McapLog
    from recorder.stream import LiveView
    from recorder.summaries import HEARD

    p = prepared(feed_scenario(n=12, duration=2.0, change=None))
    feed = reference_feed(p, "hr")
    live = LiveView(feed.describe, None, 0.1, 0.3)
    rec = Recorder("hr", feed.describe, McapLog(tmp_path / "h.mcap", "hr"), live)
    last = len(feed.x) - 1
    assert last > HEARD
    for k in range(len(feed.x)):
        msgs = [(feed.state_keys[i], pl) for i, pl in feed.payloads(k) if k <= 150 or i != 3]  # 3 stops
        if batched:
            rec.on_samples([m for m, _ in msgs], [d for _, d in msgs], k, float(k))
        else:
            for key, data in msgs:
                rec.on_sample(key, data, k, float(k))
    heard = {h.index: h for h in decode_heard(rec.heard([3, 7], 0))}
    assert heard[3].last == 150 and heard[3].count == 151
    assert heard[7].last == last and heard[7].count == last + 1
    assert heard[7].rounds == tuple(range(last - HEARD + 1, last + 1))  # the ring: the last HEARD rounds
    assert heard[7].x == tuple(feed.x[last - HEARD + 1 :, 7].tolist())
    assert heard[3].rounds == tuple(range(150 - HEARD + 1, 151))
    some = decode_heard(rec.heard([7], last - 5))[0]
    assert some.rounds == tuple(range(last - 5, last + 1)) and some.x == tuple(feed.x[last - 5 :, 7].tolist())
    rec.log.finish(rec.counts("done"))


def test_the_window_moves_on_at_the_runs_pace_while_the_orchestrator_is_silent(tmp_path: Path) -> None:
    """The orchestrator starved of CPU for a second while a small lockstep
    run does thousands of rounds: the window goes on from its last word at
    twice the pace its rounds went, its word taken as LAG_S old (genuine
    states 2,500 rounds on are taken), and no faster (a state 10,000 rounds
    on is refused)."""
    import json as json_

    from dbmc import wire
    from recorder.ingest import AHEAD, LAG_MAX, LAG_S, Recorder
    from recorder.mcaplog import McapLog
    from recorder.stream import LiveView

    p = prepared(feed_scenario(n=3, duration=200.0, change=None))
    feed = reference_feed(p, "pace")
    rec = Recorder(
        "pace",
        feed.describe,
        McapLog(tmp_path / "pace.mcap", "pace", "mcap"),
        LiveView(feed.describe, None, 0.1, 0.3),
        orchestrator="orch",
    )

    def said(k: int, now: float) -> None:
        rec.on_sample(keys.ctrl("pace", "round"), json_.dumps({"round": k}).encode(), 1, now)

    def state(i: int, k: int, now: float) -> None:
        rec.on_sample(feed.state_keys[i], wire.encode(wire.State(i, k, k * 0.01, 1.0)), 1, now)

    said(11, 0.0)
    said(211, 0.1)  # 2,000 rounds a second
    said(212, 0.101)  # a burst: says nothing of the pace
    lag = int(2000 * LAG_S)
    assert rec.pace == pytest.approx(2000.0) and rec.horizon() == 211 + lag + AHEAD
    assert rec.horizon(1.101) == 211 + lag + AHEAD + 4000
    state(0, 211 + 2500, 1.101)
    state(1, 211 + 10_000, 1.101)
    assert rec.rejected == {"far_ahead": 1} and rec.states == 1
    said(100, 1.2)  # an older word moves nothing back
    assert rec.anchor == 211
    said(12_212, 2.101)  # 6,000 rounds a second since 211: its word's age reaches LAG_MAX rounds, no more
    assert rec.pace == pytest.approx(6000.0) and rec.horizon() == 12_211 + LAG_MAX + AHEAD
    rec.log.close()
