"""The orchestrator: one run of a swarm of agent hosts, from a prepared scenario.

1. Embed a Zenoh router on a free loopback port (or join ``connect``, the
   nearest of several routers) and declare what the run serves
   (``orchestrator.control``: the config, free slices, the truth, the
   orchestrator's token).
2. Start the recorder, if any, and wait for its token
   (``orchestrator.recorder_watch``); spawn the agent hosts
   (``orchestrator.procs``) and wait until every host's token is up (one
   per host, its agents' life; or name the missing ones, ``orchestrator.hosts``).
3. Publish the truth of every source set and ``ctrl/start`` (t0); follow
   the run (``orchestrator.follow``: from the hosts' digests, so the recorder
   is the only process that takes every state; from every state when a
   host's death may become faults and no recorder of ours can tell its
   agents' last rounds, or the clock is realtime) and announce timeline
   events and scheduled faults as they take effect
   (``orchestrator.timeline``). Meanwhile, every ``CHECK_S``:
   - a ``connect`` router that went away is waited for
     (``orchestrator.router``);
   - the recorder is watched like a host (``orchestrator.recorder_watch``;
     one per region, ``orchestrator.regions``);
   - a host that dies becomes a crash and a kill of its agents, announced
     at once (``orchestrator.deaths``; ``on_host_failure`` stop: the run
     fails);
   - a dead host may rejoin once the kill took effect
     (``orchestrator.rejoin_protocol``);
   - a digest missing while its host is alive is asked for again;
   - rounds that stopped coming fail the run, naming what is missing
     (``orchestrator.stall_watch``).
4. Collect the hosts' stats, publish ``ctrl/stop`` (``published``: every
   state any incarnation of a host sent, one that never sent its stats
   counted by what was seen of it), wait for the recorder (``ctrl/stop``
   again if it comes back from a cut after it); fewer states recorded than
   published fails the run naming the recorder, the counts and its cuts,
   unless ``recorder_optional`` (then noted).
5. Followed from digests, the states of the recorded rounds
   (``Result.rec_x``), when wanted (``Options.states``: ``--out``,
   ``--plot``): from the recording our recorder wrote, read once it has
   exited (``orchestrator.recording``); without one (``--no-record``, an
   external recorder) the digests carried them.

A second orchestrator on a live run id refuses at start (``DbmcError``).

Every process started here is reaped on the way out, whatever happened.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import net
from dbmc import runconfig
from dbmc.messages import TruthMessage
from dbmc.perturb import Perturbation
from dbmc.result import Result
from dbmc.scenario import Prepared
from dbmc.trajectory import Trajectory
from net.watch import TOKEN_GRACE_S
from orchestrator import epochs, follow, recording
from orchestrator.collector import DigestCollector
from orchestrator.control import POLL_S, ControlPlane
from orchestrator.deaths import HostDeaths
from orchestrator.hosts import Roster
from orchestrator.procs import Spawner, SwarmFailed
from orchestrator.recorder_watch import RecorderWatch
from orchestrator.regions import Recorders, Region
from orchestrator.rejoin_protocol import RejoinProtocol
from orchestrator.router import RouterWatch
from orchestrator.stall_watch import STALL_TIMEOUT_S, StallWatch
from orchestrator.timeline import Timeline

#: After a host's token vanishes, the orchestrator waits TOKEN_GRACE_S for its
#: stats or exit code before calling it dead. A host that exits with an error
#: is dead at once. So a dead host is detected within TOKEN_GRACE_S + CHECK_S
#: of its token's loss (docs/faults.md: 2 s).
CHECK_S = 0.1


@dataclass
class Options:
    run: str
    procs: int
    connect: list[str] | None = None  # routers to join, the nearest first
    listen: str | None = None  # the embedded router's endpoint (default: a free loopback port)
    secure: Path | None = None  # mutual TLS and access control with the certificates here
    startup_timeout: float = 60.0
    external_hosts: bool = False
    record: Path | None = None  # spawn the recorder writing this MCAP file
    recorder_args: list[str] = field(default_factory=list)
    external_recorder: bool = False
    recorder_optional: bool = False  # the run goes on when the recorder is lost
    restart_recorder: bool = False  # a lost recorder is replaced (continuation file)
    regions: list[Region] = field(default_factory=list)  # one recorder each (--recorders per-router)
    router_window: float = net.ROUTER_WINDOW_S  # a --connect router may be away this long
    progress: Callable[[int, int], None] | None = None  # (rounds complete, rounds)
    on_host_failure: str = "continue"  # continue: a dead host's agents are killed; stop: the run fails
    band: float | None = None  # a settle band the summary measures besides the default ones
    restart_hosts: bool = False  # a host we started that died is started again with --rejoin
    stall_timeout: float = STALL_TIMEOUT_S  # a lockstep run stuck this long with every host alive fails
    # The recorded rounds' states are wanted (--out, --plot): followed from
    # digests with our recorder, read back from the recording after the run.
    states: bool = True


@dataclass
class Outcome:
    reason: str  # done, interrupted, failed
    result: Result | None
    hosts: dict[str, dict[str, Any]]
    collector: dict[str, Any]
    endpoint: str
    wall_s: float
    run_s: float  # from ctrl/start to the last round assembled
    startup_s: float  # from the run's session opening to ctrl/start (hosts and recorder up)
    error: str = ""
    recorder: str = ""  # what the recorder printed
    host_failures: list[dict[str, Any]] = field(default_factory=list)  # a rejoined host's with "rejoin"
    published: int = 0  # states every incarnation of every host sent, dead ones' up to their death
    recordings: list[str] = field(default_factory=list)  # the recording and its continuations
    notes: list[str] = field(default_factory=list)  # faults the run lived through


def truth_messages(p: Prepared, traj: Trajectory) -> list[TruthMessage]:
    """One truth message per source set of the run, with the round it applies from."""
    sets = [(0, tuple(p.truth.sources))]
    sets += [(e.round, tuple(e.sources)) for e in p.events if e.sources is not None]
    return [runconfig.truth_message(k, p.scenario.run.dt, src, traj.truth_for(src)) for k, src in sets]


class Swarm:
    """The orchestrator's side of one run (``run()`` once): the run loop over its parts."""

    def __init__(self, p: Prepared, opts: Options) -> None:
        self.p, self.opts = p, opts
        sc = p.scenario
        bounds = Perturbation(
            sc.perturbation, p.topo.weight, p.topo.link_keys if sc.perturbation.active else p.topo.weight
        ).bounds
        self.traj = Trajectory(
            p.topo,
            p.gain,
            sc.run.dt,
            p.truth.sources,
            p.rounds,
            p.events,
            sc.run.record_budget_mb * 1e6,
            bounds,
            p.faults,
            opts.band,
            p.x0,
            lag=p.links.d_max,
        )
        self.notes: list[str] = []
        self.roster = Roster(p, opts.procs)
        self.follow = follow.choose(p, opts, self.roster.agents(), self.traj, TOKEN_GRACE_S)
        self.collector = self.follow.collector
        # An embedded router is this process: losing it is losing the orchestrator (window 0).
        self.spawner = Spawner(opts.secure, opts.router_window if opts.connect else 0.0)
        self.control = ControlPlane(p, opts, self.roster, self.follow, truth_messages(p, self.traj))
        self.timeline = Timeline(p, self.traj, self.collector, self.control)
        self.router = RouterWatch(
            bool(opts.connect), opts.router_window, self.control, self.roster, self.notes
        )
        self.recorder = Recorders(
            [
                RecorderWatch(
                    opts, self.spawner, self.control, self.follow, self.router, self.notes, TOKEN_GRACE_S, r
                )
                for r in (opts.regions or [None])
            ],
            opts,
        )
        self.deaths = HostDeaths(p, self.roster, self.follow, self.timeline, self.control)
        self.rejoins = RejoinProtocol(
            p, opts, self.roster, self.follow, self.timeline, self.control, self.spawner, self.notes
        )
        self._t_start: float | None = None  # ctrl/start went out (monotonic)
        self.run_s = 0.0
        self.startup_s = 0.0

    def run(self) -> Outcome:
        t_begin = time.monotonic()
        reason, error = "done", ""
        with contextlib.ExitStack() as stack:
            stack.enter_context(self.spawner)  # reaps every child, last
            stack.enter_context(self.control.open())
            self.follow.connect(self.control)
            try:
                self.recorder.start(self._pump)
                self._start_hosts()
                self._wait_agents()
                self.control.start()
                self._t_start = time.monotonic()
                self.startup_s = self._t_start - t_begin
                stack.enter_context(epochs.announcing(self.p, self.control))
                self._follow()
                self._collect_stats(timeout=10.0)
            except SwarmFailed as exc:
                reason, error = "failed", str(exc)
            except KeyboardInterrupt:
                reason = "interrupted"
            if reason != "done":
                if self._t_start is not None and not self.run_s:
                    self.run_s = time.monotonic() - self._t_start
                self.roster.terminate()
                self._collect_stats(timeout=2.0)
            by_host = self.roster.published_by_host(self.follow)
            published = sum(by_host.values())
            self.control.stop(reason, published, by_host)
            self.roster.wait(timeout=10.0)
            self.recorder.wait(self._pump)
            recorder = self.recorder.output()
            if reason == "done" and self.recorder.failed(by_host, self.router.outages):
                reason, error = "failed", self.recorder.failure(by_host)
            foreign = self._cross_check(published)
            if foreign is not None:  # the cause, before what it led to
                reason, error = "failed", foreign + (f"\n(and: {error})" if error else "")
        result, reason, error = self._result(reason, error)
        return Outcome(
            reason,
            result,
            self.roster.stats,
            {**self.follow.counts(), "dropped": self._dropped()},
            self.control.endpoint,
            time.monotonic() - t_begin,
            self.run_s,
            self.startup_s,
            error,
            recorder,
            [*self.rejoins.rejoined, *self.roster.failures.values()],
            self.roster.published(self.follow),
            self.recorder.recordings(),
            self.notes,
        )

    def _cross_check(self, published: int) -> str | None:
        """Our recording against the hosts' stats (when every host sent its
        own: a dead one's count is what was seen of it) and, on a run without
        faults followed from digests, their per-round extremes
        (``RecorderWatch.cross_check``)."""
        roster, col = self.roster, self.collector
        reported = not roster.failures and all(h in roster.stats for h in roster.hosts)
        clean = self.follow.by_digest and col.done and not self.timeline.schedule and reported
        digests = (col.max_e, col.min_e) if clean and isinstance(col, DigestCollector) else None
        stop = self.control.stop_sent
        return self.recorder.cross_check(published if reported else None, stop, digests)

    def _result(self, reason: str, error: str) -> tuple[Result | None, str, str]:
        """The run's trajectory (partial: the rounds assembled before a
        failure), with the recorded rounds' states where they are wanted."""
        if not self.collector.done:
            partial = self.collector.next > 1 and reason == "failed"
            return (self.traj.result(partial=True) if partial else None), reason, error
        result = self.traj.result()
        if self.follow.from_recording and reason == "failed":
            return result, reason, error  # no files of a failed run: its recording is not read
        if self.follow.from_recording and not self.opts.states:
            # The summary needs x(0) only: the scenario's, which every agent published at round 0.
            return dataclasses.replace(result, x0=self.p.x0.copy()), reason, error
        if self.follow.from_recording:
            assert self.opts.record is not None
            roster = self.roster
            reported = all(h in roster.stats or h in roster.failures for h in roster.hosts)
            try:
                result = recording.with_states(
                    result,
                    self.p,
                    self.timeline.schedule,
                    self.opts.record,
                    roster.published(self.follow),
                    reported,
                )
            except SwarmFailed as exc:
                return None, "failed", str(exc)
        return result, reason, error

    def _dropped(self) -> dict[str, int]:
        """What the collector dropped by reason, and the hosts' reports dropped (``Roster.dropped``)."""
        return dict(self.collector.dropped) | self.roster.dropped()

    # -- the run's steps ----------------------------------------------------------
    def _start_hosts(self) -> None:
        if self.opts.external_hosts:
            return
        for h in self.roster.hosts:
            self.roster.spawn(h, self.spawner, self.control.endpoint, self.opts.run)

    def _wait_agents(self) -> None:
        timeout = self.opts.startup_timeout
        deadline = time.monotonic() + timeout
        while not self.roster.all_up():
            self._check_hosts(started=False)
            if time.monotonic() > deadline:
                raise SwarmFailed(self.roster.missing(timeout, self.opts.run))
            self._pump(0.1)

    def _follow(self) -> None:
        """Assemble rounds until the last one is in, watching the hosts, the
        router and the recorder every CHECK_S."""
        col, rounds, progress = self.collector, self.p.rounds, self.opts.progress
        last_check = 0.0
        stalls = StallWatch(
            self.p, col, self.roster, self.router, self.rejoins, self.opts.stall_timeout, time.monotonic()
        )
        self.rejoins.following = True
        while not col.done:
            before = col.next
            if not self.timeline.take(self.control.burst()):
                time.sleep(POLL_S)
            now = time.monotonic()
            if col.next != before:
                stalls.progressed(now, col.next - before)
            if now - last_check > CHECK_S:
                last_check = now
                self._pump(0)
                self.router.check(now)
                self.recorder.check(now)
                self._check_hosts(started=True)
                self.rejoins.check(now)
                self.rejoins.restart_dead()
                if not self.router.away:  # what a router outage lost is asked for once it is back
                    skip = set(self.roster.failures) | set(self.roster.lost)
                    self.timeline.take(self.follow.refetch(now, stalls.at, skip))
                stalls.check(now)
                if progress is not None:
                    progress(col.next, rounds + 1)
        self.rejoins.following = False
        assert self._t_start is not None
        self.run_s = time.monotonic() - self._t_start
        if progress is not None:
            progress(col.next, rounds + 1)

    def _check_hosts(self, started: bool) -> None:
        keep_going = self.opts.on_host_failure == "continue"
        self.roster.check(started, TOKEN_GRACE_S, keep_going, self.deaths.died)

    def _collect_stats(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        wanted = self.roster.live()
        while any(h not in self.roster.stats for h in wanted) and time.monotonic() < deadline:
            if self.roster.all_gone():
                self._pump(0.2)  # a last chance for stats already on the way
                return
            self._pump(0.1)

    def _pump(self, timeout: float) -> None:
        """What the control plane heard, to the part it concerns."""
        for kind, name, data in self.control.items(timeout):
            if kind == "up":
                self.roster.up(name)
            elif kind == "down":
                self.roster.down(name, not self.opts.connect or net.router_connected(self.control.session))
            elif kind in ("stats", "foreign_stats"):
                self.roster.take_stats(name, data, kind == "stats")
            elif kind == "recorder":
                self.recorder.token(data.decode(), name == "up")
            elif kind == "rejoin":
                for query in self.control.rejoin_queries():
                    self.rejoins.answer(query)
