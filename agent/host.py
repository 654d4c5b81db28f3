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
   restart of every agent here at round R with its state, and R (and the
   run's t0 under the realtime clock); enter round R at once
   (``AgentSet.begin_at``).
2. One put per agent on ``state/<host>/<node>`` (a declared publisher, or past
   ``net.DECLARED_MAX`` agents a prepared key: ``net.state_puts``); one
   subscriber per neighbour on another host, on that
   neighbour's key (its own agents' states go straight into their ring as
   they are published, not through Zenoh: ``AgentSet.publish``);
   subscribers on ``ctrl/start``, ``ctrl/stop`` and ``event/*`` (a dead
   host's agents are announced there as crash and kill faults:
   ``AgentSet.announce``), under realtime with announced epochs on
   ``ctrl/epoch`` (``agent.clocks.Announcements``), a queryable on
   ``host/<H>/hold`` (a rejoin's barrier: stop stepping after the current
   round and reply with it, until the restart is announced or
   ``?release``), and one liveliness token for the host on ``alive/<H>``
   (its agents live and die with it).
3. On ``ctrl/start`` (rejoining: on the ``event/restart`` of its agents,
   which the orchestrator publishes once its token is up): publish
   round 0 (rejoining: round R), then step the agents
   (``agent.agents.AgentSet``: the kernel, the inbox ring, both clocks) from
   the states received over Zenoh, in ``lockstep`` or ``realtime`` (on the
   host's own clock, ``dbmc.skew``: ``agent.clocks.HostClock``).
   After each round, if its slice asks for digests, the round goes into the
   host's digest (``agent.digests``, over ``agent.digester``), published on
   ``host/<H>/digest`` every ``DIGEST_ROUNDS`` rounds, ``DIGEST_S`` seconds,
   and at the last round: the orchestrator then follows the run from these,
   not from the states (``orchestrator.collector`` says when). The queryable
   ``host/<H>/digests`` answers lost digests again; a new digest truth on
   ``ctrl/truth/<H>`` (a host's death) is taken at once and the rounds it
   changes are digested again.
4. At the end, on ``ctrl/stop``, SIGTERM/SIGINT, or when the orchestrator's
   liveliness token vanishes (for ``TOKEN_GRACE_S`` while the router
   is there; a router that went away may come back within
   ``--router-window``, and a lockstep host holds, then sends its last
   rounds again: ``agent.outage``): publish the host's stats on
   ``host/<H>/stats`` and exit. A ctrl message that does not parse
   (``dbmc.messages``) is dropped and counted (``malformed_ctrl``); one
   that parses but is not stamped by the orchestrator (``net.sent_by``:
   the session that answered the config query) is ignored and counted
   (``dropped["foreign_ctrl"]``).

Zenoh callbacks only file samples into one queue (``agent.inbox``); this
thread does the rest in batches (``net.batch``), so a slow step pushes back
on the router instead of racing it. The state callbacks run directly on the thread that
delivers the sample (``indirect=False``): Zenoh's receive thread. zenoh-python's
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
import resource
import signal
import sys
import time
from collections.abc import Callable
from typing import Any

import zenoh

import net
from agent.agents import AgentSet
from agent.clocks import Announcements
from agent.digests import Digests
from agent.inbox import Code, Inbox
from agent.options import add_arguments, timeouts
from agent.outage import RESEND_S, Outages
from agent.rejoin import Holds, fetch_rejoin
from dbmc import faults, keys
from dbmc.codec import MessageError
from dbmc.errors import DbmcError
from dbmc.messages import Claim, DigestTruth, EpochStart, EventMessage, HostSlice, HostStats, Start, Stop
from dbmc.runconfig import HostConfig
from net import security

#: After its last round a host waits this long at most for ctrl/stop.
LINGER_S = 30.0

#: How a control message not stamped by the orchestrator is parsed, to count it as
#: foreign (well-formed) or malformed.
FOREIGN: dict[Code, Callable[[HostConfig, bytes], object]] = {
    Code.FOREIGN_START: lambda cfg, data: Start.decode(data),
    Code.FOREIGN_STOP: lambda cfg, data: Stop.decode(data),
    Code.FOREIGN_EVENT: lambda cfg, data: EventMessage.decode(data),
    Code.FOREIGN_TRUTH: lambda cfg, data: DigestTruth.decode(data, len(cfg.ids)),
    Code.FOREIGN_EPOCH: lambda cfg, data: EpochStart.decode(data),
}


class Stopped(Exception):
    """The run ends early; ``reason`` says why (stop, signal, orchestrator gone)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class Host:
    """The Zenoh side of one host's agents: declarations, and the loop that
    feeds the inbox to the ``AgentSet``. ``rejoin_round``: a rejoining host's
    restart round (its agents enter it at once)."""

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        host_id: str,
        cfg: HostConfig,
        orchestrator: str | None,
        router_window: float = net.ROUTER_WINDOW_S,
        rejoin_round: int | None = None,
    ) -> None:
        self.session, self.run, self.host_id, self.cfg = session, run, host_id, cfg
        self.agents = AgentSet(cfg)
        self.rejoin_round = rejoin_round
        self.restarted = False  # rejoining: the orchestrator announced that restart
        if rejoin_round is not None:
            self.agents.begin_at(rejoin_round)  # before the subscribers: states arrive for round R on
        self.digests = Digests(cfg, host_id, rejoin_round or 0)  # a rejoin's digests start at R too
        # orchestrator: its session id, who answered the config query.
        self.inbox = Inbox(orchestrator)
        self.holds = Holds(run, host_id, self.inbox)
        self.outages = Outages(session, cfg.clock == "lockstep", router_window)
        self.malformed_ctrl = 0  # ctrl/start and ctrl/stop messages that did not parse
        self.foreign_ctrl = 0  # well-formed ones the orchestrator did not send
        self.start: Start | None = None
        self.stop_msg: Stop | None = None
        self.puts: list[tuple[int, Any]] = []
        self.stats_pub: Any = None
        self.cpu_start = time.process_time()  # reset on ctrl/start: stats count the run's CPU
        self.announcements: Announcements | None = None  # realtime, clocks.sync = announced

    def declare(self) -> list[Any]:
        """Publishers, subscribers and tokens; returns what must stay alive."""
        s, run = self.session, self.run
        puts, held = net.state_puts(s, [keys.state(run, self.host_id, nid) for nid in self.cfg.ids])
        self.puts = [(int(i), puts[i]) for i in self.agents.publish_order()]
        held += self.inbox.subscribe(s, run, self.cfg)
        # Stamped: the orchestrator takes a host's stats only from the session that holds its slice.
        stats_key = keys.host(run, self.host_id, "stats")
        self.stats_pub = net.Stamped(s.declare_publisher(stats_key, **net.RELIABLE))
        held.append(self.stats_pub)
        held += self.digests.declare(s, run, self.inbox)
        held.append(self.holds.declare(s))
        # The token last: once the orchestrator sees it, everything above is in place.
        held.append(s.liveliness().declare_token(keys.alive(run, self.host_id)))
        return held

    # -- the inbox ----------------------------------------------------------
    def pump(self, timeout: float | None) -> None:
        """Handle what has arrived, waiting up to ``timeout`` s for the first item."""
        agents = self.agents
        cols: list[int] = []
        datas: list[bytes] = []
        for code, data in self.inbox.drain(timeout):
            if code >= 0:
                cols.append(code)
                datas.append(data)
            else:
                agents.take(cols, datas)
                cols, datas = [], []
                self._handle(Code(code), data)
        agents.take(cols, datas)
        reason = self.outages.check()
        if reason is not None:
            raise Stopped(reason)

    def _handle(self, code: Code, data: bytes) -> None:
        if code in FOREIGN:
            try:
                FOREIGN[code](self.cfg, data)
            except MessageError:
                self.malformed_ctrl += 1
                return
            self.foreign_ctrl += 1
        elif code == Code.DIGEST_TRUTH:
            if not self.digests.retruth(data):
                self.malformed_ctrl += 1
        elif code == Code.START:
            try:
                self.start = Start.decode(data)
            except MessageError:
                self.malformed_ctrl += 1
        elif code == Code.STOP:
            try:
                self.stop_msg = Stop.decode(data)
            except MessageError:
                self.malformed_ctrl += 1
                return
            raise Stopped("stopped by the orchestrator")
        elif code == Code.EVENT:
            self._event(data)
        elif code == Code.EPOCH:
            try:
                ep = EpochStart.decode(data)
            except MessageError:
                self.malformed_ctrl += 1
                return
            if self.announcements is not None:
                self.announcements.heard(ep.epoch, ep.round)
        elif code == Code.HOLD:
            # Between steps, so the round is the one this host holds at.
            self.foreign_ctrl += self.holds.answer(self.agents.k)
        elif code == Code.SIGNAL:
            raise Stopped("interrupted")
        elif code == Code.GONE:
            self.outages.gone()
        elif code == Code.BACK:
            self.outages.back()
        elif code in (Code.RECORDER_UP, Code.RECORDER_DOWN):
            self.outages.recorder_up = code == Code.RECORDER_UP

    def _event(self, data: bytes) -> None:
        """An event of the run: a fault announced (a dead host's agents crash
        and are killed; a restart, a rejoin's among them) goes to the agents."""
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
                self.holds.restart(new)
                self.restarted |= ev.round == self.rejoin_round

    # -- the loop -----------------------------------------------------------
    def wait_start(self, timeout: float) -> Start:
        self._wait(lambda: self.start is not None, timeout, f"ctrl/start on {keys.ctrl(self.run, 'start')}")
        assert self.start is not None
        return self.start

    def wait_restart(self, timeout: float) -> None:
        """Rejoining: pump until the orchestrator announced this host's restart."""
        key = keys.event(self.run, "restart")
        what = f"event/restart of its agents at round {self.rejoin_round} on {key}"
        self._wait(lambda: self.restarted, timeout, what)

    def _wait(self, done: Callable[[], bool], timeout: float, what: str) -> None:
        """Pump until ``done()``; after ``timeout`` an error naming ``what`` did not come."""
        deadline = time.monotonic() + timeout
        while not done():
            left = deadline - time.monotonic()
            if left <= 0:
                raise DbmcError(f"host {self.host_id}: no {what} within {timeout:g} s")
            self.pump(min(left, 1.0))
        self.cpu_start = time.process_time()

    def run_lockstep(self, begun: bool = False) -> None:
        """Step to the last round; ``begun``: the agents already entered
        their first round (a rejoin: ``AgentSet.begin_at``)."""
        agents, rounds, out = self.agents, self.cfg.rounds, self.outages
        if not begun:
            agents.begin()
        agents.publish(self.puts)
        self.digests.add(agents, agents.k, None)
        while agents.k < rounds:
            stuck = time.monotonic()
            while out.recovering or self.holds.held or not agents.ready():
                self.pump(RESEND_S / 4)
                out.recover(agents, self.puts)
                stuck = out.resend_if_stuck(agents, self.puts, stuck)
            agents.step_lockstep()
            agents.publish(self.puts)
            self.digests.add(agents, agents.k, None)
            self.pump(0)

    def run_realtime(self, t0: float, begun: bool = False) -> None:
        """Tick every Δ/speed wall seconds from t0, on this host's clock
        (``agent.clocks.HostClock``); a tick late by more than a period skips
        to the current one (counted as missed ticks). Announced epochs are
        taken in at the tick after their delivery. ``begun``: the agents
        already entered their first round (a rejoin at round R: R is
        published at once if its time has passed, and the ticks from it to
        the current one are missed)."""
        agents, cfg, clock = self.agents, self.cfg, self.agents.clock
        if clock.announced:
            assert cfg.clocks is not None
            self.announcements = Announcements(cfg.clocks, cfg.clock_row, t0, cfg.speed)
        if not begun:
            agents.begin()
        self._sleep_until(clock.wall_of(agents.k, t0))
        agents.publish(self.puts)
        self.digests.add(agents, agents.k, None)
        while agents.k < cfg.rounds:
            self._sleep_until(clock.wall_of(agents.k + 1, t0))
            if self.announcements is not None:
                epoch = self.announcements.due(time.time())
                if epoch is not None:
                    clock.restart(agents.k, epoch)
            k_from, held = agents.k + 1, agents.x.copy()
            agents.step_realtime(clock.due(time.time(), t0))
            agents.publish(self.puts)
            self.digests.add(agents, k_from, held)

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
                self.outages.recover(self.agents, self.puts)
                stuck = self.outages.resend_if_stuck(self.agents, self.puts, stuck)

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
            dropped=dict(a.dropped)
            | ({"foreign_ctrl": self.foreign_ctrl} if self.foreign_ctrl else {})
            | ({"announce_lost": self.announcements.lost} if self.announcements is not None else {}),
            malformed_ctrl=self.malformed_ctrl,
            missed_ticks=a.missed_ticks,
            late=a.view.late,
            lost=dict(a.view.lost),
            peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            cpu_s=time.process_time() - self.cpu_start,
            wall_s=wall,
            reason=reason,
        )


def fetch_config(
    session: zenoh.Session, run: str, host_id: str, timeout: float
) -> tuple[HostSlice, str | None]:
    """This host's slice from the orchestrator's queryable, retried until
    ``timeout``, and the orchestrator's session id (who replied). The query
    is stamped: the orchestrator takes this host's digests and stats from
    the session that asked for its slice only."""
    return net.fetch_from(
        session,
        keys.config_selector(run, host_id),
        HostSlice.decode,
        timeout,
        f"host {host_id}: no config",
        "is dbmc launch running?",
        net.own_stamp(session, keys.host(run, host_id, "stats")),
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
    args.config_timeout, run_wait = timeouts(args)
    with net.open_client(args.connect, args.config_timeout, secure=sec) as session:
        net.wait_run(session, args.run, run_wait, ", ".join(args.connect))
        if args.host == "auto":
            args.host = claim_host(session, args.run, args.config_timeout)
        rejoin = None
        if args.rejoin:
            rejoin, orchestrator = fetch_rejoin(session, args.run, args.host, args.config_timeout)
            piece = rejoin.slice
        else:
            piece, orchestrator = fetch_config(session, args.run, args.host, args.config_timeout)
        cfg = HostConfig.from_slice(piece)
        rejoin_round = None if rejoin is None else rejoin.round
        host = Host(session, args.run, args.host, cfg, orchestrator, args.router_window, rejoin_round)
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, host.inbox.on_signal)
        held = host.declare()
        reason = "done"
        try:
            if rejoin is not None:
                host.wait_restart(args.start_timeout)
                if cfg.clock == "lockstep":
                    host.run_lockstep(begun=True)
                else:
                    host.run_realtime(rejoin.t0, begun=True)
            else:
                start = host.wait_start(args.start_timeout)
                if cfg.clock == "lockstep":
                    host.run_lockstep()
                else:
                    host.run_realtime(start.t0)
        except Stopped as stop:
            reason = stop.reason
        host.stats_pub.put(host.stats(reason, time.monotonic() - t_begin).encode())
        if not host.outages.orchestrator_gone:  # no one left to wait for otherwise
            host.linger(LINGER_S)
        for entity in reversed(held):
            entity.undeclare()
    return 0 if reason in ("done", "stopped by the orchestrator") else 130 if reason == "interrupted" else 1
