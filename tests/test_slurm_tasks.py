"""`amps sweep --backend slurm` with several points per array task, a driver killed between
sbatch and the record of its array, and a task that SLURM requeues: against the test cluster of
tests/test_slurm.py (brought up for this module, down at its end), but the first tests."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from amps.progress import read_progress
from amps.slurm import KILL_AFTER_SUBMIT, task_groups
from amps.sweep import PROGRESS_NAME, expected_cost, load_sweep
from tests import helpers
from tests.helpers import ROOT, amps
from tests.test_slurm import (  # noqa: F401 (the cluster fixture, used by name)
    WAIT_S,
    cluster,
    markers,
    queue,
    read_csv,
    run_sweep,
    runs_of,
    sweep_in_background,
    wait_until,
    write_sweep,
)

THREE = """
[sweep]
id = "{sid}"
study = "base.toml"
seeds = 1
{slurm}
[[sweep.points]]
condition = "q_learning"
[[sweep.points]]
condition = "policy_shaping"
[[sweep.points]]
condition = "q_learning"
name = "ql_tau"
set = {{ "learner.tau" = 0.3 }}
"""

TWO_IN_ONE_TASK = """
[sweep]
id = "{sid}"
study = "base.toml"
seeds = 1
[sweep.slurm]
points_per_task = 2
[[sweep.points]]
condition = "q_learning"
set = {{ "study.episodes" = 1600 }}
[[sweep.points]]
condition = "policy_shaping"
set = {{ "study.episodes" = 1500 }}
"""
"""One task, two points: q_learning runs first (the longer), then policy_shaping (~10 s)."""


def rows(out: Path) -> list[dict[str, str]]:
    """results.csv without the run folders (which differ between two runs of a sweep)."""
    return [{k: v for k, v in r.items() if k != "run_dir"} for r in read_csv(out / "results.csv")]


def point_folder(out: Path, label: str) -> Path:
    [folder] = out.glob(f"points/base-{label}-*")
    return folder


def episodes_done(folder: Path) -> int:
    return read_progress(folder / PROGRESS_NAME) or 0


# ------------------------------------------------------------------------------------------
# Without a cluster.
# ------------------------------------------------------------------------------------------


def test_points_are_grouped_into_tasks_their_run_times_spread(tmp_path: Path) -> None:
    body = """
[sweep]
id = "g"
study = "base.toml"
seeds = 1
grid = { "study.episodes" = [10, 20, 30, 40, 50] }
[sweep.slurm]
points_per_task = 2
[[sweep.points]]
condition = "q_learning"
"""
    sweep = load_sweep(write_sweep(tmp_path, body))
    assert sweep.meta.slurm.points_per_task == 2
    groups = task_groups(sweep.points, 2)
    costs = [[expected_cost(p) for p in group] for group in groups]
    assert costs == [[50], [40, 10], [30, 20]]  # three tasks of 50 episodes each, longest first
    assert [len(g) for g in task_groups(sweep.points, 1)] == [1] * 5
    assert [expected_cost(g[0]) for g in task_groups(sweep.points, 1)] == [50, 40, 30, 20, 10]
    assert [len(g) for g in task_groups(sweep.points, 8)] == [5]
    bad = write_sweep(tmp_path, body.replace("points_per_task = 2", "points_per_task = 0"))
    said = amps("sweep", str(bad), "--dry-run")
    assert said.returncode == 2 and "sweep.slurm.points_per_task" in said.stdout


def test_points_per_task_is_a_slurm_flag() -> None:
    smoke = ROOT / "deploy" / "sweeps" / "smoke.toml"
    said = amps("sweep", str(smoke), "--points-per-task", "2", "--out", "/nonexistent/x")
    assert said.returncode == 2 and "--points-per-task is for --backend slurm" in said.stdout
    zero = amps("sweep", str(smoke), "--backend", "slurm", "--points-per-task", "0")
    assert zero.returncode == 2 and "--points-per-task" in zero.stderr


# ------------------------------------------------------------------------------------------
# Through the test cluster.
# ------------------------------------------------------------------------------------------


@pytest.mark.e2e
def test_several_points_per_task_give_the_results_of_one_per_task(
    cluster: dict[str, str],  # noqa: F811
    tmp_path: Path,
) -> None:
    path = write_sweep(tmp_path, THREE.format(sid="per-task", slurm=""))
    local = amps("sweep", str(path), "--out", str(tmp_path / "local"), timeout=4 * WAIT_S)
    assert local.returncode == 0, local.stdout + local.stderr
    out = tmp_path / "slurm"
    args = (str(path), "--backend", "slurm", "--out", str(out), "--points-per-task", "2")
    result = run_sweep(cluster, *args)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "submitted 3 points as job array" in result.stderr
    assert "in 2 tasks of up to 2 points" in result.stderr
    assert "3 done" in result.stdout
    assert rows(out) == rows(tmp_path / "local") and len(rows(out)) == 3
    done = markers(out)
    [array] = {m["slurm_array"] for m in done.values()}
    by_job: dict[str, list[str]] = {}
    for name, marker in done.items():
        by_job.setdefault(str(marker["slurm_job"]), []).append(name)
    assert sorted(by_job) == [f"{array}_0", f"{array}_1"]
    assert sorted(len(names) for names in by_job.values()) == [1, 2]
    jobs = json.loads((out / "slurm" / "jobs.json").read_text())
    assert {r["folder"]: r["job"] for r in jobs.values()} == {
        name: marker["slurm_job"] for name, marker in done.items()
    }
    again = run_sweep(cluster, *args)
    assert again.returncode == 0 and "3 cached" in again.stdout, again.stdout + again.stderr
    assert "submitted" not in again.stderr and markers(out) == done


@pytest.mark.e2e
def test_a_failed_point_in_a_task_is_reported_and_the_next_one_runs(
    cluster: dict[str, str],  # noqa: F811
    tmp_path: Path,
) -> None:
    path = write_sweep(
        tmp_path,
        """
