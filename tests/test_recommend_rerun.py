"""`amps recommend --rerun`: the recommended point's study run again on fresh seeds, beside the
promise; the seeds, the rerun's sweep file, the verdict and the exit codes."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from amps.cli import main
from amps.recommend import (
    EXIT_INTERRUPTED,
    EXIT_MISSED,
    EXIT_NO_CHOICE,
    EXIT_RERUN_FAILED,
    Recommendation,
    RecommendError,
    Rerun,
    RerunPlan,
    SweepPoint,
    _exit_code,
    fresh_seeds,
    plan_rerun,
    read_sweep,
    seed_range,
    write_rerun_sweep,
)
from amps.sweep import load_sweep
from tests.helpers import amps, write_sweep

SUMMARY = (
    "study,env,point,label,condition,learner.tau,runs,auc_mean,auc_std,labels_mean,labels_std\n"
    "grid,G-v0,fast tau=0.2,fast,active_amps,0.2,2,0.90,0.02,100,10\n"
)
RESULTS = (
    "study,env,point,condition,learner.tau,robot,seed,auc,labels,run_dir\n"
    "grid,G-v0,fast tau=0.2,active_amps,0.2,active-amps-0,3,0.88,90,"
    "points/grid-fast-abc/runs/x/1\n"
    "grid,G-v0,fast tau=0.2,active_amps,0.2,active-amps-1,4,0.92,110,"
    "points/grid-fast-abc/runs/x/1\n"
)


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    """A finished sweep's folder as far as --rerun reads it: the summary, results.csv and the
    chosen point's folder (its study.toml and point.json)."""
    out = tmp_path / "sweep"
    point = out / "points" / "grid-fast-abc"
    point.mkdir(parents=True)
    (out / "sweep_summary.csv").write_text(SUMMARY, encoding="utf-8")
    (out / "results.csv").write_text(RESULTS, encoding="utf-8")
    (point / "point.json").write_text(
        json.dumps({"label": "fast", "base": "grid", "params": {"learner.tau": 0.2}}),
        encoding="utf-8",
    )
    (point / "study.toml").write_text(
        '[study]\nid = "s-abc"\nseed = 3\nepisodes = 4\n[env]\nid = "amps/CautiousGrid-v0"\n'
        '[teacher]\npolicy = "cautious"\n[learner]\ntau = 0.2\n'
        '[[robots]]\ncondition = "active_amps"\ncount = 2\n',
        encoding="utf-8",
    )
    return out


def _recommendation(folder: Path) -> Recommendation:
    (point,) = read_sweep(folder).points
    return Recommendation("grid", "G-v0", "active_amps", [point], [point], point)


def _rerun(auc: tuple[float, float] | None, labels: tuple[float, float] | None) -> Rerun:
    point = SweepPoint("grid", "p", "amps", 0.90, 100.0, auc_std=0.02, labels_std=10.0, runs=10)
    plan = RerunPlan("grid", point, "p", {}, {}, [10, 11], Path("."))
    return Rerun(plan, Path("."), runs=2, auc=auc, labels=labels)


# ------------------------------------------------------------------------------------------
# Seeds, plans, the rerun's sweep file.
# ------------------------------------------------------------------------------------------


def test_fresh_seeds_start_past_the_sweeps_unless_told() -> None:
    assert fresh_seeds(frozenset({0, 1, 9}), 3) == [10, 11, 12]
    assert fresh_seeds(frozenset(), 2) == [0, 1]
    assert fresh_seeds(frozenset({0, 1}), 2, first=0) == [0, 1]  # the sweep's own, if asked
    assert seed_range([10, 11, 12]) == "10 to 12"
    assert seed_range([3, 5]) == "3, 5"


def test_the_sweep_folder_gives_the_seeds_used_and_the_points_run_folders(folder: Path) -> None:
    data = read_sweep(folder)
    assert data.used_seeds == {3, 4} and data.has_results
    assert data.points[0].run_dirs == ("points/grid-fast-abc/runs/x/1",)  # once, not per robot


