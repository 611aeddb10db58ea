"""Benchmarks that print figures (`make bench`); each module runs with `python -m bench.NAME`."""

from __future__ import annotations

import numpy as np


def percentile(values: list[float], q: float) -> float:
    """The q-th percentile (0–100) of `values`, by numpy's linear interpolation: the one
    definition every benchmark prints (NaN for no values)."""
    return float(np.percentile(values, q)) if values else float("nan")
