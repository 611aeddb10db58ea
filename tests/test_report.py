"""`amps report`: built from a small recorded study, its numbers checked against the store; sweeps;
clear errors for damaged stores."""

from __future__ import annotations

import json
import math
import shutil
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from amps.measures import pareto_front
from amps.report import (
    RunData,
    build_report,
    subtract,
    teacher_time,
    union_length,
)
from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    EpisodeSummary,
    FeedbackPredictions,
    ModelReport,
    RejectedPayload,
)
from schemas.study import TeacherSpec
from services.recorder.service import Recorder, RecorderConfig
from services.recorder.store import Store, record_of
from tests.conftest import BusFactory
from tests.test_integration import robot, run_robots, start_oracle
from tests.test_recorder import step

ROOT = Path(__file__).resolve().parents[1]


def record_study(make_bus: BusFactory, run_dir: Path) -> None:
    """Two policy-shaping and two Q-learning robots with the oracle, recorded; plus an attention
    request and a model report published by hand (no service makes them yet)."""
    recorder = Recorder(make_bus("recorder", "recorder"), RecorderConfig(run_dir / "store.sqlite"))
    recorder.start()
    time.sleep(0.2)
    stop, thread = start_oracle(make_bus, TeacherSpec(consistency=1.0))
    side = make_bus("test", "side")
    try:
        runs = [
            robot("ps-0", seed=1, episodes=6),
            robot("ps-1", seed=2, episodes=6),
            robot("q-0", condition="q_learning", seed=1, episodes=6),
            robot("q-1", condition="q_learning", seed=2, episodes=6),
        ]
        run_robots(make_bus, runs)
        request = AttentionRequest(
            robot="ps-0", n_states=2, confidence=0.2, total_steps=5, wait_s=2.0
        )
        side.publish(side.keys.attention_request("ps-0"), request)
        time.sleep(0.1)
        grant = AttentionGrant(request_id=request.request_id, robot="ps-0", teacher="oracle")
        side.publish(side.keys.grant("oracle", "ps-0"), grant)
        time.sleep(0.2)
        release = AttentionRelease(
            request_id=request.request_id, robot="ps-0", by="oracle", reason="done"
        )
        side.publish(side.keys.attention_release("ps-0"), release)
        report = ModelReport(
            robot="ps-0",
            trainer="trainer",
            labels_used=10,
            accuracy=0.75,
            brier=0.2,
            ece=0.1,
            confident_share=0.5,
            threshold=0.8,
            fit_ms=1.0,
        )
        side.publish(side.keys.model_report("trainer", "ps-0"), report)
        predictions = FeedbackPredictions(
            robot="ps-0",
            trainer="trainer",
            seq=0,
            values_seq=-1,
            labels_used=10,
            classifier="svm",
            p=[[0.6, 0.4, 0.5, 0.5]] * 64,
            kappa=[[0.5] * 4] * 64,
        )
        side.publish(side.keys.predictions("trainer", "ps-0"), predictions)
        deadline = time.monotonic() + 10
        while len(recorder.stats.policies) < 4 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
    finally:
        stop.set()
        thread.join(5)
        recorder.stop()


