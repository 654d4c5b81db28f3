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
   ``recorder/heard`` and the live hosts get their new digest truth).
   Watch the recorder like a host (its process, its token): gone, the run
   fails naming it and the states lost, unless ``recorder_optional``;
   ``restart_recorder`` starts a new one on the continuation file
   ``RUN.<n>.mcap``. A ``connect`` router that goes away is waited for
   (``router_window``): every session reconnects by itself (``net``), and
   agents' tokens lost with it are not hosts dying.
5. Collect the hosts' stats, publish ``ctrl/stop`` (``published``: every
   state a host sent, a host that never sent its stats counted by what the
   collector saw of it), wait for the recorder.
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
from dbmc.errors import DbmcError
from dbmc.faults import PublishPlan
from dbmc.messages import (
    Claim,
    DigestTruth,
    Event,
    Heard,
    HostStats,
    MessageError,
    RunDescription,
    Start,
    Stop,
    TimelineEntry,
    Truth,
    decode_heard,
)
from dbmc.perturb import Perturbation
from dbmc.scenario import Prepared
from dbmc.simulate import Result, Trajectory
from dbmc.topology import split
from net import batch, security
from orchestrator import procs
from orchestrator.collector import DigestCollector, StateCollector
from orchestrator.procs import HostProc, describe_agents, exit_text, tail
from recorder import reader
from recorder.reader import continuation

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
    host_failures: list[dict[str, Any]] = field(default_factory=list)
    published: int = 0  # states the hosts sent, dead hosts' included up to their death
    recordings: list[str] = field(default_factory=list)  # the recording and its continuations
    notes: list[str] = field(default_factory=list)  # faults the run lived through


def truth_messages(p: Prepared, traj: Trajectory) -> list[Truth]:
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
            list(self.failures.values()),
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

    def _put_event(self, msg: Event) -> None:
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
            msg = Event(k, k * dt, f.kind, {"fault": f.spec.to_entry()})
            self._put_event(msg)

    def _follow(self) -> None:
        """Assemble rounds until the last one is in, watching the hosts.

        Digests or states are read from a FifoChannel on this thread, never by a Python
        callback: the embedded router delivers to this session, and a callback
        waiting for the GIL would hold up its routing for everyone."""
        col, sub, rounds = self.collector, self.feed, self.p.rounds
        last_check = 0.0
        progressed = self._progressed = time.monotonic()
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
                self._refetch(now)
                self._check_stalled(now - progressed)
                if self.opts.progress is not None:
                    self.opts.progress(col.next, rounds + 1)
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
                self._host_died(h, why, now if since is None else min(since, now))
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
        without it (``recorder_optional``) or start a new one (``restart_recorder``)."""
        o = self.opts
        if not self.recorder_watched or (o.record is None and not o.external_recorder):
            return
        if self.router_lost is not None:
            return
        exited = self.recorder is not None and self.recorder.poll() is not None
        if self.recorder_up and not exited:
            self.recorder_lost_at = None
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
                self.recorder_lost_at = now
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
        if self.recorder is None or self.opts.recorder_optional or not self.recorder_watched:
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

    def _recorder_failure(self) -> str:
        assert self.recorder is not None
        recorded = self._recorded_states() or 0
        name = f"the recorder ({self.opts.record})"
        code = self.recorder.poll()
        how = exit_text(code) if code else "finished"
        return (
            f"{name} {how} with {recorded} of the {self.published} states published "
            f"({max(0, self.published - recorded)} lost); run with --recorder-optional to accept that; "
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
        from dbmc.simulate import event_round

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
            msg = Event(f.round, f.round * dt, f.kind, {"fault": f.spec.to_entry()})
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
        for h2, hp in self.hosts.items():
            if h2 == h or h2 in self.failures:
                continue
            key = keys.digest_truth(self.run_id, h2)
            mine = digest_mod.from_round(digest_mod.slices(rows, hp.agents), c)  # the rows before c stand
            msg = DigestTruth(h2, self.digest_version, c, mine)
            pub = net.Stamped(self.session.declare_publisher(key, **net.RELIABLE))
            pub.put(msg.encode())
            self._stack.callback(pub.undeclare)
            self.truth_sent[h2] = (pub, msg.encode())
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
        orchestrator saw from it up to its death."""
        sent = sum(int(s["sent"]) for s in self.stats.values())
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
        self.pub_stop.put(Stop(reason, self.published).encode())

    def _wait_hosts(self, timeout: float) -> None:
        """The hosts leave on ctrl/stop; any still there after ``timeout`` is reaped."""
        deadline = time.monotonic() + timeout
        for hp in self.hosts.values():
            if hp.proc is not None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    hp.proc.wait(max(0.0, deadline - time.monotonic()))

    def _wait_recorder(self, timeout: float = 60.0) -> None:
        if self.recorder is None:
            return
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.recorder.wait(timeout)

    def _states_from_recording(self, result: Result) -> Result:
        """``result`` with the recorded rounds' states (and x(0)) read from our
        recording. It must hold every state the hosts published (their stats'
        ``sent``), and its states must give the digests' extremes bit for bit."""
        from recorder import info, reader

        path = self.opts.record
        assert path is not None
        fix = "run with --no-record to take them from the hosts' digests"
        try:
            # The faults a host's death added are the run's too.
            rec, stats = info.trajectory(reader.read(path), dataclasses.replace(self.p, faults=self.schedule))
        except DbmcError as exc:
            raise SwarmFailed(f"the run's states cannot be read from {path} ({exc}); {fix}") from None
        published = sum(int(s["sent"]) for s in self.stats.values())
        published += sum(self._dead_published(h) for h in self.failures)
        n, rounds = self.p.topo.n, result.rounds
        if self.schedule:  # killed and frozen nodes publish nothing (info.trajectory's "missing" says so too)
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
        children = [hp.proc for hp in self.hosts.values() if hp.proc is not None]
        if self.recorder is not None:
            children.append(self.recorder)
        procs.reap(children)
