"""The recorder's command-line options (``dbmc record``, ``python -m
recorder``; the writer, Foxglove and rerun ones shared with ``dbmc
replay``), and what they ask for: the rerun sinks, the output files checked
before connecting."""

from __future__ import annotations

import argparse
from pathlib import Path

import net
from dbmc.errors import DbmcError
from dbmc_io import files
from recorder.stream import Sinks
from recorder.viewer import has_display
from recorder.writer import WRITERS

#: Where ``--foxglove`` without a value serves: loopback, Foxglove's usual port.
FOXGLOVE_DEFAULT = "127.0.0.1:8765"


def add_arguments(p: argparse.ArgumentParser) -> None:
    net.add_connect_arguments(p)
    p.add_argument("--run", default="demo", help="run id to record (default demo)")
    p.add_argument("--out", type=Path, metavar="RUN.mcap", help="MCAP file (default out/<run>.mcap)")
    p.add_argument(
        "--part",
        type=int,
        default=0,
        metavar="N",
        help="this is the N-th continuation of a run's recording (the orchestrator's --restart-recorder)",
    )
    p.add_argument(
        "--hosts",
        metavar="H0,H1",
        help="record only these hosts' agents' states (and the run's control messages): one "
        "recorder per region, on its hosts' router; writes out/<run>.<H0+H1>.mcap, the region's "
        "part of the run's recording (docs/recorder.md)",
    )
    add_writer_argument(p)
    add_foxglove_argument(p)
    add_rerun_arguments(p)
    t = p.add_argument_group("timing")
    net.add_timeout_argument(t, "--config-timeout", 15.0, "the router and the run's config")
    t.add_argument(
        "--drain-timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="after ctrl/stop, wait this long for the last states (default 10)",
    )
    t.add_argument(
        "--idle-timeout",
        type=float,
        default=0.0,
        metavar="S",
        help="finish after this long without any message (default 0: never)",
    )
    t.add_argument(
        "--period",
        type=float,
        default=0.1,
        metavar="S",
        help="wall seconds between batches sent to rerun (default 0.1)",
    )
    t.add_argument(
        "--max-wait",
        type=float,
        default=0.3,
        metavar="S",
        help="send an incomplete round to rerun after this long (default 0.3)",
    )


def add_writer_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--writer",
        choices=WRITERS,
        help="MCAP writer: numpy, a round's states as records in one pass (the default); foxglove, "
        "foxglove-sdk's native one (the default with --foxglove, which serves what it logs); or mcap, "
        "the pure-Python mcap package's",
    )


def add_foxglove_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--foxglove",
        nargs="?",
        const=FOXGLOVE_DEFAULT,
        metavar="HOST:PORT",
        help=f"serve the run live to Foxglove over WebSocket (default {FOXGLOVE_DEFAULT} when given "
        "without HOST:PORT)",
    )


def foxglove_address(value: str) -> tuple[str, int]:
    """``HOST:PORT`` of ``--foxglove``, checked."""
    host, sep, port = value.rpartition(":")
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise DbmcError(f"--foxglove {value!r}: give HOST:PORT, e.g. {FOXGLOVE_DEFAULT}")
    return host, int(port)


def add_rerun_arguments(p: argparse.ArgumentParser) -> None:
    r = p.add_argument_group("rerun (default: --spawn with a display, else an .rrd beside the .mcap)")
    r.add_argument("--rrd", type=Path, metavar="PATH", help="write the rerun stream to this .rrd file")
    r.add_argument("--spawn", action="store_true", help="open the native rerun viewer")
    r.add_argument(
        "--connect-viewer",
        metavar="URL",
        help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    r.add_argument(
        "--serve-web", action="store_true", help="serve the web viewer on 127.0.0.1 (--web-port, --grpc-port)"
    )
    r.add_argument("--web-port", type=int, default=9090, help="web viewer HTTP port (default 9090)")
    r.add_argument("--grpc-port", type=int, default=9876, help="rerun gRPC port (default 9876)")
    r.add_argument("--no-rerun", action="store_true", help="no rerun stream at all, only the MCAP")
    p.add_argument("--force", action="store_true", help="replace output files that already exist")


def sinks_from(args: argparse.Namespace, default_rrd: Path | None) -> Sinks | None:
    """The rerun sinks the options ask for; the display-dependent default otherwise."""
    if args.no_rerun:
        return None
    s = Sinks(args.rrd, args.spawn, args.connect_viewer, args.serve_web, args.web_port, args.grpc_port)
    if s.spawn and not has_display():
        raise DbmcError(
            "--spawn needs a display (DISPLAY / WAYLAND_DISPLAY is not set); "
            "use --rrd PATH, --serve-web, or --connect-viewer URL instead"
        )
    if not s.any:
        if has_display():
            s.spawn = True
        else:
            s.rrd = default_rrd
    return s if s.any else None


def check_outputs(mcap: Path | None, sinks: Sinks | None, force: bool) -> None:
    """Refuse, before connecting, outputs that cannot be written or would
    replace a file without ``--force``."""
    if mcap is not None:
        files.check_output(mcap, "--out", force)
    if sinks is not None and sinks.rrd is not None:
        files.check_output(sinks.rrd, "--rrd", force)
