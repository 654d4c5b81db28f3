"""The one DBMC update rule (SPEC §2–3), vectorised over any subset of nodes.

For the nodes being stepped, given per incoming slot j -> i the state x̂_j that
i has *received* (``inf`` when nothing has arrived yet) and the slot's weight
w_ij(t):

    m_i = min_j (x̂_j + w_ij)        (or |x̂_j| + w_ij, the absolute variant)
    x_i <- m_i + (x_i - m_i) · Φ     (exact step, Φ from ``dbmc.gains``)
    x_i <- 0                         for sources

A node with no received neighbour yet holds its state. The reference
simulator runs this over all nodes; an agent host over the agents it hosts.
"""

from __future__ import annotations

import numpy as np


class Kernel:
    """Reusable buffers for stepping a fixed set of nodes.

    ``indptr`` delimits each stepped node's incoming slots (every node has at
    least one: the graph is connected). O(slots + nodes) per step.
    """

    def __init__(self, indptr: np.ndarray) -> None:
        self.starts = np.ascontiguousarray(indptr[:-1], dtype=np.intp)
        n_slots = int(indptr[-1])
        self._buf = np.empty(n_slots, dtype=np.float64)
        self.m = np.empty(len(self.starts), dtype=np.float64)
        self._held = np.empty(len(self.starts), dtype=bool)

    def step(
        self,
        x: np.ndarray,
        received: np.ndarray,
        weight: np.ndarray,
        phi: float,
        is_source: np.ndarray,
        absolute: bool = False,
    ) -> None:
        """Advance ``x`` (the stepped nodes' states) one step, in place."""
        buf, m = self._buf, self.m
        if absolute:
            np.abs(received, out=buf)
            np.add(buf, weight, out=buf)
        else:
            np.add(received, weight, out=buf)
        np.minimum.reduceat(buf, self.starts, out=m)
        np.isinf(m, out=self._held)
        if self._held.any():
            # m = x makes the update below return x exactly: the node holds.
            np.copyto(m, x, where=self._held)
        # x <- m + (x - m)·Φ in the SPEC's form, so every runner rounds alike.
        d = buf[: len(m)]
        np.subtract(x, m, out=d)
        d *= phi
        np.add(m, d, out=x)
        x[is_source] = 0.0
