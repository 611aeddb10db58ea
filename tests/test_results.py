"""The paper's measures on hand-made messages: normalised return, AUC, agreement, the tables."""

from __future__ import annotations

import csv
from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import pytest

from amps.report import RobotResult
from amps.report import plot_learning_curves as plot_report_curves
from amps.results import (
    EPISODE_FIELDS,
    SUMMARY_FIELDS,
    Collector,
    agreement,
    area_under_curve,
    condition_table,
    episode_rows,
    episodes_to_path,
    normalised_return,
    on_path,
    plot_learning_curves,
    plot_normalised_curves,
    summary_rows,
    write_csv,
)
from amps.text import count, group_labels
from schemas.messages import EpisodeSummary, TeacherPolicy

# A line of 4 states, 2 actions (0 = left, 1 = right); the teacher approves "right" in states
# 0-2; state 3 is the goal. The teacher's expected return is 10, a random policy's -10.
POLICY = TeacherPolicy(
    robot="r",
    teacher="oracle",
    kind="cautious",
    approved=[[1], [1], [0, 1], []],
    path=[0, 1, 2, 3],
    relevant_states=[0, 1, 2],
    expected_return=10.0,
    random_return=-10.0,
)
GOOD = [1, 1, 1, 0]  # greedy "right" everywhere it matters
BAD = [0, 0, 1, 0]  # wrong in states 0 and 1


def episode(
    robot: str,
    n: int,
    ret: float,
    greedy: list[int] | None = GOOD,
    condition: str = "policy_shaping",
    **counts: int,
) -> EpisodeSummary:
    return EpisodeSummary(
        robot=robot,
        condition=condition,
        episode=n,
        episodes_total=10,
        return_=ret,
        steps=5,
        total_steps=5 * (n + 1),
        hazards=counts.get("hazards", 0),
        terminated=True,
        queries=counts.get("queries", 0),
        labels_positive=counts.get("positive", 0),
        labels_negative=counts.get("negative", 0),
        model_labels=counts.get("model", 0),
        attention_requests=counts.get("requests", 0),
        greedy_policy=greedy,
        wall_time_s=0.01,
    )


def collector(episodes: list[EpisodeSummary], policies: bool = True) -> Collector:
    c = Collector()
    for ep in episodes:
        c.on_episode(ep, "")
        if policies:
            c.policies[ep.robot] = POLICY.model_copy(update={"robot": ep.robot})
    return c


@pytest.mark.parametrize(
    ("value", "expected"),
    [(10.0, 1.0), (-10.0, 0.0), (0.0, 0.5), (-30.0, -1.0), (20.0, 1.5)],
)
def test_normalised_return_maps_random_to_0_and_teacher_to_1(value: float, expected: float) -> None:
    assert normalised_return(value, teacher_return=10.0, random_return=-10.0) == pytest.approx(
        expected
    )


def test_normalised_return_with_negative_rewards_only() -> None:
    # CliffWalking-like: every return is negative; ratios of raw returns would mislead.
    assert normalised_return(-13.0, teacher_return=-13.0, random_return=-113.0) == 1.0
    assert normalised_return(-63.0, teacher_return=-13.0, random_return=-113.0) == 0.5


def test_normalised_return_is_none_when_teacher_and_random_coincide() -> None:
    assert normalised_return(1.0, teacher_return=2.0, random_return=2.0) is None


def test_area_under_curve_is_the_mean_normalised_return() -> None:
    assert area_under_curve([1.0, 1.0, 1.0]) == 1.0
    assert area_under_curve([0.0, 0.5, 1.0]) == pytest.approx(0.5)
    assert area_under_curve([]) is None


def test_episodes_to_path_counts_from_where_the_policy_stays_on_it() -> None:
    assert episodes_to_path([False, True, False, True, True]) == 4
    assert episodes_to_path([True, True]) == 1
    assert episodes_to_path([True, False]) is None
    assert episodes_to_path([]) is None


def test_agreement_is_the_share_of_relevant_states_with_an_approved_greedy_action() -> None:
    approved = [set(a) for a in POLICY.approved]
    assert agreement(GOOD, POLICY, approved) == 1.0
    assert agreement(BAD, POLICY, approved) == pytest.approx(1 / 3)
    assert agreement([0, 1, 0, 0], POLICY, approved) == pytest.approx(2 / 3)  # 2 allows both
    assert on_path(GOOD, POLICY, approved) and not on_path(BAD, POLICY, approved)
    empty = POLICY.model_copy(update={"relevant_states": []})
    assert agreement(BAD, empty, approved) is None  # nothing to measure: blank, not 100%


