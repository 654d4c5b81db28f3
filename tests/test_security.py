"""Secure runs (``dbmc certs``, ``--secure``): mutual TLS keeps outsiders off
the router, and its access control keeps a certified host to its own keys,
while the run still equals the reference simulator."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from cryptography import x509

import net
from dbmc import faults, keys, wire
from dbmc.errors import DbmcError
from dbmc.messages import EventMessage, Start, Stop
from net import certs, security
from recorder.feed import Publisher, reference_feed
from recorder.ingest import REJECT_CAP
from tests.helpers import (
    ENV,
    LINE,
    assert_same_trajectory,
    feed_scenario,
    finish,
    info,
    launch,
    prepared,
    reference_of,
    wait_hosts,
    write,
)

pytestmark = pytest.mark.swarm

CERTS = [sys.executable, "-m", "dbmc_cli", "certs"]


def make_certs(path: Path, hosts: str) -> Path:
    subprocess.run(
        [*CERTS, str(path), "--hosts", hosts], check=True, capture_output=True, timeout=60, env=ENV
    )
    return path


def test_certs_are_private_signed_by_the_ca_and_named_by_role(tmp_path: Path) -> None:
    d = make_certs(tmp_path / "c", "h0,h1")
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    for role in ("orchestrator", "recorder", "router", "h0", "h1"):
        cert = x509.load_pem_x509_certificate((d / f"{role}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value == role
        cert.verify_directly_issued_by(ca)
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert "localhost" in san.get_values_for_type(x509.DNSName)
    for f in d.iterdir():
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    again = subprocess.run([*CERTS, str(d)], capture_output=True, text=True, timeout=60, env=ENV)
    assert again.returncode == 2 and "--force" in again.stderr and "Traceback" not in again.stderr


def test_bad_host_ids_and_missing_certificates_are_one_line_errors(tmp_path: Path) -> None:
    with pytest.raises(DbmcError, match="not a host id"):
        certs.write_all(tmp_path / "c", ["h0", "../x"])
    d = make_certs(tmp_path / "d", "h0")
    with pytest.raises(DbmcError, match=r"h1\.pem: no such file; run dbmc certs"):
        security.of(d, "h1")
    with pytest.raises(DbmcError, match="talks TLS only"):
        net.open_client("tcp/127.0.0.1:1", 1.0, secure=security.of(d, "h0"))


def tls_config(endpoint: str, d: Path, role: str | None) -> zenoh.Config:
    """A client trusting the run's CA; with ``role`` it presents that certificate."""
    conf = net.config("client", connect=endpoint)
    tls: dict[str, object] = {"root_ca_certificate": str(d / "ca.pem")}
    if role is not None:
        tls |= {"connect_private_key": str(d / f"{role}.key"), "connect_certificate": str(d / f"{role}.pem")}
        tls["enable_mtls"] = True
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    return conf


