"""What the test modules share: the environment of the processes they start,
the one way to start ``dbmc launch``, scenarios and their preparation, and the
waits on a run (a round published, tokens declared, processes gone).

Test modules import from here (and take fixtures from ``conftest.py``), never
from one another.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import networkx as nx
import numpy as np
import psutil
import pytest
import zenoh
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

import net
from dbmc import keys, runconfig, scenario, wire
from dbmc.result import Result
from dbmc.scenario import Prepared
from dbmc.simulate import reference
from dbmc.topology import split_hosts
from dbmc_cli.main import build_parser
from dbmc_cli.main import main as cli_main
from dbmc_io import parts, reader, scenario_args
from dbmc_io.layout import STATE_SCHEMA, JsonDecoderFactory
from net import security
from recorder import info as recording_info

ROOT = Path(__file__).resolve().parents[1]

#: The environment of every process a test starts: this checkout's packages
#: first, no display (so a recorder writes an .rrd instead of opening a
#: viewer) and no rerun usage data.
ENV = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
ENV.update(CI="true", RERUN_ANALYTICS="false", PYTHONPATH=str(ROOT))


# -- processes ------------------------------------------------------------------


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


def launch(procs: list[subprocess.Popen[bytes]], *args: str) -> subprocess.Popen[bytes]:
    """``dbmc launch --no-progress ARGS`` in a session of its own, added to
    ``procs`` (the ``swarm_procs`` fixture reaps it)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "dbmc_cli", "launch", "--no-progress", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=ENV,
        start_new_session=True,
    )
    procs.append(proc)
    return proc


def finish(proc: subprocess.Popen[bytes], timeout: float = 240.0) -> tuple[int, str, str]:
    """Wait for a started process: its exit code, stdout and stderr."""
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out.decode(), err.decode()


def ended_with(proc: subprocess.Popen[bytes]) -> str:
    """What an ended run said: its exit code and the end of its stderr."""
    _, err = proc.communicate(timeout=10)
    tail = (err or b"").decode(errors="replace").strip()[-2000:]
    return f"exit {proc.returncode}; stderr: {tail or '(empty)'}"


def launch_json(procs: list[subprocess.Popen[bytes]], *args: str) -> dict[str, Any]:
    """Run ``dbmc launch --json ARGS`` to its end and return its document (the run must be done)."""
    code, out, err = finish(launch(procs, "--json", *args))
    assert out, f"dbmc launch exited {code} without a report: {err}"
    doc = json.loads(out)
    assert doc["reason"] == "done", doc["error"] or err
    return doc


def info(path: Path) -> dict[str, Any]:
    """What ``dbmc info --json`` prints of a recording (``recorder.info.load``,
    in this process: the command's start-up costs seconds of CPU, and the tests
    of the command itself run it)."""
    return json.loads(json.dumps(recording_info.load(path)))


def spawned(
    proc: subprocess.Popen[bytes], module: str | None = None, arg: str | None = None
) -> list[psutil.Process]:
    """The processes ``proc`` started that still run (a killed child is a
    zombie until its parent reaps it, and has no command line): those running
    ``python -m <module>`` if given, with ``arg`` among their arguments if given."""
    found = []
    for c in psutil.Process(proc.pid).children(recursive=True):
        try:
            cmd = c.cmdline()
        except psutil.NoSuchProcess:  # ZombieProcess is one
            continue
        if (module is None or module in cmd[1:3]) and (arg is None or arg in cmd):
            found.append(c)
    return found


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


