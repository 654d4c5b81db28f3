"""Supervision of the processes a run starts: agent hosts and the recorder.

Each child runs in a session (process group) of its own, so a terminal's
Ctrl-C reaches the orchestrator only, which stops the children in order; its
stderr goes to a temporary file, whose last lines name what went wrong.
``reap`` leaves nothing behind: SIGTERM, a moment, then SIGKILL to each group;
a ``Spawner`` remembers every child it started, so none is missed.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO

import numpy as np


class SwarmFailed(Exception):
    """The run cannot go on: a host died, agents never came up, ..."""


@dataclass
class HostProc:
    host_id: str
    agents: np.ndarray
    proc: subprocess.Popen[bytes] | None = None
    stderr: IO[bytes] | None = None


def spawn(args: list[str], err: IO[bytes]) -> subprocess.Popen[bytes]:
    """``python -m ARGS`` in a session of its own, stderr to ``err``."""
    return subprocess.Popen(
        [sys.executable, "-m", *args],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=err,
        start_new_session=True,
    )


class Spawner:
    """Starts the run's children; on leaving its ``with``, reaps every one
    and closes their stderr files."""

    def __init__(self, secure: Path | None, window: float) -> None:
        """``secure``: passed on as ``--secure``; ``window``: how long a child
        waits for a router that went away (``--router-window``)."""
        self.secure, self._window = secure, window
        self.children: list[subprocess.Popen[bytes]] = []
        self._stack = contextlib.ExitStack()

    def window(self) -> list[str]:
        return ["--router-window", f"{self._window:g}"]

    def spawn(self, args: list[str], what: str) -> tuple[subprocess.Popen[bytes], IO[bytes]]:
        """``python -m ARGS`` (``--secure`` added), its stderr in a temporary file."""
        err = self._tempfile(what)
        if self.secure is not None:
            args = [*args, "--secure", str(self.secure)]
        proc = spawn(args, err)
        self.children.append(proc)
        return proc, err

    def _tempfile(self, what: str) -> IO[bytes]:
        # Closed on leaving the ``with``, after the children are reaped.
        return self._stack.enter_context(tempfile.TemporaryFile(prefix=f"dbmc-{what}-"))

    def __enter__(self) -> Spawner:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        try:
            reap(self.children)
        finally:
            self._stack.close()


def terminate(children: list[subprocess.Popen[bytes]]) -> None:
    """SIGTERM to the process group of every child still running."""
    for proc in children:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)


def reap(children: list[subprocess.Popen[bytes]], grace: float = 5.0) -> None:
    """Every child gone: SIGTERM, up to ``grace`` s, then SIGKILL to its process group."""
    terminate(children)
    deadline = time.monotonic() + grace
    for proc in children:
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(max(0.0, deadline - time.monotonic()))
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def output(f: IO[bytes] | None) -> str:
    """All a child wrote to its stderr file."""
    if f is None:
        return ""
    f.seek(0)
    return f.read().decode(errors="replace").strip()


def describe_agents(ids: tuple[str, ...], agents: np.ndarray) -> str:
    if len(agents) == 1:
        return f"agent {ids[agents[0]]}"
    if agents[-1] - agents[0] == len(agents) - 1:
        return f"{len(agents)} agents {ids[agents[0]]}..{ids[agents[-1]]}"
    more = ", ..." if len(agents) > 5 else ""
    return f"{len(agents)} agents {', '.join(ids[i] for i in agents[:5])}{more}"


def tail(f: IO[bytes] | None, lines: int = 12) -> str:
    if f is None:
        return "(not captured: started elsewhere)"
    f.flush()
    f.seek(0)
    text = f.read().decode(errors="replace").strip().splitlines()
    return "\n".join(f"    {line}" for line in text[-lines:]) or "    (empty)"


def exit_text(code: int) -> str:
    if code < 0:
        return f"was killed by {signal.Signals(-code).name}"
    return f"exited with code {code}"