def test_a_secure_run_refuses_outsiders_and_keeps_a_host_to_its_own_keys(
    tmp_path: Path, swarm_procs: list[subprocess.Popen[bytes]]
) -> None:
    """Mallory holds a certificate of the run's CA under an unknown name, and
    h0's own certificate: without a certificate (or over plain TCP) she cannot connect; as mallory
    she receives nothing; as h0 her forged states on h1's agents and her
    ctrl/stop are dropped by the router. The run equals the reference."""
    d = make_certs(tmp_path / "certs", "h0,h1,mallory")
    sc = write(
        tmp_path / "sec.toml",
        LINE,
        name="sec",
        n=12,
        protocol='kind = "ppt"\nTs = 0.5',
        links="delay = 1",
        duration=2.0,
        dt=0.01,
        timeline="",
    )
    p = prepared(sc)
    endpoint = f"tls/127.0.0.1:{net.free_port()}"
    npz = tmp_path / "swarm.npz"
    args = ["--json", "--listen", endpoint, "--secure", str(d), "--run-id", "sec", "--procs", "2"]
    proc = launch_recorded(swarm_procs, sc, tmp_path, *args, "--out", str(npz), "--startup-timeout", "30")
    deadline = time.monotonic() + 30
    while True:
        try:
            spy = zenoh.open(tls_config(endpoint, d, "mallory"))
            break
        except zenoh.ZError:
            assert proc.poll() is None and time.monotonic() < deadline, "the secure router never came up"
            time.sleep(0.2)
    with pytest.raises(zenoh.ZError):
        zenoh.open(tls_config(endpoint, d, None))  # TLS without a certificate of its own
    with pytest.raises(zenoh.ZError):
        zenoh.open(net.config("client", connect=endpoint.replace("tls/", "tcp/")))  # plain TCP
    seen: list[str] = []
    with spy, zenoh.open(tls_config(endpoint, d, "h0")) as rogue:
        spy.declare_subscriber(keys.everything("sec"), lambda s: seen.append(str(s.key_expr)))
        h1_agents = [p.topo.ids[i] for i in range(6, 12)]
        forged = 0
        while proc.poll() is None:
            for i, node in enumerate(h1_agents, start=6):
                for k in range(1, 200, 20):
                    rogue.put(keys.state("sec", "h1", node), wire.encode(wire.State(i, k, k * 0.01, -50.0)))
            rogue.put(keys.ctrl("sec", "stop"), Stop("forged", 0).encode())
            forged += 1
            time.sleep(0.05)
    _, out, err = finish(proc)
    doc = json.loads(out)
    assert doc["reason"] == "done", doc["error"] or err
    assert forged > 0 and seen == []
    assert_same_trajectory(npz, reference_of(sc))
    for h in doc["hosts"].values():
        assert h["rounds"] == 200 and h["reason"] == "done"
        assert sum(h["dropped"].values()) == 0, h["dropped"]  # nothing forged got through
    st = info(tmp_path / "run.mcap")["states"]  # the recorder, over TLS, missed nothing
    assert isinstance(st, dict)
    assert st["recorded"] == st["published"] == 12 * 201 and st["malformed"] == 0


def launch_recorded(
    procs: list[subprocess.Popen[bytes]], sc: Path, tmp_path: Path, *args: str
) -> subprocess.Popen[bytes]:
    """``dbmc launch --json`` with a recorder writing tmp_path/run.mcap (no rerun window)."""
    record = ["--record", str(tmp_path / "run.mcap"), "--rrd", str(tmp_path / "run.rrd")]
    return launch(procs, "--json", str(sc), *args, *record)


# -- without --secure: what a stranger on the router can no longer do --------------------------
def test_a_forged_ctrl_stop_is_ignored_and_counted_by_hosts_and_recorder(
    tmp_path: Path, swarm_procs: list[subprocess.Popen[bytes]], swarm_router: str
) -> None:
    """Well-formed ctrl/stop, ctrl/start and a kill event from a stranger's
    session, before and during the run: no host stops or kills an agent, the
    recorder neither stops nor writes "done, lost 0" nor records the fault;
    both count them (foreign_ctrl). Host stats that do not parse are counted
    by the orchestrator."""
    sc = write(
        tmp_path / "fs.toml",
        LINE,
        name="fs",
        n=12,
        protocol='kind = "ppt"\nTs = 0.5',
        links="delay = 1",
        duration=2.0,
        dt=0.01,
        timeline="",
    )
    ids = prepared(sc).topo.ids
    fault = faults.from_entry("forged", {"t": 1.5, "kill": [ids[5]]}).to_entry()
    kill = EventMessage(150, 1.5, "kill", {"fault": fault})
    npz = tmp_path / "swarm.npz"
    args = ["--connect", swarm_router, "--run-id", "fs", "--procs", "2", "--out", str(npz)]
    proc = launch_recorded(swarm_procs, sc, tmp_path, *args)
    with zenoh.open(net.config("client", connect=swarm_router)) as session:
        wait_hosts(session, "fs", 2, proc)
        forged = 0
        while proc.poll() is None:
            session.put(keys.ctrl("fs", "stop"), Stop("done", 0).encode())
            session.put(keys.ctrl("fs", "start"), Start(time.time()).encode())
            session.put(keys.event("fs", "kill"), kill.encode())
            session.put(keys.host("fs", "h0", "stats"), b"{not json")
            forged += 1
            time.sleep(0.02)
    _, out, err = finish(proc)
    doc = json.loads(out)
    assert doc["reason"] == "done", doc["error"] or err
    assert forged > 0
    assert_same_trajectory(npz, reference_of(sc))
    for h in doc["hosts"].values():
        assert h["rounds"] == 200 and h["reason"] == "done"
        assert h["dropped"].get("foreign_ctrl", 0) >= 3, h
    assert doc["collector"]["dropped"]["malformed_stats"] >= 1
    s = info(tmp_path / "run.mcap")
    st = s["states"]
    assert isinstance(st, dict)
    assert st["recorded"] == st["published"] == 12 * 201 and st["lost"] == 0
    assert st["rejected"]["foreign_ctrl"] >= 3
    assert s["faults"] == []  # the forged kill was not recorded as the run's
    assert s["recording"]["reason"] == "done"  # type: ignore[index]