def test_a_rerun_is_the_points_study_under_the_base_id_on_other_seeds(folder: Path) -> None:
    plan = plan_rerun(read_sweep(folder), _recommendation(folder), [5, 6])
    assert (plan.label, plan.params, plan.robots) == ("fast", {"learner.tau": 0.2}, 2)
    path = write_rerun_sweep(plan, folder / "rerun")
    sweep = load_sweep(path)  # `amps sweep` takes it as it is
    (point,) = sweep.points
    assert (point.base, point.label, point.condition) == ("grid", "fast", "active_amps")
    assert point.title == "fast tau=0.2"  # as the sweep's tables named it
    assert [(r.seed, r.robot) for r in point.spec.robot_runs()] == [
        (5, "active-amps-0"),
        (6, "active-amps-1"),
    ]  # one study of two robots, as the point was: seeded study.seed + i
    assert point.spec.learner.tau == 0.2 and point.spec.study.episodes == 4


def test_a_rerun_starts_as_many_robots_late_as_the_point_did(folder: Path) -> None:
    study = folder / "points" / "grid-fast-abc" / "study.toml"
    study.write_text(
        study.read_text().replace("count = 2\n", "count = 1\n")
        + '[[robots]]\ncondition = "active_amps"\ncount = 1\nid = "late"\n'
        'start_after_actions = 50\n[trainer]\nscope = "teacher"\n',
        encoding="utf-8",
    )
    plan = plan_rerun(read_sweep(folder), _recommendation(folder), [5, 6, 7])
    assert plan.late == {"robots": 1, "start_after_actions": 50} and plan.robots == 2
    (point,) = load_sweep(write_rerun_sweep(plan, folder / "rerun")).points
    assert [(r.robot, r.seed, r.start_after_snapshots) for r in point.spec.robot_runs()] == [
        ("active-amps-0", 5, 0),
        ("active-amps-1", 6, 0),
        ("late-0", 7, 2),  # 50 actions: two snapshots of 25
    ]


def test_a_point_of_one_robot_reruns_as_a_study_per_seed(folder: Path) -> None:
    study = folder / "points" / "grid-fast-abc" / "study.toml"
    study.write_text(study.read_text().replace("count = 2", "count = 1"), encoding="utf-8")
    plan = plan_rerun(read_sweep(folder), _recommendation(folder), [7, 8])
    sweep = load_sweep(write_rerun_sweep(plan, folder / "rerun"))
    assert sorted(r.seed for p in sweep.points for r in p.spec.robot_runs()) == [7, 8]
    assert len(sweep.points) == 2


def test_a_rerun_needs_the_points_folder_and_results(folder: Path) -> None:
    rec = _recommendation(folder)
    (folder / "points" / "grid-fast-abc" / "point.json").unlink()
    with pytest.raises(RecommendError, match=r"cannot read the study of fast tau=0\.2 on grid"):
        plan_rerun(read_sweep(folder), rec, [5])
    (folder / "results.csv").unlink()
    with pytest.raises(RecommendError, match=r"--rerun needs the sweep's results\.csv"):
        plan_rerun(read_sweep(folder), _recommendation(folder), [5])


# ------------------------------------------------------------------------------------------
# The verdict and the exit code.
# ------------------------------------------------------------------------------------------


def test_a_rerun_lands_when_both_means_are_within_one_std_of_the_promise() -> None:
    assert _rerun((0.88, 0.01), (110.0, 5.0)).lands  # on the edge of both: within
    missed = _rerun((0.87, 0.01), (100.0, 5.0))
    assert missed.within("auc") is False and missed.within("labels") is True and not missed.lands
    assert not _rerun((0.90, 0.0), (111.0, 5.0)).lands  # labels outside
    unknown = _rerun(None, None)
    assert unknown.within("auc") is None and not unknown.lands


