"""A teacher's limited time in the report and the sweep's tables: `amps report` on a run with
fleet.csv gains a fleet section (its measures, the waits, the teacher's time over the fleet
clock, whom it served, each robot against itself alone), `amps sweep` writes the fleet columns
and fleet_summary.csv itself; runs and sweeps without a fleet get what they got before."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from amps.launcher import run_study_file
from amps.report import (
    FLEET_FILE,
    ReportError,
    build_report,
    fleet_clock,
    fleets_of,
    load_runs,
    read_fleet,
    robot_results,
)
from amps.results import REQUEST_FIELDS, fleet_summary_fields, sweep_fleet_columns
from amps.sweep import load_sweep, summary_fields, write_summaries
from tests.helpers import ROOT, amps, write_sweep

STUDY = """
[study]
id = "{id}"
episodes = 4
[env]
id = "amps/CautiousGrid-v0"
[teacher]
kind = "oracle"
consistency = 0.9
{teacher}
[trainer]
scope = "teacher"
[[robots]]
condition = "active_amps"
count = 3
"""


def run_study(tmp_path: Path, teacher: str = "") -> Path:
    path = tmp_path / "study.toml"
    study_id = f"tiny-{uuid.uuid4().hex[:6]}"
    path.write_text(STUDY.format(id=study_id, teacher=teacher), encoding="utf-8")
    result = run_study_file(path, tmp_path / "runs", engine="inprocess", progress=False)
    return result.run_dir


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def busy_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return run_study(tmp_path_factory.mktemp("busy"), "answer_actions = 10\nexpire_actions = 30")


def test_a_fleets_run_report_has_its_fleet_section(busy_run: Path, tmp_path: Path) -> None:
    report = build_report(busy_run, tmp_path / "report")
    text = (tmp_path / "report" / "report.md").read_text(encoding="utf-8")
    assert "## A teacher's limited time: many robots, one teacher" in text
    for heading in ("The robots' waits", "The teacher's time over the fleet's clock"):
        assert f"## {heading}" in text
    assert "## Whom the teacher served" in text
    # Its numbers are the run's fleet.csv, and the robots' own.
    [fleet] = read_csv(busy_run / FLEET_FILE)
    numbers = json.loads((tmp_path / "report" / "report.json").read_text(encoding="utf-8"))
    [shown] = numbers["fleet"]["fleets"]
    for name in ("requests", "teacher_actions", "idle_share", "wait_mean", "auc_per_label"):
        assert shown[name] == pytest.approx(float(fleet[name]))
    assert shown["auc_per_kaction"] == pytest.approx(float(fleet["auc_per_kaction"]))
    assert shown["expired_share"] == pytest.approx(int(fleet["expired"]) / int(fleet["requests"]))
    assert shown["auc_min"] == min(r.auc for r in report.robots if r.auc is not None)
    assert shown["robot_labels"] == sum(r.labels for r in report.robots)
    [group] = numbers["fleet"]["groups"]
    assert group["fleets"] == 1 and group["reference"] is False
    assert numbers["fleet"]["alone"] == [], "no robot ran alone in this run"
    assert f"{float(fleet['idle_share']):.1%}" in text
    # Its figures, drawn and embedded.
    for name in ("fleet_waits", "fleet_clock", "fleet_robots"):
        assert (tmp_path / "report" / "figures" / f"{name}.png").stat().st_size > 1000
        assert (tmp_path / "report" / "figures" / f"{name}.pdf").stat().st_size > 1000
    assert not (tmp_path / "report" / "figures" / "fleet_alone.png").exists()
    assert "No busy share" not in text, "requests.csv says when each grant ended"


def test_requests_csv_says_when_each_grant_ended(busy_run: Path) -> None:
    rows = read_csv(busy_run / "requests.csv")
    assert list(rows[0]) == REQUEST_FIELDS and REQUEST_FIELDS[-1] == "ended"
    granted = [r for r in rows if r["outcome"] == "granted"]
    assert granted and all(int(r["ended"]) >= int(r["decided"]) for r in granted)
    assert all(r["ended"] == "" for r in rows if r["outcome"] == "expired")
    [fleet] = read_csv(busy_run / FLEET_FILE)
    busy = sum(int(r["ended"]) - int(r["decided"]) for r in granted)
    assert busy == int(fleet["teacher_actions"])


def test_a_run_of_today_has_no_fleet_section(tmp_path: Path) -> None:
    run = run_study(tmp_path)
    assert not (run / FLEET_FILE).exists()
    build_report(run, tmp_path / "report")
    text = (tmp_path / "report" / "report.md").read_text(encoding="utf-8")
    assert "limited time" not in text and "fleet" not in text
    numbers = json.loads((tmp_path / "report" / "report.json").read_text(encoding="utf-8"))
    assert "fleet" not in numbers
    assert not list((tmp_path / "report" / "figures").glob("fleet_*"))


def test_the_fleet_clock_adds_up_to_the_teachers_time(busy_run: Path) -> None:
    """The fleet clock figure's spans: the teacher's busy time in them sums to fleet.csv's
    teacher_actions, the queue's to the items' waits."""
    runs, _ = load_runs(busy_run)
    [fleet] = fleets_of(runs, robot_results(runs))
    edges, busy, queued = fleet_clock(fleet, bins=7)
    width = edges[1:] - edges[:-1]
    assert edges[0] == 0 and edges[-1] == fleet.value("fleet_actions") and len(width) == 7
    assert busy is not None and busy.min() >= 0 and busy.max() <= 1 + 1e-9
    assert float((busy * width).sum()) == pytest.approx(fleet.value("teacher_actions"))
    waits = sum(float(i["wait"]) for i in fleet.items)
    assert float((queued * width).sum()) == pytest.approx(waits)


def test_an_older_requests_csv_and_a_broken_fleet_csv(busy_run: Path, tmp_path: Path) -> None:
    """A run written before requests.csv had `ended`: reported, its busy spans said missing;
    a fleet.csv that cannot be read: one line."""
    fleet, items = read_fleet(busy_run)
    assert fleet and items and all("ended" in i for i in items)
    old = tmp_path / "old"
    old.mkdir()
    for name in ("store.sqlite", "study.json", FLEET_FILE):
        (old / name).write_bytes((busy_run / name).read_bytes())
    rows = read_csv(busy_run / "requests.csv")
    with (old / "requests.csv").open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=REQUEST_FIELDS[:-1], extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    build_report(old)
    assert "No busy share for old" in (old / "report.md").read_text(encoding="utf-8")
    (old / FLEET_FILE).write_text("teacher,requests\noracle,many\n", encoding="utf-8")
    with pytest.raises(ReportError, match=r"fleet\.csv or requests\.csv cannot be read"):
        build_report(old)
    broken = subprocess.run(
        [sys.executable, "-m", "amps.cli", "report", str(old)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert broken.returncode == 2 and "Traceback" not in broken.stderr
    assert len(broken.stderr.strip().splitlines()) == 1


# -- a sweep of fleets -------------------------------------------------------------------------

SWEEP = """
[sweep]
id = "{id}"
study = "base.toml"
seeds = 3
reference = "alone"
set = {{ "teacher.consistency" = 0.9, "trainer.scope" = "teacher" }}