def test_episode_rows_carry_normalised_return_and_agreement() -> None:
    rows = episode_rows(collector([episode("r", 0, -10.0, BAD), episode("r", 1, 10.0)]))
    assert [r["normalised_return"] for r in rows] == [0.0, 1.0]
    assert [r["agreement"] for r in rows] == [pytest.approx(1 / 3, abs=1e-4), 1.0]
    assert [r["on_teacher_path"] for r in rows] == [False, True]
    assert set(EPISODE_FIELDS) <= set(rows[0])


def test_without_a_teacher_policy_the_teacher_measures_are_blank() -> None:
    rows = episode_rows(collector([episode("r", 0, 1.0)], policies=False))
    assert rows[0]["normalised_return"] == rows[0]["agreement"] == ""
    [summary] = summary_rows(rows)
    assert summary["auc"] == summary["episodes_to_teacher_path"] == ""
    [row] = condition_table([summary])
    assert row["auc"] is None and row["final_agreement"] is None


def test_summary_rows_per_robot() -> None:
    eps = [
        episode("a", 0, -10.0, BAD, positive=3, negative=2, requests=1, model=4, hazards=1),
        episode("a", 1, 0.0, GOOD, positive=1, requests=2, model=6),
        episode("a", 2, 10.0, GOOD, negative=1),
        episode("a", 3, 10.0, GOOD),
    ]
    [row] = summary_rows(episode_rows(collector(eps)))
    assert set(SUMMARY_FIELDS) <= set(row)
    assert row["auc"] == pytest.approx((0.0 + 0.5 + 1.0 + 1.0) / 4)
    assert row["final_normalised_return"] == 1.0
    assert row["final_return"] == 10.0
    assert row["episodes_to_teacher_path"] == 2
    assert row["final_agreement"] == 1.0
    assert row["labels"] == 7
    assert row["attention_requests"] == 3
    assert row["model_labels"] == 10
    assert row["hazards"] == 1


def test_condition_table_averages_across_robots() -> None:
    eps = [
        episode("ps-0", 0, 10.0, GOOD, positive=4),
        episode("ps-1", 0, -10.0, BAD, positive=2),
        episode("q-0", 0, 0.0, BAD, condition="q_learning", hazards=3),
    ]
    table = {r["condition"]: r for r in condition_table(summary_rows(episode_rows(collector(eps))))}
    assert set(table) == {"policy_shaping", "q_learning"}
    ps, q = table["policy_shaping"], table["q_learning"]
    assert ps["robots"] == 2
    assert ps["auc"] == pytest.approx(0.5) and ps["auc_std"] == pytest.approx(0.5)
    assert ps["labels"] == 3.0
    assert ps["final_agreement"] == pytest.approx((1.0 + 1 / 3) / 2, abs=1e-4)
    assert ps["episodes_to_teacher_path"] == "1 (1/2)"
    assert q["auc"] == pytest.approx(0.5) and q["auc_std"] == 0.0
    assert q["episodes_to_teacher_path"] == "never (0/1)"
    assert q["hazards"] == 3.0


def test_two_groups_of_one_condition_stay_apart() -> None:
    eps = [
        episode("active-amps-0", 0, 10.0, GOOD, condition="active_amps", positive=4),
        episode("active-amps-1", 0, 10.0, GOOD, condition="active_amps", positive=2),
        episode("late-0", 0, 10.0, GOOD, condition="active_amps"),
        episode("ps-0", 0, -10.0, BAD, positive=2),
        episode("alice", 0, -10.0, BAD, positive=2),  # started by hand: no group of its own
    ]
    summary = summary_rows(episode_rows(collector(eps)))
    assert group_labels(summary) == {
        "active-amps-0": "active_amps",
        "active-amps-1": "active_amps",
        "late-0": "active_amps · late",
        "ps-0": "policy_shaping",
        "alice": "policy_shaping",
    }
    table = {r["condition"]: r for r in condition_table(summary)}
    assert table["active_amps · late"]["labels"] == 0.0
    assert table["active_amps"]["labels"] == 3.0
    assert table["policy_shaping"]["robots"] == 2


