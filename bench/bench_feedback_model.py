"""Bench of the feedback model φ: fresh predictions after one more label, at 1,000 labels.

Run: ``.venv/bin/python -m bench.bench_feedback_model``. A synthetic 50 × 50 grid world (features:
normalised row, col, distance to a hazard row; 4 actions) gives 10,000 (state, action) pairs. The
teacher approves the actions that move towards the goal corner and avoid the hazard row, and is
right with probability 0.9. Values drift as if Q were learning, so nearly every labelled input is
distinct (the worst case for merging duplicates). Per repetition: add one label, fit, predict all
pairs; the target is p50 ≤ 100 ms for the default classifier.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bench import percentile
from services.trainer.model import (
    CLASSIFIER_NAMES,
    DEFAULT_CLASSIFIER,
    ClassifierName,
    FeedbackModel,
    accuracy_and_calibration,
    confident_share,
)

TARGET_MS = 100.0
SIDE = 50
N_ACTIONS = 4  # up, right, down, left
SLOW_REPETITIONS = {"gp": 5}


class GridWorld:
    """States of a SIDE × SIDE grid with a hazard row, a goal corner and a teacher's rule."""

    def __init__(self) -> None:
        rows, cols = np.divmod(np.arange(SIDE * SIDE), SIDE)
        hazard_row = SIDE // 2
        hazard_distance = np.abs(rows - hazard_row) / (SIDE - 1)
        self.features = np.column_stack([rows / (SIDE - 1), cols / (SIDE - 1), hazard_distance])
        self.final_values = -((SIDE - 1 - rows) + (SIDE - 1 - cols)) / (SIDE - 1)
        # Approved: down or right towards (SIDE-1, SIDE-1); never step onto the hazard row.
        approved = np.zeros((SIDE * SIDE, N_ACTIONS), dtype=bool)
        approved[:, 1] = cols < SIDE - 1
        approved[:, 2] = (rows < SIDE - 1) & (rows + 1 != hazard_row)
        approved[rows == hazard_row - 1, 1] = cols[rows == hazard_row - 1] < SIDE - 1
        self.approved = approved

    def values_at(self, step: int) -> np.ndarray:
        """Values after ``step`` labels: they grow towards the final ones as Q learns."""
        return self.final_values * (1.0 - np.exp(-step / 400.0))


def labelled_model(
    world: GridWorld, name: ClassifierName, n_labels: int, rng: np.random.Generator
) -> FeedbackModel:
    model = FeedbackModel(N_ACTIONS, world.features.shape[1], classifier=name, seed=0)
    for step in range(n_labels):
        add_one_label(model, world, step, rng)
    return model


def add_one_label(
    model: FeedbackModel, world: GridWorld, step: int, rng: np.random.Generator
) -> None:
    state = int(rng.integers(SIDE * SIDE))
    action = int(rng.integers(N_ACTIONS))
    correct = rng.random() < 0.9
    approved = bool(world.approved[state, action])
    label = 1 if approved == correct else -1
    value = float(world.values_at(step)[state] + rng.normal(0.0, 0.01))
    model.add_label(world.features[state], value, action, label)


def bench(name: ClassifierName, n_labels: int, repetitions: int) -> dict[str, float]:
    rng = np.random.default_rng(1)
    world = GridWorld()
    model = labelled_model(world, name, n_labels, rng)
    model.fit()
    fit_ms, predict_ms, total_ms = [], [], []
    values = world.values_at(n_labels)
    p = kappa = np.zeros(0)
    for rep in range(repetitions):
        start = time.perf_counter()
        add_one_label(model, world, n_labels + rep, rng)
        model.fit()
        fitted = time.perf_counter()
        p, kappa = model.predict(world.features, values)
        done = time.perf_counter()
        fit_ms.append((fitted - start) * 1e3)
        predict_ms.append((done - fitted) * 1e3)
        total_ms.append((done - start) * 1e3)
    report = accuracy_and_calibration(p, world.approved)
    return {
        "fit_p50": float(np.median(fit_ms)),
        "predict_p50": float(np.median(predict_ms)),
        "total_p50": percentile(total_ms, 50),
        "total_p99": percentile(total_ms, 99),
        "repetitions": float(repetitions),
        "inputs": float(model.n_inputs),
        "accuracy": report["accuracy"],
        "ece": report["ece"],
        "confident_50": confident_share(kappa, 0.5),
    }


def main(n_labels: int, repetitions: int, names: list[ClassifierName]) -> None:
    print(
        f"feedback model φ: {SIDE * SIDE} states × {N_ACTIONS} actions = "
        f"{SIDE * SIDE * N_ACTIONS} pairs, {n_labels} labels, teacher right w.p. 0.9"
    )
    header = (
        f"{'classifier':<10} {'reps':>4} {'inputs':>6} {'fit p50':>9} {'pred p50':>9} "
        f"{'total p50':>10} {'total p99':>10} {'acc':>6} {'ECE':>6} {'κ≥0.5':>6}"
    )
    print(header)
    print("-" * len(header))
    results = {}
    for name in names:
        reps = min(repetitions, SLOW_REPETITIONS.get(name, repetitions))
        r = bench(name, n_labels, reps)
        results[name] = r
        print(
            f"{name:<10} {reps:>4} {int(r['inputs']):>6} {r['fit_p50']:>7.1f}ms "
            f"{r['predict_p50']:>7.1f}ms {r['total_p50']:>8.1f}ms {r['total_p99']:>8.1f}ms "
            f"{r['accuracy']:>6.3f} {r['ece']:>6.3f} {r['confident_50']:>6.3f}"
        )
    if DEFAULT_CLASSIFIER in results:
        p50 = results[DEFAULT_CLASSIFIER]["total_p50"]
        verdict = "meets" if p50 <= TARGET_MS else "MISSES"
        print(
            f"default {DEFAULT_CLASSIFIER!r}: fresh predictions p50 {p50:.1f} ms {verdict} "
            f"the {TARGET_MS:.0f} ms target"
        )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--labels", type=int, default=1000, help="labels before timing")
    parser.add_argument("--repetitions", type=int, default=20, help="timed repetitions")
    parser.add_argument(
        "--classifiers", nargs="*", default=list(CLASSIFIER_NAMES), choices=CLASSIFIER_NAMES
    )
    args = parser.parse_args()
    main(args.labels, args.repetitions, args.classifiers)
