"""`amps sweep --backend slurm` counts episodes: each task's `amps run` keeps its episodes done
in its point's folder on the shared filesystem, where the driver reads them (the test cluster
of tests/test_slurm.py, brought up for this module)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from amps.progress import read_progress
from amps.sweep import PROGRESS_NAME
from tests.test_slurm import (  # noqa: F401 (the cluster fixture, used by name)
    WAIT_S,
    cluster,
    queue,
    sweep_in_background,
    wait_until,
    write_sweep,
)


def episodes_done(out: Path) -> int:
    return sum(read_progress(p) or 0 for p in out.glob(f"points/*/{PROGRESS_NAME}"))


@pytest.mark.e2e
def test_a_running_task_counts_its_episodes_where_the_driver_reads_them(
    cluster: dict[str, str],  # noqa: F811
    tmp_path: Path,
) -> None:
    path = write_sweep(
        tmp_path,
        '[sweep]\nid = "count"\nstudy = "base.toml"\nseeds = 1\n'
        '[[sweep.points]]\ncondition = "q_learning"\n',
        episodes=10_000_000,
    )
    out = tmp_path / "out"
    with sweep_in_background(cluster, str(path), "--backend", "slurm", "--out", str(out)) as p:
        wait_until("episodes counted on the cluster", lambda: episodes_done(out) > 0)
        subprocess.run(["scancel", *queue(cluster)], timeout=60, env=cluster, check=True)
        stdout, _ = p.communicate(timeout=WAIT_S)
    assert p.returncode == 1, stdout  # the cancelled task: a failed point
    lines = stdout.splitlines()
    first = next(line for line in lines if "episodes," in line)
    assert first == "count: 0/10000000 episodes, 0/1 points, 0 running, 1 queued, 0 failed"
    # the bar, drawn once as the driver ends: the episodes it read while the task ran
    [last] = [line for line in lines if "episodes ·" in line]
    done = int(last.split("/10000000 episodes")[0].split()[-1])
    assert done > 0 and "1/1 points · 0 running · 0 queued · 1 failed" in last, last
    assert not queue(cluster)
