"""`amps sweep`: sweep files expand into valid studies; whole sweeps run, resume and report."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import signal
import subprocess
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from rich.console import Console

from amps.progress import write_progress
from amps.sweep import (
    PROGRESS_NAME,
    EpisodeTally,
    SweepFileError,
    fitting_tables,
    load_sweep,
    study_toml,
    summarise,
    sweep_columns,
)
from schemas.study import load_study
from tests.helpers import ROOT, amps, amps_unchecked, processes_with, running_amps, write_sweep

SWEEPS = ROOT / "deploy" / "sweeps"


# ------------------------------------------------------------------------------------------
# Sweep files.
# ------------------------------------------------------------------------------------------


def test_headline_sweep_expands_into_the_papers_comparison() -> None:
    sweep = load_sweep(SWEEPS / "headline.toml")
    assert sweep.meta.reference == "amps"
    envs = {p.spec.env.id for p in sweep.points}
    assert envs == {"amps/CautiousGrid-v0", "CliffWalking-v1"}
    for env in envs:
        conditions = [p.condition for p in sweep.points if p.spec.env.id == env]
        assert conditions == ["q_learning", "policy_shaping", "amps", "active_amps"]
    for point in sweep.points:
        runs = point.spec.robot_runs()
        assert len(runs) == 10 and {r.condition for r in runs} == {point.condition}
        assert [r.seed for r in runs] == list(range(10))
        assert point.spec.teacher is not None and point.spec.teacher.consistency == 0.9
        if point.spec.env.id == "CliffWalking-v1":
            assert point.spec.env.kwargs == {"max_episode_steps": 200}
    assert len({p.folder for p in sweep.points}) == len(sweep.points)


def test_smoke_sweep_is_small() -> None:
    sweep = load_sweep(SWEEPS / "smoke.toml")
    assert [p.condition for p in sweep.points] == ["q_learning", "policy_shaping"]
    assert sum(len(p.spec.robot_runs()) * p.spec.study.episodes for p in sweep.points) <= 400


@pytest.mark.parametrize("path", sorted(SWEEPS.glob("*.toml")), ids=lambda p: p.name)
def test_shipped_sweeps_write_study_files_that_read_back(path: Path, tmp_path: Path) -> None:
    for point in load_sweep(path).points:
        study = tmp_path / f"{point.folder}.toml"
        study.write_text(study_toml(point.spec), encoding="utf-8")
        assert load_study(study) == point.spec


def test_grids_cross_and_seed_lists_split(tmp_path: Path) -> None:
    path = write_sweep(
        tmp_path,
        """
[sweep]
id = "g"
study = "base.toml"
seeds = [3, 7]
grid = { "teacher.consistency" = [0.8, 1.0] }
[[sweep.points]]
condition = "policy_shaping"
set = { "learner.tau" = 0.2 }
grid = { "learner.consistency" = [0.6, 0.9] }
""",
    )
    points = load_sweep(path).points
    assert len(points) == 2 * 2 * 2
    assert {(p.spec.study.seed, len(p.spec.robot_runs())) for p in points} == {(3, 1), (7, 1)}
    combos = {(p.params["teacher.consistency"], p.params["learner.consistency"]) for p in points}
    assert combos == {(0.8, 0.6), (0.8, 0.9), (1.0, 0.6), (1.0, 0.9)}
    assert all(p.spec.learner.tau == 0.2 and p.params["learner.tau"] == 0.2 for p in points)
    assert len({p.digest for p in points}) == 8
    assert [p.folder for p in load_sweep(path).points] == [p.folder for p in points]  # stable


def test_a_points_own_settings_win_over_the_sweeps(tmp_path: Path) -> None:
    path = write_sweep(
        tmp_path,
        """
[sweep]
id = "p"
study = "base.toml"
seeds = 1
grid = { "learner.tau" = [0.1, 0.2] }
[[sweep.points]]
condition = "q_learning"
set = { "learner.tau" = 0.3 }
[[sweep.points]]
condition = "policy_shaping"
""",
    )
    taus = [(p.condition, p.spec.learner.tau) for p in load_sweep(path).points]
    assert taus == [("q_learning", 0.3), ("policy_shaping", 0.1), ("policy_shaping", 0.2)]


def test_a_late_point_starts_its_last_robots_late(tmp_path: Path) -> None:
    body = """
