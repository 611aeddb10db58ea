"""The report's learning curves: each condition's mean across its robots, with the bootstrap
95% confidence interval of that mean as the band, said so in the legend and the title."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from amps.measures import curve_band
from amps.report import BAND_LABEL, BAND_POINTS, curve_ci, plot_learning_curves
from amps.stats import bootstrap_ci


def curves(robots: int, episodes: int, seed: int = 5) -> list[list[float]]:
    rng = np.random.default_rng(seed)
    rising = np.linspace(0.0, 1.0, episodes)
    return [list(rising + rng.normal(0.0, 0.2, episodes)) for _ in range(robots)]


def test_the_band_is_the_ci_of_the_mean_curve_at_up_to_band_points_episodes() -> None:
    given = curves(5, 1000)
    band = curve_band(given)
    ci = curve_ci(given)
    assert ci is not None
    x, lo, hi = ci
    assert len(x) == BAND_POINTS and x[0] == 1 and x[-1] == 1000
    at = x - 1
    assert np.all(lo <= band.mean[at]) and np.all(band.mean[at] <= hi)
    # the interval of the smoothed curves' mean, not ± their std
    assert np.any(np.abs(hi - lo) < 2 * band.std[at] - 1e-9)
    smoothed_at_last = [np.mean(c[-40:]) for c in given]  # the window: 1000 // 25 episodes
    expected = bootstrap_ci(smoothed_at_last)
    assert expected is not None and (lo[-1], hi[-1]) == pytest.approx(expected, abs=1e-12)
    short = curve_ci(curves(3, 12))
    assert short is not None and list(short[0]) == list(range(1, 13))  # every episode
    assert curve_ci(curves(1, 50)) is None  # one robot: no band


def test_the_figure_says_what_its_band_is(tmp_path: Path) -> None:
    def robot(group: str, curve: list[float]) -> Any:
        return SimpleNamespace(group=group, curve=curve, normalised=True)

    results = [robot("amps", c) for c in curves(4, 80)] + [robot("q_learning", curves(1, 80)[0])]
    path = tmp_path / "learning_curves.png"
    plot_learning_curves(results, path, formats=("svg",))
    svg = path.with_suffix(".svg").read_text(encoding="utf-8")  # text kept as text
    for line in BAND_LABEL.splitlines():
        assert line in svg
    assert "band: bootstrap 95% CI of the mean" in svg and "std" not in svg
    assert "amps (4 robots)" in svg and "q_learning (1 robot)" in svg
    assert path.stat().st_size > 10_000
