"""A rejoin, from both sides: the new process for a dead host asks the
orchestrator for its slice and restart round (``fetch_rejoin``), and every
host stops at the orchestrator's barrier while one rejoins (``Holds``)."""

from __future__ import annotations

import queue
import time

import zenoh

import net
from agent.inbox import Code, Inbox
from dbmc import keys
from dbmc.errors import DbmcError
from dbmc.messages import REJOIN_LATER, Held, Rejoin


def fetch_rejoin(session: zenoh.Session, run: str, host_id: str, timeout: float) -> tuple[Rejoin, str | None]:
    """The orchestrator's answer to this host's rejoin, and its session id.
    A refusal that may pass (``REJOIN_LATER``: its death not yet seen, its
    kill not yet in effect) is asked again until ``timeout``; any other is a
    ``DbmcError`` with the orchestrator's reason."""
    deadline = time.monotonic() + timeout
    stamp = net.own_stamp(session, keys.host(run, host_id, "stats"))  # this session holds the slice now
    while True:
        try:
            return net.fetch_from(
                session,
                keys.rejoin_selector(run, host_id),
                Rejoin.decode,
                max(0.1, deadline - time.monotonic()),
                f"host {host_id}: no answer to its rejoin",
                "is dbmc launch running this run?",
                stamp,
            )
        except DbmcError as exc:
            if not str(exc).endswith(REJOIN_LATER) or time.monotonic() > deadline:
                raise
        time.sleep(0.2)


class Holds:
    """The queryable ``host/<H>/hold``: a rejoin's barrier. A query waits
    here until the loop answers it between steps (so the round it replies
    with is the one this host holds at); while ``held`` the host does not
    step, until the restart is announced or the orchestrator releases it."""

    def __init__(self, run: str, host_id: str, inbox: Inbox) -> None:
        self.run, self.host_id, self.inbox = run, host_id, inbox
        self.held = False
        self._queries: queue.SimpleQueue[zenoh.Query] = queue.SimpleQueue()

    def declare(self, session: zenoh.Session) -> zenoh.Queryable:
        return session.declare_queryable(keys.hold(self.run, self.host_id), self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        self._queries.put(query)
        self.inbox.put(Code.HOLD)

    def answer(self, k: int) -> int:
        """The waiting queries, at round ``k``: the orchestrator's hold or
        release; anyone else's is refused. Returns how many were refused."""
        refused = 0
        while True:
            try:
                query = self._queries.get_nowait()
            except queue.Empty:
                return refused
            try:
                if not net.sent_by(query, self.inbox.orchestrator):
                    refused += 1
                    query.reply_err(f"host {self.host_id}: only the run's orchestrator may hold it")
                    continue
                self.held = "release" not in query.parameters
                query.reply(keys.hold(self.run, self.host_id), Held(self.host_id, k).encode())
            finally:
                query.drop()  # the final reply now, not when the object is collected

    def restart(self, new: bool) -> None:
        """A restart announced: a rejoin's (``new``: not known before) releases
        the hold; a scheduled one announced as it took effect does not."""
        self.held = self.held and not new