@pytest.mark.zenoh
def test_report_of_a_recorded_study_matches_its_store(
    make_bus: BusFactory, sim_service: object, tmp_path: Path
) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    record_study(make_bus, run_dir)
    report = build_report(run_dir)
    for name in ("report.md", "report.html", "report.json"):
        assert (run_dir / name).stat().st_size > 0
    page = (run_dir / "report.html").read_text()
    for png in ("learning_curves", "effort_performance", "timeline", "teacher_time", "model"):
        assert (run_dir / "figures" / f"{png}.png").stat().st_size > 1000
        assert f'src="figures/{png}.png"' in page

    with Store.open_readonly(run_dir / "store.sqlite") as store:
        for r in report.robots:
            (row,) = store.rows(
                "SELECT sum(labels_positive + labels_negative) AS n FROM episodes WHERE robot = ?",
                (r.robot,),
            )
            assert r.labels == row["n"]  # labels the robot received, from its summaries
            (row,) = store.rows(
                "SELECT count(*) AS n FROM labels WHERE robot = ? AND label IS NOT NULL",
                (r.robot,),
            )
            assert r.measures.labels_given == row["n"]
            returns = [
                e["return"]
                for e in store.rows(
                    "SELECT return FROM episodes WHERE robot = ? ORDER BY episode", (r.robot,)
                )
            ]
            assert r.returns == returns and len(returns) == 6
            assert r.final_return == pytest.approx(returns[-1])  # 10% of 6 episodes: the last
            (policy,) = store.rows(
                "SELECT expected_return AS hi, random_return AS lo FROM teacher_policies "
                "WHERE robot = ?",
                (r.robot,),
            )
            assert r.normalised
            normalised = [(x - policy["lo"]) / (policy["hi"] - policy["lo"]) for x in returns]
            assert r.auc == pytest.approx(sum(normalised) / len(normalised))
        steps = store.rows("SELECT count(*) AS n FROM steps")[0]["n"]
        episode_steps = store.rows("SELECT sum(steps) AS n FROM episodes")[0]["n"]
        requests = store.rows("SELECT * FROM requests")
    # Step events are telemetry (congestion control DROP: one may be dropped on a loaded
    # machine, and the report says how many); the episodes, labels and requests above must
    # all be there.
    assert 0.9 * episode_steps <= steps <= episode_steps
    dropped = f"{episode_steps - steps} of the robots' {episode_steps} step events"
    assert (dropped in (run_dir / "report.md").read_text()) == (steps < episode_steps)
    lossy = tmp_path / "lossy"
    lossy.mkdir()
    shutil.copy(run_dir / "store.sqlite", lossy / "store.sqlite")
    con = sqlite3.connect(lossy / "store.sqlite")
    with con:
        con.execute(
            "DELETE FROM messages WHERE seq IN "
            "(SELECT seq FROM messages WHERE type = 'robot.step' LIMIT 5)"
        )
    con.close()
    build_report(lossy)
    assert f"{episode_steps - steps + 5} of the robots'" in (lossy / "report.md").read_text()
    by_condition = {row["condition"]: row for row in report.conditions}
    assert set(by_condition) == {"policy_shaping", "q_learning"}
    ps = [r for r in report.robots if r.condition == "policy_shaping"]
    mean_labels, _ = by_condition["policy_shaping"]["labels"]
    assert mean_labels == pytest.approx(sum(r.labels for r in ps) / 2)
    assert by_condition["q_learning"]["labels"] == (0.0, 0.0)
    (oracle,) = report.teachers
    (req,) = requests  # granted by whoever answered first (the oracle may grant too): once
    assert oracle["granted"] == 1
    assert oracle["attending_s"] == pytest.approx(req["released_at"] - req["granted_at"])
    assert oracle["waiting_s"] == pytest.approx(req["granted_at"] - req["requested_at"])
    assert oracle["labels"] == sum(r.measures.labels_given or 0 for r in ps)
    numbers = json.loads((run_dir / "report.json").read_text())
    assert numbers["conditions"][0]["robots"] == 2

    # A sweep: two copies of the run in a folder tree; the report aggregates both.
    sweep = tmp_path / "sweep"
    for name in ("a/1", "b/1"):
        (sweep / name).mkdir(parents=True)
        shutil.copy(run_dir / "store.sqlite", sweep / name / "store.sqlite")
    swept = build_report(sweep)
    assert {row["condition"]: row["robots"] for row in swept.conditions} == {
        "policy_shaping": 4,
        "q_learning": 4,
    }
    assert {r.run for r in swept.robots} == {"a/1", "b/1"}
    assert (sweep / "figures" / "timeline-a-1.png").exists()