[sweep]
id = "late"
study = "base.toml"
seeds = 4
set = { "trainer.scope" = "teacher" }
[[sweep.points]]
condition = "active_amps"
name = "late"
late = { robots = 1, start_after_actions = 60 }
"""
    [point] = load_sweep(write_sweep(tmp_path, body)).points
    runs = point.spec.robot_runs()
    assert [(r.robot, r.seed, r.start_after_snapshots) for r in runs] == [
        ("active-amps-0", 0, 0),
        ("active-amps-1", 1, 0),
        ("active-amps-2", 2, 0),
        ("late-0", 3, 3),  # 60 actions: three snapshots of 25, rounded up
    ]
    path = write_sweep(tmp_path, body.replace("seeds = 4", "seeds = 1"))
    with pytest.raises(SweepFileError, match="leaves none to start before them"):
        load_sweep(path)


def test_a_late_points_summary_keeps_its_late_robots_apart(tmp_path: Path) -> None:
    body = """
[sweep]
id = "late"
study = "base.toml"
seeds = 3
set = { "trainer.scope" = "teacher" }
[[sweep.points]]
condition = "active_amps"
name = "together"
[[sweep.points]]
condition = "active_amps"
name = "late"
late = { robots = 1, start_after_actions = 60 }
"""
    sweep = load_sweep(write_sweep(tmp_path, body))

    def row(point: str, robot: str, labels: int) -> dict[str, object]:
        return {"study": "base", "point": point, "robot": robot, "auc": 0.9, "labels": labels}

    rows = [row("together", f"active-amps-{i}", 30) for i in range(3)]
    rows += [row("late", "active-amps-0", 30), row("late", "active-amps-1", 40)]
    rows += [row("late", "late-0", 2)]
    table = {(e["point"], e["robots"]): e for e in summarise(sweep, rows)}
    assert set(table) == {("together", ""), ("late", "on time"), ("late · late robots", "late")}
    assert table[("late", "on time")]["labels_mean"] == 35.0
    assert table[("late", "on time")]["runs"] == 2
    late = table[("late · late robots", "late")]
    assert (late["labels_mean"], late["runs"], late["label"]) == (2.0, 1, "late (late)")


def test_summary_ratios_against_the_reference(tmp_path: Path) -> None:
    path = write_sweep(
        tmp_path,
        """