def wait_gone(pids: list[int], timeout: float = 15.0) -> list[int]:
    """PIDs still alive (not zombies) after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        alive = []
        for pid in pids:
            try:
                if psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
                    alive.append(pid)
            except psutil.NoSuchProcess:
                pass
        if not alive or time.monotonic() > deadline:
            return alive
        time.sleep(0.1)


#: ``python -c ROUTER LISTEN [CONNECT]`` (comma lists): what ``dbmc router
#: --listen LISTEN --connect CONNECT`` runs (``net.mesh.serve``), without the
#: command's start-up: importing every subcommand takes seconds of CPU, which
#: a router restarted mid-run adds to the outage.
ROUTER = (
    "import sys; from net import mesh; "
    "mesh.serve(sys.argv[1].split(','), sys.argv[2].split(',') if sys.argv[2:] else [], "
    "lambda ln: print(ln, flush=True))"
)


def router(endpoint: str) -> subprocess.Popen[bytes]:
    """A router (``dbmc router``'s) on ``endpoint`` in a session of its own,
    returned once it listens (the caller kills and reaps it)."""
    proc = subprocess.Popen(
        [sys.executable, "-c", ROUTER, endpoint],
        stdout=subprocess.PIPE,
        env=ENV,
        start_new_session=True,
    )
    assert proc.stdout is not None and proc.stdout.readline().startswith(b"dbmc router ")
    return proc


def listen() -> str:
    """A free loopback endpoint for a router."""
    return f"tcp/127.0.0.1:{net.free_port()}"


# -- waits on a live run -----------------------------------------------------------


class Rounds:
    """The newest round any agent of ``run`` published, seen by a Zenoh client
    of the test's own (with ``secure``: these certificates, as the recorder):
    a fault is injected once the run is that far, not after a guessed delay.
    A context manager, or closed by the ``swarm_rounds`` fixture."""

    def __init__(self, endpoint: str, run: str, secure: Path | None = None) -> None:
        self.newest = -1
        self.changed = threading.Condition()
        self.session = net.open_client(endpoint, 30.0, secure=security.of(secure, "recorder"))
        self.sub = self.session.declare_subscriber(keys.states(run), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        r = wire.decode(sample.payload.to_bytes()).round
        with self.changed:
            if r > self.newest:
                self.newest = r
                self.changed.notify_all()

    def wait(self, k: int, timeout: float = 60.0, proc: subprocess.Popen[bytes] | None = None) -> None:
        """Until round ``k`` is published; fails after ``timeout`` or once ``proc`` (the run) ended."""
        deadline = time.monotonic() + timeout
        with self.changed:
            while self.newest < k:
                if proc is not None and proc.poll() is not None:
                    said = ended_with(proc)
                    raise AssertionError(f"the run ended before round {k} (at {self.newest}): {said}")
                left = deadline - time.monotonic()
                assert left > 0, f"round {k} not reached (at {self.newest})"
                self.changed.wait(min(left, 0.5))  # wakes to look at proc too

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()

    def __enter__(self) -> Rounds:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: A ``Rounds`` on (endpoint, run): the ``swarm_rounds`` fixture.
Watch = Callable[[str, str], Rounds]


def wait_hosts(session: zenoh.Session, run: str, n: int, proc: subprocess.Popen[bytes]) -> None:
    """Until the n agent hosts of ``run`` hold their liveliness tokens (at most 60 s)."""
    deadline = time.monotonic() + 60
    while len(list(session.liveliness().get(keys.alive_all(run), timeout=1.0))) < n:
        assert proc.poll() is None and time.monotonic() < deadline, "the swarm never came up"
        time.sleep(0.1)


#: A held run (``hold``): its agent hosts stopped (SIGSTOP) in spells of
#: STOP_S, let run RUN_S between them, so that their Zenoh sessions send
#: keep-alives (the router drops a session silent for its 10 s lease).
STOP_S, RUN_S = 2.0, 0.1


def hold(hosts: list[psutil.Process], until: Callable[[], bool], at_most: float) -> bool:
    """A lockstep run held while a process joins it mid-run (a replacement
    recorder, a rejoining host: seconds of imports under load, while the swarm
    would run thousands of rounds): ``hosts`` stopped until ``until()``, at
    most ``at_most`` seconds. Whether ``until()`` came."""
    deadline = time.monotonic() + at_most
    while True:
        for host in hosts:
            with contextlib.suppress(psutil.NoSuchProcess):
                host.send_signal(signal.SIGSTOP)
        try:
            spell = min(deadline, time.monotonic() + STOP_S)
            while time.monotonic() < spell:
                if until():
                    return True
                time.sleep(0.05)
        finally:
            for host in hosts:
                with contextlib.suppress(psutil.NoSuchProcess):
                    host.send_signal(signal.SIGCONT)
        if time.monotonic() >= deadline:
            return until()
        time.sleep(RUN_S)  # the hosts run: their keep-alives go out


def connected(proc: psutil.Process, endpoint: str) -> bool:
    """Whether ``proc`` holds a TCP connection to ``endpoint``'s port (its
    Zenoh session is open: past its start-up)."""
    port = int(endpoint.rsplit(":", 1)[1])
    with contextlib.suppress(psutil.NoSuchProcess):
        return any(
            c.raddr and c.raddr.port == port and c.status == psutil.CONN_ESTABLISHED
            for c in proc.net_connections(kind="tcp")
        )
    return False


# -- scenarios -------------------------------------------------------------------

#: A line swarm, its fields filled in by ``write``.
LINE = """
name = "{name}"
seed = 3
sources = ["1"]
[graph]
kind = "line"
n = {n}
[protocol]
{protocol}
[links]
{links}
[run]
duration = {duration}
dt = {dt}
{timeline}
"""

#: 30 agents on 3 hosts, long enough in rounds to kill a host mid-run
#: (test_swarm_host_death.py, test_swarm_rejoin.py).
HOST_DEATH = """
name = "death"
seed = 5
sources = ["1"]
[graph]
kind = "rgg"
n = 30
width = 2.0
height = 1.0
radius = 0.4
seed = 2
[protocol]
kind = "ppt"
Ts = 0.5
[initial]
kind = "overestimate"
[links]
delay = 1
[run]
duration = 25.0
dt = 0.01
run_id = "death"
"""


#: 30 agents on 2 hosts, PPT on an RGG: ``rgg30``.
RGG30 = """
name = "{name}"
sources = ["1"]
[graph]
kind = "rgg"
n = 30
width = 1.0
height = 1.0
radius = 0.35
seed = 2
[protocol]
kind = "ppt"
Ts = 0.2
[run]
duration = {duration}
dt = 0.01
procs = 2
clock = "{clock}"
{timeline}
"""


def write(path: Path, template: str, **fields: Any) -> Path:
    """A scenario file: ``template`` with ``fields`` filled in."""
    path.write_text(template.format(**fields))
    return path


def rgg30(path: Path, name: str, duration: float, clock: str = "lockstep", timeline: str = "") -> Path:
    """The 30-agent scenario of the crash, recorder-restart and recorder-launch
    tests, written to ``path``: ``duration`` seconds of rounds of 0.01 s on
    ``clock``, with ``timeline`` (TOML ``[[timeline]]`` entries) appended."""
    return write(path, RGG30, name=name, duration=duration, clock=clock, timeline=timeline)


def prepared(source: dict[str, Any] | Path, *flags: str) -> Prepared:
    """The prepared scenario of a dict (``scenario.from_dict``), or of a TOML
    file read as ``dbmc simulate FILE FLAGS`` reads it."""
    if isinstance(source, Path):
        return scenario_args.load(build_parser().parse_args(["simulate", str(source), *flags]))
    sc = scenario.from_dict(source)
    return scenario.prepare(sc, scenario.build_graph(sc.graph))


def hosts_of(p: Prepared, groups: Sequence[np.ndarray]) -> tuple[str, ...]:
    """Each node's host id when hosts ``h0``, ``h1``, ... hold ``groups`` (node indices)."""
    return runconfig.host_of({f"h{h}": g for h, g in enumerate(groups)}, p.topo.n)


