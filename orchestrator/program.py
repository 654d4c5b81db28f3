"""The orchestrator's program: ``python -m orchestrator`` and ``dbmc launch``.

    python -m orchestrator scenarios/x.toml --procs 4

1. Parse the scenario options (``dbmc_io.scenario_args``) and the swarm
   options (``add_arguments``); load and prepare the scenario.
2. Run the swarm (``orchestrator.swarm.Swarm``), SIGTERM treated as Ctrl-C,
   with a progress bar of the rounds assembled.
3. Summarise what the agents published (``dbmc.summary``) and print it as one
   JSON document (``dbmc launch`` prints the same as tables).

Exit status: 0 done and every check passed, 1 a check failed or the run
failed, 130 interrupted, 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path
from typing import Any

from tqdm import tqdm

import net
from dbmc import summary, topology
from dbmc.errors import DbmcError
from dbmc.scenario import Prepared
from dbmc_io import layout, scenario_args
from orchestrator import regions
from orchestrator.stall_watch import STALL_ROUNDS, STALL_TIMEOUT_S
from orchestrator.swarm import Options, Outcome, Swarm


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The swarm's options (``dbmc launch`` adds its file outputs)."""
    s = p.add_argument_group("swarm")
    s.add_argument(
        "--procs", type=int, metavar="P", help="agent-host processes (run.procs; default 0 = one per core)"
    )
    net.add_connect_arguments(s, embedded=True)
    s.add_argument("--run-id", help="run id, the key prefix dbmc/<run>/ (run.run_id)")
    s.add_argument("--clock", choices=("lockstep", "realtime"), help="run.clock")
    s.add_argument("--speed", type=float, help="realtime: sim seconds per wall second (run.speed)")
    net.add_timeout_argument(s, "--startup-timeout", 60.0, "the recorder and for every agent's token")
    net.add_timeout_argument(
        s,
        "--stall-timeout",
        STALL_TIMEOUT_S,
        f"a lockstep round (or {STALL_ROUNDS} times the slowest so far), every host alive, "
        "before the run fails as stuck",
    )
    s.add_argument(
        "--external-hosts",
        action="store_true",
        help="start no agent hosts; wait for hosts h0..h<P-1> started elsewhere (docker-compose)",
    )
    s.add_argument(
        "--on-host-failure",
        choices=("continue", "stop"),
        default="continue",
        help="an agent host dies during the run: continue (its agents crash and are killed, "
        "announced as fault events; default) or stop (the run fails, with a partial summary)",
    )
    s.add_argument(
        "--restart-hosts",
        action="store_true",
        help="a host started here that died is started again (dbmc agent --rejoin) once its agents' "
        "kill took effect: they restart at a round the orchestrator announces (event/restart); "
        "lockstep, --on-host-failure continue",
    )
    s.add_argument("--band", type=float, help="settle band for max |e| (default: the theorem's)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    r = p.add_argument_group("recorder (passed through to python -m recorder)")
    r.add_argument(
        "--record", type=Path, metavar="PATH.mcap", help="MCAP file of the run (default out/<run>.mcap)"
    )
    r.add_argument("--no-record", action="store_true", help="start no recorder")
    r.add_argument(
        "--external-recorder",
        action="store_true",
        help="start no recorder; wait for one started elsewhere (its token) before starting the agents",
    )
    r.add_argument(
        "--recorder-optional",
        action="store_true",
        help="a recorder lost during the run (or losing states) does not fail the run",
    )
    r.add_argument(
        "--restart-recorder",
        action="store_true",
        help="a recorder lost during the run is replaced by one writing RUN.1.mcap, RUN.2.mcap, ...",
    )
    r.add_argument(
        "--recorders",
        choices=regions.RECORDERS,
        default="one",
        help="one recorder for the run (default), or one per router (--region): each takes its "
        "hosts' states on their router and writes RUN.<hosts>.mcap, the set read as one run",
    )
    r.add_argument(
        "--region",
        type=regions.parse_region,
        action="append",
        default=[],
        metavar="ENDPOINT=H0,H1",
        help="with --recorders per-router: hosts H0,H1 join the router at ENDPOINT (once per "
        "router; hosts named in none are on the orchestrator's router)",
    )
    r.add_argument("--rrd", type=Path, metavar="PATH", help="recorder: write the rerun stream to PATH")
    r.add_argument("--spawn", action="store_true", help="recorder: open the native rerun viewer")
    r.add_argument("--connect-viewer", metavar="URL", help="recorder: stream to a running rerun viewer")
    r.add_argument("--serve-web", action="store_true", help="recorder: serve the rerun web viewer")
    # Checked by the recorder (and before the run by dbmc launch): the
    # orchestrator passes them on without importing the recorder.
    r.add_argument(
        "--writer",
        metavar="NAME",
        help="recorder: MCAP writer, numpy (default; foxglove with --foxglove), foxglove or mcap",
    )
    r.add_argument(
        "--foxglove",
        nargs="?",
        const="",
        metavar="HOST:PORT",
        help="recorder: serve the run live to Foxglove (default address: the recorder's, 127.0.0.1:8765)",
    )
    r.add_argument(
        "--force", action="store_true", help="replace existing output files (--out, --plot, --record, --rrd)"
    )


def recorder_command(args: argparse.Namespace) -> list[str]:
    out: list[str] = []
    if args.rrd:
        out += ["--rrd", str(args.rrd)]
    if args.spawn:
        out.append("--spawn")
    if args.connect_viewer:
        out += ["--connect-viewer", args.connect_viewer]
    if args.serve_web:
        out.append("--serve-web")
    if args.writer:
        out += ["--writer", args.writer]
    if args.foxglove is not None:
        out += ["--foxglove", args.foxglove] if args.foxglove else ["--foxglove"]
    if args.force:
        out.append("--force")
    return out


def record_path(args: argparse.Namespace, run_id: str) -> Path | None:
    """The recording our recorder writes (None: no recorder of ours)."""
    if args.no_record or args.external_recorder:
        return None
    return args.record or Path("out") / f"{run_id}.mcap"


def load(args: argparse.Namespace) -> Prepared:
    """The scenario of the command line, ``--speed`` included."""
    if args.speed is not None:
        args.set.append(f"run.speed={args.speed!r}")
    p = scenario_args.load(args, swarm=True)
    if args.restart_hosts:
        if args.on_host_failure != "continue":
            raise DbmcError("--restart-hosts brings dead hosts back: it needs --on-host-failure continue")
        if args.external_hosts:
            raise DbmcError(
                "--restart-hosts restarts the hosts dbmc launch started; with --external-hosts start "
                "dbmc agent --host H --rejoin yourself"
            )
    if args.region and args.recorders != "per-router":
        raise DbmcError("--region says which router each host joins, for --recorders per-router: add it")
    viewers = {"--spawn": args.spawn, "--serve-web": args.serve_web, "--connect-viewer": args.connect_viewer}
    live = [o for o, on in {**viewers, "--foxglove": args.foxglove is not None}.items() if on]
    if args.region and live:
        raise DbmcError(
            f"{live[0]} with --recorders per-router: each region's recorder sees its hosts' states "
            f"only, so there is no live view of the whole run; give --rrd PATH (one per region), "
            f"or dbmc replay the set afterwards"
        )
    if record_path(args, p.scenario.run.run_id) is not None:
        _check_recording(args, p)
    return p


def _hosts(p: Prepared) -> list[str]:
    return [f"h{i}" for i in range(max(1, min(scenario_args.procs_of(p.scenario), p.topo.n)))]


def _check_recording(args: argparse.Namespace, p: Prepared) -> None:
    """Each file our recorders write within the channels an MCAP file holds
    (``dbmc_io.layout.check_state_channels``), before anything starts."""
    hosts = _hosts(p)
    parts = regions.regions(args.region, hosts)
    if not parts:
        layout.check_state_channels(p.topo.n, "the recording")
        return
    split = topology.split_hosts(p.topo, len(hosts))
    for r in parts:
        layout.check_state_channels(sum(len(split[h]) for h in r.hosts), f"the recording of region {r.name}")


def launch(args: argparse.Namespace, p: Prepared) -> tuple[Outcome, Path | None]:
    """Run the swarm; the outcome and the recording's path (None: no recorder of ours)."""
    sc = p.scenario
    run_id = sc.run.run_id
    record = record_path(args, run_id)
    opts = Options(
        run=run_id,
        procs=scenario_args.procs_of(sc),
        connect=args.connect,
        listen=args.listen,
        secure=args.secure,
        startup_timeout=args.startup_timeout,
        stall_timeout=args.stall_timeout,
        external_hosts=args.external_hosts,
        record=record,
        recorder_args=recorder_command(args),
        external_recorder=args.external_recorder,
        recorder_optional=args.recorder_optional,
        restart_recorder=args.restart_recorder,
        regions=regions.regions(args.region, _hosts(p)),
        router_window=net.ROUTER_WINDOW_S if args.router_window is None else args.router_window,
        on_host_failure=args.on_host_failure,
        restart_hosts=args.restart_hosts,
        # dbmc launch's --out and --plot (python -m orchestrator has neither: its JSON needs no states).
        states=getattr(args, "out", None) is not None or getattr(args, "plot", None) is not None,
    )
    opts.band = args.band  # the trajectory measures the settle time into it as the rounds come
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        with tqdm(
            total=p.rounds + 1,
            unit="round",
            desc=f"launch {run_id}",
            disable=args.no_progress or None,
            leave=False,
        ) as bar:

            def progress(done: int, total: int) -> None:
                bar.update(done - bar.n)
                bar.set_postfix_str(f"t={done * sc.run.dt:.2f}s", refresh=False)

            opts.progress = progress
            outcome = Swarm(p, opts).run()
    finally:
        signal.signal(signal.SIGTERM, previous)
    return outcome, record


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def run_summary(args: argparse.Namespace, p: Prepared, out: Outcome) -> dict[str, Any] | None:
    return summary.summary(p, out.result, args.band) if out.result is not None else None


def document(out: Outcome, s: dict[str, Any] | None) -> dict[str, Any]:
    """The run as one JSON document (``--json``)."""
    return {
        "reason": out.reason,
        "error": out.error,
        "endpoint": out.endpoint,
        "wall_s": out.wall_s,
        "run_s": out.run_s,
        "startup_s": out.startup_s,
        "hosts": out.hosts,
        "collector": out.collector,
        "recorder": out.recorder,
        "published": out.published,
        "recordings": out.recordings,
        "notes": out.notes,
        "host_failures": out.host_failures,
        "summary": s,
    }


def exit_code(prog: str, out: Outcome, s: dict[str, Any] | None) -> int:
    """The exit status, with a line on stderr for an interrupted or failed run."""
    if out.reason == "interrupted":
        print(f"{prog}: interrupted; every process was stopped", file=sys.stderr)
        return 130
    if out.reason == "failed":
        print(f"{prog}: error: {out.error}", file=sys.stderr)
        return 1
    return 1 if s is not None and s["checks_failed"] else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m orchestrator", description=__doc__.split("\n\n")[0])
    scenario_args.add_scenario_arguments(p)
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        prepared = load(args)
        out, _ = launch(args, prepared)
    except DbmcError as exc:
        print(f"orchestrator: error: {exc}", file=sys.stderr)
        return 2
    s = run_summary(args, prepared, out)
    print(json.dumps(document(out, s), indent=2))
    return exit_code("orchestrator", out, s)
