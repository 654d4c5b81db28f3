"""``dbmc view``: open the rerun viewer on a recording (.mcap, converted on the fly) or an .rrd."""

from __future__ import annotations

import argparse
from typing import Any

from recorder import view


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "view",
        help="open the rerun viewer on RUN.mcap or RUN.rrd",
        description="Open the native rerun viewer (needs a display) or, with --serve-web, the web "
        "viewer on 127.0.0.1 on a recording; an .mcap is converted on the fly.",
    )
    view.add_arguments(p)
    return p


def run(args: argparse.Namespace) -> int:
    return view.view(args)
