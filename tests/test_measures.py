"""The measures of docs/measures.md (amps/measures.py) on small hand-made records, and on a real
study: summary.csv (amps run) and `amps report` (the store) give the same numbers."""

from __future__ import annotations

import csv
import dataclasses
import json
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from amps.measures import (
    Policy,
    RobotMeasures,
    agreement,
    area_under_curve,
    curve_band,
    episodes_to_path,
    final_count,
    final_mean,
    labels_given,
    mean_std,
    mean_std_of_all,
    measure_episode,
    measure_robot,
    normalised_return,
    on_path,
    pareto_front,
    smooth,
    smoothing_window,
    summarise_condition,
    teacher_policy,
)
from amps.results import SUMMARY_FIELDS, condition_table, summary_row
from schemas.messages import EpisodeSummary, FeedbackLabel, TeacherPolicy
from services.recorder.store import STORE_NAME, Store
from tests.helpers import amps, own_study_id

# A line of 4 states, 2 actions (0 left, 1 right); the teacher approves "right" in states 0-1,
# both in 2; 3 is the goal. R_teacher = 10, R_random = -10.
POLICY: dict[str, Any] = {
    "robot": "r",
    "teacher": "oracle",
    "kind": "cautious",
    "approved": [[1], [1], [0, 1], []],
    "path": [0, 1, 2, 3],
    "relevant_states": [0, 1, 2],
    "expected_return": 10.0,
    "random_return": -10.0,
}
GOOD = [1, 1, 1, 0]
BAD = [0, 0, 1, 0]


def summary(n: int, ret: float, greedy: list[int] | None = GOOD, **counts: int) -> dict[str, Any]:
    """An episode summary as the store's episodes view gives it (a dict, key "return")."""
    return {
        "robot": "r",
        "condition": "policy_shaping",
        "episode": n,
        "return": ret,
        "steps": counts.get("steps", 5),
        "hazards": counts.get("hazards", 0),
        "queries": counts.get("queries", 0),
        "labels_positive": counts.get("positive", 0),
        "labels_negative": counts.get("negative", 0),
        "model_labels": counts.get("model", 0),
        "attention_requests": counts.get("requests", 0),
        "greedy_policy": greedy,
    }


def message(n: int, ret: float, greedy: list[int] | None = GOOD, **counts: int) -> EpisodeSummary:
    fields = summary(n, ret, greedy, **counts)
    return EpisodeSummary.model_validate(
        {
            **fields,
            "episodes_total": 10,
            "total_steps": 5 * n,
            "terminated": True,
            "wall_time_s": 0.01,
        }
    )


def test_teacher_policy_reads_a_message_a_dict_or_none() -> None:
    from_dict = teacher_policy(POLICY)
    from_message = teacher_policy(TeacherPolicy.model_validate(POLICY))
    assert isinstance(from_dict, Policy) and from_dict == from_message
    assert from_dict.approved[2] == frozenset({0, 1})
    assert teacher_policy(None) is None and teacher_policy(from_dict) is from_dict
    no_random = {k: v for k, v in POLICY.items() if k != "random_return"}
    without = teacher_policy(no_random)
    assert without is not None and without.random_return == 0.0


@pytest.mark.parametrize(
    ("value", "expected"), [(10.0, 1.0), (-10.0, 0.0), (0.0, 0.5), (-30.0, -1.0), (20.0, 1.5)]
)
def test_normalised_return_maps_random_to_0_and_teacher_to_1(value: float, expected: float) -> None:
    assert normalised_return(value, 10.0, -10.0) == pytest.approx(expected)


def test_normalised_return_is_none_without_a_span() -> None:
    assert normalised_return(1.0, 2.0, 2.0) is None
    assert normalised_return(1.0, 2.0 + 1e-10, 2.0) is None
    assert normalised_return(-63.0, -13.0, -113.0) == 0.5  # negative rewards only


def test_agreement_over_the_relevant_states() -> None:
    assert agreement(GOOD, POLICY) == 1.0
    assert agreement(BAD, POLICY) == pytest.approx(1 / 3)
    assert agreement([0, 1, 0, 0], POLICY) == pytest.approx(2 / 3)  # state 2 allows both


def test_agreement_with_nothing_to_measure_is_none() -> None:
    # No relevant states: no share to take (blank, not 100%); a greedy policy that does not
    # cover the teacher's states: not comparable.
    assert agreement(BAD, {**POLICY, "relevant_states": []}) is None
    assert agreement([1, 1], POLICY) is None
    assert on_path([1, 1], POLICY) is None


def test_on_path_checks_every_non_final_state_of_the_teachers_path() -> None:
    assert on_path(GOOD, POLICY) is True
    assert on_path(BAD, POLICY) is False
    assert on_path([1, 1, 0, 1], POLICY) is True  # state 2 allows both; 3 is the end


def test_measure_episode_from_a_dict_and_from_a_message_agree() -> None:
    a = measure_episode(summary(0, 0.0, BAD, positive=2, negative=1), POLICY)
    b = measure_episode(message(0, 0.0, BAD, positive=2, negative=1), TeacherPolicy(**POLICY))
    assert a == b
    assert a.normalised_return == 0.5 and a.agreement == pytest.approx(1 / 3)
    assert a.on_teacher_path is False and a.labels == 3


