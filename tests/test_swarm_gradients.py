"""The self-healing gradients (``dbmc.gradients``) in a real lockstep swarm
(processes, loopback): 3 hosts, link delay 2, host h1 SIGKILLed mid-run and
brought back (``--restart-hosts``). The recording holds every state
published, and ``dbmc simulate --replay-faults`` of it gives the swarm's
arrays to 1e-12 (and its value changes per node per second): the hosts
step the simulator's rule, auxiliary state and ages included."""

from __future__ import annotations

import json
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

import net
from tests.helpers import HOST_DEATH, Rounds, assert_same_run, dbmc, finish, info, launch, spawned

pytestmark = pytest.mark.swarm

RUN = "gradients"
#: HOST_DEATH (30 agents) with delay 2, 12,000 rounds: the rejoin (seconds) comes well before the
#: last round. Not held (``helpers.hold``: a held run's digests come twice); at 6,000 rounds a bis
#: swarm once ended before its restarted host was back (fresh-clone CI, 2026-12-18).
SCENARIO = (
    HOST_DEATH.replace("duration = 25.0", "duration = 120.0")
    .replace('"death"', f'"{RUN}"')
    .replace("delay = 1", "delay = 2")
)


@pytest.mark.parametrize("kind", ["abf", "crf", "bis", "flex"])
def test_a_gradient_swarm_with_a_host_killed_and_rejoined_equals_the_simulator(
    kind: str, tmp_path: Path, swarm_procs: list[subprocess.Popen[bytes]]
) -> None:
    sc = tmp_path / f"{kind}.toml"
    sc.write_text(SCENARIO.replace('kind = "ppt"\nTs = 0.5', f'kind = "{kind}"'))
    npz, mcap, replay = tmp_path / "swarm.npz", tmp_path / "run.mcap", tmp_path / "replay.npz"
    endpoint = f"tcp/127.0.0.1:{net.free_port()}"
    proc = launch(
        swarm_procs, str(sc), "--procs", "3", "--json", "--listen", endpoint, "--restart-hosts",
        "--out", str(npz), "--record", str(mcap),
    )  # fmt: skip
    with Rounds(endpoint, RUN) as rounds:
        rounds.wait(200, proc=proc)
    victim = next(iter(spawned(proc, "agent", "h1")))
    victim.send_signal(signal.SIGKILL)
    code, out, err = finish(proc)
    assert out, f"dbmc launch exited {code} without a report: {err}"
    doc = json.loads(out)
    assert doc["reason"] == "done" and code == 0, doc["error"] or err
    (failure,) = doc["host_failures"]
    assert failure["rejoin"]["round"] > failure["kill_round"]
    assert doc["summary"]["protocol"]["kind"] == kind
    sim = dbmc(
        "simulate", str(sc), "--replay-faults", str(mcap), "--out", str(replay), "--no-progress", "--json",
        timeout=300,
    )  # fmt: skip
    assert sim.returncode == 0, sim.stderr
    # The smoothness figure too, followed from the hosts' digests (a rejoined host's included).
    assert doc["summary"]["changes_per_node_s"] == pytest.approx(json.loads(sim.stdout)["changes_per_node_s"])
    got, want = np.load(npz), np.load(replay)
    assert_same_run(got, want)
    assert not np.isnan(got["rec_x"][-1]).any()  # every agent is back
    shown = info(mcap)
    assert shown["states"]["lost"] == 0 and shown["states"]["missing"] == 0
    assert shown["states"]["recorded"] == doc["published"]
