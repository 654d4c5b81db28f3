"""Recorder benchmark, on the paper's 500-node graph, interleaved
repetitions, medians; ``python -m bench recorder --json`` prints one JSON object.

- ``floor_mcap_msgs``: the bare ``mcap`` (pure-Python) writer writing the
  recorder's very messages (same CDR bytes, channels, chunk size, zstd) from memory;
- ``writer_msgs``: states per second ``recorder.mcaplog.McapLog.states``
  writes from memory with each writer (``numpy``, ``foxglove``, ``mcap``), a
  round a call; ``numpy_vs_foxglove_writer`` the first over the second;
- ``ceiling_zenoh_msgs``: a bare zenoh-python subscriber process counting
  what one publisher process sends through the same router (the recorder's
  queue and socket buffer): the receive-only limit;
- ``recorder_msgs``: the recorder end to end (its own process, MCAP + .rrd,
  the writer it defaults to) against that publisher; its rate is states /
  (last − first receive time); ``recorder_vs_floor`` (target ≥ 1) and
  ``recorder_vs_ceiling`` (target ≥ 0.6);
- ``readback_states_per_s``: ``dbmc_io.reader.read`` of the recorder's file
  (every state into arrays); ``readback_vs_floor``: its wall over that of
  decompressing the same file's chunks alone (found through the summary's
  chunk indexes, zstandard), measured on the same file right after (target ≤ 5);
- ``swarm_rounds_with_recorder`` / ``swarm_rounds_without``: rounds per wall
  second of a 500-node lockstep PPT swarm (``dbmc launch``) with the recorder
  it spawns and with ``--no-record``, both following the hosts' digests (the
  run without a recorder with ``--on-host-failure stop``, which follows digests
  too: like with like; ``swarm_paths`` says which path each took);
  ``recording_tax`` = 1 − with/without (target ≤ 0.2);
- ``lost`` (target 0) over every recorded run, ``lag_p99_s`` (the rerun
  stream's, target < 0.5), ``mcap_bytes_per_state`` of the swarm's recording;
- ``info_s``: wall seconds of ``dbmc info`` on the swarm's recording (the
  target, < 3 s, is for the demo's 3-million-state file; docs/benchmarks.md).

``python -m bench.recorder subscriber ENDPOINT RUN COUNT`` is the ceiling's
subscriber process (prints its JSON line).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
import zstandard
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

import net
from bench._size import size
from dbmc import keys, scenario
from dbmc_io import reader
from dbmc_io.layout import CDR_LE, STATE_DTYPE, STATE_MSG, STATE_SCHEMA
from recorder.feed import Feed, Publisher, publish_feed, reference_feed
from recorder.mcaplog import CHUNK_SIZE, McapLog
from recorder.record import QUEUE, RCVBUF
from recorder.writer import WRITERS

ROUNDS = size(400, 20)  # 500 nodes x 401 rounds = 200,500 state messages
REPEAT = size(3, 1)
SWARM_ROUNDS = size(1000, 50)
ENV = {**os.environ, "CI": "true", "RERUN_ANALYTICS": "false"}


def payloads(feed: Feed) -> list[tuple[int, bytes, int]]:
    """(node, CDR payload, publish ns) exactly as the recorder writes them."""
    n = len(feed.describe.ids)
    rounds = len(feed.x)
    rec = np.zeros(rounds * n, STATE_DTYPE)
    rec["cdr"] = CDR_LE
    rec["index"] = np.tile(np.arange(n), rounds)
    rec["round"] = np.repeat(np.arange(rounds), n)
    rec["t"] = rec["round"] * feed.dt
    rec["x"] = feed.x.ravel()
    rec["epoch"] = np.repeat(feed.epochs[:rounds], n)
    rec["e"] = rec["x"] - np.tile(np.asarray(feed.truths[0].x_star, dtype=float), rounds)
    buf = rec.tobytes()
    size = STATE_DTYPE.itemsize
    pub = np.rint(rec["t"] * 1e9).astype(np.int64).tolist()
    return [(j % n, buf[j * size : (j + 1) * size], pub[j]) for j in range(len(rec))]


def floor(feed: Feed, path: Path, msgs: list[tuple[int, bytes, int]]) -> float:
    """The bare ``mcap`` writer's messages per wall second."""
    with open(path, "wb") as f:
        t0 = time.perf_counter()
        w = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema(STATE_SCHEMA, SchemaEncoding.ROS2, STATE_MSG.encode())
        ch = [
            w.register_channel(f"/dbmc/bench/state/{i}", MessageEncoding.CDR, sid) for i in feed.describe.ids
        ]
        base = time.time_ns()
        for j, (i, data, pub) in enumerate(msgs):
            w.add_message(ch[i], base + j, data, pub)
        w.finish()
        return len(msgs) / (time.perf_counter() - t0)


