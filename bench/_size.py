"""The benchmarks' one size switch: full size, or the smallest that still
prints every figure (``python -m bench --smoke NAME``; the environment
variable ``BENCH_SMOKE=1``, which the benchmarks' child processes inherit).

The smoke size is for ``tests/test_bench_smoke.py``: seconds a benchmark, so
a benchmark that no longer runs fails ``make test`` instead of rotting; its
figures mean nothing.
"""

from __future__ import annotations

import os
from typing import TypeVar

T = TypeVar("T")

#: Whether this run is a smoke run.
SMOKE = os.environ.get("BENCH_SMOKE") == "1"


def size(full: T, smoke: T) -> T:
    """``full``, or ``smoke`` in a smoke run."""
    return smoke if SMOKE else full
