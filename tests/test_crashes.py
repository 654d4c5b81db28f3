"""Unscheduled faults of a real swarm (processes, loopback): the recorder,
the orchestrator and the router killed mid-run, the recorder stalled
(SIGSTOP), and a run id already live.
Each run is watched from a Zenoh client of the test's own, so a fault is
injected once the agents are well into the run, not after a guessed delay."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
import tomllib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from recorder.feed import reference_feed
from tests.helpers import (
    Rounds,
    Watch,
    dbmc,
    info,
    launch,
    listen,
    prepared,
    read_both_ways,
    recorded_states,
    rgg30,
    router,
    spawned,
    wait_gone,
)

pytestmark = pytest.mark.swarm

#: How long a router killed mid-run stays away: ten of the orchestrator's
#: checks (``orchestrator.swarm.CHECK_S``), so every process sees it gone.
OUTAGE_S = 1.0
#: A realtime run does not wait for a router that is away: its hosts go on
#: ticking, and must still be ticking once the new router is up and they are
#: back (the outage, a new router's start-up, the clients' reconnection:
#: seconds on a loaded machine, 4.5 s seen here). 6 s ended before that on a
#: loaded machine, and the orchestrator never heard a round after the outage.
REALTIME_OUTAGE_RUN_S = 12.0


def write(tmp: Path, clock: str, duration: float) -> Path:
    return rgg30(tmp / f"{clock}.toml", "crash", duration, clock)


def outage(rt: subprocess.Popen[bytes], ep: str, seconds: float) -> subprocess.Popen[bytes]:
    """The router ``rt`` SIGKILLed, away ``seconds`` (the fault), and a new
    one on ``ep``, returned once it listens (started without the ``dbmc``
    command's seconds of start-up, which would lengthen the outage)."""
    os.killpg(rt.pid, signal.SIGKILL)
    rt.wait()
    time.sleep(seconds)  # the fault's length, not a wait for anything
    return router(ep)


def recorder_killed_run(
    tmp: Path, procs: list, watch: Watch, run: str, duration: float, *extra: str
) -> tuple[int, bytes, str, Path]:
    """A realtime run whose recorder is SIGKILLed at round 100: (exit code,
    stdout, stderr, recording)."""
    ep, out = listen(), tmp / f"{run}.mcap"
    p = launch(
        procs,
        str(write(tmp, "realtime", duration)),
        "--run-id",
        run,
        "--listen",
        ep,
        "--record",
        str(out),
        "--rrd",
        str(tmp / f"{run}.rrd"),
        *extra,
    )
    watch(ep, run).wait(100)
    (rec,) = spawned(p, "recorder")
    rec.send_signal(signal.SIGKILL)
    stdout, err = p.communicate(timeout=120)
    return p.returncode, stdout, err.decode(), out


def test_recorder_killed_fails_the_run_naming_it(
    tmp_path: Path, swarm_procs: list, swarm_rounds: Watch
) -> None:
    code, _, text, out = recorder_killed_run(tmp_path, swarm_procs, swarm_rounds, "rkill", 5.0)
    assert code == 1, text
    m = re.search(r"recorder \(\S+\) was killed by SIGKILL during the run.*?; (\d+) of the (\d+) st", text)
    assert m, text
    missing, published = int(m[1]), int(m[2])
    recorded = info(out)["states"]["recorded"]
    assert published > recorded > 0 and missing == published - recorded  # lost = published - recorded
    assert len(read_both_ways(out).round) == recorded  # an unfinished file after a SIGKILL


@pytest.mark.parametrize("where", ["--listen", "--connect"])
def test_orchestrator_killed_everyone_leaves(
    tmp_path: Path, swarm_procs: list, swarm_rounds: Watch, swarm_run: Callable[[str], str], where: str
) -> None:
    """With its embedded router (``--listen``) the router goes with it; with
    a router of its own (``--connect``) only its token goes. Whatever the
    outcome, ``swarm_run`` reaps the children the dead orchestrator left."""
    ep, out, run = listen(), tmp_path / "o.mcap", swarm_run("okill")
    if where == "--connect":
        swarm_procs.append(router(ep))
    p = launch(
        swarm_procs,
        str(write(tmp_path, "realtime", 30.0)),
        "--run-id",
        run,
        where,
        ep,
        "--record",
        str(out),
        "--rrd",
        str(tmp_path / "o.rrd"),
    )
    swarm_rounds(ep, run).wait(100)
    kids = spawned(p, "agent") + spawned(p, "recorder")
    assert len(kids) == 3
    p.send_signal(signal.SIGKILL)  # the orchestrator only: its children live in sessions of their own
    p.wait()
    alive = wait_gone([k.pid for k in kids], timeout=5.0)  # a zombie has left: init reaps it, or not
    assert not alive, f"still running 5 s after the orchestrator died: {alive}"
    s = info(out)
    assert s["recording"]["finished"] and s["recording"]["reason"] == "orchestrator lost"
    assert s["states"]["recorded"] > 0


def test_router_restarted_lockstep_resumes_and_equals_the_reference(
    tmp_path: Path, swarm_procs: list, swarm_rounds: Watch
) -> None:
    ep, out = listen(), tmp_path / "z.mcap"
    rt = router(ep)
    swarm_procs.append(rt)
    scen = write(tmp_path, "lockstep", 12.0)
    p = launch(
        swarm_procs,
        str(scen),
        "--run-id",
        "zrt",
        "--connect",
        ep,
        "--record",
        str(out),
        "--rrd",
        str(tmp_path / "z.rrd"),
        "--json",
    )
    swarm_rounds(ep, "zrt").wait(300)
    swarm_procs.append(outage(rt, ep, 2.0))  # the recording's gap below is at least this long
    stdout, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    doc = json.loads(stdout)
    assert any(n.startswith(f"router {ep} away") for n in doc["notes"]), doc["notes"]
    # Followed from the digests; those lost with the router were asked for again, none given up.
    col = doc["collector"]
    assert col["digests"] > 0 and "states" not in col, col
    assert set(col["dropped"]) <= {"duplicate"}, col
    prep = prepared(tomllib.loads(scen.read_text()))
    x = recorded_states(out, prep.topo.n, prep.rounds)
    np.testing.assert_array_equal(x, reference_feed(prep, "zrt").x)  # every round, bit for bit
    s = info(out)
    planned = prep.topo.n * (prep.rounds + 1)
    assert s["states"]["published"] == s["states"]["recorded"] == planned and s["states"]["lost"] == 0
    assert len(s["recording"]["gaps"]) == 1 and s["recording"]["gaps"][0]["s"] >= 2.0


def test_router_gone_for_good_is_named(tmp_path: Path, swarm_procs: list, swarm_rounds: Watch) -> None:
    ep = listen()
    rt = router(ep)
    swarm_procs.append(rt)
    p = launch(
        swarm_procs,
        str(write(tmp_path, "lockstep", 100.0)),
        "--run-id",
        "zgone",
        "--connect",
        ep,
        "--no-record",
        "--router-window",
        "2",
    )
    swarm_rounds(ep, "zgone").wait(100)
    os.killpg(rt.pid, signal.SIGKILL)
    rt.wait()
    _, err = p.communicate(timeout=120)
    assert p.returncode == 1, err
    assert f"the Zenoh router at {ep} went away and was not back within 2 s" in err.decode()
    assert "agent host" not in err.decode()


def test_second_orchestrator_on_a_live_run_id_refuses(
    tmp_path: Path, swarm_procs: list, swarm_rounds: Watch
) -> None:
    ep = listen()
    swarm_procs.append(router(ep))
    scen = str(write(tmp_path, "realtime", 30.0))
    first = launch(swarm_procs, scen, "--run-id", "clash", "--connect", ep, "--no-record")
    swarm_rounds(ep, "clash").wait(10)
    r = dbmc(
        "launch", scen, "--run-id", "clash", "--connect", ep, "--no-record", "--no-progress", timeout=120
    )
    assert r.returncode == 2, r.stderr
    assert "run 'clash' is already live" in r.stderr and "another orchestrator (scenario 'crash'" in r.stderr
    assert "Traceback" not in r.stderr
    assert first.poll() is None  # the first run goes on


def test_dead_host_counts_up_to_its_death(tmp_path: Path, swarm_procs: list, swarm_rounds: Watch) -> None:
    ep, out = listen(), tmp_path / "h.mcap"
    p = launch(
        swarm_procs,
        str(write(tmp_path, "realtime", 5.0)),
        "--run-id",
        "hdead",
        "--listen",
        ep,
        "--record",
        str(out),
        "--rrd",
        str(tmp_path / "h.rrd"),
        "--json",
        "--on-host-failure",
        "stop",
    )
    swarm_rounds(ep, "hdead").wait(100)
    (host,) = spawned(p, "agent", "h1")
    host.send_signal(signal.SIGKILL)
    stdout, err = p.communicate(timeout=120)
    assert p.returncode == 1 and b"agent host h1" in err, err
    doc = json.loads(stdout)
    st = info(out)["states"]
    assert "h1" not in doc["hosts"]  # its stats never came
    # h1's states up to its death are published too: nothing recorded that was not published
    assert st["published"] >= st["recorded"] > 0
    assert st["lost"] == st["published"] - st["recorded"]


def test_router_restarted_realtime_goes_on_and_counts_the_gap(
    tmp_path: Path, swarm_procs: list, swarm_rounds: Watch
) -> None:
    ep, out = listen(), tmp_path / "q.mcap"
    rt = router(ep)
    swarm_procs.append(rt)
    p = launch(
        swarm_procs,
        str(write(tmp_path, "realtime", REALTIME_OUTAGE_RUN_S)),
        "--run-id",
        "qrt",
        "--connect",
        ep,
        "--record",
        str(out),
        "--rrd",
        str(tmp_path / "q.rrd"),
        "--json",
    )
    swarm_rounds(ep, "qrt").wait(150)
    swarm_procs.append(outage(rt, ep, OUTAGE_S))  # the outage the recording counts as its one gap
    stdout, err = p.communicate(timeout=300)
    assert p.returncode == 0, err or stdout  # with --json the error is in the report
    doc = json.loads(stdout)
    assert doc["summary"]["rounds"] == round(REALTIME_OUTAGE_RUN_S * 100)  # dt 0.01
    assert any(n.startswith(f"router {ep} away") for n in doc["notes"])
    s = info(out)
    st = s["states"]
    assert st["published"] == doc["published"] and st["lost"] == st["published"] - st["recorded"] >= 0
    assert len(s["recording"]["gaps"]) == 1


def test_recorder_optional_the_run_goes_on(tmp_path: Path, swarm_procs: list, swarm_rounds: Watch) -> None:
    code, stdout, err, _ = recorder_killed_run(
        tmp_path, swarm_procs, swarm_rounds, "ropt", 4.0, "--recorder-optional", "--json"
    )
    assert code == 0, err
    doc = json.loads(stdout)
    assert doc["summary"]["rounds"] == 400
    noted = [n for n in doc["notes"] if "was killed by SIGKILL" in n and "--recorder-optional" in n]
    assert noted, doc["notes"]


#: Rounds the swarm goes on while the recorder is stopped: past every queue
#: between the router and it (its 4096-sample channel and two socket buffers,
#: about 250 rounds of this swarm), so states are lost for sure, and more than
#: the recorder's far-ahead bound (``recorder.ingest.AHEAD``) beyond the last
#: round it had, so it must know to take the states that come after the cut.
STALL_ROUNDS = 1200


def stall_recorder(p: subprocess.Popen[bytes], rounds: Rounds) -> None:
    """SIGSTOP our recorder until the swarm is STALL_ROUNDS rounds on (the
    router cuts it off rather than hold the run), then SIGCONT."""
    (rec,) = spawned(p, "recorder")
    k = rounds.newest
    rec.send_signal(signal.SIGSTOP)
    try:
        rounds.wait(k + STALL_ROUNDS, timeout=30.0)
    finally:
        rec.send_signal(signal.SIGCONT)


def stalled_run(tmp: Path, procs: list, watch: Watch, run: str, *extra: str) -> tuple[int, dict, str, Path]:
    """A lockstep run whose recorder stalls at round 100: (exit code, --json, stderr, recording)."""
    ep, out = listen(), tmp / f"{run}.mcap"
    p = launch(
        procs,
        str(write(tmp, "lockstep", 20.0)),
        "--run-id",
        run,
        "--listen",
        ep,
        "--record",
        str(out),
        "--rrd",
        str(tmp / f"{run}.rrd"),
        "--json",
        *extra,
    )
    r = watch(ep, run)
    r.wait(100)
    stall_recorder(p, r)
    stdout, err = p.communicate(timeout=120)
    return p.returncode, json.loads(stdout), err.decode(), out


def check_recording_after_stall(out: Path, recorded: int, published: int) -> None:
    """The counts add up, and after the cut the recorder took states again:
    every node's last round is in, and every recorded state is the reference's."""
    s = info(out)
    st = s["states"]
    assert st["published"] == published == 30 * 2001 and st["recorded"] == recorded
    assert st["lost"] == published - recorded > 0 and st["rejected"] == {}  # no genuine state refused
    assert s["recording"]["finished"] and s["recording"]["reason"] == "done"
    prep = prepared(tomllib.loads((out.parent / "lockstep.toml").read_text()))
    x = recorded_states(out, prep.topo.n, prep.rounds)
    held = ~np.isnan(x)
    assert held.sum() == recorded and held[-1].all()
    np.testing.assert_array_equal(x[held], reference_feed(prep, out.stem).x[held])


def test_recorder_stalled_fails_the_run_with_the_states_lost(
    tmp_path: Path, swarm_procs: list, swarm_rounds: Watch
) -> None:
    code, doc, err, out = stalled_run(tmp_path, swarm_procs, swarm_rounds, "rstall")
    assert code == 1, err
    m = re.search(
        r"the recorder \(\S+\) finished with (\d+) of the (\d+) states published \((\d+) lost\); "
        r"its link to the router was cut at round \d+",
        err,
    )
    assert m, err
    recorded, published, lost = int(m[1]), int(m[2]), int(m[3])
    assert lost == published - recorded and doc["published"] == published
    assert doc["summary"]["rounds"] == 2000  # the run itself went on: the router cut the recorder off
    check_recording_after_stall(out, recorded, published)


def test_recorder_stalled_optional_notes_the_states_lost(
    tmp_path: Path, swarm_procs: list, swarm_rounds: Watch
) -> None:
    code, doc, err, out = stalled_run(tmp_path, swarm_procs, swarm_rounds, "rstallopt", "--recorder-optional")
    assert code == 0, err
    (note,) = [n for n in doc["notes"] if "--recorder-optional" in n]
    m = re.search(
        r"the recorder \(\S+\) holds (\d+) of the (\d+) states published \((\d+) lost\); "
        r"its link to the router was cut",
        note,
    )
    assert m, note
    recorded, published, lost = int(m[1]), int(m[2]), int(m[3])
    assert lost == published - recorded and doc["published"] == published
    check_recording_after_stall(out, recorded, published)


def test_a_lockstep_run_stuck_with_every_host_alive_fails_naming_the_host_behind(
    tmp_path: Path, swarm_procs: list, swarm_rounds: Watch
) -> None:
    """Host h1 SIGSTOPped at round 100: its link and token stay up until
    Zenoh's lease runs out (10 s), so it is not dead yet, and h0 waits for
    its states. With ``--stall-timeout 2`` the run fails as stuck within
    seconds, naming the host whose round is missing, instead of waiting."""
    ep = listen()
    scenario = str(write(tmp_path, "lockstep", 20.0))
    args = ["--run-id", "stuck", "--listen", ep, "--no-record", "--on-host-failure", "stop", "--json"]
    p = launch(swarm_procs, scenario, *args, "--stall-timeout", "2")
    r = swarm_rounds(ep, "stuck")
    r.wait(100, proc=p)
    (h1,) = spawned(p, "agent", "h1")
    h1.send_signal(signal.SIGSTOP)
    stopped = time.monotonic()
    try:
        stdout, err = p.communicate(timeout=120)
    finally:
        if h1.is_running():
            h1.send_signal(signal.SIGCONT)
    assert p.returncode == 1, err.decode()[-2000:]
    error = json.loads(stdout)["error"]
    assert "no round completed for" in error and "every agent host alive" in error, error
    assert "arrived from host(s) h1" in error and "--stall-timeout" in error, error
    assert time.monotonic() - stopped < 60
