"""The paper's scenario files, `dbmc figures` and `dbmc sweep` (reference runner)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from dbmc import scenario
from dbmc_io import scenario_args
from experiments.figures import SCENARIOS
from tests.helpers import dbmc

FILES = sorted(SCENARIOS.glob("*.toml"))


def test_every_experiment_of_the_paper_has_a_scenario() -> None:
    names = {f.stem for f in FILES}
    assert {"ppt-rgg", "ppt-rgg-d22", "ppt-line50", "ppt-line100", "source-change"} <= names
    assert len([n for n in names if n.startswith("pt-")]) == 4
    assert len([n for n in names if n.startswith("nominal-")]) == 4


@pytest.mark.parametrize("path", FILES, ids=[f.stem for f in FILES])
def test_scenario_loads_validates_and_states_its_graph(path: Path) -> None:
    sc = scenario.from_dict(scenario.parse_toml(path.read_text(), str(path)))
    assert sc.name == path.stem
    assert sc.run.run_id == path.stem
    p = scenario.prepare(sc, scenario_args.graph_of(sc, path.parent))
    stated = re.search(r"D\(G\) = (\d+)", sc.description)
    if stated:
        assert p.truth.diameter == int(stated.group(1))
    if sc.graph.kind == "line":
        assert p.truth.diameter == sc.graph.n


def test_rgg_d22_is_in_the_papers_diameter_range() -> None:
    path = SCENARIOS / "ppt-rgg-d22.toml"
    sc = scenario.from_dict(scenario.parse_toml(path.read_text(), str(path)))
    assert 20 <= scenario.prepare(sc, scenario_args.graph_of(sc, None)).truth.diameter <= 23


@pytest.mark.swarm
def test_figures_writes_a_png_per_scenario_and_the_report(tmp_path: Path) -> None:
    only = ["ppt-rgg", "pt-T4-h20-g10", "source-change"]
    r = dbmc(
        "figures",
        "--out",
        str(tmp_path),
        *[a for o in only for a in ("--only", o)],
        "--set",
        "run.duration=760",
        "--no-progress",
    )
    assert r.returncode == 0, r.stdout + r.stderr
    for o in only:
        assert (tmp_path / f"{o}.png").read_bytes()[:4] == b"\x89PNG"
    rep = json.loads((tmp_path / "report.json").read_text())
    rows = {row["scenario"]: row for row in rep["scenarios"]}
    assert rows["ppt-rgg"]["settle_bound"] == (rows["ppt-rgg"]["diameter"] - 1) * 4.0
    assert rows["ppt-rgg"]["settle_time"] <= rows["ppt-rgg"]["settle_bound"]
    assert rows["pt-T4-h20-g10"]["settle_bound"] == 4.0
    assert all(row["checks_failed"] == 0 for row in rows.values())
    md = (tmp_path / "report.md").read_text()
    assert "| [ppt-rgg](ppt-rgg.png) | ok | 500 |" in md


@pytest.mark.swarm
def test_a_failing_scenario_is_reported_and_the_rest_go_on(tmp_path: Path) -> None:
    folder = tmp_path / "sc"
    folder.mkdir()
    (folder / "good.toml").write_text('[graph]\nkind = "line"\nn = 5\n[run]\nduration = 30.0\n')
    (folder / "bad.toml").write_text('[graph]\nkind = "line"\nn = 5\nwobble = 1\n')
    r = dbmc("figures", "--out", str(tmp_path / "out"), "--scenarios", str(folder), "--no-progress")
    assert r.returncode == 1
    assert "1 of 2 scenarios" in r.stdout and "graph.wobble is unknown" in r.stdout
    rows = json.loads((tmp_path / "out" / "report.json").read_text())["scenarios"]
    assert {row["scenario"]: row["status"] for row in rows} == {"bad": "error", "good": "ok"}


@pytest.mark.swarm
def test_sweep_table_plot_and_bound(tmp_path: Path) -> None:
    r = dbmc(
        "sweep",
        str(SCENARIOS / "ppt-line50.toml"),
        "--vary",
        "protocol.Ts=1,2",
        "--seeds",
        "2",
        "--set",
        "run.duration=120",
        "--out",
        str(tmp_path),
        "--no-progress",
    )
    assert r.returncode == 0, r.stderr
    data = json.loads((tmp_path / "sweep.json").read_text())
    assert [(row["value"], row["seed"]) for row in data["runs"]] == [("1", 0), ("1", 1), ("2", 0), ("2", 1)]
    for row in data["runs"]:
        assert row["settle_bound"] == 49 * float(row["value"])
        assert row["settle_time"] <= row["settle_bound"]
    assert (tmp_path / "sweep.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.swarm
def test_sweep_rejects_a_bad_key_before_running() -> None:
    r = dbmc("sweep", "--vary", "protocol.nope=1,2", "--no-progress")
    assert r.returncode == 2 and "protocol.nope is unknown" in r.stderr


@pytest.mark.swarm
def test_sweep_names_each_failed_run_and_its_checks(tmp_path: Path) -> None:
    # PT with h = 2 is exact at T̄ only with a small Δ (docs/scenarios.md, "Discretisation
    # and PT"): Δ = 0.05 on a 40-node graph misses it, Δ = 0.001 does not.
    sc = tmp_path / "pt.toml"
    sc.write_text(
        '[graph]\nkind = "rgg"\nn = 40\nseed = 3\nwidth = 1.0\nheight = 1.0\nradius = 0.3\n'
        '[protocol]\nkind = "pt"\nTbar = 1.0\nh = 2\ngamma = 1.0\n[run]\nduration = 1.5\n'
    )
    r = dbmc("sweep", str(sc), "--vary", "run.dt=0.001,0.05", "--seeds", "2", "--jobs", "2", "--no-progress")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "2 of 4 runs failed a check:" in r.stdout
    assert "run.dt=0.05 seed +0: PT exact at Tbar" in r.stdout
    assert "run.dt=0.05 seed +1: PT exact at Tbar" in r.stdout
    assert "run.dt=0.001 seed" not in r.stdout


def test_sweep_gives_the_bound_and_band_of_different_graphs_as_a_range() -> None:
    from dbmc_cli import sweep
    from experiments.sweep import aggregate

    run = {"value": "0", "settle_time": 12.0, "steady_max_abs_error": 1e-14, "checks_failed": 0}
    rows = [{**run, "settle_bound": 52.0, "band": 0.013}, {**run, "settle_bound": 88.0, "band": 0.022}]
    (agg,) = aggregate(["0"], rows)
    assert agg["settle_bound"] == (52.0, 88.0) and agg["band"] == (0.013, 0.022)
    assert sweep._f(agg["settle_bound"]) == "52-88" and sweep._f((4.0, 4.0)) == "4"
