"""``dbmc replay``: re-stream a recording to rerun, optionally republish it on Zenoh."""

from __future__ import annotations

import argparse
from typing import Any

from recorder import replay


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "replay",
        help="re-stream a recording to rerun (file, viewer, web), optionally republish it on Zenoh",
        description="Replay RUN.mcap at the recorded pace × --speed (or --fast) into rerun; with "
        "--republish RUN_ID publish its states on Zenoh under a new run id, as if live.",
    )
    replay.add_arguments(p)
    return p


def run(args: argparse.Namespace) -> int:
    return replay.replay(args)
