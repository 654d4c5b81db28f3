"""A secure run's Zenoh settings, in one place: mutual TLS and the router's access control.

``--secure DIR`` (``dbmc launch|agent|record|router``) names the folder ``dbmc
certs`` wrote. Every session then talks TLS only, presents its role's
certificate and checks the peer's against ``ca.pem`` (mutual TLS): a process
without a certificate signed by the run's CA cannot connect at all.

The router (embedded in the orchestrator, a zenohd, or each ``dbmc router
--secure`` of a mesh) then grants by the certificate's common name, denying
everything else (``acl``):

- host H: put only on its own agents' state keys (``state/H/<node>``) and on
  ``host/H/**``; its one liveliness token ``alive/H``;
  subscribe to states and ``ctrl/**``, query ``ctrl/config``;
- recorder: subscribe to and query the run's keys, its own token;
- orchestrator (when it is a client of a zenohd or a mesh router): everything of the run;
- the mesh's routers (``routers``): everything of the run, both ways: what
  comes from a peer router was checked by the router its sender joined, since
  every router of a mesh enforces the same rules on its own clients;
- any other common name: nothing, in either direction.

What the router sends a member (egress) is not filtered: members are
trusted readers; what they may *write* is what the rules restrict.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dbmc import keys
from dbmc.errors import DbmcError

#: Every message kind Zenoh's access control knows (zenoh 1.x).
ALL = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]


@dataclass(frozen=True)
class Secure:
    """The certificates one process uses: ``DIR/ca.pem`` and ``DIR/<role>.pem|key``."""

    dir: Path
    role: str

    @property
    def ca(self) -> Path:
        return self.dir / "ca.pem"

    @property
    def cert(self) -> Path:
        return self.dir / f"{self.role}.pem"

    @property
    def key(self) -> Path:
        return self.dir / f"{self.role}.key"

    def check(self) -> Secure:
        """Itself, if its three files can be read; else a DbmcError naming the file and the fix."""
        fix = (
            f"run dbmc certs {self.dir} (--hosts must list {self.role!r} if it is a host, "
            f"--routers if it is a mesh router)"
        )
        for path in (self.ca, self.cert, self.key):
            problem = _unusable(path)
            if problem:
                raise DbmcError(f"{path}: {problem}; {fix}")
        return self

    def for_role(self, role: str) -> Secure:
        return Secure(self.dir, role).check()


def _unusable(path: Path) -> str | None:
    """Why Zenoh could not read ``path`` as a certificate file (its own error
    names no file), or None: the file is opened as Zenoh will open it, without
    blocking (a FIFO in its place must not hang the process)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except FileNotFoundError:
        return "no such file"
    except PermissionError:
        return "cannot read the certificate file (permission denied)"
    except OSError as exc:
        return f"cannot read the certificate file ({exc.strerror})"
    try:
        st = os.fstat(fd)
    finally:
        os.close(fd)
    if stat.S_ISDIR(st.st_mode):
        return "is a folder, not a certificate file"
    if not stat.S_ISREG(st.st_mode):
        return "is not a regular file (a certificate file must be one)"
    return "the certificate file is empty" if st.st_size == 0 else None


def of(directory: Path | None, role: str) -> Secure | None:
    """The checked certificates of ``role`` in ``directory``, or None without ``--secure``."""
    return None if directory is None else Secure(directory, role).check()


def tls_endpoint(endpoint: str) -> str:
    """``endpoint`` if it is a ``tls/`` one; a secure run refuses anything else."""
    if not endpoint.startswith("tls/"):
        raise DbmcError(
            f"{endpoint}: a secure run talks TLS only; "
            "give a tls/HOST:PORT endpoint (e.g. tls/localhost:7447)"
        )
    return endpoint


def tls(sec: Secure, router: bool) -> dict[str, Any]:
    """``transport/link/tls`` for a router or a client: mutual TLS. A router
    presents its certificate on both sides: to the clients and routers that
    join it, and to the routers it joins (a mesh)."""
    sides = ("listen", "connect") if router else ("connect",)
    conf: dict[str, Any] = {"root_ca_certificate": str(sec.ca), "enable_mtls": True}
    for side in sides:
        conf[f"{side}_private_key"] = str(sec.key)
        conf[f"{side}_certificate"] = str(sec.cert)
    return conf


def acl(run: str, hosts: Mapping[str, Sequence[str]], routers: Sequence[str] = ()) -> dict[str, Any]:
    """``access_control`` for a router of the run: ``hosts`` maps a host id to
    its agents' node ids; ``routers``: the common names of the mesh's routers
    (its peers)."""
    root = keys.everything(run)
    rules: list[dict[str, Any]] = [
        _rule("members-read", ALL, ["egress"], [root]),
        _rule("orchestrator", ALL, ["ingress"], [root]),
        _rule(
            "recorder-read",
            ["declare_subscriber", "query", "declare_liveliness_subscriber"],
            ["ingress"],
            [root],
        ),
        # its token: the one recorder's, or a regional one's under it (``dbmc record --hosts``)
        _rule("recorder-token", ["liveliness_token"], ["ingress"], [keys.recorders_alive(run)]),
        # recorder/heard: the orchestrator asks it when a host dies (the digest path)
        _rule("recorder-heard", ["declare_queryable", "reply"], ["ingress"], [keys.recorder(run, "heard")]),
        _rule(
            "host-read",
            ["declare_subscriber", "declare_liveliness_subscriber", "query", "liveliness_query"],
            ["ingress"],
            # recorder/alive: a lockstep host waits for the recorder after a router outage;
            # event/**: a dead host's crash and kill, and its restart when it rejoins
            [
                keys.under(run, "state/**"),
                keys.under(run, "ctrl/**"),
                keys.events(run),
                keys.recorders_alive(run),
            ],
        ),
    ]
    subjects = [{"id": r, "cert_common_names": [r]} for r in ("orchestrator", "recorder")]
    policies = [
        {"rules": ["members-read", "orchestrator"], "subjects": ["orchestrator"]},
        {
            "rules": ["members-read", "recorder-read", "recorder-token", "recorder-heard"],
            "subjects": ["recorder"],
        },
    ]
    for h, nodes in hosts.items():
        rules.append(
            _rule(
                f"put-{h}",
                ["put", "declare_queryable", "reply"],  # host/<H>/digests: lost digests asked for again
                ["ingress"],
                [keys.state(run, h, n) for n in nodes] + [keys.host(run, h, "**")],
            )
        )
        rules.append(_rule(f"alive-{h}", ["liveliness_token"], ["ingress"], [keys.alive(run, h)]))
        # A rejoin's barrier: the orchestrator queries each host's hold.
        rules.append(_rule(f"hold-{h}", ["declare_queryable", "reply"], ["ingress"], [keys.hold(run, h)]))
        subjects.append({"id": f"host-{h}", "cert_common_names": [h]})
        policies.append(
            {
                "rules": ["members-read", "host-read", f"put-{h}", f"alive-{h}", f"hold-{h}"],
                "subjects": [f"host-{h}"],
            }
        )
    if routers:
        rules.append(_rule("router", ALL, ["ingress", "egress"], [root]))
        subjects.append({"id": "routers", "cert_common_names": list(routers)})
        policies.append({"rules": ["router"], "subjects": ["routers"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _rule(rid: str, messages: list[str], flows: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {"id": rid, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": key_exprs}