def swarm_state_keys(p: Prepared, run: str, procs: int) -> list[str]:
    """Each node's state key in a swarm of ``procs`` hosts (``dbmc.topology.split_hosts``)."""
    return keys.state_keys(run, runconfig.host_of(split_hosts(p.topo, procs), p.topo.n), p.topo.ids)


def reference_of(path: Path, *flags: str) -> Result:
    """The reference simulator's run of a scenario file."""
    return reference(prepared(path, *flags))


def feed_scenario(n: int = 40, duration: float = 3.0, change: float | None = 2.0) -> dict[str, Any]:
    """The run the recorder tests publish (``recorder.feed``): PPT on an RGG,
    the source set changing to node 5 at ``change`` unless None."""
    data: dict[str, Any] = {
        "name": "recorder-test",
        "graph": {"kind": "rgg", "n": n, "seed": 3, "width": 1.0, "height": 1.0, "radius": 0.3},
        "protocol": {"kind": "ppt", "Ts": 0.25},
        "run": {"duration": duration, "dt": 0.01},
    }
    if change is not None:
        data["timeline"] = [{"t": change, "sources": ["5"]}]
    return data


@st.composite
def connected_graphs(draw: st.DrawFn) -> tuple[nx.Graph, tuple[str, ...]]:
    """A random connected weighted graph (a random tree plus extra edges) and a source set."""
    n = draw(st.integers(2, 14))
    g = nx.Graph()
    weights = st.one_of(st.integers(1, 4).map(float), st.floats(0.1, 5.0))
    for i in range(1, n):
        g.add_edge(str(i), str(draw(st.integers(0, i - 1))), weight=draw(weights))
    for _ in range(draw(st.integers(0, n))):
        a, b = draw(st.integers(0, n - 1)), draw(st.integers(0, n - 1))
        if a != b:
            g.add_edge(str(a), str(b), weight=draw(weights))
    k = draw(st.integers(1, n - 1))
    sources = tuple(sorted(draw(st.sets(st.sampled_from(sorted(g.nodes)), min_size=k, max_size=k))))
    return g, sources


