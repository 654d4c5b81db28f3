"""Zenoh key expressions of a run, defined once (DESIGN.md).

    dbmc/<run>/state/<node>        an agent's state (``dbmc.wire``)
    dbmc/<run>/ctrl/config         orchestrator's queryable: the run's config (JSON)
    dbmc/<run>/ctrl/start          start signal (JSON: t0, schedule)
    dbmc/<run>/ctrl/sources        current source set (JSON)
    dbmc/<run>/ctrl/epochs         PPT epoch schedule (JSON)
    dbmc/<run>/ctrl/stop           stop signal
    dbmc/<run>/event/<kind>        timeline events (JSON)
    dbmc/<run>/alive/<node>        liveliness token of each agent
    dbmc/<run>/host/<host>/...     agent-host reports (stats, JSON)
    dbmc/<run>/truth               ground truth of a source set (JSON, with the round it applies from)
    dbmc/<run>/recorder/alive      liveliness token of the run's recorder

Distinct run ids share no key, so swarms on one router never see each other.
"""

from __future__ import annotations

ROOT = "dbmc"


def run_root(run: str) -> str:
    return f"{ROOT}/{run}"


def everything(run: str) -> str:
    return f"{ROOT}/{run}/**"


def state(run: str, node: str) -> str:
    return f"{ROOT}/{run}/state/{node}"


def states(run: str) -> str:
    return f"{ROOT}/{run}/state/*"


def node_of_state_key(key: str) -> str:
    return key.rsplit("/", 1)[-1]


def ctrl(run: str, what: str) -> str:
    """``what`` is one of config, start, sources, epochs, stop."""
    return f"{ROOT}/{run}/ctrl/{what}"


def event(run: str, kind: str) -> str:
    return f"{ROOT}/{run}/event/{kind}"


def events(run: str) -> str:
    return f"{ROOT}/{run}/event/**"


def alive(run: str, node: str) -> str:
    return f"{ROOT}/{run}/alive/{node}"


def alive_all(run: str) -> str:
    return f"{ROOT}/{run}/alive/*"


def host(run: str, host_id: str, what: str) -> str:
    return f"{ROOT}/{run}/host/{host_id}/{what}"


def hosts(run: str, what: str) -> str:
    return f"{ROOT}/{run}/host/*/{what}"


def truth(run: str) -> str:
    return f"{ROOT}/{run}/truth"


def recorder_alive(run: str) -> str:
    return f"{ROOT}/{run}/recorder/alive"
