"""Forged host reports on an unsecured run: digests and stats from a session
that does not hold the host's slice are dropped and counted, never believed."""

from __future__ import annotations

import contextlib
import json
import subprocess
import threading
from pathlib import Path

import pytest
import zenoh

import net
from dbmc import keys, wire
from dbmc.messages import Digest, HostStats, Stop
from tests.helpers import LINE, Rounds, finish, info, launch, prepared, swarm_state_keys, write

pytestmark = pytest.mark.swarm

#: The forged digests' error, far from anything the run can produce.
FAKE_ERROR = 1000.0


def forged_digest(first: int, rounds: int) -> bytes:
    """A well-formed digest for h0 claiming rounds first .. first + 31 are 1000 off."""
    n = min(32, rounds + 1 - first)
    return Digest("h0", first, (FAKE_ERROR,) * n, (FAKE_ERROR,) * n, ()).encode()


def forged_stats(host: str) -> bytes:
    return HostStats(host, 6, 200, 10**9, 0, 0, 0, {}, 0, 0, 1.0, 0.1, 1.0, "done").encode()


def record(stem: Path) -> list[str]:
    """The run's recording (the default, kept out of the working tree)."""
    return ["--record", str(stem.with_suffix(".mcap")), "--rrd", str(stem.with_suffix(".rrd"))]


def test_forged_digests_and_stats_change_nothing_and_are_counted(
    tmp_path: Path, swarm_procs: list[subprocess.Popen[bytes]], swarm_router: str
) -> None:
    """During a plain launch (no --secure) a stranger's session
    puts digests for h0 that claim an error of 1000 and stats claiming 10^9
    states sent: the summary and ``published`` are the run's own, and the
    orchestrator counts both kinds (foreign_digest, foreign_stats)."""
    sc = write(
        tmp_path / "fr.toml",
        LINE,
        name="fr",
        n=12,
        protocol='kind = "ppt"\nTs = 0.5',
        links="delay = 1",
        duration=2.0,
        dt=0.01,
        timeline="",
    )
    rounds = 200
    args = ["--connect", swarm_router, "--procs", "2", "--json"]
    clean = launch(swarm_procs, sc, "--run-id", "fr-clean", *args, *record(tmp_path / "clean"))
    code, out, err = finish(clean)
    assert code == 0, err
    want = json.loads(out)
    proc = launch(swarm_procs, sc, "--run-id", "fr", *args, *record(tmp_path / "forged"))
    forged = 0
    with Rounds(swarm_router, "fr") as seen, zenoh.open(net.config("client", connect=swarm_router)) as s:
        seen.wait(1, proc=proc)
        while proc.poll() is None:  # the stats until the run's end: the last ones heard would count
            for k in range(0, rounds + 1, 32):
                s.put(keys.host("fr", "h0", "digest"), forged_digest(k, rounds))
            for h in ("h0", "h1"):
                s.put(keys.host("fr", h, "stats"), forged_stats(h))
            forged += 1
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(0.02)
    code, out, err = finish(proc)
    doc = json.loads(out)
    assert code == 0 and doc["reason"] == "done", doc["error"] or err
    assert forged > 0
    assert doc["published"] == want["published"] == 12 * (rounds + 1)
    assert doc["summary"] == want["summary"]
    dropped = doc["collector"]["dropped"]
    assert dropped.get("foreign_digest", 0) >= 1, dropped
    assert dropped.get("foreign_stats", 0) >= 1, dropped


def test_a_flood_ahead_cannot_walk_the_window_and_fails_the_run_naming_it(
    tmp_path: Path, swarm_procs: list[subprocess.Popen[bytes]], swarm_router: str
) -> None:
    """Forged states for every node 50 rounds ahead of the run, then fifteen
    steps of 1,020 rounds: each within 1,024 rounds of the one before, which
    walked a window anchored to the newest state seen. Anchored to the
    orchestrator's ``ctrl/round`` (and reaching at most ``LAG_MAX`` rounds
    further for its word's age), the far steps are refused (``far_ahead``);
    the run fails naming the foreign states and pointing to --secure, never
    to --no-record."""
    sc = write(
        tmp_path / "fa.toml",
        LINE,
        name="fa",
        n=6,
        protocol='kind = "ppt"\nTs = 0.5',
        links="delay = 1",
        duration=200.0,  # 20,000 rounds: room for the steps
        dt=0.01,
        timeline="",
    )
    state_keys = swarm_state_keys(prepared(sc), "fa", 2)
    proc = launch(
        swarm_procs,
        sc,
        "--run-id",
        "fa",
        "--connect",
        swarm_router,
        "--procs",
        "2",
        "--json",
        *record(tmp_path / "fa"),
    )
    said: list[int] = []
    heard = threading.Event()

    def on_round(sample: zenoh.Sample) -> None:
        said.append(json.loads(sample.payload.to_bytes())["round"])
        heard.set()

    with zenoh.open(net.config("client", connect=swarm_router)) as s:
        sub = s.declare_subscriber(keys.ctrl("fa", "round"), on_round)
        pubs = [s.declare_publisher(key, **net.RELIABLE) for key in state_keys]
        while not (said and said[-1] > 0):
            assert heard.wait(60) and proc.poll() is None, "no ctrl/round from the orchestrator"
            heard.clear()
        k = said[-1]  # the forgeries go out well within the tenth of a second to the next ctrl/round
        for r in (k + 50 + 1020 * j for j in range(16)):
            for i, pub in enumerate(pubs):
                pub.put(wire.encode(wire.State(i, r, r * 0.01, 0.0)))
        sub.undeclare()
        code, out, err = finish(proc)
    doc = json.loads(out)
    assert code == 1 and doc["reason"] == "failed", doc["error"] or err
    assert "foreign states at round" in doc["error"] and "--secure" in doc["error"], doc["error"]
    assert "--no-record" not in doc["error"]
    st = info(tmp_path / "fa.mcap")["states"]
    assert st["rejected"].get("far_ahead", 0) >= 8 * len(state_keys), st[
        "rejected"
    ]  # LAG_MAX + AHEAD < 8 steps
    assert st["rejected"].get("duplicate", 0) >= 1, st["rejected"]


