"""``dbmc info``: what a recording holds, and the theorem checks on it.

The run is rebuilt from the recording alone: the scenario from the config,
the graph from ``recorder/topology`` (else from the scenario), prepared with
``dbmc.scenario``; the recorded run, round by round, goes through
``dbmc.trajectory.Trajectory`` and ``dbmc.summary`` — the very
checks ``dbmc simulate`` makes.

Two ways to get the rounds, with the same result where both apply:

- fast (the default, ``load``): a finished file's summary section and
  metadata give the counts, ``recorder/rounds`` each round's count and max
  and min of x − x* (the recorder accumulated them over the very states it
  wrote, whenever they came). It applies when every round 0..K has n
  states, each with its truth, and round 0's max |x| is the scenario's
  x(0)'s. Otherwise, and with ``verify``, every state is decoded:
- verify: the recorded states themselves, assembled into rounds by
  ``dbmc.rounds.RoundAssembler``: a node whose state of a round is missing
  keeps its previous one (its x(0) from the scenario before any).

The faults are those the recording announced (``recorded_faults``), so the
segments, their recovery times and the NaN of killed nodes are the run's; a
run with faults always takes the verify path (the recorder's per-round
extremes do not know which nodes a fault segment counts).
"""

from __future__ import annotations

import dataclasses
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from dbmc import faults, scenario, summary
from dbmc.errors import DbmcError
from dbmc.faults import FaultSpec, PublishPlan
from dbmc.perturb import Perturbation
from dbmc.result import Result
from dbmc.rounds import RoundAssembler
from dbmc.trajectory import Trajectory
from recorder import graph as graph_mod
from recorder import reader
from recorder.reader import Recording


def recorded_faults(rec: Recording) -> list[FaultSpec]:
    """The faults announced in a recording (``event/<kind>`` with a fault:
    scheduled ones as they took effect, and the crash and kill of a host that
    died), each once, in recording order."""
    specs, seen = [], set()
    for o in rec.others:
        if not (o.rel.startswith("event/") and isinstance(o.obj, dict) and "fault" in o.obj):
            continue
        key = json.dumps([o.obj.get("round"), o.obj["fault"]], sort_keys=True)
        if key not in seen:
            seen.add(key)
            specs.append(faults.from_entry(f"{rec.path}: {o.rel}", o.obj["fault"]))
    return specs


def with_faults(p: scenario.Prepared, specs: list[FaultSpec]) -> scenario.Prepared:
    """``p`` with ``specs`` as its fault timeline (its other timeline entries kept)."""
    sc = p.scenario
    timeline = [e for e in sc.timeline if e.fault is None] + [scenario.EventSpec(f.t, fault=f) for f in specs]
    return scenario.prepare(dataclasses.replace(sc, timeline=timeline), p.graph)


def prepared(rec: Recording) -> scenario.Prepared:
    try:
        sc = scenario.from_dict(rec.describe.scenario)
        topology = rec.topology if rec.topology is not None else graph_mod.to_message(rec.describe)
        g = graph_mod.from_message(topology)
        p = scenario.prepare(sc, g)
    except (DbmcError, KeyError, TypeError) as exc:
        raise DbmcError(f"{rec.path}: cannot rebuild the run from the recording ({exc})") from None
    if list(p.topo.ids) != rec.ids:
        raise DbmcError(f"{rec.path}: the recorded graph does not match the recorded config")
    # The faults as the run announced them (a dead host's included), not as planned.
    specs = recorded_faults(rec)
    return with_faults(p, specs) if specs or p.faults else p


def trajectory(rec: Recording, p: scenario.Prepared) -> tuple[Result | None, dict[str, int]]:
    """The recorded states as a Result (None without any state), and how complete they were."""
    n = p.topo.n
    if not len(rec.round):
        return None, {"rounds_recorded": 0, "missing": 0, "duplicates": 0}
    order = np.lexsort((rec.index, rec.round))
    k_all, i_all, x_all = rec.round[order], rec.index[order], rec.x[order]
    last = int(min(k_all[-1], p.rounds))
    traj = _trajectory(p, last)
    counted = int(np.searchsorted(k_all, last, side="right"))
    plan = PublishPlan(p.faults, n, last) if p.faults else None
    rounds = RoundAssembler(n, initial=p.x0, fill_gaps=True, plan=plan)
    if counted:
        rounds.add_many(i_all[:counted], k_all[:counted], x_all[:counted], 0.0)
    for row in rounds.pop(0.0, everything=True, through=last):
        traj.add(row.round, row.x)
    unique = len(np.unique(k_all[:counted] * n + i_all[:counted]))
    return traj.result(), {
        "rounds_recorded": last + 1,
        # Against what was published: killed and frozen nodes send nothing.
        "missing": (sum(plan.count(k) for k in range(last + 1)) if plan else (last + 1) * n) - unique,
        "duplicates": counted - unique,
    }


