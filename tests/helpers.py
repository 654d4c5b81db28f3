"""Helpers shared by the test modules."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

#: The environment of every process a test starts: no display (so the recorder
#: writes an .rrd instead of opening a viewer) and no rerun usage data.
ENV = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
ENV["CI"] = "true"


def dbmc(*args: str, timeout: float = 600, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """Run the real ``dbmc`` command line in a subprocess."""
    return subprocess.run(
        [sys.executable, "-m", "dbmc_cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
        env=ENV,
    )
