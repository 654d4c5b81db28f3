"""``dbmc record``: record a run to MCAP and stream it to rerun (``python -m recorder``)."""

from __future__ import annotations

import argparse
from typing import Any

from recorder import options, record


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "record",
        help="record a run (MCAP) and stream its error curves to rerun",
        description="Subscribe to dbmc/<run>/**, write every message to an MCAP file and stream the "
        "errors to rerun (an .rrd by default without a display). Finishes on ctrl/stop, SIGINT or SIGTERM.",
    )
    options.add_arguments(p)
    return p


def run(args: argparse.Namespace) -> int:
    return record.record(args)