def writer_rate(feed: Feed, path: Path, writer: str) -> float:
    """States per wall second ``McapLog.states`` writes with ``writer``, a
    round (every node's state) a call, as the recorder hands it a burst."""
    n, rounds = len(feed.describe.ids), len(feed.x)
    state_keys = list(feed.state_keys)
    index = np.arange(n)
    zeros = np.zeros(n, dtype=np.int64)
    log = McapLog(path, "bench", writer)
    t0 = time.perf_counter()
    for k in range(rounds):
        ks = np.full(n, k)
        log.states(state_keys, index, 1_000 + k, ks, ks * feed.dt, feed.x[k], zeros, feed.x[k], zeros * 0.0)
    log.finish({})
    return n * rounds / (time.perf_counter() - t0)


def readback(path: Path) -> dict[str, float]:
    """States per second ``reader.read`` takes from ``path``, and its wall over
    decompressing the file's chunks alone (the chunks its summary indexes)."""
    t0 = time.perf_counter()
    rec = reader.read(path)
    read_s = time.perf_counter() - t0
    chunks = reader.compressed_chunks(path)
    t0 = time.perf_counter()
    dctx = zstandard.ZstdDecompressor()
    for data, raw_size in chunks:
        dctx.decompress(data, max_output_size=raw_size)
    floor_s = time.perf_counter() - t0
    return {"states_per_s": len(rec.round) / read_s, "vs_floor": read_s / floor_s, "read_s": read_s}


def subscriber(endpoint: str, run: str, count: int) -> None:
    """The ceiling's receiver: count states as the recorder takes them (same
    queue and socket buffer, bursts off a FIFO), nothing else."""
    with net.open_client(endpoint, 15.0, rcvbuf=RCVBUF) as session:
        sub = session.declare_subscriber(keys.states(run), zenoh.handlers.FifoChannel(QUEUE))
        token = session.liveliness().declare_token(keys.recorder_alive(run))
        got, first, last = 0, 0.0, 0.0
        deadline = time.monotonic() + 300
        while got < count and time.monotonic() < deadline:
            sample = sub.try_recv()
            if sample is None:
                time.sleep(0.0005)
                continue
            now = time.perf_counter()
            if not got:
                first = now
            got, last = got + 1, now
        token.undeclare()
        sub.undeclare()
    print(json.dumps({"received": got, "rate": got / (last - first) if last > first else 0.0}))


def feed_through(feed: Feed, run: str, cmd: Callable[[str], list[str]], stream: str) -> tuple[int, str]:
    """Start ``python -m`` ``cmd(endpoint)`` (a receiver of run ``run``: a
    recorder or the bare subscriber) on a fresh embedded router, publish
    ``feed`` to it once it is up, and wait for it; its exit code and its
    ``stream`` (stdout or stderr)."""
    session, endpoint = net.open_router()
    pipe = {"stdout": subprocess.PIPE} if stream == "stdout" else {"stderr": subprocess.PIPE}
    proc = subprocess.Popen(
        [sys.executable, "-m", *cmd(endpoint)],
        env=ENV,
        text=True,
        start_new_session=True,
        **pipe,
    )
    pub = Publisher(session, run, feed.describe, feed.truths)
    try:
        pub.wait_recorder(60)
        publish_feed(pub, feed)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.communicate(timeout=30)
        pub.close()
        session.close()
    return proc.returncode, out if stream == "stdout" else err


