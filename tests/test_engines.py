"""The two engines run the same cores: a study gives the same episodes and labels in one process
as over Zenoh, for every condition, and over Zenoh the same again while the machine is loaded."""

from __future__ import annotations

import contextlib
import csv
import sqlite3
import subprocess
import sys
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.learner.conditions import REGISTRY
from tests.helpers import amps, own_study_id, processes_with

pytestmark = pytest.mark.e2e

WALL_CLOCK = {"wall_time_s", "sent_at"}
"""Columns that are wall-clock times."""
IDS = {"label_id", "query_id"}
"""Random unique ids (a label resent after a lost router must be told from a new one)."""


def study_text(study_id: str, episodes: int) -> str:
    groups = "".join(f'\n[[robots]]\ncondition = "{name}"\n' for name in sorted(REGISTRY))
    return f"""
[study]
id = "{study_id}"
episodes = {episodes}

[env]
id = "amps/CautiousGrid-v0"

[teacher]
policy = "cautious"
consistency = 0.9
present_actions = 40
away_actions = 40

[learner]
confidence_threshold = 0.7
n_states = 2
t_cap = 20
values_every = 10

[trainer]
classifier = "knn"
{groups}"""


@pytest.fixture
def study_id() -> Iterator[str]:
    yield from own_study_id("eng")


def per_robot(path: Path) -> dict[str, list[dict[str, str]]]:
    """Each robot's rows in order, less wall-clock times and random ids."""
    rows: dict[str, list[dict[str, str]]] = defaultdict(list)
    with path.open() as f:
        for row in csv.DictReader(f):
            rows[row["robot"]].append({k: v for k, v in row.items() if k not in WALL_CLOCK | IDS})
    return dict(rows)


def run(tmp_path: Path, study: Path, name: str, *flags: str) -> Path:
    runs = tmp_path / name
    result = amps("run", str(study), "--runs", str(runs), *flags, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    [run_dir] = [p for p in runs.glob("*/*") if p.is_dir()]
    return run_dir


@contextlib.contextmanager
def busy_cores(n: int = 2, seconds: int = 300) -> Iterator[None]:
    """`n` busy loops (each ends by itself after `seconds`), stopped on the way out. (Under
    `timeout`, killing the wrapper would leave its child spinning.)"""
    loop = f"import time\nend = time.monotonic() + {seconds}\nwhile time.monotonic() < end: pass"
    loops = [subprocess.Popen([sys.executable, "-c", loop]) for _ in range(n)]
    try:
        yield
    finally:
        for loop in loops:
            loop.kill()
            loop.wait()


def run_three_ways(
    tmp_path: Path, study: Path, study_id: str, *flags: str
) -> tuple[Path, Path, Path]:
    """The study in process, over processes, and over processes while two busy loops hold
    both cores: the three run folders (no process of the study left behind)."""
    inprocess = run(tmp_path, study, "inprocess", "--engine", "inprocess", *flags)
    processes = run(tmp_path, study, "processes", *flags)
    with busy_cores():
        loaded = run(tmp_path, study, "loaded", *flags)
    assert not processes_with(study_id), "the launcher left processes behind"
    return inprocess, processes, loaded


def test_both_engines_and_a_loaded_machine_give_the_same_study(
    tmp_path: Path, study_id: str
) -> None:
    study = tmp_path / "study.toml"
    study.write_text(study_text(study_id, 40), encoding="utf-8")
    inprocess, processes, loaded = run_three_ways(tmp_path, study, study_id)
    expected = per_robot(inprocess / "episodes.csv")
    assert set(expected) == {f"{name.replace('_', '-')}-0" for name in REGISTRY}, (
        "one robot per condition"
    )
    assert all(len(rows) == 40 for rows in expected.values())
    labels = per_robot(inprocess / "labels.csv")
    assert sum(map(len, labels.values())) > 100
    for other in (processes, loaded):
        assert per_robot(other / "episodes.csv") == expected, other
        assert per_robot(other / "labels.csv") == labels, other
    # The in-process store is one `amps report` reads, the feedback model's reports in it.
    report = amps("report", str(inprocess))
    assert report.returncode == 0, report.stdout + report.stderr
    with sqlite3.connect(inprocess / "store.sqlite") as store:
        [(reports,)] = store.execute("SELECT count(*) FROM model_reports").fetchall()
    assert reports > 0, "the in-process engine records the model's reports, as the trainer does"
