"""A teacher's limited time (`[teacher] answer_actions`): one oracle shared by many robots,
serving one at a time from a queue by an allocation policy, in the fleet's action clock
(services/oracle/fleet.py, amps/inprocess.py's LocalTeam): the queue's rules, the policies,
the settings' checks, a study that repeats exactly on a quiet and a loaded machine, a robot
alone that learns as with today's teacher, the fleet measures, and over the bus the oracle's
desk (`FleetDesk`) and the same study as in one process."""

from __future__ import annotations

import csv
import hashlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from amps.inprocess import Engine
from amps.launcher import run_study_file
from amps.measures import measure_fleet
from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    FeedbackLabel,
    FeedbackQuery,
    RobotClock,
)
from schemas.study import FleetMember, StudySpec, TeacherSpec, parse_study
from services.oracle.fleet import FleetDesk, FleetRecord, Item, SharedTeacher
from tests.helpers import own_study_id
from tests.test_engines import busy_cores, per_robot, run_three_ways


def item(robot: str, arrival: int, confidence: float = 0.5, order: int = 0) -> Item:
    return Item(robot, "request", arrival, confidence, order, f"{robot}-{arrival}")


def teacher(allocation: str = "arrival", expire: int = 100, answer: int = 5) -> SharedTeacher:
    spec = TeacherSpec(answer_actions=answer, allocation=allocation, expire_actions=expire)  # type: ignore[arg-type]
    return SharedTeacher(spec)


# -- the queue's rules -------------------------------------------------------------------------


def test_the_teacher_decides_only_once_no_robot_can_still_ask_before() -> None:
    t = teacher()
    t.arrive(item("a", 10))
    assert t.settle(earliest_other=10, clock_of_serving=None) == [], "b, at 10, may still ask"
    decided = t.settle(earliest_other=11, clock_of_serving=None)
    assert [(i.robot, i.outcome, i.decided) for i in decided] == [("a", "granted", 10)]
    assert t.serving is decided[0]


def test_a_busy_teacher_serves_the_next_at_its_release_and_queued_requests_expire() -> None:
    t = teacher(expire=30)
    first = item("a", 0)
    t.arrive(first)
    t.settle(earliest_other=1, clock_of_serving=None)
    t.arrive(item("b", 5, order=1))
    t.arrive(item("c", 50, order=2))
    assert t.settle(earliest_other=100, clock_of_serving=20) == [], "in a's request until >= 20"
    expired = t.settle(earliest_other=100, clock_of_serving=40)
    assert [(i.robot, i.outcome, i.decided, i.wait) for i in expired] == [("b", "expired", 35, 30)]
    t.end(first, 45)
    assert t.busy == 45 and t.free_since == 45
    decided = t.settle(earliest_other=100, clock_of_serving=None)
    assert [(i.robot, i.decided) for i in decided] == [("c", 50)], "free from 45; c asks at 50"


def test_a_plain_query_holds_the_teacher_for_one_answer() -> None:
    t = teacher(answer=7)
    t.arrive(Item("a", "query", 3, 0.0, 0, "q"))
    t.arrive(item("b", 4, order=1))
    decided = t.settle(earliest_other=50, clock_of_serving=None)
    assert [(i.robot, i.decided, i.ended) for i in decided] == [("a", 3, 10)], "one at a time"
    assert t.labels == {"a": 1} and t.busy == 7
    assert t.settle(earliest_other=10, clock_of_serving=None) == [], "a, answered, may ask at 10"
    decided = t.settle(earliest_other=11, clock_of_serving=None)
    assert [(i.robot, i.decided, i.ended) for i in decided] == [("b", 10, None)]


@pytest.mark.parametrize(
    ("allocation", "first"),
    [("arrival", "a"), ("least_confident", "b"), ("longest_waiting", "c"), ("value", "c")],
)
def test_each_allocation_policy_picks_its_request(allocation: str, first: str) -> None:
    t = teacher(allocation)
    t.last_grant = {"a": 5, "b": 3}  # c never had the teacher
    t.labels = {"a": 10, "b": 40, "c": 0}
    t.sharers = {"a": 3, "b": 3, "c": 3}
    busy = item("z", 0, order=9)
    t.arrive(busy)
    t.settle(earliest_other=1, clock_of_serving=None)
    t.arrive(item("a", 1, confidence=0.5, order=0))  # first to ask
    t.arrive(item("b", 2, confidence=0.1, order=1))  # least sure, but many labels already
    t.arrive(item("c", 3, confidence=0.4, order=2))  # never served, no labels
    t.end(busy, 10)
    decided = t.settle(earliest_other=20, clock_of_serving=None)
    assert decided[0].robot == first


