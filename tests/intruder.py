"""Processes that attack a secure mesh from inside a namespace (tests/test_mesh.py).

    python -m tests.intruder intrude ENDPOINT CERTS FOREIGN RUN INDEX=NODE ...
    python -m tests.intruder witness ENDPOINT CERTS RUN

``intrude``, at one router: connects without a certificate of its own, and
with a certificate of another CA (``FOREIGN``, another ``dbmc certs``); then,
certified by the run's CA, as ``mallory`` (a name no policy knows) it
subscribes to everything of the run, and as host ``h0`` it publishes states
of h1's agents on their keys (``state/h1/NODE``; ``INDEX=NODE``: index and id, x = -50),
on ``host/h1/forged``, a ``ctrl/stop``,
and on its own ``host/h0/probe`` (allowed: the proof that its puts travel).
``witness``, the recorder's certificate, counts what of that arrives.

Each prints ``ready`` once its sessions are up, works until SIGTERM, then
prints one JSON line and exits 0.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
from collections import Counter
from pathlib import Path

import zenoh

import net
from dbmc import keys, wire
from dbmc.messages import Stop
from net.security import Secure

#: x of every forged state: no agent of the run ever holds it.
FORGED_X = -50.0


def client(endpoint: str, ca: Path, cert: Secure | None) -> zenoh.Config:
    """A TLS client trusting ``ca``; with ``cert`` it presents that certificate."""
    conf = net.config("client", connect=endpoint)
    tls: dict[str, object] = {"root_ca_certificate": str(ca)}
    if cert is not None:
        tls |= {"connect_private_key": str(cert.key), "connect_certificate": str(cert.cert)}
        tls["enable_mtls"] = True
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    return conf


def refused(conf: zenoh.Config) -> bool:
    try:
        zenoh.open(conf).close()
    except zenoh.ZError:
        return True
    return False


def until_sigterm() -> threading.Event:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    return stop


def intrude(endpoint: str, certs: Path, foreign: Path, run: str, nodes: list[str]) -> dict[str, object]:
    stop = until_sigterm()
    ca = certs / "ca.pem"
    report: dict[str, object] = {
        "no_cert": refused(client(endpoint, ca, None)),
        "foreign_ca": refused(client(endpoint, ca, Secure(foreign, "h0"))),
    }
    seen: list[str] = []
    with (
        zenoh.open(client(endpoint, ca, Secure(certs, "mallory"))) as spy,
        zenoh.open(client(endpoint, ca, Secure(certs, "h0"))) as rogue,
    ):
        spy.declare_subscriber(keys.everything(run), lambda s: seen.append(str(s.key_expr)))
        print("ready", flush=True)
        rounds = 0
        while not stop.is_set():
            for agent in nodes:
                index, node = agent.split("=", 1)
                forged = wire.State(int(index), 1 + rounds, 0.0, FORGED_X)
                rogue.put(keys.state(run, "h1", node), wire.encode(forged))
            rogue.put(keys.host(run, "h1", "forged"), b"forged")
            rogue.put(keys.host(run, "h0", "probe"), endpoint.encode())
            rogue.put(keys.ctrl(run, "stop"), Stop("forged", 0).encode())
            rounds += 1
            stop.wait(0.05)
    report |= {"mallory_seen": len(seen), "rounds": rounds}
    return report


def witness(endpoint: str, certs: Path, run: str) -> dict[str, object]:
    stop = until_sigterm()
    counts: Counter[str] = Counter()

    def on_state(sample: zenoh.Sample) -> None:
        if wire.decode(sample.payload.to_bytes()).x == FORGED_X:
            counts["forged_states"] += 1

    def on_host(sample: zenoh.Sample) -> None:
        what = str(sample.key_expr).rsplit("/", 1)[-1]
        counts["probe " + sample.payload.to_string() if what == "probe" else what] += 1

    with zenoh.open(client(endpoint, certs / "ca.pem", Secure(certs, "recorder"))) as session:
        session.declare_subscriber(keys.states(run), on_state)
        session.declare_subscriber(keys.under(run, "host/*/forged"), on_host)
        session.declare_subscriber(keys.under(run, "host/*/probe"), on_host)
        print("ready", flush=True)
        stop.wait()
    return dict(counts)


def main() -> None:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="what", required=True)
    i = sub.add_parser("intrude")
    for name in ("endpoint", "certs", "foreign", "run"):
        i.add_argument(name)
    i.add_argument("nodes", nargs="+")
    w = sub.add_parser("witness")
    for name in ("endpoint", "certs", "run"):
        w.add_argument(name)
    a = p.parse_args()
    if a.what == "intrude":
        out = intrude(a.endpoint, Path(a.certs), Path(a.foreign), a.run, a.nodes)
    else:
        out = witness(a.endpoint, Path(a.certs), a.run)
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
