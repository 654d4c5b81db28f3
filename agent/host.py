"""One agent host: K agents of a run in one OS process, talking over Zenoh.

    python -m agent --connect tcp/127.0.0.1:7447 --run demo --host h0
    python -m agent --connect tcp/127.0.0.1:7447 --run demo --host auto
    python -m agent --connect tcp/127.0.0.1:7447 --run demo --host h1 --rejoin

1. Join the router; with ``--host auto`` claim a free slice on
   ``ctrl/claim`` (the orchestrator gives each one once); query this host's
   slice of the run config (``ctrl/config?host=<H>``), compiled by
   ``dbmc.runconfig.HostConfig``. With ``--rejoin`` (a new process for a
   host the orchestrator declared dead) ask on ``ctrl/rejoin?host=<H>``
   instead: the answer (``Rejoin``) is the slice, whose schedule has the
   restart of every agent here at round R with its state, and R; enter
   round R at once (``AgentSet.begin_at``).
2. Declare one publisher per agent on ``state/<node>``; one subscriber per
   neighbour on another host, on that neighbour's key, and one on ``state/*``
   for the session's own samples (its agents' states, handed over by Zenoh
   inside the process); subscribers on ``ctrl/start``, ``ctrl/stop`` and
   ``event/*`` (a dead host's agents are announced there as crash and kill
   faults: ``AgentSet.announce``), a queryable on ``host/<H>/hold`` (a
   rejoin's barrier: stop stepping after the current round and reply with
   it, until the restart is announced or ``?release``), and a liveliness
   token per agent on ``alive/<node>``.
3. On ``ctrl/start`` (rejoining: on the ``event/restart`` of its agents,
   which the orchestrator publishes once their tokens are up): publish
   round 0 (rejoining: round R), then step the agents
   (``agent.agents.AgentSet``: the kernel, the inbox ring, both clocks) from
   the states received over Zenoh, in ``lockstep`` or ``realtime``.
   After each round, if its slice asks for digests, the round goes into the
   host's digest (``agent.digest``), published on ``host/<H>/digest`` every
   ``DIGEST_ROUNDS`` rounds, ``DIGEST_S`` seconds, and at the last round:
   the orchestrator then follows the run from these, not from the states
   (``orchestrator.collector`` says when). The queryable
   ``host/<H>/digests`` answers lost digests again; a new digest truth on
   ``ctrl/truth/<H>`` (a host's death) is taken at once and the rounds it
   changes are digested again (``agent.digest``).
4. At the end, on ``ctrl/stop``, SIGTERM/SIGINT, or when the orchestrator's
   liveliness token vanishes (for ``ORCHESTRATOR_GRACE_S`` while the router
   is there; a router that went away may come back within
   ``--router-window``, and a lockstep host holds, then sends its last
   rounds again): publish the host's stats on ``host/<H>/stats`` and exit.
   A ctrl message that does not parse
   (``dbmc.messages``) is dropped and counted (``malformed_ctrl``); one
   that parses but is not stamped by the orchestrator (``net.sent_by``:
   the session that answered the config query) is ignored and counted
   (``dropped["foreign_ctrl"]``).

Zenoh callbacks only file samples into one queue; this thread does the rest
in batches (``net.batch``), so a slow step pushes back on the router
instead of racing it. The state callbacks run directly on the thread that
delivers the sample (``indirect=False``): the own agents' states inside
``put`` on this thread, the others' on Zenoh's receive thread. zenoh-python's
default hands every sample to a Python thread of the subscriber's own, and
with one subscriber per neighbour those threads convoy on the GIL: measured
here, direct callbacks run the 500-node swarm on two hosts about 1.6x as fast.
Per-key subscriptions keep the traffic a host receives to what its agents
need (with the default callbacks they ran that swarm about 1.5x as fast as
one ``state/*`` subscriber filtering everything).
"""

from __future__ import annotations

import argparse
import contextlib
import queue
import resource
import signal
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

