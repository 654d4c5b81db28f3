"""The orchestrator's control plane: its Zenoh session, what it declares, serves and publishes.

Serves the run config on ``ctrl/config`` (a host's slice for ``?host=H``,
the public description without parameters), free slices on ``ctrl/claim``
(external hosts started with ``--host auto``; each slice answered once),
the truth on ``truth`` and the round it has followed the run to on
``ctrl/round`` (a replacement recorder's start); holds a liveliness token on ``ctrl/orchestrator``
(agent hosts stop when it vanishes); publishes ``ctrl/start``, ``ctrl/stop``,
the events and the hosts' digest truths. The Zenoh callbacks only enqueue:
the run's thread takes what they heard from ``items`` (and the rejoin
queries from ``rejoin_queries``), and reads the feed (digests or states)
from a FifoChannel (``burst``), never by a Python callback: the embedded
router delivers to this session, and a callback waiting for the GIL would
hold up its routing for everyone.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import queue
import threading
import time
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh

import net
from dbmc import digest as digest_mod
from dbmc import keys, runconfig
from dbmc.codec import MessageError
from dbmc.errors import DbmcError
from dbmc.faults import FaultSchedule
from dbmc.messages import (
    Claim,
    EventMessage,
    HostSlice,
    RunDescription,
    Start,
    Stop,
    TruthMessage,
)
from dbmc.topology import host_nodes
from net import batch, security

if TYPE_CHECKING:
    from dbmc.scenario import Prepared
    from orchestrator.follow import Follow
    from orchestrator.hosts import Roster
    from orchestrator.swarm import Options

#: The feed's poll period when nothing is waiting, and the most messages
#: taken in one go before the hosts are looked at again (states or digests:
#: a digest holds many rounds).
POLL_S = 0.001
BURST = 4096
#: Seconds a realtime run starts after ctrl/start, so every host has it by t0.
REALTIME_LEAD_S = 0.5

#: What the callbacks heard: (kind, name, payload), kind one of up, down
#: (an agent's token, name its node id), stats and foreign_stats (name its
#: host; foreign: not from the session that holds its slice), recorder
#: (name up or down), rejoin (a query waits in ``rejoin_queries``).
Item = tuple[str, str, bytes]


class ControlPlane:
    """The run's session and its declarations (``open`` once)."""

    def __init__(
        self, p: Prepared, opts: Options, roster: Roster, follow: Follow, truths: list[TruthMessage]
    ) -> None:
        self.p, self.opts, self.run, self.roster, self.follow = p, opts, opts.run, roster, follow
        self.truths = truths
        self.endpoint = ""
        self.t0: float | None = None  # the run's start (wall clock), once ctrl/start went out
        self.stop_sent: bytes | None = None  # ctrl/stop as published, for a recorder that missed it
        # Slices a --host auto host may claim: only external hosts', each once.
        self.unclaimed = list(roster.hosts) if opts.external_hosts else []
        self.claim_lock = threading.Lock()
        self.ctrl: queue.SimpleQueue[Item] = queue.SimpleQueue()
        self.rejoins: queue.SimpleQueue[zenoh.Query] = queue.SimpleQueue()
        self._pubs: dict[str, net.Stamped] = {}  # key -> its publisher, declared when first used
        # The recorder's session (it asked for the config, ``?recorder``): its
        # recorder/heard answers are believed, no other's. The first to ask
        # after a recorder was started (``recorder_free``) holds the place;
        # with one recorder per region, each region's (it asks ``?recorder=REGION``).
        self.recorder_zids: dict[str, str] = {}
        self.region_of = {h: r.name for r in opts.regions for h in r.hosts}
        self.recorder_free = {r.name for r in opts.regions} or {""}

    # -- the session ------------------------------------------------------------
    @contextlib.contextmanager
    def open(self) -> Iterator[ControlPlane]:
        """The session, every declaration, undeclared and closed on the way out."""
        with contextlib.ExitStack() as stack:
            self._stack = stack
            self.session = stack.enter_context(self._session())
            for entity in self._declare(self.session):
                stack.callback(entity.undeclare)
            yield self

    @contextlib.contextmanager
    def _session(self) -> Iterator[zenoh.Session]:
        o = self.opts
        sec = security.of(o.secure, "orchestrator")
        if sec is not None:
            for role in ["recorder", *self.roster.hosts]:
                sec.for_role(role)
        if o.connect:
            self.endpoint = ",".join(o.connect)  # also the children's --connect
            session = net.open_client(o.connect, o.startup_timeout, secure=sec, refused=net.REFUSED_S)
        else:
            acl = None if sec is None else security.acl(self.run, host_nodes(self.p.topo, self.opts.procs))
            session, self.endpoint = net.open_router(listen=o.listen, secure=sec, acl=acl)
        with session:
            yield session

    def _declare(self, s: zenoh.Session) -> list[Any]:
        run, p, follow = self.run, self.p, self.follow
        described = runconfig.describe(p, run, {h: hp.agents for h, hp in self.roster.hosts.items()})
        self.host_of = described.host_of()  # each node's host, as every reader of the description has it
        self.describe = described.encode()
        restarts = runconfig.restart_states(p)
        rows = follow.truth_rows(p.faults)
        self.slices = {
            h: self._slice(p, hp.agents, restarts, rows).encode() for h, hp in self.roster.hosts.items()
        }
        self.truth_bytes = [t.encode() for t in self.truths]
        lv = s.liveliness()
        self._refuse_clash(s)
        self.pub_truth = s.declare_publisher(keys.truth(run), **net.RELIABLE)
        self.pub_start = net.Stamped(s.declare_publisher(keys.ctrl(run, "start"), **net.RELIABLE))
        self.pub_stop = net.Stamped(s.declare_publisher(keys.ctrl(run, "stop"), **net.RELIABLE))
        # One feed, by the follow strategy: the digests or every state.
        self.feed = s.declare_subscriber(follow.feed_key, zenoh.handlers.FifoChannel(follow.feed_depth))
        return [
            self.feed,
            s.declare_subscriber(keys.hosts(run, "stats"), self._on_stats),
            lv.declare_subscriber(keys.alive_all(run), self._on_alive, history=True),
            lv.declare_subscriber(keys.recorders_alive(run), self._on_recorder, history=True),
            s.declare_queryable(keys.ctrl(run, "config"), self._on_config),
            s.declare_queryable(keys.ctrl(run, "claim"), self._on_claim),
            s.declare_queryable(keys.ctrl(run, "rejoin"), self._on_rejoin),
            s.declare_queryable(keys.truth(run), self._on_truth),
            s.declare_queryable(keys.ctrl(run, "round"), self._on_round),
            self.pub_truth,
            self.pub_start,
            self.pub_stop,
            lv.declare_token(keys.ctrl(run, "orchestrator")),
        ]

    def _slice(
        self,
        p: Prepared,
        agents: np.ndarray,
        restarts: dict[int, dict[int, float]] | None,
        rows: list[digest_mod.Row] | None,
    ) -> HostSlice:
        return runconfig.host_slice(
            p,
            self.run,
            [int(i) for i in agents],
            self.truths,
            self.follow.every,
            restarts,
            self.follow.by_digest,
            None if rows is None else digest_mod.slices(rows, agents),
            host_of=self.host_of,
        )

    def rejoin_slice(self, schedule: FaultSchedule, agents: np.ndarray) -> HostSlice:
        """A rejoining host's slice: its schedule with its restart (on the
        digest path its digests' truth rows under that schedule)."""
        p = dataclasses.replace(self.p, faults=schedule)
        return self._slice(p, agents, None, self.follow.truth_rows(schedule))

    def _refuse_clash(self, s: zenoh.Session) -> None:
        """Refuse a run id another orchestrator holds on this router (its token is up)."""
        key = keys.ctrl(self.run, "orchestrator")
        if not self.opts.connect or not net.token_present(s, key):  # an embedded router is ours alone
            return
        what = ""
        for reply in s.get(keys.ctrl(self.run, "config"), timeout=2.0):
            if reply.ok is not None:
                with contextlib.suppress(MessageError):
                    d = RunDescription.decode(reply.ok.payload.to_bytes())
                    what = f" (scenario {d.scenario.get('name')!r}, {len(d.ids)} agents)"
                    break
        raise DbmcError(
            f"run {self.run!r} is already live on {self.endpoint}: another orchestrator{what} "
            f"holds {key}; pick another --run-id, or wait for that run to end"
        )

    # -- Zenoh callbacks: enqueue only ----------------------------------------
    def _on_alive(self, sample: zenoh.Sample) -> None:
        kind = "up" if sample.kind == zenoh.SampleKind.PUT else "down"
        self.ctrl.put((kind, keys.host_of_alive_key(str(sample.key_expr)), b""))

    def _on_recorder(self, sample: zenoh.Sample) -> None:
        region = keys.region_of_alive_key(self.run, str(sample.key_expr)).encode()
        self.ctrl.put(("recorder", "up" if sample.kind == zenoh.SampleKind.PUT else "down", region))

    def _on_stats(self, sample: zenoh.Sample) -> None:
        kind = "stats" if self.roster.from_holder(sample) else "foreign_stats"
        self.ctrl.put((kind, keys.host_of_stats_key(str(sample.key_expr)), sample.payload.to_bytes()))

    def _on_config(self, query: zenoh.Query) -> None:
        host = query.parameters.get("host")
        if host is None:
            region = query.parameters.get("recorder")
            if region is not None and region in self.recorder_free:
                self.recorder_zids[region] = net.sender(query)
                self.recorder_free.discard(region)
            query.reply(query.key_expr, self.describe)
        elif host in self.slices:
            self.roster.hold(host, query)
            with self.claim_lock:  # a host named on its command line is no longer free
                if host in self.unclaimed:
                    self.unclaimed.remove(host)
            query.reply(query.key_expr, self.slices[host])
        else:
            hosts = ", ".join(self.roster.hosts)
            query.reply_err(f"run {self.run} has no host {host!r}; its hosts: {hosts}")

    def recorder_of(self, host: str) -> str | None:
        """The session whose ``recorder/heard`` answers on ``host``'s agents are
        believed: the recorder of its region (None: none asked yet)."""
        return self.recorder_zids.get(self.region_of.get(host, ""))

    def _on_claim(self, query: zenoh.Query) -> None:
        """A free slice for a ``--host auto`` host. Queries may be answered on
        several Zenoh threads at once: the lock gives each slice to one only."""
        with self.claim_lock:
            host = self.unclaimed.pop(0) if self.unclaimed else None
        if host is not None:
            query.reply(query.key_expr, Claim(host).encode())
        elif self.opts.external_hosts:
            query.reply_err(f"run {self.run}: all {len(self.roster.hosts)} host slices are taken (--procs)")
        else:
            query.reply_err(f"run {self.run} starts its own hosts; launch it with --external-hosts")

    def _on_rejoin(self, query: zenoh.Query) -> None:
        """A dead host's new process asks to rejoin: answered on the run's
        thread (it holds the hosts and changes the schedule)."""
        self.rejoins.put(query)
        self.ctrl.put(("rejoin", "", b""))

    def _on_truth(self, query: zenoh.Query) -> None:
        for msg in self.truth_bytes:
            query.reply(query.key_expr, msg)

    def _on_round(self, query: zenoh.Query) -> None:
        # A replacement recorder anchors its far-ahead window here before it
        # takes a state: the run's round as the hosts' digests say, not the
        # newest state seen (``put_round`` keeps it anchored).
        query.reply(query.key_expr, self._round())

    def _round(self) -> bytes:
        return json.dumps({"round": self.follow.collector.frontier}).encode()

    # -- on the run's thread ----------------------------------------------------
    def items(self, timeout: float) -> Iterator[Item]:
        """What the callbacks heard: waiting up to ``timeout`` for the first, then all there is."""
        try:
            item = self.ctrl.get(timeout=timeout) if timeout > 0 else self.ctrl.get_nowait()
            while True:
                yield item
                item = self.ctrl.get_nowait()
        except queue.Empty:
            return

    def rejoin_queries(self) -> Iterator[zenoh.Query]:
        """Every rejoin query waiting."""
        while True:
            try:
                yield self.rejoins.get_nowait()
            except queue.Empty:
                return

    def burst(self) -> list[Any]:
        """Up to BURST messages of the feed, as they came."""
        got = batch.drain(self.feed, BURST)
        return self.roster.screen_digests(got) if self.follow.by_digest else got

    def publisher(self, key: str) -> net.Stamped:
        """A stamped, reliable publisher on ``key``, declared when first asked for."""
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = net.Stamped(self.session.declare_publisher(key, **net.RELIABLE))
            self._stack.callback(pub.undeclare)
        return pub

    def put_event(self, msg: EventMessage) -> None:
        """An event on ``event/<kind>``, stamped as ctrl/* is (hosts and the
        recorder ignore unstamped ones) and reliable: a lost kill would leave
        the dead agents' neighbours waiting."""
        self.publisher(keys.event(self.run, msg.kind)).put(msg.encode())

    def put_round(self) -> None:
        """The run's round on ``ctrl/round``, stamped (the recorder's
        far-ahead window is anchored to it: ``recorder.ingest.AHEAD``)."""
        self.publisher(keys.ctrl(self.run, "round")).put(self._round())

    def stamp(self) -> zenoh.SourceInfo:
        """Source info for a query the hosts take as ours (``net.sent_by``)."""
        return net.stamp(self.pub_start)

    def start(self) -> None:
        """The truths of every source set, then ``ctrl/start`` (t0)."""
        for msg in self.truth_bytes:
            self.pub_truth.put(msg)
        lead = REALTIME_LEAD_S if self.p.scenario.run.clock == "realtime" else 0.0
        self.t0 = time.time() + lead
        self.pub_start.put(Start(self.t0).encode())

    def stop(self, reason: str, published: int, hosts: dict[str, int] | None = None) -> None:
        """``ctrl/stop``: ``published`` states in all, ``hosts`` of each host's."""
        self.stop_sent = Stop(reason, published, dict(hosts or {})).encode()
        self.pub_stop.put(self.stop_sent)

    def stop_again(self) -> None:
        """``ctrl/stop`` again, if it went out (for a recorder that missed it)."""
        if self.stop_sent is not None:
            self.pub_stop.put(self.stop_sent)
