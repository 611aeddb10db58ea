"""Bench of the trainer service: one more label to fresh predictions over Zenoh, at 1,000 labels.

Run: ``.venv/bin/python -m bench.bench_trainer``. A fake learner and the trainer service (in a
thread) each have a Zenoh session on loopback in this process. The world is bench_feedback_model's
50 × 50 grid (2,500 states × 4 actions = 10,000 pairs), its teacher right with probability 0.9,
its values drifting as if Q were learning. After 1,000 labels, each repetition sends a value
snapshot (and waits for its refresh, untimed), then publishes one label and times until the
predictions trained on it arrive, decoded. Target: p50 ≤ 100 ms for the default classifier.
"""

from __future__ import annotations

import argparse
import gc
import threading
import time

import numpy as np

from bench import percentile
from bench.bench_feedback_model import N_ACTIONS, SIDE, TARGET_MS, GridWorld
from schemas.messages import (
    FeatureTable,
    FeedbackLabel,
    FeedbackPredictions,
    ModelReport,
    ValueSnapshot,
)
from schemas.study import TrainerSpec
from services.bus import Bus, ZenohOptions, held_tcp_endpoint
from services.trainer.model import CLASSIFIER_NAMES, DEFAULT_CLASSIFIER, ClassifierName
from services.trainer.service import run

ROBOT = "r0"
WAIT_S = 60.0
VALUES_EVERY = 10
"""Labels between two value snapshots while the first labels are sent."""


class Latest:
    """The newest predictions (only: keeping them all makes the garbage collector slow), the
    reports, and a wait for predictions that match."""

    def __init__(self) -> None:
        self.last: FeedbackPredictions | None = None
        self.reports: list[ModelReport] = []
        self.changed = threading.Condition()

    def on_predictions(self, message: FeedbackPredictions, _key: str) -> None:
        with self.changed:
            self.last = message
            self.changed.notify_all()

    def on_report(self, message: ModelReport, _key: str) -> None:
        with self.changed:
            self.reports.append(message)

    def wait_for(self, labels_used: int = -1, values_seq: int = -1) -> FeedbackPredictions:
        deadline = time.monotonic() + WAIT_S
        with self.changed:
            while True:
                last = self.last
                if (
                    last is not None
                    and last.labels_used >= labels_used
                    and last.values_seq >= values_seq
                ):
                    return last
                if not self.changed.wait(deadline - time.monotonic()):
                    raise TimeoutError(f"no predictions with {labels_used} labels: {last}")


class FakeLearner:
    def __init__(self, bus: Bus, world: GridWorld, rng: np.random.Generator) -> None:
        self.bus = bus
        self.world = world
        self.rng = rng
        self.labels_sent = 0
        self.values_seq = 0

    def features(self) -> FeatureTable:
        return FeatureTable(
            robot=ROBOT,
            n_actions=N_ACTIONS,
            feature_names=["row", "col", "hazard_distance"],
            features=self.world.features.tolist(),
        )

    def send_values(self) -> None:
        self.values_seq += 1
        values = self.world.values_at(self.labels_sent)
        values = values + self.rng.normal(0.0, 0.01, values.shape)
        snapshot = ValueSnapshot(
            robot=ROBOT,
            seq=self.values_seq,
            total_steps=self.values_seq * 25,
            values=values.tolist(),
            known_states=list(range(values.size)),
        )
        self.bus.publish(self.bus.keys.values(ROBOT), snapshot)

    def send_label(self) -> None:
        state = int(self.rng.integers(SIDE * SIDE))
        action = int(self.rng.integers(N_ACTIONS))
        correct = self.rng.random() < 0.9
        sign = 1 if bool(self.world.approved[state, action]) == correct else -1
        label = FeedbackLabel(robot=ROBOT, teacher="oracle", state=state, action=action, label=sign)
        self.bus.publish(self.bus.keys.label("oracle", ROBOT), label)
        self.labels_sent += 1


