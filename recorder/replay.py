"""``dbmc replay``: a recording, streamed again to rerun and optionally
republished on Zenoh under a new run id, as if it were live.

Messages go out in the order they were recorded, at the recorded pace
(receive times) × ``--speed``, or as fast as possible with ``--fast``. The
rerun stream is built by the same code as the recorder's (``LiveView``).
With ``--republish RUN``, states go out in the wire format on
``dbmc/RUN/state/<host>/<node>``, the config and truth are served as queryables,
events and host stats are put on their keys and a ``ctrl/stop`` with the
count of republished states ends the replay: a recorder of RUN records it
like a live run. With ``--foxglove HOST:PORT`` a Foxglove WebSocket server
shows the replay live: the recording's channels (config, truth, graph,
states, ``recorder/errors``) as the recorder's ``--foxglove`` serves them.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
from tqdm import tqdm

import net
from dbmc import keys, wire
from dbmc.codec import MessageError
from dbmc.errors import DbmcError
from dbmc.messages import TruthMessage
from dbmc.scenario import RUN_ID
from dbmc_io import parts, reader
from recorder.feed import Publisher
from recorder.foxglove_server import start_foxglove
from recorder.ingest import log_errors
from recorder.mcaplog import McapLog
from recorder.options import (
    add_foxglove_argument,
    add_rerun_arguments,
    check_outputs,
    foxglove_address,
    sinks_from,
)
from recorder.record import open_session
from recorder.stream import LiveView, RerunStream, Sinks


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", type=Path, metavar="RUN.mcap", help="a recording (dbmc record / launch)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, help="recorded pace × SPEED (default 1)")
    pace.add_argument("--fast", action="store_true", help="as fast as possible")
    z = p.add_argument_group("republish on Zenoh")
    z.add_argument("--republish", metavar="RUN_ID", help="publish the states under this new run id")
    net.add_connect_arguments(z)
    z.add_argument(
        "--wait-recorder",
        type=float,
        default=0.0,
        metavar="S",
        help="first wait up to S seconds for a recorder of the new run (default: don't)",
    )
    add_foxglove_argument(p)
    add_rerun_arguments(p)
    p.add_argument(
        "--keep-serving",
        action="store_true",
        help="with --serve-web: keep serving after the replay until Ctrl-C",
    )


def _check(args: argparse.Namespace, rec: reader.Recording) -> None:
    if args.speed <= 0 or not np.isfinite(args.speed):
        raise DbmcError(f"--speed {args.speed} must be a number > 0 (or use --fast)")
    if args.republish is not None and args.republish == rec.run:
        raise DbmcError(f"--republish {args.republish}: give a new run id, not the recorded one")
    if args.republish is not None and not RUN_ID.match(args.republish):
        raise DbmcError(f"--republish {args.republish!r}: use letters, digits, _ . - only")
    if args.foxglove:
        foxglove_address(args.foxglove)


def replay(args: argparse.Namespace) -> int:
    default_rrd = None if args.republish else args.recording.with_suffix(".rrd")
    sinks = sinks_from(args, default_rrd)
    check_outputs(None, sinks, args.force)
    rec = parts.read_run(args.recording, progress=True)
    _check(args, rec)
    if not rec.finished:
        print(f"replay: {rec.path} is not finished ({rec.problem}); replaying what it holds", file=sys.stderr)
    stopped: list[str] = []

    def on_signal(signum: int, _frame: object) -> None:
        stopped.append(signal.Signals(signum).name)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _replay(rec, args, sinks, stopped)
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _replay(rec: reader.Recording, args: argparse.Namespace, sinks: Sinks | None, stopped: list[str]) -> int:
    stream = RerunStream(sinks, args.republish or rec.run, rec.describe, live=False) if sinks else None
    live = LiveView(rec.describe, stream, period=0.1, max_wait=0.3)
    session = open_session(args.connect, 15.0) if args.republish else None
    pub = None
    fox: tuple[foxglove.WebSocketServer, McapLog] | None = None
    ok = False
    try:
        if args.foxglove:
            fox = _foxglove(rec, args)
        if session is not None:
            truths = [truth_of(o) for o in rec.others if o.rel == "truth"]
            pub = Publisher(session, args.republish, rec.describe, truths)
            if args.wait_recorder > 0:
                pub.wait_recorder(args.wait_recorder)
            pub.put_truths()
        for o in rec.others:
            if o.rel == "truth":
                live.truths.add(o.obj)
        sent = _stream(rec, args, live, pub, stopped, None if fox is None else fox[1])
        b = live.tick(time.monotonic(), everything=True)
        if fox is not None and b is not None:
            log_errors(fox[1], _errors_key(rec), b)
        live.settle_events()
        if pub is not None:
            stop = next((o.obj for o in reversed(rec.others) if o.rel == "ctrl/stop"), {})
            pub.stop(str(stop.get("reason", "done")) if not stopped else "interrupted")
        ok = not stopped
        print(
            f"replay: {sent} states from {rec.path}"
            + (f", republished as run {args.republish}" if pub else ""),
            file=sys.stderr,
        )
        if stream is not None:
            for url, hint in zip(stream.urls, stream.hints, strict=True):
                print(f"replay: web viewer at {url}\nreplay: {hint}", file=sys.stderr, flush=True)
            if args.keep_serving and sinks is not None and sinks.serve_web:
                print("replay: serving until Ctrl-C", file=sys.stderr, flush=True)
                stream.flush()
                while not stopped:
                    time.sleep(0.2)
    finally:
        if stream is not None:
            stream.close(ok or bool(sinks and sinks.serve_web))
            stream.stop_viewer()
        if pub is not None:
            pub.close()
        if session is not None:
            session.close()
        if fox is not None:
            fox[0].stop()
    if sinks is not None and sinks.rrd is not None and ok:
        print(f"replay: rerun stream -> {sinks.rrd}", file=sys.stderr)
    return 0 if ok else 130


def _foxglove(rec: reader.Recording, args: argparse.Namespace) -> tuple[foxglove.WebSocketServer, McapLog]:
    """A Foxglove server for the replay, and the log (no file) that feeds it the
    recording's channels: config, truth, graph first, then states and errors."""
    context = foxglove.Context()
    server = start_foxglove(args.foxglove, f"dbmc replay {rec.run}", context, "replay")
    log = McapLog(None, rec.run, "foxglove", context)
    now = time.time_ns()
    log.message(keys.ctrl(rec.run, "config"), now, rec.describe)
    if rec.topology is not None:
        log.message(f"{keys.run_root(rec.run)}/recorder/topology", now, rec.topology)
    for o in rec.others:
        if o.rel == "truth":
            log.message(keys.truth(rec.run), now, o.obj)
    return server, log