def from_rounds(rec: Recording, p: scenario.Prepared) -> tuple[Result | None, dict[str, int]] | str:
    """The run as a Result from the recorder's per-round counts and extremes
    (``recorder/rounds``), without the states; or why they cannot stand in
    for them (then decode the states)."""
    r, n = rec.rounds, p.topo.n
    if r is None:
        return "no recorder/rounds (an unfinished or older recording)"
    if p.faults:
        return "the run has faults (their segments are counted from the states)"
    count = np.asarray(r["count"], dtype=np.int64)
    last = len(count) - 1
    if last < 0:
        return "no states"
    if last > p.rounds:
        return "states of rounds past the planned ones"
    if np.any(count != n):
        return "some rounds lack states or have duplicates"
    if any(v is None for v in r["max_e"]) or any(v is None for v in r["min_e"]):
        return "states recorded before their truth"
    if r["x_abs_max"][0] != float(np.max(np.abs(p.x0))):
        return "round 0 is not the scenario's x(0)"
    traj = _trajectory(p, last)
    for k in range(last + 1):
        traj.add_extremes(k, r["max_e"][k], r["min_e"][k], p.x0 if k == 0 else None)
    res = replace(traj.result(), rec_rounds=np.zeros(0, np.int64), rec_x=np.zeros((0, n)))
    return res, {"rounds_recorded": last + 1, "missing": 0, "duplicates": 0}


def _trajectory(p: scenario.Prepared, last: int) -> Trajectory:
    sc = p.scenario
    spec = sc.perturbation
    bounds = Perturbation(spec, p.topo.weight, p.topo.link_keys if spec.active else p.topo.weight).bounds
    return Trajectory(
        p.topo,
        p.gain,
        sc.run.dt,
        p.truth.sources,
        last,
        p.events,
        sc.run.record_budget_mb * 1e6,
        bounds,
        p.faults,
        lag=p.links.d_max,
    )


def load(path: Path, verify: bool = False, progress: bool = False) -> dict[str, Any]:
    """``summarize`` of the recording at ``path``: fast from its summary and
    per-round counts where they are complete, else (and with ``verify``, or
    continuation files beside it: ``reader.read_set``) from every state;
    ``progress``: a progress bar on a long pass."""
    if reader.has_continuation(path):
        return summarize(reader.read_set(path, progress=progress))
    if not verify:
        rec = reader.read_summary(path)
        if rec is not None:
            p = prepared(rec)
            got = from_rounds(rec, p)
            if not isinstance(got, str):
                return summarize(rec, p, got)
            print(f"info: {got}; decoding every state", file=sys.stderr)
    rec = reader.read(path, progress=progress)
    return summarize(rec)


def summarize(
    rec: Recording,
    p: scenario.Prepared | None = None,
    run: tuple[Result | None, dict[str, int]] | None = None,
) -> dict[str, Any]:
    """Everything ``dbmc info`` shows. The run's content is at the top level;
    what belongs to this file (path, run id, wall times, stream lag) is under
    ``recording``, so a replay's recording has the same top level. ``run``:
    the Result and completeness when they come from elsewhere than the
    states (``from_rounds``)."""
    p = p or prepared(rec)
    res, completeness = run or trajectory(rec, p)
    counts = rec.counts or {}
    stop = next((o.obj for o in reversed(rec.others) if o.rel == "ctrl/stop"), None)
    published = counts.get("published", None if stop is None else stop.get("published"))
    # Rejected by the recorder: its counts (every one), else the channel (capped);
    # recorder/malformed is the channel's name in recordings made before it.
    kept = int(rec.channels.get("recorder/rejected", 0)) + int(rec.channels.get("recorder/malformed", 0))
    malformed = int(counts.get("malformed", kept))
    if rec.decoded:
        states = len(rec.round)
        state_channels = len(np.unique(rec.index))
        log_ns = rec.log_ns
        wall = float((log_ns.max() - log_ns.min()) / 1e9) if len(log_ns) else 0.0
    else:
        states = int(rec.channels.get("state/*", 0))
        state_channels = int(rec.state_channels or 0)
        span = counts.get("state_log_ns")
        wall = (span[1] - span[0]) / 1e9 if span else 0.0
    out: dict[str, Any] = {
        "scenario": p.scenario.name,
        "protocol": p.gain.params(),
        "clock": p.scenario.run.clock,
        "n": p.topo.n,
        "edges": p.topo.n_edges,
        "dt": p.scenario.run.dt,
        "rounds_planned": p.rounds,
        "duration_planned": p.rounds * p.scenario.run.dt,
        "channels": dict(sorted(rec.channels.items())),
        "state_channels": state_channels,
        "states": {
            "published": published,
            "recorded": states,
            "malformed": malformed,
            "rejected": dict(counts.get("rejected", {})),
            "lost": None if not isinstance(published, int) else max(0, published - states),
            **completeness,
        },
    }
    if res is not None:
        out.update(summary.summary(p, res))
    out["recording"] = {
        "path": str(rec.path),
        "parts": [str(rec.path), *rec.parts[1:]],
        "gaps": rec.gaps,
        "run": rec.run,
        "finished": rec.finished,
        "problem": rec.problem,
        "reason": counts.get("reason"),
        "library": rec.library,
        "started": rec.meta.get("started"),
        "wall_duration_s": wall,
        "rerun_lag_max_s": counts.get("rerun_lag_max_s"),
        "file_bytes": rec.path.stat().st_size,
        "bytes_per_state": rec.path.stat().st_size / states if states else None,
    }
    return out
