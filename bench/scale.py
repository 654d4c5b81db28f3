"""Scale measurements for docs/scale.md:
``python -m bench scale [--sizes 500,2000,8000,32000,100000] [--rounds R] [--json]``.

Each size is the paper's PPT experiment at the paper's density (an RGG of
4 km × 1 km per 500 nodes, edges within 0.25 km), lockstep, link delay 1,
across the three-namespace line of ``tests.netns``: the orchestrator, the
recorder and router A in A, agent host h0 in B on router B, h1 in C on router
C. Each size runs three times on the same mesh (after a discarded warm-up
run): recorded, then with ``--no-record``, then ``--no-record`` through one
router (both hosts in A), ``R`` rounds each (default
``rounds_for``); the recorded run has one recorder per router
(``--recorders per-router``: h0's region on B, h1's on C; one recorder in A
taking every state across the line stalled the 32,000-agent run, and past
``dbmc_io.layout.MAX_STATE_CHANNELS`` nodes one file cannot hold them). Per size:

- ``startup_s``: the swarm's start-up, from the run's session opening to
  ``ctrl/start`` (the hosts joined, their slices fetched, everything
  declared, their tokens up; the launch's ``startup_s``), of the recorded
  run; ``prep_s``: before it, the scenario prepared (graph, truth);
- ``round_s``: wall per round of the recorded run (``run_s`` / rounds),
  ``agent_rounds_per_s`` = n / ``round_s``; ``tax``: the recorded run's
  round against the unrecorded one's, minus 1 (both followed by the
  orchestrator from the hosts' digests: unrecorded with ``--on-host-failure
  stop``, since an unrecorded run's orchestrator otherwise takes every state
  itself, which made the recorded runs the faster ones); ``vs_one_router``: the
  unrecorded run's round against a third run's, the same (unrecorded)
  with both hosts in A on router A: what the line of routers costs (up to
  ``ONE_ROUTER_MAX`` nodes, else null);
- bytes per state on each link, each way (``A>B`` ...: the veth counters of
  the recorded run, TCP/IP and start-up included, over the states published);
- ``peak_mb_host``: the larger host's peak RSS (its stats);
  ``peak_mb_recorder`` / ``peak_mb_orch``: the recorder's and the
  orchestrator's peak RSS (``VmHWM``, read from /proc while they run).

``--json`` prints one object ``{"rows": [...]}`` on the last line. A size
that fails (memory, a timeout) ends the sweep with a line saying what stopped
it and the machine's memory then. Needs root for the namespaces; says why it
is skipped otherwise.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from bench._size import size
from tests import netns

SIZES = size((500, 2000, 8000, 32000, 100000), (100,))
DT = 0.01
LINKS = (("A", "B"), ("B", "A"), ("A", "C"), ("C", "A"))


def rounds_for(n: int) -> int:
    """Rounds per run at size n (the work grows with n, so fewer at large n)."""
    return size(100 if n <= 8000 else 30 if n <= 32000 else 10, 5)


#: A process's role by what its command line (NUL-separated) holds.
ROLES = {"recorder": "-m\0recorder\0", "orchestrator": "dbmc_cli\0launch\0", "host": "-m\0agent\0"}


class Peaks:
    """The peak RSS (``VmHWM``, MB) of the processes of one run, by role,
    read from /proc every ``every`` s while the run lasts (``with``)."""

    def __init__(self, run_id: str, every: float = 0.5) -> None:
        self.run_id, self.every = run_id, every
        self.mb: dict[str, float] = dict.fromkeys(ROLES, 0.0)
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def __enter__(self) -> Peaks:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        self._thread.join()

    def _loop(self) -> None:
        while not self._done.wait(self.every):
            self.sample()

    def sample(self) -> None:
        mark = f"\0{self.run_id}\0"
        for pid in os.listdir("/proc"):
            if not pid.isdigit():
                continue
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_text()
                if mark not in cmd + "\0":
                    continue
                role = next((r for r, m in ROLES.items() if m in cmd), None)
                if role is None:
                    continue
                status = Path(f"/proc/{pid}/status").read_text()
            except OSError:  # it ended meanwhile
                continue
            for line in status.splitlines():
                if line.startswith("VmHWM:"):
                    self.mb[role] = max(self.mb[role], int(line.split()[1]) / 1024)


#: Both hosts in namespace A, on router A: the same run through one router
#: (up to ``ONE_ROUTER_MAX`` nodes: past that the run costs minutes).
ONE_ROUTER = {"h0": "A", "h1": "A"}
ONE_ROUTER_MAX = 32_000


def one(
    m: netns.Mesh, n: int, rounds: int, record: Path | None, run_id: str, hosts: dict[str, str] = netns.SPREAD
) -> dict[str, Any]:
    """One run of ``rounds`` rounds at size n (recorded to ``record``, or not;
    the hosts in ``hosts``' namespaces), and its figures."""
    flags = [
        *("--set", f"graph.n={n}", "--set", f"graph.width={4.0 * n / 500}", "--set", "graph.max_tries=1000"),
        *("--set", "links.delay=1", "--dt", str(DT), "--duration", str(rounds * DT)),
        *("--startup-timeout", "1500"),
        # Unrecorded, the orchestrator follows the digests as in a recorded run
        # (--on-host-failure stop): else it takes every state itself.
        *(("--record", str(record)) if record is not None else ("--no-record", "--on-host-failure", "stop")),
    ]
    if record is not None:  # one recorder per router: no state crosses a router link to reach one
        flags += [
            "--recorders",
            "per-router",
            "--region",
            f"{m.endpoint('B')}=h0",
            "--region",
            f"{m.endpoint('C')}=h1",
        ]
    before = {link: m.tx_bytes(*link) for link in LINKS}
    t0 = time.monotonic()
    with Peaks(run_id) as peaks:
        doc = m.swarm(run_id, hosts, *flags, timeout=3600)
    elapsed = time.monotonic() - t0
    sent = sum(h["sent"] for h in doc["hosts"].values())
    print(
        f"  ({run_id}: start-up {doc['startup_s']:.1f} s, {doc['run_s']:.1f} s for "
        f"{doc['summary']['rounds']} rounds, {elapsed:.0f} s in all)",
        file=sys.stderr,
        flush=True,
    )
    return {
        "edges": doc["summary"]["edges"],
        "rounds": doc["summary"]["rounds"],
        "startup_s": doc["startup_s"],
        "prep_s": elapsed - doc["wall_s"],
        "run_s": doc["run_s"],
        "links": {f"{a}>{b}": (m.tx_bytes(a, b) - before[a, b]) / max(sent, 1) for a, b in LINKS},
        "peak_mb_host": max(h["peak_rss_mb"] for h in doc["hosts"].values()),
        "peak_mb_recorder": peaks.mb["recorder"],
        "peak_mb_orch": peaks.mb["orchestrator"],
    }


def measure(m: netns.Mesh, n: int, rounds: int, tmp: Path) -> dict[str, Any]:
    rec = one(m, n, rounds, tmp / f"{n}.mcap", f"scale{n}r")
    for part in tmp.glob(f"{n}*.mcap"):
        part.unlink()
    bare = one(m, n, rounds, None, f"scale{n}b")
    single = one(m, n, rounds, None, f"scale{n}o", ONE_ROUTER) if n <= ONE_ROUTER_MAX else None
    round_s = rec["run_s"] / rec["rounds"]
    bare_s = bare["run_s"] / bare["rounds"]
    return {
        "n": n,
        "edges": rec["edges"],
        "prep_s": rec["prep_s"],
        "startup_s": rec["startup_s"],
        "round_s": round_s,
        "agent_rounds_per_s": n / round_s,
        "tax": round_s / bare_s - 1,
        "vs_one_router": None if single is None else bare_s / (single["run_s"] / single["rounds"]),
        **{f"B/state {k}": v for k, v in rec["links"].items()},
        "peak_mb_host": rec["peak_mb_host"],
        "peak_mb_recorder": rec["peak_mb_recorder"],
        "peak_mb_orch": rec["peak_mb_orch"],
    }


HEAD = (
    ("n", "{:,.0f}"),
    ("edges", "{:,.0f}"),
    ("prep_s", "{:.1f}"),
    ("startup_s", "{:.1f}"),
    ("round_s", "{:.3f}"),
    ("agent_rounds_per_s", "{:,.0f}"),
    ("tax", "{:+.0%}"),
    ("vs_one_router", "{:.2f}x"),
    *((f"B/state {a}>{b}", "{:.0f}") for a, b in LINKS),
    ("peak_mb_host", "{:,.0f}"),
    ("peak_mb_recorder", "{:,.0f}"),
    ("peak_mb_orch", "{:,.0f}"),
)


def available_mb() -> float:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def parse(argv: tuple[str, ...]) -> tuple[list[int], int | None, bool]:
    """``--sizes A,B``, ``--rounds R``, ``--json`` (``--opt=value`` too)."""
    args = [p for a in argv for p in a.split("=", 1)]
    sizes, rounds, as_json = list(SIZES), None, False
    it = iter(args)
    for a in it:
        if a == "--sizes":
            sizes = [int(x) for x in next(it).split(",")]
        elif a == "--rounds":
            rounds = int(next(it))
        elif a == "--json":
            as_json = True
        else:
            raise SystemExit(f"bench scale: unknown option {a!r}; use --sizes N,M --rounds R --json")
    return sizes, rounds, as_json


def main(*argv: str) -> None:
    sizes, rounds, as_json = parse(argv)
    say = (lambda *a, **k: None) if as_json else print
    reason = netns.unavailable()
    if reason:
        say(f"  skipped: network namespaces unavailable ({reason})")
        if as_json:
            print(json.dumps({"rows": [], "skipped": reason}))
        return
    say("  across the B-A-C router line, 2 hosts; startup_s: session open to ctrl/start; round_s: recorded;")
    say("  tax: recorded vs --no-record round; vs_one_router: the --no-record round against the same run")
    say("  with both hosts on router A; B/state: veth bytes per state published, each way")
    say("  | " + " | ".join(h for h, _ in HEAD) + " |")
    say("  |" + "---|" * len(HEAD))
    rows: list[dict[str, Any]] = []
    stopped = ""
    with tempfile.TemporaryDirectory() as tmp, netns.Mesh() as m:
        one(m, 500, 5, None, "scalewarm")
        for n in sizes:
            try:
                rows.append(measure(m, n, rounds or rounds_for(n), Path(tmp)))
            except (RuntimeError, MemoryError) as exc:
                stopped = f"n={n} stopped: {str(exc)[:300]} (MemAvailable now {available_mb():,.0f} MB)"
                say(f"  {stopped}")
                break
            cells = ("–" if rows[-1][h] is None else f.format(rows[-1][h]) for h, f in HEAD)
            say("  | " + " | ".join(cells) + " |", flush=True)
    if as_json:
        print(json.dumps({"rows": rows, **({"stopped": stopped} if stopped else {})}))
