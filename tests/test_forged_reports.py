"""Forged host reports on an unsecured run: digests and stats from a session
that does not hold the host's slice are dropped and counted, never believed."""

from __future__ import annotations

import contextlib
import json
import subprocess
from pathlib import Path

import pytest
import zenoh

import net
from dbmc import keys
from dbmc.messages import Digest, HostStats
from tests.helpers import LINE, Rounds, finish, launch, write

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
        tmp_path / "fr.toml", LINE, name="fr", n=12, protocol='kind = "ppt"\nTs = 0.5',
        links="delay = 1", duration=2.0, dt=0.01, timeline="",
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