import net
from agent.agents import AgentSet
from agent.digest import Digester
from dbmc import faults, keys
from dbmc.codec import MessageError
from dbmc.errors import DbmcError
from dbmc.messages import (
    REJOIN_LATER,
    Claim,
    DigestTruth,
    EventMessage,
    Held,
    HostSlice,
    HostStats,
    Rejoin,
    Start,
    Stop,
)
from dbmc.runconfig import HostConfig
from net import security

#: Queue codes below zero are control items; codes >= 0 are sender columns.
START, STOP, SIGNAL, GONE, STRANGER, EVENT = -1, -2, -3, -4, -5, -6
#: Control messages and events not stamped by the orchestrator (``net.sent_by``).
FOREIGN_START, FOREIGN_STOP, FOREIGN_EVENT = -7, -8, -9
#: The orchestrator's token back, the recorder's up or gone.
BACK, RECORDER_UP, RECORDER_DOWN = -10, -11, -12
#: A query on host/<H>/hold waits in ``Host.holds``.
HOLD = -15
#: The digests' truth after a host's death (``ctrl/truth/<H>``), the orchestrator's or a stranger's.
DIGEST_TRUTH, FOREIGN_TRUTH = -13, -14

#: The orchestrator's token gone this long while the router is there: the
#: orchestrator is gone (its token and the router's may come back apart).
ORCHESTRATOR_GRACE_S = 1.5
#: After a router outage, a lockstep host stuck this long sends its last rounds again.
RESEND_S = 1.0
#: After a router outage, once the orchestrator is back, wait this long at
#: most for a recorder that was there before (it reconnects apart).
RECORDER_BACK_S = 3.0

#: After its last round a host waits this long at most for ctrl/stop.
LINGER_S = 30.0
#: A digest goes out after this many rounds, or this many seconds, at most.
DIGEST_ROUNDS = 32
DIGEST_S = 0.05


def add_arguments(p: argparse.ArgumentParser) -> None:
    net.add_connect_arguments(p)
    p.add_argument("--run", default="demo", help="run id (default demo)")
    p.add_argument(
        "--host",
        required=True,
        type=_host_id,
        metavar="H",
        help="host id given by the orchestrator, e.g. h0; auto: claim a free one (launch --external-hosts)",
    )
    p.add_argument(
        "--rejoin",
        action="store_true",
        help="a new process for host H, which the orchestrator declared dead: rejoin the run (its "
        "agents restart at a round the orchestrator picks; lockstep only)",
    )
    p.add_argument(
        "--config-timeout",
        type=net.seconds,
        default=30.0,
        metavar="S",
        help="wait this long for the router and this host's config (default 30)",
    )
    p.add_argument(
        "--start-timeout",
        type=net.seconds,
        default=300.0,
        metavar="S",
        help="wait this long for ctrl/start once the agents are up (default 300)",
    )