[[sweep.points]]
name = "alone"
condition = "active_amps"
set = {{ "trainer.scope" = "robot" }}

[[sweep.points]]
name = "busy"
condition = "active_amps"
set = {{ "teacher.answer_actions" = 10, "teacher.expire_actions" = 30 }}
"""


@pytest.fixture(scope="module")
def fleet_sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("fleet-sweep")
    path = write_sweep(folder, SWEEP.format(id=f"fleet-{uuid.uuid4().hex[:6]}"))
    out = folder / "out"
    done = amps("sweep", str(path), "--out", str(out), "--parallel", "2", timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "fleet_summary.csv" in done.stdout
    assert "expired" in done.stdout and "idle" in done.stdout  # the table's fleet columns
    return out


@pytest.mark.e2e
def test_a_sweep_of_fleets_writes_the_fleet_columns_and_fleet_summary(fleet_sweep: Path) -> None:
    sweep = load_sweep(fleet_sweep.parent / "sweep.toml")  # beside its base study
    with (fleet_sweep / "sweep_summary.csv").open(encoding="utf-8", newline="") as f:
        header = next(csv.reader(f))
    fleet_columns = [c for c in header if c.startswith("fleet_")]
    assert header == summary_fields(sweep) + fleet_columns and fleet_columns
    summary = {named(r["point"]): r for r in read_csv(fleet_sweep / "sweep_summary.csv")}
    results = read_csv(fleet_sweep / "results.csv")
    [run_dir] = {r["run_dir"] for r in results if named(r["point"]) == "busy"}
    [fleet] = read_csv(fleet_sweep / run_dir / FLEET_FILE)
    busy, alone = summary["busy"], summary["alone"]
    assert float(busy["fleet_requests"]) == int(fleet["requests"])
    assert float(busy["fleet_idle_share"]) == pytest.approx(float(fleet["idle_share"]))
    assert float(busy["fleet_expired_share"]) == pytest.approx(
        int(fleet["expired"]) / int(fleet["requests"]), abs=1e-6
    )
    assert all(alone[c] == "" for c in fleet_columns), "alone shared no teacher"
    # fleet_summary.csv written by the sweep, as `python -m amps.results fleet` writes it.
    written = (fleet_sweep / "fleet_summary.csv").read_text(encoding="utf-8")
    assert written.splitlines()[0] == ",".join(fleet_summary_fields())
    by_point = {named(r["point"]): r for r in read_csv(fleet_sweep / "fleet_summary.csv")}
    assert by_point["busy"]["fleets"] == "1" and by_point["busy"]["idle_share_mean"] != ""
    assert by_point["alone"]["idle_share_mean"] == ""
    command = subprocess.run(
        [sys.executable, "-m", "amps.results", "fleet", str(fleet_sweep)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert command.returncode == 0 and command.stdout == written


@pytest.mark.e2e
def test_a_sweep_of_fleets_report_puts_each_robot_against_itself_alone(
    fleet_sweep: Path,
) -> None:
    build_report(fleet_sweep)
    text = (fleet_sweep / "report.md").read_text(encoding="utf-8")
    assert "## A teacher's limited time: many robots, one teacher" in text
    assert "alone (reference: no shared teacher)" in text
    assert "## Each robot of a fleet against itself taught alone" in text
    numbers = json.loads((fleet_sweep / "report.json").read_text(encoding="utf-8"))["fleet"]
    reference, busy = numbers["groups"]
    assert reference["group"] == "alone" and reference["reference"] is True
    assert busy["group"] == "busy" and busy["auc_ratio"] == pytest.approx(
        busy["auc_mean"][0] / reference["auc_mean"][0]
    )
    robots = {(r["group"], r["seed"]): r for r in numbers_robots(fleet_sweep)}
    assert len(numbers["alone"]) == 3
    for pair in numbers["alone"]:
        assert pair["auc"] == pytest.approx(robots[("busy", pair["seed"])]["auc"], abs=1e-4)
        assert pair["alone_auc"] == pytest.approx(robots[("alone", pair["seed"])]["auc"], abs=1e-4)
        assert pair["ratio"] == pytest.approx(pair["auc"] / pair["alone_auc"])
    assert (fleet_sweep / "figures" / "fleet_alone.png").stat().st_size > 1000


def named(point: str) -> str:
    """A point's name, from its title in the sweep's tables ("busy answer_actions=10 ...")."""
    return point.split()[0]


def numbers_robots(sweep: Path) -> list[dict[str, object]]:
    """results.csv's robots, by point and seed (their AUC as the sweep measured it)."""
    return [
        {"group": named(r["point"]), "seed": int(r["seed"]), "auc": float(r["auc"])}
        for r in read_csv(sweep / "results.csv")
    ]


