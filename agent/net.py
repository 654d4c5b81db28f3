"""Zenoh sessions of the swarm: how agent hosts and the orchestrator join a router.

Every state publisher is reliable with blocking congestion control, set
explicitly: zenoh's default (``DROP``) silently loses messages from a fast
publisher, and lockstep needs every round to arrive (loss is simulated at the
receiver from seeded draws, never left to the transport).
"""

from __future__ import annotations

import json
import socket
import time

import zenoh

from dbmc.errors import DbmcError

#: The embedded router's TCP send buffer per link, bytes. Left to the kernel it
#: grows to megabytes, and a subscriber slower than the swarm (the recorder)
#: then has seconds of states queued in the router's socket; 128 KiB keeps
#: that to a fraction of a second and pushes back on the publishers sooner.
ROUTER_SNDBUF = 128 * 1024

RELIABLE = {
    "congestion_control": zenoh.CongestionControl.BLOCK,
    "reliability": zenoh.Reliability.RELIABLE,
}


def config(mode: str, listen: str | None = None, connect: str | None = None) -> zenoh.Config:
    """A session config without multicast scouting: the swarm meets at one
    router (``listen`` for the embedded one, ``connect`` for its members)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([listen]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([connect]))
    return conf


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (the caller retries if taken meanwhile)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def open_router(host: str = "127.0.0.1", tries: int = 5) -> tuple[zenoh.Session, str]:
    """An embedded router on a free port of ``host``; returns it and its endpoint."""
    last: Exception | None = None
    for _ in range(tries):
        endpoint = f"tcp/{host}:{free_port(host)}"
        try:
            conf = config("router", listen=endpoint)
            conf.insert_json5("transport/link/tcp/so_sndbuf", str(ROUTER_SNDBUF))
            return zenoh.open(conf), endpoint
        except zenoh.ZError as exc:  # the port was taken between probe and bind
            last = exc
    raise DbmcError(f"cannot start an embedded Zenoh router on {host} ({last})")


def open_client(endpoint: str, timeout: float, rcvbuf: int | None = None) -> zenoh.Session:
    """A client session on the router at ``endpoint``, retrying until ``timeout``;
    ``rcvbuf`` sets its TCP receive buffer (bytes) instead of the kernel's."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            conf = config("client", connect=endpoint)
            if rcvbuf:
                conf.insert_json5("transport/link/tcp/so_rcvbuf", str(rcvbuf))
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            if time.monotonic() >= deadline:
                raise DbmcError(
                    f"cannot reach the Zenoh router at {endpoint} ({exc}); check the address, "
                    f"or start one (zenohd, or dbmc launch without --connect)"
                ) from None
            time.sleep(0.2)