def ceiling_run(feed: Feed, run: str) -> float:
    _, out = feed_through(
        feed, run, lambda ep: ["bench.recorder", "subscriber", ep, run, str(feed.x.size)], "stdout"
    )
    return float(json.loads(out)["rate"])


def recorder_run(feed: Feed, run: str, tmp: Path) -> dict[str, Any]:
    """The recorder (MCAP + .rrd) against a publisher sending as fast as Zenoh takes them."""
    out = tmp / f"{run}.mcap"
    rrd = tmp / f"{run}.rrd"

    def cmd(ep: str) -> list[str]:
        return ["recorder", "--connect", ep, "--run", run, "--out", str(out), "--rrd", str(rrd)]

    code, err = feed_through(feed, run, cmd, "stderr")
    if code != 0:
        raise RuntimeError(f"recorder failed: {err}")
    rec = reader.read(out)
    counts = rec.counts or {}
    return {
        "rate": len(rec.log_ns) / ((rec.log_ns.max() - rec.log_ns.min()) / 1e9),
        "lost": counts.get("lost"),
        "readback": readback(out),
    }


def swarm_run(tmp: Path, rounds: int, record: bool) -> dict[str, Any]:
    """``dbmc launch`` of the paper's scenario for ``rounds`` rounds, with the
    recorder launch spawns (MCAP + .rrd) or none (following digests too:
    ``--on-host-failure stop``): the swarm's own pace, and the path it followed."""
    out, rrd = tmp / "swarm.mcap", tmp / "swarm.rrd"
    cmd = [sys.executable, "-m", "dbmc_cli", "launch", "--duration", f"{rounds * 0.01:g}"]
    cmd += ["--run-id", "swarm", "--no-progress", "--json", "--force"]  # each repetition overwrites
    without = ["--no-record", "--on-host-failure", "stop"]  # follows digests too
    cmd += ["--record", str(out), "--rrd", str(rrd)] if record else without
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, env=ENV)
    if r.returncode != 0:
        raise RuntimeError(f"dbmc launch failed: {r.stderr[-2000:]}")
    doc = json.loads(r.stdout)
    path = "digests" if "digests" in doc["collector"] else "states"
    res: dict[str, Any] = {"rounds_s": (rounds + 1) / doc["run_s"], "path": path}
    if not record:
        return res
    t0 = time.perf_counter()
    info = subprocess.run(
        [sys.executable, "-m", "dbmc_cli", "info", str(out), "--json"],
        capture_output=True,
        text=True,
        timeout=600,
        env=ENV,
    )
    info_s = time.perf_counter() - t0
    if info.returncode != 0:
        raise RuntimeError(f"dbmc info failed: {info.stderr[-2000:]}")
    s = json.loads(info.stdout)
    counts = reader.read_summary(out)
    lag = None if counts is None or counts.counts is None else counts.counts.get("rerun_lag_p99_s")
    return {
        **res,
        "lost": s["states"]["lost"],
        "lag_p99_s": lag,
        "bytes_per_state": out.stat().st_size / s["states"]["recorded"],
        "info_s": info_s,
    }


def median(vals: list[Any]) -> Any:
    vals = [v for v in vals if v is not None]
    return statistics.median(vals) if vals else None


