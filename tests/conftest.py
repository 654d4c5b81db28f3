"""Shared test set-up: rerun never sends usage data from the test suite, and
the fixtures of the tests that start processes (marked ``swarm``)."""

from __future__ import annotations

import os
import secrets
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from tests.helpers import Rounds, Watch, kill_family, kill_runs

os.environ.setdefault("CI", "true")


# -- swarm fixtures ---------------------------------------------------------------
# Named swarm_*: every process a swarm test starts is registered here and,
# with all its descendants, killed and reaped at teardown, whatever happened.


@pytest.fixture
def swarm_procs() -> Iterator[list[subprocess.Popen[bytes]]]:
    """Processes a test started (in their own sessions); reaped at teardown."""
    procs: list[subprocess.Popen[bytes]] = []
    try:
        yield procs
    finally:
        for proc in procs:
            kill_family(proc)


@pytest.fixture
def swarm_run() -> Iterator[Callable[[str], str]]:
    """Run ids for a test, unique to it (``name-<8 hex digits>``, so no other
    test session's processes match); at teardown every process whose command
    line carries one (``--run ID``, ``--run-id ID``) is killed and reaped. An
    orchestrator the test SIGKILLs leaves its recorder and hosts re-parented
    to init, out of ``swarm_procs``' reach: this finds them."""
    ids: list[str] = []

    def new(name: str) -> str:
        ids.append(f"{name}-{secrets.token_hex(4)}")
        return ids[-1]

    try:
        yield new
    finally:
        kill_runs(ids)


@pytest.fixture
def swarm_router() -> Iterator[str]:
    """An embedded Zenoh router on a free loopback port; yields its endpoint."""
    import net

    session, endpoint = net.open_router()
    try:
        yield endpoint
    finally:
        session.close()


@pytest.fixture
def swarm_rounds() -> Iterator[Watch]:
    """``Rounds`` watchers a test opens on (endpoint, run), closed at teardown."""
    opened: list[Rounds] = []

    def watch(endpoint: str, run: str) -> Rounds:
        opened.append(Rounds(endpoint, run))
        return opened[-1]

    try:
        yield watch
    finally:
        for r in opened:
            r.close()


@pytest.fixture
def in_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """Run in an empty folder, so a default output (out/...) would show up
    there, without a display (so the rerun default is an .rrd file)."""
    for var in ("DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(var, raising=False)
    old = Path.cwd()
    os.chdir(tmp_path)
    try:
        yield tmp_path
    finally:
        os.chdir(old)
