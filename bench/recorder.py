"""Recorder benchmark (issue 4), side by side in one run on the paper's 500-node graph.

- floor: the bare ``mcap`` writer writing the recorder's very messages (the
  same JSON payloads, channels, chunk size and compression) from memory;
- recorder end to end: a Zenoh router, a publisher sending a reference run's
  states in the wire format as fast as Zenoh takes them (blocking congestion
  control, like the agents), the recorder as its own process writing the
  MCAP and the .rrd; its rate is states / (last − first receive time);
- the same without rerun (MCAP only), to show what the stream costs;
- the recorder's own handling of the same states in process (no Zenoh, no
  other process competing for the cores): a steadier figure on a shared machine;
- a 500-node swarm (``dbmc launch``, recorder spawned by it): loss, lag,
  bytes per state, and the rate the swarm publishes at (the recorder keeps up
  when nothing is lost, so that rate is the swarm's, not the recorder's limit).

Targets: recorder ≥ 50% of the floor's messages per second, zero loss,
rerun stream lag under 1 s of wall time. Also prints MCAP bytes per state.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from agent import net
from dbmc import keys, scenario
from recorder import info, reader
from recorder.feed import Feed, Publisher, publish_feed, reference_feed
from recorder.mcaplog import CHUNK_SIZE, SCHEMAS, McapLog
from recorder.record import BATCH, Recorder
from recorder.stream import LiveView

ROUNDS = 400  # 500 nodes x 401 rounds = 200,500 state messages
REPEAT = 3
SWARM_ROUNDS = 100


def payloads(feed: Feed) -> list[tuple[int, bytes, int]]:
    """(node, JSON payload, publish ns) exactly as the recorder writes them."""
    ids = feed.describe["ids"]
    x_star = feed.truths[0]["x_star"]
    out = []
    for k in range(len(feed.x)):
        t, ep = k * feed.dt, int(feed.epochs[k])
        for i, x in enumerate(feed.x[k].tolist()):
            e = x - x_star[i]
            out.append(
                (
                    i,
                    f'{{"node":{json.dumps(ids[i])},"index":{i},"round":{k},"t":{t!r},"x":{x!r},'
                    f'"epoch":{ep},"e":{e!r}}}'.encode(),
                    round(t * 1e9),
                )
            )
    return out


def floor(feed: Feed, path: Path) -> float:
    msgs = payloads(feed)
    with open(path, "wb") as f:
        t0 = time.perf_counter()
        w = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema(
            "dbmc.State", SchemaEncoding.JSONSchema, json.dumps(SCHEMAS["dbmc.State"]).encode()
        )
        ch = [
            w.register_channel(f"/dbmc/bench/state/{i}", MessageEncoding.JSON, sid)
            for i in feed.describe["ids"]
        ]
        base = time.time_ns()
        for j, (i, data, pub) in enumerate(msgs):
            w.add_message(ch[i], base + j, data, pub)
        w.finish()
        return len(msgs) / (time.perf_counter() - t0)


def in_process(feed: Feed, path: Path) -> float:
    """The recorder's handling of the same states without Zenoh: wire payloads
    through ``Recorder.on_samples`` in bursts of ``BATCH`` (decode, errors,
    MCAP write, rounds)."""
    ids = feed.describe["ids"]
    msgs = [
        (keys.state("bench", ids[i]), payload) for k in range(len(feed.x)) for i, payload in feed.payloads(k)
    ]
    log = McapLog(path, "bench")
    rec = Recorder("bench", feed.describe, log, LiveView(feed.describe, None, 0.1, 0.3))
    rec.on_sample(keys.truth("bench"), json.dumps(feed.truths[0]).encode(), time.time_ns(), time.monotonic())
    t0 = time.perf_counter()
    for j in range(0, len(msgs), BATCH):  # as the recorder's loop takes them off Zenoh
        burst = msgs[j : j + BATCH]
        rec.on_samples([k for k, _ in burst], [p for _, p in burst], time.time_ns(), time.monotonic())
        rec.tick(time.monotonic())
    rec.tick(time.monotonic(), everything=True)
    log.finish(rec.counts("done"))
    return len(msgs) / (time.perf_counter() - t0)


def recorder_run(feed: Feed, run: str, tmp: Path, rerun: bool) -> dict[str, Any]:
    out = tmp / f"{run}.mcap"
    extra = ["--rrd", str(tmp / f"{run}.rrd")] if rerun else ["--no-rerun"]
    env = {**os.environ, "CI": "true", "RERUN_ANALYTICS": "false"}
    session, endpoint = net.open_router()
    proc = subprocess.Popen(
        [sys.executable, "-m", "recorder", "--connect", endpoint, "--run", run, "--out", str(out), *extra],
        env=env,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    pub = Publisher(session, run, {**feed.describe, "run": run}, feed.truths)
    try:
        pub.wait_recorder(60)
        t0 = time.perf_counter()
        publish_feed(pub, feed)
        pub_rate = pub.published / (time.perf_counter() - t0)
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.communicate(timeout=30)
        pub.close()
        session.close()
    if proc.returncode != 0:
        raise RuntimeError(f"recorder failed: {err}")
    rec = reader.read(out)
    s = info.summarize(rec)
    span = (rec.log_ns.max() - rec.log_ns.min()) / 1e9
    return {
        "rate": len(rec.log_ns) / span,
        "publisher_rate": pub_rate,
        "lost": s["states"]["lost"],
        "missing": s["states"]["missing"],
        "lag_max": (rec.counts or {}).get("rerun_lag_max_s"),
        "lag_p99": (rec.counts or {}).get("rerun_lag_p99_s"),
        "bytes_per_state": out.stat().st_size / len(rec.log_ns),
        "checks_failed": s.get("checks_failed"),
    }


def swarm_run(tmp: Path, rounds: int) -> dict[str, Any]:
    """``dbmc launch`` of the paper's scenario, ``rounds`` rounds, recorder spawned by launch."""
    out, rrd = tmp / "swarm.mcap", tmp / "swarm.rrd"
    env = {**os.environ, "CI": "true", "RERUN_ANALYTICS": "false"}
    cmd = [
        sys.executable,
        "-m",
        "dbmc_cli",
        "launch",
        "--duration",
        f"{rounds * 0.01:g}",
        "--run-id",
        "swarm",
        "--record",
        str(out),
        "--rrd",
        str(rrd),
        "--no-progress",
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, env=env)
    if r.returncode != 0:
        raise RuntimeError(f"dbmc launch failed: {r.stderr[-2000:]}")
    rec = reader.read(out)
    s = info.summarize(rec)
    span = (rec.log_ns.max() - rec.log_ns.min()) / 1e9
    return {
        "rate": len(rec.log_ns) / span,
        "published": s["states"]["published"],
        "recorded": s["states"]["recorded"],
        "lost": s["states"]["lost"],
        "lag_max": (rec.counts or {}).get("rerun_lag_max_s"),
        "lag_p99": (rec.counts or {}).get("rerun_lag_p99_s"),
        "bytes_per_state": out.stat().st_size / len(rec.log_ns),
    }