def bench(classifier: ClassifierName, n_labels: int, repetitions: int) -> dict[str, float]:
    with held_tcp_endpoint() as endpoint:  # held until this session listens on it
        learner_bus = Bus(ZenohOptions(listen=[endpoint]), "bench", "learner", ROBOT)
    trainer_bus = Bus(ZenohOptions(connect=[endpoint]), "bench", "trainer", "trainer")
    stop = threading.Event()
    spec = TrainerSpec(classifier=classifier)
    thread = threading.Thread(target=run, args=(trainer_bus, spec, 0.8, None, stop), daemon=True)
    latest = Latest()
    keys = learner_bus.keys
    subscribers = [
        learner_bus.subscribe(
            keys.predictions("trainer", ROBOT), FeedbackPredictions, latest.on_predictions
        ),
        learner_bus.subscribe(keys.model_report("trainer", ROBOT), ModelReport, latest.on_report),
    ]
    learner = FakeLearner(learner_bus, GridWorld(), np.random.default_rng(1))
    gc.freeze()  # as the trainer's main does (services/trainer/cli.py)
    try:
        thread.start()
        while latest.last is None:  # the trainer may not have subscribed yet
            learner_bus.publish(keys.features(ROBOT), learner.features())
            time.sleep(0.2)
        for i in range(n_labels):
            if i % VALUES_EVERY == 0:
                learner.send_values()
            learner.send_label()
        latest.wait_for(labels_used=n_labels, values_seq=learner.values_seq)
        times_ms = []
        for _ in range(repetitions):
            learner.send_values()
            latest.wait_for(values_seq=learner.values_seq)
            start = time.perf_counter()
            learner.send_label()
            latest.wait_for(labels_used=learner.labels_sent)
            times_ms.append((time.perf_counter() - start) * 1e3)
        fit_ms = [r.fit_ms for r in latest.reports[-repetitions:]]
    finally:
        stop.set()
        thread.join(timeout=10.0)
        for subscriber in subscribers:
            subscriber.undeclare()
        trainer_bus.close()
        learner_bus.close()
    return {
        "p50": percentile(times_ms, 50),
        "p99": percentile(times_ms, 99),
        "fit_p50": float(np.median(fit_ms)),
    }


def main(n_labels: int, repetitions: int, names: list[ClassifierName]) -> None:
    print(
        f"trainer service over Zenoh: {SIDE * SIDE} states × {N_ACTIONS} actions = "
        f"{SIDE * SIDE * N_ACTIONS} pairs, {n_labels} labels, {repetitions} timed labels"
    )
    header = f"{'classifier':<10} {'fit+predict p50':>16} {'label→predictions p50':>22} {'p99':>9}"
    print(header)
    print("-" * len(header))
    results = {}
    for name in names:
        r = bench(name, n_labels, repetitions)
        results[name] = r
        print(f"{name:<10} {r['fit_p50']:>14.1f}ms {r['p50']:>20.1f}ms {r['p99']:>7.1f}ms")
    if DEFAULT_CLASSIFIER in results:
        p50 = results[DEFAULT_CLASSIFIER]["p50"]
        verdict = "meets" if p50 <= TARGET_MS else "MISSES"
        print(
            f"default {DEFAULT_CLASSIFIER!r}: label to fresh predictions p50 {p50:.1f} ms "
            f"{verdict} the {TARGET_MS:.0f} ms target"
        )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--labels", type=int, default=1000, help="labels before timing")
    parser.add_argument("--repetitions", type=int, default=30, help="timed labels")
    parser.add_argument(
        "--classifiers",
        nargs="*",
        default=[DEFAULT_CLASSIFIER],
        choices=CLASSIFIER_NAMES,
        help=f"classifiers to time (default: {DEFAULT_CLASSIFIER})",
    )
    args = parser.parse_args()
    main(args.labels, args.repetitions, args.classifiers)
