"""A swarm across three "machines" (network namespaces, a router each, peered
in a line A-B, A-C) equals the reference simulator; a bandwidth limit on one
link slows it without breaking it; nothing of the mesh outlives the test.

Root only (CI runs as root): skipped with the reason where namespaces cannot
be made. The kernel here has no netem, so link delay stays simulated.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import psutil
import pytest
import yaml
import zenoh
from cryptography import x509

import net
from agent import host
from dbmc import keys
from dbmc.errors import DbmcError
from dbmc.messages import Agents, HostSlice
from dbmc.result import Result
from dbmc.simulate import reference
from dbmc.topology import split_hosts
from dbmc_cli.main import build_parser, main
from dbmc_io import scenario_args
from net import certs
from recorder.viewer import rerun_cli
from tests import netns
from tests.helpers import ENV, dbmc

ROOT = Path(__file__).resolve().parent.parent
#: The paper's 500-node PPT experiment (the built-in scenario), shortened, with link delays.
LOCKSTEP = ["--duration", "1", "--set", "links.delay=1", "--set", "links.jitter=1"]
#: Realtime: epochs short enough for the PPT bound ((D-1)·Ts = 3.25 s) to apply before the end.
REALTIME = ["--clock", "realtime", "--speed", "1", "--dt", "0.05", "--Ts", "0.25", "--duration", "5"]
REALTIME += ["--set", "links.delay=1"]
#: The throttled link: B's veth towards A carries every state of host h0.
RATE_BIT_S = 1_000_000
THROTTLED = ["--duration", "0.5", "--set", "links.delay=1"]


@pytest.fixture
def mesh_ok() -> None:
    reason = netns.unavailable()
    if reason:
        pytest.skip(f"network namespaces unavailable: {reason}")


def reference_of(*flags: str) -> Result:
    return reference(scenario_args.load(build_parser().parse_args(["simulate", *flags])))


def assert_same_trajectory(npz: Path, ref: Result) -> None:
    got = np.load(npz)
    assert np.array_equal(got["rec_rounds"], ref.rec_rounds)
    assert np.max(np.abs(got["rec_x"] - ref.rec_x)) <= 1e-12


def swarm(m: netns.Mesh, run_id: str, *flags: str) -> dict[str, Any]:
    try:
        return m.swarm(run_id, netns.SPREAD, *flags)
    except RuntimeError as exc:
        raise AssertionError(str(exc)) from None


@pytest.fixture
def mesh(mesh_ok: None) -> Iterator[netns.Mesh]:
    with netns.Mesh() as m:
        yield m
    assert not m.leftovers()


@pytest.mark.swarm
def test_a_swarm_across_three_namespaces_equals_the_reference(mesh: netns.Mesh, tmp_path: Path) -> None:
    npz, mcap = tmp_path / "lockstep.npz", tmp_path / "lockstep.mcap"
    doc = swarm(mesh, "mesh1", *LOCKSTEP, "--out", str(npz), "--record", str(mcap))
    assert_same_trajectory(npz, reference_of(*LOCKSTEP))
    s = doc["summary"]
    assert s["checks_failed"] == 0 and s["checks_passed"] > 0
    assert sorted(doc["hosts"]) == ["h0", "h1"]
    assert sum(h["received_remote"] for h in doc["hosts"].values()) > 0  # B and C did talk, through A
    info = dbmc("info", str(mcap), "--json")
    assert info.returncode == 0, info.stderr
    st = json.loads(info.stdout)["states"]
    assert st["published"] == st["recorded"] == 500 * 101
    assert st["lost"] == st["missing"] == st["duplicates"] == 0

    rt = swarm(mesh, "mesh2", *REALTIME, "--no-record")["summary"]
    assert rt["final_max_abs_error"] <= rt["band"]

    # A token bucket on B -> A: the run waits for the link, and still equals the reference.
    mesh.tc("B", "A", "qdisc add", "root", "tbf", "rate", f"{RATE_BIT_S}bit", "burst", "16kb", "limit", "1mb")
    sent = mesh.tx_bytes("B", "A")
    slow = swarm(mesh, "mesh3", *THROTTLED, "--no-record", "--out", str(tmp_path / "slow.npz"))
    sent = mesh.tx_bytes("B", "A") - sent
    assert_same_trajectory(tmp_path / "slow.npz", reference_of(*THROTTLED))
    qdisc = json.loads(mesh.tc("B", "A", "-s -j qdisc show"))[0]
    assert qdisc["kind"] == "tbf" and qdisc["overlimits"] > 0  # the bucket did hold packets back
    # What crossed the link during the run needed at least this long at the rate.
    assert slow["run_s"] >= 0.8 * sent * 8 / RATE_BIT_S
    fast_per_round, slow_per_round = doc["run_s"] / 100, slow["run_s"] / 50
    print(f"mesh lockstep: {fast_per_round * 1e3:.1f} ms/round; throttled: {slow_per_round * 1e3:.1f}")


@pytest.mark.swarm
def test_the_mesh_is_removed_when_its_block_fails(mesh_ok: None) -> None:
    with pytest.raises(RuntimeError, match="inside"), netns.Mesh() as m:
        assert set(m.ns.values()) <= netns.namespaces()
        assert all(p.poll() is None for p in m.procs) and len(m.procs) == 3
        raise RuntimeError("a failure inside the block")
    assert not m.leftovers()
    assert not set(m.ns.values()) & netns.namespaces()


@pytest.mark.swarm
def test_router_rejects_a_malformed_endpoint() -> None:
    r = dbmc("router", "--listen", "10.0.0.1:7447")
    assert r.returncode == 2
    assert "not a Zenoh endpoint" in r.stderr and "tcp/127.0.0.1:7447" in r.stderr
    assert "Traceback" not in r.stderr


def parsed(cmd: list[str]) -> argparse.Namespace:
    assert cmd[0] == "dbmc", cmd
    try:
        return build_parser().parse_args(cmd[1:])
    except SystemExit:
        raise AssertionError(f"docker-compose.multi.yml: command not accepted: {cmd}") from None


def option(cmd: list[str], flag: str) -> str:
    assert flag in cmd, (flag, cmd)
    return cmd[cmd.index(flag) + 1]


def test_multi_machine_compose_runs_a_secure_mesh_with_a_recorder_per_machine() -> None:
    """Every process joins its own machine's router over TLS with the run's
    certificates; the routers are the mesh's (``--routers`` of the certs
    service) and take the launch's run (``--procs``, ``--run-id``); one
    recorder per machine, for that machine's hosts."""
    services = yaml.safe_load((ROOT / "docker-compose.multi.yml").read_text())["services"]
    machines: dict[str, dict[str, argparse.Namespace]] = {}
    raw: dict[str, list[str]] = {}
    for name, svc in services.items():
        (profile,) = svc["profiles"]
        cmd = raw[name] = svc["command"]
        machines.setdefault(profile, {})[name] = parsed(cmd)
        assert svc["build"] == "." and svc["image"] == "dbmc:local", name
    assert sorted(machines) == ["certs", "first", "second"]
    (made,) = machines.pop("certs").values()
    assert made.command == "certs" and str(made.dir) == "out/certs"
    routers = {p: next(n for n, a in m.items() if a.command == "router") for p, m in machines.items()}
    first = machines["first"][routers["first"]]
    assert first.listen == ["tls/0.0.0.0:7447"] and first.connect == []
    assert services[routers["first"]]["ports"] == ["7447:7447"]
    second = machines["second"][routers["second"]]
    assert second.connect == ["tls/${DBMC_FIRST:-}:7447"]  # the first machine's published port
    (launch,) = [a for m in machines.values() for a in m.values() if a.command == "launch"]
    assert launch.external_hosts and launch.external_recorder
    assert sorted(a.name for a in (first, second)) == made.routers.split(",")
    assert made.san.split(",") == [*routers.values(), "${DBMC_FIRST:-}"]
    hosts: dict[str, list[str]] = {}
    recorded: dict[str, list[str]] = {}
    for profile, procs in machines.items():
        for name, a in procs.items():
            assert str(a.secure) == "out/certs", name
            if a.command == "router":
                assert (a.procs, a.run_id) == (launch.procs, launch.run_id), name
                continue
            assert a.connect == [f"tls/{routers[profile]}:7447"], name  # its own machine's router
            assert routers[profile] in services[name]["depends_on"], name
            if a.command in ("agent", "record"):
                assert a.run == launch.run_id, name
            if a.command == "agent":
                hosts.setdefault(profile, []).append(a.host)
            if a.command == "record":
                assert profile not in recorded, f"two recorders on the {profile} machine"
                recorded[profile] = option(raw[name], "--hosts").split(",")
    assert sorted(h for hs in hosts.values() for h in hs) == [f"h{i}" for i in range(launch.procs)]
    assert made.hosts.split(",") == [f"h{i}" for i in range(launch.procs)]
    assert recorded == hosts  # each machine's recorder takes exactly its own hosts
    assert launch.recorders == "per-router"
    for profile, hs in recorded.items():  # each part where the set reads it: RUN.<hosts>.mcap
        (rec,) = [a for a in machines[profile].values() if a.command == "record"]
        assert str(rec.out) == f"out/{launch.run_id}.{'+'.join(hs)}.mcap", rec.out
    assert launch.region == [(f"tls/{routers['second']}:7447", tuple(recorded["second"]))]