def test_a_stop_with_a_copied_stamp_fails_the_run_naming_it(
    tmp_path: Path, swarm_procs: list[subprocess.Popen[bytes]], swarm_router: str
) -> None:
    """A stranger copies the stamp of ``ctrl/start`` onto a ``ctrl/stop`` of
    its own: hosts and recorder cannot tell it from the orchestrator's and
    stop. The run fails, and the message says it was a stop the
    orchestrator did not send, pointing to --secure, not to --no-record."""
    sc = write(
        tmp_path / "cs.toml",
        LINE,
        name="cs",
        n=6,
        protocol='kind = "ppt"\nTs = 0.5',
        links="delay = 1",
        duration=30.0,
        dt=0.01,
        timeline="",
    )
    proc = launch(
        swarm_procs,
        sc,
        "--run-id",
        "cs",
        "--connect",
        swarm_router,
        "--procs",
        "2",
        "--json",
        *record(tmp_path / "cs"),
    )
    starts: list[zenoh.Sample] = []
    got = threading.Event()

    def on_start(sample: zenoh.Sample) -> None:
        starts.append(sample)
        got.set()

    with zenoh.open(net.config("client", connect=swarm_router)) as s:
        sub = s.declare_subscriber(keys.ctrl("cs", "start"), on_start)
        assert got.wait(90) and proc.poll() is None, "no ctrl/start"
        info_ = starts[0].source_info
        assert info_ is not None
        with Rounds(swarm_router, "cs") as seen:
            seen.wait(50, proc=proc)
        forged = zenoh.SourceInfo(info_.source_id, info_.source_sn + 1000)
        s.put(keys.ctrl("cs", "stop"), Stop("done", 0).encode(), source_info=forged, **net.RELIABLE_PUT)
        sub.undeclare()
        code, out, err = finish(proc)
    doc = json.loads(out)
    assert code == 1 and doc["reason"] == "failed", err
    assert "a ctrl/stop from a session that is not the orchestrator's" in doc["error"], doc["error"]
    assert "--secure" in doc["error"] and "--no-record" not in doc["error"], doc["error"]


def test_recorder_heard_is_believed_from_the_recorder_only() -> None:
    """A stranger's ``recorder/heard`` queryable answers too (last, so its
    answer would be the one kept), claiming a
    dead host's agents reached round 999: the orchestrator takes the answer
    of the session that asked for the config as the recorder (``?recorder``),
    and the crash rounds are the recorder's."""
    import time
    from types import SimpleNamespace

    import numpy as np

    from orchestrator.follow_digests import DigestFollow
    from recorder.summaries import HeardRing
    from tests.test_digests import digests_scenario, trajectory

    p = prepared(digests_scenario(100.0))
    hosts = {"h0": np.array([0, 1]), "h1": np.array([2, 3])}
    follow = DigestFollow(p, "hr", hosts, trajectory(p), False, 0.5)
    n = p.topo.n
    real, fake = HeardRing(n), HeardRing(n)
    real.hear(np.array([2, 3]), np.array([4, 4]), np.array([0.5, 0.5]))
    fake.hear(np.array([2, 3]), np.array([999, 999]), np.array([9.0, 9.0]))
    last_real, last_fake = np.full(n, 4), np.full(n, 999)
    router, endpoint = net.open_router()

    def stranger(q: zenoh.Query) -> None:
        time.sleep(0.2)  # after the recorder
        q.reply(q.key_expr, fake.answer([2, 3], 0, last_fake))

    with router, net.open_client(endpoint, 10) as rec_s, net.open_client(endpoint, 10) as forger:
        q1 = rec_s.declare_queryable(
            keys.recorder("hr", "heard"), lambda q: q.reply(q.key_expr, real.answer([2, 3], 0, last_real))
        )
        q2 = forger.declare_queryable(keys.recorder("hr", "heard"), stranger)
        follow.connect(SimpleNamespace(session=router, recorder_of=lambda h: str(rec_s.zid())))  # type: ignore[arg-type]
        follow.digests.host_next["h1"] = 3
        assert follow.last_rounds("h1") == {2: 4, 3: 4}
        q1.undeclare()
        q2.undeclare()
