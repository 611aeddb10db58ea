"""`[trainer] scope = "teacher"`: one feedback model learns from the labels a teacher gives all
its robots on a task, by a rule that does not depend on timing (services/trainer/shared.py):
the pool's rule, the trainer service sharing labels, a robot that comes late, the waits of a
synchronised team, scope "robot" unchanged, and a study that repeats, in one process and over
processes, on a quiet machine and a loaded one."""

from __future__ import annotations

import _thread
import signal
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from amps.inprocess import Engine
from schemas.messages import (
    EpisodeSummary,
    ErrorReply,
    FeedbackLabel,
    FeedbackPredictions,
    LabelsReply,
    LabelsRequest,
    RobotStatus,
    TeacherPolicyRequest,
    TeacherStatus,
    ValueSnapshot,
)
from schemas.study import StudyFileError, StudySpec, TrainerSpec, parse_study
from services.trainer.model import Label
from services.trainer.service import Trainer
from services.trainer.shared import TeacherPool
from tests.conftest import BusFactory
from tests.helpers import WAIT_S, own_study_id, wait_subscribed
from tests.test_engines import per_robot, run_three_ways
from tests.test_trainer_service import (
    APPROVED,
    LABELLED,
    N_ACTIONS,
    FakeLearner,
    as_arrays,
    label,
    rule_labels,
    values_seq_is,
)

SHARED = TrainerSpec(scope="teacher")


def lab(state: int) -> Label:
    return Label(state, 0, 0.0, 1)


# -- the pool's rule ---------------------------------------------------------------------------


def test_the_pool_takes_others_labels_at_snapshots_only() -> None:
    pool = TeacherPool(("a", "b"), synchronised=True)
    pool.join("a")
    pool.join("b")
    pool.add("b", lab(1))  # b's interval 0
    pool.add("a", lab(2))
    assert pool.ready("a", 0)
    assert pool.take("a", 0) == [lab(2)], "before a's first snapshot: its own labels only"
    pool.at_snapshot("a", 1)
    assert not pool.ready("a", 1), "a waits for b's first snapshot"
    pool.at_snapshot("b", 1)
    pool.add("b", lab(3))  # b's interval 1: not a's until a's second snapshot
    assert pool.ready("a", 1)
    assert pool.take("a", 1) == [lab(1)]
    assert pool.own("a") == 1
    pool.at_snapshot("a", 2)
    assert not pool.ready("a", 2)
    pool.finish("b")  # a robot that is done holds nobody back
    assert pool.ready("a", 2) and pool.ready("a", 50)
    assert pool.take("a", 2) == [lab(3)]
    # b's view takes a's labels in the same way, whatever happened since
    assert pool.take("b", 1) == [lab(2), lab(1), lab(3)]


def test_an_unsynchronised_pool_takes_everything_at_once() -> None:
    pool = TeacherPool()
    pool.add("a", lab(1))
    pool.at_snapshot("a", 4)
    pool.add("a", lab(2))
    pool.join("late")
    assert pool.ready("late", 0)
    assert pool.take("late", 0) == [lab(1), lab(2)]
    assert pool.own("late") == 0


def test_a_guest_of_a_synchronised_pool_takes_all_and_holds_nobody_back() -> None:
    pool = TeacherPool(("a", "b"), synchronised=True)
    pool.add("a", lab(1))
    pool.at_snapshot("a", 3)
    pool.add("a", lab(2))
    pool.join("guest")
    pool.add("guest", lab(3))
    assert pool.ready("guest", 0)
    assert pool.take("guest", 0) == [lab(1), lab(2), lab(3)], "everything, at once"
    pool.at_snapshot("b", 3)
    assert pool.ready("a", 3), "the members do not wait for a guest"
    assert pool.take("a", 3) == [lab(1), lab(2)], "nor take its labels: a has its own only"