def compose_command() -> list[str] | None:
    """Docker's own compose parser: the ``docker compose`` plugin, else
    ``docker-compose`` (``make compose`` installs Debian's); None if neither."""
    try:
        plugin = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=30)
        if plugin.returncode == 0:
            return ["docker", "compose"]
    except FileNotFoundError:
        pass
    return ["docker-compose"] if shutil.which("docker-compose") else None


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "profiles"),
    [("docker-compose.yml", [None]), ("docker-compose.multi.yml", ["certs", "first", "second"])],
)
def test_compose_files_pass_composes_own_check(name: str, profiles: list[str | None]) -> None:
    """``compose config`` (the file read, interpolated and validated against
    the Compose specification, no engine needed) for every profile; the
    second machine's router then connects to the first machine's address."""
    compose = compose_command()
    if compose is None:
        pytest.skip("no docker compose and no docker-compose here (make compose installs it as root)")
    env = {**ENV, "DBMC_FIRST": "192.0.2.1"}  # a documentation address: nothing is contacted
    for profile in profiles:
        cmd = [*compose, "-f", str(ROOT / name), *(["--profile", profile] if profile else []), "config"]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
        assert done.returncode == 0, f"{name} --profile {profile}: {done.stderr}"
        services = yaml.safe_load(done.stdout)["services"]
        if profile == "second":
            assert "tls/192.0.2.1:7447" in services["router-second"]["command"]