def _host_id(text: str) -> str:
    """``--host``: a host id is a Zenoh key chunk, so not empty (``''`` would be claimed as no host)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("a host id is empty; give one such as h0, or auto")
    return text


def direct(callback: Any) -> Any:
    """A callback run on the delivering thread; it must only enqueue. (A
    zenoh-python without ``indirect`` gets the plain callback.)"""
    try:
        return zenoh.handlers.Callback(callback, indirect=False)
    except TypeError:
        return callback


class Stopped(Exception):
    """The run ends early; ``reason`` says why (stop, signal, orchestrator gone)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class Host:
    """The Zenoh side of one host's agents: declarations, callbacks that only
    enqueue, and the loop that feeds the inbox to the ``AgentSet``."""

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        host_id: str,
        cfg: HostConfig,
        orchestrator: str | None,
        router_window: float = net.ROUTER_WINDOW_S,
    ) -> None:
        self.session, self.run, self.host_id, self.cfg = session, run, host_id, cfg
        self.orchestrator = orchestrator  # its session id: who answered the config query
        self.router_window = router_window
        self.orchestrator_gone: float | None = None  # when its token vanished
        self.router_back: float | None = None  # when the router was seen again since
        self.outages = 0  # router outages lived through
        self.in_outage = False
        self.recovering = False  # lockstep holds until the others are back, then resends
        self.back_at = 0.0  # when the orchestrator's token came back
        self.recorder_up: bool | None = None  # None: no recorder seen
        self.agents = AgentSet(cfg)
        self.digester = Digester(cfg, host_id)
        self.digest_pub: Any = None
        self._digest_at = 0.0  # when the last digest went out (monotonic)
        self.col_of = {keys.state(run, s): c for c, s in enumerate(cfg.senders)}
        self.inbox: queue.SimpleQueue[tuple[int, bytes]] = queue.SimpleQueue()
        self.malformed_ctrl = 0  # ctrl/start and ctrl/stop messages that did not parse
        self.foreign_ctrl = 0  # well-formed ones the orchestrator did not send
        self.start: Start | None = None
        self.stop_msg: Stop | None = None
        self.puts: list[tuple[int, Any]] = []
        self.stats_pub: Any = None
        self.cpu_start = time.process_time()  # reset on ctrl/start: stats count the run's CPU
        self.holds: queue.SimpleQueue[zenoh.Query] = queue.SimpleQueue()
        self.held = False  # a rejoin's barrier: no step until the restart (or a release)
        self.rejoin_round: int | None = None  # rejoining: the round its agents restart at
        self.restarted = False  # rejoining: the orchestrator announced that restart

    # -- Zenoh side: callbacks only enqueue -----------------------------------
    def declare(self) -> list[Any]:
        """Publishers, subscribers and tokens; returns what must stay alive."""
        s, run = self.session, self.run
        pubs = [s.declare_publisher(keys.state(run, nid), **net.RELIABLE) for nid in self.cfg.ids]
        held: list[Any] = list(pubs)
        self.puts = [(int(i), pubs[i].put) for i in self.agents.publish_order()]
        # Own agents' states by local delivery, the other senders' one key each:
        # the router forwards to this host only the states it needs.
        local = zenoh.Locality.SESSION_LOCAL
        held.append(s.declare_subscriber(keys.states(run), direct(self._on_state), allowed_origin=local))
        own = set(self.cfg.ids)
        for c, sender in enumerate(self.cfg.senders):
            if sender not in own:
                held.append(
                    s.declare_subscriber(
                        keys.state(run, sender),
                        direct(self._on_remote(c)),
                        allowed_origin=zenoh.Locality.REMOTE,
                    )
                )
        held.append(s.declare_subscriber(keys.ctrl(run, "start"), self._on_ctrl(START, FOREIGN_START)))
        held.append(s.declare_subscriber(keys.ctrl(run, "stop"), self._on_ctrl(STOP, FOREIGN_STOP)))
        held.append(s.declare_subscriber(keys.events(run), self._on_ctrl(EVENT, FOREIGN_EVENT)))
        held.append(
            s.liveliness().declare_subscriber(
                keys.ctrl(run, "orchestrator"), self._on_orchestrator, history=True
            )
        )
        held.append(
            s.liveliness().declare_subscriber(keys.recorder_alive(run), self._on_recorder, history=True)
        )
        self.stats_pub = s.declare_publisher(keys.host(run, self.host_id, "stats"), **net.RELIABLE)
        self.digest_pub = s.declare_publisher(keys.host(run, self.host_id, "digest"), **net.RELIABLE)
        held += [self.stats_pub, self.digest_pub]
        held.append(s.declare_queryable(keys.hold(run, self.host_id), self._on_hold))
        if self.cfg.digests:
            held += self._declare_digests()
        # Tokens last: once the orchestrator sees them, everything above is in place.
        held.extend(s.liveliness().declare_token(keys.alive(run, nid)) for nid in self.cfg.ids)
        return held

    def _declare_digests(self) -> list[Any]:
        """The digests' side channels: the orchestrator's new truth after a
        host's death, and the queryable that answers lost digests again."""
        s, run, h = self.session, self.run, self.host_id
        return [
            s.declare_subscriber(keys.digest_truth(run, h), self._on_ctrl(DIGEST_TRUTH, FOREIGN_TRUTH)),
            s.declare_queryable(keys.host(run, h, "digests"), self._on_digests_query),
        ]

    def _on_digests_query(self, query: zenoh.Query) -> None:
        """``host/<H>/digests?from=K[;to=L]``: rounds K .. L − 1 digested again
        (``Digester.since``; thread-safe), or an error naming what is kept."""
        try:
            first = int(query.parameters.get("from") or "")
            to = query.parameters.get("to")
            d = self.digester.since(first, None if to is None else int(to))
        except ValueError:
            query.reply_err("give from=K (and to=L), rounds as integers")
            return
        if d is None:
            query.reply_err(f"host {self.host_id} keeps no digest of round {first} (digested up to "
                            f"{self.digester.next - 1}, the last {self.digester.history} rounds)")
        else:
            query.reply(query.key_expr, d.encode())

    def _on_state(self, sample: zenoh.Sample) -> None:
        col = self.col_of.get(str(sample.key_expr), STRANGER)
        self.inbox.put((col, sample.payload.to_bytes() if col >= 0 else b""))

    def _on_remote(self, col: int) -> Any:
        return lambda sample: self.inbox.put((col, sample.payload.to_bytes()))

    def _on_ctrl(self, code: int, foreign: int) -> Any:
        def on(sample: zenoh.Sample) -> None:
            ours = net.sent_by(sample, self.orchestrator)
            self.inbox.put((code if ours else foreign, sample.payload.to_bytes()))

        return on

    def _on_hold(self, query: zenoh.Query) -> None:
        self.holds.put(query)
        self.inbox.put((HOLD, b""))

    def _on_orchestrator(self, sample: zenoh.Sample) -> None:
        self.inbox.put((GONE if sample.kind == zenoh.SampleKind.DELETE else BACK, b""))

    def _on_recorder(self, sample: zenoh.Sample) -> None:
        self.inbox.put((RECORDER_UP if sample.kind == zenoh.SampleKind.PUT else RECORDER_DOWN, b""))

    def on_signal(self, signum: int, frame: Any) -> None:
        self.inbox.put((SIGNAL, b""))

    # -- the inbox ----------------------------------------------------------
    def pump(self, timeout: float | None) -> None:
        """Handle what has arrived, waiting up to ``timeout`` s for the first item."""
        q, agents = self.inbox, self.agents
        cols: list[int] = []
        datas: list[bytes] = []
        try:
            code, data = q.get(timeout=timeout) if timeout is None or timeout > 0 else q.get_nowait()
            while True:
                if code >= 0:
                    cols.append(code)
                    datas.append(data)
                elif code == STRANGER:
                    agents.stranger()
                else:
                    agents.take(cols, datas)
                    cols, datas = [], []
                    self._handle(code, data)
                code, data = q.get_nowait()
        except queue.Empty:
            pass
        agents.take(cols, datas)
        self._check_orchestrator()

    def _check_orchestrator(self) -> None:
        """Leave once the orchestrator is gone: its token vanished and the
        router is there (for ``ORCHESTRATOR_GRACE_S``), or the router went
        away and did not come back within the window."""
        since = self.orchestrator_gone
        if since is None:
            return
        now = time.monotonic()
        if net.router_connected(self.session):
            if self.router_back is None:
                self.router_back = now
            if now - self.router_back > ORCHESTRATOR_GRACE_S:
                raise Stopped("the orchestrator is gone")
            return
        self._check_router()
        self.router_back = None  # the grace starts once the router is back
        if now - since >= self.router_window:
            raise Stopped(
                "the orchestrator is gone"
                if self.router_window == 0
                else f"the router went away and was not back within {self.router_window:g} s "
                f"(--router-window)"
            )

    def _check_router(self) -> None:
        """Note a router outage (once per outage), even one that ends before
        the next check: after it, lockstep holds and sends its rounds again."""
        if self.in_outage or net.router_connected(self.session):
            return
        self.in_outage = True
        self.outages += 1
        self.recovering = self.cfg.clock == "lockstep"
        self.router_back = None

    def _handle(self, code: int, data: bytes) -> None:
        if code in (FOREIGN_START, FOREIGN_STOP, FOREIGN_EVENT, FOREIGN_TRUTH):
            try:
                if code == FOREIGN_TRUTH:
                    DigestTruth.decode(data, len(self.cfg.ids))
                else:
                    {FOREIGN_START: Start, FOREIGN_STOP: Stop, FOREIGN_EVENT: EventMessage}[code].decode(data)
            except MessageError:
                self.malformed_ctrl += 1
                return
            self.foreign_ctrl += 1
        elif code == DIGEST_TRUTH:
            self._retruth(data)
        elif code == START:
            try:
                self.start = Start.decode(data)
            except MessageError:
                self.malformed_ctrl += 1
        elif code == STOP:
            try:
                self.stop_msg = Stop.decode(data)
            except MessageError:
                self.malformed_ctrl += 1
                return
            raise Stopped("stopped by the orchestrator")
        elif code == EVENT:
            try:
                ev = EventMessage.decode(data)
                fault = ev.fields.get("fault")
                spec = None if fault is None else faults.from_entry(f"event/{ev.kind}", fault)
            except DbmcError:
                self.malformed_ctrl += 1
                return
            if spec is not None:
                new = self.agents.announce(spec, ev.round)
                if spec.kind == "restart":
                    # A rejoin's restart releases the hold; a scheduled one announced
                    # as it took effect (known already) does not.
                    self.held = self.held and not new
                    self.restarted |= ev.round == self.rejoin_round
        elif code == HOLD:
            self._answer_holds()
        elif code == SIGNAL:
            raise Stopped("interrupted")
        elif code == GONE:
            if self.orchestrator_gone is None:
                self.orchestrator_gone = time.monotonic()
                self.router_back = None
            self._check_router()
        elif code == BACK:
            self.orchestrator_gone = self.router_back = None
            self.in_outage = False
            self.back_at = time.monotonic()
        elif code in (RECORDER_UP, RECORDER_DOWN):
            self.recorder_up = code == RECORDER_UP

    def _answer_holds(self) -> None:
        """Queries on host/<H>/hold, answered here (between steps, so the
        round is the one this host holds at): the orchestrator's hold or
        release; anyone else's is refused and counted."""
        while True:
            try:
                query = self.holds.get_nowait()
            except queue.Empty:
                return
            try:
                if not net.sent_by(query, self.orchestrator):
                    self.foreign_ctrl += 1
                    query.reply_err(f"host {self.host_id}: only the run's orchestrator may hold it")
                    continue
                self.held = "release" not in query.parameters
                query.reply(keys.hold(self.run, self.host_id), Held(self.host_id, self.agents.k).encode())
            finally:
                query.drop()  # the final reply now, not when the object is collected

    # -- the loop -----------------------------------------------------------
    def wait_start(self, timeout: float) -> Start:
        self._wait(lambda: self.start is not None, timeout, f"ctrl/start on {keys.ctrl(self.run, 'start')}")
        assert self.start is not None
        return self.start

    def _wait(self, done: Callable[[], bool], timeout: float, what: str) -> None:
        """Pump until ``done()``; after ``timeout`` an error naming ``what`` did not come."""
        deadline = time.monotonic() + timeout
        while not done():
            left = deadline - time.monotonic()
            if left <= 0:
                raise DbmcError(f"host {self.host_id}: no {what} within {timeout:g} s")
            self.pump(min(left, 1.0))
        self.cpu_start = time.process_time()

    def digest(self, k_from: int, held: np.ndarray | None) -> None:
        """Rounds k_from .. agents.k into the digest (those before agents.k
        with ``held``, the states last published), sent if the burst is due."""
        if not self.cfg.digests:
            return  # the orchestrator follows the states (orchestrator.collector)
        agents, dg = self.agents, self.digester
        if held is not None:
            for k in range(k_from, agents.k):
                dg.add(k, held)
        dg.add(agents.k, agents.x)
        now = time.monotonic()
        if dg.pending >= DIGEST_ROUNDS or now - self._digest_at >= DIGEST_S or agents.k == self.cfg.rounds:
            msg = dg.take()
            if msg is not None:
                self.digest_pub.put(msg.encode())
            self._digest_at = now

    def _retruth(self, data: bytes) -> None:
        """A host's death changed the digests' truth from a round on: the
        burst so far goes out as it was, then every round from that one on
        again under the new truth (``Digester.retruth``)."""
        try:
            dt = DigestTruth.decode(data, len(self.cfg.ids))
        except MessageError:
            self.malformed_ctrl += 1
            return
        if dt.host != self.host_id or dt.version <= self.digester.version:
            return
        dg = self.digester
        before = dg.take()
        if before is not None:
            self.digest_pub.put(before.encode())
        dg.retruth(dt.version, dt.round, dt.truths)
        again = dg.take()
        if again is not None:
            self.digest_pub.put(again.encode())
        self._digest_at = time.monotonic()

    def wait_restart(self, timeout: float) -> None:
        """Rejoining: pump until the orchestrator announced this host's restart."""
        key = keys.event(self.run, "restart")
        what = f"event/restart of its agents at round {self.rejoin_round} on {key}"
        self._wait(lambda: self.restarted, timeout, what)

    def run_lockstep(self, begun: bool = False) -> None:
        """Step to the last round; ``begun``: the agents already entered
        their first round (a rejoin: ``AgentSet.begin_at``)."""
        agents, rounds = self.agents, self.cfg.rounds
        if not begun:
            agents.begin()
        agents.publish(self.puts)
        self.digest(agents.k, None)
        while agents.k < rounds:
            stuck = time.monotonic()
            while self.recovering or self.held or not agents.ready():
                self.pump(RESEND_S / 4)
                self._recover()
                stuck = self._resend_if_stuck(stuck)
            agents.step_lockstep()
            agents.publish(self.puts)
            self.digest(agents.k, None)
            self.pump(0)

    def _recover(self) -> None:
        """Lockstep after a router outage: once the orchestrator is back (and
        a recorder that was there, or ``RECORDER_BACK_S`` later), every round
        kept is sent again: what the router held for a slow subscriber went
        with it. Until then the host does not step."""
        if not self.recovering or self.orchestrator_gone is not None or not self.back_at:
            return
        if self.recorder_up is False and time.monotonic() - self.back_at < RECORDER_BACK_S:
            return
        self.recovering = False
        self.agents.republish(self.puts)

    def _resend_if_stuck(self, since: float) -> float:
        """After a router outage, the last rounds again every ``RESEND_S`` s
        that this host is stuck (their first copies may have been lost); returns
        when it was last done."""
        now = time.monotonic()
        if self.outages and self.cfg.clock == "lockstep" and now - since >= RESEND_S:
            self.agents.republish(self.puts, self.agents.d_max + 2)
            return now
        return since

    def run_realtime(self, t0: float) -> None:
        """Tick every Δ/speed wall seconds from t0; a tick late by more than a
        period skips to the current one (counted as missed ticks)."""
        agents, cfg = self.agents, self.cfg
        period = cfg.dt / cfg.speed
        agents.begin()
        self._sleep_until(t0)
        agents.publish(self.puts)
        self.digest(0, None)
        while agents.k < cfg.rounds:
            self._sleep_until(t0 + (agents.k + 1) * period)
            k_from, held = agents.k + 1, agents.x.copy()
            agents.step_realtime(int((time.time() - t0) / period))
            agents.publish(self.puts)
            self.digest(k_from, held)

    def _sleep_until(self, wall: float) -> None:
        while True:
            left = wall - time.time()
            if left <= 0:
                return
            self.pump(left)

    def linger(self, timeout: float) -> None:
        """Stay on the router until ctrl/stop (or a signal, or the orchestrator
        leaving): a session closed at once may drop what it last published,
        and the orchestrator stops the run only once it has all of it."""
        if self.stop_msg is not None:
            return
        deadline = time.monotonic() + timeout
        stuck = time.monotonic()
        with contextlib.suppress(Stopped):
            while time.monotonic() < deadline:
                self.pump(min(RESEND_S / 4, deadline - time.monotonic()))
                self._recover()
                stuck = self._resend_if_stuck(stuck)

    def stats(self, reason: str, wall: float) -> HostStats:
        a = self.agents
        return HostStats(
            host=self.host_id,
            agents=a.k_agents,
            rounds=a.k,
            sent=a.sent,
            received=a.received,
            received_remote=a.received_remote,
            used=a.used,
            dropped=dict(a.dropped) | ({"foreign_ctrl": self.foreign_ctrl} if self.foreign_ctrl else {}),
            malformed_ctrl=self.malformed_ctrl,
            missed_ticks=a.missed_ticks,
            peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            cpu_s=time.process_time() - self.cpu_start,
            wall_s=wall,
            reason=reason,
        )


