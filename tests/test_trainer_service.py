"""The trainer service over in-process Zenoh: a fake learner feeds it, its predictions come back."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Generic, TypeVar

import numpy as np
import pytest

from schemas.messages import (
    FeatureTable,
    FeedbackLabel,
    FeedbackPredictions,
    Message,
    ModelReport,
    TeacherPolicy,
    TeacherPolicyRequest,
    ValueSnapshot,
)
from schemas.study import TrainerSpec
from services.bus import Bus
from services.trainer.model import DEFAULT_CLASSIFIER
from services.trainer.service import Trainer, run
from tests.conftest import BusFactory
from tests.helpers import WAIT_S

pytestmark = pytest.mark.zenoh

SIDE = 5
N_STATES = SIDE * SIDE
N_ACTIONS = 4
APPROVED = 1
"""The teacher's rule: action 1 is approved everywhere, the others nowhere."""
LABELLED = (0, 1, SIDE, SIDE + 1)
"""States labelled in the tests: the top-left corner; state N_STATES - 1 is far from them."""
FAR = N_STATES - 1

M = TypeVar("M", bound=Message)


def feature_table(robot: str = "r0") -> FeatureTable:
    rows, cols = np.divmod(np.arange(N_STATES), SIDE)
    features = np.column_stack([rows, cols]) / (SIDE - 1)
    return FeatureTable(
        robot=robot, n_actions=N_ACTIONS, feature_names=["row", "col"], features=features.tolist()
    )


def label(state: int, action: int, robot: str = "r0", **extra: object) -> FeedbackLabel:
    sign = 1 if action == APPROVED else -1
    return FeedbackLabel(
        robot=robot, teacher="oracle", state=state, action=action, label=sign, **extra
    )


def rule_labels(robot: str = "r0") -> list[FeedbackLabel]:
    return [label(s, a, robot) for s in LABELLED for a in range(N_ACTIONS)]


def values_seq_is(seq: int) -> Callable[[FeedbackPredictions], bool]:
    return lambda m: m.values_seq == seq


class Inbox(Generic[M]):
    """Messages of one type arriving on a key, with a wait for the first one that matches."""

    def __init__(self, bus: Bus, key: str, cls: type[M]) -> None:
        self.messages: list[M] = []
        self._changed = threading.Condition()
        bus.subscribe(key, cls, self._add)

    def _add(self, message: M, _key: str) -> None:
        with self._changed:
            self.messages.append(message)
            self._changed.notify_all()

    def wait_for(self, check: Callable[[M], bool], timeout: float = WAIT_S) -> M:
        deadline = time.monotonic() + timeout
        seen = 0
        with self._changed:
            while True:
                for message in self.messages[seen:]:
                    if check(message):
                        return message
                seen = len(self.messages)
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no matching message in {timeout} s: {self.last}")
                self._changed.wait(left)

    @property
    def last(self) -> M | None:
        with self._changed:
            return self.messages[-1] if self.messages else None


class FakeLearner:
    """What a learner sends the trainer, and what it hears back."""

    def __init__(self, bus: Bus, robot: str = "r0", trainer: str = "trainer") -> None:
        self.bus = bus
        self.robot = robot
        self.keys = bus.keys
        self.predictions = Inbox(bus, self.keys.predictions(trainer, robot), FeedbackPredictions)
        self.reports = Inbox(bus, self.keys.model_report(trainer, robot), ModelReport)

    def send_features(self) -> FeedbackPredictions:
        """Publish the feature table until predictions answer it (the trainer may be starting)."""
        start = len(self.predictions.messages)
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            self.bus.publish(self.keys.features(self.robot), feature_table(self.robot))
            try:
                return self.predictions.wait_for(
                    lambda _m: len(self.predictions.messages) > start, timeout=0.3
                )
            except AssertionError:
                continue
        raise AssertionError("the trainer never answered the feature table")

    def send_values(self, seq: int, values: list[float] | None = None) -> None:
        snapshot = ValueSnapshot(
            robot=self.robot,
            seq=seq,
            total_steps=seq * 25,
            values=values if values is not None else [0.1 * seq] * N_STATES,
            known_states=list(range(N_STATES)),
        )
        self.bus.publish(self.keys.values(self.robot), snapshot)

    def send_labels(self, labels: list[FeedbackLabel]) -> None:
        for item in labels:
            self.bus.publish(self.keys.label("oracle", item.robot), item)


