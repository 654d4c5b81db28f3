"""Taking many state messages at once (every receiver: agent hosts, the
orchestrator's collector, the recorder).

Per message, Python costs more than Zenoh does; so receivers drain what has
arrived, check it in one go with numpy (``dbmc.wire.decode_many``) and store it
with fancy indexing. Only a batch in which every message is well formed and
continues its sender's rounds in order takes this path; any other batch goes
message by message, with the same result.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dbmc import wire

#: Below this many messages the per-message path is as fast.
MIN_BATCH = 8


def decode(datas: list[bytes]) -> np.ndarray | None:
    """The records of a batch if every message is valid, else None."""
    if len(datas) < MIN_BATCH or set(map(len, datas)) != {wire.SIZE}:
        return None
    rec, ok = wire.decode_many(b"".join(datas))
    return rec if ok.all() else None


def in_sequence(senders: np.ndarray, rounds: np.ndarray, last: np.ndarray, step: bool) -> np.ndarray | None:
    """The batch's order by (sender, arrival) if every sender's rounds follow
    ``last[sender]`` — one by one if ``step``, else merely increasing — or None.

    O(B log B) for B messages.
    """
    order = np.argsort(senders, kind="stable")
    s, r = senders[order], rounds[order]
    first = np.r_[True, s[1:] != s[:-1]]
    prev = np.where(first, last[s], np.r_[0, r[:-1]])
    ok = r == prev + 1 if step else r > prev
    return order if ok.all() else None


def drain(sub: Any, limit: int) -> list[Any]:
    """Up to ``limit`` samples already waiting on a FifoChannel subscriber,
    without blocking: taken in a burst, so a publisher blocked on the full
    queue wakes once a burst instead of once a message."""
    out = []
    while len(out) < limit:
        sample = sub.try_recv()
        if sample is None:
            break
        out.append(sample)
    return out
