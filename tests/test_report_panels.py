"""The report's figures of a sweep: one learning-curve panel per task (a sweep's studies),
sharing the y axis, and each curve named short: its point's name and only the settings in
which it differs from the other points of its task."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import numpy as np

from amps.report import RobotResult, RunData, plot_learning_curves, short_labels, task_names

CLIFF = {"env.id": '"CliffWalking-v1"', "study.episodes": "300"}
GRID = {"env.id": '"amps/CautiousGrid-v0"', "study.episodes": "150"}
PLAIN = {"teacher.away_actions": "0", "teacher.present_actions": "null"}
AMPS = {"teacher.away_actions": "100", "teacher.present_actions": "100"}


def robot(task: str, condition: str, settings: dict[str, str], seed: int) -> Any:
    curve = list(np.linspace(0.0, 1.0, 60) + np.random.default_rng(seed).normal(0, 0.1, 60))
    group = f"{condition} ({', '.join(f'{k}={v}' for k, v in settings.items())})"
    return SimpleNamespace(
        task=task,
        condition=condition,
        point=condition,
        group=group,
        settings=settings,
        curve=curve,
        normalised=True,
    )


def sweep() -> list[RobotResult]:
    results = []
    for task, env in (("headline-cliff", CLIFF), ("headline-grid", GRID)):
        for condition in ("q_learning", "policy_shaping", "amps", "active_amps"):
            settings = {**env, **(AMPS if condition == "amps" else PLAIN)}
            results += [robot(task, condition, settings, seed) for seed in range(3)]
    return cast(list[RobotResult], results)


def test_a_point_is_named_by_its_name_and_the_settings_it_alone_has() -> None:
    cliff = [r for r in sweep() if r.task == "headline-cliff"]
    assert sorted(short_labels(cliff).values()) == [
        "active_amps",
        "amps away_actions=100 present_actions=100",
        "policy_shaping",
        "q_learning",
    ]
    # two points of one name: each says its own value, where neither is the usual one
    pair = [robot("t", "amps", {"teacher.c": c}, 0) for c in ("0.7", "0.9")]
    assert sorted(short_labels(pair).values()) == ["amps c=0.7", "amps c=0.9"]
    # settings of one last name: said in full
    same = [
        robot("t", "amps", {"learner.t_cap": "50", "teacher.t_cap": "1"}, 0),
        robot("t", "amps", {"learner.t_cap": "9", "teacher.t_cap": "2"}, 0),
    ]
    assert sorted(short_labels(same).values()) == [
        "amps learner.t_cap=50 teacher.t_cap=1",
        "amps learner.t_cap=9 teacher.t_cap=2",
    ]


def test_a_sweep_has_one_panel_per_task_with_short_labels(tmp_path: Path) -> None:
    path = tmp_path / "learning_curves.png"
    plot_learning_curves(sweep(), path, formats=("svg",))
    svg = path.with_suffix(".svg").read_text(encoding="utf-8")
    assert "headline-cliff" in svg and "headline-grid" in svg  # the panels' titles
    assert svg.count("amps away_actions=100 present_actions=100 (3 robots)") == 2
    assert svg.count("q_learning (3 robots)") == 2
    assert "CliffWalking" not in svg and "study.episodes" not in svg
    assert "teacher's policy" in svg and "random policy" in svg
    assert "learning curves: mean across robots" in svg
    assert "band: bootstrap 95% CI of the mean across robots" in svg


def test_a_task_is_the_points_study_else_the_study_else_the_env() -> None:
    def run(name: str, base: str | None, study: str, env: str) -> Any:
        return SimpleNamespace(name=name, base=base, study=study, settings={"env.id": env})

    runs = [
        run("a", "headline-cliff", "headline-1234", '"CliffWalking-v1"'),
        run("b", "headline-cliff", "headline-5678", '"CliffWalking-v1"'),
        run("c", None, "?", '"FrozenLake-v1"'),
        run("d", None, "grid", '"Grid-v0"'),
        run("e", None, "grid", '"Grid-v1"'),
    ]
    assert task_names(cast(list[RunData], runs)) == {
        "a": "headline-cliff",
        "b": "headline-cliff",
        "c": "FrozenLake-v1",
        "d": "grid (Grid-v0)",
        "e": "grid (Grid-v1)",
    }