@contextmanager
def running_trainer(
    make_bus: BusFactory, teacher: str | None = None, spec: TrainerSpec | None = None
) -> Iterator[tuple[Bus, threading.Thread]]:
    """The trainer service in a thread on its own session; stopped and joined at the end."""
    bus = make_bus("trainer", "trainer")
    stop = threading.Event()
    trainers: list[Trainer] = []
    thread = threading.Thread(
        target=lambda: trainers.append(run(bus, spec or TrainerSpec(), 0.8, teacher, stop)),
        daemon=True,
    )
    thread.start()
    try:
        yield bus, thread
    finally:
        stop.set()
        thread.join(timeout=10.0)
        bus.close()
        assert not thread.is_alive(), "the trainer did not stop"
        assert trainers and trainers[0].predictions_published > 0


@pytest.fixture
def learner(make_bus: BusFactory) -> FakeLearner:
    return FakeLearner(make_bus("learner", "r0"))


def as_arrays(message: FeedbackPredictions) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(message.p), np.asarray(message.kappa)


def test_uniform_until_both_kinds_then_learns_the_rule(
    make_bus: BusFactory, learner: FakeLearner
) -> None:
    with running_trainer(make_bus):
        first = learner.send_features()
        p, kappa = as_arrays(first)
        assert first.values_seq == -1 and first.labels_used == 0
        assert first.classifier == DEFAULT_CLASSIFIER and first.trainer == "trainer"
        assert p.shape == kappa.shape == (N_STATES, N_ACTIONS)
        assert np.all(p == 0.5) and np.all(kappa == 0.0)

        positives = [label(s, APPROVED) for s in LABELLED]
        learner.send_labels(positives)
        only_positive = learner.predictions.wait_for(lambda m: m.labels_used == len(positives))
        p, kappa = as_arrays(only_positive)
        assert np.all(p == 0.5) and np.all(kappa == 0.0)

        learner.send_labels([lbl for lbl in rule_labels() if lbl.action != APPROVED])
        learned = learner.predictions.wait_for(lambda m: m.labels_used == len(rule_labels()))
        p, kappa = as_arrays(learned)
        labelled = list(LABELLED)
        assert np.all(p[labelled, APPROVED] > 0.5)
        assert np.all(np.delete(p[labelled], APPROVED, axis=1) < 0.5)
        assert kappa[labelled].min() > kappa[FAR].max()
        assert learned.seq > only_positive.seq > first.seq

        report = learner.reports.wait_for(lambda m: m.labels_used == len(rule_labels()))
        assert report.accuracy is None and report.brier is None and report.ece is None
        assert report.threshold == 0.8 and 0.0 <= report.confident_share <= 1.0
        assert report.fit_ms > 0


def test_new_values_alone_refresh_the_predictions(
    make_bus: BusFactory, learner: FakeLearner
) -> None:
    with running_trainer(make_bus):
        learner.send_features()
        learner.send_labels(rule_labels())
        fitted = learner.predictions.wait_for(lambda m: m.labels_used == len(rule_labels()))
        for seq in (1, 2):
            learner.send_values(seq)
            fresh = learner.predictions.wait_for(values_seq_is(seq))
            assert fresh.seq > fitted.seq and fresh.labels_used == fitted.labels_used
            fitted = fresh
        # A label's value is the state's latest value: v = 0.2 now, unlike the first labels'.
        learner.send_labels([label(LABELLED[0], APPROVED)])
        after = learner.predictions.wait_for(lambda m: m.labels_used == len(rule_labels()) + 1)
        assert after.values_seq == 2


def test_a_label_received_twice_counts_once(make_bus: BusFactory, learner: FakeLearner) -> None:
    with running_trainer(make_bus):
        learner.send_features()
        labels = rule_labels()
        learner.send_labels(labels + labels[:5])
        unanswered = label(FAR, 0)
        learner.send_labels([unanswered.model_copy(update={"label": None})])
        learner.send_labels([label(FAR, 0)])  # a fresh id: counted
        done = learner.predictions.wait_for(lambda m: m.labels_used == len(labels) + 1)
        time.sleep(0.3)
        last = learner.predictions.last
        assert last is not None and last.labels_used == done.labels_used


def test_a_burst_of_labels_is_fitted_in_few_fits(
    make_bus: BusFactory, learner: FakeLearner
) -> None:
    rng = np.random.default_rng(0)
    burst = [label(int(s), int(a)) for s, a in rng.integers((N_STATES, N_ACTIONS), size=(300, 2))]
    with running_trainer(make_bus):
        learner.send_features()
        learner.send_labels(burst)
        learner.predictions.wait_for(lambda m: m.labels_used == len(burst))
        fits = {m.labels_used for m in learner.predictions.messages}
        assert len(fits) < len(burst) / 3, sorted(fits)