def test_measure_episode_without_a_policy_or_greedy_policy() -> None:
    m = measure_episode(summary(0, 3.0))
    assert m.normalised_return is m.agreement is m.on_teacher_path is None
    m = measure_episode(summary(0, 3.0, greedy=None), POLICY)
    assert m.normalised_return == pytest.approx(0.65) and m.agreement is None


def test_final_share_is_the_last_tenth_at_least_one() -> None:
    assert [final_count(n) for n in (1, 5, 10, 11, 40, 150)] == [1, 1, 1, 2, 4, 15]
    assert final_mean([1.0, 2.0, 3.0]) == 3.0
    assert final_mean([float(i) for i in range(20)]) == 18.5
    assert final_mean([]) is None


def test_area_under_curve_is_the_mean_normalised_return() -> None:
    assert area_under_curve([0.0, 0.5, 1.0]) == pytest.approx(0.5)
    assert area_under_curve([]) is None


def test_episodes_to_path_counts_from_where_the_policy_stays_on_it() -> None:
    assert episodes_to_path([False, True, False, True, True]) == 4
    assert episodes_to_path([True, True]) == 1
    assert episodes_to_path([True, False]) is None
    assert episodes_to_path([]) is None


def test_measure_robot_on_a_hand_made_record() -> None:
    eps = [
        summary(3, 10.0, GOOD),
        summary(0, -10.0, BAD, positive=3, negative=2, requests=1, model=4, hazards=1),
        summary(2, 10.0, GOOD, negative=1, queries=2),
        summary(1, 0.0, GOOD, positive=1, requests=2, model=6, queries=5),
    ]  # any order: sorted by episode
    labels = [
        FeedbackLabel(robot="r", teacher="t", query_id="q1", state=0, action=1, label=1),
        FeedbackLabel(robot="r", teacher="t", query_id="q2", state=0, action=1, label=None),
    ]
    m = measure_robot(eps, POLICY, [*labels, labels[0]])  # a label heard twice counts once
    assert (m.robot, m.condition, m.episodes) == ("r", "policy_shaping", 4)
    assert m.auc == pytest.approx((0.0 + 0.5 + 1.0 + 1.0) / 4)
    assert m.final_return == 10.0 and m.final_normalised_return == 1.0
    assert m.mean_return == 2.5
    assert m.episodes_to_teacher_path == 2 and m.path_measured
    assert m.final_agreement == 1.0
    assert m.labels == 7  # positive + negative of the summaries: labels the robot received
    assert m.labels_given == 1  # answers in the labels: a different count
    assert (m.queries, m.attention_requests, m.model_labels, m.hazards, m.steps) == (
        7,
        3,
        10,
        1,
        20,
    )


def test_measure_robot_without_a_teacher_policy() -> None:
    m = measure_robot([summary(0, 1.0), summary(1, 3.0)])
    assert m.auc is m.final_normalised_return is m.final_agreement is None
    assert m.episodes_to_teacher_path is None and not m.path_measured
    assert m.final_return == 3.0 and m.labels_given is None
    never = measure_robot([summary(0, 1.0, GOOD), summary(1, 1.0, BAD)], POLICY)
    assert never.episodes_to_teacher_path is None and never.path_measured
    with pytest.raises(ValueError):
        measure_robot([])


def test_auc_needs_every_episode_normalised() -> None:
    flat = {**POLICY, "random_return": 10.0}
    assert measure_robot([summary(0, 1.0)], flat).auc is None


def test_labels_given_counts_answers_once_per_id() -> None:
    rows = [{"label_id": "a", "label": 1}, {"label_id": "a", "label": 1}, {"label_id": "b"}]
    assert labels_given([*rows, {"label_id": "c", "label": -1}]) == 2
    assert labels_given([]) == 0


def test_mean_std_is_the_population_std() -> None:
    assert mean_std([1.0, 3.0]) == (2.0, 1.0)
    assert mean_std([]) is None
    assert mean_std_of_all([1.0, None]) is None
    assert mean_std_of_all([1.0, 3.0]) == (2.0, 1.0)


def test_summarise_condition_across_robots() -> None:
    a = measure_robot([summary(0, 10.0, GOOD, positive=4)], POLICY)
    b = measure_robot([summary(0, -10.0, BAD, positive=2, hazards=3)], POLICY)
    c = summarise_condition([a, b])
    assert c.robots == 2
    assert c.auc == (0.5, 0.5)
    assert c.final_return == (0.0, 10.0)
    assert c.labels == (3.0, 1.0) and c.hazards == (1.5, 1.5)
    assert c.final_agreement == pytest.approx((2 / 3, 1 / 3))
    assert c.reached == [1] and c.reached_text() == "1 (1/2)"
    no_policy = measure_robot([summary(0, 1.0)])
    mixed = summarise_condition([a, no_policy])
    assert mixed.auc is None and mixed.final_agreement is None  # not every robot has one
    assert mixed.reached_text() == "n/a"
    assert summarise_condition([b]).reached_text() == "never (0/1)"


