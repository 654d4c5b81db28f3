"""The paper's scenarios on a real swarm (`dbmc figures --runner swarm`) at
reduced duration: they pass their checks, and the report's numbers are the
ones the core computes from the recorded MCAP (`dbmc info --json`)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from tests.helpers import dbmc

pytestmark = pytest.mark.swarm

#: scenario -> overrides that shorten it but keep its theorem's bound in reach.
CASES = {
    "ppt-rgg": ["protocol.Ts=1.0", "run.duration=14.0"],  # (D(G)-1)·Ts = 13 s
    "pt-T4-h20-g10": ["run.duration=4.5"],
    "nominal-eta20-w10": ["run.duration=25.0"],  # settles into the envelope by ~18 s,
}
SAME = [
    "n",
    "edges",
    "diameter",
    "zeta",
    "gain_window",
    "e_max0",
    "settle_time",
    "settle_bound",
    "band",
    "final_max_abs_error",
    "u_inf",
    "segments",
    "checks",
    "checks_failed",
]


@pytest.mark.parametrize("name", list(CASES))
def test_scenario_on_the_swarm_matches_its_recording(tmp_path: Path, name: str) -> None:
    sets = [a for kv in CASES[name] for a in ("--set", kv)]
    sets += ["--set", f"run.run_id={name}-{os.getpid()}"]
    r = dbmc("figures", "--runner", "swarm", "--only", name, *sets, "--out", str(tmp_path), "--no-progress")
    assert r.returncode == 0, r.stdout + r.stderr
    row = json.loads((tmp_path / "report.json").read_text())["scenarios"][0]
    assert row["status"] == "ok" and row["checks_failed"] == 0
    assert any(c["passed"] is True for c in row["checks"])
    info = dbmc("info", "--json", str(tmp_path / f"{name}.mcap"))
    assert info.returncode == 0, info.stderr
    recorded = json.loads(info.stdout)
    assert recorded["recording"]["finished"] is True
    for key in SAME:
        assert row[key] == recorded[key], key
