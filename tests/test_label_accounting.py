"""Every count of the labels is the robot's: labels.csv (the launcher's collector) and the store's
`labels` view hold exactly the answers a robot took in, one per query.

The case that broke it: the oracle killed as it sent an answer. In a peer network the answer can
reach the recorder and the launcher and not the robot, which, having no answer, asks again; the
restarted oracle, which remembers no answer, gives one anew under a new id, and the robot takes
that one. The store had both, so it counted one label more than the robot did."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from amps.results import Collector
from schemas.messages import FeedbackLabel, ReceiptRequest, TakenLabels
from services.learner.robot import LabelInbox
from services.learner.service import BusEvents
from services.recorder.store import (
    Store,
    record_of,
    taken_labels_record,
    unanswered_queries_record,
)
from tests.conftest import BusFactory
from tests.helpers import wait_served, wait_subscribed, wait_until
from tests.test_recorder import recording, stored


def answer(label_id: str, query_id: str | None, value: int = 1) -> FeedbackLabel:
    return FeedbackLabel(
        label_id=label_id,
        query_id=query_id,
        robot="r0",
        teacher="oracle",
        state=0,
        action=1,
        label=value,
    )


LABEL_KEY = "amps/t/teacher/oracle/label/r0"


def view_ids(store: Store) -> list[str]:
    return [r["label_id"] for r in store.rows("SELECT label_id FROM labels ORDER BY seq")]


def test_the_labels_view_keeps_of_a_querys_answers_the_one_the_robot_took(tmp_path: Path) -> None:
    lost = answer("a-lost", "q1")  # sent by the killed oracle: reached the store, not the robot
    again = answer("a-again", "q1", -1)  # the restarted oracle's answer to the query asked again
    other = answer("b", "q2")
    unasked = answer("c", None)
    twice = [answer("d1", "q3"), answer("d2", "q3")]  # a query the robot names no answer for
    with Store.create_or_append(tmp_path / "s.sqlite", study="t") as store:
        store.append(record_of(LABEL_KEY, m, m.model_dump_json(), 1.0) for m in (lost, again))
        assert view_ids(store) == ["a-lost", "a-again"]  # before the robot said which it took
        store.append(
            record_of(LABEL_KEY, m, m.model_dump_json(), 2.0) for m in (other, unasked, *twice)
        )
        key = "amps/t/collector/recorder/receipt/r0"
        store.append([taken_labels_record("r0", ["a-again", "b", "c"], key, 3.0)])
        store.append([taken_labels_record("r0", ["a-again"], key, 4.0)])  # named again: harmless
        assert view_ids(store) == ["a-again", "b", "c", "d1", "d2"]
        # another robot's word does not touch r0's answers
        store.append([taken_labels_record("r1", ["a-lost"], key, 5.0)])
        assert view_ids(store) == ["a-again", "b", "c", "d1", "d2"]


def test_the_launcher_leaves_out_a_refused_label_that_comes_after_the_robot_said_so() -> None:
    collector = Collector()
    late = answer("late", "q1")
    receipt = collector.receipt(ReceiptRequest(robot="r0", labels_refused=["late"]), "")
    assert receipt.labels_missing == []
    collector.on_label(late, LABEL_KEY)  # by a slower link than the robot's
    assert collector.labels == {}
    # another robot cannot refuse r0's labels
    collector.receipt(ReceiptRequest(robot="r1", labels_refused=["kept"]), "")
    collector.on_label(answer("kept", "q2"), LABEL_KEY)
    assert list(collector.labels) == ["kept"]


@pytest.mark.zenoh
def test_an_answer_that_never_reached_the_robot_is_in_no_count(
    make_bus: BusFactory, tmp_path: Path
) -> None:
    """The robot, the launcher's collector and the recorder on one in-process network; the
    killed oracle's last answer reaches the collectors only, the robot takes the restarted
    oracle's; once the robot has had its receipts, both collectors hold what it took."""
    teacher, robot = make_bus("teacher", "oracle"), make_bus("learner", "r0")
    launcher = make_bus("launcher", "launcher")
    collector = Collector()
    keys = launcher.keys
    launcher.subscribe(keys.label("*", "*"), FeedbackLabel, collector.on_label)
    launcher.subscribe(keys.taken_labels("*"), TakenLabels, collector.on_taken)
    launcher.serve(keys.receipt("launcher", "*"), ReceiptRequest, collector.receipt)
    path = tmp_path / "s.sqlite"
    with recording(make_bus("recorder", "recorder"), path, teacher, robot) as recorder:
        wait_subscribed(teacher, keys.label("oracle", "r0"))
        wait_subscribed(robot, keys.taken_labels("r0"))
        for name in ("launcher", "recorder"):
            wait_served(robot, keys.receipt(name, "r0"))
        lost, again, other = answer("a-lost", "q1"), answer("a-again", "q1", -1), answer("b", "q2")
        for label in (lost, again, other):
            teacher.publish(keys.label("oracle", "r0"), label)

        def heard() -> bool:
            rows = stored(path, "SELECT msg_id FROM messages WHERE type = 'feedback.label'")
            return recorder.flush(5) and len(rows) == 3 and len(collector.labels) == 2

        wait_until(heard, "the three answers at the recorder, two at the launcher")
        assert set(collector.labels) == {"a-lost", "b"}  # the first answer to q1 it heard
        events = BusEvents(robot, "r0")
        inbox = LabelInbox(on_taken=events.took, on_refused=events.refuse)
        inbox.on_label(again)  # what reached the robot
        inbox.on_label(other)
        inbox.drain()
        assert inbox.received == 2
        events.note_collectors()
        assert events.collectors == {"launcher", "recorder"}
        started = time.monotonic()
        assert events.confirm_delivery(wait_s=30)
        assert time.monotonic() - started < 30
        assert recorder.flush(5)
    assert set(collector.labels) == {"a-again", "b"}
    with Store.open_readonly(path) as store:
        assert sorted(view_ids(store)) == ["a-again", "b"]
        assert store.count("feedback.label") == 3  # every answer is kept in the store