def test_summary_reads_back_from_csv(tmp_path: Path) -> None:
    """summary_rows works on episodes.csv as read back (every cell a string)."""
    rows = episode_rows(collector([episode("r", 0, -10.0, BAD), episode("r", 1, 10.0)]))
    path = tmp_path / "episodes.csv"
    write_csv(path, EPISODE_FIELDS, rows)
    with path.open() as f:
        read = list(csv.DictReader(f))
    read_back = summary_rows(read)
    assert read_back == summary_rows(rows)
    assert read_back[0]["auc"] == 0.5 and read_back[0]["episodes_to_teacher_path"] == 2


def test_condition_table_reads_summary_csv_back(tmp_path: Path) -> None:
    """From summary.csv, a blank episodes to the teacher's path is "never" where the greedy
    policy was measured, "n/a" where there was none (no teacher policy)."""
    eps = [episode("ps-0", 0, 10.0, BAD), episode("q-0", 0, 0.0, condition="q_learning")]
    summary = summary_rows(episode_rows(collector(eps[:1])))
    summary += summary_rows(episode_rows(collector(eps[1:], policies=False)))
    path = tmp_path / "summary.csv"
    write_csv(path, SUMMARY_FIELDS, summary)
    with path.open() as f:
        read = list(csv.DictReader(f))
    assert condition_table(read) == condition_table(summary)
    paths = {r["condition"]: r["episodes_to_teacher_path"] for r in condition_table(read)}
    assert paths == {"policy_shaping": "never (0/1)", "q_learning": "n/a"}


def test_plots_are_written(tmp_path: Path) -> None:
    eps = [episode(r, n, float(n), GOOD) for r in ("a", "b") for n in range(5)]
    rows = episode_rows(collector(eps))
    plot_learning_curves(rows, tmp_path / "learning_curve.png", "t", reference=10.0)
    assert plot_normalised_curves(rows, tmp_path / "normalised_return.png", "t")
    assert (tmp_path / "learning_curve.png").stat().st_size > 1000
    assert (tmp_path / "normalised_return.png").stat().st_size > 1000
    no_policy = episode_rows(collector(eps, policies=False))
    assert not plot_normalised_curves(no_policy, tmp_path / "none.png", "t")


def test_count_is_singular_for_one_only() -> None:
    assert [count(n, "robot") for n in (0, 1, 2)] == ["0 robots", "1 robot", "2 robots"]
    assert count(1, "robot run") == "1 robot run"


@pytest.fixture
def legends(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The legend texts of every figure saved while the test runs."""
    from matplotlib.figure import Figure

    texts: list[str] = []
    save = Figure.savefig

    def savefig(fig: Figure, *args: Any, **kwargs: Any) -> None:
        for ax in fig.axes:
            if (legend := ax.get_legend()) is not None:
                texts.extend(t.get_text() for t in legend.get_texts())
        save(fig, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", savefig)
    return texts


def test_plot_legends_say_1_robot_and_2_robots(tmp_path: Path, legends: list[str]) -> None:
    eps = [episode("a", n, float(n)) for n in range(5)]
    eps += [episode(r, n, float(n), condition="q_learning") for r in ("b", "c") for n in range(5)]
    rows = episode_rows(collector(eps))
    plot_learning_curves(rows, tmp_path / "learning_curve.png", "t")
    assert plot_normalised_curves(rows, tmp_path / "normalised_return.png", "t")
    results = [
        SimpleNamespace(group="policy_shaping", curve=[0.0, 1.0], normalised=True),
        SimpleNamespace(group="q_learning", curve=[0.0, 1.0], normalised=True),
        SimpleNamespace(group="q_learning", curve=[1.0, 0.0], normalised=True),
    ]
    plot_report_curves(cast(list[RobotResult], results), tmp_path / "report.png")
    curves = [t for t in legends if "robot" in t and "95% CI" not in t]  # not the band's entry
    assert curves == [
        "policy_shaping (1 robot)",
        "q_learning (2 robots)",
        "policy_shaping (AUC 0.60, 1 robot)",
        "q_learning (AUC 0.60, 2 robots)",
        "policy_shaping (1 robot)",
        "q_learning (2 robots)",
    ]
