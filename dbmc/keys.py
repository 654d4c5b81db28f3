"""Zenoh key expressions of a run, defined once (docs/keys.md).

    dbmc/<run>/state/<host>/<node> an agent's state (``dbmc.wire``), under its host's id: a
                                   region's recorder and a host's access control take
                                   ``state/<host>/*``, one key expression per host
    dbmc/<run>/ctrl/config         orchestrator's queryable: the run description,
                                   ?host=H that host's slice, ?recorder: asked by the recorder
    dbmc/<run>/ctrl/claim          orchestrator's queryable: a free host slice for
                                   a ``--host auto`` host (each answered once)
    dbmc/<run>/ctrl/rejoin         orchestrator's queryable: ?host=H, a dead host's
                                   new process asks to rejoin (its slice, the restart round)
    dbmc/<run>/ctrl/round          orchestrator's queryable: the round it has followed the run to
    dbmc/<run>/ctrl/start          start signal
    dbmc/<run>/ctrl/stop           stop signal
    dbmc/<run>/ctrl/epoch          orchestrator: a PPT epoch starts (clocks.sync = announced)
    dbmc/<run>/ctrl/orchestrator   liveliness token of the orchestrator
    dbmc/<run>/event/<kind>        timeline events
    dbmc/<run>/alive/<host>        liveliness token of each agent host (its agents' life)
    dbmc/<run>/host/<host>/stats   an agent host's stats
    dbmc/<run>/host/<host>/digest  a host's per-round digests (what the orchestrator follows)
    dbmc/<run>/host/<host>/hold    a host's queryable: stop stepping after the current round
                                   and reply with it (a rejoin's barrier); ?release: go on
    dbmc/<run>/host/<host>/digests a host's queryable: its recent digests again, ?from=K&to=L
    dbmc/<run>/ctrl/truth/<host>   orchestrator to a host: its digests' truth after a host's death
    dbmc/<run>/truth               ground truth of a source set (with the round it applies from)
    dbmc/<run>/recorder/alive      liveliness token of the run's recorder
    dbmc/<run>/recorder/alive/<r>  liveliness token of region r's recorder (one per router)
    dbmc/<run>/recorder/<what>     what the recorder adds to a recording (topology, errors, rejected, gap)
    dbmc/<run>/recorder/heard      recorder's queryable: per agent its last round, count and
                                   recent states, ?agents=I,J,..&from=K

The payloads are ``dbmc.wire`` (states) and ``dbmc.messages`` (the rest).

Distinct run ids share no key, so swarms on one router never see each other.
"""

from __future__ import annotations

from collections.abc import Sequence

ROOT = "dbmc"


def run_root(run: str) -> str:
    return f"{ROOT}/{run}"


def everything(run: str) -> str:
    return f"{ROOT}/{run}/**"


def state(run: str, host_id: str, node: str) -> str:
    """Node ``node``'s state key; ``host_id`` is its host's (the run
    description's ``host_of``)."""
    return f"{ROOT}/{run}/state/{host_id}/{node}"


def states(run: str) -> str:
    """Every state key of the run."""
    return f"{ROOT}/{run}/state/*/*"


def host_states(run: str, host_id: str) -> str:
    """The state keys of one host's agents."""
    return f"{ROOT}/{run}/state/{host_id}/*"


def state_keys(run: str, hosts: Sequence[str], nodes: Sequence[str]) -> list[str]:
    """``state`` of each node of ``nodes``, ``hosts`` its host's id."""
    return [f"{ROOT}/{run}/state/{h}/{node}" for h, node in zip(hosts, nodes, strict=True)]


def state_prefix(run: str) -> str:
    """What every state key of the run starts with."""
    return f"{ROOT}/{run}/state/"


def node_of_state_key(key: str) -> str:
    return key.rsplit("/", 1)[-1]


def host_of_alive_key(key: str) -> str:
    return key.rsplit("/", 1)[-1]


def ctrl(run: str, what: str) -> str:
    """``what`` is one of config, claim, rejoin, start, stop, orchestrator."""
    return f"{ROOT}/{run}/ctrl/{what}"


def epoch(run: str) -> str:
    """Where the orchestrator announces each PPT epoch's start (``dbmc.skew``)."""
    return f"{ROOT}/{run}/ctrl/epoch"