def test_a_flood_of_states_that_cannot_belong_to_the_run_is_refused_and_bounded(tmp_path: Path) -> None:
    """Rounds beyond the run, duplicates, wrong sizes and 1 MB payloads on a
    recorded run: the states are those published, the error rows one a round,
    and the file grows by a bounded amount whatever the flood."""
    p = prepared(feed_scenario(n=10, duration=0.5, change=None))
    feed = reference_feed(p, "fl")
    out = tmp_path / "fl.mcap"
    session, endpoint = net.open_router()
    cmd = [sys.executable, "-m", "recorder", "--connect", endpoint, "--run", "fl", "--out", str(out)]
    cmd.append("--no-rerun")
    rec = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env=ENV, start_new_session=True)
    pub = Publisher(session, "fl", feed.describe, feed.truths)
    rng = np.random.default_rng(1)
    try:
        pub.wait_recorder(30)
        key = feed.state_keys[3]
        for j in range(3000):
            session.put(key, wire.encode(wire.State(3, 10**9 + j, 1.0, 0.0)), **net.RELIABLE_PUT)
        for _ in range(20):
            big = rng.bytes(1 << 20)
            session.put(key, big, **net.RELIABLE_PUT)
            session.put(keys.event("fl", "sources"), big, **net.RELIABLE_PUT)
        pub.put_truths()
        for k in range(len(feed.x)):
            for i, payload in feed.payloads(k):
                pub.state(i, payload)
        session.put(key, wire.encode(wire.State(3, 5, 0.05, -50.0)), **net.RELIABLE_PUT)  # a replay
        pub.stop()
        _, err = rec.communicate(timeout=60)
        assert rec.returncode == 0, err
    finally:
        if rec.poll() is None:
            rec.kill()
            rec.communicate(timeout=30)
        pub.close()
        session.close()
    s = info(out)
    st = s["states"]
    assert isinstance(st, dict) and isinstance(s["channels"], dict)
    assert st["recorded"] == st["published"] == feed.x.size and st["duplicates"] == 0
    # The 1 MB events are not stamped by the orchestrator: refused as foreign before their size is looked at.
    assert st["rejected"]["beyond_run"] == 3000 and st["rejected"]["foreign_ctrl"] == 20
    assert st["rejected"]["malformed"] == 20 and st["rejected"]["duplicate"] == 1
    assert s["channels"]["recorder/rejected"] == REJECT_CAP
    assert s["channels"]["recorder/errors"] == p.rounds + 1
    assert out.stat().st_size < 2_000_000  # 40 MB were sent


