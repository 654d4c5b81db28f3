"""``dbmc agent``: one agent host (what ``dbmc launch`` spawns; ``python -m agent`` alike)."""

from __future__ import annotations

import argparse
from typing import Any

from agent import host, options


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "agent",
        help="run one agent host of a swarm (normally spawned by dbmc launch)",
        description="Join a Zenoh router, fetch this host's slice of the run config from the "
        "orchestrator, and run its agents until the run ends.",
    )
    options.add_arguments(p)
    return p


def run(args: argparse.Namespace) -> int:
    return host.run(args)