#: ``Agents``' columns, in order: one agent and its one incoming link.
ONE_AGENT = (
    ("a",), (0,), (2.0,), (1,), (0, 1), ("b",), (1,), ("h1",), (0,), (1.0,), (1,), (0,), (0.0,), (9,)
)  # fmt: skip
#: A host slice small enough to read (one agent, one incoming link).
SLICE = HostSlice.decode(
    json.dumps(
        {
            "format": 1,
            "run": "slow",
            "gain": {"kind": "nominal", "eta": 1.0},
            "dt": 0.01,
            "rounds": 10,
            "clock": "lockstep",
            "speed": 1.0,
            "absolute": False,
            "seed": 3,
            "perturbation": {"kind": "none"},
            "events": [],
            "agents": Agents(*ONE_AGENT).to_obj(),
            "truths": [{"round": 0, "x_star": [0.0]}],
            "sample_every": 1,
            "digests": True,
        }
    ).encode()
)


def test_a_host_waits_for_a_config_slower_than_two_seconds() -> None:
    """A large slice through several routers takes seconds: the host keeps its
    query open for the rest of --config-timeout instead of failing on Zenoh's
    Timeout reply."""
    router, endpoint = net.open_router()
    replies: list[float] = []

    def slow(query: zenoh.Query) -> None:
        time.sleep(3.0)
        replies.append(time.monotonic())
        query.reply(query.key_expr, SLICE.encode())

    with router, zenoh.open(net.config("client", connect=endpoint)) as client:
        queryable = router.declare_queryable(keys.ctrl("slow", "config"), slow)
        querier = client.declare_querier(keys.ctrl("slow", "config"))
        deadline = time.monotonic() + 10
        while not querier.matching_status.matching:  # the declaration reaches the client's router
            assert time.monotonic() < deadline, "the queryable never reached the client"
            time.sleep(0.01)
        querier.undeclare()
        assert host.fetch_config(client, "slow", "h3", timeout=20.0)[0] == SLICE
        assert len(replies) == 1
        queryable.undeclare()