def test_the_settings_are_checked() -> None:
    with pytest.raises(ValueError, match=r"needs teacher\.answer_actions"):
        TeacherSpec(allocation="value")
    with pytest.raises(ValueError, match="oracle's"):
        TeacherSpec(kind="human", answer_actions=5)
    with pytest.raises(ValueError, match="outside program's"):
        TeacherSpec(kind="external", answer_actions=5)
    with pytest.raises(ValueError, match=r"expire_actions .* needs teacher\.answer_actions"):
        TeacherSpec(expire_actions=10)
    with pytest.raises(ValueError):
        TeacherSpec(answer_actions=-1)
    assert TeacherSpec().answer_actions is None, "None keeps today's teacher"
    assert TeacherSpec.model_validate(TeacherSpec().model_dump()) == TeacherSpec()


# -- studies -----------------------------------------------------------------------------------


def study(answer: int | None, robots: int = 3, episodes: int = 12, **teacher: Any) -> StudySpec:
    spec: dict[str, Any] = {
        "study": {"id": "teacher-time", "seed": 0, "episodes": episodes},
        "env": {"id": "amps/CautiousGrid-v0"},
        "teacher": {"kind": "oracle", "consistency": 0.9, **teacher},
        "trainer": {"scope": "teacher"},
        "robots": [{"condition": "active_amps", "count": robots}],
    }
    if answer is not None:
        spec["teacher"]["answer_actions"] = answer
    return parse_study(spec)


def episodes(spec: StudySpec) -> tuple[str, Engine]:
    """A digest of every robot's episodes (in the order run), and the engine."""
    rows: list[tuple[Any, ...]] = []
    engine = Engine(spec, lambda _key, _message: None)
    for run in spec.robot_runs():
        engine.run_robot(
            run,
            lambda s: rows.append(
                (s.robot, s.episode, s.return_, s.steps, s.queries, s.labels_positive)
            ),
        )
    rows.sort()
    return hashlib.sha256(repr(rows).encode()).hexdigest(), engine


def test_a_busy_teachers_study_repeats_on_a_quiet_and_a_loaded_machine() -> None:
    spec = study(10, allocation="least_confident", expire_actions=40)
    quiet, engine = episodes(spec)
    [(team, shared)] = engine.shared_teachers()
    outcomes = {i.outcome for i in shared.log}
    assert outcomes == {"granted", "expired"}, "the teacher is the bottleneck: some expire"
    assert all(i.wait is not None and 0 <= i.wait <= 40 for i in shared.log)
    assert shared.busy <= max(team.fleet(r) for r in team.robots)
    with busy_cores():
        loaded, _ = episodes(spec)
    assert loaded == quiet


def test_a_robot_alone_learns_as_with_todays_teacher() -> None:
    """Alone, the teacher is always free for it: only its clock (the waits) differs."""
    alone, engine = episodes(study(10, robots=1))
    today, _ = episodes(study(None, robots=1))
    assert alone == today
    [(_, shared)] = engine.shared_teachers()
    assert {i.outcome for i in shared.log} == {"granted"}
    assert all(i.wait == 0 for i in shared.log)


def test_without_answer_actions_nothing_is_shared() -> None:
    _, engine = episodes(study(None, robots=2, episodes=3))
    assert engine.shared_teachers() == [] and engine.fleet_records() == []


def test_the_fleet_measures() -> None:
    log = [
        {"outcome": "granted", "arrival": 0, "decided": 0, "answers": 3},
        {"outcome": "granted", "arrival": 10, "decided": 30, "answers": 2},
        {"outcome": "expired", "arrival": 12, "decided": 62, "answers": 0},
    ]
    m = measure_fleet(log, teacher_actions=50, fleet_actions=200, aucs=[0.9, 0.7])
    assert (m.requests, m.granted, m.expired, m.labels) == (3, 2, 1, 5)
    assert (m.wait_mean, m.wait_median, m.wait_max) == (10.0, 10.0, 20)
    assert m.idle_share == pytest.approx(0.75)
    assert m.auc_mean == pytest.approx(0.8)
    assert m.auc_per_label == pytest.approx(0.16)
    assert m.auc_per_kaction == pytest.approx(16.0)
    assert measure_fleet(log, 50, 200, [0.9, None]).auc_mean is None, "every robot or none"
    interrupted = [*log, {"outcome": "queued", "arrival": 70, "decided": None, "answers": 0}]
    m = measure_fleet(interrupted, teacher_actions=50, fleet_actions=200, aucs=[0.9, 0.7])
    assert (m.requests, m.granted, m.expired) == (4, 2, 1), "still queued: neither"