def median(rs: list[dict[str, Any]], key: str) -> Any:
    vals = [r[key] for r in rs if r[key] is not None]
    return statistics.median(vals) if vals else None


def main() -> None:
    sc = scenario.from_dict({"run": {"duration": ROUNDS * 0.01, "dt": 0.01}})
    p = scenario.prepare(sc, scenario.build_graph(sc.graph))
    feed = reference_feed(p, "bench")
    n_msgs = feed.x.size
    print(
        f"paper graph: n = {p.topo.n}, |E| = {p.topo.n_edges}; {n_msgs} state messages a run; "
        f"median of {REPEAT} interleaved repetitions"
    )
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        floors: list[float] = []
        handling: list[float] = []
        runs: dict[bool, list[dict[str, Any]]] = {True: [], False: []}
        for rep in range(REPEAT):
            floors.append(floor(feed, tmp / "floor.mcap"))
            handling.append(in_process(feed, tmp / "inproc.mcap"))
            for rerun in (True, False):
                runs[rerun].append(recorder_run(feed, f"r{rep}{int(rerun)}", tmp, rerun))
        bare = statistics.median(floors)
        print(
            f"  floor (bare mcap writer, same messages)   {bare:>10,.0f} msg/s   "
            f"{(tmp / 'floor.mcap').stat().st_size / n_msgs:.1f} B/msg"
        )
        hand = statistics.median(handling)
        print(
            f"  recorder's handling in process, no Zenoh  {hand:>10,.0f} msg/s = {hand / bare:.0%} of floor"
        )
        for rerun in (True, False):
            rs = runs[rerun]
            rate, lag, lag99 = median(rs, "rate"), median(rs, "lag_max"), median(rs, "lag_p99")
            lost = max(r["lost"] for r in rs)
            label = "recorder end to end, MCAP + .rrd" if rerun else "recorder end to end, MCAP only"
            lag_s = "" if lag is None else f", rerun lag max {lag:.3f} s (p99 {lag99:.3f} s)"
            print(
                f"  {label:<42}{rate:>10,.0f} msg/s = {rate / bare:.0%} of floor; lost {lost}{lag_s}; "
                f"{median(rs, 'bytes_per_state'):.1f} MCAP B/state "
                f"(publisher {median(rs, 'publisher_rate'):,.0f} msg/s)"
            )
            ok = lost == 0 and rate >= 0.5 * bare and (lag is None or lag < 1.0)
            print(f"    target (>= 50% of floor, zero loss, lag < 1 s): {'met' if ok else 'NOT met'}")
        try:
            sw = swarm_run(tmp, SWARM_ROUNDS)
        except RuntimeError as exc:
            print(f"  500-node swarm (dbmc launch): the run failed, nothing to measure: {exc}")
            return
        lag_s = "-" if sw["lag_max"] is None else f"{sw['lag_max']:.3f} s (p99 {sw['lag_p99']:.3f} s)"
        print(
            f"  500-node swarm (dbmc launch, {SWARM_ROUNDS} rounds): recorded {sw['recorded']} of "
            f"{sw['published']} published (lost {sw['lost']}) at the swarm's {sw['rate']:,.0f} msg/s "
            f"= {sw['rate'] / bare:.0%} of floor; rerun lag max {lag_s}; {sw['bytes_per_state']:.1f} "
            f"MCAP B/state"
        )