def test_connect_takes_repeated_options_and_comma_lists() -> None:
    parser = build_parser()
    a, b, c = "tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447", "tls/router.example:7447"
    for cmd in (["agent", "--host", "h0"], ["record"], ["launch"]):
        got = parser.parse_args([*cmd, "--connect", f"{a},{b}", "--connect", c]).connect
        assert got == [a, b, c], cmd
    assert parser.parse_args(["agent", "--host", "h0"]).connect == ["tcp/127.0.0.1:7447"]
    assert parser.parse_args(["record"]).connect == ["tcp/127.0.0.1:7447"]
    assert parser.parse_args(["launch"]).connect is None  # embed a router


def test_a_client_given_several_routers_joins_the_first_that_answers() -> None:
    first, first_ep = net.open_router()
    second, second_ep = net.open_router()
    dead = f"tcp/127.0.0.1:{net.free_port()}"
    with first, second:
        with net.open_client([dead, second_ep, first_ep], timeout=10) as client:
            assert [str(z) for z in client.info.routers_zid()] == [str(second.zid())]
        with net.open_client([first_ep, second_ep], timeout=10) as client:
            assert [str(z) for z in client.info.routers_zid()] == [str(first.zid())]


@pytest.mark.swarm
def test_router_prints_its_endpoint_and_stops_cleanly_on_sigterm(
    swarm_procs: list[subprocess.Popen[bytes]],
) -> None:
    endpoint = f"tcp/127.0.0.1:{net.free_port()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "dbmc_cli", "router", "--listen", endpoint],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
        env=ENV,
    )
    swarm_procs.append(proc)
    assert proc.stdout is not None
    assert f"listening on {endpoint}" in proc.stdout.readline().decode()
    with net.open_client(endpoint, timeout=10):  # it is a router clients can join
        pass
    taken = dbmc("router", "--listen", endpoint)  # the same port again
    assert taken.returncode == 2 and "cannot listen on" in taken.stderr and "Traceback" not in taken.stderr
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0


#: The secure mesh's run (50 rounds): every router takes these scenario options for its access control.
SECURE = ["--duration", "0.5", "--set", "links.delay=1", "--set", "links.jitter=1"]
SECURE_RUN = ("--procs", "2", "--run-id", "smesh", *SECURE)
INTRUDE = ("-m", "tests.intruder", "intrude")


def stopped(proc: subprocess.Popen[bytes]) -> dict[str, Any]:
    """SIGTERM to a ``tests.intruder`` process, then the JSON line it prints."""
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err.decode()[-2000:]
    doc: dict[str, Any] = json.loads(out.decode().splitlines()[-1])
    return doc


def ready(proc: subprocess.Popen[bytes]) -> subprocess.Popen[bytes]:
    assert proc.stdout is not None
    line = proc.stdout.readline().decode()
    assert line.strip() == "ready", proc.communicate(timeout=30)[1].decode()[-2000:]
    return proc