def test_a_sweep_without_fleets_gets_the_summary_of_before(tmp_path: Path) -> None:
    path = write_sweep(tmp_path, '[sweep]\nid = "plain"\nstudy = "base.toml"\nseeds = 2\n'
                       '[[sweep.points]]\ncondition = "q_learning"\n')  # fmt: skip
    sweep = load_sweep(path)
    (point,) = sweep.points
    rows = [
        {"study": point.base, "point": point.title, "robot": f"r{i}", "auc": 0.5, "labels": 0,
         "run_dir": "points/p/runs/x/1"}
        for i in range(2)
    ]  # fmt: skip
    table = write_summaries(sweep, tmp_path, rows)
    assert sweep_fleet_columns(tmp_path, rows, table) == []
    with (tmp_path / "sweep_summary.csv").open(encoding="utf-8", newline="") as f:
        assert next(csv.reader(f)) == summary_fields(sweep)
    assert not (tmp_path / "fleet_summary.csv").exists()
    assert not any(key.startswith("fleet_") for key in table[0])


def test_the_fleet_command_says_a_bad_folder_in_one_line(tmp_path: Path) -> None:
    for args in (["fleet", str(tmp_path / "none")], ["fleet"]):
        done = subprocess.run(
            [sys.executable, "-m", "amps.results", *args],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert done.returncode == 2 and "Traceback" not in done.stderr
        assert len(done.stderr.strip().splitlines()) == 1
