"""Shared test set-up: rerun never sends usage data from the test suite."""

from __future__ import annotations

import os

os.environ.setdefault("CI", "true")