@pytest.mark.swarm
def test_a_secure_mesh_runs_and_every_router_keeps_outsiders_and_forgers_out(
    mesh_ok: None, tmp_path: Path
) -> None:
    """``dbmc router --secure`` in each namespace: the run across the line
    equals the reference. At every router an intruder without a certificate,
    or with one of another CA, cannot connect; certified as ``mallory`` it
    receives nothing; with h0's certificate its states of h1's agents, its
    puts on h1's keys and its ``ctrl/stop`` reach nobody — refused by the
    router it joined, whichever that is — while its puts on h0's own keys
    cross the mesh (so the refusals are the access control's). The run is
    recorded by one recorder per router, each on its router over TLS."""
    d, foreign = tmp_path / "certs", tmp_path / "foreign"
    routers = ",".join(netns.ROUTER_NAMES.values())
    san = ",".join(netns.ADDRESSES)
    made = dbmc("certs", str(d), "--hosts", "h0,h1,mallory", "--routers", routers, "--san", san)
    assert made.returncode == 0, made.stderr
    assert dbmc("certs", str(foreign), "--hosts", "h0").returncode == 0
    topo = scenario_args.load(build_parser().parse_args(["simulate", *SECURE])).topo
    h1 = [f"{i}={topo.ids[i]}" for i in split_hosts(topo, 2)["h1"][:20]]
    npz, mcap = tmp_path / "secure.npz", tmp_path / "secure.mcap"
    with netns.Mesh(netns.SecureMesh(d, SECURE_RUN)) as m:
        witness = ready(m.spawn("A", "-m", "tests.intruder", "witness", m.endpoint("A"), str(d), "smesh"))
        intrude = (str(d), str(foreign), "smesh", *h1)
        intruders = {ns: m.spawn(ns, *INTRUDE, m.endpoint(ns), *intrude) for ns in "ABC"}
        for proc in intruders.values():
            ready(proc)
        doc = swarm(m, "smesh", *SECURE, "--out", str(npz), "--record", str(mcap), *per_router(m))
        attacks = {ns: stopped(proc) for ns, proc in intruders.items()}
        seen = stopped(witness)
    assert not m.leftovers()
    assert_same_trajectory(npz, reference_of(*SECURE))
    for h in doc["hosts"].values():
        assert h["reason"] == "done" and sum(h["dropped"].values()) == 0, h
    for ns, a in attacks.items():
        assert a["no_cert"] and a["foreign_ca"], (ns, a)  # could not connect
        assert a["rounds"] > 0 and a["mallory_seen"] == 0, (ns, a)
        assert seen.get(f"probe {m.endpoint(ns)}", 0) > 0, (ns, seen)  # h0's own keys do cross
    assert "forged" not in seen and "forged_states" not in seen, seen
    # One recorder per router, each on its own router's TLS endpoint: the set is every state once.
    assert sorted(Path(f).name for f in doc["recordings"]) == ["secure.h0.mcap", "secure.h1.mcap"]
    info = dbmc("info", str(mcap), "--json", "--verify")
    assert info.returncode == 0, info.stderr
    s = json.loads(info.stdout)
    st = s["states"]
    assert st["published"] == st["recorded"] == 500 * 51
    regions = s["recording"]["regions"]
    assert [(r["region"], r["finished"]) for r in regions] == [("h0", True), ("h1", True)]
    assert all(r["states"] == r["published"] > 0 for r in regions), regions
    # The recorders refuse h0's probes (its own key, not JSON) and nothing else.
    assert st["duplicates"] == 0 and set(st["rejected"]) <= {"malformed"}, st


