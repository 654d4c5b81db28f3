"""What the orchestrator serves on ``dbmc/<run>/ctrl/config`` (JSON), defined once.

- ``describe(p, run)``: the run's public description, for the recorder and
  other tools: ids, positions, gain, Δ, rounds, timeline, scenario.
- ``host_slice(p, run, agents)``: what one agent host needs for the agents it
  hosts, and nothing global: per agent its incoming links (neighbour id,
  weight, delay, jitter, loss, link key), x(0), source flag, the gain
  schedule and the flag changes that concern its agents.
- ``HostConfig.from_json``: the host side, compiled to the arrays that
  ``dbmc.kernel``, ``dbmc.links`` and ``dbmc.perturb`` step with.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dbmc.gains import Gain, from_params
from dbmc.links import Links
from dbmc.perturb import PerturbationSpec

if TYPE_CHECKING:  # annotations only: agent hosts import this module without networkx
    from dbmc.scenario import Prepared

FORMAT = 1


def timeline(p: Prepared) -> list[dict[str, Any]]:
    dt = p.scenario.run.dt
    return [
        {
            "round": e.round,
            "t": e.round * dt,
            "sources": None if e.sources is None else list(e.sources),
            "perturbation": e.perturbation,
        }
        for e in p.events
    ]


def describe(p: Prepared, run: str) -> dict[str, Any]:
    sc = p.scenario
    return {
        "format": FORMAT,
        "run": run,
        "ids": list(p.topo.ids),
        "edges": p.topo.n_edges,
        "positions": None if p.topo.pos is None else p.topo.pos.tolist(),
        "gain": p.gain.params(),
        "dt": sc.run.dt,
        "rounds": p.rounds,
        "clock": sc.run.clock,
        "speed": sc.run.speed,
        "sources": list(p.truth.sources),
        "timeline": timeline(p),
        "scenario": sc.to_dict(),
    }


def host_slice(p: Prepared, run: str, agents: list[int]) -> dict[str, Any]:
    """Config of one agent host; ``agents`` are node indices it hosts."""
    topo, lk, sc = p.topo, p.links, p.scenario
    keys = topo.link_keys
    flag_events = []
    for e in p.events:
        # An event tells a host only which of *its* agents are sources from then on.
        item: dict[str, Any] = {"round": e.round}
        if e.sources is not None:
            item["sources"] = [topo.ids[i] for i in agents if topo.ids[i] in e.sources]
        if e.perturbation is not None:
            item["perturbation"] = e.perturbation
        flag_events.append(item)
    out_agents = []
    for i in agents:
        lo, hi = int(topo.indptr[i]), int(topo.indptr[i + 1])
        out_agents.append(
            {
                "id": topo.ids[i],
                "index": i,
                "x0": float(p.x0[i]),
                "source": topo.ids[i] in p.truth.sources,
                "links": [
                    {
                        "from": topo.ids[int(topo.src[s])],
                        "from_index": int(topo.src[s]),
                        "weight": float(topo.weight[s]),
                        "delay": int(lk.delay[s]),
                        "jitter": int(lk.jitter[s]),
                        "loss": float(lk.loss[s]),
                        "key": int(keys[s]),
                    }
                    for s in range(lo, hi)
                ],
            }
        )
    return {
        "format": FORMAT,
        "run": run,
        "gain": p.gain.params(),
        "dt": sc.run.dt,
        "rounds": p.rounds,
        "clock": sc.run.clock,
        "speed": sc.run.speed,
        "absolute": sc.protocol.absolute,
        "seed": lk.seed,
        "perturbation": sc.perturbation.params(),
        "events": flag_events,
        "agents": out_agents,
    }


@dataclass(frozen=True, eq=False)
class HostConfig:
    """A host's slice compiled to arrays. Agents are ``ids`` (order of the
    slice); their incoming slots are ``indptr`` ranges; ``column[slot]`` is the
    slot's sender in ``senders`` (the distinct neighbour ids)."""

    run: str
    ids: tuple[str, ...]
    index: np.ndarray  # (K,) node index of each hosted agent
    x0: np.ndarray
    is_source: np.ndarray  # (K,) bool at round 0
    indptr: np.ndarray
    senders: tuple[str, ...]
    sender_index: np.ndarray  # (S,) node index of each sender
    column: np.ndarray  # (slots,) sender column per slot
    weight: np.ndarray
    links: Links
    gain: Gain
    dt: float
    rounds: int
    clock: str
    speed: float
    absolute: bool
    perturbation: PerturbationSpec
    events: tuple[dict[str, Any], ...]

    @staticmethod
    def from_json(d: dict[str, Any]) -> HostConfig:
        agents = d["agents"]
        senders: dict[str, int] = {}
        sender_index: list[int] = []
        indptr = [0]
        column, weight, delay, jitter, loss, keys = [], [], [], [], [], []
        for a in agents:
            for lk in a["links"]:
                if lk["from"] not in senders:
                    senders[lk["from"]] = len(senders)
                    sender_index.append(lk["from_index"])
                column.append(senders[lk["from"]])
                weight.append(lk["weight"])
                delay.append(lk["delay"])
                jitter.append(lk["jitter"])
                loss.append(lk["loss"])
                keys.append(lk["key"])
            indptr.append(len(column))
        links = Links(
            np.array(delay, dtype=np.int64),
            np.array(jitter, dtype=np.int64),
            np.array(loss, dtype=np.float64),
            np.array(keys, dtype=np.uint64),
            int(d["seed"]),
        )
        return HostConfig(
            run=d["run"],
            ids=tuple(a["id"] for a in agents),
            index=np.array([a["index"] for a in agents], dtype=np.int64),
            x0=np.array([a["x0"] for a in agents], dtype=np.float64),
            is_source=np.array([a["source"] for a in agents], dtype=bool),
            indptr=np.array(indptr, dtype=np.int64),
            senders=tuple(senders),
            sender_index=np.array(sender_index, dtype=np.int64),
            column=np.array(column, dtype=np.int64),
            weight=np.array(weight, dtype=np.float64),
            links=links,
            gain=from_params(d["gain"]),
            dt=float(d["dt"]),
            rounds=int(d["rounds"]),
            clock=d["clock"],
            speed=float(d["speed"]),
            absolute=bool(d["absolute"]),
            perturbation=PerturbationSpec(**d["perturbation"]),
            events=tuple(d["events"]),
        )