def test_an_answer_after_the_robots_last_receipt_to_a_query_it_gave_up_on_counts_nowhere(
    tmp_path: Path,
) -> None:
    """The robot gave up waiting for q1's answer, and was done before it came: its last receipt
    request names q1 unanswered, so the answer, reaching the collectors after it, is in neither
    labels.csv nor the store's `labels` view."""
    events = BusEvents.__new__(BusEvents)  # only its bookkeeping: no bus
    events.taken, events.refused, events.confirmed = {}, set(), {}
    events.queries_sent = {"q1", "q2", "q3"}
    events.took(answer("a2", "q2"))
    events.took(answer("a3", "q3"))
    events.refuse(answer("a3", "q3"))  # taken in after the last episode: refused
    assert events.unanswered() == ["q1", "q3"]

    collector = Collector()
    held = answer("a3", "q3")
    collector.on_label(held, LABEL_KEY)  # reached the launcher before the receipt
    request = ReceiptRequest(robot="r0", labels_taken=["a2"], queries_unanswered=["q1", "q3"])
    collector.receipt(request, "")
    collector.on_label(answer("a2", "q2"), LABEL_KEY)
    collector.on_label(answer("late", "q1"), LABEL_KEY)  # after the last receipt
    assert list(collector.labels) == ["a2"]
    other = answer("b1", "q1").model_copy(update={"robot": "r1"})  # not r0's to close
    collector.receipt(ReceiptRequest(robot="r1"), "")
    collector.on_label(other, LABEL_KEY)
    assert sorted(collector.labels) == ["a2", "b1"]  # r0's closed queries close none of r1's

    with Store.create_or_append(tmp_path / "s.sqlite", study="t") as store:
        key = "amps/t/collector/recorder/receipt/r0"
        labels = [answer("a2", "q2"), answer("late", "q1"), answer("free", None)]
        store.append(record_of(LABEL_KEY, m, m.model_dump_json(), 1.0) for m in labels)
        assert view_ids(store) == ["a2", "late", "free"]
        store.append([taken_labels_record("r0", ["a2"], key, 2.0)])
        store.append([unanswered_queries_record("r0", ["q1", "q3"], key, 2.0)])
        assert view_ids(store) == ["a2", "free"]
        store.append([unanswered_queries_record("r1", ["q2"], key, 3.0)])  # another robot's
        assert view_ids(store) == ["a2", "free"]


@pytest.mark.zenoh
def test_a_robot_forgets_what_every_collector_holds_and_still_delivers_the_rest(
    make_bus: BusFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every CONFIRM_EVERY summaries the robot asks the collectors what they hold and keeps
    only the rest (and the ids of the answers it forgot); at its end every collector has all."""
    import services.learner.service as learner_service
    from schemas.messages import EpisodeSummary

    monkeypatch.setattr(learner_service, "CONFIRM_EVERY", 4)
    robot, launcher = make_bus("learner", "r0"), make_bus("launcher", "launcher")
    collector = Collector()
    keys = launcher.keys
    launcher.subscribe(keys.episode("*"), EpisodeSummary, collector.on_episode)
    launcher.subscribe(keys.label("*", "*"), FeedbackLabel, collector.on_label)
    launcher.serve(keys.receipt("launcher", "*"), ReceiptRequest, collector.receipt)
    wait_served(robot, keys.receipt("launcher", "r0"))
    wait_subscribed(robot, keys.episode("r0"))
    events = BusEvents(robot, "r0")
    events.note_collectors()
    assert events.collectors == {"launcher"}

    def summary(episode: int) -> EpisodeSummary:
        return EpisodeSummary(
            robot="r0", condition="policy_shaping", episode=episode, episodes_total=10,
            return_=0.0, steps=1, total_steps=episode + 1, hazards=0, terminated=True,
            queries=0, labels_positive=0, labels_negative=0, greedy_policy=[0], wall_time_s=0.0,
        )  # fmt: skip

    taken = [answer(f"a{i}", f"q{i}") for i in range(3)]
    for label in taken:
        collector.on_label(label, LABEL_KEY)  # as the teacher's answers reach the launcher
        events.took(label)
    events.queries_sent = {"q0", "q1", "q2", "q3"}
    for episode in range(3):
        events.episode(summary(episode))
    wait_until(lambda: collector.episodes_done() == 3, "three summaries at the launcher")
    events.episode(summary(3))  # the fourth: the robot asks, and forgets what is held
    assert len(events.sent) <= 1 and events.taken == {}
    assert events.confirmed == {"a0": "q0", "a1": "q1", "a2": "q2"}
    assert events.unanswered() == ["q3"]
    for episode in range(4, 6):
        events.episode(summary(episode))
    assert events.confirm_delivery(wait_s=30)
    assert sorted(collector.episodes["r0"]) == list(range(6))
    assert sorted(collector.labels) == ["a0", "a1", "a2"]
