"""Counter-based random numbers: a uniform draw is a pure function of
(seed, key, counter, stream), so an agent host and the reference simulator
draw the same loss, jitter and perturbation values without sharing state.

The mixer is splitmix64's finaliser. O(len(key)) per call, vectorised.
"""

from __future__ import annotations

import hashlib

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)

#: Streams keep independent uses of one key apart.
STREAM_LOSS = 1
STREAM_JITTER = 2
STREAM_PERIOD = 3
STREAM_PHASE = 4
STREAM_PIECE = 5


def _mix(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def node_hash(node_id: str) -> int:
    """Stable 64-bit hash of a node id (independent of process and ordering)."""
    return int.from_bytes(hashlib.blake2b(node_id.encode(), digest_size=8).digest(), "little")


def link_keys(sender_hash: np.ndarray, receiver_hash: np.ndarray) -> np.ndarray:
    """One 64-bit key per directed link sender -> receiver (asymmetric)."""
    with np.errstate(over="ignore"):
        return _mix(sender_hash.astype(np.uint64) * _GOLDEN ^ _mix(receiver_hash.astype(np.uint64)))


def uniform(seed: int, keys: np.ndarray, counter: int | np.ndarray, stream: int) -> np.ndarray:
    """Uniform draws in [0, 1), one per key, for this (seed, counter, stream)."""
    with np.errstate(over="ignore"):
        base = np.uint64(seed & 0xFFFFFFFFFFFFFFFF) * _GOLDEN + np.uint64(stream) * _M2
        z = keys ^ _mix(np.asarray(counter, dtype=np.uint64) * _M1 + base)
        z = _mix(z + _GOLDEN)
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)