def test_a_run_writes_the_fleet_measures(tmp_path: Path) -> None:
    path = tmp_path / "busy.toml"
    path.write_text(
        "[study]\nid = 'teacher-time-run'\nepisodes = 4\n[env]\nid = 'amps/CautiousGrid-v0'\n"
        "[teacher]\nanswer_actions = 10\nallocation = 'value'\n[trainer]\nscope = 'teacher'\n"
        "[[robots]]\ncondition = 'active_amps'\ncount = 2\n",
        encoding="utf-8",
    )
    result = run_study_file(path, tmp_path / "runs", engine="inprocess", progress=False)
    with (result.run_dir / "fleet.csv").open() as f:
        [fleet] = list(csv.DictReader(f))
    with (result.run_dir / "requests.csv").open() as f:
        requests = list(csv.DictReader(f))
    assert fleet["robots"] == "2" and int(fleet["requests"]) == len(requests) > 0
    assert 0.0 <= float(fleet["idle_share"]) <= 1.0
    assert sum(int(r["answers"]) for r in requests) == int(fleet["labels"])


def test_each_robot_keeps_the_fleets_clock_as_the_team_does() -> None:
    """A robot's own fleet clock, taken from the times the teacher's answers, grants and
    releases carry (what it keeps over the bus), is the in-process team's."""
    spec = study(10, robots=3, episodes=6, expire_actions=20)
    _, engine = episodes(spec)
    [(team, _)] = engine.shared_teachers()
    assert {r: team.finished[r].fleet_time for r in team.robots} == {
        r: team.fleet(r) for r in team.robots
    }
    assert all(team.waited[r] > 0 for r in team.robots), "each robot waited for the teacher"


# -- over the bus: the oracle's desk ---------------------------------------------------------


def desk(answer: int = 5, expire: int = 20) -> FleetDesk:
    spec = TeacherSpec(answer_actions=answer, expire_actions=expire)
    members = [FleetMember(robot="a"), FleetMember(robot="b", start=30)]

    def label(query: FeedbackQuery) -> FeedbackLabel:
        return FeedbackLabel(
            query_id=query.query_id,
            robot=query.robot,
            teacher=spec.name,
            state=query.state,
            action=query.action,
            label=1,
        )

    return FleetDesk(spec, members, label)


def query(robot: str, at: int, request_id: str | None = None) -> FeedbackQuery:
    return FeedbackQuery(
        robot=robot,
        episode=0,
        step=0,
        total_steps=at,
        state=1,
        action=0,
        request_id=request_id,
        fleet_time=at,
    )


def request(robot: str, at: int) -> AttentionRequest:
    return AttentionRequest(
        robot=robot, n_states=1, confidence=0.2, total_steps=at, wait_s=1.0, fleet_time=at
    )


def test_the_desk_decides_once_every_robot_has_said_it_is_past_that_time() -> None:
    d = desk()
    d.clock["b"] = 0  # b as if it started with a
    assert d.on_request(request("a", 10)) == [], "b may still ask before 10"
    assert d.progress().progress == [10, 0], "a waits at 10; b has said nothing"
    assert d.on_clock(RobotClock(robot="b", fleet_time=10, total_steps=10)) == [], "b may at 10"
    [grant] = d.on_clock(RobotClock(robot="b", fleet_time=11, total_steps=11))
    assert isinstance(grant, AttentionGrant) and (grant.robot, grant.fleet_time) == ("a", 10)
    assert d.on_request(request("a", 10)) == [], "the request sent again: a is being served"