def test_the_pool_counts_the_teammates_labels_a_view_has_taken() -> None:
    pool = TeacherPool(("a", "b"), synchronised=True)
    pool.join("a")
    pool.join("b")
    pool.add("b", Label(4, 1, 0.0, 1))
    pool.add("b", Label(4, 1, 0.0, -1))
    pool.add("b", Label(2, 0, 0.0, 1))
    pool.add("a", Label(4, 1, 0.0, 1))
    pool.take("a", 0)
    assert pool.team_counts("a") == [], "b's labels are not in a's view yet"
    pool.at_snapshot("a", 1)
    pool.at_snapshot("b", 1)
    pool.add("b", Label(3, 0, 0.0, 1))  # b's interval 1: not in a's view after its first
    pool.take("a", 1)
    assert pool.team_counts("a") == [(2, 0, 1, 0), (4, 1, 1, 1)], "a's own label not counted"
    pool.take("b", 1)
    assert pool.team_counts("b") == [(4, 1, 1, 0)]


def test_a_robot_counts_each_teammates_label_once_as_its_own() -> None:
    from tests.test_conditions import bare_robot, study

    robot = bare_robot(study("active_amps"))
    before = robot.agent.delta.copy()
    robot.take_team_labels([(3, 1, 2, 0), (5, 0, 0, 1)])
    robot.take_team_labels([(3, 1, 2, 0), (5, 0, 0, 2), (99_999, 0, 1, 0)])  # all so far
    assert robot.judged[3, 1] == 2 and robot.taught[3, 1] == 2
    assert robot.judged[5, 0] == 2 and robot.taught[5, 0] == -2
    assert robot.agent.delta[3, 1] > before[3, 1], "it shapes the robot's policy"
    assert robot.stats.positive == robot.stats.negative == 0, "not the robot's own labels"
    taught = bare_robot(study("active_amps"))
    for state, action, sign in [(3, 1, 1), (3, 1, 1), (5, 0, -1), (5, 0, -1)]:
        taught.apply_label(state, action, sign)
    assert robot.settled(3, 1) == taught.settled(3, 1) > 0, "it settles as the robot's own"
    assert np.array_equal(robot.agent.delta, taught.agent.delta)
    robot.take_team_labels([(3, 1, 1, 0)])  # fewer than counted (a trainer that lost some)
    assert robot.judged[3, 1] == 2, "never counted twice, never taken back"


def test_a_resumed_robot_keeps_the_teammates_labels_it_counted(tmp_path: Path) -> None:
    from services.learner.checkpoint import CheckpointStore
    from tests.test_conditions import bare_robot, study

    spec = study("active_amps")
    robot = bare_robot(spec)
    robot.store = CheckpointStore(tmp_path, "r")
    robot.take_team_labels([(3, 1, 2, 0)])
    robot.save_checkpoint(1)
    robot.store.close()
    again = bare_robot(spec)
    again.store = CheckpointStore(tmp_path, "r")
    assert again.restore() == 1
    again.take_team_labels([(3, 1, 2, 0), (4, 0, 1, 0)])  # a rejoined view: all so far again
    assert again.judged[3, 1] == 2 and again.judged[4, 0] == 1
    again.store.close()


# -- the trainer service -----------------------------------------------------------------------


@contextmanager
def running_trainer(
    make_bus: BusFactory,
    spec: TrainerSpec = SHARED,
    teams: list[list[str]] | None = None,
    synchronised: bool = False,
    teacher: str | None = None,
) -> Iterator[Trainer]:
    """The trainer on its own session, its worker running; stopped on the way out."""
    bus = make_bus("trainer", "trainer")
    trainer = Trainer(bus, spec, 0.8, teacher, teams, synchronised)
    subscribers = trainer.subscribe()
    trainer.start()
    try:
        yield trainer
    finally:
        for subscriber in subscribers:
            subscriber.undeclare()
        trainer.stop()
        bus.close()