def test_pareto_front_of_effort_against_auc() -> None:
    points = [(0.0, 0.1), (10.0, 0.5), (5.0, 0.5), (20.0, 0.4), (30.0, 0.9)]
    assert pareto_front(points) == [0, 2, 4]
    assert pareto_front([(1.0, 1.0), (1.0, 1.0)]) == [0, 1]  # ties beat neither
    assert pareto_front([]) == []


def test_smoothing_is_a_trailing_moving_average() -> None:
    assert smoothing_window(10) == 1 and smoothing_window(100) == 4
    values = np.array([0.0, 2.0, 4.0, 6.0])
    assert smooth(values, 1).tolist() == values.tolist()
    assert smooth(values, 2).tolist() == [0.0, 1.0, 3.0, 5.0]
    assert smooth(values, 10).tolist() == [0.0, 1.0, 2.0, 3.0]


def test_curve_band_cuts_to_the_shortest_robot() -> None:
    band = curve_band([[0.0, 1.0, 2.0], [2.0, 3.0]])
    assert band.x.tolist() == [1, 2]
    assert band.mean.tolist() == [1.0, 2.0] and band.std.tolist() == [1.0, 1.0]
    assert band.raw.shape == (2, 2)


STUDY = """
[study]
id = "{study_id}"
episodes = 30

[env]
id = "amps/CautiousGrid-v0"

[teacher]
policy = "cautious"
present_actions = 100
away_actions = 100

[[robots]]
condition = "q_learning"
count = 2

[[robots]]
condition = "policy_shaping"
count = 2

[[robots]]
condition = "amps"
count = 2
"""


@pytest.fixture
def study_id() -> Iterator[str]:
    yield from own_study_id("measures")


def whole_in_store(run_dir: Path) -> dict[str, bool]:
    """Per robot: whether the store holds every episode it ran and its teacher policy (the store
    can lose messages, a known issue of its own)."""
    with Store.open_readonly(run_dir / STORE_NAME) as store:
        stored = {
            r["robot"]: r["n"]
            for r in store.rows("SELECT robot, count(*) AS n FROM episodes GROUP BY robot")
        }
        policies = {r["robot"] for r in store.rows("SELECT robot FROM teacher_policies")}
    with (run_dir / "episodes.csv").open(encoding="utf-8") as f:
        ran: dict[str, int] = {}
        for row in csv.DictReader(f):
            ran[row["robot"]] = ran.get(row["robot"], 0) + 1
    return {robot: stored.get(robot) == n and robot in policies for robot, n in ran.items()}


@pytest.mark.e2e
def test_summary_csv_and_amps_report_agree_on_a_real_study(tmp_path: Path, study_id: str) -> None:
    path = tmp_path / "study.toml"
    path.write_text(STUDY.format(study_id=study_id), encoding="utf-8")
    result = amps("run", str(path), "--runs", str(tmp_path / "runs"))
    assert result.returncode == 0, result.stdout + result.stderr
    [run_dir] = list((tmp_path / "runs" / study_id).iterdir())
    report = amps("report", str(run_dir))
    assert report.returncode == 0, report.stdout + report.stderr

    with (run_dir / "summary.csv").open(encoding="utf-8") as f:
        summary = {row["robot"]: row for row in csv.DictReader(f)}
    numbers = json.loads((run_dir / "report.json").read_text(encoding="utf-8"))
    reported = {r["robot"]: r for r in numbers["robots"]}
    whole = whole_in_store(run_dir)
    assert set(summary) == set(whole) and len(summary) == 6
    compared = [robot for robot, ok in whole.items() if ok]
    if len(compared) < len(whole):
        warnings.warn(
            f"store lost messages of {sorted(set(whole) - set(compared))}: not compared",
            stacklevel=1,
        )
    assert compared, "the store lost messages of every robot"
    fields = {f.name for f in dataclasses.fields(RobotMeasures)}
    for robot in compared:
        measures = RobotMeasures(**{k: v for k, v in reported[robot].items() if k in fields})
        from_store = {k: "" if v is None else str(v) for k, v in summary_row(measures).items()}
        assert from_store == {k: summary[robot][k] for k in SUMMARY_FIELDS}, robot
        assert summary[robot]["auc"] != ""

    # The table `amps run` prints and the report's agree per condition (the former averages
    # summary.csv's rounded numbers).
    table = {row["condition"]: row for row in condition_table(list(summary.values()))}
    for row in numbers["conditions"]:
        robots = [r for r in compared if summary[r]["condition"] == row["condition"]]
        if len(robots) < row["robots"]:
            continue
        mine = table[row["condition"]]
        assert row["auc"][0] == pytest.approx(mine["auc"], abs=1e-4)
        assert row["final_return"][0] == pytest.approx(mine["final_return"], abs=1e-3)
        assert row["agreement"][0] == pytest.approx(mine["final_agreement"], abs=1e-4)
        assert row["labels"][0] == mine["labels"]
        assert row["hazards"][0] == mine["hazards"]
        assert row["episodes_to_teacher_path"] == mine["episodes_to_teacher_path"]