def fetch_config(
    session: zenoh.Session, run: str, host_id: str, timeout: float
) -> tuple[HostSlice, str | None]:
    """This host's slice from the orchestrator's queryable, retried until
    ``timeout``, and the orchestrator's session id (who replied)."""
    return net.fetch_from(
        session,
        keys.config_selector(run, host_id),
        HostSlice.decode,
        timeout,
        f"host {host_id}: no config",
        "is dbmc launch running?",
    )


def claim_host(session: zenoh.Session, run: str, timeout: float) -> str:
    """A free host slice of ``run`` (``--host auto``), claimed from the orchestrator."""
    return net.fetch(
        session,
        keys.ctrl(run, "claim"),
        lambda data: Claim.decode(data).host,
        timeout,
        "host auto: no free slice",
        "is dbmc launch --external-hosts running?",
    )


def fetch_rejoin(session: zenoh.Session, run: str, host_id: str, timeout: float) -> tuple[Rejoin, str | None]:
    """The orchestrator's answer to this host's rejoin, and its session id.
    A refusal that may pass (``REJOIN_LATER``: its death not yet seen, its
    kill not yet in effect) is asked again until ``timeout``; any other is a
    ``DbmcError`` with the orchestrator's reason."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return net.fetch_from(
                session,
                keys.rejoin_selector(run, host_id),
                Rejoin.decode,
                max(0.1, deadline - time.monotonic()),
                f"host {host_id}: no answer to its rejoin",
                "is dbmc launch running this run?",
            )
        except DbmcError as exc:
            if not str(exc).endswith(REJOIN_LATER) or time.monotonic() > deadline:
                raise
        time.sleep(0.2)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m agent", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return run(args)
    except DbmcError as exc:
        print(f"agent host {args.host}: error: {exc}", file=sys.stderr)
        return 2


def run(args: argparse.Namespace) -> int:
    t_begin = time.monotonic()
    if args.host == "auto" and args.secure is not None:
        raise DbmcError("--host auto: a secure host needs its own certificate; give its id (--host H0)")
    if args.host == "auto" and args.rejoin:
        raise DbmcError("--rejoin: name the dead host that rejoins (--host H), not auto")
    sec = security.of(args.secure, args.host)
    with net.open_client(args.connect, args.config_timeout, secure=sec) as session:
        if args.host == "auto":
            args.host = claim_host(session, args.run, args.config_timeout)
        rejoin = None
        if args.rejoin:
            rejoin, orchestrator = fetch_rejoin(session, args.run, args.host, args.config_timeout)
            piece = rejoin.slice
        else:
            piece, orchestrator = fetch_config(session, args.run, args.host, args.config_timeout)
        cfg = HostConfig.from_slice(piece)
        host = Host(session, args.run, args.host, cfg, orchestrator, args.router_window)
        cfg = host.cfg
        if rejoin is not None:
            host.rejoin_round = rejoin.round
            host.agents.begin_at(rejoin.round)  # before the subscribers: states arrive for round R on
            host.digester = Digester(cfg, host.host_id, rejoin.round)  # its digests start at R too
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, host.on_signal)
        held = host.declare()
        reason = "done"
        try:
            if rejoin is not None:
                host.wait_restart(args.start_timeout)
                host.run_lockstep(begun=True)
            else:
                start = host.wait_start(args.start_timeout)
                if cfg.clock == "lockstep":
                    host.run_lockstep()
                else:
                    host.run_realtime(start.t0)
        except Stopped as stop:
            reason = stop.reason
        host.stats_pub.put(host.stats(reason, time.monotonic() - t_begin).encode())
        if host.orchestrator_gone is None:  # no one left to wait for otherwise
            host.linger(LINGER_S)
        for entity in reversed(held):
            entity.undeclare()
    return 0 if reason in ("done", "stopped by the orchestrator") else 130 if reason == "interrupted" else 1
