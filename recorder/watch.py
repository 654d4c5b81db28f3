"""The orchestrator's liveliness token as the recorder follows it: the
shared decisions (``net.watch``), plus what only the recorder does with
them: a router outage written as ``recorder/gap``, and the far-ahead rule
re-based once its link is back (``Recorder.relinked_at``)."""

from __future__ import annotations

import time

import zenoh

import net
from dbmc import keys
from net.watch import OrchestratorWatch, Verdict
from recorder.ingest import Recorder

#: With ``--router-window 0`` (the router is the orchestrator's own) the
#: router gone this long is the orchestrator gone: a link the router closed
#: (it cuts off a reader that stopped, e.g. a recorder stalled for a second)
#: reconnects well within it (measured: 20 ms), and the recording goes on.
RELINK_S = 1.0


class RecorderWatch:
    """The callback only notes the token's change; ``check`` (on the loop's
    thread) says when the run is over and writes the gaps of a router outage."""

    def __init__(self, session: zenoh.Session, window: float) -> None:
        self.session = session
        self.watch = OrchestratorWatch(window, RELINK_S)
        self.changes: list[tuple[bool, float, int]] = []  # (up, monotonic, wall ns)
        self.recorder: Recorder | None = None  # told when the link came back (``RESYNC_S``)
        self.seen_down = False
        self.gone_ns = 0  # when the token vanished (wall ns), for the gap

    def on_token(self, sample: zenoh.Sample) -> None:
        """Noted for ``check``; the token back after it went (the link came
        back) re-bases the recorder's far-ahead rule at once, on this thread,
        before the states sent since are taken in."""
        up, now = sample.kind == zenoh.SampleKind.PUT, time.monotonic()
        if up and self.seen_down and self.recorder is not None:
            self.recorder.relinked_at = now
        self.seen_down = not up
        self.changes.append((up, now, time.time_ns()))

    def check(self, rec: Recorder, now: float) -> str | None:
        """Why the recording ends (None: it goes on)."""
        w = self.watch
        while self.changes:
            up, at, at_ns = self.changes.pop(0)
            if not up:
                if w.gone is None:
                    self.gone_ns = at_ns
                w.down(at)
            elif w.up():
                secs = round((at_ns - self.gone_ns) / 1e9, 3)
                gap = {"from_ns": self.gone_ns, "to_ns": at_ns, "s": secs}
                rec.log.message(keys.recorder(rec.run, "gap"), at_ns, gap)
                rec.live.event(None, f"router gap of {gap['s']} s")
        verdict = w.check(now, lambda: net.router_connected(self.session))
        if verdict is Verdict.ON:
            return None
        if verdict is Verdict.ORCHESTRATOR_GONE:
            return "orchestrator lost"
        return f"router lost for {w.window:g} s (--router-window)"
