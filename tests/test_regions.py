"""One recorder per region read back as one run (``dbmc_io.parts``): each
region's part holds its hosts' states, the set gives every state once,
ordered by round, the counts added and each part's own, a part cut short
named with its losses; plus ``--region``'s rules (``orchestrator.regions``).
The runs across the three-router line are in tests/test_mesh.py."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from dbmc import keys
from dbmc.errors import DbmcError
from dbmc.messages import Stop
from dbmc_io import parts
from dbmc_io.layout import continuation, region_part
from orchestrator.regions import parse_region, regions
from recorder.feed import Feed, reference_feed
from recorder.ingest import Recorder
from recorder.mcaplog import McapLog
from recorder.region import agents_of
from recorder.stream import LiveView
from tests.helpers import feed_scenario, prepared, read_both_ways

RUN = "reg"
#: Two hosts' agents: even and odd node indices.
HOSTS = {"h0": list(range(0, 12, 2)), "h1": list(range(1, 12, 2))}


@pytest.fixture(scope="module")
def feed() -> Feed:
    return reference_feed(prepared(feed_scenario(n=12, duration=0.5, change=0.25)), RUN, HOSTS)


def record(path: Path, feed: Feed, hosts: tuple[str, ...] | None, last: int | None = None) -> Path:
    """``feed`` through a recorder's ingest into ``path``: every node's states,
    or (``hosts``) a region's, then ctrl/stop; up to round ``last`` only, the
    file closed as a killed recorder leaves it."""
    mine = None if hosts is None else (hosts, agents_of(feed.describe, hosts))
    region = {} if hosts is None else {"region": "+".join(hosts), "hosts": hosts}
    log = McapLog(path, RUN, "mcap", **region)
    log.message(keys.ctrl(RUN, "config"), 1, feed.describe.to_obj())
    rec = Recorder(RUN, feed.describe, log, LiveView(feed.describe, None, 0.1, 0.3), region=mine)
    for truth in feed.truths:
        rec.on_sample(keys.truth(RUN), truth.encode(), 1, 0.0)
    take = None if mine is None else set(mine[1])
    for k in range(len(feed.x) if last is None else last + 1):
        burst = [(feed.state_keys[i], pl) for i, pl in feed.payloads(k) if take is None or i in take]
        rec.on_samples([key for key, _ in burst], [pl for _, pl in burst], 1000 + k, k / 100)
    if last is not None:
        log.close()
        return path
    per_host = {h: len(HOSTS[h]) * len(feed.x) for h in HOSTS}
    rec.on_sample(keys.ctrl(RUN, "stop"), Stop("done", sum(per_host.values()), per_host).encode(), 5000, 1.0)
    log.message(rec.rounds_key, 2, rec.per_round.message())
    log.finish(rec.counts("done"))
    return path


def test_the_regions_parts_read_as_the_one_recording(tmp_path: Path, feed: Feed) -> None:
    one = read_both_ways(record(tmp_path / "one.mcap", feed, None))
    base = tmp_path / "set.mcap"
    for h in HOSTS:
        record(region_part(base, h), feed, (h,))
    got = read_both_ways(base)  # the set: both paths of the reader agree on it
    assert [p.region for p in got.regions] == ["h0", "h1"]
    assert np.all(np.diff(got.round) >= 0)  # ordered by round
    mine, theirs = np.lexsort((got.index, got.round)), np.lexsort((one.index, one.round))
    for col in ("round", "index", "x", "e", "t"):
        np.testing.assert_array_equal(getattr(got, col)[mine], getattr(one, col)[theirs], err_msg=col)
    assert got.finished and got.counts is not None and one.counts is not None
    for k in ("states", "published", "lost"):
        assert got.counts[k] == one.counts[k], k
    assert [p.states for p in got.regions] == [len(HOSTS[h]) * len(feed.x) for h in HOSTS]
    assert got.others == one.others  # the control messages once, not once per part
    assert got.rounds is not None and one.rounds is not None
    assert got.rounds["count"] == one.rounds["count"]
    assert got.rounds["max_e"] == one.rounds["max_e"] and got.rounds["min_e"] == one.rounds["min_e"]


def test_a_part_cut_short_is_named_with_its_losses(tmp_path: Path, feed: Feed) -> None:
    base = tmp_path / "cut.mcap"
    record(region_part(base, "h0"), feed, ("h0",))
    record(region_part(base, "h1"), feed, ("h1",), last=20)  # its recorder killed after round 20
    got = parts.read_run(base)
    assert not got.finished and got.problem is not None and got.problem.startswith("region h1:")
    h0, h1 = got.regions
    assert h0.finished and h0.counts is not None and h0.counts["lost"] == 0
    assert not h1.finished and h1.states == len(HOSTS["h1"]) * 21
    assert got.counts is None  # not every part says what it holds: no total is made up
    assert len(got.round) == h0.states + h1.states


def test_what_is_not_a_part_of_the_set(tmp_path: Path, feed: Feed) -> None:
    base = tmp_path / "s.mcap"
    record(region_part(base, "h0"), feed, ("h0",))
    # A continuation of a region's part is read with it; a file of another stem is no part.
    record(tmp_path / "s.x.y.mcap", feed, ("h1",))
    assert [p.name for p in parts.region_files(base)] == ["s.h0.mcap"]
    assert continuation(region_part(base, "h0"), 1).name == "s.h0.1.mcap"
    record(region_part(base, "h0b"), feed, ("h0",))  # h0 again
    with pytest.raises(DbmcError, match="host h0 is in two region parts"):
        parts.read_run(base)


def test_region_options() -> None:
    assert parse_region("tcp/10.0.0.2:7447=h0,h1") == ("tcp/10.0.0.2:7447", ("h0", "h1"))
    for bad in ("h0,h1", "tcp/10.0.0.2:7447=", "10.0.0.2:7447=h0"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_region(bad)
    hosts = ["h0", "h1", "h2"]
    got = regions([("tcp/a:1", ("h1",))], hosts)
    want = [("h1", "tcp/a:1", ("h1",)), ("h0+h2", None, ("h0", "h2"))]
    assert [(r.name, r.endpoint, r.hosts) for r in got] == want
    assert regions([], hosts) == []  # one router: one recorder
    with pytest.raises(DbmcError, match="no host 'h7'"):
        regions([("tcp/a:1", ("h7",))], hosts)
    with pytest.raises(DbmcError, match="two regions"):
        regions([("tcp/a:1", ("h1",)), ("tcp/b:1", ("h1",))], hosts)


def test_a_regions_agents_are_the_nodes_the_description_puts_on_its_hosts(feed: Feed) -> None:
    """``dbmc record --hosts``: its agents from the run description, and a
    host the run does not have refused naming the run's hosts."""
    assert agents_of(feed.describe, ("h1",)) == HOSTS["h1"]
    assert agents_of(feed.describe, ("h0", "h1")) == list(range(12))
    assert feed.state_keys[3] == keys.state(RUN, "h1", feed.describe.ids[3])
    with pytest.raises(DbmcError, match="run 'reg' has no host h7; its hosts: h0, h1"):
        agents_of(feed.describe, ("h0", "h7"))
    old = dataclasses.replace(feed.describe, hosts=(), host=())  # a description of before 2026-12-18
    with pytest.raises(DbmcError, match="names no hosts in its description"):
        agents_of(old, ("h0",))