def test_the_desk_serves_a_request_its_answers_and_the_next_at_the_release() -> None:
    d = desk()
    d.on_clock(RobotClock(robot="b", fleet_time=31, total_steps=1))
    [grant] = d.on_request(request("a", 10))
    assert isinstance(grant, AttentionGrant) and grant.fleet_time == 10
    q = query("b", 32)
    assert d.on_query(q) == [], "the teacher is in a's request"
    [label] = d.on_query(query("a", 11, request_id=grant.request_id))
    assert isinstance(label, FeedbackLabel) and label.fleet_time == 16, "one answer: 5 actions"
    assert d.on_query(q) == [], "b's query, sent again while it waits, is not queued twice"
    assert d.progress().progress == [16, 32] and d.progress().labels == [1, 0]
    release = AttentionRelease(
        request_id=grant.request_id, robot="a", by="a", reason="done", fleet_time=40
    )
    assert d.on_release(release) == [], "a, at 40, may still ask at 40"
    [answered] = d.on_clock(RobotClock(robot="a", fleet_time=41, total_steps=41))
    assert isinstance(answered, FeedbackLabel) and answered.query_id == q.query_id
    assert answered.fleet_time == 45, "b's query granted at a's release (40), answered by 45"
    assert d.on_query(q) == [answered], "asked again once answered: the same answer"
    record = d.record()
    assert [(i.robot, i.kind, i.decided, i.ended) for i in record.items] == [
        ("a", "request", 10, 40),
        ("b", "query", 40, 45),
    ]
    assert FleetRecord.from_message(record.message()) == record


def test_a_release_sent_before_the_grant_came_does_not_end_it_before_it_began() -> None:
    t = teacher()
    first = item("a", 10)
    t.arrive(first)
    t.settle(earliest_other=50, clock_of_serving=None)
    t.end(first, 5)  # the robot gave up at 5 (its request's time) as the grant at 10 came
    assert (first.ended, t.busy) == (10, 0)


def test_the_desk_expires_what_waits_too_long_and_refuses_strangers() -> None:
    d = desk(expire=20)
    d.on_clock(RobotClock(robot="b", fleet_time=31, total_steps=1))
    [grant] = d.on_request(request("a", 10))
    assert d.on_request(request("b", 35)) == []
    [expired] = d.on_clock(RobotClock(robot="a", fleet_time=60, total_steps=50))
    assert isinstance(expired, AttentionRelease) and expired.reason == "expired"
    assert (expired.robot, expired.fleet_time) == ("b", 55)
    assert (
        d.on_release(
            AttentionRelease(
                request_id=grant.request_id, robot="a", by="a", reason="done", fleet_time=61
            )
        )
        == []
    )
    d.on_clock(RobotClock(robot="a", fleet_time=70, total_steps=60, done=True))
    assert d.progress().progress[0] is None, "a is done"
    with pytest.raises(ValueError, match="not one of the robots"):
        d.on_query(query("stranger", 5))


@pytest.mark.parametrize(
    "order",
    [
        ["b@20", "a?10", "b!30", "a?16"],
        ["b@20", "b!30", "a?10", "a?16"],
        ["a?10", "b@20", "b!30", "a?16"],
        ["a?10", "b@20", "a?16", "b!30"],
    ],
)
def test_what_the_desk_decides_does_not_depend_on_the_order_messages_reach_it(
    order: list[str],
) -> None:
    """b says it is at 20 and asks at 30; a asks at 10 and, once answered (at 15), at 16: in
    whatever order the robots' messages reach the oracle (each robot's own in order), a's
    second query is served before b's request, since a could ask before 30."""
    d = desk()
    d.clock["b"] = 0
    messages = {
        "b@20": lambda: d.on_clock(RobotClock(robot="b", fleet_time=20, total_steps=20)),
        "b!30": lambda: d.on_request(request("b", 30)),
        "a?10": lambda: d.on_query(query("a", 10)),
        "a?16": lambda: d.on_query(query("a", 16)),
    }
    for name in order:
        messages[name]()
    d.on_clock(RobotClock(robot="a", fleet_time=31, total_steps=31))
    assert [(i.robot, i.kind, i.arrival, i.decided) for i in d.record().items] == [
        ("a", "query", 10, 10),
        ("a", "query", 16, 16),
        ("b", "request", 30, 30),
    ]