[sweep]
id = "fail-in-task"
study = "base.toml"
seeds = 1
[sweep.slurm]
points_per_task = 2
[[sweep.points]]
condition = "q_learning"
name = "broken"
set = { "env.id" = "NoSuchEnv-v0" }
[[sweep.points]]
condition = "q_learning"
""",
    )
    out = tmp_path / "out"
    # without the check `amps sweep` makes up front, the broken point fails on the cluster; it
    # runs first in the task (as long as the other, and first in the sweep file)
    argv = ["sweep", str(path), "--backend", "slurm", "--out", str(out)]
    result = subprocess.run(
        [*helpers.amps_unchecked(tmp_path), *argv],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=4 * WAIT_S,
        env=cluster,
    )
    assert result.returncode == 1, result.stdout + result.stderr
    assert "submitted 2 points as job array" in result.stderr
    assert "in 1 task of up to 2 points" in result.stderr
    log = point_folder(out, "broken") / "amps-run.log"
    failed = result.stderr.split("point failed:")[1]
    assert "broken" in failed and f"its log: {log}" in failed and "NoSuchEnv-v0" in failed
    assert "1 done" in result.stdout and "1 failed" in result.stdout
    assert [r["point"] for r in read_csv(out / "results.csv")] == ["q_learning"]
    mark = json.loads((point_folder(out, "broken") / "failed").read_text())
    [done] = markers(out).values()
    assert done["slurm_job"] == mark["slurm_job"]  # the same task ran both
    assert not queue(cluster)


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_a_task_cancelled_mid_way_resubmits_only_its_unfinished_point(
    cluster: dict[str, str],  # noqa: F811
    tmp_path: Path,
) -> None:
    path = write_sweep(tmp_path, TWO_IN_ONE_TASK.format(sid="cancel-in-task"), episodes=30)
    out = tmp_path / "out"
    args = (str(path), "--backend", "slurm", "--out", str(out))
    with sweep_in_background(cluster, *args) as driver:
        wait_until(
            "the task's first point done, its second running",
            lambda: (
                len(markers(out)) == 1 and episodes_done(point_folder(out, "policy_shaping")) > 0
            ),
        )
        subprocess.run(["scancel", *queue(cluster)], timeout=60, env=cluster, check=True)
        stdout, _ = driver.communicate(timeout=WAIT_S)
    assert driver.returncode == 1, stdout
    assert "point failed:" in stdout and "CANCELLED" in stdout and "policy_shaping" in stdout
    # the bar, drawn once as the driver ends: the first point's episodes and those the second
    # had reached, both points settled
    [last] = [line for line in stdout.splitlines() if "episodes ·" in line]
    assert "/3100 episodes" in last and "2/2 points · 0 running · 0 queued · 1 failed" in last
    assert int(last.split("/3100 episodes")[0].split()[-1]) > 1600, last
    first = markers(out)
    assert list(first) == [point_folder(out, "q_learning").name]
    again = run_sweep(cluster, *args)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "1 point finished before: kept" in again.stderr
    assert "submitted 1 point as job array" in again.stderr
    done = markers(out)
    assert len(done) == 2 and all(done[name] == marker for name, marker in first.items())
    assert len(runs_of(out)[point_folder(out, "q_learning").name]) == 1  # not run again
    assert len(read_csv(out / "results.csv")) == 2


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_a_driver_killed_between_sbatch_and_its_record_submits_nothing_twice(
    cluster: dict[str, str],  # noqa: F811
    tmp_path: Path,
) -> None:
    path = write_sweep(
        tmp_path,
        THREE.format(sid="killed-at-sbatch", slurm="[sweep.slurm]\narray_parallelism = 1"),
        episodes=300,
    )
    out = tmp_path / "out"
    args = (str(path), "--backend", "slurm", "--out", str(out))
    # the hook: the driver kills itself (SIGKILL) as soon as sbatch has accepted the array
    killed = run_sweep({**cluster, KILL_AFTER_SUBMIT: "1"}, *args)
    assert killed.returncode == -9, killed.stdout + killed.stderr
    assert "submitted" not in killed.stderr
    assert not (out / "slurm" / "jobs.json").exists()  # the array's ids were never recorded
    intent = json.loads((out / "slurm" / "submitting.json").read_text())
    assert len(intent["tasks"]) == 3
    tasks = queue(cluster)
    assert len(tasks) == 3 and any(state == "PENDING" for state in tasks.values()), tasks
    [array] = {job.split("_")[0] for job in tasks}

    again = run_sweep(cluster, *args)
    assert again.returncode == 0, again.stdout + again.stderr
    assert f"recorded job array {array}: found it in the queue by its tag" in again.stderr
    assert "watching them, not submitting them again" in again.stderr
    assert "submitted" not in again.stderr  # nothing submitted twice
    done = markers(out)
    assert len(done) == 3 and {m["slurm_array"] for m in done.values()} == {array}
    assert sorted(str(m["slurm_job"]) for m in done.values()) == [f"{array}_{i}" for i in range(3)]
    assert all(len(runs) == 1 for runs in runs_of(out).values())  # each point ran once
    assert not (out / "slurm" / "submitting.json").exists()
    jobs = json.loads((out / "slurm" / "jobs.json").read_text())
    assert {r["array"] for r in jobs.values()} == {array} and len(jobs) == 3
    assert not queue(cluster)


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_a_requeued_task_reruns_its_unfinished_point_and_the_sweep_ends_the_same(
    cluster: dict[str, str],  # noqa: F811
    tmp_path: Path,
) -> None:
    path = write_sweep(tmp_path, TWO_IN_ONE_TASK.format(sid="requeued"), episodes=30)
    local = amps("sweep", str(path), "--out", str(tmp_path / "local"), timeout=4 * WAIT_S)
    assert local.returncode == 0, local.stdout + local.stderr
    out = tmp_path / "out"
    args = (str(path), "--backend", "slurm", "--out", str(out), "--no-progress")
    with sweep_in_background(cluster, *args) as driver:
        first, second = (
            point_folder_when(out, "q_learning"),
            point_folder_when(out, "policy_shaping"),
        )
        wait_until(
            "the task's first point done, its second running",
            lambda: (first / "done").exists() and episodes_done(second) > 0,
        )
        kept = (first / "done").read_text()
        [job] = queue(cluster)
        subprocess.run(["scontrol", "requeue", job], timeout=60, env=cluster, check=True)
        # SLURM stops the task (its point's `amps run` writes partial results) and queues it
        # again, to start after cred_expire (10 s on the test cluster)
        wait_until("the task queued again", lambda: queue(cluster).get(job) == "PENDING")
        partial = sorted(second.glob("runs/*/*"))
        assert len(partial) == 1 and (partial[0] / "summary.csv").exists()
        assert not (second / "done").exists()  # stopped half-way: not finished
        dry = amps("sweep", str(path), "--out", str(out), "--dry-run")
        assert f"submitted (job {job})" in dry.stdout, dry.stdout
        stdout, _ = driver.communicate(timeout=4 * WAIT_S)
    assert driver.returncode == 0, stdout
    assert "point failed" not in stdout and "2 done" in stdout
    assert (first / "done").read_text() == kept  # its finished point not run again
    assert len(list(first.glob("runs/*/*"))) == 1
    runs = sorted(second.glob("runs/*/*"))
    assert len(runs) == 2 and runs[0] == partial[0]  # the stopped run, then the one that counts
    assert json.loads((second / "done").read_text())["run_dir"] == str(runs[1].relative_to(out))
    assert json.loads((second / "done").read_text())["slurm_job"] == job
    assert rows(out) == rows(tmp_path / "local")
    assert not queue(cluster)


def point_folder_when(out: Path, label: str) -> Path:
    """The point's folder, once the driver has written it."""
    wait_until(f"the folder of {label}", lambda: bool(list(out.glob(f"points/base-{label}-*"))))
    return point_folder(out, label)
