"""`amps report`: built from a small recorded study, its numbers checked against the store; sweeps;
clear errors for damaged stores."""

from __future__ import annotations

import base64
import json
import math
import shutil
import sqlite3
import subprocess
import sys
from collections import defaultdict
from html.parser import HTMLParser
from pathlib import Path

import pytest

from amps.inprocess import Engine, StoreWriter
from amps.measures import measure_robot, pareto_front
from amps.report import (
    HEADLINE,
    Report,
    RunData,
    build_report,
    data_uri,
    subtract,
    teacher_time,
    union_length,
)
from amps.results import SUMMARY_FIELDS, summary_row, write_csv
from amps.stats import bootstrap_ci, paired_test
from amps.sweep import (
    Outcome,
    load_sweep,
    result_fields,
    result_rows,
    settle_point,
    summarise,
    summary_fields,
    write_point,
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
from services.recorder.store import STORE_NAME, Store, record_of
from tests.conftest import BusFactory
from tests.helpers import write_sweep
from tests.test_integration import robot, run_robots, start_oracle
from tests.test_recorder import step

ROOT = Path(__file__).resolve().parents[1]


def record_study(make_bus: BusFactory, run_dir: Path) -> None:
    """Two policy-shaping and two Q-learning robots with the oracle, recorded; plus an attention
    request and a model report published by hand (no service makes them yet)."""
    from tests.helpers import wait_until
    from tests.test_recorder import stored, wait_recorded

    path = run_dir / "store.sqlite"
    recorder = Recorder(make_bus("recorder", "recorder"), RecorderConfig(path))
    recorder.start()
    stop, thread = start_oracle(make_bus, TeacherSpec(consistency=1.0))
    side = make_bus("test", "side")

    def recorded(what: str, sql: str) -> None:
        wait_until(lambda: recorder.flush(5) and stored(path, sql), what)

    try:
        wait_recorded(side)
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
        # each stored before the next is sent: requested, granted, released, in that order
        mine = f"SELECT * FROM requests WHERE request_id = '{request.request_id}'"
        recorded("the attention request", mine)
        grant = AttentionGrant(request_id=request.request_id, robot="ps-0", teacher="oracle")
        side.publish(side.keys.grant("oracle", "ps-0"), grant)
        recorded("its grant", mine + " AND granted_at IS NOT NULL")
        release = AttentionRelease(
            request_id=request.request_id, robot="ps-0", by="oracle", reason="done"
        )
        side.publish(side.keys.attention_release("ps-0"), release)
        recorded("its release", mine + " AND released_at IS NOT NULL")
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
        recorded("the model report", "SELECT 1 FROM model_reports")
        recorded("the predictions", "SELECT 1 FROM messages WHERE type = 'trainer.predictions'")
        recorded(
            "every robot's teacher policy",
            "SELECT 1 FROM teacher_policies GROUP BY 1 HAVING count(*) >= 4",
        )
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
    for png in ("learning_curves", "effort_performance", "timeline", "model"):
        assert (run_dir / "figures" / f"{png}.png").stat().st_size > 1000
        assert (run_dir / "figures" / f"{png}.pdf").stat().st_size > 1000
        assert data_uri(run_dir / "figures" / f"{png}.png") in page  # embedded, not linked
    # The oracle's time does not apply: no figure of it, its labels and grants instead.
    assert not (run_dir / "figures" / "teacher_time.png").exists()
    assert "says nothing of it" in (run_dir / "report.md").read_text()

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
    assert oracle["granted"] == 1 and oracle["oracle"]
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


# ------------------------------------------------------------------------------------------
# A sweep folder, as `amps sweep` leaves it, of points run by the in-process engine.
# ------------------------------------------------------------------------------------------

SWEEP = """
[sweep]
id = "tiny"
description = "Q-learning and policy shaping against AMPS on the cautious grid"
study = "base.toml"
seeds = 3
[[sweep.points]]
condition = "q_learning"
[[sweep.points]]
condition = "policy_shaping"
[[sweep.points]]
condition = "amps"
"""


def write_swept(folder: Path) -> Path:
    """The output folder of the sweep SWEEP (three points, three seeds each, 5 episodes), as
    `amps sweep` writes it (amps/sweep.py's own functions): each point's study and point.json,
    its run folder with study.json, store and summary.csv, its done marker; results.csv,
    sweep_summary.csv and the sweep file. Each point is run by the in-process engine, as
    `amps run --engine inprocess` runs it. Plus a stale run of a point, not in the results."""
    sweep = load_sweep(write_sweep(folder, SWEEP, episodes=5))
    out = folder / "out"
    out.mkdir()
    (out / "sweep.toml").write_text(sweep.path.read_text(encoding="utf-8"), encoding="utf-8")
    outcomes = {}
    for point in sweep.points:
        point_dir = out / "points" / point.folder
        write_point(point_dir, sweep, point)
        run_dir = point_dir / "runs" / point.spec.study.id / "20260101-120000"
        run_dir.mkdir(parents=True)
        (run_dir / "study.json").write_text(point.spec.model_dump_json(indent=2), "utf-8")
        writer = StoreWriter(run_dir / STORE_NAME, point.spec.study.id)
        engine = Engine(point.spec, writer)
        heard: dict[str, list[EpisodeSummary]] = defaultdict(list)
        try:
            for run in point.spec.robot_runs():
                engine.run_robot(run, heard[run.robot].append)
        finally:
            writer.close()
        rows = [summary_row(measure_robot(eps, engine.policies[r])) for r, eps in heard.items()]
        write_csv(run_dir / "summary.csv", SUMMARY_FIELDS, rows)
        settle_point(point_dir, out, set(), 0)
        outcomes[point.digest] = Outcome(point, "done", run_dir)
    rows = result_rows(sweep, outcomes, out)
    write_csv(out / "results.csv", result_fields(sweep), rows)
    write_csv(out / "sweep_summary.csv", summary_fields(sweep), summarise(sweep, rows))
    stale = next(out.glob("points/*/runs/*/*"))
    shutil.copytree(stale, stale.parent / "20250101-000000")
    return out


@pytest.fixture(scope="module")
def swept(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_swept(tmp_path_factory.mktemp("sweep"))


@pytest.fixture(scope="module")
def sweep_report(swept: Path) -> Report:
    return build_report(swept)


def test_a_sweeps_report_is_titled_by_its_sweep_and_shows_its_figures(
    swept: Path, sweep_report: Report
) -> None:
    text = (swept / "report.md").read_text(encoding="utf-8")
    assert sweep_report.title == "Sweep report: tiny"
    assert text.startswith("# Sweep report: tiny\n")
    assert "Q-learning and policy shaping against AMPS on the cautious grid" in text
    assert 'condition = "amps"' in text  # the sweep file itself, as run
    for name in ("sweep", "fronts"):
        assert (swept / "figures" / f"{name}.png").stat().st_size > 1000
        assert (swept / "figures" / f"{name}.pdf").stat().st_size > 1000
    assert "## The sweep: AUC against labels" in text and "## The sweep's fronts" in text
    # The stale run of a point is not one of the sweep's results: left out, and said so.
    numbers = json.loads((swept / "report.json").read_text(encoding="utf-8"))
    (stale,) = numbers["left_out"]
    assert stale.endswith(f"20250101-000000/{STORE_NAME}") and "Left out: 1 store" in text
    assert len(sweep_report.robots) == 9
    assert {r.seed for r in sweep_report.robots} == {0, 1, 2}
    # Every figure also as PDF, for a paper.
    pngs = [f for f in sweep_report.files if f.suffix == ".png"]
    assert pngs and all(f.with_suffix(".pdf").stat().st_size > 1000 for f in pngs)
    # An oracle taught: the teacher's time does not apply, and no figure of zeros is drawn.
    assert not (swept / "figures" / "teacher_time.png").exists()
    assert "says nothing of it" in text
    # The Q-learning robots had no label nor request: no empty timeline of their run.
    assert "No timeline of 1 run with no label and no request" in text


class Sources(HTMLParser):
    """Every attribute of a page that could point at another file, and the tags that load one."""

    def __init__(self) -> None:
        super().__init__()
        self.images: list[str] = []
        self.links: list[tuple[str, str, str]] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        for name, value in attrs:
            if tag == "img" and name == "src":
                self.images.append(value or "")
            elif name in ("src", "href", "srcset", "data", "poster", "xlink:href"):
                self.links.append((tag, name, value or ""))
        if tag in ("link", "script", "iframe", "object", "embed"):
            self.links.append((tag, "", ""))


def test_the_html_report_is_one_file_with_its_figures_embedded(
    swept: Path, sweep_report: Report
) -> None:
    page = (swept / "report.html").read_text(encoding="utf-8")
    sources = Sources()
    sources.feed(page)
    assert sources.links == []
    pngs = [f for f in sweep_report.files if f.suffix == ".png"]
    assert len(sources.images) == len(pngs) >= 6
    for src, png in zip(sources.images, pngs, strict=True):
        head, _, data = src.partition(",")
        assert head == "data:image/png;base64"
        assert base64.b64decode(data) == png.read_bytes()
    assert "url(" not in page and "figures/" not in page.replace("<code>figures/", "")


def test_the_reports_confidence_intervals_are_the_bootstrap_of_its_robots(
    swept: Path, sweep_report: Report
) -> None:
    text = (swept / "report.md").read_text(encoding="utf-8")
    for row in sweep_report.conditions:
        robots = [r for r in sweep_report.robots if r.group == row["condition"]]
        assert len(robots) == row["robots"] == 3
        for measure, _ in HEADLINE:
            values = [r.value(measure) for r in robots]
            ci = row[f"{measure}_ci"]
            assert ci == bootstrap_ci([float(v) for v in values if v is not None])
            assert ci[0] <= row[measure][0] <= ci[1]
        auc, (lo, hi) = row["auc"][0], row["auc_ci"]
        assert f"| {row['condition']} | 3 | {auc:.3f} [{lo:.3f}, {hi:.3f}] |" in text
    assert "bootstrap 95% confidence interval" in text


def test_the_report_tests_each_condition_against_amps_by_seed(
    swept: Path, sweep_report: Report
) -> None:
    assert sweep_report.reference == "amps"
    tested = {c.group: c for c in sweep_report.comparisons}
    assert set(tested) == {"q_learning", "policy_shaping"}
    by_seed = {(r.condition, r.seed): r for r in sweep_report.robots}
    for group, comparison in tested.items():
        assert comparison.reference == "amps" and comparison.seeds == [0, 1, 2]
        for measure, _ in HEADLINE:
            x = [by_seed[(group, s)].value(measure) for s in (0, 1, 2)]
            y = [by_seed[("amps", s)].value(measure) for s in (0, 1, 2)]
            assert None not in x + y  # every robot has a teacher policy, so an AUC
            expected = paired_test([float(v or 0) for v in x], [float(v or 0) for v in y])
            assert comparison.tests[measure] == expected
    text = (swept / "report.md").read_text(encoding="utf-8")
    assert "paired sign-flip permutation test" in text and "the same seed" in text
    q_auc = tested["q_learning"].tests["auc"]
    assert q_auc is not None
    assert f"| q_learning | amps | AUC | 3 | {q_auc.mean_difference:+.3f}" in text


def test_with_no_teacher_policy_the_report_shows_no_auc_and_says_so(
    swept: Path, tmp_path: Path
) -> None:
    """A study a person taught stores no teacher policy: the AUC column says n/a (never a raw
    return under its heading), and a line in bold says why; the teacher's time is shown."""
    (run,) = swept.glob("points/*policy_shaping*/runs/*/20260101-120000")
    taught = tmp_path / "taught"
    taught.mkdir()
    shutil.copy(run / STORE_NAME, taught / STORE_NAME)
    study = json.loads((run / "study.json").read_text(encoding="utf-8"))
    study["teacher"]["kind"] = "human"
    (taught / "study.json").write_text(json.dumps(study), encoding="utf-8")
    con = sqlite3.connect(taught / STORE_NAME)
    with con:
        con.execute("DELETE FROM messages WHERE type = 'teacher.policy'")
    con.close()
    report = build_report(taught)
    text = (taught / "report.md").read_text(encoding="utf-8")
    assert "**No AUC: no teacher policy is stored for any robot**" in text
    (row,) = report.conditions
    assert row["auc"] is None and row["auc_ci"] is None and row["robots_with_auc"] == 0
    tables = [block for block in text.split("\n\n") if block.startswith("| condition |")]
    for table in tables:
        lines = [[c.strip() for c in line.strip("|").split("|")] for line in table.splitlines()]
        header, rows = lines[0], lines[2:]
        for column, name in enumerate(header):
            if "AUC" in name:
                assert all(cells[column] == "n/a" for cells in rows), name
            if name == "mean return":  # the raw return has a column of its own
                assert (
                    rows[0][column] == f"{row['mean_return'][0]:.2f} ± {row['mean_return'][1]:.2f}"
                )
    assert (taught / "figures" / "teacher_time.png").exists()  # a person's time counts
    assert "higher mean raw return" in text