# -- results ---------------------------------------------------------------------


def assert_same_trajectory(npz: Path, ref: Result) -> None:
    """What the swarm published equals the reference simulator's run."""
    got = np.load(npz)
    assert np.array_equal(got["rec_rounds"], ref.rec_rounds)
    assert np.max(np.abs(got["rec_x"] - ref.rec_x)) <= 1e-12
    assert np.max(np.abs(got["max_e"] - ref.max_e)) <= 1e-12
    assert np.max(np.abs(got["min_e"] - ref.min_e)) <= 1e-12


def total(doc: dict[str, Any], field: str) -> int:
    """A ``dbmc launch --json`` document's ``field`` summed over its hosts."""
    return sum(int(h[field]) for h in doc["hosts"].values())


def recorded_states(path: Path, n: int, rounds: int) -> np.ndarray:
    """x[k, i] of every state in a recording (mcap's seeking reader, the states
    decoded by the official ROS 2 decoder); NaN where absent."""
    x = np.full((rounds + 1, n), np.nan)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[Ros2DecoderFactory(), JsonDecoderFactory()])
        for schema, _, _, d in reader.iter_decoded_messages():
            if schema is not None and schema.name == STATE_SCHEMA:
                assert np.isnan(x[d.round, d.index]), "duplicate state"
                x[d.round, d.index] = d.x
    return x


def read_both_ways(path: Path) -> reader.Recording:
    """A recording (with its continuations) read by ``dbmc_io.reader``'s bulk
    path and by its per-message path, which must agree; the bulk path's."""
    bulk, each = parts.read_run(path), parts.read_run(path, bulk=False)
    for col in reader.STATE_COLUMNS:
        np.testing.assert_array_equal(getattr(bulk, col), getattr(each, col), err_msg=col)
    for name in ("run", "meta", "counts", "finished", "problem", "truths", "topology", "channels", "others"):
        assert getattr(bulk, name) == getattr(each, name), name
    for name in ("rounds", "gaps", "parts", "describe"):
        assert getattr(bulk, name) == getattr(each, name), name
    return bulk


def refused(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    """Run ``dbmc argv`` in process: exit 2 and one error line naming the command,
    which is returned (an option argparse refuses: its usage first, the error last)."""
    capsys.readouterr()
    try:
        code = cli_main(list(argv))
    except SystemExit as exc:  # argparse: the usage, then the error
        code = exc.code  # type: ignore[assignment]
        err = capsys.readouterr().err
        assert code == 2, err
        last = err.strip().splitlines()[-1]
        assert last.startswith(f"dbmc {argv[0]}: error: argument "), err
        return last
    err = capsys.readouterr().err
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"dbmc {argv[0]}: error: "), err
    return lines[0]


def assert_same_run(got: Any, want: Any, tol: float | None = 1e-12) -> None:
    """Two runs' ``.npz`` arrays (``rec_x``, ``max_e``, ``min_e``) agree: NaN in
    the same places, the rest within ``tol`` (None: equal bit for bit)."""
    for name in ("rec_x", "max_e", "min_e"):
        a, b = got[name], want[name]
        assert np.array_equal(np.isnan(a), np.isnan(b)), name
        if tol is None:
            assert np.array_equal(a[~np.isnan(a)], b[~np.isnan(b)]), (name, np.nanmax(np.abs(a - b)))
        else:
            assert np.nanmax(np.abs(a - b)) <= tol, name
