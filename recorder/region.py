"""A regional recorder's subscriptions (``dbmc record --hosts h0,h1``): its
hosts' state keys (``state/<H>/*``, one key expression per host), the run's
control messages, events, truth and its hosts' own messages (``host/<H>/**``).

A state's key names its host, and that is what keeps the other regions'
states off this recorder's link: its router forwards only what a
subscription matches, so on a line of routers each recorder takes its own
router's states and nothing crosses a link to reach it (the agents
subscribe to their remote senders' keys the same way). Each subscriber has
its own ``FifoChannel`` (a Python callback per sample would wait for the
interpreter while the loop works: at 4,000 states a round the router cut
such a recorder off as stalled); ``try_recv`` takes what waits in all of
them, the control channels first, in one pass, and after a pass that found
nothing none for ``IDLE_S``. A full channel pushes back on its publisher as
the one recorder's bounded queue does.

A region's agents are the nodes the run's description puts on its hosts
(``RunDescription.host_of``).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Sequence
from typing import Any

import zenoh

from dbmc import keys
from dbmc.errors import DbmcError
from dbmc.messages import RunDescription


def parse_hosts(text: str) -> tuple[str, ...]:
    """``h0,h1`` of ``--hosts``, checked: host ids, none twice."""
    hosts = tuple(h.strip() for h in text.split(","))
    if not hosts or not all(h and h.isidentifier() for h in hosts) or len(set(hosts)) != len(hosts):
        raise DbmcError(f"--hosts {text!r}: give the run's host ids, comma-separated, e.g. h0,h1")
    return hosts


def name(hosts: Sequence[str]) -> str:
    """A region's name: its hosts joined by ``+`` (``h0+h1``); its part of a
    run's recording is ``RUN.<name>.mcap``."""
    return "+".join(hosts)


def agents_of(describe: RunDescription, hosts: Sequence[str]) -> list[int]:
    """The node indices of ``hosts``' agents, as the run's description says."""
    if not describe.hosts:
        raise DbmcError(
            f"--hosts: run {describe.run!r} names no hosts in its description (a dbmc of before "
            f"2026-12-18, whose states are not keyed by host): record it with one recorder, without --hosts"
        )
    unknown = [h for h in hosts if h not in describe.hosts]
    if unknown:
        raise DbmcError(
            f"--hosts: run {describe.run!r} has no host {', '.join(unknown)}; "
            f"its hosts: {', '.join(describe.hosts)}"
        )
    wanted = set(hosts)
    return [i for i, h in enumerate(describe.host_of()) if h in wanted]


#: Samples each subscriber holds (the one recorder's queue: ``recorder.record.QUEUE``).
DEPTH = 1 << 12
#: After a pass over the channels that found nothing, none for this long.
IDLE_S = 0.005


class RegionSubscriber:
    """The subscriptions, and ``try_recv`` as a ``FifoChannel`` subscriber has it."""

    def __init__(self, session: zenoh.Session, run: str, hosts: Sequence[str]) -> None:
        patterns = [keys.ctrl(run, "**"), keys.events(run), keys.truth(run)]
        patterns += [k for h in hosts for k in (keys.host(run, h, "**"), keys.host_states(run, h))]
        self._subs = [session.declare_subscriber(k, zenoh.handlers.FifoChannel(DEPTH)) for k in patterns]
        self._waiting: deque[Any] = deque()
        self._idle_until = 0.0

    def try_recv(self) -> Any:
        if not self._waiting and time.monotonic() >= self._idle_until:
            for sub in self._subs:
                sample = sub.try_recv()
                while sample is not None:
                    self._waiting.append(sample)
                    sample = sub.try_recv()
            if not self._waiting:
                self._idle_until = time.monotonic() + IDLE_S
        return self._waiting.popleft() if self._waiting else None

    def undeclare(self) -> None:
        for sub in self._subs:
            sub.undeclare()