[sweep]
id = "r"
study = "base.toml"
seeds = 2
reference = "policy_shaping"
[[sweep.points]]
condition = "q_learning"
[[sweep.points]]
condition = "policy_shaping"
""",
    )
    sweep = load_sweep(path)

    def row(condition: str, auc: float, labels: int) -> dict[str, object]:
        return {
            "study": "base",
            "point": condition,
            "condition": condition,
            "auc": auc,
            "labels": labels,
            "final_agreement": 1.0,
            "attention_requests": 0,
            "model_labels": 0,
            "hazards": 1,
            "final_return": 0.0,
            "episodes_to_teacher_path": "",
        }

    rows = [row("q_learning", 0.2, 0), row("q_learning", 0.4, 0)]
    rows += [row("policy_shaping", 0.5, 90), row("policy_shaping", 0.7, 110)]
    table = {e["condition"]: e for e in summarise(sweep, rows)}
    q, ps = table["q_learning"], table["policy_shaping"]
    assert q["auc_mean"] == pytest.approx(0.3) and q["auc_std"] == pytest.approx(0.1)
    assert q["auc_ratio"] == pytest.approx(0.5) and q["labels_ratio"] == 0.0
    assert ps["auc_ratio"] == 1.0 and ps["labels_mean"] == 100.0
    assert q["reached_teacher_path"] == "0/2" and q["episodes_to_teacher_path"] == ""
    worse_than_random = [
        {**r, "auc": -0.1} if r["condition"] == "policy_shaping" else r for r in rows
    ]
    assert {e["auc_ratio"] for e in summarise(sweep, worse_than_random)} == {""}


@pytest.mark.parametrize(
    ("points", "expected"),
    [
        ('[[sweep.points]]\nconditon = "q_learning"\n', "sweep.points.0.conditon"),
        ('[[sweep.points]]\ncondition = "q_lerning"\n', "sweep.points.0.condition"),
        (
            '[[sweep.points]]\ncondition = "q_learning"\n'
            'grid = { "learner.confidenc_threshold" = [0.5] }\n',
            "learner.confidenc_threshold",
        ),
        (
            '[[sweep.points]]\ncondition = "q_learning"\nset = { "learner.tau" = -1 }\n',
            "learner.tau",
        ),
        ('[[sweep.points]]\ncondition = "q_learning"\nset = { "study.seed" = 4 }\n', "study.seed"),
        (
            '[[sweep.points]]\ncondition = "q_learning"\ngrid = { "learner.tau" = [] }\n',
            "no values",
        ),
        (
            '[[sweep.points]]\ncondition = "q_learning"\nset = { "learner.tau" = 1 }\n'
            'grid = { "learner.tau" = [2] }\n',
            "both in set and in grid",
        ),
        ("", "sweep.points"),
    ],
)
def test_a_bad_sweep_names_file_and_field(tmp_path: Path, points: str, expected: str) -> None:
    path = write_sweep(tmp_path, f'[sweep]\nid = "b"\nstudy = "base.toml"\n{points}')
    with pytest.raises(SweepFileError) as err:
        load_sweep(path)
    assert str(path) in str(err.value) and expected in str(err.value)


def test_bad_reference_and_missing_base_study(tmp_path: Path) -> None:
    point = '[[sweep.points]]\ncondition = "q_learning"\n'
    path = write_sweep(
        tmp_path, f'[sweep]\nid = "b"\nstudy = "base.toml"\nreference = "x"\n{point}'
    )
    with pytest.raises(SweepFileError, match="reference 'x'"):
        load_sweep(path)
    path = write_sweep(tmp_path, f'[sweep]\nid = "b"\nstudy = "nope.toml"\n{point}')
    with pytest.raises(SweepFileError, match="no such study file"):
        load_sweep(path)


def test_the_same_study_twice_is_an_error(tmp_path: Path) -> None:
    point = '[[sweep.points]]\ncondition = "q_learning"\n'
    path = write_sweep(tmp_path, f'[sweep]\nid = "b"\nstudy = "base.toml"\n{point}{point}')
    with pytest.raises(SweepFileError, match="the same study"):
        load_sweep(path)


# ------------------------------------------------------------------------------------------
# Whole sweeps, through `amps sweep` as a user runs them.
# ------------------------------------------------------------------------------------------


@pytest.fixture
def sweep_id() -> Iterator[str]:
    sid = f"sw-{uuid.uuid4().hex[:8]}"
    yield sid
    for pid in processes_with(sid):  # only processes this test started, found by its own id
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(encoding="utf-8") as f:
        return list(csv.DictReader(f))


@pytest.mark.e2e
def test_sweep_runs_tabulates_and_resumes(tmp_path: Path, sweep_id: str) -> None:
    path = write_sweep(
        tmp_path,
        f"""
