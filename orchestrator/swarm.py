"""The orchestrator: one run of a swarm of agent hosts, from a prepared scenario.

1. Embed a Zenoh router on a free loopback port (or join ``connect``, the
   nearest of several routers).
2. Serve the run config on ``ctrl/config`` (a host's slice for
   ``?host=H``, the public description without parameters), free slices on
   ``ctrl/claim`` (external hosts started with ``--host auto``; each slice
   answered once) and the truth on ``truth``; hold a liveliness token on
   ``ctrl/orchestrator`` (agent hosts stop when it vanishes).
3. Start the recorder, if any, and wait for its token; spawn the agent hosts
   and wait until every agent's token is up (or name the missing ones).
4. Publish the truth of every source set and ``ctrl/start`` (t0); follow
   the run (``orchestrator.collector``: from the hosts' digests on
   ``host/*/digest``, so the recorder is the only process that takes every
   state; from every state when a host's death may become faults and no
   recorder of ours can tell its agents' last rounds, or the clock is
   realtime) and announce timeline events and scheduled faults
   (``event/<kind>``) as they take effect. A digest missing while its host
   is alive (lost with a router) is asked for again (``_refetch``).
   A host that dies meanwhile (``on_host_failure`` continue) becomes a crash
   and a kill of its agents, announced at once (``_host_died``; on the
   digest path its agents' last rounds and states come from the recorder's
   ``recorder/heard`` and the live hosts get their new digest truth). Once the
   kill took effect the host may rejoin (``_rejoin``): a new process for it
   (``dbmc agent --rejoin``, or one started here with ``restart_hosts``)
   asks on ``ctrl/rejoin``; every live host is held after its current round
   (``host/<H>/hold``), the restart round R is after all of them and after
   the kill, and once the new process's tokens are up its agents' restart
   at R is announced on ``event/restart`` (which releases the holds).
   Watch the recorder like a host (its process, its token): gone, the run
   fails naming it and the states lost, unless ``recorder_optional``;
   ``restart_recorder`` starts a new one on the continuation file
   ``RUN.<n>.mcap``. Our own recorder's token gone while its process runs is
   a stall (the router cut it off): it comes back by itself, and step 5
   judges its states. A ``connect`` router that goes away is waited for
   (``router_window``): every session reconnects by itself (``net``), and
   agents' tokens lost with it are not hosts dying.
5. Collect the hosts' stats, publish ``ctrl/stop`` (``published``: every
   state any incarnation of a host sent, one that never sent its stats
   counted by what the collector saw of it), wait for the recorder
   (``ctrl/stop`` again if it comes back from a cut after it); fewer states
   recorded than published fails the run naming the recorder, the counts
   and its cuts, unless ``recorder_optional`` (then noted).
6. Followed from digests, the states of the recorded rounds
   (``Result.rec_x``), when wanted (``Options.states``: ``--out``,
   ``--plot``): from the recording our recorder wrote, read once it
   has exited; without one (``--no-record``, an external recorder) the
   digests carried them.

A second orchestrator on a live run id refuses at start (``DbmcError``).

Every process started here is reaped on the way out, whatever happened.
"""

from __future__ import annotations

import contextlib
import dataclasses
import queue
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import zenoh

import net
from dbmc import digest as digest_mod
from dbmc import keys, runconfig
from dbmc.codec import MessageError
from dbmc.errors import DbmcError
from dbmc.faults import PublishPlan
from dbmc.messages import (
    REJOIN_LATER,
    Claim,
    DigestTruth,
    EventMessage,
    Heard,
    Held,
    HostStats,
    Rejoin,
    RunDescription,
    Start,
    Stop,
    TimelineEntry,
    TruthMessage,
    decode_heard,
)
from dbmc.perturb import Perturbation
from dbmc.result import Result
from dbmc.scenario import Prepared
from dbmc.topology import split
from dbmc.trajectory import Trajectory
from dbmc_io import reader
from dbmc_io.layout import continuation
from dbmc_io.rebuild import trajectory
from net import batch, security
from orchestrator import procs
from orchestrator.collector import DigestCollector, StateCollector
from orchestrator.procs import HostProc, describe_agents, exit_text, tail

#: After a host's tokens vanish, wait this long for its stats or exit code
#: before calling it dead (the stats and the tokens travel separately). A
#: host that exits with an error is dead at once. So a dead host is detected
#: within GRACE_S + CHECK_S of its tokens' loss (the README's bound: 2 s).
GRACE_S = 1.5
CHECK_S = 0.1
#: The collector's poll period when nothing is waiting, and the most
#: messages it takes in one go before it looks at the hosts again (states
#: or digests: a digest holds many rounds).
POLL_S = 0.001
BURST = 4096
#: Once every host has sent its stats, rounds still missing after this long
#: are lost for good.
STALL_S = 5.0
#: When a host died: take states in until none came for this long before
#: reading the last round seen from each of its agents.
DRAIN_S = 0.25
#: Seconds a realtime run starts after ctrl/start, so every host has it by t0.
REALTIME_LEAD_S = 0.5
#: A live host answers a rejoin's hold (``host/<H>/hold``) within this long
#: (it answers between two steps, in milliseconds).
HOLD_S = 5.0
#: A live host's digest missing this long (or one missing before others that
#: came) is asked for again from the host, at most this often per host.
REFETCH_S = 1.0