def test_a_rerun_is_judged_by_the_promised_std_where_the_points_spread_more() -> None:
    point = SweepPoint("grid", "p", "amps", 0.90, 100.0, auc_std=0.02, labels_std=10.0, runs=10)
    wide = SweepPoint("grid", "q", "amps", 0.80, 50.0, auc_std=0.05, labels_std=4.0, runs=10)
    wider = SweepPoint("grid", "r", "amps", 0.70, 20.0, auc_std=0.04, labels_std=2.0, runs=10)
    rec = Recommendation("grid", "G-v0", "amps", [point, wide, wider], [point], point)
    assert rec.promised_std("auc") == 0.04  # the median of 0.02, 0.05, 0.04: wider than its own
    assert rec.promised_std("labels") == 10.0  # its own: wider than the median (4.0)
    plan = RerunPlan("grid", point, "p", {}, {}, [10], Path("."), {"auc": 0.04, "labels": 10.0})
    rerun = Rerun(plan, Path("."), runs=1, auc=(0.87, 0.01), labels=(105.0, 3.0))
    assert rerun.lands  # 0.03 off: outside its own std (0.02), within the promised one
    assert not Rerun(plan, Path("."), runs=1, auc=(0.85, 0.0), labels=(100.0, 0.0)).lands


def test_the_exit_code_says_the_worst(folder: Path) -> None:
    rec = _recommendation(folder)
    none = Recommendation("cliff", "", "active_amps", [], [], None)
    good, bad = _rerun((0.9, 0.0), (100.0, 0.0)), _rerun((0.5, 0.0), (100.0, 0.0))
    assert _exit_code([rec], [good]) == 0
    assert _exit_code([rec, none], [good]) == EXIT_NO_CHOICE == 1
    assert _exit_code([rec, none], [good, bad]) == EXIT_MISSED == 3
    failed = _rerun((0.9, 0.0), (100.0, 0.0))
    failed.problem = "1 of its 2 seeds did not finish"
    assert _exit_code([rec], [bad, failed]) == EXIT_RERUN_FAILED == 4
    failed.interrupted = True
    assert _exit_code([rec], [failed]) == EXIT_INTERRUPTED == 130


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--seeds", "3"], "error: --seeds is for --rerun"),
        (["--first-seed", "3"], "error: --first-seed is for --rerun"),
        (["--no-progress"], "error: --no-progress is for --rerun"),
    ],
)
def test_rerun_flags_without_rerun_exit_2_with_one_line(
    folder: Path, capsys: pytest.CaptureFixture[str], argv: list[str], expected: str
) -> None:
    assert main(["recommend", str(folder), "--labels", "500", *argv]) == 2
    err = capsys.readouterr().err
    assert expected in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--seeds", "0"], "must be from 1 to 256, not 0"),
        (["--seeds", "two"], "not a whole number: 'two'"),
        (["--first-seed", "-1"], "must be from 0, not -1"),
        (["--parallel", "0"], "must be from 1, not 0"),
    ],
)
def test_bad_rerun_numbers_are_usage_errors(
    folder: Path, capsys: pytest.CaptureFixture[str], argv: list[str], expected: str
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["recommend", str(folder), "--labels", "500", "--rerun", *argv])
    assert exit_info.value.code == 2
    assert expected in capsys.readouterr().err