[sweep]
id = "{sweep_id}"
study = "base.toml"
seeds = 2
reference = "policy_shaping"
[[sweep.points]]
condition = "q_learning"
[[sweep.points]]
condition = "policy_shaping"
""",
    )
    out = tmp_path / "out"
    first = amps("sweep", str(path), "--out", str(out), "--parallel", "2")
    assert first.returncode == 0, first.stdout + first.stderr
    rows = read_csv(out / "results.csv")
    assert sorted((r["condition"], r["seed"]) for r in rows) == [
        ("policy_shaping", "0"),
        ("policy_shaping", "1"),
        ("q_learning", "0"),
        ("q_learning", "1"),
    ]
    assert all(r["auc"] != "" and r["final_agreement"] != "" for r in rows)
    assert all(int(r["labels"]) > 0 for r in rows if r["condition"] == "policy_shaping")
    summary = {r["condition"]: r for r in read_csv(out / "sweep_summary.csv")}
    assert set(summary) == {"q_learning", "policy_shaping"}
    assert summary["policy_shaping"]["runs"] == "2"
    assert float(summary["policy_shaping"]["auc_ratio"]) == 1.0
    assert float(summary["q_learning"]["labels_ratio"]) == 0.0
    assert (out / "sweep.png").stat().st_size > 1000
    assert (out / "fronts.png").stat().st_size > 1000
    assert all(r["final_acting_agreement"] != "" for r in rows)
    assert "policy_shaping" in first.stdout and "2 done" in first.stdout
    assert "…" not in first.stdout  # piped: the results table is printed whole
    markers = sorted(out.glob("points/*/done"))
    assert len(markers) == 2
    stamps = [m.stat().st_mtime_ns for m in markers]
    runs = sorted(out.glob("points/*/runs/*/*"))

    second = amps("sweep", str(path), "--out", str(out))
    assert second.returncode == 0, second.stdout + second.stderr
    assert "2 cached" in second.stdout
    assert [m.stat().st_mtime_ns for m in markers] == stamps
    assert sorted(out.glob("points/*/runs/*/*")) == runs
    assert len(read_csv(out / "results.csv")) == 4
    report = amps("report", str(out))
    assert report.returncode == 0, report.stdout + report.stderr
    assert (out / "figures" / "fronts.png").exists() and "fronts" in (out / "report.md").read_text()
    assert not processes_with(sweep_id)


@pytest.mark.e2e
def test_a_failing_point_is_reported_and_the_others_finish(tmp_path: Path, sweep_id: str) -> None:
    path = write_sweep(
        tmp_path,
        f"""
[sweep]
id = "{sweep_id}"
study = "base.toml"
seeds = 1
[[sweep.points]]
condition = "q_learning"
[[sweep.points]]
condition = "q_learning"
name = "broken"
set = {{ "env.id" = "NoSuchEnv-v0" }}
""",
    )
    out = tmp_path / "out"
    # `amps sweep` refuses an unknown environment before any point starts (the next test);
    # without that check, the broken point fails as it runs
    result = subprocess.run(
        [*amps_unchecked(tmp_path), "sweep", str(path), "--out", str(out), "--parallel", "2"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 1, result.stdout + result.stderr
    assert "failed" in result.stdout and "broken" in result.stdout
    assert "amps-run.log" in result.stdout and "Traceback" not in result.stdout
    [log] = out.glob("points/*broken*/amps-run.log")
    assert "NoSuchEnv-v0" in log.read_text()
    rows = read_csv(out / "results.csv")
    assert [r["point"] for r in rows] == ["q_learning"]
    assert not processes_with(sweep_id)


@pytest.mark.e2e
def test_a_point_with_an_unknown_environment_runs_nothing(tmp_path: Path) -> None:
    point = '[[sweep.points]]\ncondition = "q_learning"\n'
    broken = f'{point}name = "broken"\nset = {{ "env.id" = "NoSuchEnv-v0" }}\n'
    path = write_sweep(tmp_path, f'[sweep]\nid = "b"\nstudy = "base.toml"\n{point}{broken}')
    result = amps("sweep", str(path), "--out", str(tmp_path / "out"))
    assert result.returncode == 2
    assert result.stdout.startswith(f"error: {path}: point broken id=NoSuchEnv-v0 on base: env.id")
    assert result.stdout.count("\n") == 1 and "Traceback" not in result.stdout + result.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.e2e
def test_a_bad_sweep_file_runs_nothing(tmp_path: Path) -> None:
    path = write_sweep(tmp_path, '[sweep]\nid = "b"\nstudy = "base.toml"\nseed = 3\n')
    result = amps("sweep", str(path), "--out", str(tmp_path / "out"))
    assert result.returncode == 2
    assert str(path) in result.stdout and "sweep.seed" in result.stdout
    assert "Traceback" not in result.stdout + result.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.e2e
def test_ctrl_c_stops_the_points_and_keeps_what_finished(tmp_path: Path, sweep_id: str) -> None:
    path = write_sweep(
        tmp_path,
        f"""
