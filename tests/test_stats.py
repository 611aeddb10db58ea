"""amps/stats.py: bootstrap confidence intervals and the paired sign-flip test, on samples whose
answers are known."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from amps.stats import bootstrap_ci, paired_test


def test_bootstrap_intervals_of_tiny_known_samples() -> None:
    # [0, 1]: resampled means 0, 0.5, 1 with chances 1/4, 1/2, 1/4.
    assert bootstrap_ci([0.0, 1.0]) == (0.0, 1.0)
    # [0, 0, 0, 1]: means k/4, k ~ Binomial(4, 1/4): P(k = 0) = 0.32, P(k <= 2) = 0.95,
    # P(k <= 3) = 0.996, so the 2.5% and 97.5% quantiles are 0 and 0.75.
    assert bootstrap_ci([0.0, 0.0, 0.0, 1.0]) == (0.0, 0.75)
    assert bootstrap_ci([5.0]) is None and bootstrap_ci([]) is None
    assert bootstrap_ci([2.0, 2.0, 2.0]) == (2.0, 2.0)
    sample = np.random.default_rng(7).normal(0.0, 1.0, 400)
    lo, hi = bootstrap_ci(sample) or (math.nan, math.nan)
    half = 1.96 * sample.std() / math.sqrt(len(sample))  # the normal interval, for so many
    assert lo == pytest.approx(sample.mean() - half, abs=0.01)
    assert hi == pytest.approx(sample.mean() + half, abs=0.01)
    assert bootstrap_ci(sample) == (lo, hi)  # seeded: the same every time


def test_the_paired_sign_flip_test_on_known_cases() -> None:
    zeros = [0.0] * 6
    # All differences positive: only the observed pattern and its mirror are as extreme.
    assert paired_test([1.0, 2.0, 3.0], zeros[:3]).p == 0.25
    six = paired_test([1.0, 2.0, 3.0, 4.0, 5.0, 6.0], zeros)
    assert six.p == 2 / 64 and six.exact and six.mean_difference == 3.5
    # d = (1, -1, 2), sum 2: the 8 patterns' signed sums are 2, -2, 4, -4, 2, -2, 0, 0.
    assert paired_test([1.0, -1.0, 2.0], zeros[:3]).p == 0.75
    assert paired_test([3.0, 4.0], [3.0, 4.0]).p == 1.0
    assert paired_test([1.0] * 5, [0.0] * 5).smallest_p == 0.0625
    # Against counting every pattern by hand, with ties.
    d = [0.5, -0.2, 0.5, 0.1, 0.9, -0.4, 0.3, 0.3, 0.0]
    observed = abs(sum(d))
    hits = sum(
        abs(sum(s * x for s, x in zip(signs, d, strict=True))) >= observed - 1e-12
        for signs in itertools.product((1, -1), repeat=len(d))
    )
    assert paired_test(d, [0.0] * len(d)).p == pytest.approx(hits / 2 ** len(d), abs=1e-12)
    many = paired_test(list(np.linspace(-0.5, 2.0, 25)), [0.0] * 25)
    assert not many.exact and 0 < many.p < 0.01
    assert paired_test(list(np.linspace(-0.5, 2.0, 25)), [0.0] * 25) == many


def test_the_band_is_the_interval_of_each_episode_from_the_same_resamples() -> None:
    from amps.stats import bootstrap_band

    curves = np.random.default_rng(3).normal(0.0, 1.0, (7, 30))
    curves[:, 5] = 0.25  # every robot the same at one episode
    band = bootstrap_band(curves)
    assert band is not None
    lo, hi = band
    assert lo.shape == hi.shape == (30,)
    for episode in range(30):
        expected = bootstrap_ci(curves[:, episode])
        assert expected is not None
        assert (lo[episode], hi[episode]) == pytest.approx(expected, abs=1e-12)
    assert (lo[5], hi[5]) == (0.25, 0.25)
    assert np.all(lo <= curves.mean(axis=0)) and np.all(curves.mean(axis=0) <= hi)
    assert bootstrap_band(curves[:1]) is None  # one robot: no interval
    again = bootstrap_band(curves)
    assert again is not None and np.array_equal(again[0], lo)  # seeded
