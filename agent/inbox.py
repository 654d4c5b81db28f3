"""An agent host's inbox: one queue of ``(code, payload)`` items that the
Zenoh callbacks only file into, and the codes that say what each item is.

A state (another host's agent's: the host's own go straight into its ring,
``agent.agents``) is filed under its sender's column (``HostConfig.senders``),
so every ``Code`` is below zero. The state callbacks run directly on the
thread that delivers the sample (``direct``): see ``agent.host``.
"""

from __future__ import annotations

import enum
import queue
from collections.abc import Callable, Iterator
from typing import Any

import zenoh

import net
from dbmc import keys
from dbmc.runconfig import HostConfig


class Code(enum.IntEnum):
    """An inbox item that is not a sender's state."""

    START = -1
    STOP = -2
    SIGNAL = -3
    #: The orchestrator's liveliness token vanished, or came back.
    GONE = -4
    BACK = -10
    EVENT = -6
    #: Control messages and events not stamped by the orchestrator (``net.sent_by``).
    FOREIGN_START = -7
    FOREIGN_STOP = -8
    FOREIGN_EVENT = -9
    #: The recorder's token up or gone.
    RECORDER_UP = -11
    RECORDER_DOWN = -12
    #: The digests' truth after a host's death (``ctrl/truth/<H>``), the orchestrator's or a stranger's.
    DIGEST_TRUTH = -13
    FOREIGN_TRUTH = -14
    #: A query on ``host/<H>/hold`` waits in ``agent.rejoin.Holds``.
    HOLD = -15
    #: A PPT epoch's start announced on ``ctrl/epoch`` (``dbmc.skew``, sync announced).
    EPOCH = -20
    FOREIGN_EPOCH = -21


def direct(callback: Callable[[zenoh.Sample], None]) -> Any:
    """A callback run on the delivering thread; it must only enqueue. (A
    zenoh-python without ``indirect`` gets the plain callback.)"""
    try:
        return zenoh.handlers.Callback(callback, indirect=False)
    except TypeError:
        return callback


class Inbox:
    """The queue and the callbacks that fill it; ``orchestrator`` (its
    session id) tells its ctrl messages from anyone else's."""

    def __init__(self, orchestrator: str | None) -> None:
        self.orchestrator = orchestrator
        self._queue: queue.SimpleQueue[tuple[int, bytes]] = queue.SimpleQueue()

    def put(self, code: int, data: bytes = b"") -> None:
        self._queue.put((code, data))

    def drain(self, timeout: float | None) -> Iterator[tuple[int, bytes]]:
        """Every item there, waiting up to ``timeout`` s (None: for ever) for the first."""
        q = self._queue
        try:
            yield q.get(timeout=timeout) if timeout is None or timeout > 0 else q.get_nowait()
            while True:
                yield q.get_nowait()
        except queue.Empty:
            return

    def subscribe(self, session: zenoh.Session, run: str, cfg: HostConfig) -> list[Any]:
        """The subscribers that file into the inbox; returns what must stay alive."""
        # The other senders' one key each: the router forwards to this host
        # only the states it needs.
        remote = zenoh.Locality.REMOTE
        held: list[Any] = []
        own = set(cfg.ids)
        for c, sender in enumerate(cfg.senders):
            if sender not in own:
                on = direct(self.on_remote(c))
                key = keys.state(run, cfg.sender_hosts[c], sender)
                held.append(session.declare_subscriber(key, on, allowed_origin=remote))
        for key, code, foreign in (
            (keys.ctrl(run, "start"), Code.START, Code.FOREIGN_START),
            (keys.ctrl(run, "stop"), Code.STOP, Code.FOREIGN_STOP),
            (keys.events(run), Code.EVENT, Code.FOREIGN_EVENT),
            *([(keys.epoch(run), Code.EPOCH, Code.FOREIGN_EPOCH)] if _announced(cfg) else []),
        ):
            held.append(session.declare_subscriber(key, self.on_ctrl(code, foreign)))
        liveliness = session.liveliness()
        held.append(
            liveliness.declare_subscriber(keys.ctrl(run, "orchestrator"), self.on_orchestrator, history=True)
        )
        held.append(liveliness.declare_subscriber(keys.recorder_alive(run), self.on_recorder, history=True))
        return held

    def on_remote(self, col: int) -> Callable[[zenoh.Sample], None]:
        return lambda sample: self._queue.put((col, sample.payload.to_bytes()))

    def on_ctrl(self, code: Code, foreign: Code) -> Callable[[zenoh.Sample], None]:
        def on(sample: zenoh.Sample) -> None:
            ours = net.sent_by(sample, self.orchestrator)
            self._queue.put((code if ours else foreign, sample.payload.to_bytes()))

        return on

    def on_orchestrator(self, sample: zenoh.Sample) -> None:
        self.put(Code.GONE if sample.kind == zenoh.SampleKind.DELETE else Code.BACK)

    def on_recorder(self, sample: zenoh.Sample) -> None:
        self.put(Code.RECORDER_UP if sample.kind == zenoh.SampleKind.PUT else Code.RECORDER_DOWN)

    def on_signal(self, signum: int, frame: Any) -> None:
        self.put(Code.SIGNAL)


def _announced(cfg: HostConfig) -> bool:
    return cfg.clocks is not None and cfg.clocks.sync == "announced" and cfg.clock == "realtime"