[sweep]
id = "{sweep_id}"
study = "base.toml"
seeds = 1
[[sweep.points]]
condition = "q_learning"
[[sweep.points]]
condition = "policy_shaping"
""",
        episodes=10_000_000,
    )
    out = tmp_path / "out"
    with running_amps("sweep", str(path), "--out", str(out)) as proc:
        deadline = time.monotonic() + 60
        while (
            time.monotonic() < deadline and len(list(out.glob("points/*/runs/*/*/study.json"))) < 2
        ):
            time.sleep(0.2)
        time.sleep(1.5)
        proc.send_signal(signal.SIGINT)
        stdout, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, stdout
    assert "interrupted" in stdout
    time.sleep(0.5)
    assert not processes_with(sweep_id)
    assert not list(out.glob("points/*/done"))
    assert len(list(out.glob("points/*/runs/*/*/episodes.csv"))) == 2  # partial results kept


def test_amps_fronts_draws_the_fronts_of_summaries(tmp_path: Path) -> None:
    from amps.cli import main

    summary = tmp_path / "sweep_summary.csv"
    summary.write_text(
        "study,condition,point,auc_mean,auc_std,labels_mean\n"
        "grid,amps,a,0.9,0.01,100\ngrid,amps,b,0.95,0.01,300\ngrid,active_amps,c,0.97,0.02,80\n",
        encoding="utf-8",
    )
    out = tmp_path / "fronts.png"
    assert main(["fronts", str(tmp_path), "--out", str(out)]) == 0
    assert out.stat().st_size > 1000
    assert main(["fronts", str(tmp_path / "missing.csv"), "--out", str(out)]) == 2


def test_a_refused_env_kwarg_stops_the_sweep_before_any_point_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """`amps sweep` (and --dry-run) makes the check `amps run` makes of each point's study: an
    argument the environment does not take is named in one line, exit 2, nothing started."""
    from amps import cli

    monkeypatch.setattr(cli, "stop_on_signals", lambda: None)
    body = (
        '[sweep]\nid = "kw"\nstudy = "base.toml"\nset = { "env.kwargs" = { not_a_kwarg = 1 } }\n'
        '[[sweep.points]]\ncondition = "q_learning"\n'
    )
    path = write_sweep(tmp_path, body)
    out = tmp_path / "out"
    for extra in ([], ["--dry-run"]):
        assert cli.main(["sweep", str(path), "--out", str(out), *extra]) == 2
        said = capsys.readouterr().out
        assert said.startswith(f"error: {path}: point q_learning on base: env.kwargs: ")
        assert "'amps/CautiousGrid-v0' takes no keyword argument 'not_a_kwarg'" in said
        assert said.count("\n") == 1 and "Traceback" not in said
    assert not out.exists()


def test_the_sweeps_environment_check_makes_each_environment_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from amps.sweep import check_environments
    from services.sim.envs import tasks

    made: list[tuple[str, object]] = []
    check = tasks.check_environment

    def counted(env_id: str, env_kwargs: dict[str, object] | None = None) -> None:
        made.append((env_id, env_kwargs))
        check(env_id, env_kwargs)

    monkeypatch.setattr(tasks, "check_environment", counted)
    body = (
        '[sweep]\nid = "once"\nstudy = "base.toml"\nseeds = 2\n'
        'set = { "env.kwargs" = { slip = 0.0 } }\n'
        '[[sweep.points]]\ncondition = "q_learning"\n'
        '[[sweep.points]]\ncondition = "policy_shaping"\n'
    )
    sweep = load_sweep(write_sweep(tmp_path, body))
    assert len(sweep.points) == 2
    check_environments(sweep)
    assert made == [("amps/CautiousGrid-v0", {"slip": 0.0})]


@pytest.mark.e2e
@pytest.mark.parametrize("flag", [[], ["--no-progress"]])
def test_a_piped_sweep_says_progress_in_plain_lines_or_none(
    tmp_path: Path, flag: list[str]
) -> None:
    """Piped, `amps sweep` draws no live bar (no carriage return, no escape code) but says a
    plain line of progress, the first at once; --no-progress says none, and still reports."""
    body = (
        '[sweep]\nid = "piped"\nstudy = "base.toml"\n[[sweep.points]]\ncondition = "q_learning"\n'
    )
    path = write_sweep(tmp_path, body, episodes=2)
    result = amps("sweep", str(path), "--out", str(tmp_path / "out"), *flag)
    assert result.returncode == 0, result.stdout + result.stderr
    said = result.stdout + result.stderr
    assert "\r" not in said and "\x1b" not in said
    assert "points: 1 done" in result.stdout
    progress = [line for line in result.stderr.splitlines() if "points" in line]
    if flag:
        assert progress == []
    else:
        assert progress[0] == "piped: 0/20 episodes, 0/1 points, 1 running, 0 failed"
        # rich's bar, drawn once as it ends, whole (the error output is not a terminal either)
        assert "20/20 episodes · 1/1 points · 0 running · 0 failed" in progress[-1]
        assert "…" not in progress[-1]
    # the point's `amps run` kept its episodes done where the sweep reads them
    [kept] = (tmp_path / "out").glob("points/*/progress.json")
    assert json.loads(kept.read_text()) == {"completed": 20, "total": 20}  # 10 robots × 2


# ------------------------------------------------------------------------------------------
# Progress by episodes, tables that fit.
# ------------------------------------------------------------------------------------------


def test_the_sweeps_progress_counts_episodes_of_finished_and_running_points(
    tmp_path: Path,
) -> None:
    body = (
        '[sweep]\nid = "tally"\nstudy = "base.toml"\nseeds = 2\n'
        '[[sweep.points]]\ncondition = "q_learning"\n'
        '[[sweep.points]]\ncondition = "policy_shaping"\n'
        '[[sweep.points]]\ncondition = "amps"\n'
    )
    sweep = load_sweep(write_sweep(tmp_path, body, episodes=30))
    first, second, third = sweep.points
    tally = EpisodeTally.of(sweep.points, every_s=3600.0)
    assert (tally.total, tally.completed) == (3 * 2 * 30, 0)  # robots × episodes, all points
    tally.finished(first)
    folders = {p.digest: tmp_path / p.digest for p in (second, third)}
    for folder in folders.values():
        folder.mkdir()
    write_progress(folders[second.digest] / PROGRESS_NAME, 17, 60)
    tally.read(folders)
    assert tally.completed == 60 + 17
    write_progress(folders[second.digest] / PROGRESS_NAME, 25, 60)
    write_progress(folders[third.digest] / PROGRESS_NAME, 99, 60)  # more than it has: capped
    tally.read(folders)
    assert tally.completed == 60 + 17  # not read again within every_s
    tally.read(folders, force=True)
    assert tally.completed == 60 + 25 + 60
    assert tally.line(1, 3) == "145/180 episodes, 1/3 points"


@pytest.mark.parametrize("queued", [False, True])
def test_the_sweeps_bar_fits_80_columns(queued: bool) -> None:
    from rich.progress import Progress

    for width in (80, 120):
        out = io.StringIO()
        console = Console(file=out, width=width, force_terminal=True, color_system=None)
        bar = Progress(*sweep_columns(width, queued), console=console)
        fields = {"points": "3/20", "running": 2, "failed": 1, "queued": "2 queued"}
        bar.add_task("a-sweep", total=4000, completed=1234, **fields)
        console.print(bar.get_renderable())
        line = out.getvalue().rstrip("\n")
        assert "1234/4000 episodes · 3/20 points · 2 running" in line and "1 failed" in line
        assert "…" not in line and len(line) <= width
        assert ("a-sweep" in line) == (width >= 110)


def test_a_table_too_wide_for_the_terminal_is_printed_in_parts() -> None:
    headers = ["point", *(f"measure {i}" for i in range(10))]
    rows = [["policy_shaping lr=0.1", *(f"{i}.25 ± 0.01" for i in range(10))]]
    for width in (80, 120, 250):
        out = io.StringIO()
        console = Console(file=out, width=width)
        parts = fitting_tables(console, "title", headers, rows, "title (continued)")
        assert len(parts) == (1 if width == 250 else len(parts))
        for part in parts:
            console.print(part)
        text = out.getvalue()
        assert "…" not in text and max(len(line) for line in text.splitlines()) <= width
        for cell in [*headers[1:], *rows[0][1:]]:
            assert text.count(cell) == 1, (width, cell)  # every column once, whole
        assert text.count("policy_shaping lr=0.1") == len(parts)
        assert (len(parts) > 1) == (width < 200)