class SwarmFailed(Exception):
    """The run cannot go on: a host died, agents never came up, ..."""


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
    router_window: float = net.ROUTER_WINDOW_S  # a --connect router may be away this long
    progress: Callable[[int, int], None] | None = None  # (rounds complete, rounds)
    on_host_failure: str = "continue"  # continue: a dead host's agents are killed; stop: the run fails
    band: float | None = None  # a settle band the summary measures besides the default ones
    restart_hosts: bool = False  # a host we started that died is started again with --rejoin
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
    """The orchestrator's side of one run (``run()`` once)."""

    def __init__(self, p: Prepared, opts: Options) -> None:
        self.p, self.opts, self.run_id = p, opts, opts.run
        self.hosts = {
            f"h{h}": HostProc(f"h{h}", agents) for h, agents in enumerate(split(p.topo, opts.procs))
        }
        self.host_of = {p.topo.ids[i]: hp.host_id for hp in self.hosts.values() for i in hp.agents}
        sc = p.scenario
        bounds = Perturbation(
            sc.perturbation, p.topo.weight, p.topo.link_keys if sc.perturbation.active else p.topo.weight
        ).bounds
        self.schedule = p.faults
        self.failures: dict[str, dict[str, Any]] = {}  # dead host -> what was done about it
        self._dynamic: set[int] = set()  # id() of faults announced when a host died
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
        # The rule of orchestrator.collector: digests, unless a host's death
        # becomes faults that only the states would show: no recorder of ours
        # that stays to be asked for them (none, or one the run may lose), or
        # a realtime run.
        steady = opts.record is not None and not (opts.recorder_optional or opts.restart_recorder)
        self.by_digest = opts.on_host_failure == "stop" or (steady and sc.run.clock == "lockstep")
        # States of the recorded rounds from the digests only when no recording of ours has them.
        self.sampled = self.by_digest and opts.record is None
        # The digests' truth rows under faults (dbmc.digest); None: the truth messages'.
        self.rows = digest_mod.truth_rows(p, p.faults) if self.by_digest and p.faults else None
        self.digest_version = 0
        self.heard: dict[str, dict[int, Heard]] = {}  # dead host -> what the recorder held of its agents
        self.fills: dict[str, tuple[int, np.ndarray]] = {}  # dead host -> (first round, states) filled in
        self.refetched = 0  # digests asked for again from their hosts
        self._asked: dict[str, float] = {}  # host -> when its digests were last asked for again
        self.truth_sent: dict[str, tuple[net.Stamped, bytes]] = {}  # host -> its latest DigestTruth
        self.truth_pubs: dict[str, net.Stamped] = {}  # host -> the publisher of its DigestTruth
        self.collector: StateCollector | DigestCollector
        if self.by_digest:
            self.collector = DigestCollector(
                {h: hp.agents for h, hp in self.hosts.items()}, self.traj, p.rounds, self.sampled
            )
        else:
            self.collector = StateCollector(
                {keys.state(self.run_id, nid): i for i, nid in enumerate(p.topo.ids)},
                self.traj,
                p.rounds,
                hold=sc.run.clock == "realtime",
                plan=PublishPlan(p.faults, p.topo.n, p.rounds) if p.faults else None,
            )
        self._event_pubs: dict[str, net.Stamped] = {}  # event kind -> its publisher
        # Slices a --host auto host may claim: only external hosts', each once.
        self.unclaimed = list(self.hosts) if opts.external_hosts else []
        self.claim_lock = threading.Lock()
        self.ctrl: queue.SimpleQueue[tuple[str, str, bytes]] = queue.SimpleQueue()
        self.alive: set[str] = set()
        self.lost: dict[str, float] = {}  # host -> when its first token vanished
        self.stats: dict[str, dict[str, Any]] = {}
        self.malformed_stats = 0
        self.recorder_up = False
        self.recorder_part = 0
        self.recorder_lost_at: float | None = None  # when our recorder was seen gone
        self.recorder_watched = True
        self.router_lost: float | None = None  # when our session lost the router
        self.router_outages = 0
        self.published = 0
        self.notes: list[str] = []
        self.recorder: subprocess.Popen[bytes] | None = None
        self.recorder_err: IO[bytes] | None = None
        self.endpoint = ""
        self.run_s = 0.0
        self.recorder_lapses: list[tuple[int, float]] = []  # (round, seconds) our recorder's token was away
        self.recorder_down: tuple[int, float] | None = None  # (round, when) it went, while away
        self.recorder_shown = False  # this recorder process's token was up
        self.stop_sent: bytes | None = None  # ctrl/stop as published, for a recorder that missed it
        # Rejoins (``_rejoin``): queries on ctrl/rejoin, answered on this thread.
        self.rejoin_queries: queue.SimpleQueue[zenoh.Query] = queue.SimpleQueue()
        self.following = False  # between ctrl/start and the last round: a host may rejoin
        self.died_at: dict[str, float] = {}  # host -> when it was seen dead (monotonic)
        self.rejoining: dict[str, dict[str, Any]] = {}  # host -> its restart, until its tokens are up
        self.rejoined: list[dict[str, Any]] = []  # failures of hosts that came back, with "rejoin"
        self.dead_published: dict[str, int] = {}  # host -> states of its dead incarnations
        self.respawned: set[str] = set()  # dead hosts started again (restart_hosts)
        self.retired: list[subprocess.Popen[bytes]] = []  # processes of dead incarnations

    # -- Zenoh callbacks: enqueue only --------------------------------------
    def _on_alive(self, sample: zenoh.Sample) -> None:
        kind = "up" if sample.kind == zenoh.SampleKind.PUT else "down"
        self.ctrl.put((kind, keys.node_of_alive_key(str(sample.key_expr)), b""))

    def _on_recorder(self, sample: zenoh.Sample) -> None:
        self.ctrl.put(("recorder", "up" if sample.kind == zenoh.SampleKind.PUT else "down", b""))

    def _on_stats(self, sample: zenoh.Sample) -> None:
        self.ctrl.put(("stats", keys.host_of_stats_key(str(sample.key_expr)), sample.payload.to_bytes()))

    def _on_config(self, query: zenoh.Query) -> None:
        host = query.parameters.get("host")
        if host is None:
            query.reply(query.key_expr, self.describe)
        elif host in self.slices:
            with self.claim_lock:  # a host named on its command line is no longer free
                if host in self.unclaimed:
                    self.unclaimed.remove(host)
            query.reply(query.key_expr, self.slices[host])
        else:
            query.reply_err(f"run {self.run_id} has no host {host!r}; its hosts: {', '.join(self.hosts)}")

    def _on_claim(self, query: zenoh.Query) -> None:
        """A free slice for a ``--host auto`` host. Queries may be answered on
        several Zenoh threads at once: the lock gives each slice to one only."""
        with self.claim_lock:
            host = self.unclaimed.pop(0) if self.unclaimed else None
        if host is not None:
            query.reply(query.key_expr, Claim(host).encode())
        elif self.opts.external_hosts:
            query.reply_err(f"run {self.run_id}: all {len(self.hosts)} host slices are taken (--procs)")
        else:
            query.reply_err(f"run {self.run_id} starts its own hosts; launch it with --external-hosts")

    def _on_rejoin(self, query: zenoh.Query) -> None:
        """A dead host's new process asks to rejoin: answered by ``_rejoin``
        on the run's thread (it holds the hosts and changes the schedule)."""
        self.rejoin_queries.put(query)
        self.ctrl.put(("rejoin", "", b""))

    def _on_truth(self, query: zenoh.Query) -> None:
        for msg in self.truths:
            query.reply(query.key_expr, msg)

    # -- the run ------------------------------------------------------------
    def run(self) -> Outcome:
        t_begin = time.monotonic()
        reason, error = "done", ""
        with contextlib.ExitStack() as stack:
            self._stack = stack
            stack.callback(self._reap)
            session = stack.enter_context(self._session())
            self.session = session
            for entity in self._declare(session):
                stack.callback(entity.undeclare)
            try:
                self._start_recorder()
                self._start_hosts()
                self._wait_agents()
                self._start()
                self._follow()
                self._collect_stats(timeout=10.0)
            except SwarmFailed as exc:
                reason, error = "failed", str(exc)
            except KeyboardInterrupt:
                reason = "interrupted"
            if reason != "done":
                if hasattr(self, "_t_start") and not self.run_s:
                    self.run_s = time.monotonic() - self._t_start
                self._terminate_hosts()
                self._collect_stats(timeout=2.0)
            self._stop(reason)
            self._wait_hosts(timeout=10.0)
            self._wait_recorder()
            recorder = self._recorder_output()
            if reason == "done" and self._recorder_failed():
                reason, error = "failed", self._recorder_failure()
        if self.collector.done:
            result = self.traj.result()
            if self.by_digest and not self.sampled and not self.opts.states:
                # The summary needs x(0) only: the scenario's, which every agent published at round 0.
                result = dataclasses.replace(result, x0=self.p.x0.copy())
            elif self.by_digest and not self.sampled:
                try:
                    result = self._states_from_recording(result)
                except SwarmFailed as exc:
                    reason, error, result = "failed", str(exc), None
        elif self.collector.next > 1 and reason == "failed":
            result = self.traj.result(partial=True)  # the rounds assembled before the failure
        else:
            result = None
        return Outcome(
            reason,
            result,
            self.stats,
            {**self.collector.counts(), **({"refetched": self.refetched} if self.by_digest else {}),
             "dropped": self._dropped()},
            self.endpoint,
            time.monotonic() - t_begin,
            self.run_s,
            error,
            recorder,
            [*self.rejoined, *self.failures.values()],
            self._published(),
            [str(continuation(self.opts.record, k)) for k in range(self.recorder_part + 1)]
            if self.opts.record is not None
            else [],
            self.notes,
        )

    def _dropped(self) -> dict[str, int]:
        """What the collector dropped by reason, and host stats that did not parse."""
        extra = {"malformed_stats": self.malformed_stats} if self.malformed_stats else {}
        return dict(self.collector.dropped) | extra

    @contextlib.contextmanager
    def _session(self) -> Iterator[zenoh.Session]:
        o = self.opts
        sec = security.of(o.secure, "orchestrator")
        if sec is not None:
            for role in ["recorder", *self.hosts]:
                sec.for_role(role)
        if o.connect:
            self.endpoint = ",".join(o.connect)  # also the children's --connect
            session = net.open_client(o.connect, o.startup_timeout, secure=sec)
        else:
            acl = None
            if sec is not None:
                ids = self.p.topo.ids
                nodes = {h: [ids[i] for i in hp.agents] for h, hp in self.hosts.items()}
                acl = security.acl(self.run_id, nodes)
            session, self.endpoint = net.open_router(listen=o.listen, secure=sec, acl=acl)
        with session:
            yield session

    def _declare(self, s: zenoh.Session) -> list[Any]:
        run, p = self.run_id, self.p
        self.describe = runconfig.describe(p, run).encode()
        restarts = runconfig.restart_states(p)
        truths = truth_messages(p, self.traj)
        every = self.traj.stride if self.sampled else 0
        self.truth_list, self.every = truths, every  # a rejoining host's slice is built later
        self.slices = {
            h: runconfig.host_slice(
                p,
                run,
                [int(i) for i in hp.agents],
                truths,
                every,
                restarts,
                self.by_digest,
                None if self.rows is None else digest_mod.slices(self.rows, hp.agents),
            ).encode()
            for h, hp in self.hosts.items()
        }
        self.truths = [t.encode() for t in truths]
        lv = s.liveliness()
        self._refuse_clash(s)
        self.pub_truth = s.declare_publisher(keys.truth(run), **net.RELIABLE)
        self.pub_start = net.Stamped(s.declare_publisher(keys.ctrl(run, "start"), **net.RELIABLE))
        self.pub_stop = net.Stamped(s.declare_publisher(keys.ctrl(run, "stop"), **net.RELIABLE))
        # One feed, by the rule of orchestrator.collector: the digests or every state.
        if self.by_digest:
            self.feed = s.declare_subscriber(keys.hosts(run, "digest"), zenoh.handlers.FifoChannel(1 << 14))
        else:
            self.feed = s.declare_subscriber(keys.states(run), zenoh.handlers.FifoChannel(1 << 16))
        return [
            self.feed,
            s.declare_subscriber(keys.hosts(run, "stats"), self._on_stats),
            lv.declare_subscriber(keys.alive_all(run), self._on_alive, history=True),
            lv.declare_subscriber(keys.recorder_alive(run), self._on_recorder, history=True),
            s.declare_queryable(keys.ctrl(run, "config"), self._on_config),
            s.declare_queryable(keys.ctrl(run, "claim"), self._on_claim),
            s.declare_queryable(keys.ctrl(run, "rejoin"), self._on_rejoin),
            s.declare_queryable(keys.truth(run), self._on_truth),
            self.pub_truth,
            self.pub_start,
            self.pub_stop,
            lv.declare_token(keys.ctrl(run, "orchestrator")),
        ]

    def _refuse_clash(self, s: zenoh.Session) -> None:
        """Refuse a run id another orchestrator holds on this router (its token is up)."""
        key = keys.ctrl(self.run_id, "orchestrator")
        if not self.opts.connect or not net.token_present(s, key):  # an embedded router is ours alone
            return
        what = ""
        for reply in s.get(keys.ctrl(self.run_id, "config"), timeout=2.0):
            if reply.ok is not None:
                with contextlib.suppress(MessageError):
                    d = RunDescription.decode(reply.ok.payload.to_bytes())
                    what = f" (scenario {d.scenario.get('name')!r}, {len(d.ids)} agents)"
                    break
        raise DbmcError(
            f"run {self.run_id!r} is already live on {self.endpoint}: another orchestrator{what} "
            f"holds {key}; pick another --run-id, or wait for that run to end"
        )

    def _tempfile(self, what: str) -> IO[bytes]:
        # Closed with the run's ExitStack, after the children are reaped.
        return self._stack.enter_context(tempfile.TemporaryFile(prefix=f"dbmc-{what}-"))

    def _spawn(self, args: list[str], what: str) -> tuple[subprocess.Popen[bytes], IO[bytes]]:
        err = self._tempfile(what)
        if self.opts.secure is not None:
            args = [*args, "--secure", str(self.opts.secure)]
        return procs.spawn(args, err), err

    def _start_recorder(self) -> None:
        o = self.opts
        if o.record is None and not o.external_recorder:
            return
        if o.record is not None:
            self._spawn_recorder(o.recorder_args)
        deadline = time.monotonic() + o.startup_timeout
        while not self.recorder_up:
            if self.recorder is not None and self.recorder.poll() is not None:
                raise SwarmFailed(
                    f"the recorder {exit_text(self.recorder.returncode)} before the run started; "
                    f"last lines of its stderr:\n{tail(self.recorder_err)}"
                )
            if time.monotonic() > deadline:
                raise SwarmFailed(
                    f"no recorder token on {keys.recorder_alive(self.run_id)} within "
                    f"{o.startup_timeout:g} s (--startup-timeout); run with --no-record to go without"
                )
            self._pump_ctrl(0.1)

    def _window(self) -> list[str]:
        """What the children are told of the router: an embedded one is this
        process, so losing it is losing the orchestrator (window 0)."""
        return ["--router-window", f"{self.opts.router_window if self.opts.connect else 0.0:g}"]

    def _spawn_recorder(self, extra: list[str]) -> None:
        assert self.opts.record is not None
        out = continuation(self.opts.record, self.recorder_part)
        cmd = ["recorder", "--connect", self.endpoint, "--run", self.run_id, "--out", str(out)]
        cmd += ["--part", str(self.recorder_part), *self._window()]
        self.recorder, self.recorder_err = self._spawn(cmd + extra, f"recorder{self.recorder_part}")

    def _start_hosts(self) -> None:
        if self.opts.external_hosts:
            return
        for hp in self.hosts.values():
            cmd = ["agent", "--connect", self.endpoint, "--run", self.run_id, "--host", hp.host_id]
            cmd += self._window()
            hp.proc, hp.stderr = self._spawn(cmd, hp.host_id)

    def _wait_agents(self) -> None:
        n, timeout = self.p.topo.n, self.opts.startup_timeout
        deadline = time.monotonic() + timeout
        while len(self.alive) < n:
            self._check_hosts(started=False)
            if time.monotonic() > deadline:
                missing = [nid for nid in self.p.topo.ids if nid not in self.alive]
                by_host: dict[str, list[str]] = {}
                for nid in missing:
                    by_host.setdefault(self.host_of[nid], []).append(nid)
                lines = "\n".join(
                    f"    host {h}: {len(v)} agent(s): {', '.join(v[:10])}{' ...' if len(v) > 10 else ''}"
                    for h, v in by_host.items()
                )
                raise SwarmFailed(
                    f"{len(missing)} of {n} agents did not come up within {timeout:g} s "
                    f"(--startup-timeout); no liveliness token on {keys.alive_all(self.run_id)} for:\n{lines}"
                )
            self._pump_ctrl(0.1)

    def _start(self) -> None:
        for msg in self.truths:
            self.pub_truth.put(msg)
        lead = REALTIME_LEAD_S if self.p.scenario.run.clock == "realtime" else 0.0
        self.t0 = time.time() + lead
        self.pub_start.put(Start(self.t0).encode())
        self._t_start = time.monotonic()

    def _put_event(self, msg: EventMessage) -> None:
        """An event on ``event/<kind>``, stamped as ctrl/* is (hosts and the
        recorder ignore unstamped ones) and reliable: a lost kill would leave
        the dead agents' neighbours waiting."""
        pub = self._event_pubs.get(msg.kind)
        if pub is None:
            key = keys.event(self.run_id, msg.kind)
            pub = net.Stamped(self.session.declare_publisher(key, **net.RELIABLE))
            self._stack.callback(pub.undeclare)
            self._event_pubs[msg.kind] = pub
        pub.put(msg.encode())

    def _announce(self, k: int) -> None:
        """Events of round k took effect (the collector has assembled round k)."""
        dt = self.p.scenario.run.dt
        for ev in self.traj.events_at(k):
            sources = None if ev.sources is None else tuple(ev.sources)
            for msg in runconfig.event_messages(TimelineEntry(k, k * dt, sources, ev.perturbation)):
                self._put_event(msg)
        for f in self.schedule.at(k):
            if id(f) in self._dynamic:
                continue  # announced when its host died
            msg = EventMessage(k, k * dt, f.kind, {"fault": f.spec.to_entry()})
            self._put_event(msg)

    def _follow(self) -> None:
        """Assemble rounds until the last one is in, watching the hosts.

        Digests or states are read from a FifoChannel on this thread, never by a Python
        callback: the embedded router delivers to this session, and a callback
        waiting for the GIL would hold up its routing for everyone."""
        col, sub, rounds = self.collector, self.feed, self.p.rounds
        last_check = 0.0
        progressed = self._progressed = time.monotonic()
        self.following = True
        while not col.done:
            before = col.next
            if not self._take(batch.drain(sub, BURST)):
                time.sleep(POLL_S)
            now = time.monotonic()
            if col.next != before:
                progressed = self._progressed = now
            if now - last_check > CHECK_S:
                last_check = now
                self._pump_ctrl(0)
                self._check_router(now)
                self._check_recorder(now)
                self._check_hosts(started=True)
                self._check_rejoins(now)
                self._restart_dead()
                self._refetch(now)
                self._check_stalled(now - progressed)
                if self.opts.progress is not None:
                    self.opts.progress(col.next, rounds + 1)
        self.following = False
        self.run_s = time.monotonic() - self._t_start
        if self.opts.progress is not None:
            self.opts.progress(col.next, rounds + 1)

    def _take(self, samples: list[Any]) -> int:
        """Digests or states into the collector; announce the events of the rounds it completed."""
        col = self.collector
        before = col.next
        col.add_many([str(x.key_expr) for x in samples], [x.payload.to_bytes() for x in samples])
        for k in range(before, col.next):
            self._announce(k)
        return len(samples)

    def _drain(self) -> None:
        """Every state already on its way in (a dead host's last ones
        included): until none has come for DRAIN_S."""
        quiet = time.monotonic()
        while time.monotonic() - quiet < DRAIN_S:
            if self._take(batch.drain(self.feed, BURST)):
                quiet = time.monotonic()
            else:
                time.sleep(POLL_S)

    def _pump_ctrl(self, timeout: float) -> None:
        try:
            item = self.ctrl.get(timeout=timeout) if timeout > 0 else self.ctrl.get_nowait()
            while True:
                self._on_ctrl_item(*item)
                item = self.ctrl.get_nowait()
        except queue.Empty:
            pass

    def _on_ctrl_item(self, kind: str, name: str, data: bytes) -> None:
        if kind == "up":
            self.alive.add(name)
            host = self.host_of.get(name)
            if host is not None and all(self.p.topo.ids[i] in self.alive for i in self.hosts[host].agents):
                self.lost.pop(host, None)
        elif kind == "down":
            self.alive.discard(name)
            host = self.host_of.get(name)
            if host is not None and (not self.opts.connect or net.router_connected(self.session)):
                self.lost.setdefault(host, time.monotonic())
        elif kind == "stats":
            try:
                self.stats[name] = HostStats.decode(data).to_obj()
            except MessageError:
                self.malformed_stats += 1
        elif kind == "recorder":
            self.recorder_up = name == "up"
            self._recorder_token(self.recorder_up)
        elif kind == "rejoin":
            self._answer_rejoins()

    def _check_hosts(self, started: bool) -> None:
        """Fail, naming the host, if one died (exit code, or its tokens gone
        without its stats)."""
        now = time.monotonic()
        for h, hp in self.hosts.items():
            if h in self.failures:
                continue
            code = None if hp.proc is None else hp.proc.poll()
            dead = code is not None and code != 0 and h not in self.stats
            since = self.lost.get(h)
            gone = since is not None and h not in self.stats and now - since > GRACE_S
            if started and (dead or gone) and self.opts.on_host_failure == "continue":
                why = exit_text(code) if dead else "lost its agents' liveliness tokens"
                self.died_at[h] = now if since is None else min(since, now)
                self._host_died(h, why, self.died_at[h])
                continue
            if code is not None and (code != 0 or not started):
                raise SwarmFailed(
                    f"agent host {h} ({describe_agents(self.p.topo.ids, hp.agents)}) {exit_text(code)} "
                    f"{'during the run' if started else 'before its agents were up'}; last lines of its "
                    f"stderr:\n{tail(hp.stderr)}"
                )
            since = self.lost.get(h)
            if (
                started
                and since is not None
                and h not in self.stats
                and now - since > GRACE_S
                and code is None
            ):
                raise SwarmFailed(
                    f"agent host {h} ({describe_agents(self.p.topo.ids, hp.agents)}) lost its agents' "
                    f"liveliness tokens during the run and sent no stats"
                )

    def _check_router(self, now: float) -> None:
        """A ``connect`` router that went away: wait up to the window, naming
        the router if it does not come back; once back, the agents whose tokens
        went with it have ``GRACE_S`` to show them again."""
        if not self.opts.connect:
            return
        if net.router_connected(self.session):
            if self.router_lost is not None:
                self.notes.append(f"router {self.endpoint} away {now - self.router_lost:.2f} s; reconnected")
                self.router_lost = None
                self.router_outages += 1
                for h in self.hosts:
                    self.lost.pop(h, None)
                for nid in self.p.topo.ids:
                    if nid not in self.alive:
                        self.lost.setdefault(self.host_of[nid], now)
            return
        if self.router_lost is None:
            self.router_lost = now
        if now - self.router_lost > self.opts.router_window:
            raise SwarmFailed(
                f"the Zenoh router at {self.endpoint} went away and was not back within "
                f"{self.opts.router_window:g} s (--router-window); restart it on the same endpoint sooner"
            )

    def _check_recorder(self, now: float) -> None:
        """The recorder lost (its process ended, or its token vanished while
        the router is there): fail naming it and the states lost, go on
        without it (``recorder_optional``) or start a new one (``restart_recorder``).
        Our own recorder's token gone while its process runs is a stall (or
        a cut link, ``_recorder_token``): it reconnects by itself, and its
        states are judged when it has finished (``_recorder_failed``)."""
        o = self.opts
        if not self.recorder_watched or (o.record is None and not o.external_recorder):
            return
        if self.router_lost is not None:
            return
        exited = self.recorder is not None and self.recorder.poll() is not None
        if self.recorder_up and not exited:
            self.recorder_lost_at = None
            return
        if not exited and self.recorder_down is not None:
            return
        if self.recorder_lost_at is None:
            self.recorder_lost_at = now
        if not exited and now - self.recorder_lost_at < GRACE_S:
            return
        if o.restart_recorder and o.record is not None:
            if exited:
                self.recorder_part += 1
                self.notes.append(
                    f"recorder {exit_text(self.recorder.returncode)} at round {self.collector.next}; "
                    f"restarted on {continuation(o.record, self.recorder_part)}"
                )
                writer = o.recorder_args.index("--writer") if "--writer" in o.recorder_args else None
                keep = [] if writer is None else o.recorder_args[writer : writer + 2]
                self._spawn_recorder(["--no-rerun", "--force", *keep])
                self.recorder_lost_at, self.recorder_down, self.recorder_shown = now, None, False
            elif now - self.recorder_lost_at > o.startup_timeout:
                raise SwarmFailed(
                    f"the restarted recorder showed no token on {keys.recorder_alive(self.run_id)} within "
                    f"{o.startup_timeout:g} s; last lines of its stderr:\n{tail(self.recorder_err)}"
                )
            return
        what = self._recorder_gone_text(exited)
        if o.recorder_optional:
            self.recorder_watched = False
            self.notes.append(f"{what}; the run went on without it (--recorder-optional)")
            return
        raise SwarmFailed(f"{what}; run with --recorder-optional to go on without it, or --restart-recorder")

    def _recorder_token(self, up: bool) -> None:
        """Our recorder's token went or came back during the run: a lapse is
        a stall (the router cuts off a reader that stopped for
        ``net.ROUTER_BLOCK_CLOSE_US``) or its link's loss, and what was sent
        meanwhile is not in the file. Up after ctrl/stop went out (back from a
        cut, or a restarted one just started), it missed that: sent again, so
        it finishes now rather than when reaped. A token that goes before this
        process showed its own is a killed predecessor's."""
        if self.recorder is None:
            return
        shown, self.recorder_shown = self.recorder_shown, self.recorder_shown or up
        if not hasattr(self, "_t_start"):
            return
        now = time.monotonic()
        if not up:
            if self.recorder_down is None and shown and self.recorder.poll() is None:
                self.recorder_down = (self.collector.next, now)
            return
        if self.recorder_down is not None:
            k, since = self.recorder_down
            self.recorder_lapses.append((k, now - since))
            self.recorder_down = None
        if self.stop_sent is not None:
            self.pub_stop.put(self.stop_sent)

    def _recorder_lapse_text(self) -> str:
        """Our recorder's token lapses, for the messages about its states."""
        cuts = [f"at round {k} (back after {s:.2f} s)" for k, s in self.recorder_lapses]
        if self.recorder_down is not None and self.recorder is not None and self.recorder.poll() is None:
            cuts.append(f"at round {self.recorder_down[0]} (not back)")
        if not cuts:
            return ""
        shown = ", ".join(cuts[:3])
        more = f" and {len(cuts) - 3} more" if len(cuts) > 3 else ""
        return (
            f"; its link to the router was cut {shown}{more}: it stalled (the router cuts off a "
            f"reader that stops for {net.ROUTER_BLOCK_CLOSE_US / 1e6:g} s), or the router went away"
        )

    def _recorder_gone_text(self, exited: bool) -> str:
        how = exit_text(self.recorder.returncode) if exited and self.recorder else "lost its token"
        name = f"the recorder ({self.opts.record})" if self.opts.record else "the external recorder"
        text = f"{name} {how} during the run, at round {self.collector.next}"
        recorded = self._recorded_states()
        col = self.collector
        if recorded is not None and isinstance(col, StateCollector):  # digests: states not seen here
            seen = col.states
            text += f"; {max(0, seen - recorded)} of the {seen} states published so far are not in the file"
        return text

    def _recorded_states(self) -> int | None:
        """States in our recording and its continuations so far (None: not
        ours): a finished file's count from its summary, else every state read."""
        if self.opts.record is None:
            return None
        total = 0
        for k in range(self.recorder_part + 1):
            path = continuation(self.opts.record, k)
            try:
                rec = reader.read_summary(path)
                total += int(rec.counts["states"]) if rec and rec.counts else len(reader.read(path).round)
            except DbmcError:
                continue
        return total

    def _recorder_failed(self) -> bool:
        """Our recorder ended badly or lost states (a stall), with nothing to excuse it."""
        if self.recorder is None:
            return False
        if self.opts.recorder_optional or not self.recorder_watched:
            self._note_recorder_shortfall()
            return False
        if self.recorder.poll() != 0:
            return True
        recorded = self._recorded_states()
        if recorded is None or recorded >= self.published:
            return False
        if self.router_outages or self.opts.restart_recorder:
            # What was sent while the router (or the recorder) was away is
            # gone for good, and not the recorder's doing: counted, not fatal.
            lost = self.published - recorded
            self.notes.append(f"{lost} of the {self.published} states published are not in the recording")
            return False
        return True

    def _note_recorder_shortfall(self) -> None:
        """``recorder_optional``: the states our recording lacks, noted, not fatal."""
        recorded = self._recorded_states()
        if recorded is not None and recorded < self.published:
            self.notes.append(
                f"the recorder ({self.opts.record}) holds {recorded} of the {self.published} states "
                f"published ({self.published - recorded} lost){self._recorder_lapse_text()}; "
                f"the run went on (--recorder-optional)"
            )

    def _recorder_failure(self) -> str:
        assert self.recorder is not None
        recorded = self._recorded_states() or 0
        name = f"the recorder ({self.opts.record})"
        code = self.recorder.poll()
        unfinished = "had not finished 60 s after ctrl/stop"
        how = exit_text(code) if code else "finished" if code == 0 else unfinished
        return (
            f"{name} {how} with {recorded} of the {self.published} states published "
            f"({max(0, self.published - recorded)} lost){self._recorder_lapse_text()}; "
            f"run with --recorder-optional to accept that; "
            f"its report:\n{tail(self.recorder_err, 4)}"
        )
    def _host_died(self, h: str, why: str, since: float) -> None:
        """Turn host h's death into faults (``--on-host-failure continue``):
        its agents crash after the last round the orchestrator saw from each
        (what the router forwarded to every receiver alike) and are killed
        (their slots close) d_max + 2 rounds later, a round no host that
        links to them can reach without them; so a replay of the recorded
        events reproduces the run. Announced on
        ``event/crash`` and ``event/kill`` at once; the live hosts apply them."""
        from dbmc.faults import Fault, FaultSchedule, crash_faults
        from dbmc.timeline import event_round

        self._drain()  # the last rounds the dead host's agents sent, as every receiver got them
        p, col, hp = self.p, self.collector, self.hosts[h]
        dt = p.scenario.run.dt
        last = self._last_rounds(h)
        # A host with a link from a dead agent blocks at step L + delay + 1 at
        # the latest, whatever the timing: the kill comes after, so it reaches
        # every host that it concerns before that host gets there.
        kill_round = max(last.values()) + p.links.d_max + 2
        specs = crash_faults(p.topo.ids, last, kill_round, dt)
        new = [
            Fault(s, event_round(s.t, dt), np.array([p.topo.index[n] for n in s.nodes], dtype=np.int64),
                  np.zeros(0, dtype=np.int64))
            for s in specs
        ]
        self._dynamic.update(id(f) for f in new)
        self.schedule = FaultSchedule(
            tuple(sorted([*self.schedule.faults, *new], key=lambda f: f.round)), self.schedule.draw
        )
        self.traj.add_faults(self.schedule)
        if isinstance(col, StateCollector):
            col.set_plan(PublishPlan(self.schedule, p.topo.n, p.rounds))
        else:
            self._digests_after_death(h, last)
        # The kill first: until the crash arrives too, a host still waits for
        # the dead agents, so it cannot step past the kill round without it.
        for f in sorted(new, key=lambda f: f.kind != "kill"):
            msg = EventMessage(f.round, f.round * dt, f.kind, {"fault": f.spec.to_entry()})
            self._put_event(msg)
        detected = time.monotonic()
        self.failures[h] = {
            "host": h,
            "why": why,
            "agents": [p.topo.ids[i] for i in hp.agents],
            "crash_rounds": sorted({f.round for f in new if f.kind == "crash"}),
            "kill_round": kill_round,
            "detect_s": detected - since,  # from its tokens' loss (or its exit) to the announcement
            "published": self._dead_published(h),
        }

    # -- a dead host rejoins ------------------------------------------------
    def _answer_rejoins(self) -> None:
        """Every rejoin query waiting: answered (a ``Rejoin`` or a refusal)
        and finished at once."""
        while True:
            try:
                query = self.rejoin_queries.get_nowait()
            except queue.Empty:
                return
            try:
                self._rejoin(query)
            finally:
                query.drop()

    def _rejoin(self, query: zenoh.Query) -> None:
        """Let host h's new process rejoin: refuse (one line, the reason)
        or hold every live host, pick the restart round R after all of their
        rounds and after the kill, draw its agents' restart states, and
        answer with its slice (its schedule with that restart) and R. The
        restart is announced once its tokens are up (``_check_rejoins``)."""
        from dbmc.faults import Fault, FaultSchedule, rejoin_restart

        h = query.parameters.get("host") or ""
        refusal = self._rejoin_refusal(h)
        held: dict[str, int] = {}
        r = 0
        if refusal is None:
            held, refusal = self._hold_hosts()
            r = max([*held.values(), self.failures[h]["kill_round"]]) + 1
            if refusal is None and r > self.p.rounds:
                self._release(list(held))
                refusal = (
                    f"run {self.run_id} is past its last rounds: its live hosts are at round {r - 1} of "
                    f"{self.p.rounds}; no round is left to restart host {h}'s agents at"
                )
        if refusal is not None:
            if not refusal.endswith(REJOIN_LATER):
                self.notes.append(f"refused a rejoin of host {h}: {refusal}")
            query.reply_err(refusal)
            return
        p, hp, dt = self.p, self.hosts[h], self.p.scenario.run.dt
        sources = tuple(p.truth.sources)
        for ev in p.events:
            if ev.round <= r and ev.sources is not None:
                sources = tuple(ev.sources)
        state = "uniform" if p.scenario.initial.kind == "uniform" else "overestimate"
        nodes = np.asarray(hp.agents, dtype=np.int64)
        spec, state = rejoin_restart(p.topo, self.schedule, sources, nodes, r, dt, state)
        fault = Fault(spec, r, nodes, np.zeros(0, dtype=np.int64))
        schedule = FaultSchedule(
            tuple(sorted([*self.schedule.faults, fault], key=lambda f: f.round)), self.schedule.draw
        )
        # On the digest path its digests' truth: the rows with its restart
        # (the live hosts get theirs when it is announced, ``_digests_after_rejoin``).
        rows = digest_mod.slices(digest_mod.truth_rows(p, schedule), hp.agents) if self.by_digest else None
        piece = runconfig.host_slice(
            dataclasses.replace(p, faults=schedule), self.run_id, [int(i) for i in hp.agents],
            self.truth_list, self.every, None, self.by_digest, rows,
        )
        query.reply(query.key_expr, Rejoin(r, piece).encode())
        self.rejoining[h] = {
            "fault": fault,
            "held": list(held),
            "state": state,
            "asked": time.monotonic(),
        }

    def _rejoin_refusal(self, h: str) -> str | None:
        """Why host h cannot rejoin now (None: it may)."""
        run = self.run_id
        if h not in self.hosts:
            return f"run {run} has no host {h!r}; its hosts: {', '.join(self.hosts)}"
        if self.p.scenario.run.clock != "lockstep":
            return f"run {run} runs the realtime clock; a host rejoins only a lockstep run"
        if h not in self.failures and h in self.lost:
            return f"host {h} of run {run} lost its agents' tokens, not yet declared dead; {REJOIN_LATER}"
        if h not in self.failures:
            return (
                f"host {h} of run {run} is alive (the orchestrator has not declared it dead); "
                f"only a dead host rejoins"
            )
        if self.rejoining:
            # One at a time: a restart announced releases every hold.
            return f"host {next(iter(self.rejoining))} is rejoining run {run} now; {REJOIN_LATER}"
        if not self.following:
            return f"run {run} is not running (it has ended or not started)"
        kill = self.failures[h]["kill_round"]
        if self.collector.next <= kill:
            return (
                f"the kill of host {h}'s agents at round {kill} has not taken effect yet (run {run} is "
                f"at round {self.collector.next}); {REJOIN_LATER}"
            )
        if kill + 1 > self.p.rounds:
            return f"run {run} is past its last rounds (its last is {self.p.rounds})"
        return None

    def _hold_hosts(self) -> tuple[dict[str, int], str | None]:
        """Every live host holds after its current round: host -> that
        round, and why not (a host that did not answer; those that did are
        released again)."""
        live = [h for h in self.hosts if h not in self.failures]
        asked = {
            h: self.session.get(keys.hold(self.run_id, h), source_info=net.stamp(self.pub_start),
                                timeout=HOLD_S)
            for h in live
        }
        held: dict[str, int] = {}
        for h, replies in asked.items():
            for reply in replies:
                if reply.ok is not None:
                    with contextlib.suppress(MessageError):
                        held[h] = Held.decode(reply.ok.payload.to_bytes()).round
        missing = [h for h in live if h not in held]
        if not missing:
            return held, None
        self._release(list(held))
        key = keys.hold(self.run_id, missing[0])
        return {}, f"live host {missing[0]} did not answer on {key} within {HOLD_S:g} s; {REJOIN_LATER}"

    def _release(self, hosts: list[str]) -> None:
        """Held hosts go on (a rejoin that did not happen)."""
        asked = [
            self.session.get(keys.hold(self.run_id, h, release=True), source_info=net.stamp(self.pub_start),
                             timeout=HOLD_S)
            for h in hosts
        ]
        for replies in asked:
            for _ in replies:
                pass

    def _check_rejoins(self, now: float) -> None:
        """A rejoining host whose agents' tokens are all up: its restart is
        announced (``_rejoined``); one that is not up in ``startup_timeout``
        is given up (the holds released, the host still dead)."""
        for h, rj in list(self.rejoining.items()):
            hp = self.hosts[h]
            code = hp.proc.poll() if h in self.respawned and hp.proc is not None else None
            if all(self.p.topo.ids[i] in self.alive for i in hp.agents):
                self._rejoined(h, rj, now)
                continue
            if code is not None:
                why = f"its new process {exit_text(code)} first; last lines of its stderr:\n{tail(hp.stderr)}"
            elif now - rj["asked"] > self.opts.startup_timeout:
                why = f"not within {self.opts.startup_timeout:g} s of its rejoin (--startup-timeout)"
            else:
                continue
            del self.rejoining[h]
            self._release(rj["held"])
            self.notes.append(f"host {h} did not rejoin: its agents' tokens were not all up, {why}")

    def _rejoined(self, h: str, rj: dict[str, Any], now: float) -> None:
        """Host h is back: its restart joins the schedule, the trajectory and
        the publish plan (as ``_host_died`` does for the crash and kill), then
        ``event/restart`` is announced, which releases the held hosts; the
        host is watched again, its dead incarnation's states kept."""
        from dbmc.faults import FaultSchedule

        p, col, fault = self.p, self.collector, rj["fault"]
        del self.rejoining[h]
        self._dynamic.add(id(fault))
        self.schedule = FaultSchedule(
            tuple(sorted([*self.schedule.faults, fault], key=lambda f: f.round)), self.schedule.draw
        )
        self.traj.add_faults(self.schedule)
        record = self.failures.pop(h)
        if isinstance(col, StateCollector):
            col.set_plan(PublishPlan(self.schedule, p.topo.n, p.rounds))
        else:
            self._digests_after_rejoin(h, fault.round)  # h is live again: it gets its truth too
        dt = p.scenario.run.dt
        self._put_event(
            EventMessage(fault.round, fault.round * dt, "restart", {"fault": fault.spec.to_entry()})
        )
        self.dead_published[h] = int(record["published"])
        hp = self.hosts[h]
        by = "--restart-hosts" if h in self.respawned else "dbmc agent --rejoin"
        if hp.proc is not None and hp.proc.poll() is not None:  # the dead one; the new one is not ours
            self.retired.append(hp.proc)
            hp.proc, hp.stderr = None, None
        self.respawned.discard(h)
        record["rejoin"] = {
            "round": fault.round,
            "state": rj["state"],
            "by": by,
            "restart_s": now - self.died_at.get(h, now),  # from its death to the restart's announcement
        }
        self.rejoined.append(record)

    def _restart_dead(self) -> None:
        """``restart_hosts``: a host started here that died is started again
        with ``--rejoin`` once its agents' kill took effect."""
        if not self.opts.restart_hosts or self.opts.external_hosts or self.rejoining:
            return
        for h, f in self.failures.items():
            if h in self.respawned or self.collector.next <= f["kill_round"]:
                continue
            self.respawned.add(h)
            hp = self.hosts[h]
            if hp.proc is not None:
                self.retired.append(hp.proc)
            cmd = ["agent", "--connect", self.endpoint, "--run", self.run_id, "--host", h, "--rejoin"]
            hp.proc, hp.stderr = self._spawn(cmd + self._window(), f"{h}-rejoin")

    def _last_rounds(self, h: str) -> dict[int, int]:
        """Per agent of dead host h (node index), the last round the router
        forwarded from it: the StateCollector's, or on the digest path the
        recorder's (``recorder/heard``), at least what h's digests covered."""
        col, agents = self.collector, self.hosts[h].agents
        if isinstance(col, StateCollector):
            return {int(i): int(col.last[i]) for i in agents}
        covered = col.host_next[h] - 1
        heard = self._ask_heard(h, max(0, covered))
        self.heard[h] = heard
        return {int(i): max(covered, heard[int(i)].last) for i in agents}

    def _ask_heard(self, h: str, first: int) -> dict[int, Heard]:
        """What the recorder holds of dead host h's agents, states from round
        ``first``: asked until two answers DRAIN_S apart agree (what the
        router still held for the recorder is in by then)."""
        agents = [int(i) for i in self.hosts[h].agents]
        selector = keys.heard_selector(self.run_id, agents, first)
        before: dict[int, Heard] | None = None
        deadline = time.monotonic() + 10 * GRACE_S
        problem = "no answer"
        while time.monotonic() < deadline:
            got: dict[int, Heard] | None = None
            for reply in self.session.get(selector, timeout=GRACE_S):
                if reply.ok is None:
                    problem = reply.err.payload.to_string()
                    continue
                try:
                    got = {x.index: x for x in decode_heard(reply.ok.payload.to_bytes())}
                except MessageError as exc:
                    problem = str(exc)
            if got is not None and set(got) == set(agents):
                if before is not None and all(got[i].last == before[i].last for i in agents):
                    return got
                before = got
            time.sleep(DRAIN_S)
        raise SwarmFailed(
            f"agent host {h} died and the recorder did not say which rounds it took from its agents "
            f"({selector}: {problem}); the crash rounds are unknown; run with --on-host-failure stop"
        )

    def _digests_after_death(self, h: str, last: dict[int, int]) -> None:
        """The digest path after host h died: the truth changes from its
        agents' first crash round c on, so every live host gets its new truth
        (``ctrl/truth/<H>``) and digests the rounds from c again; h's rounds
        its digests did not cover are digested here from the recorder's states
        (``fill``); from its last crash round on, h counts nothing."""
        col = self.collector
        assert isinstance(col, DigestCollector)
        p = self.p
        c = min(last.values()) + 1
        self.digest_version += 1
        rows = digest_mod.truth_rows(p, self.schedule)
        col.rewind(self.digest_version, c)
        self._send_truths(c, rows, skip=h)
        first = col.host_next[h]
        end = max(last.values()) + 1
        heard = self.heard[h]
        agents = self.hosts[h].agents
        xs = np.full((max(0, end - first), len(agents)), np.nan)
        for j, i in enumerate(agents.tolist()):
            got = dict(zip(heard[i].rounds, heard[i].x, strict=True))
            held = got.get(first - 1, np.nan)
            for r in range(first, min(end, last[i] + 1)):
                held = got.get(r, held)  # a round it did not publish (frozen) holds its state
                xs[r - first, j] = held
        self.fills[h] = (first, xs)
        for dead, (k0, done) in self.fills.items():
            if dead in col.retired and col.retired[dead] > c:  # an earlier death's fill, under the new truth
                self._fill(dead, k0, done, rows)
        self._fill(h, first, xs, rows)
        col.retire(h, end)

    def _send_truths(self, c: int, rows: list[digest_mod.Row], skip: str | None = None) -> None:
        """Every live host but ``skip`` gets its digests' truth from round c
        on (``ctrl/truth/<H>``, version ``digest_version``): it digests the
        rounds from c again under it."""
        for h2, hp in self.hosts.items():
            if h2 == skip or h2 in self.failures:
                continue
            key = keys.digest_truth(self.run_id, h2)
            mine = digest_mod.from_round(digest_mod.slices(rows, hp.agents), c)  # the rows before c stand
            msg = DigestTruth(h2, self.digest_version, c, mine)
            pub = self.truth_pubs.get(h2)
            if pub is None:
                pub = self.truth_pubs[h2] = net.Stamped(self.session.declare_publisher(key, **net.RELIABLE))
                self._stack.callback(pub.undeclare)
            pub.put(msg.encode())
            self.truth_sent[h2] = (pub, msg.encode())

    def _digests_after_rejoin(self, h: str, r: int) -> None:
        """The digest path after host h's agents restart at round r (held
        hosts are at r - 1 at most, so round r is not assembled): the truth
        changes from r on, so h counts again from r and every live host, h
        included, gets its new truth from r (``_send_truths``)."""
        col = self.collector
        assert isinstance(col, DigestCollector)
        self.digest_version += 1
        col.unretire(h, self.digest_version, r)
        self._send_truths(r, digest_mod.truth_rows(self.p, self.schedule))

    def _fill(self, h: str, first: int, xs: np.ndarray, rows: list[digest_mod.Row]) -> None:
        """Host h's states of rounds first .. as a digest into the collector,
        from the round it is to start at."""
        col = self.collector
        assert isinstance(col, DigestCollector)
        k = col.host_next[h]
        if k >= first + len(xs):
            return
        tr = digest_mod.Truths.of(digest_mod.slices(rows, self.hosts[h].agents), len(self.hosts[h].agents))
        every = self.traj.stride if self.sampled else 0
        col.fill(digest_mod.digest(h, k, list(xs[k - first :]), tr, col.version, every, self.p.rounds))

    def _dead_published(self, h: str) -> int:
        """States dead host h published: those the orchestrator saw, or on
        the digest path those the recorder took from it."""
        col = self.collector
        if isinstance(col, StateCollector):
            return int(col.seen[self.hosts[h].agents].sum())
        return sum(x.count for x in self.heard[h].values())

    def _refetch(self, now: float) -> None:
        """Digests lost on the way (a router outage): a host whose next digest
        is missing before others that came, or late REFETCH_S while it is
        alive, is asked for those rounds again (``host/<H>/digests``)."""
        col = self.collector
        if not isinstance(col, DigestCollector) or self.router_lost is not None:
            return
        wanted = dict(col.gaps())
        if now - self._progressed > REFETCH_S:
            for h in col.late():
                wanted.setdefault(h, (col.host_next[h], None))  # type: ignore[arg-type]
        for h, (first, to) in wanted.items():
            if h in self.failures or h in self.lost or now - self._asked.get(h, 0.0) < REFETCH_S:
                continue
            self._asked[h] = now
            if h in self.truth_sent:  # lost with a router, its digests stay superseded: again
                pub, data = self.truth_sent[h]
                pub.put(data)
            replies = [r.ok for r in self.session.get(keys.digests_selector(self.run_id, h, first, to),
                                                      timeout=REFETCH_S) if r.ok is not None]
            self.refetched += len(replies)
            self._take(replies)

    def _published(self) -> int:
        """States the hosts sent: their stats, and for a dead host what the
        orchestrator saw from it up to its death; a host that rejoined adds
        its dead incarnations' (stored at the rejoin) to its live one's stats."""
        sent = sum(int(s["sent"]) for s in self.stats.values())
        sent += sum(n for h, n in self.dead_published.items() if h in self.stats)
        col = self.collector
        if not isinstance(col, StateCollector):
            # Followed from digests: a dead host published what the recorder
            # took from it; one not handled as dead at least the rounds its
            # digests covered (the recorder raises this to what it holds).
            return sent + sum(
                self._dead_published(h) if h in self.heard else col.host_next[h] * len(hp.agents)
                for h, hp in self.hosts.items()
                if h not in self.stats
            )
        seen = col.seen
        return sent + sum(int(seen[hp.agents].sum()) for h, hp in self.hosts.items() if h not in self.stats)

    def _check_stalled(self, idle: float) -> None:
        """Fail, naming what is missing, if every host has finished but some
        rounds never arrived."""
        finished = [
            h in self.stats or (hp.proc is not None and hp.proc.poll() is not None)
            for h, hp in self.hosts.items()
        ]
        if not all(finished) or idle < STALL_S:
            return
        col = self.collector
        raise SwarmFailed(
            f"every agent host finished, but {col.missing(self.p.topo.ids)}; "
            f"collector dropped {dict(col.dropped)}; stats from {sorted(self.stats)}"
        )

    def _collect_stats(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        wanted = [h for h in self.hosts if h not in self.failures]
        while any(h not in self.stats for h in wanted) and time.monotonic() < deadline:
            gone = [hp for h, hp in self.hosts.items() if h not in self.stats and h not in self.failures]
            if all(hp.proc is not None and hp.proc.poll() is not None for hp in gone):
                self._pump_ctrl(0.2)  # a last chance for stats already on the way
                return
            self._pump_ctrl(0.1)

    def _stop(self, reason: str) -> None:
        self.published = self._published()
        self.stop_sent = Stop(reason, self.published).encode()
        self.pub_stop.put(self.stop_sent)

    def _wait_hosts(self, timeout: float) -> None:
        """The hosts leave on ctrl/stop; any still there after ``timeout`` is reaped."""
        deadline = time.monotonic() + timeout
        for hp in self.hosts.values():
            if hp.proc is not None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    hp.proc.wait(max(0.0, deadline - time.monotonic()))

    def _wait_recorder(self, timeout: float = 60.0) -> None:
        """Until our recorder exits (or ``timeout``), still watching its token
        (``_recorder_token``: ctrl/stop again for one that missed it)."""
        if self.recorder is None:
            return
        deadline = time.monotonic() + timeout
        while self.recorder.poll() is None and time.monotonic() < deadline:
            self._pump_ctrl(0.1)

    def _states_from_recording(self, result: Result) -> Result:
        """``result`` with the recorded rounds' states (and x(0)) read from our
        recording. It must hold every state the hosts published (their stats'
        ``sent``), and its states must give the digests' extremes bit for bit."""
        path = self.opts.record
        assert path is not None
        fix = "run with --no-record to take them from the hosts' digests"
        try:
            # The faults a host's death added are the run's too.
            rec, stats = trajectory(reader.read(path), dataclasses.replace(self.p, faults=self.schedule))
        except DbmcError as exc:
            raise SwarmFailed(f"the run's states cannot be read from {path} ({exc}); {fix}") from None
        published = self._published()  # rejoined hosts' dead incarnations included
        n, rounds = self.p.topo.n, result.rounds
        if self.schedule:  # killed and frozen nodes publish nothing (trajectory's "missing" says so too)
            plan = PublishPlan(self.schedule, n, rounds)
            expected = sum(plan.count(k) for k in range(rounds + 1))
        else:
            expected = (rounds + 1) * n
        held = expected - int(stats["missing"])
        complete = all(h in self.stats or h in self.failures for h in self.hosts) and held == published
        if rec is None or rec.rounds != result.rounds or not complete:
            raise SwarmFailed(
                f"the recording {path} holds {held} distinct state(s) of the {published} the hosts "
                f"published, so the states of --out would be guessed; {fix}"
            )
        if not (np.array_equal(rec.max_e, result.max_e) and np.array_equal(rec.min_e, result.min_e)):
            raise SwarmFailed(f"the states in {path} do not give the hosts' digests' error extremes; {fix}")
        return dataclasses.replace(result, x0=rec.x0, rec_x=rec.rec_x)

    def _recorder_output(self) -> str:
        """The recorder's own report (its stderr), once it has exited."""
        if self.recorder is None or self.recorder.poll() is None:
            return ""
        return procs.output(self.recorder_err)

    def _terminate_hosts(self) -> None:
        procs.terminate([hp.proc for hp in self.hosts.values() if hp.proc is not None])

    def _reap(self) -> None:
        """Every child gone: SIGTERM, a moment, then SIGKILL to its process group."""
        children = [hp.proc for hp in self.hosts.values() if hp.proc is not None] + self.retired
        if self.recorder is not None:
            children.append(self.recorder)
        procs.reap(children)