def measure() -> dict[str, Any]:
    sc = scenario.from_dict({"run": {"duration": ROUNDS * 0.01, "dt": 0.01}})
    p = scenario.prepare(sc, scenario.build_graph(sc.graph))
    feed = reference_feed(p, "bench")
    msgs = payloads(feed)
    floors, ceilings, recs, with_, without = [], [], [], [], []
    writes: dict[str, list[float]] = {w: [] for w in WRITERS}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for rep in range(REPEAT):  # interleaved, so each sees the same machine load
            floors.append(floor(feed, tmp / "floor.mcap", msgs))
            for w in WRITERS:
                writes[w].append(writer_rate(feed, tmp / f"writer-{w}.mcap", w))
            ceilings.append(ceiling_run(feed, f"c{rep}"))
            recs.append(recorder_run(feed, f"r{rep}", tmp))
            with_.append(swarm_run(tmp, SWARM_ROUNDS, record=True))
            without.append(swarm_run(tmp, SWARM_ROUNDS, record=False))
    fl, ce = median(floors), median(ceilings)
    rm = median([r["rate"] for r in recs])
    sw, so = median([r["rounds_s"] for r in with_]), median([r["rounds_s"] for r in without])
    lost = [r["lost"] for r in recs + with_]
    return {
        "n": p.topo.n,
        "messages": feed.x.size,
        "swarm_rounds": SWARM_ROUNDS,
        "repeat": REPEAT,
        "floor_mcap_msgs": fl,
        "ceiling_zenoh_msgs": ce,
        "recorder_msgs": rm,
        "writer_msgs": {w: median(v) for w, v in writes.items()},
        "numpy_vs_foxglove_writer": median(writes["numpy"]) / median(writes["foxglove"]),
        "recorder_vs_floor": rm / fl,
        "recorder_vs_ceiling": rm / ce,
        "readback_states_per_s": median([r["readback"]["states_per_s"] for r in recs]),
        "readback_vs_floor": median([r["readback"]["vs_floor"] for r in recs]),
        "swarm_rounds_with_recorder": sw,
        "swarm_rounds_without": so,
        "recording_tax": 1 - sw / so,
        "swarm_paths": {
            "with_recorder": sorted({r["path"] for r in with_}),
            "without": sorted({r["path"] for r in without}),
        },
        "lost": None if any(v is None for v in lost) else max(lost),
        "lag_p99_s": median([r["lag_p99_s"] for r in with_]),
        "mcap_bytes_per_state": median([r["bytes_per_state"] for r in with_]),
        "info_s": median([r["info_s"] for r in with_]),
    }


def main(*flags: str) -> None:
    unknown = [f for f in flags if f != "--json"]
    if unknown:
        raise SystemExit(f"bench recorder: unknown option(s) {unknown}; the only one is --json")
    m = measure()
    if "--json" in flags:
        print(json.dumps(m))
        return
    print(
        f"paper graph: n = {m['n']}; {m['messages']} state messages a run; swarm {m['swarm_rounds']} "
        f"rounds; median of {m['repeat']} interleaved repetitions"
    )
    targets = {
        "recorder_vs_floor": (">=", 1.0),
        "recorder_vs_ceiling": (">=", 0.6),
        "recording_tax": ("<=", 0.2),
        "readback_vs_floor": ("<=", 5.0),
        "lost": ("<=", 0),
        "lag_p99_s": ("<", 0.5),
    }
    for k, v in m.items():
        if k in ("n", "messages", "swarm_rounds", "repeat"):
            continue
        line = f"  {k:<28} {v:,.3f}" if isinstance(v, float) else f"  {k:<28} {v}"
        if k in targets and v is not None:
            op, bound = targets[k]
            ok = v >= bound if op == ">=" else v <= bound if op == "<=" else v < bound
            line += f"   (target {op} {bound}: {'met' if ok else 'NOT met'})"
        print(line)


if __name__ == "__main__":
    if sys.argv[1:2] == ["subscriber"]:
        subscriber(sys.argv[2], sys.argv[3], int(sys.argv[4]))
    else:
        main(*sys.argv[1:])