def _errors_key(rec: reader.Recording) -> str:
    return f"{keys.run_root(rec.run)}/recorder/errors"


def _stream(
    rec: reader.Recording,
    args: argparse.Namespace,
    live: LiveView,
    pub: Publisher | None,
    stopped: list[str],
    fox: McapLog | None,
) -> int:
    """Everything in recorded order, paced; returns how many states went out
    (to rerun, to Zenoh with ``pub``, to Foxglove with ``fox``)."""
    others = [o for o in rec.others if o.rel not in ("ctrl/config", "truth", "ctrl/stop")]
    o_ns = np.array([o.log_ns for o in others], dtype=np.int64)
    # Merge states and other messages by receive time, each kept in file order.
    s_ns = np.maximum.accumulate(rec.log_ns) if len(rec.log_ns) else rec.log_ns
    o_pos = np.searchsorted(s_ns, o_ns, side="right")
    both = np.concatenate([s_ns, o_ns])
    t_first = int(both.min()) if len(both) else 0
    wall0 = time.monotonic()
    speed = 0.0 if args.fast else args.speed
    j = 0
    n_states = len(s_ns)
    idx, rnd, t, x, ep, aux = (a.tolist() for a in (rec.index, rec.round, rec.t, rec.x, rec.epoch, rec.aux))
    ids = rec.ids
    state_keys = keys.state_keys(rec.run, rec.describe.host_of(), ids)
    errors_key = _errors_key(rec)
    with tqdm(total=n_states, unit="state", desc="replay", delay=1.0, disable=None, leave=False) as bar:
        for i in range(n_states + 1):
            while j < len(others) and o_pos[j] <= i:
                o = others[j]
                _pace(wall0, o.log_ns - t_first, speed)
                _other(o, live, pub)
                j += 1
            if i == n_states or stopped:
                return i
            if speed and (i & 63) == 0:
                _pace(wall0, int(s_ns[i]) - t_first, speed)
            now = time.monotonic()
            if pub is not None:
                pub.state(idx[i], wire.encode(wire.State(idx[i], rnd[i], t[i], x[i], ep[i], aux[i])))
            live.rounds.add(idx[i], rnd[i], x[i], now)
            if fox is not None:
                ts = live.truths.at(rnd[i])
                e = None if ts is None else x[i] - ts.values[idx[i]]
                k = idx[i]
                fox.state(state_keys[k], k, time.time_ns(), rnd[i], t[i], x[i], ep[i], e, aux[i])
            if (i & 255) == 0:
                b = live.tick(now)
                if fox is not None and b is not None:
                    log_errors(fox, errors_key, b)
                bar.update(min(256, n_states - i))
        return n_states


def truth_of(o: reader.Other) -> TruthMessage:
    try:
        return TruthMessage.from_obj(o.obj)
    except MessageError as exc:
        raise DbmcError(
            f"a recorded truth message does not parse ({exc}); recorded by an older dbmc?"
        ) from None


def _pace(wall0: float, offset_ns: int, speed: float) -> None:
    if speed:
        delay = wall0 + offset_ns / 1e9 / speed - time.monotonic()
        if delay > 0:
            time.sleep(delay)


def _other(o: reader.Other, live: LiveView, pub: Publisher | None) -> None:
    obj: Any = o.obj
    if pub is not None:
        pub.put_json(o.rel, obj)
    if o.rel.startswith("event/"):
        t = obj.get("t") if isinstance(obj, dict) else None
        live.event(float(t) if isinstance(t, int | float) else None, f"{o.rel}: {obj}")
