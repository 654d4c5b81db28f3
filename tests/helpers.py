"""Helpers shared by the test modules."""

from __future__ import annotations

import contextlib
import itertools
import os
import signal
import subprocess
import sys
from pathlib import Path

import psutil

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


def kill_family(proc: subprocess.Popen[bytes] | subprocess.Popen[str]) -> None:
    """SIGKILL a process a test started and all its descendants, and reap them."""
    try:
        family = [psutil.Process(proc.pid), *psutil.Process(proc.pid).children(recursive=True)]
    except psutil.NoSuchProcess:
        family = []
    for member in family:
        with contextlib.suppress(psutil.NoSuchProcess):
            member.send_signal(signal.SIGKILL)
    psutil.wait_procs(family, timeout=10)
    proc.wait(timeout=10)


def run_processes(runs: list[str]) -> list[psutil.Process]:
    """Every process whose command line carries one of these run ids
    (``--run ID``: agent hosts, recorders; ``--run-id ID``: ``dbmc launch``),
    whoever its parent now is (``psutil`` reads ``/proc/*/cmdline``)."""
    want = set(runs)
    found = []
    for proc in psutil.process_iter(["cmdline"]):
        cmd = proc.info["cmdline"] or []
        if any(a in ("--run", "--run-id") and b in want for a, b in itertools.pairwise(cmd)):
            found.append(proc)
    return found


def kill_runs(runs: list[str]) -> None:
    """SIGKILL every process of these runs (``run_processes``) and wait until they are gone."""
    procs = run_processes(runs)
    for proc in procs:
        with contextlib.suppress(psutil.NoSuchProcess):
            proc.send_signal(signal.SIGKILL)
    psutil.wait_procs(procs, timeout=10)


def router(endpoint: str) -> subprocess.Popen[bytes]:
    """``dbmc router`` on ``endpoint`` in a session of its own, returned once it
    listens (the caller kills and reaps it)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "dbmc_cli", "router", "--listen", endpoint],
        stdout=subprocess.PIPE,
        env={**ENV, "PYTHONPATH": str(Path(__file__).resolve().parents[1])},
        start_new_session=True,
    )
    assert proc.stdout is not None and proc.stdout.readline().startswith(b"dbmc router ")
    return proc