def test_a_robot_that_gave_up_waiting_leaves_no_item_behind() -> None:
    """A robot that stopped waiting for its request (it waited longer than a repeatable run
    waits) releases it, or asks anew: the old item expires there, and the teacher never
    serves it."""
    d = desk()
    d.clock["b"] = 0
    first = request("a", 10)
    assert d.on_request(first) == []
    [gone] = d.on_release(
        AttentionRelease(
            request_id=first.request_id, robot="a", by="a", reason="expired", fleet_time=10
        )
    )
    assert isinstance(gone, AttentionRelease) and gone.request_id == first.request_id
    assert d.shared.queue == [] and "a" not in d.queued
    q = query("a", 12)
    assert d.on_query(q) == []
    [dropped] = d.on_query(query("a", 14))  # a gave up on its query at 12 too
    assert isinstance(dropped, FeedbackLabel) and dropped.query_id == q.query_id
    assert dropped.label is None and len(d.shared.queue) == 1
    [served] = d.on_clock(RobotClock(robot="b", fleet_time=15, total_steps=15))
    assert isinstance(served, FeedbackLabel) and served.label == 1
    # given up while the teacher is away: a query at a robot clock the schedule says away
    away = desk()
    away.spec = TeacherSpec(answer_actions=5, present_actions=20, away_actions=20)
    away.clock["b"] = 0
    assert away.on_query(query("a", 10)) == []
    [gone_too, unseen] = away.on_query(query("a", 25))
    assert isinstance(gone_too, FeedbackLabel) and gone_too.label is None
    assert unseen.fleet_time == 25 and not away.queued, "no item left behind"
    assert [(i.arrival, i.outcome) for i in d.record().items] == [
        (10, "expired"),
        (12, "expired"),
        (14, "granted"),
    ]


# -- over the bus: the same study -----------------------------------------------------------


@pytest.fixture
def study_id() -> Iterator[str]:
    yield from own_study_id("busy")


BUSY_STUDIES = {
    # one model for the teacher, an AMPS robot in the teacher's queue, a robot that starts late
    "team": "answer_actions = 5\nexpire_actions = 20\nallocation = 'value'\n"
    "[learner]\nvalues_every = 10\n[trainer]\nscope = 'teacher'\n"
    "[[robots]]\ncondition = 'active_amps'\ncount = 2\n[[robots]]\ncondition = 'amps'\n"
    "[[robots]]\ncondition = 'active_amps'\nid = 'late'\nstart_after_actions = 45\n",
    # a model per robot, and a policy-shaping robot's plain queries queued among the requests
    "robots": "answer_actions = 12\nexpire_actions = 15\nallocation = 'least_confident'\n"
    "[learner]\nvalues_every = 10\n[trainer]\nscope = 'robot'\n"
    "[[robots]]\ncondition = 'active_amps'\ncount = 3\n[[robots]]\ncondition = 'random_requests'\n"
    "[[robots]]\ncondition = 'policy_shaping'\n"
    "[[robots]]\ncondition = 'active_amps'\nid = 'late'\nstart_after_actions = 75\n",
}


@pytest.mark.e2e
@pytest.mark.parametrize("kind", sorted(BUSY_STUDIES))
def test_over_processes_a_busy_teacher_gives_the_same_study(
    tmp_path: Path, study_id: str, kind: str
) -> None:
    """In one process, over the bus, and over the bus on a loaded machine: the same episodes,
    labels and teacher's log."""
    path = tmp_path / "busy.toml"
    path.write_text(
        f"[study]\nid = '{study_id}'\nepisodes = {6 if kind == 'team' else 4}\nseed = 7\n"
        "[env]\nid = 'amps/CautiousGrid-v0'\n[teacher]\npolicy = 'cautious'\n" + BUSY_STUDIES[kind],
        encoding="utf-8",
    )

    inprocess, processes, loaded = run_three_ways(tmp_path, path, study_id, "--no-progress")
    files = ("episodes.csv", "labels.csv", "requests.csv")
    expected = {name: per_robot(inprocess / name) for name in files}
    fleet = (inprocess / "fleet.csv").read_text()
    assert len(expected["episodes.csv"]) == (4 if kind == "team" else 6)
    assert {row["outcome"] for rows in expected["requests.csv"].values() for row in rows} == {
        "granted",
        "expired",
    }, "the teacher is the bottleneck"
    for other in (processes, loaded):
        for name in files:
            assert per_robot(other / name) == expected[name], (other, name)
        assert (other / "fleet.csv").read_text() == fleet, other


