"""Statistics for reports: bootstrap confidence intervals and a paired test between conditions.

numpy only (scipy is not a dependency of the project). Both are seeded, so a report made twice
from the same store prints the same intervals and p-values.

- `bootstrap_ci`: the percentile bootstrap interval of the mean across robots (seeds).
- `bootstrap_band`: the same interval at every episode of a set of curves (robots × episodes),
  each resample taking whole robots, so that at each episode it is `bootstrap_ci` of that
  episode's values, drawn from the same resamples.
- `paired_test`: the paired sign-flip permutation test of the mean difference: under the null
  hypothesis that the two conditions do equally well on each seed, each paired difference is as
  likely to have either sign; the p-value (two-sided) is the share of the 2^n sign patterns whose
  mean difference is at least as far from zero as the one observed. Exact (every pattern
  counted) for up to `EXACT_PAIRS` pairs, else from `RANDOM_FLIPS` random patterns.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

CONFIDENCE = 0.95
RESAMPLES = 10_000
"""Bootstrap resamples per interval."""
SEED = 20_240_601
"""Seed of every bootstrap and random sign pattern: a report repeats exactly."""
EXACT_PAIRS = 20
"""Up to this many pairs the permutation test counts all 2^n sign patterns."""
RANDOM_FLIPS = 100_000
"""Sign patterns drawn when there are more pairs."""
_CHUNK = 1_000


def bootstrap_ci(
    values: Sequence[float],
    confidence: float = CONFIDENCE,
    resamples: int = RESAMPLES,
    seed: int = SEED,
) -> tuple[float, float] | None:
    """The percentile bootstrap confidence interval of the mean of `values`: draw `resamples`
    samples of the same size with replacement, take each one's mean, and return the
    (1 - confidence) / 2 and (1 + confidence) / 2 quantiles of those means. None for fewer than
    two values (one robot gives no interval). With few values (a handful of seeds) the
    percentile interval is narrower than the true one: read it as a lower bound on the spread."""
    data = np.asarray(values, dtype=float)
    n = len(data)
    if n < 2:
        return None
    if np.all(data == data[0]):
        return float(data[0]), float(data[0])
    means = resample_counts(n, resamples, seed) @ data / n
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def resample_counts(n: int, resamples: int = RESAMPLES, seed: int = SEED) -> np.ndarray:
    """How often each of `n` values is drawn in each of `resamples` bootstrap samples
    (resamples × n), seeded: `bootstrap_ci` and `bootstrap_band` draw the same samples."""
    rng = np.random.default_rng(seed)
    counts = np.empty((resamples, n))
    for start in range(0, resamples, _CHUNK):
        size = min(_CHUNK, resamples - start)
        drawn = rng.integers(0, n, size=(size, n)) + n * np.arange(size)[:, None]
        counts[start : start + size] = np.bincount(drawn.ravel(), minlength=size * n).reshape(
            size, n
        )
    return counts


def bootstrap_band(
    curves: np.ndarray | Sequence[Sequence[float]],
    confidence: float = CONFIDENCE,
    resamples: int = RESAMPLES,
    seed: int = SEED,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The percentile bootstrap confidence interval of the mean across the rows of `curves`
    (robots × episodes), at every column: (low, high), each one value per column. Each
    resample draws whole rows, so at each column the interval is `bootstrap_ci` of that
    column (the same draws). None for fewer than two rows."""
    data = np.asarray(curves, dtype=float)
    if data.ndim != 2 or data.shape[0] < 2:
        return None
    n = data.shape[0]
    means = resample_counts(n, resamples, seed) @ data / n  # resamples × columns
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha], axis=0)
    # a column where every robot has the same value has that value as its interval
    same = np.all(data == data[0], axis=0)
    lo[same], hi[same] = data[0, same], data[0, same]
    return lo, hi


@dataclass(frozen=True)
class PairedTest:
    """The paired sign-flip permutation test of `x - y` over `pairs` pairs."""

    pairs: int
    mean_difference: float
    """Mean of x - y over the pairs."""
    ci: tuple[float, float] | None
    """Bootstrap confidence interval of the mean difference (None for one pair)."""
    p: float
    """Two-sided p-value."""
    exact: bool
    """Whether every sign pattern was counted (else `RANDOM_FLIPS` were drawn)."""

    @property
    def smallest_p(self) -> float:
        """The smallest p-value the exact test can give with this many pairs: 2 / 2^n."""
        return min(1.0, 2.0 / 2.0**self.pairs)


def paired_test(x: Sequence[float], y: Sequence[float], seed: int = SEED) -> PairedTest:
    """The paired sign-flip permutation test of the mean of x - y (pairs in order; at least
    one)."""
    if len(x) == 0 or len(x) != len(y):
        raise ValueError("give one or more pairs, as two sequences of the same length")
    d = np.asarray(x, dtype=float) - np.asarray(y, dtype=float)
    n = len(d)
    observed = abs(float(d.sum()))
    tolerance = 1e-9 * max(1.0, float(np.abs(d).sum()))
    ci = bootstrap_ci(d, seed=seed)
    if observed <= tolerance:
        return PairedTest(n, float(d.mean()), ci, 1.0, True)
    if n <= EXACT_PAIRS:
        p = _exact_sign_flip_p(d, observed - tolerance)
        return PairedTest(n, float(d.mean()), ci, p, True)
    rng = np.random.default_rng(seed)
    hits = 0
    for start in range(0, RANDOM_FLIPS, _CHUNK):
        size = min(_CHUNK, RANDOM_FLIPS - start)
        signs = rng.choice((-1.0, 1.0), size=(size, n))
        hits += int(np.count_nonzero(np.abs(signs @ d) >= observed - tolerance))
    return PairedTest(n, float(d.mean()), ci, (hits + 1) / (RANDOM_FLIPS + 1), False)


def _signed_sums(d: np.ndarray) -> np.ndarray:
    """The sums of ±d_i over every sign pattern (2^len(d) of them)."""
    sums = np.zeros(1)
    for value in d:
        sums = np.concatenate((sums + value, sums - value))
    return sums


def _exact_sign_flip_p(d: np.ndarray, threshold: float) -> float:
    """The share of sign patterns whose |signed sum| is at least `threshold` (> 0), counted
    exactly by meeting in the middle: the sums of the first half's patterns against the sorted
    sums of the second half's."""
    half = len(d) // 2
    first, second = _signed_sums(d[:half]), np.sort(_signed_sums(d[half:]))
    # |a + b| >= t  <=>  b >= t - a  or  b <= -t - a (disjoint, as t > 0)
    at_least = len(second) - np.searchsorted(second, threshold - first, side="left")
    at_most = np.searchsorted(second, -threshold - first, side="right")
    hits = int(at_least.sum() + at_most.sum())
    return hits / float(len(first) * len(second))
