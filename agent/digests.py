"""A host's digests on Zenoh, when its slice asks for them (``cfg.digests``):
each round into the ``agent.digester.Digester``, its bursts out on
``host/<H>/digest`` (every ``DIGEST_ROUNDS`` rounds, ``DIGEST_S`` seconds,
and at the last round), lost ones again on the queryable
``host/<H>/digests``, and a new truth (``ctrl/truth/<H>``, after a host's
death) taken at once, the rounds it changes digested again."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import zenoh

import net
from agent.agents import AgentSet
from agent.digester import Digester
from agent.inbox import Code, Inbox
from dbmc import keys
from dbmc.codec import MessageError
from dbmc.messages import DigestTruth
from dbmc.runconfig import HostConfig

#: A digest goes out after this many rounds, or this many seconds, at most.
DIGEST_ROUNDS = 32
DIGEST_S = 0.05


class Digests:
    """The digester and its publisher; ``start``: the first round (a
    rejoining host's restart round)."""

    def __init__(self, cfg: HostConfig, host_id: str, start: int = 0) -> None:
        self.cfg, self.host_id = cfg, host_id
        self.digester = Digester(cfg, host_id, start)
        self.pub: Any = None
        self._at = 0.0  # when the last digest went out (monotonic)

    def declare(self, session: zenoh.Session, run: str, inbox: Inbox) -> list[Any]:
        """The publisher, and with digests on, the side channels: the
        orchestrator's new truth after a host's death, and the queryable
        that answers lost digests again."""
        h = self.host_id
        # Stamped: the orchestrator takes a host's digests only from the session that holds its slice.
        self.pub = net.Stamped(session.declare_publisher(keys.host(run, h, "digest"), **net.RELIABLE))
        held: list[Any] = [self.pub]
        if self.cfg.digests:
            held.append(
                session.declare_subscriber(
                    keys.digest_truth(run, h), inbox.on_ctrl(Code.DIGEST_TRUTH, Code.FOREIGN_TRUTH)
                )
            )
            held.append(session.declare_queryable(keys.host(run, h, "digests"), self._on_query))
        return held

    def _on_query(self, query: zenoh.Query) -> None:
        """``host/<H>/digests?from=K[;to=L]``: rounds K .. L − 1 digested again
        (``Digester.since``; thread-safe), or an error naming what is kept."""
        dg = self.digester
        try:
            first = int(query.parameters.get("from") or "")
            to = query.parameters.get("to")
            d = dg.since(first, None if to is None else int(to))
        except ValueError:
            query.reply_err("give from=K (and to=L), rounds as integers")
            return
        if d is None:
            query.reply_err(
                f"host {self.host_id} keeps no digest of round {first} (digested up to "
                f"{dg.next - 1}, the last {dg.history} rounds)"
            )
        else:
            query.reply(query.key_expr, d.encode())

    def add(self, agents: AgentSet, k_from: int, held: np.ndarray | None) -> None:
        """Rounds k_from .. agents.k into the digest (those before agents.k
        with ``held``, the states last published), sent if the burst is due."""
        if not self.cfg.digests:
            return  # the orchestrator follows the states (orchestrator.collector)
        dg = self.digester
        if held is not None:
            for k in range(k_from, agents.k):
                dg.add(k, held)
        dg.add(agents.k, agents.x)
        now = time.monotonic()
        if dg.pending >= DIGEST_ROUNDS or now - self._at >= DIGEST_S or agents.k == self.cfg.rounds:
            self._send()
            self._at = now

    def retruth(self, data: bytes) -> bool:
        """A host's death changed the digests' truth from a round on: the
        burst so far goes out as it was, then every round from that one on
        again under the new truth (``Digester.retruth``). False: ``data``
        did not parse."""
        try:
            dt = DigestTruth.decode(data, len(self.cfg.ids))
        except MessageError:
            return False
        if dt.host != self.host_id or dt.version <= self.digester.version:
            return True
        self._send()
        self.digester.retruth(dt.version, dt.round, dt.truths)
        self._send()
        self._at = time.monotonic()
        return True

    def _send(self) -> None:
        msg = self.digester.take()
        if msg is not None:
            self.pub.put(msg.encode())
