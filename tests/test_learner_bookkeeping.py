"""What a learner keeps for its receipts stays bounded over a long run.

The 32-robot soak (docs/deploy.md, section 9) found policy-shaping learners growing by ~1.8 KB
of RSS per label they took, after their summaries and answers were already forgotten once every
collector held them: tracemalloc showed what was left, every query id the robot had sent
(`BusTeacher.queries_sent`) and the two ids of every answer forgotten (`BusEvents.confirmed`),
kept to name the unanswered queries at the end. Now a query is forgotten with its confirmed
answer, so the robot keeps only what is in flight, not yet held everywhere, or never answered,
and still sends again what a collector lacks and names, once done, what got no answer.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any, cast

import pytest

from amps.results import Collector
from schemas import Keys
from schemas.messages import (
    EpisodeSummary,
    FeedbackQuery,
    ReceiptRequest,
    TakenLabels,
)
from services.learner.robot import LabelInbox
from services.learner.service import BusEvents, BusTeacher
from tests.conftest import BusFactory
from tests.helpers import wait_served, wait_subscribed, wait_until
from tests.test_label_accounting import answer

LABELS = 600
"""Labels the robot takes in the long run (each answers its own query)."""
PER_EPISODE = 3
CONFIRM_EVERY = 5
"""Summaries between two rounds of receipts (the service's is 100)."""
BOUND = 4 * CONFIRM_EVERY * PER_EPISODE
"""The most ids a robot may hold at once here, whatever LABELS: a round's answers, their
queries and the last round's ids, its summaries, and the odd ones below (not one per label)."""
LABEL_KEY = "amps/t/teacher/oracle/label/r0"


def summary(episode: int) -> EpisodeSummary:
    return EpisodeSummary(
        robot="r0", condition="policy_shaping", episode=episode, episodes_total=10**6,
        return_=0.0, steps=PER_EPISODE, total_steps=PER_EPISODE * (episode + 1), hazards=0,
        terminated=True, queries=PER_EPISODE, labels_positive=PER_EPISODE, labels_negative=0,
        greedy_policy=[0], wall_time_s=0.0,
    )  # fmt: skip


def held(events: BusEvents) -> int:
    """Everything the robot keeps per message for its receipts."""
    return (
        len(events.sent)
        + len(events.taken)
        + len(events.confirmed)
        + len(events.refused)
        + len(events.queries_sent)
    )


@pytest.mark.zenoh
def test_a_robots_receipt_bookkeeping_stays_bounded_and_still_delivers_everything(
    make_bus: BusFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    import services.learner.service as learner_service

    monkeypatch.setattr(learner_service, "CONFIRM_EVERY", CONFIRM_EVERY)
    robot, launcher = make_bus("learner", "r0"), make_bus("launcher", "launcher")
    collector = Collector()
    keys = launcher.keys
    launcher.subscribe(keys.episode("*"), EpisodeSummary, collector.on_episode)
    launcher.subscribe(keys.taken_labels("*"), TakenLabels, collector.on_taken)
    launcher.serve(keys.receipt("launcher", "*"), ReceiptRequest, collector.receipt)
    wait_served(robot, keys.receipt("launcher", "r0"))
    wait_subscribed(robot, keys.episode("r0"))
    wait_subscribed(robot, keys.taken_labels("r0"))
    events = BusEvents(robot, "r0")
    events.note_collectors()
    inbox = LabelInbox(on_taken=events.took, on_refused=events.refuse)

    events.asked("q-lost")  # never answered: kept, and named unanswered at the end
    most = 0
    for i in range(LABELS):
        events.asked(f"q{i}")
        label = answer(f"a{i}", f"q{i}")
        if i != LABELS // 2:  # one answer the launcher never heard: sent again at the end
            collector.on_label(label, LABEL_KEY)
        inbox.on_label(label)
        if i == 10:  # a second answer to an answered query: refused, and the launcher told
            inbox.on_label(answer("dup", "q3", -1))
        inbox.drain()
        if i % PER_EPISODE == PER_EPISODE - 1:
            episode = i // PER_EPISODE
            events.episode(summary(episode))
            # the next round's receipts find every summary so far (deterministic rounds)
            wait_until(lambda n=episode + 1: len(collector.episodes["r0"]) == n, "the summary")
        most = max(most, held(events))
    assert inbox.received == LABELS and inbox.duplicates == 1
    assert most <= BOUND, f"the robot held {most} ids at once for {LABELS} labels"
    assert "q-lost" in events.queries_sent and "dup" not in events.refused  # told, forgotten
    assert f"a{LABELS // 2}" in events.taken  # the launcher lacks it: kept to send again

    assert events.confirm_delivery(wait_s=30)
    assert len(collector.episodes["r0"]) == LABELS // PER_EPISODE
    assert sorted(collector.labels) == sorted(f"a{i}" for i in range(LABELS))
    assert events.unanswered() == ["q-lost"]


def test_a_late_answer_reopens_its_query_even_once_every_collector_held_it() -> None:
    """An answer taken in but not applied by the robot's end is refused; its query counts as
    unanswered though its answer was confirmed (and its query forgotten) before."""
    events = BusEvents.__new__(BusEvents)  # only its bookkeeping: no bus
    events.taken, events.refused, events.confirmed, events.queries_sent = {}, set(), {}, set()
    events.asked("q1")
    events.took(answer("a1", "q1"))
    del events.taken["a1"]  # what a round of receipts does, all collectors holding it
    events.queries_sent.discard("q1")
    assert events.unanswered() == []
    events.refuse(answer("a1", "q1"), taken=True)
    assert events.unanswered() == ["q1"]
    events.refuse(answer("other", "q2"))  # never taken: no query of the robot's opens
    assert events.unanswered() == ["q1"]


def test_the_teacher_port_reports_each_query_once_however_often_it_is_sent() -> None:
    sent: list[str] = []
    asked: list[str] = []
    bus = SimpleNamespace(keys=Keys("t"), publish=lambda key, message: sent.append(key))
    spec = SimpleNamespace(robot="r0")
    teacher = BusTeacher(cast(Any, bus), cast(Any, spec), asked=asked.append)
    query = FeedbackQuery(robot="r0", episode=0, step=0, total_steps=0, state=0, action=1)
    teacher.send_query(query)
    teacher.send_query(query)  # sent again: the teacher had not answered
    teacher.send_query(
        FeedbackQuery(robot="r0", episode=0, step=1, total_steps=1, state=1, action=0)
    )
    assert len(sent) == 3 and len(asked) == 2 and asked[0] == query.query_id