def amps_report(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "amps.report", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_the_report_says_loudly_that_messages_were_refused(tmp_path: Path) -> None:
    run = tmp_path / "run"
    summary = EpisodeSummary(
        robot="r0", condition="q_learning", episode=0, episodes_total=1, return_=1.0, steps=3,
        total_steps=3, hazards=0, terminated=True, queries=0, labels_positive=0,
        labels_negative=0, model_labels=0, attention_requests=0, wall_time_s=0.1,
    )  # fmt: skip
    refusal = RejectedPayload(
        service="learner/r0",
        key="amps/t/teacher/x/robot/r0/label",
        reason="unknown teacher x",
        rejected_total=1,
    )
    with Store.create_or_append(run / "store.sqlite", study="t") as store:
        store.append(
            record_of(key, m, m.model_dump_json(by_alias=True), 1.0)
            for key, m in [("amps/t/robot/r0/episode", summary), ("amps/t/errors/r0", refusal)]
        )
    build_report(run)
    text = (run / "report.md").read_text()
    assert "1 message(s) were refused" in text and "unknown teacher x" in text


def test_a_damaged_store_gets_a_one_line_error(tmp_path: Path) -> None:
    good = tmp_path / "good" / "store.sqlite"
    with Store.create_or_append(good, study="t") as store:
        store.append(record_of("k", step(i), step(i).model_dump_json(), 1.0) for i in range(3000))
    cases = {
        "truncated": good.read_bytes()[: good.stat().st_size // 2],
        "garbage": b"\x00\x01garbage" * 1000,
        "empty": b"",
    }
    for name, data in cases.items():
        folder = tmp_path / name
        folder.mkdir()
        (folder / "store.sqlite").write_bytes(data)
        result = amps_report(str(folder))
        assert result.returncode == 2, (name, result.stderr)
        assert "Traceback" not in result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), (name, result.stderr)
    assert "damaged" in amps_report(str(tmp_path / "truncated")).stderr
    nothing = tmp_path / "nothing"
    nothing.mkdir()
    result = amps_report(str(nothing))
    assert result.returncode == 2 and "no study store" in result.stderr


def test_pareto_front_and_interval_arithmetic() -> None:
    points = [(0.0, 0.1), (10.0, 0.5), (5.0, 0.5), (20.0, 0.4), (30.0, 0.9)]
    assert pareto_front(points) == [0, 2, 4]
    assert union_length([(0, 2), (1, 3), (5, 6)]) == 4
    assert subtract([(0, 10)], [(2, 3), (5, 7)]) == [(0, 2), (3, 5), (7, 10)]


def test_teacher_time_splits_the_span() -> None:
    def req(robot: str, at: float, granted: float | None, released: float) -> dict[str, object]:
        return {
            "robot": robot,
            "requested_at": at,
            "granted_at": granted,
            "released_at": released,
            "teacher": "t" if granted is not None else None,
        }

    run = RunData(
        name="r",
        path=Path("x"),
        study="s",
        counts={},
        sessions=1,
        episodes=[],
        greedy={},
        policies={},
        labels=[{"teacher": "t", "label": 1, "robot": "a"}],
        queries=[],
        requests=[req("a", 10, 12, 15), req("b", 11, 15, 16), req("c", 20, None, 22)],
        reports=[],
        predictions={},
        teacher_status=[],
        start=0.0,
        end=100.0,
    )
    (row,) = teacher_time(run)
    assert row["attending_s"] == 4  # 12..15 and 15..16
    assert row["waiting_s"] == 4  # 10..12 and 20..22
    assert row["free_s"] == 92 and row["granted"] == 2 and row["labels"] == 1
    assert math.isclose(row["span_s"], 100)


def test_recorder_module_has_no_zenoh_in_its_store() -> None:
    code = "import sys, services.recorder.store; print('zenoh' in sys.modules)"
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "False"
