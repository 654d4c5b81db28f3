"""The orchestrator's liveliness token as a host or the recorder follows it:
when its vanishing means the run is over, and when it was a router outage.

Its token and the router's link may come back apart, so a token gone while
the router is there ends the run only after ``TOKEN_GRACE_S``; a
router that went away may come back within the process's window
(``--router-window``), and one that did went through an outage. The
decisions take the clock and the router's state as arguments, so they are
tested with plain data (``tests/test_watch.py``); the processes feed them
the token's changes and ``net.router_connected``.
"""

from __future__ import annotations

import enum
from collections.abc import Callable

#: A liveliness token gone this long while the router is there: its process
#: is gone (a token and the router's link may come back apart; a host's stats
#: and its tokens travel separately). Hosts and the recorder watch the
#: orchestrator's token with it, the orchestrator the hosts' tokens.
TOKEN_GRACE_S = 1.5


class Verdict(enum.Enum):
    """What the token's absence means so far."""

    ON = "the run goes on"
    ORCHESTRATOR_GONE = "the orchestrator is gone"
    ROUTER_LOST = "the router went away and was not back within the window"


class OrchestratorWatch:
    """The token's changes (``down``, ``up``) and the router's state
    (``check``, ``note_router``) in; a ``Verdict`` and the outages out.

    ``window``: how long a router that went away may take to come back;
    with 0 (the router is the orchestrator's own) it may not, except within
    ``relink`` (a link the router closed and the client opened again).
    """

    def __init__(self, window: float, relink: float = 0.0) -> None:
        self.window, self.relink = window, relink
        self.gone: float | None = None  # when the token vanished (monotonic)
        self.router_back: float | None = None  # when the router was seen again since
        self.outage = False  # the router went away while the token was gone
        self.outages = 0  # router outages seen, each counted once

    def down(self, at: float) -> None:
        """The token vanished at ``at`` (again while gone: no change)."""
        if self.gone is None:
            self.gone, self.router_back, self.outage = at, None, False

    def up(self) -> bool:
        """The token is back; whether the router went away meanwhile (a gap)."""
        gap = self.gone is not None and self.outage
        self.gone, self.router_back, self.outage = None, None, False
        return gap

    def note_router(self, connected: bool) -> bool:
        """The router's state while the token is gone; whether this starts
        an outage (noted once, even one that ends before the next check)."""
        if self.gone is None or connected:
            return False
        self.router_back = None  # the grace starts once the router is back
        if self.outage:
            return False
        self.outage = True
        self.outages += 1
        return True

    def check(self, now: float, router_connected: Callable[[], bool]) -> Verdict:
        """The verdict at ``now``; ``router_connected`` is asked only while
        the token is gone."""
        if self.gone is None:
            return Verdict.ON
        if router_connected():
            if self.router_back is None:
                self.router_back = now
            return Verdict.ORCHESTRATOR_GONE if now - self.router_back > TOKEN_GRACE_S else Verdict.ON
        self.note_router(False)
        if now - self.gone < (self.window or self.relink):
            return Verdict.ON
        return Verdict.ORCHESTRATOR_GONE if self.window == 0 else Verdict.ROUTER_LOST
