"""Router-restart benchmark: how long the 500-node lockstep swarm
stands still when its router is killed and restarted at once.

One ``dbmc launch`` (the paper's graph, two hosts, ``--connect`` to a
``dbmc router`` of its own) runs long enough for ``REPEAT`` outages: each
time, the router is SIGKILLed once the swarm is well into the run and,
0.5 s later, started again on the same port; the figure is the wall time from the restart
to the first round no agent had published before (every session reconnected
by itself through Zenoh's ``connect/retry``, the hosts resent their last
rounds), the median of the outages. The run must still finish with every
state (``published`` = the planned n × (rounds + 1)).
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import net
from bench._size import size
from tests.helpers import ENV, Rounds, router

REPEAT = size(3, 1)
#: Rounds between outages (the first after as many).
EVERY = size(300, 100)
FLAGS = [
    *("--duration", size("15", "4"), "--clock", "lockstep", "--procs", "2"),
    *("--no-record", "--no-progress", "--json"),
]


def main() -> None:
    ep = f"tcp/127.0.0.1:{net.free_port()}"
    rt = router(ep)
    root = Path(__file__).resolve().parents[1]
    launch = subprocess.Popen(
        [sys.executable, "-m", "dbmc_cli", "launch", *FLAGS, "--run-id", "breconnect", "--connect", ep],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env={**ENV, "PYTHONPATH": str(root)},
        cwd=root,
    )
    watch = Rounds(ep, "breconnect")
    resumed: list[float] = []
    try:
        for k in range(REPEAT):
            watch.wait(EVERY * (k + 1), timeout=300)
            os.killpg(rt.pid, signal.SIGKILL)
            rt.wait()
            time.sleep(0.5)  # what was on its way to the watcher is in
            before = watch.newest
            rt = router(ep)
            t_up = time.monotonic()
            watch.wait(before + 1, timeout=60)
            resumed.append(time.monotonic() - t_up)
        out, err = launch.communicate(timeout=600)
    finally:
        watch.close()
        if launch.poll() is None:
            launch.kill()
            launch.wait()
        os.killpg(rt.pid, signal.SIGKILL)
        rt.wait()
    if launch.returncode != 0:
        print(f"  the run failed (exit {launch.returncode}): {err.decode().strip()[-400:]}")
        return
    doc = json.loads(out)
    s = doc["summary"]
    print(
        f"  500-node lockstep swarm, 2 hosts, router killed and restarted {REPEAT}x: "
        f"resumed {statistics.median(resumed):.2f} s (median; {', '.join(f'{x:.2f}' for x in resumed)}) "
        f"after the restart; published {doc['published']:,} of {s['n'] * (s['rounds'] + 1):,} planned"
    )


if __name__ == "__main__":
    main()
