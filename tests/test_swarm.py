"""Swarms of real agent-host processes over real Zenoh on loopback: what they
publish equals the reference simulator, under delays, jitter, loss, source
changes, foreign traffic and a second swarm on the same router.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

import net
from dbmc import keys, wire
from dbmc.messages import Digest
from tests.helpers import (
    ENV,
    LINE,
    assert_same_trajectory,
    finish,
    launch,
    launch_json,
    prepared,
    reference_of,
    swarm_state_keys,
    total,
    wait_hosts,
    write,
)

pytestmark = pytest.mark.swarm

RGG = """
name = "{name}"
seed = 5
sources = ["1"]
[graph]
kind = "rgg"
n = {n}
width = 2.0
height = 1.0
radius = 0.25
seed = 2
[protocol]
{protocol}
[initial]
{initial}
[links]
{links}
[run]
duration = {duration}
dt = 0.01
{timeline}
"""

PROTOCOLS = {
    "nominal": ('kind = "nominal"\neta = 5.0', 'kind = "uniform"\nlow = 0.0\nhigh = 10.0'),
    "ppt": ('kind = "ppt"\nTs = 0.5', 'kind = "overestimate"'),
    "pt": ('kind = "pt"\nTbar = 1.5\nh = 2\ngamma = 1.0', 'kind = "overestimate"'),
}
SOURCE_CHANGE = '[[timeline]]\nt = 1.2\nsources = ["7"]'


# -- helpers ---------------------------------------------------------------------
def dropped(doc: dict[str, Any], reason: str) -> int:
    return sum(int(h["dropped"].get(reason, 0)) for h in doc["hosts"].values())


# -- lockstep equals the reference ---------------------------------------------
@pytest.mark.parametrize("protocol", sorted(PROTOCOLS))
def test_lockstep_swarm_publishes_the_reference_trajectory(
    protocol: str, tmp_path: Path, swarm_procs: list[subprocess.Popen[bytes]]
) -> None:
    gain, initial = PROTOCOLS[protocol]
    sc = write(
        tmp_path / f"{protocol}.toml",
        RGG,
        name=protocol,
        n=60,
        protocol=gain,
        initial=initial,
        links="delay = 1\njitter = 2",
        duration=2.5,
        timeline=SOURCE_CHANGE,
    )
    doc = launch_json(
        swarm_procs, str(sc), "--no-record", "--procs", "3", "--out", str(tmp_path / "swarm.npz")
    )
    assert_same_trajectory(tmp_path / "swarm.npz", reference_of(sc))
    assert len(doc["hosts"]) == 3
    assert all(h["rounds"] == 250 for h in doc["hosts"].values())
    assert total(doc, "sent") == 60 * 251
    assert doc["summary"]["segments"][1]["sources"] == ["7"]


def test_one_agent_per_host_publishes_the_reference_trajectory(
    tmp_path: Path, swarm_procs: list[subprocess.Popen[bytes]]
) -> None:
    sc = write(
        tmp_path / "k1.toml",
        LINE,
        name="k1",
        n=6,
        protocol='kind = "ppt"\nTs = 0.3',
        links="delay = 1\njitter = 1\nloss = 0.2\n"
        'overrides = [{from = "2", to = "3", delay = 4, both = false}]',
        duration=2.0,
        dt=0.01,
        timeline='[[timeline]]\nt = 1.0\nsources = ["6"]',
    )
    doc = launch_json(
        swarm_procs, str(sc), "--no-record", "--procs", "6", "--out", str(tmp_path / "swarm.npz")
    )
    assert_same_trajectory(tmp_path / "swarm.npz", reference_of(sc))
    assert sorted(h["agents"] for h in doc["hosts"].values()) == [1] * 6


def test_lossy_links_still_converge_and_match_the_reference(
    tmp_path: Path, swarm_procs: list[subprocess.Popen[bytes]]
) -> None:
    sc = write(
        tmp_path / "loss.toml",
        LINE,
        name="loss",
        n=8,
        protocol='kind = "nominal"\neta = 5.0',
        links="loss = 0.2",
        duration=8.0,
        dt=0.01,
        timeline="",
    )
    doc = launch_json(
        swarm_procs, str(sc), "--no-record", "--procs", "2", "--out", str(tmp_path / "swarm.npz")
    )
    ref = reference_of(sc)
    assert_same_trajectory(tmp_path / "swarm.npz", ref)
    assert doc["summary"]["final_max_abs_error"] < 1e-6
    # The draws did drop messages: with loss the trajectory differs from a loss-free run.
    clean = reference_of(sc, "--loss", "0")
    assert np.max(np.abs(clean.rec_x - ref.rec_x)) > 1e-9


def test_realtime_swarm_converges_within_the_ppt_band(
    tmp_path: Path, swarm_procs: list[subprocess.Popen[bytes]]
) -> None:
    sc = write(
        tmp_path / "rt.toml",
        LINE,
        name="rt",
        n=6,
        protocol='kind = "ppt"\nTs = 0.5',
        links="delay = 1",
        duration=6.0,
        dt=0.05,
        timeline="",
    )
    doc = launch_json(
        swarm_procs, str(sc), "--no-record", "--clock", "realtime", "--speed", "2", "--procs", "2"
    )
    s = doc["summary"]
    assert s["final_max_abs_error"] <= s["band"]
    for h in doc["hosts"].values():
        assert isinstance(h["missed_ticks"], int) and h["missed_ticks"] >= 0
        assert h["rounds"] == 120


# -- one router, several runs, foreign traffic -----------------------------------
def test_two_swarms_on_one_router_never_see_each_other(
    tmp_path: Path, swarm_procs: list[subprocess.Popen[bytes]], swarm_router: str
) -> None:
    gain, initial = PROTOCOLS["ppt"]
    sc = write(
        tmp_path / "iso.toml",
        RGG,
        name="iso",
        n=60,
        protocol=gain,
        initial=initial,
        links="delay = 0",
        duration=2.0,
        timeline="",
    )
    runs = {"iso-a": "1", "iso-b": "2"}
    procs = {
        run: launch(
            swarm_procs,
            str(sc),
            "--no-record",
            "--json",
            "--connect",
            swarm_router,
            "--run-id",
            run,
            "--seed",
            seed,
            "--procs",
            "2",
            "--out",
            str(tmp_path / f"{run}.npz"),
        )
        for run, seed in runs.items()
    }
    for run, proc in procs.items():
        _, out, err = finish(proc)
        doc = json.loads(out)
        assert doc["reason"] == "done", err
        assert_same_trajectory(tmp_path / f"{run}.npz", reference_of(sc, "--seed", runs[run]))
        assert doc["collector"]["dropped"] == {}
        for h in doc["hosts"].values():
            assert h["received"] <= 60 * 201  # only its own run's states
    a, b = (np.load(tmp_path / f"{run}.npz")["rec_x"] for run in runs)
    assert np.max(np.abs(a - b)) > 1e-3  # the two runs really differ


def inject(session: zenoh.Session, run: str, state_keys: list[str]) -> None:
    """On every node's key: garbage, NaN, a node index that disagrees with the
    key, a round far out of sequence; and a well-formed state from a node that
    does not exist."""
    for index, key in enumerate(state_keys):
        session.put(key, b"not a state message")
        session.put(key, wire.encode(wire.State(index, 3, 0.03, math.nan)))
        session.put(key, wire.encode(wire.State(index + 1, 3, 0.03, 1.0)))
        session.put(key, wire.encode(wire.State(index, 10**6, 1e4, 1.0)))
    session.put(keys.state(run, "h0", "ghost"), wire.encode(wire.State(0, 3, 0.03, 1.0)))
    # Digests the orchestrator must not believe: garbage, one claiming another
    # host, one from a host that does not exist, one out of sequence.
    digest = keys.host(run, "h0", "digest")
    session.put(digest, b"not a digest")
    session.put(digest, Digest("h1", 10**6, (0.0,), (0.0,), ()).encode())
    session.put(keys.host(run, "h9", "digest"), Digest("h9", 0, (0.0,), (0.0,), ()).encode())
    session.put(digest, Digest("h0", 10**6, (-1.0,), (-2.0,), ()).encode())


def test_malformed_and_foreign_messages_are_dropped_and_counted(
    tmp_path: Path, swarm_procs: list[subprocess.Popen[bytes]], swarm_router: str
) -> None:
    gain, initial = PROTOCOLS["ppt"]
    sc = write(
        tmp_path / "inj.toml",
        RGG,
        name="inj",
        n=80,
        protocol=gain,
        initial=initial,
        links="delay = 1",
        duration=3.0,
        timeline=SOURCE_CHANGE,
    )
    state_keys = swarm_state_keys(prepared(sc), "inj", 2)
    npz = tmp_path / "swarm.npz"
    args = ["--json", "--connect", swarm_router, "--run-id", "inj", "--procs", "2", "--out", str(npz)]
    args += ["--on-host-failure", "stop"]  # a run that can see no fault: followed from the digests
    proc = launch(swarm_procs, str(sc), "--no-record", *args)
    with zenoh.open(net.config("client", connect=swarm_router)) as session:
        wait_hosts(session, "inj", 2, proc)
        injected = 0
        while proc.poll() is None:
            inject(session, "inj", state_keys)
            injected += 1
            time.sleep(0.05)
    _, out, err = finish(proc)
    doc = json.loads(out)
    assert doc["reason"] == "done", err
    assert injected > 0
    assert_same_trajectory(npz, reference_of(sc))
    for reason in ("malformed", "non_finite", "index_mismatch", "out_of_sequence"):
        assert dropped(doc, reason) >= 1, reason
    c = doc["collector"]["dropped"]
    # Every digest from a session that holds no host's slice (ours: a
    # malformed one, another host's, an unknown host's) is foreign, unparsed.
    assert c["foreign_digest"] >= 4
    assert not {"malformed", "host_mismatch", "unknown_host", "out_of_sequence"} & set(c)


def test_malformed_ctrl_start_and_stop_are_dropped_and_counted(
    tmp_path: Path, swarm_procs: list[subprocess.Popen[bytes]], swarm_router: str
) -> None:
    """ctrl/start and ctrl/stop that do not parse (``dbmc.messages``), put by
    a stranger before and during the run, neither crash nor stop a host."""
    sc = write(
        tmp_path / "ctl.toml",
        LINE,
        name="ctl",
        n=12,
        protocol='kind = "ppt"\nTs = 0.5',
        links="delay = 1",
        duration=2.0,
        dt=0.01,
        timeline="",
    )
    npz = tmp_path / "swarm.npz"
    args = ["--json", "--connect", swarm_router, "--run-id", "ctl", "--procs", "2", "--out", str(npz)]
    proc = launch(swarm_procs, str(sc), "--no-record", *args)
    bad = [b"", b"{not json", b'{"t0": "soon"}', b'{"reason": 5, "published": -1}', b"[1]", b'{"t0": NaN}']
    with zenoh.open(net.config("client", connect=swarm_router)) as session:
        wait_hosts(session, "ctl", 2, proc)
        injected = 0
        while proc.poll() is None:
            payload = bad[injected % len(bad)]
            session.put(keys.ctrl("ctl", "start"), payload)
            session.put(keys.ctrl("ctl", "stop"), payload)
            injected += 2
            time.sleep(0.02)
    _, out, err = finish(proc)
    doc = json.loads(out)
    assert doc["reason"] == "done", err
    assert_same_trajectory(npz, reference_of(sc))
    assert all(h["rounds"] == 200 and h["reason"] == "done" for h in doc["hosts"].values())
    assert all(h["malformed_ctrl"] >= 2 for h in doc["hosts"].values()), doc["hosts"]


def test_host_auto_claims_free_slices_of_an_external_hosts_launch(
    tmp_path: Path, swarm_procs: list[subprocess.Popen[bytes]], swarm_router: str
) -> None:
    """Three ``--host auto`` hosts (docker-compose's one scalable agent
    service) against ``--external-hosts --procs 2``: two claim the two slices
    and the run equals the reference, the third is refused in one line (exit
    2). A small record budget makes the digests sample (stride > 1)."""
    gain, initial = PROTOCOLS["ppt"]
    sc = write(
        tmp_path / "auto.toml",
        RGG,
        name="auto",
        n=60,
        protocol=gain,
        initial=initial,
        links="delay = 1",
        duration=2.0,
        timeline=SOURCE_CHANGE,
    )
    budget = ("--set", "run.record_budget_mb=0.02")
    npz = tmp_path / "auto.npz"
    orchestrator = launch(
        swarm_procs,
        str(sc),
        "--no-record",
        *budget,
        "--json",
        "--connect",
        swarm_router,
        "--run-id",
        "auto",
        "--procs",
        "2",
        "--external-hosts",
        "--out",
        str(npz),
        "--on-host-failure",
        "stop",
    )
    agent = [
        sys.executable,
        "-m",
        "agent",
        "--connect",
        swarm_router,
        "--run",
        "auto",
        "--host",
        "auto",
        "--config-timeout",
        "60",
    ]
    hosts = [
        subprocess.Popen(
            agent, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV, start_new_session=True
        )
        for _ in range(3)
    ]
    swarm_procs.extend(hosts)
    _, out, err = finish(orchestrator)
    doc = json.loads(out)
    assert doc["reason"] == "done", doc["error"] or err
    ref = reference_of(sc, *budget)
    assert len(ref.rec_rounds) < ref.rounds / 4  # sampled, not every round
    assert_same_trajectory(npz, ref)
    assert sorted(doc["hosts"]) == ["h0", "h1"]
    assert doc["collector"]["dropped"] == {} and doc["collector"]["digests"] >= 2
    ends = sorted((h.wait(timeout=30), h.communicate()[1].decode()) for h in hosts)
    assert [code for code, _ in ends] == [0, 0, 2], ends
    refusal = ends[2][1].strip()
    assert "all 2 host slices are taken" in refusal and len(refusal.splitlines()) == 1, refusal
