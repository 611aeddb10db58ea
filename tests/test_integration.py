"""Sim + oracle + learners, each with its own in-process Zenoh session on loopback."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from schemas.messages import (
    EpisodeSummary,
    FeedbackLabel,
    FeedbackQuery,
    Receipt,
    ReceiptRequest,
    RejectedPayload,
    RobotStatus,
    TakenLabels,
    TeacherStatus,
)
from schemas.study import EnvSpec, LearnerParams, RobotRun, TeacherSpec
from services.bus import Bus
from services.learner.core import PolicyShapingAgent
from services.learner.robot import REPEATABLE_WAIT_S
from services.learner.service import run as run_learner
from services.oracle.service import run as run_oracle
from services.sim.service import Simulator
from tests.conftest import BusFactory
from tests.helpers import WAIT_S, wait_for, wait_served, wait_subscribed

pytestmark = pytest.mark.zenoh


def robot(
    name: str,
    condition: str = "policy_shaping",
    episodes: int = 8,
    seed: int = 0,
    label_timeout_s: float = 3.0,
) -> RobotRun:
    return RobotRun(
        study="t",
        robot=name,
        condition=condition,  # type: ignore[arg-type]
        env=EnvSpec(id="amps/CautiousGrid-v0"),
        learner=LearnerParams(label_timeout_s=label_timeout_s),
        episodes=episodes,
        seed=seed,
        teacher="oracle" if condition == "policy_shaping" else None,
    )


@pytest.fixture
def study(
    make_bus: BusFactory,
    sim_service: object,
) -> Iterator[tuple[BusFactory, list[FeedbackLabel], list[EpisodeSummary]]]:
    observer = make_bus("launcher", "observer")
    labels: list[FeedbackLabel] = []
    episodes: list[EpisodeSummary] = []
    lock = threading.Lock()

    def on_label(label: FeedbackLabel, _key: str) -> None:
        with lock:
            if all(label.label_id != lab.label_id for lab in labels):
                labels.append(label)

    def on_episode(summary: EpisodeSummary, _key: str) -> None:
        with lock:
            if all(summary.summary_id != e.summary_id for e in episodes):
                episodes.append(summary)

    def on_taken(taken: TakenLabels, key: str) -> None:
        for label in taken.labels:
            on_label(label, key)

    def receipt(request: ReceiptRequest, _key: str) -> Receipt:
        # a collector as the launcher is one: what a robot sent and it missed (a publication
        # before the link to a new session was up, on a loaded machine) comes again
        with lock:
            held = sorted(e.episode for e in episodes if e.robot == request.robot)
            heard = {lab.label_id for lab in labels}
        missing = [i for i in request.labels_taken if i not in heard]
        return Receipt(
            collector="observer", robot=request.robot, episodes=held, labels_missing=missing
        )

    k = observer.keys
    observer.subscribe(k.label("*", "*"), FeedbackLabel, on_label)
    observer.subscribe(k.episode("*"), EpisodeSummary, on_episode)
    observer.subscribe(k.taken_labels("*"), TakenLabels, on_taken)
    observer.serve(k.receipt("observer", "*"), ReceiptRequest, receipt)
    yield make_bus, labels, episodes


def start_oracle(
    make_bus: BusFactory, spec: TeacherSpec
) -> tuple[threading.Event, threading.Thread]:
    stop = threading.Event()
    bus = make_bus("teacher", spec.name)
    thread = threading.Thread(
        target=run_oracle, args=(bus, spec), kwargs={"stop": stop}, daemon=True
    )
    thread.start()
    # Its queryables are declared last (`services.oracle.service.run`): up, listening.
    wait_served(bus, bus.keys.labels_given(spec.name, "probe"))
    return stop, thread


def run_robots(make_bus: BusFactory, runs: list[RobotRun]) -> dict[str, PolicyShapingAgent]:
    agents: dict[str, PolicyShapingAgent] = {}
    errors: list[BaseException] = []

    def work(spec: RobotRun) -> None:
        try:
            agents[spec.robot] = run_learner(make_bus("learner", spec.robot), spec)
        except BaseException as exc:  # re-raised below, in the test's thread
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(r,)) for r in runs]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    if errors:
        raise errors[0]
    return agents


def test_policy_shaping_with_the_oracle_two_robots(study) -> None:  # type: ignore[no-untyped-def]
    make_bus, labels, episodes = study
    stop, thread = start_oracle(make_bus, TeacherSpec(consistency=1.0, likelihood=1.0))
    try:
        # every query answered, also on a loaded machine (a label later than the robot's
        # timeout leaves its query unanswered: 126 labels for 127 queries, once, under load)
        runs = [robot(f"ps-{i}", seed=i + 1, label_timeout_s=WAIT_S) for i in range(2)]
        agents = run_robots(make_bus, runs)
    finally:
        stop.set()
        thread.join(5)
    wait_for(lambda: len(episodes) == 16)
    assert len(episodes) == 16
    for name, agent in agents.items():
        mine = [lab for lab in labels if lab.robot == name and lab.label is not None]
        summaries = [e for e in episodes if e.robot == name]
        received = sum(e.labels_positive + e.labels_negative for e in summaries)
        assert received == len(mine) == sum(e.queries for e in summaries)
        positives = sum(lab.label == 1 for lab in mine)
        assert agent.delta.sum() == pytest.approx(positives - (len(mine) - positives))
        assert np.abs(agent.delta).sum() > 0


def test_q_learning_needs_no_teacher(study) -> None:  # type: ignore[no-untyped-def]
    make_bus, labels, episodes = study
    agents = run_robots(make_bus, [robot("q-0", condition="q_learning", episodes=5)])
    wait_for(lambda: len(episodes) == 5)
    assert len(episodes) == 5 and not labels
    assert not agents["q-0"].delta.any()
    assert all(e.queries == 0 for e in episodes)


def test_a_teacher_who_sometimes_says_nothing(study) -> None:  # type: ignore[no-untyped-def]
    make_bus, labels, episodes = study
    stop, thread = start_oracle(make_bus, TeacherSpec(likelihood=0.5, delay_actions=2))
    try:
        agents = run_robots(make_bus, [robot("ps-0", episodes=6)])
    finally:
        stop.set()
        thread.join(5)
    wait_for(lambda: len(episodes) == 6)
    answered = [lab for lab in labels if lab.label is not None]
    queries = sum(e.queries for e in episodes)
    assert 0.3 * queries < len(answered) < 0.7 * queries
    applied = sum(e.labels_positive + e.labels_negative for e in episodes)
    # A label is applied two actions after its query: the last ones may still be pending.
    assert len(answered) - 2 <= applied <= len(answered)
    assert np.abs(agents["ps-0"].delta).sum() <= applied


def test_seeded_robot_repeats(study) -> None:  # type: ignore[no-untyped-def]
    make_bus, _labels, episodes = study
    stop, thread = start_oracle(make_bus, TeacherSpec(consistency=1.0))
    try:
        run_robots(make_bus, [robot("a-0", seed=5, episodes=4)])
        run_robots(make_bus, [robot("b-0", seed=5, episodes=4)])
    finally:
        stop.set()
        thread.join(5)
    wait_for(lambda: len(episodes) == 8)
    a = [(e.return_, e.steps) for e in episodes if e.robot == "a-0"]
    b = [(e.return_, e.steps) for e in episodes if e.robot == "b-0"]
    assert a == b


GARBAGE = [b"", b"\xff", b"{", b"[]", b'{"protocol":"1.0"}', b'{"protocol":"7.0","type":"x"}']


def test_garbage_on_every_key_the_oracle_and_learner_hear(study) -> None:  # type: ignore[no-untyped-def]
    make_bus, labels, episodes = study
    stop, thread = start_oracle(make_bus, TeacherSpec(consistency=1.0))
    vandal = make_bus("vandal", "vandal")
    k = vandal.keys
    keys = [
        k.query("ps-0"),
        k.attention_request("ps-0"),
        k.attention_release("ps-0"),
        k.label("oracle", "ps-0"),
        k.grant("oracle", "ps-0"),
        k.teacher_status("oracle"),
        k.predictions("trainer", "ps-0"),
    ]
    done = threading.Event()

    def spray() -> None:
        for _ in range(200):  # bounded: 200 rounds of every payload on every key
            if done.is_set():
                return
            for key in keys:
                for payload in GARBAGE:
                    vandal.session.put(key, payload)
            time.sleep(0.005)

    sprayer = threading.Thread(target=spray, daemon=True)
    sprayer.start()
    try:
        agents = run_robots(make_bus, [robot("ps-0", episodes=4)])
    finally:
        done.set()
        sprayer.join(5)
        stop.set()
        thread.join(5)
    wait_for(lambda: len(episodes) == 4)
    assert len(episodes) == 4
    assert np.abs(agents["ps-0"].delta).sum() > 0
    assert all(lab.label is not None for lab in labels)


def test_the_oracles_ledger_keeps_each_robots_last_labels(
    study,  # type: ignore[no-untyped-def]
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """What the teacher gave is there to ask for (a restarted robot or trainer catches up), but
    only each robot's last LEDGER_PER_ROBOT labels: a long study's oracle does not grow."""
    import services.oracle.service as oracle_service
    from schemas.messages import LabelsReply, LabelsRequest

    monkeypatch.setattr(oracle_service, "LEDGER_PER_ROBOT", 10)
    make_bus, labels, _episodes = study
    stop, thread = start_oracle(make_bus, TeacherSpec(consistency=1.0))
    try:
        run_robots(make_bus, [robot("ps-0", episodes=2)])
        wait_for(lambda: len(labels) > 10)
        asker = make_bus("trainer", "t")
        key = asker.keys.labels_given("oracle", "ps-0")
        # A fresh session may not have the oracle's queryable routed yet: ask once it has.
        wait_served(asker, key)
        reply = asker.request(key, LabelsRequest(robot="ps-0", since=0.0), LabelsReply, WAIT_S)
    finally:
        stop.set()
        thread.join(5)
    assert [lab.label_id for lab in reply.labels] == [lab.label_id for lab in labels[-10:]]


def test_a_robot_refuses_labels_that_are_not_its_to_take(study) -> None:  # type: ignore[no-untyped-def]
    """Raw JSON on the label keys, as a teacher written outside the project would send it: each
    label a robot must not take is refused with its real fault on the errors key."""
    import json

    from schemas.version import PROTOCOL_VERSION

    make_bus, _labels, _episodes = study
    stop, thread = start_oracle(make_bus, TeacherSpec(consistency=1.0))
    watcher = make_bus("launcher", "errors-watcher")
    reasons: list[str] = []
    watcher.subscribe_any(watcher.keys.errors("*"), lambda m, _k: reasons.append(str(m)))
    outsider = make_bus("outsider", "outsider")
    k = outsider.keys

    def raw(teacher: str, robot_id: str, action: int = 0) -> bytes:
        label = {"type": "feedback.label", "protocol": PROTOCOL_VERSION, "robot": robot_id}
        label["teacher"] = teacher
        return json.dumps({**label, "state": 0, "action": action, "label": 1}).encode()

    cases = [
        (k.label("oracle", "ps-0"), raw("mallory", "ps-0"), "from teacher 'mallory' on teacher"),
        (k.label("oracle", "ps-0"), raw("oracle", "ghost"), "for robot 'ghost' on robot 'ps-0'"),
        (k.label("mallory", "ps-0"), raw("mallory", "ps-0"), "the study names oracle"),
        (k.label("oracle", "ps-0"), raw("oracle", "ps-0", action=99), "action 99: outside"),
    ]
    done = threading.Event()

    def refused() -> bool:
        return all(any(why in r for r in reasons) for _k, _p, why in cases)

    def send() -> None:
        # bounded, in count and in time: until the robot has refused each case once (it may
        # take a while to subscribe on a loaded machine)
        deadline = time.monotonic() + WAIT_S
        for _ in range(int(WAIT_S / 0.02)):
            if done.is_set() or refused() or time.monotonic() > deadline:
                return
            for key, payload, _why in cases:
                outsider.session.put(key, payload)
            time.sleep(0.02)

    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    try:
        run_robots(make_bus, [robot("ps-0", episodes=6)])
    finally:
        done.set()
        sender.join(5)
        stop.set()
        thread.join(5)
    wait_for(refused)
    for _key, _payload, why in cases:
        assert any(why in r for r in reasons), (why, reasons[:5])


def test_a_robot_waiting_for_an_answer_is_not_stalled_by_a_sim_that_forgot_it(
    make_bus: BusFactory, sim_service: tuple[Bus, Simulator]
) -> None:
    """The sim restarted (forgetting the robot's environment) before the oracle had built the
    robot's teacher policy from the sim's model: the oracle cannot answer, and the robot,
    waiting for an answer (repeatable: up to REPEATABLE_WAIT_S), does not step to find out.
    Asking again, it has the sim describe its environment anew: it is answered at once."""
    _, simulator = sim_service
    spec = robot("ps-0", episodes=1).model_copy(
        update={"repeatable": True, "learner": LearnerParams(label_timeout_s=0.5)}
    )
    learner_bus = make_bus("learner", spec.robot)
    asked = threading.Event()
    watcher = make_bus("test", "watcher")
    query_key = watcher.keys.query(spec.robot)
    watcher.subscribe(query_key, FeedbackQuery, lambda _query, _key: asked.set())
    wait_subscribed(learner_bus, query_key)
    done: list[PolicyShapingAgent] = []
    learner = threading.Thread(
        target=lambda: done.append(run_learner(learner_bus, spec)), daemon=True
    )
    started = time.monotonic()
    learner.start()
    assert asked.wait(WAIT_S), "the robot asked nothing"  # waiting: no teacher yet
    simulator.slots.clear()  # as a restarted sim: it knows no robot until one describes
    stop, thread = start_oracle(make_bus, TeacherSpec(consistency=1.0, likelihood=1.0))
    try:
        learner.join(WAIT_S)
    finally:
        stop.set()
        thread.join(5)
    assert done, "the robot did not finish its episode"
    assert time.monotonic() - started < REPEATABLE_WAIT_S / 2
    assert spec.robot in simulator.slots


def test_the_oracles_status_names_the_robots_that_said_they_are_done(study) -> None:  # type: ignore[no-untyped-def]
    """What a trainer started anew mid-study learns which robots are done from: the oracle's
    status. A status sent on another robot's key is refused, with its reason."""
    make_bus, _, _ = study
    stop, thread = start_oracle(make_bus, TeacherSpec())
    watcher = make_bus("recorder", "watcher")
    statuses: list[TeacherStatus] = []
    errors: list[RejectedPayload] = []
    watcher.subscribe(
        watcher.keys.teacher_status("oracle"), TeacherStatus, lambda m, _k: statuses.append(m)
    )
    watcher.subscribe(watcher.keys.errors("*"), RejectedPayload, lambda m, _k: errors.append(m))
    robots = make_bus("learner", "ps-0")
    try:
        wait_subscribed(robots, robots.keys.robot_status("ps-0"))
        for robot_id, phase in (("ps-0", "done"), ("ps-1", "running")):
            status = RobotStatus(robot=robot_id, phase=phase, episodes_done=1, episodes_total=1)
            robots.publish(robots.keys.robot_status(robot_id), status)
        assert wait_for(lambda: any(s.robots_done == ["ps-0"] for s in statuses), timeout=WAIT_S)
        # on another robot's key: refused (sent again until the refusal is heard, bounded)
        wrong = RobotStatus(robot="ps-2", phase="done", episodes_done=1, episodes_total=1)
        for _ in range(int(WAIT_S / 0.5)):
            robots.publish(robots.keys.robot_status("ps-9"), wrong)
            if wait_for(lambda: any("ps-9" in e.reason for e in errors), timeout=0.5):
                break
        assert any("ps-9" in e.reason for e in errors), errors
        assert all("ps-2" not in s.robots_done for s in statuses)
    finally:
        stop.set()
        thread.join(5)