def config_selector(run: str, host_id: str) -> str:
    """The selector of one host's slice on the config queryable."""
    return f"{ROOT}/{run}/ctrl/config?host={host_id}"


def recorder_config_selector(run: str, region: str = "") -> str:
    """The selector a recorder asks for the run description on: the
    orchestrator believes ``recorder/heard`` answers from that session only
    (on the agents of its ``region``, for a regional recorder)."""
    return f"{ROOT}/{run}/ctrl/config?recorder" + (f"={region}" if region else "")


def rejoin_selector(run: str, host_id: str) -> str:
    """The selector a dead host's new process asks on to rejoin the run."""
    return f"{ROOT}/{run}/ctrl/rejoin?host={host_id}"


def hold(run: str, host_id: str, release: bool = False) -> str:
    """The selector of a host's hold queryable (``release``: let it go on)."""
    return f"{ROOT}/{run}/host/{host_id}/hold" + ("?release" if release else "")


def under(run: str, rel: str) -> str:
    """The key ``rel`` (e.g. ``event/sources``) under the run's root."""
    return f"{ROOT}/{run}/{rel}"


def rel_of(run: str, key: str) -> str:
    """The inverse of ``under``: the key relative to the run's root."""
    prefix = f"{ROOT}/{run}/"
    if not key.startswith(prefix):
        raise ValueError(f"{key!r} is not a key of run {run!r}")
    return key[len(prefix) :]


def event(run: str, kind: str) -> str:
    return f"{ROOT}/{run}/event/{kind}"


def events(run: str) -> str:
    return f"{ROOT}/{run}/event/**"


def event_prefix(run: str) -> str:
    """What every event key of the run starts with."""
    return f"{ROOT}/{run}/event/"


def alive(run: str, host_id: str) -> str:
    """A host's liveliness token: one per host, whatever its agents' number
    (its agents are the ones of its slice)."""
    return f"{ROOT}/{run}/alive/{host_id}"


def alive_all(run: str) -> str:
    return f"{ROOT}/{run}/alive/*"


def host(run: str, host_id: str, what: str) -> str:
    return f"{ROOT}/{run}/host/{host_id}/{what}"


def hosts(run: str, what: str) -> str:
    return f"{ROOT}/{run}/host/*/{what}"


def host_of_stats_key(key: str) -> str:
    """The host id of a ``host/<H>/stats`` (or ``host/<H>/digest``) key."""
    return key.rsplit("/", 2)[-2]


def truth(run: str) -> str:
    return f"{ROOT}/{run}/truth"


def recorder_alive(run: str, region: str = "") -> str:
    """The run's recorder's token; a regional one's (``dbmc record --hosts``) is under it."""
    return f"{ROOT}/{run}/recorder/alive" + (f"/{region}" if region else "")


def recorders_alive(run: str) -> str:
    """Every recorder's token of the run: the one recorder's and the regional ones'."""
    return f"{ROOT}/{run}/recorder/alive/**"


def region_of_alive_key(run: str, key: str) -> str:
    """The region of a recorder's token ("" for the one recorder's)."""
    return key.removeprefix(recorder_alive(run)).removeprefix("/")


def recorder(run: str, what: str) -> str:
    """``what`` is one of topology, errors, rejected, gap."""
    return f"{ROOT}/{run}/recorder/{what}"


def digests_selector(run: str, host_id: str, first: int, to: int | None = None) -> str:
    """A host's digests of rounds ``first`` .. ``to`` − 1 (default: all it has) again."""
    return f"{ROOT}/{run}/host/{host_id}/digests?from={first}" + ("" if to is None else f";to={to}")


def digest_truth(run: str, host_id: str) -> str:
    """Where the orchestrator sends a host its digests' new truth (``dbmc.messages.DigestTruth``)."""
    return f"{ROOT}/{run}/ctrl/truth/{host_id}"


def heard_selector(run: str, agents: list[int], first: int) -> str:
    """The recorder's ``recorder/heard`` for node indices ``agents``, states from round ``first``."""
    return f"{ROOT}/{run}/recorder/heard?agents={','.join(map(str, agents))};from={first}"