def test_a_subscriber_that_never_reads_cannot_stall_the_run(
    tmp_path: Path, swarm_procs: list[subprocess.Popen[bytes]]
) -> None:
    """A stranger subscribes to everything on the embedded router and never
    reads (a one-slot FifoChannel, never drained): the router cuts it off
    (``net.ROUTER_BLOCK_CLOSE_US``) and the run completes, equal to the reference."""
    sc = write(
        tmp_path / "sl.toml",
        LINE,
        name="sl",
        n=30,
        protocol='kind = "ppt"\nTs = 0.5',
        links="delay = 1",
        duration=2.0,
        dt=0.01,
        timeline="",
    )
    endpoint = f"tcp/127.0.0.1:{net.free_port()}"
    npz = tmp_path / "swarm.npz"
    proc = launch(
        swarm_procs, str(sc), "--no-record", "--json", "--listen", endpoint, "--procs", "2", "--out", str(npz)
    )
    deadline = time.monotonic() + 30
    while True:
        try:
            stranger = zenoh.open(net.config("client", connect=endpoint))
            break
        except zenoh.ZError:
            assert proc.poll() is None and time.monotonic() < deadline, "the router never came up"
            time.sleep(0.1)
    with stranger:
        stuck = stranger.declare_subscriber(keys.everything("sl"), zenoh.handlers.FifoChannel(1))
        _, out, err = finish(proc)
        stuck.undeclare()
    doc = json.loads(out)
    assert doc["reason"] == "done", doc["error"] or err
    assert_same_trajectory(npz, reference_of(sc))


# -- a secure mesh (dbmc router --secure): the netns run is in tests/test_mesh.py --------------
def test_each_router_of_a_secure_mesh_keeps_a_host_to_its_own_keys(tmp_path: Path) -> None:
    """Two routers on loopback peered over mutual TLS (``net.mesh``'s config,
    the run's access control naming both routers): h0's puts on its own agent
    reach a reader on the other router whichever router h0 joins, its puts on
    h1's agent reach nobody; and without the peers named the routers pass
    each other nothing (the access control applies to router links too)."""
    d = tmp_path / "certs"
    certs.write_all(d, ["h0", "h1"], routers=["r0", "r1"])
    assert certs.routers_of(d) == ["r0", "r1"]
    hosts = {"h0": ["n0"], "h1": ["n1"]}

    def put_across(routers: list[str]) -> list[str]:
        a, b = f"tls/127.0.0.1:{net.free_port()}", f"tls/127.0.0.1:{net.free_port()}"
        acl = security.acl("m", hosts, routers)
        got: list[str] = []
        with (
            zenoh.open(net.router_config(a, secure=security.of(d, "r0"), acl=acl)) as ra,
            zenoh.open(net.router_config(b, a, secure=security.of(d, "r1"), acl=acl)) as rb,
            net.open_client(a, 10, secure=security.of(d, "recorder")) as reader,
        ):
            deadline = time.monotonic() + 10
            while len(list(ra.info.routers_zid())) < 1:  # the peers' link is up
                assert time.monotonic() < deadline, "the routers never connected"
                time.sleep(0.05)
            assert str(rb.zid()) in [str(z) for z in ra.info.routers_zid()]
            reader.declare_subscriber(keys.everything("m"), lambda s: got.append(s.payload.to_string()))
            for where in (a, b):
                with net.open_client(where, 10, secure=security.of(d, "h0")) as h0:
                    end = time.monotonic() + 3  # h0's own puts through the other router: the routers' link
                    while not any(g.startswith(where) for g in got) and time.monotonic() < end:
                        h0.put(keys.state("m", "h1", "n1"), f"{where} forged")
                        h0.put(keys.state("m", "h0", "n0"), f"{where} own")
                        time.sleep(0.05)
        return got

    got = put_across(["r0", "r1"])
    ends = {g.split()[0] for g in got}
    assert len(ends) == 2 and all(g.endswith(" own") for g in got), got
    got = put_across([])
    assert got and {g.split()[0] for g in got} == {got[0].split()[0]}  # the reader's own router only
