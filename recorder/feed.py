"""Publishing a run on Zenoh the way a swarm does, without agents.

``Publisher`` serves the config and the truth as queryables and puts truth,
events, states (``dbmc.wire``) and the stop message on the run's keys. It
drives ``dbmc replay --republish`` (a recording, live again under a new run
id) and the recorder's tests and benchmark (``reference_feed``: a
reference-simulator run, message for message what a lockstep swarm publishes).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import zenoh

import net
from dbmc import keys, runconfig, wire
from dbmc.errors import DbmcError
from dbmc.messages import EventMessage, RunDescription, Stop, TruthMessage
from dbmc.scenario import Prepared
from dbmc.simulate import reference
from dbmc.topology import split_hosts


class Publisher:
    """A run's orchestrator side and its agents' publishers, on one session."""

    def __init__(
        self, session: zenoh.Session, run: str, describe: RunDescription, truths: list[TruthMessage]
    ) -> None:
        self.session, self.run = session, run
        self.ids: list[str] = list(describe.ids)
        self._config = dataclasses.replace(describe, run=run).encode()
        self._truths = [t.encode() for t in truths]
        self._queryables = [
            session.declare_queryable(keys.ctrl(run, "config"), self._reply_config),
            session.declare_queryable(keys.truth(run), self._reply_truth),
        ]
        # One put per node, as an agent host's (declared publishers up to net.DECLARED_MAX).
        state_keys = keys.state_keys(run, describe.host_of(), self.ids)
        self._puts, self._states = net.state_puts(session, state_keys)
        # ctrl/* and event/* stamped, as the orchestrator's: recorders ignore unstamped ones.
        self._ctrl: dict[str, net.Stamped] = {}
        self.published = 0

    def _reply_config(self, q: zenoh.Query) -> None:
        q.reply(q.key_expr, self._config)

    def _reply_truth(self, q: zenoh.Query) -> None:
        for t in self._truths:
            q.reply(q.key_expr, t)

    def wait_recorder(self, timeout: float) -> None:
        """Block until a recorder of this run declared its liveliness token."""
        deadline = time.monotonic() + timeout
        key = keys.recorder_alive(self.run)
        while time.monotonic() < deadline:
            if net.token_present(self.session, key):
                return
            time.sleep(0.05)
        raise DbmcError(f"no recorder for run {self.run!r} appeared within {timeout:g} s ({key})")

    def put_truths(self) -> None:
        for t in self._truths:
            self.session.put(keys.truth(self.run), t, **net.RELIABLE_PUT)

    def put_json(self, rel: str, obj: Any) -> None:
        """A recorded JSON message, again, on ``dbmc/<run>/<rel>``."""
        if rel.startswith(("ctrl/", "event/")):
            self._put_ctrl(rel, json.dumps(obj).encode())
        else:
            self.session.put(keys.under(self.run, rel), json.dumps(obj).encode(), **net.RELIABLE_PUT)

    def _put_ctrl(self, rel: str, payload: bytes) -> None:
        if rel not in self._ctrl:
            pub = self.session.declare_publisher(keys.under(self.run, rel), **net.RELIABLE)
            self._ctrl[rel] = net.Stamped(pub)
        self._ctrl[rel].put(payload)

    def put_event(self, ev: EventMessage) -> None:
        self._put_ctrl(keys.rel_of(self.run, keys.event(self.run, ev.kind)), ev.encode())

    def state(self, index: int, payload: bytes) -> None:
        self._puts[index](payload)
        self.published += 1

    def stop(self, reason: str = "done") -> None:
        self._put_ctrl("ctrl/stop", Stop(reason, self.published).encode())

    def close(self) -> None:
        for q in self._queryables:
            q.undeclare()
        for p in self._states:
            p.undeclare()
        for c in self._ctrl.values():
            c.undeclare()


@dataclass(frozen=True, eq=False)
class Feed:
    """What a lockstep swarm of a prepared scenario publishes."""

    describe: RunDescription
    truths: list[TruthMessage]
    x: np.ndarray  # (rounds+1, n): every node's state after every round
    epochs: np.ndarray  # (rounds+1,)
    events: dict[int, list[EventMessage]]  # round -> what is announced then
    dt: float

    @functools.cached_property
    def state_keys(self) -> list[str]:
        """Each node's state key (``dbmc.keys.state``, its host as the description says)."""
        d = self.describe
        return keys.state_keys(d.run, d.host_of(), d.ids)

    def payloads(self, k: int) -> Iterator[tuple[int, bytes]]:
        t, ep = k * self.dt, int(self.epochs[k])
        for i, x in enumerate(self.x[k].tolist()):
            yield i, wire.encode(wire.State(i, k, t, x, ep))


def reference_feed(p: Prepared, run: str, hosts: Mapping[str, Sequence[int]] | None = None) -> Feed:
    """Run the reference simulator keeping every round, and lay it out as
    messages; ``hosts``: each host's agents (default: as a swarm of
    ``run.procs`` hosts has them)."""
    need_mb = (p.rounds + 1) * p.topo.n * 8 / 1e6 + 1
    sc = replace(p.scenario, run=replace(p.scenario.run, record_budget_mb=need_mb))
    res = reference(replace(p, scenario=sc))
    assert len(res.rec_rounds) == p.rounds + 1
    dt = sc.run.dt
    truths: list[TruthMessage] = []
    for seg in res.segments:
        if truths and truths[-1].sources == seg.sources:
            continue
        truths.append(runconfig.truth_message(seg.start, dt, seg.sources, seg.truth))
    events: dict[int, list[EventMessage]] = {}
    for e in runconfig.timeline(p):
        events.setdefault(e.round, []).extend(runconfig.event_messages(e))
    epochs = np.array([p.gain.epoch(k * dt) for k in range(p.rounds + 1)], dtype=np.int64)
    split = split_hosts(p.topo, max(1, p.scenario.run.procs)) if hosts is None else hosts
    return Feed(runconfig.describe(p, run, split), truths, res.rec_x, epochs, events, dt)


def publish_feed(
    pub: Publisher, feed: Feed, round_period: float = 0.0, cancel: threading.Event | None = None
) -> None:
    """Truth, then round by round the events and states (``round_period`` wall
    seconds a round, 0 = as fast as Zenoh takes them), then stop; ``cancel``
    ends it early, without a stop message."""
    pub.put_truths()
    t0 = time.monotonic()
    for k in range(len(feed.x)):
        if cancel is not None and cancel.is_set():
            return
        for ev in feed.events.get(k, []):
            pub.put_event(ev)
        for i, payload in feed.payloads(k):
            pub.state(i, payload)
        if round_period > 0:
            delay = t0 + (k + 1) * round_period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    pub.stop()