def wait_until(check: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not check():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {WAIT_S} s: {what}")
        time.sleep(0.02)


def learnt(message: FeedbackPredictions) -> bool:
    """Whether p follows the rule at the labelled states (approved: action 1 only)."""
    p, _ = as_arrays(message)
    rows = list(LABELLED)
    return bool(
        np.all(p[rows, APPROVED] > 0.5) and np.all(np.delete(p[rows], APPROVED, axis=1) < 0.5)
    )


@pytest.mark.zenoh
def test_one_model_learns_from_two_robots_labels(make_bus: BusFactory) -> None:
    r0, r1 = (
        FakeLearner(make_bus("learner", "r0"), "r0"),
        FakeLearner(make_bus("learner", "r1"), "r1"),
    )
    with running_trainer(make_bus):
        r0.send_features()
        r1.send_features()
        good = [label(s, APPROVED, "r0") for s in LABELLED]
        bad = [label(s, a, "r1") for s in LABELLED for a in range(N_ACTIONS) if a != APPROVED]
        r0.send_labels(good)
        r1.send_labels(bad)
        # neither robot has labels of both kinds: only a model of both robots' labels learns
        first = r0.predictions.wait_for(lambda m: m.labels_used == len(good) and learnt(m))
        second = r1.predictions.wait_for(lambda m: m.labels_used == len(bad) and learnt(m))
        assert np.array_equal(as_arrays(first)[0], as_arrays(second)[0])
        # each robot's predictions carry its teammate's labels, counted per pair
        assert first.team_labels == sorted((lb.state, lb.action, 0, 1) for lb in bad)
        assert second.team_labels == sorted((lb.state, lb.action, 1, 0) for lb in good)


@pytest.mark.zenoh
def test_a_late_robot_starts_from_what_was_taught(make_bus: BusFactory) -> None:
    early = FakeLearner(make_bus("learner", "r0"), "r0")
    with running_trainer(make_bus):
        early.send_features()
        early.send_labels(rule_labels("r0"))
        early.predictions.wait_for(lambda m: m.labels_used == len(rule_labels()) and learnt(m))
        late = FakeLearner(make_bus("learner", "late"), "late")
        first = late.send_features()
        if not learnt(first):  # answered before the model was made: the next answer has it
            first = late.predictions.wait_for(learnt)
        assert first.labels_used == 0, "none of its own"
        _, kappa = as_arrays(first)
        assert kappa[list(LABELLED), APPROVED].min() > 0.5


@pytest.mark.zenoh
def test_scope_robot_keeps_each_robots_labels_its_own(make_bus: BusFactory) -> None:
    r0, r1 = (
        FakeLearner(make_bus("learner", "r0"), "r0"),
        FakeLearner(make_bus("learner", "r1"), "r1"),
    )
    with running_trainer(make_bus, TrainerSpec()):
        r0.send_features()
        r1.send_features()
        r0.send_labels(rule_labels("r0"))
        r0.predictions.wait_for(lambda m: m.labels_used == len(rule_labels()) and learnt(m))
        r1.send_values(1)
        alone = r1.predictions.wait_for(values_seq_is(1))
        p, kappa = as_arrays(alone)
        assert np.all(p == 0.5) and np.all(kappa == 0.0), "r0's labels are not r1's"


@pytest.mark.zenoh
def test_a_synchronised_team_waits_for_each_other(make_bus: BusFactory) -> None:
    r0, r1 = (
        FakeLearner(make_bus("learner", "r0"), "r0"),
        FakeLearner(make_bus("learner", "r1"), "r1"),
    )
    with running_trainer(make_bus, teams=[["r0", "r1"]], synchronised=True) as trainer:
        r0.send_features()
        r1.send_features()
        r1.send_labels(rule_labels("r1"))  # r1's labels before its first snapshot
        r1.predictions.wait_for(lambda m: m.labels_used == len(rule_labels()) and learnt(m))
        r0.send_values(1)
        wait_until(lambda: trainer.robots["r0"].blocked, "r0 waits for r1's first snapshot")
        assert not any(m.values_seq == 1 for m in r0.predictions.messages)
        r1.send_values(1)
        after = r0.predictions.wait_for(values_seq_is(1))
        assert after.labels_used == 0 and learnt(after), "r1's labels, none of r0's own"
        r0.send_values(2)
        wait_until(lambda: trainer.robots["r0"].blocked, "r0 waits for r1's second snapshot")
        status = RobotStatus(robot="r1", phase="done", episodes_done=1, episodes_total=1)
        r1.bus.publish(r1.keys.robot_status("r1"), status)
        r0.predictions.wait_for(values_seq_is(2))  # r1 is done: it holds r0 back no more
        # A robot in no team, with the team's feature table, joins late as a guest: it starts
        # from all the team was taught, and the team's robots do not wait for it.
        guest = FakeLearner(make_bus("learner", "guest"), "guest")
        first = guest.send_features()
        if not learnt(first):
            first = guest.predictions.wait_for(learnt)
        assert first.labels_used == 0
        assert trainer.robots["guest"].pool is trainer.robots["r0"].pool
        r0.send_values(3)
        r0.predictions.wait_for(values_seq_is(3))


@pytest.mark.zenoh
def test_a_trainer_started_anew_learns_from_the_teacher_which_robots_are_done(
    make_bus: BusFactory,
) -> None:
    """A trainer started anew mid-study never heard r1 say it was done (r1's process has
    ended, and with it its feature table's repeats); the teacher's status says so, so r0 no
    longer waits for r1's snapshots, and the labels the teacher gave r1 come into the team's
    model: the per-teacher model keeps them across the trainer's own restart."""
    r0 = FakeLearner(make_bus("learner", "r0"), "r0")
    teacher = make_bus("teacher", "oracle")
    asked: list[str] = []

    def given(request: LabelsRequest, _key: str) -> LabelsReply:
        asked.append(request.robot)
        labels = rule_labels("r1") if request.robot == "r1" else []
        return LabelsReply(robot=request.robot, teacher="oracle", labels=labels)

    teacher.serve(teacher.keys.labels_given("oracle", "*"), LabelsRequest, given)
    teacher.serve(
        teacher.keys.teacher_policy("oracle", "*"),
        TeacherPolicyRequest,
        lambda _r, _k: ErrorReply(code="unknown_robot", message="not in this test"),
    )
    team = [["r0", "r1", "r2"]]
    r2 = make_bus("learner", "r2")
    with running_trainer(make_bus, teams=team, synchronised=True, teacher="oracle") as trainer:
        r0.send_features()
        # r2 says itself that it is done, before this trainer ever had its feature table
        ended = RobotStatus(robot="r2", phase="done", episodes_done=1, episodes_total=1)
        wait_subscribed(r2, r2.keys.robot_status("r2"))
        r2.publish(r2.keys.robot_status("r2"), ended)
        wait_until(lambda: "r2" in trainer.gone_caught, "r2's labels asked of the teacher")
        r0.send_values(1)
        wait_until(
            lambda: trainer.robots["r0"].blocked, "r0 waits for r1, of whom it knows nothing"
        )
        status = TeacherStatus(teacher="oracle", present=True, robots_done=["r1", "stranger"])
        wait_subscribed(teacher, teacher.keys.teacher_status("oracle"))
        teacher.publish(teacher.keys.teacher_status("oracle"), status)
        after = r0.predictions.wait_for(lambda m: m.values_seq == 1 and learnt(m))
        assert after.labels_used == 0, "r1's labels, none of r0's own"
        assert "r1" in trainer.pools[0].done and "r1" in trainer.gone_caught
        assert asked.count("r1") == 1 and "stranger" not in asked  # no team of it here
        assert asked.count("r2") == 1
        teacher.publish(teacher.keys.teacher_status("oracle"), status)  # said again: once
        r0.send_values(2)
        r0.predictions.wait_for(values_seq_is(2))
        assert asked.count("r1") == 1
        assert len(trainer.pools[0].given["r1"]) == len(rule_labels("r1"))


# -- studies -----------------------------------------------------------------------------------


def study(study_id: str, scope: str = "teacher", episodes: int = 15, late: int = 0) -> str:
    late_group = (
        f"""
[[robots]]
id = "late"
condition = "active_amps"
start_after_actions = {late}
"""
        if late
        else ""
    )
    return f"""
[study]
id = "{study_id}"
episodes = {episodes}

[env]
id = "amps/CautiousGrid-v0"

[teacher]
policy = "cautious"
consistency = 0.9

[learner]
values_every = 10

[trainer]
scope = "{scope}"

[[robots]]
condition = "active_amps"
count = 3

[[robots]]
condition = "amps"
{late_group}"""


def run_inprocess(spec: StudySpec) -> tuple[dict[str, list[EpisodeSummary]], list[FeedbackLabel]]:
    """The study in one process: each robot's episodes, and every label given."""
    episodes: dict[str, list[EpisodeSummary]] = {}
    labels: list[FeedbackLabel] = []

    def record(_key: str, message: object) -> None:
        if isinstance(message, FeedbackLabel):
            labels.append(message)

    engine = Engine(spec, record)
    for run in spec.robot_runs():
        engine.run_robot(run, lambda s: episodes.setdefault(s.robot, []).append(s))
    return episodes, labels


def per_robot_labels(labels: list[FeedbackLabel]) -> dict[str, list[tuple[int, int, int | None]]]:
    rows: dict[str, list[tuple[int, int, int | None]]] = {}
    for lb in labels:
        rows.setdefault(lb.robot, []).append((lb.state, lb.action, lb.label))
    return rows


def outcome(episodes: dict[str, list[EpisodeSummary]]) -> dict[str, list[dict[str, object]]]:
    return {
        robot: [s.model_dump(exclude={"wall_time_s", "sent_at", "summary_id"}) for s in rows]
        for robot, rows in sorted(episodes.items())
    }


def test_a_shared_model_study_repeats_and_differs_from_scope_robot() -> None:
    spec = parse_study_text(study("scope-a"))
    assert spec.trainer_run().teams == [[f"active-amps-{i}" for i in range(3)]]
    assert spec.trainer_run().synchronised
    first, labels = run_inprocess(spec)
    again, labels_again = run_inprocess(spec)
    assert outcome(first) == outcome(again)
    assert per_robot_labels(labels) == per_robot_labels(labels_again)
    # the robots of a team take turns in a fixed order: even the record's order repeats
    assert [lb.robot for lb in labels] == [lb.robot for lb in labels_again]
    alone, _ = run_inprocess(parse_study_text(study("scope-a", scope="robot")))
    assert set(alone) == set(first)
    assert outcome(alone)["amps-0"] == outcome(first)["amps-0"], "AMPS uses no model"
    assert outcome(alone) != outcome(first), "the shared model changes what robots do"


def test_a_late_robot_starts_once_its_team_got_so_far_from_all_it_was_taught(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """start_after_actions = 95 with values_every = 10: the late robot's first view is taken
    after its snapshot 10, once the three others have sent theirs, with every label they had
    received before it; the study still repeats."""
    spec = parse_study_text(study("scope-late", late=95))
    late = next(run for run in spec.robot_runs() if run.robot == "late-0")
    assert late.start_after_snapshots == 10
    assert spec.trainer_run().teams == [[*(f"active-amps-{i}" for i in range(3)), "late-0"]]
    starts: list[tuple[int, dict[str, int], int, int]] = []
    take = TeacherPool.take

    def logged(pool: TeacherPool, robot: str, snapshot: int) -> list[Label]:
        if robot == "late-0" and not pool.fed.get(robot):
            others = [r for r in pool.members if r != robot]
            due = sum(1 for r in others for at, _ in pool.given.get(r, []) if at < snapshot)
            reached = {r: pool.snapshots.get(r, 0) for r in others if r not in pool.done}
            labels = take(pool, robot, snapshot)
            starts.append((snapshot, reached, due, len(labels)))
            return labels
        return take(pool, robot, snapshot)

    monkeypatch.setattr(TeacherPool, "take", logged)
    first, labels = run_inprocess(spec)
    monkeypatch.undo()
    snapshot, reached, due, taken = starts[0]
    assert snapshot == 10
    assert all(n >= 10 for n in reached.values()), reached
    assert taken == due > 0, "the late robot starts from all the team was taught until then"
    again, labels_again = run_inprocess(spec)
    assert outcome(first) == outcome(again)
    assert per_robot_labels(labels) == per_robot_labels(labels_again)


def test_a_late_start_is_refused_where_it_has_nothing_to_start_after() -> None:
    """Refused, each with its reason: robots that share nothing (scope robot), a person
    teaching, a condition without a model, a team whose every robot starts late, a team of
    robots snapshotting at different rates."""
    with pytest.raises(StudyFileError, match="a late one to start from"):
        parse_study_text(study("scope-late-b", scope="robot", late=95))
    text = study("scope-late-c", late=95)
    refused = {
        "a person teaching does not wait": text.replace('policy = "cautious"', 'kind = "human"'),
        "'amps' uses no feedback model": text.replace(
            'condition = "amps"\n', 'condition = "amps"\nstart_after_actions = 10\n'
        ),
        "none is there to start after": text.replace(
            'condition = "active_amps"\ncount = 3\n',
            'condition = "active_amps"\ncount = 3\nstart_after_actions = 10\n',
        ),
        "one learner.values_every": text.replace(
            "start_after_actions = 95", "start_after_actions = 95\nlearner = { values_every = 5 }"
        ),
    }
    for reason, bad in refused.items():
        assert bad != text, reason
        with pytest.raises(StudyFileError, match=reason):
            parse_study_text(bad)


@pytest.mark.parametrize("scope", ["teacher", "robot"])
def test_a_late_robot_of_a_busy_teacher_starts_at_that_time_of_the_fleets_clock(
    scope: str,
) -> None:
    """With a teacher of limited time the late robot's clock starts at its start (100 actions
    of the fleet's time, whatever the scope): it asks the teacher nothing before then, and the
    study repeats."""
    text = study(f"scope-late-f-{scope}", scope=scope, late=95).replace(
        "consistency = 0.9", "consistency = 0.9\nanswer_actions = 5\nexpire_actions = 20"
    )
    spec = parse_study_text(text)
    assert {r.robot: r.start_after_snapshots for r in spec.robot_runs()}["late-0"] == 10

    def run() -> tuple[dict[str, list[dict[str, object]]], list[tuple[str, int, str]]]:
        episodes: dict[str, list[EpisodeSummary]] = {}
        engine = Engine(spec, lambda _key, _msg: None)
        for robot_run in spec.robot_runs():
            engine.run_robot(robot_run, lambda s: episodes.setdefault(s.robot, []).append(s))
        [record] = engine.fleet_records()
        return outcome(episodes), [(i.robot, i.arrival, i.outcome) for i in record.items]

    first, items = run()
    assert len(first["late-0"]) == 15
    late = [arrival for robot, arrival, _ in items if robot == "late-0"]
    assert late and min(late) >= 100, "the late robot asked before its start"
    assert any(arrival < 100 for robot, arrival, _ in items if robot != "late-0")
    assert run() == (first, items)


def test_scope_robot_is_the_default_and_has_no_teams() -> None:
    spec = parse_study_text(study("scope-b", scope="robot"))
    default = parse_study_text(study("scope-b").replace('scope = "teacher"', ""))
    assert default.trainer.scope == "robot"
    assert spec.trainer_run() == default.trainer_run()
    assert spec.trainer_run().teams == [] and not spec.trainer_run().synchronised
    assert outcome(run_inprocess(spec)[0]) == outcome(run_inprocess(default)[0])


def parse_study_text(text: str) -> StudySpec:
    import tomllib

    return parse_study(tomllib.loads(text), "test study")


@pytest.fixture
def study_id() -> Iterator[str]:
    yield from own_study_id("scope")


@pytest.mark.e2e
def test_both_engines_give_the_same_shared_model_study(tmp_path: Path, study_id: str) -> None:
    path = tmp_path / "study.toml"
    path.write_text(study(study_id, late=45), encoding="utf-8")  # one robot starts late

    inprocess, processes, loaded = run_three_ways(tmp_path, path, study_id, "--no-progress")
    expected = per_robot(inprocess / "episodes.csv")
    labels = per_robot(inprocess / "labels.csv")
    assert len(expected) == 5 and all(len(rows) == 15 for rows in expected.values())
    assert sum(len(rows) for robot, rows in labels.items() if "active" in robot) > 50
    for other in (processes, loaded):
        assert per_robot(other / "episodes.csv") == expected, other
        assert per_robot(other / "labels.csv") == labels, other


def test_a_team_robot_that_fails_stops_the_run() -> None:
    """A robot of a team that raises does not leave the others waiting: the run ends with it."""
    spec = parse_study_text(study("scope-c", episodes=3))
    engine = Engine(spec, lambda _key, _msg: None)
    runs = spec.robot_runs()
    original = engine._run

    def failing(run, on_episode, team):  # type: ignore[no-untyped-def]
        if run.robot == "active-amps-1":
            raise RuntimeError("boom")
        return original(run, on_episode, team)

    engine._run = failing  # type: ignore[method-assign]
    with pytest.raises(RuntimeError, match="boom"):
        engine.run_robot(runs[0], lambda _s: None)


def test_ctrl_c_stops_a_team_at_its_next_wait() -> None:
    # Python's own Ctrl-C handler, also where the tests were started with SIGINT ignored (in
    # a shell's background), where interrupt_main would do nothing
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        stopped_at_next_wait()
    finally:
        signal.signal(signal.SIGINT, previous)


def stopped_at_next_wait() -> None:
    spec = parse_study_text(study("scope-d", episodes=300))
    first = spec.robot_runs()[0]
    engine = Engine(spec, lambda _key, _msg: None)
    team = engine.teams[first.robot]
    episodes: list[EpisodeSummary] = []
    after_stop: list[EpisodeSummary] = []

    def on_episode(summary: EpisodeSummary) -> None:
        episodes.append(summary)
        if team.stopping:
            after_stop.append(summary)
        if len(episodes) == 5:
            # Ctrl-C, in the main thread, which waits for the team; it sees it within the
            # engine's join step, however many episodes the robots run until then
            _thread.interrupt_main()

    with pytest.raises(KeyboardInterrupt):
        engine.run_robot(first, on_episode)
    assert team.stopping
    assert len(episodes) < 3 * spec.study.episodes, "the team ran to its end"
    # once told to stop, each robot stops at its next wait for predictions: no episode more
    # than the one it may be finishing
    assert len(after_stop) <= len(team.robots), "the robots stopped at their next wait"


@pytest.mark.zenoh
@pytest.mark.parametrize("others_go_on", [True, False])
def test_a_late_robot_waits_to_start_as_long_as_the_others_go_on(
    make_bus: BusFactory, monkeypatch: pytest.MonkeyPatch, others_go_on: bool
) -> None:
    """Over the bus, a late robot's wait for its first predictions outlasts the robot's usual
    limit while the others send new value snapshots; a snapshot sent again (a waiting robot's
    resend) is no progress, and the wait then runs out as any other."""
    import threading

    import services.learner.service as learner_service

    monkeypatch.setattr(learner_service, "REPEATABLE_WAIT_S", 1.0)
    spec = parse_study_text(study("scope-late-e", late=95))
    late = next(run for run in spec.robot_runs() if run.robot == "late-0")
    robot_bus = make_bus("robot", "late-0", "scope-late-e")
    team_bus = make_bus("robot", "active-amps-0", "scope-late-e")
    model = learner_service.BusModel(robot_bus, late, (2, N_ACTIONS))
    model.connect()
    stop = threading.Event()

    def team_goes_on() -> None:
        for n in range(1, 40):  # bounded: ~4 s
            if stop.wait(0.1):
                return
            snapshot = ValueSnapshot(
                robot="active-amps-0",
                seq=n if others_go_on else 1,
                total_steps=n,
                values=[0.0, 0.0],
                known_states=[],
            )
            team_bus.publish(team_bus.keys.values("active-amps-0"), snapshot)

    sender = threading.Thread(target=team_goes_on, daemon=True)
    sender.start()
    answer = FeedbackPredictions(
        robot="late-0",
        trainer=spec.trainer.name,
        seq=0,
        values_seq=10,
        labels_used=0,
        classifier="knn",
        p=[[0.5] * N_ACTIONS] * 2,
        kappa=[[0.0] * N_ACTIONS] * 2,
    )
    key = team_bus.keys.predictions(spec.trainer.name, "late-0")
    timer = threading.Timer(2.5, lambda: team_bus.publish(key, answer))
    timer.start()
    try:
        started = time.monotonic()
        got = model.predictions(0, 10, wait=True)
        waited = time.monotonic() - started
        if others_go_on:
            assert got is not None and got.values_seq == 10, "it gave up while the others went on"
            assert model.waiting and waited >= 2.0
        else:
            assert got is None and not model.waiting, "a resent snapshot kept it waiting"
            assert waited < 2.5
        assert model._others is None, "it still watches the others once it has started"
    finally:
        stop.set()
        timer.cancel()
        sender.join(timeout=5)
