"""`amps recommend`: the front, the choice for a labels or AUC budget, and the command's errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from amps.cli import main
from amps.recommend import (
    ALL,
    Budget,
    RecommendError,
    SweepPoint,
    choose,
    front,
    read_sweep,
    recommend,
    seed_spread,
)

HEADER = (
    "study,env,point,condition,teacher.present_actions,learner.audit_cap,runs,"
    "auc_mean,auc_std,auc_ratio,labels_mean,labels_std,labels_ratio,hazards_mean,hazards_std\n"
)
ROWS = [
    # grid: amps points on present_actions; b is dominated by c (fewer labels, higher AUC).
    "grid,G-v0,a present_actions=10,amps,10,,3,0.80,0.05,,100,10,,1,0",
    "grid,G-v0,b present_actions=50,amps,50,,3,0.85,0.02,,500,20,,1,0",
    "grid,G-v0,c present_actions=25,amps,25,,3,0.90,0.01,,300,15,,1,0",
    "grid,G-v0,d present_actions=100,amps,100,,3,0.95,0.01,,900,30,,1,0",
    "grid,G-v0,active_amps,active_amps,,,3,0.97,0.01,,120,12,,1,0",
    "grid,G-v0,active_amps audit_cap=50,active_amps,,50,3,0.93,0.02,,60,5,,1,0",
    "grid,G-v0,q_learning,q_learning,,,3,0.70,0.03,,0,0,,2,0",
    # cliff: only amps points, and one without a mean AUC (left out).
    "cliff,C-v1,a present_actions=10,amps,10,,3,0.99,0.001,,400,10,,0,0",
    "cliff,C-v1,d present_actions=100,amps,100,,3,0.995,0.001,,2000,10,,0,0",
    "cliff,C-v1,broken,amps,5,,0,,,,,,,,",
]
RESULTS = (
    "study,env,point,condition,teacher.present_actions,learner.audit_cap,robot,seed,auc,labels\n"
    "grid,G-v0,c present_actions=25,amps,25,,amps-0,0,0.89,290\n"
    "grid,G-v0,c present_actions=25,amps,25,,amps-1,1,0.90,300\n"
    "grid,G-v0,c present_actions=25,amps,25,,amps-2,2,0.91,310\n"
)


@pytest.fixture
def sweep(tmp_path: Path) -> Path:
    folder = tmp_path / "sweep"
    folder.mkdir()
    (folder / "sweep_summary.csv").write_text(HEADER + "\n".join(ROWS) + "\n", encoding="utf-8")
    (folder / "results.csv").write_text(RESULTS, encoding="utf-8")
    return folder


def _names(points: list[SweepPoint]) -> list[str]:
    return [p.point.split()[0] for p in points]


def _grid_amps(sweep: Path) -> list[SweepPoint]:
    data = read_sweep(sweep)
    return [p for p in data.points if p.study == "grid" and p.condition == "amps"]


# ------------------------------------------------------------------------------------------
# Reading, the front and the choice.
# ------------------------------------------------------------------------------------------


def test_read_sweep_takes_settings_spread_and_leaves_out_rows_without_means(sweep: Path) -> None:
    data = read_sweep(sweep)
    assert data.studies == ["grid", "cliff"]
    assert data.conditions == ["amps", "active_amps", "q_learning"]
    assert data.param_columns == ["teacher.present_actions", "learner.audit_cap"]
    assert data.skipped == [("cliff", "broken")]
    c = next(p for p in data.points if p.point == "c present_actions=25")
    assert c.settings == {"teacher.present_actions": "25"}  # the blank audit_cap is not set
    assert (c.auc_mean, c.auc_std, c.labels_mean, c.labels_std, c.runs) == (0.9, 0.01, 300, 15, 3)
    assert c.seeds == ((0.89, 290), (0.90, 300), (0.91, 310))
    assert next(p for p in data.points if p.point == "active_amps").settings == {}
    assert read_sweep(sweep / "sweep_summary.csv").folder == sweep  # the file itself will do


def test_the_front_leaves_out_dominated_points_sorted_by_labels(sweep: Path) -> None:
    assert _names(front(_grid_amps(sweep))) == ["a", "c", "d"]  # b: more labels, lower AUC
    same = [SweepPoint("s", "x", "amps", 0.9, 100), SweepPoint("s", "y", "amps", 0.9, 100)]
    assert _names(front(same)) == ["x", "y"]  # equal points do not dominate each other
    tie = [SweepPoint("s", "x", "amps", 0.9, 100), SweepPoint("s", "y", "amps", 0.9, 80)]
    assert _names(front(tie)) == ["y"]  # same AUC, fewer labels
    assert front([]) == []


def test_a_labels_budget_picks_the_best_auc_within_it(sweep: Path) -> None:
    points = _grid_amps(sweep)
    assert _names([choose(points, Budget(labels=600))]) == ["c"]  # not b: within, lower AUC
    assert _names([choose(points, Budget(labels=300))]) == ["c"]  # at most: 300 itself is in
    assert _names([choose(points, Budget(labels=299.9))]) == ["a"]
    assert _names([choose(points, Budget(labels=1e6))]) == ["d"]
    assert choose(points, Budget(labels=99)) is None
    tie = [SweepPoint("s", "x", "amps", 0.9, 100), SweepPoint("s", "y", "amps", 0.9, 80)]
    assert _names([choose(tie, Budget(labels=100))]) == ["y"]  # same AUC: fewer labels


def test_an_auc_budget_picks_the_fewest_labels_reaching_it(sweep: Path) -> None:
    points = _grid_amps(sweep)
    assert _names([choose(points, Budget(auc=0.84))]) == ["c"]  # not b: reaches, more labels
    assert _names([choose(points, Budget(auc=0.9))]) == ["c"]  # at least: 0.9 itself is in
    assert _names([choose(points, Budget(auc=0.0))]) == ["a"]
    assert _names([choose(points, Budget(auc=0.95))]) == ["d"]
    assert choose(points, Budget(auc=0.96)) is None
    tie = [SweepPoint("s", "x", "amps", 0.9, 100), SweepPoint("s", "y", "amps", 0.95, 100)]
    assert _names([choose(tie, Budget(auc=0.9))]) == ["y"]  # same labels: higher AUC


@pytest.mark.parametrize(
    "budget",
    [Budget(labels=n) for n in (0, 100, 250, 300, 700, 5000)]
    + [Budget(auc=x) for x in (0.5, 0.8, 0.82, 0.9, 0.93, 0.95)],
)
def test_the_choice_is_on_the_front(sweep: Path, budget: Budget) -> None:
    points = read_sweep(sweep).points
    for study in ("grid", "cliff"):
        here = [p for p in points if p.study == study]
        choice = choose(here, budget)
        assert choice is None or choice in front(here)


def test_a_budget_is_exactly_one_of_labels_and_auc() -> None:
    with pytest.raises(RecommendError, match="exactly one"):
        Budget()
    with pytest.raises(RecommendError, match="exactly one"):
        Budget(labels=10, auc=0.9)


def test_recommend_defaults_to_active_amps_else_all_points(sweep: Path) -> None:
    data = read_sweep(sweep)
    grid, cliff = recommend(data, Budget(labels=100))
    assert grid.condition == cliff.condition == "active_amps"  # the sweep ran it
    assert _names(grid.candidates) == ["active_amps", "active_amps"]
    assert grid.choice is not None and grid.choice.point == "active_amps audit_cap=50"
    assert cliff.candidates == [] and cliff.choice is None
    assert "no point of condition active_amps" in cliff.reason

    (cliff_only,) = recommend(data, Budget(labels=500), study="cliff")
    assert cliff_only.condition == ALL  # no active_amps on this study
    assert cliff_only.choice is not None and cliff_only.choice.point == "a present_actions=10"
    assert cliff_only.env == "C-v1"

    (every,) = recommend(data, Budget(labels=50), study="grid", condition=ALL)
    assert _names(every.front) == ["q_learning", "active_amps", "active_amps"]
    assert every.choice is not None and every.choice.point == "q_learning"

    (amps,) = recommend(data, Budget(auc=0.9), study="grid", condition="amps")
    assert amps.choice is not None and amps.choice.point == "c present_actions=25"


def test_no_point_meets_the_budget_says_why(sweep: Path) -> None:
    data = read_sweep(sweep)
    (rec,) = recommend(data, Budget(labels=50), study="grid", condition="amps")
    assert rec.choice is None
    assert rec.reason == (
        "no point uses at most 50 labels per robot; the fewest is 100.0 (a present_actions=10)"
    )
    (rec,) = recommend(data, Budget(auc=0.99), study="grid", condition="amps")
    assert rec.reason == "no point reaches AUC 0.99; the highest is 0.9500 (d present_actions=100)"


def test_seed_spread_counts_the_seeds_that_miss_the_budget(sweep: Path) -> None:
    c = next(p for p in read_sweep(sweep).points if p.point == "c present_actions=25")
    text = seed_spread(c, Budget(labels=300))
    assert "AUC 0.8900 to 0.9100, labels 290 to 310" in text
    assert "1 of the 3 used more than 300 labels" in text
    assert "2 of the 3 had an AUC below 0.9" in seed_spread(c, Budget(auc=0.905))
    assert seed_spread(SweepPoint("s", "x", "amps", 0.9, 1), Budget(labels=1)) == ""


def test_bad_inputs_are_recommend_errors_naming_what_there_is(sweep: Path, tmp_path: Path) -> None:
    with pytest.raises(RecommendError, match="no such sweep folder"):
        read_sweep(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RecommendError, match=r"no sweep_summary\.csv in"):
        read_sweep(tmp_path / "empty")
    data = read_sweep(sweep)
    with pytest.raises(RecommendError, match=r"no study 'taxi'.*it has grid, cliff"):
        recommend(data, Budget(labels=1), study="taxi")
    with pytest.raises(RecommendError, match="it has amps, active_amps, q_learning"):
        recommend(data, Budget(labels=1), condition="policy_shaping")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "sweep_summary.csv").write_text("study,point,auc_mean\ng,p,0.9\n", encoding="utf-8")
    with pytest.raises(RecommendError, match="no column condition, labels_mean"):
        read_sweep(bad)
    (bad / "sweep_summary.csv").write_text(
        "study,point,condition,auc_mean,labels_mean\ng,p,amps,high,3\n", encoding="utf-8"
    )
    with pytest.raises(RecommendError, match="line 2: auc_mean is 'high', not a number"):
        read_sweep(bad)


# ------------------------------------------------------------------------------------------
# The command.
# ------------------------------------------------------------------------------------------


def test_amps_recommend_prints_the_front_and_choice_and_draws_them(
    sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "rec.png"
    argv = ["recommend", str(sweep), "--labels", "600", "--study", "grid", "--condition", "amps"]
    assert main([*argv, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "grid (G-v0) · condition amps · Pareto front, 3 of 4 points" in text
    assert "b present_actions=50" not in text  # dominated: not on the front
    assert "cliff" not in text
    assert "recommended for grid (at most 600 mean labels per robot): c present_actions=25" in text
    assert "settings: teacher.present_actions = 25" in text
    assert "AUC 0.9000 ± 0.0100, labels 300.0 ± 15.0 per robot (mean ± std over 3 seeds)" in text
    # the median of the four amps points' AUC stds (0.05, 0.02, 0.01, 0.01); labels: its own 15
    # (the median relative std, 0.045, times 300 is less)
    assert "promised: AUC 0.9000 ± 0.0150, labels 300.0 ± 15.0" in text
    assert "0 of the 3 used more than 600 labels" in text
    assert out.stat().st_size > 1000

    assert main(["recommend", str(sweep), "--auc", "0.9"]) == 1  # cliff has no active_amps
    text = capsys.readouterr().out
    assert "recommended for grid (mean AUC at least 0.9): active_amps audit_cap=50" in text
    assert "no recommendation for cliff" in text
    assert "no point meets the budget (mean AUC at least 0.9) for: cliff" in text
    assert "left out (no mean AUC or labels): cliff · broken" in text
    assert (sweep / "recommend.png").stat().st_size > 1000  # default: in the sweep folder


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--labels", "5", "--study", "taxi"], "error: no study 'taxi' in this sweep; it has"),
        (["--labels", "5", "--condition", "x"], "no condition 'x' in this sweep; it has amps,"),
    ],
)
def test_amps_recommend_bad_names_exit_2_with_one_line(
    sweep: Path, capsys: pytest.CaptureFixture[str], argv: list[str], expected: str
) -> None:
    assert main(["recommend", str(sweep), *argv]) == 2
    captured = capsys.readouterr()
    assert expected in captured.err
    assert len(captured.err.strip().splitlines()) == 1
    assert "Traceback" not in captured.err
    assert not (sweep / "recommend.png").exists()


def test_amps_recommend_missing_folder_or_summary_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["recommend", str(tmp_path / "missing"), "--labels", "5"]) == 2
    assert "no such sweep folder" in capsys.readouterr().err
    assert main(["recommend", str(tmp_path), "--labels", "5"]) == 2
    assert "no sweep_summary.csv in" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        ([], "one of the arguments --labels --auc --teacher-share is required"),
        (["--labels", "5", "--auc", "0.9"], "not allowed with argument"),
        (["--labels", "-1"], "must be 0 or more"),
        (["--auc", "nan"], "must be a finite number"),
    ],
)
def test_amps_recommend_wants_exactly_one_budget(
    sweep: Path, capsys: pytest.CaptureFixture[str], argv: list[str], expected: str
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["recommend", str(sweep), *argv])
    assert exit_info.value.code == 2
    assert expected in capsys.readouterr().err


# ------------------------------------------------------------------------------------------
# A budget of the teacher's time (a teacher of limited time's sweeps).
# ------------------------------------------------------------------------------------------

FLEET_HEADER = (
    "study,env,point,condition,teacher.allocation,runs,auc_mean,auc_std,auc_ratio,"
    "labels_mean,labels_std,labels_ratio,fleet_requests,fleet_idle_share\n"
)
FLEET_ROWS = [
    "grid,G-v0,instant,active_amps,,10,0.997,0.002,,32,5,,,",
    "grid,G-v0,arrival allocation=arrival,active_amps,arrival,10,0.985,0.005,,13,2,,600,0.29",
    "grid,G-v0,value allocation=value,active_amps,value,10,0.988,0.005,,9,1.5,,629,0.38",
    "grid,G-v0,slow allocation=arrival,active_amps,arrival,10,0.986,0.004,,12,2,,300,0.12",
]


@pytest.fixture
def fleet_sweep(tmp_path: Path) -> Path:
    folder = tmp_path / "fleet-sweep"
    folder.mkdir()
    text = FLEET_HEADER + "\n".join(FLEET_ROWS) + "\n"
    (folder / "sweep_summary.csv").write_text(text, encoding="utf-8")
    return folder


def test_a_fleets_teacher_share_is_read_and_its_measures_are_no_settings(fleet_sweep: Path) -> None:
    data = read_sweep(fleet_sweep)
    assert data.param_columns == ["teacher.allocation"]
    shares = {p.point.split()[0]: p.teacher_share for p in data.points}
    assert shares == {"instant": None, "arrival": 0.71, "value": 0.62, "slow": 0.88}


def test_a_teacher_share_budget_picks_the_best_point_its_teacher_has_time_for(
    fleet_sweep: Path,
) -> None:
    data = read_sweep(fleet_sweep)
    [rec] = recommend(data, Budget(teacher_share=0.75))
    assert rec.choice is not None and rec.choice.point.startswith("value")  # 0.988 at 62%
    assert _names(rec.front) == ["value"]  # by share: value is the least busy and the best
    [tight] = recommend(data, Budget(teacher_share=0.5))
    assert tight.choice is None and "the least is 62.0% (value" in tight.reason
    [wide] = recommend(data, Budget(teacher_share=1.0))
    assert wide.choice is not None and wide.choice.point.startswith("value")
    with pytest.raises(RecommendError, match="exactly one budget"):
        Budget(labels=10, teacher_share=0.5)


def test_a_teacher_share_budget_needs_a_teacher_of_limited_time(
    sweep: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(RecommendError, match="needs points with a teacher of limited time"):
        recommend(read_sweep(sweep), Budget(teacher_share=0.5), study="grid")
    assert main(["recommend", str(sweep), "--teacher-share", "0.5"]) == 2
    assert "give --labels or --auc" in capsys.readouterr().err


def test_amps_recommend_by_the_teachers_time_prints_its_share(
    fleet_sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "share.png"
    assert main(["recommend", str(fleet_sweep), "--teacher-share", "0.75", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "teacher busy" in text and "62.0%" in text
    assert "1 of the 3 points with a teacher of limited time (1 without, left out)" in text
    assert "the teacher busy at most 75.0% of the fleet's time" in text
    assert "its teacher busy 62.0% of the fleet's time" in text
    assert "fleet_requests" not in text  # a measure, not a setting
    assert out.stat().st_size > 1000
    with pytest.raises(SystemExit) as bad:
        main(["recommend", str(fleet_sweep), "--teacher-share", "2"])
    assert bad.value.code == 2
    assert "must be a share from 0 to 1, not 2" in capsys.readouterr().err


def test_a_late_points_late_robots_are_no_point_of_their_own(tmp_path: Path) -> None:
    folder = tmp_path / "late-sweep"
    folder.mkdir()
    (folder / "sweep_summary.csv").write_text(
        "study,env,point,condition,runs,robots,auc_mean,auc_std,labels_mean,labels_std\n"
        "grid,G-v0,together,active_amps,10,,0.99,0.01,30,5\n"
        "grid,G-v0,late,active_amps,9,on time,0.99,0.01,28,5\n"
        "grid,G-v0,late · late robots,active_amps,1,late,1.0,0.0,2,0\n",
        encoding="utf-8",
    )
    (folder / "results.csv").write_text(
        "study,env,point,condition,robot,seed,auc,labels,run_dir,robots\n"
        "grid,G-v0,late,active_amps,active-amps-0,0,0.99,28,points/x/1,on time\n"
        "grid,G-v0,late,active_amps,late-0,1,1.0,2,points/x/1,late\n",
        encoding="utf-8",
    )
    data = read_sweep(folder)
    assert [p.point for p in data.points] == ["together", "late"]
    assert "robots" not in data.param_columns and not data.skipped
    assert data.points[1].seeds == ((0.99, 28),)  # its promise: its robots on time
    assert data.used_seeds == {0, 1}  # a fresh rerun starts past the late robot's seed too


def test_a_results_csv_older_than_its_robots_column_is_warned_of(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "old-late-sweep"
    folder.mkdir()
    (folder / "sweep_summary.csv").write_text(
        "study,env,point,condition,runs,auc_mean,auc_std,labels_mean,labels_std\n"
        "grid,G-v0,late,active_amps,2,0.99,0.01,15,13\n",
        encoding="utf-8",
    )
    (folder / "results.csv").write_text(
        "study,env,point,condition,robot,seed,auc,labels,run_dir\n"
        "grid,G-v0,late,active_amps,active-amps-0,0,0.99,28,points/x/1\n"
        "grid,G-v0,late,active_amps,late-0,1,1.0,2,points/x/1\n",
        encoding="utf-8",
    )
    assert read_sweep(folder).unmarked_late
    out = tmp_path / "old.png"
    assert main(["recommend", str(folder), "--labels", "50", "--out", str(out)]) == 0
    assert "was written before it said which robots started late" in capsys.readouterr().out