def test_a_secure_router_needs_its_name_the_run_and_tls_endpoints(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = tmp_path / "certs"
    certs.write_all(d, ["h0", "h1"], san=("10.0.0.1",), routers=["r0", "r1"])
    cert = x509.load_pem_x509_certificate((d / "r1.pem").read_bytes())
    assert cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value == "r1"
    cert.verify_directly_issued_by(x509.load_pem_x509_certificate((d / "ca.pem").read_bytes()))
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1", "10.0.0.1"]
    tls = "tls/127.0.0.1:7447"
    cases = {
        "add --secure DIR": ["--listen", tls, "--procs", "2"],
        "--name (r0, r1 in": ["--listen", tls, "--secure", str(d), "--procs", "2"],
        "not a router of": ["--listen", tls, "--secure", str(d), "--name", "h0", "--procs", "2"],
        "give --procs P": ["--listen", tls, "--secure", str(d), "--name", "r0"],
        "talks TLS only": ["--listen", "tcp/127.0.0.1:1", "--secure", str(d), "--name", "r0", "--procs", "2"],
    }
    for why, argv in cases.items():
        assert main(["router", *argv]) == 2, why
        err = capsys.readouterr().err
        assert why in err and err.count("\n") == 1 and "Traceback" not in err, (why, err)
    with pytest.raises(DbmcError, match="--routers: 'recorder' is a role name"):
        certs.write_all(tmp_path / "other", ["h0"], routers=["recorder"])
    with pytest.raises(DbmcError, match="a name appears twice"):
        certs.write_all(tmp_path / "other", ["h0"], routers=["h0"])
def per_router(m: netns.Mesh) -> list[str]:
    """One recorder per router: host h0's states on router B, h1's on router C."""
    regions = ["--region", f"{m.endpoint('B')}=h0", "--region", f"{m.endpoint('C')}=h1"]
    return ["--recorders", "per-router", *regions]


def errors_only(rrd: Path) -> Path:
    """The error curves of a rerun stream (nothing of the graph, events, lag),
    in chunks compacted alike (``rerun rrd filter``, ``optimize``): two of
    them compare equal (``rerun rrd compare``) when their errors are equal."""
    cli, out = rerun_cli(), rrd.with_suffix(".errors.rrd")
    drop = [a for e in ("/events", "/graph/nodes", "/graph/edges", "/graph/sources", "/recorder/lag",
                        "/__properties") for a in ("--drop-entity", e)]
    subprocess.run([cli, "rrd", "filter", str(rrd), *drop, "-o", str(out) + ".tmp"], check=True,
                   capture_output=True, env=ENV, timeout=120)
    subprocess.run([cli, "rrd", "optimize", str(out) + ".tmp", "-o", str(out)], check=True,
                   capture_output=True, env=ENV, timeout=120)
    return out


def replayed(mcap: Path) -> Path:
    rrd = mcap.with_suffix(".replay.rrd")
    done = dbmc("replay", str(mcap), "--fast", "--rrd", str(rrd))
    assert done.returncode == 0, done.stderr
    return errors_only(rrd)


@pytest.mark.swarm
def test_one_recorder_per_router_records_the_run_as_one(mesh: netns.Mesh, tmp_path: Path) -> None:
    one, per = tmp_path / "one.mcap", tmp_path / "set.mcap"
    swarm(mesh, "reg1", *LOCKSTEP, "--record", str(one))
    doc = swarm(mesh, "reg2", *LOCKSTEP, "--record", str(per), *per_router(mesh))
    assert sorted(Path(f).name for f in doc["recordings"]) == ["set.h0.mcap", "set.h1.mcap"]
    assert not per.exists()
    for verify in ([], ["--verify"]):
        got = dbmc("info", str(per), "--json", *verify)
        assert got.returncode == 0, got.stderr
        s = json.loads(got.stdout)
        st = s["states"]
        assert st["published"] == st["recorded"] == 500 * 101
        assert st["lost"] == st["missing"] == st["duplicates"] == 0
        regions = s["recording"]["regions"]
        got_parts = [(r["region"], r["finished"], r["lost"]) for r in regions]
        assert got_parts == [("h0", True, 0), ("h1", True, 0)]
        assert sum(r["states"] for r in regions) == st["recorded"]
        assert all(r["states"] == r["published"] for r in regions)
    # Replayed into rerun, the set gives the errors the one recorder's file gives.
    a, b = replayed(one), replayed(per)
    same = subprocess.run([rerun_cli(), "rrd", "compare", "--unordered", "--ignore-timeline", "log_time",
                           str(a), str(b)], capture_output=True, text=True, env=ENV, timeout=120)
    assert same.returncode == 0, same.stderr[-2000:]


@pytest.mark.swarm
def test_a_regional_recorder_killed_is_named_with_its_parts_missing_states(
    mesh: netns.Mesh, tmp_path: Path
) -> None:
    per = tmp_path / "k.mcap"
    part = tmp_path / "k.h1.mcap"
    killed: list[int] = []

    def kill_h1(launch: subprocess.Popen[bytes]) -> None:
        """Once h1's part holds some rounds, its recorder SIGKILLed."""
        if killed or not part.exists() or part.stat().st_size < 300_000:
            return
        for c in psutil.Process(launch.pid).children(recursive=True):
            if "recorder" in c.cmdline()[1:3] and "h1" in c.cmdline():
                c.send_signal(signal.SIGKILL)
                killed.append(c.pid)

    with pytest.raises(RuntimeError) as failed:
        mesh.swarm("reg3", netns.SPREAD, "--duration", "5", "--record", str(per), *per_router(mesh),
                   during=kill_h1)
    assert killed
    text = str(failed.value)
    m = re.search(r"the recorder of region h1 \(hosts h1\) \(\S+k\.h1\.mcap\) was killed by SIGKILL "
                  r"during the run, at round \d+; (\d+) of the (\d+) states published so far", text)
    assert m, text
    s = json.loads(dbmc("info", str(per), "--json").stdout)
    h0, h1 = s["recording"]["regions"]
    assert h0["region"] == "h0" and h0["finished"]
    assert h1["region"] == "h1" and not h1["finished"] and "h1" in s["recording"]["problem"]
    assert int(m[1]) == int(m[2]) - h1["states"] > 0  # its part's missing states: published - recorded