def test_a_sweeps_fleet_summary_is_over_its_fleets(tmp_path: Path) -> None:
    fields = ["study", "point", "robot", "auc", "labels", "run_dir"]
    rows = [
        ["s0", "busy", "r0", "0.9", "10", "points/a/run"],
        ["s0", "busy", "r1", "0.7", "20", "points/a/run"],
        ["s1", "busy", "r0", "1.0", "5", "points/b/run"],
        ["s1", "busy", "r1", "1.0", "5", "points/b/run"],
        ["s0", "alone", "r0", "1.0", "50", "points/c/run"],
    ]
    with (tmp_path / "results.csv").open("w", newline="") as f:
        csv.writer(f).writerows([fields, *rows])
    for run, expired in (("a", 1), ("b", 3)):
        folder = tmp_path / "points" / run / "run"
        folder.mkdir(parents=True)
        (folder / "fleet.csv").write_text(
            f"requests,expired,wait_mean,idle_share\n4,{expired},10,0.5\n", encoding="utf-8"
        )
    from amps.results import fleet_summary

    by_point = {row["point"]: row for row in fleet_summary(tmp_path)}
    busy, alone = by_point["busy"], by_point["alone"]
    assert busy["fleets"] == 2 and busy["fleet_labels_mean"] == 20.0
    assert busy["auc_mean_mean"] == pytest.approx(0.9) and busy["auc_min_mean"] == 0.85
    assert busy["expired_share_mean"] == 0.5 and busy["wait_mean_mean"] == 10.0
    assert alone["fleet_labels_mean"] == 50.0 and alone["wait_mean_mean"] == ""


def test_the_trainer_waits_for_the_teachers_word_and_every_label_it_gave() -> None:
    """One model per teacher of limited time: robot a's view after its snapshot at fleet time
    50 waits until the teacher says b can next receive a label at 50 or later, and until the
    trainer has every label the teacher said it gave b."""
    from schemas.messages import FleetProgress
    from schemas.study import TrainerSpec
    from services.trainer.service import Trainer

    trainer = Trainer(None, TrainerSpec(scope="teacher"), 0.9, "oracle", [["a", "b"]], True, True)  # type: ignore[arg-type]
    [pool] = trainer.pools

    def said(b_progress: int | None, b_labels: int) -> bool:
        trainer.on_fleet(
            FleetProgress(
                teacher="oracle", robots=["a", "b"], progress=[50, b_progress], labels=[0, b_labels]
            ),
            "",
        )
        return trainer._fleet_ready("a", pool, 50)

    assert not trainer._fleet_ready("a", pool, 50), "the teacher has said nothing of b"
    assert not said(49, 0), "b can still be given a label before 50"
    assert said(50, 0)
    assert not said(60, 1), "b was given a label this trainer does not have"
    trainer.fleet_received["b"] = 1
    assert said(60, 1) and said(None, 1), "b done: all its labels are in"
    pool.finish("b")
    assert trainer._fleet_ready("a", pool, 10**6)


def test_in_a_fleet_the_trainer_refuses_what_the_fleets_clock_does_not_place() -> None:
    """A snapshot or a label without the fleet's clock cannot be placed on it: refused with
    the reason (a robot of an older protocol, or one that does not keep the clock)."""
    from schemas import Keys
    from schemas.messages import FeatureTable, ValueSnapshot
    from schemas.study import TrainerSpec
    from services.trainer.service import Trainer

    class Rejections:
        def __init__(self) -> None:
            self.reasons: list[str] = []

        def reject(self, _key: str, reason: str) -> None:
            self.reasons.append(reason)

    bus, keys = Rejections(), Keys("fleet-stamps")
    trainer = Trainer(bus, TrainerSpec(scope="teacher"), 0.9, "oracle", [["a", "b"]], True, True)  # type: ignore[arg-type]
    table = FeatureTable(robot="a", n_actions=2, feature_names=["x"], features=[[0.0], [1.0]])
    trainer.on_features(table, keys.features("a"))

    def snapshot(at: int | None) -> ValueSnapshot:
        return ValueSnapshot(
            robot="a", seq=1, total_steps=10, values=[0.0, 0.0], known_states=[0], fleet_time=at
        )

    def label(at: int | None) -> FeedbackLabel:
        return FeedbackLabel(robot="a", teacher="oracle", state=0, action=1, label=1, fleet_time=at)

    trainer.on_values(snapshot(None), keys.values("a"))
    trainer.on_label(label(None), keys.label("oracle", "a"))
    assert len(bus.reasons) == 2 and all("fleet's clock" in r for r in bus.reasons)
    trainer.on_values(snapshot(12), keys.values("a"))
    trainer.on_label(label(15), keys.label("oracle", "a"))
    assert len(bus.reasons) == 2 and trainer.fleet_received == {"a": 1}
    assert trainer.robots["a"].snapshot_at == 12