def test_a_rerun_without_the_points_folder_exits_2_and_runs_nothing(
    folder: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (folder / "points" / "grid-fast-abc" / "study.toml").unlink()
    assert main(["recommend", str(folder), "--labels", "500", "--rerun"]) == 2
    captured = capsys.readouterr()
    assert "cannot read the study of fast tau=0.2 on grid" in captured.err
    assert "Traceback" not in captured.err and not (folder / "rerun").exists()


# ------------------------------------------------------------------------------------------
# A whole rerun: a tiny sweep, recommended, run again.
# ------------------------------------------------------------------------------------------


def _csv(path: Path) -> list[dict[str, str]]:
    with path.open(encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.e2e
def test_a_rerun_on_the_sweeps_own_seeds_gives_its_numbers_and_fresh_seeds_follow_its(
    tmp_path: Path,
) -> None:
    path = write_sweep(
        tmp_path,
        """
[sweep]
id = "rerun-test"
study = "base.toml"
seeds = 2
[[sweep.points]]
condition = "policy_shaping"
name = "shaping_c8"
set = { "teacher.consistency" = 0.8 }
""",
    )
    out = tmp_path / "out"
    swept = amps("sweep", str(path), "--out", str(out), "--parallel", "1")
    assert swept.returncode == 0, swept.stdout + swept.stderr
    args = ["recommend", str(out), "--labels", "1e6", "--condition", "policy_shaping", "--rerun"]

    # The sweep's own seeds (0, 1): the same study, so the same numbers, within 0 std.
    same = amps(*args, "--seeds", "2", "--first-seed", "0", "--rerun-out", str(tmp_path / "r0"))
    assert same.returncode == 0, same.stdout + same.stderr
    assert "the sweep used 2 of these seeds (0 to 1): not fresh" in same.stdout
    assert "a verdict from 2 seeds says little" in same.stdout
    assert "rerun of shaping_c8 consistency=0.8 on base, 2 seeds (0 to 1): lands" in same.stdout
    (row,) = _csv(tmp_path / "r0" / "rerun.csv")
    assert row["auc_rerun_mean"] == row["auc_promised_mean"]
    assert row["labels_rerun_mean"] == row["labels_promised_mean"]
    assert (row["lands"], row["rerun_seeds"], row["rerun_runs"]) == ("True", "0 1", "2")
    sweep_file = tmp_path / "r0" / "base.sweep.toml"
    assert "teacher.consistency" in sweep_file.read_text()

    # A promise its rerun misses: exit 3; the finished rerun is kept, not run again.
    markers = sorted((tmp_path / "r0" / "base").glob("points/*/done"))
    stamps = [m.stat().st_mtime_ns for m in markers]
    summary = out / "sweep_summary.csv"
    rows = _csv(summary)
    for r in rows:
        r["labels_mean"] = str(float(r["labels_mean"]) + 1000)
    with summary.open("w", encoding="utf-8", newline="") as f:
        writer = csv.DictWriter(f, list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    missed = amps(*args, "--seeds", "2", "--first-seed", "0", "--rerun-out", str(tmp_path / "r0"))
    assert missed.returncode == EXIT_MISSED, missed.stdout + missed.stderr
    assert "misses: not within one promised std" in missed.stdout
    assert "1 of the 1 reruns do not land within one promised" in missed.stdout
    assert [m.stat().st_mtime_ns for m in sorted(markers)] == stamps

    # By default, fresh seeds: past the sweep's, each a robot of one study as in the sweep.
    fresh = amps(*args, "--seeds", "2", "--no-progress")
    assert fresh.returncode in (0, EXIT_MISSED), fresh.stdout + fresh.stderr
    assert "rerunning 1 recommendation on 2 seeds (2 to 3)" in fresh.stdout
    assert "base: shaping_c8 consistency=0.8, one study of 2 robots (" in fresh.stdout
    assert "not fresh" not in fresh.stdout
    results = _csv(out / "rerun" / "base" / "results.csv")
    assert sorted(r["seed"] for r in results) == ["2", "3"]
    assert {r["point"] for r in results} == {"shaping_c8 consistency=0.8"}
    (row,) = _csv(out / "rerun" / "rerun.csv")
    assert (row["lands"] == "True") == (fresh.returncode == 0)
    assert (out / "recommend.png").stat().st_size > 1000


def test_a_rerun_whose_seeds_fail_says_so_and_has_no_verdict(
    folder: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import amps.sweep
    from amps.recommend import run_rerun

    plan = plan_rerun(read_sweep(folder), _recommendation(folder), [5, 6])
    path = write_rerun_sweep(plan, folder / "rerun")

    def failing(sweep: amps.sweep.Sweep, out: Path, *args: object, **kwargs: object) -> object:
        (point,) = sweep.points
        outcome = amps.sweep.Outcome(point, "failed", None, "exit code 1; its log: x.log\n  ...")
        return amps.sweep.SweepResult(out, {point.digest: outcome}, [], [], False)

    monkeypatch.setattr(amps.sweep, "run_sweep", failing)
    rerun = run_rerun(plan, path, folder / "rerun" / "grid", 1, False)
    assert rerun.problem == "2 of its 2 seeds did not finish (failed: exit code 1; its log: x.log)"
    assert rerun.auc is None and not rerun.lands and not rerun.interrupted