def test_bad_input_is_rejected_and_the_service_goes_on(
    make_bus: BusFactory, learner: FakeLearner
) -> None:
    keys = learner.keys
    with running_trainer(make_bus) as (trainer_bus, _):
        learner.send_features()
        # A label for a robot with no feature table yet waits for it.
        other = FakeLearner(learner.bus, robot="r1")
        other.send_labels([label(0, APPROVED, robot="r1")])
        learner.send_labels(
            [
                label(N_STATES, APPROVED),  # state out of range
                label(0, N_ACTIONS),  # action out of range
                label(0, APPROVED, robot="r1").model_copy(update={"label_id": "x"}),
            ]
        )
        learner.bus.publish(keys.label("oracle", "r0"), label(0, 0, robot="r1"))  # wrong key
        learner.send_values(1, values=[0.0] * (N_STATES - 1))  # wrong size
        for key in (keys.features("r0"), keys.values("r0"), keys.label("oracle", "r0")):
            learner.bus.session.put(key, b"\x00garbage")
        deadline = time.monotonic() + WAIT_S
        while trainer_bus.rejected_total < 7 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert trainer_bus.rejected_total == 7, trainer_bus.rejected
        learner.send_values(2)
        alive = learner.predictions.wait_for(values_seq_is(2))
        assert alive.labels_used == 0
        # The waiting labels are used once r1's table arrives.
        first = other.send_features()
        assert first.robot == "r1"
        other.predictions.wait_for(lambda m: m.labels_used == 2)


def test_report_against_the_oracle(make_bus: BusFactory, learner: FakeLearner) -> None:
    asked: list[str] = []

    def describe(request: TeacherPolicyRequest, _key: str) -> TeacherPolicy:
        asked.append(request.robot)
        return TeacherPolicy(
            robot=request.robot,
            teacher="oracle",
            kind="optimal",
            approved=[[APPROVED]] * N_STATES,
            path=[0],
            relevant_states=list(range(N_STATES)),
            expected_return=1.0,
        )

    learner.bus.serve(learner.keys.teacher_policy("oracle", "*"), TeacherPolicyRequest, describe)
    with running_trainer(make_bus, teacher="oracle"):
        learner.send_features()
        learner.send_values(1)
        learner.predictions.wait_for(values_seq_is(1))
        learner.send_labels(rule_labels())
        report = learner.reports.wait_for(
            lambda m: m.accuracy is not None and m.labels_used == len(rule_labels())
        )
        assert report.accuracy is not None and report.accuracy > 0.75  # 0.75: uniform p
        assert report.brier is not None and report.ece is not None
        assert report.labels_used == len(rule_labels()) and report.trainer == "trainer"
    assert asked == ["r0"]


def test_a_restarted_trainer_catches_up(make_bus: BusFactory, learner: FakeLearner) -> None:
    with running_trainer(make_bus):
        learner.send_features()
        learner.send_labels(rule_labels())
        learner.predictions.wait_for(lambda m: m.labels_used == len(rule_labels()))
    before = learner.predictions.messages[-1]
    learner.send_values(5)
    time.sleep(0.2)  # a while for an answer that must not come
    # nobody is training (a last prediction of the stopped trainer may still come in)
    assert not any(m.values_seq == 5 for m in learner.predictions.messages)
    with running_trainer(make_bus):
        again = learner.send_features()  # the learner's periodic re-publication
        assert again.labels_used == 0
        assert again.seq > before.seq  # newer, to a learner that keeps the highest seq
        learner.send_values(6)
        learner.predictions.wait_for(values_seq_is(6))
        learner.send_labels(rule_labels())
        learned = learner.predictions.wait_for(lambda m: m.labels_used == len(rule_labels()))
        assert np.asarray(learned.p)[0, APPROVED] > 0.5


def test_other_classifiers_by_name(make_bus: BusFactory, learner: FakeLearner) -> None:
    spec = TrainerSpec(classifier="knn", options={"knn_k": 3})
    with running_trainer(make_bus, spec=spec):
        learner.send_features()
        learner.send_labels(rule_labels())
        learned = learner.predictions.wait_for(lambda m: m.labels_used == len(rule_labels()))
        assert learned.classifier == "knn"
        assert np.asarray(learned.p)[0, APPROVED] > 0.5


def test_bad_options_are_refused_before_starting() -> None:
    from services.trainer.cli import main

    with pytest.raises(SystemExit, match="knn_k must be"):
        main(["--study", "s", "--classifier", "knn", "--options", '{"knn_k": 0}'])
    with pytest.raises(SystemExit, match="unknown option"):
        main(["--study", "s", "--options", '{"nope": 1}'])
    with pytest.raises(SystemExit, match="JSON object"):
        main(["--study", "s", "--options", "[1]"])


def test_the_process_stops_cleanly_on_sigterm(endpoint: str) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.trainer", "--study", "t", "--listen", endpoint],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stderr is not None
        line = proc.stderr.readline()
        assert f"trainer trainer ({DEFAULT_CLASSIFIER}) for study t" in line, line
        proc.terminate()
        _, err = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "trainer stopped" in err and "Traceback" not in err
