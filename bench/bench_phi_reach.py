"""How far the feedback model φ's knowledge carries on the tasks, measured against the oracle.

Out of sample, per classifier.

Run: ``.venv/bin/python -m bench.bench_phi_reach [--tasks taxi,grid] [--labels 25,75,200,600]``.
Per task, per classifier and per label count N: N labels of an oracle right with probability
`--consistency` (0.9) about (state, action) pairs drawn uniformly among the task's decision pairs
(its relevant states, less the pairs the environment declares do nothing); φ fitted on them with
the value feature ignored (value_weight 0: no Q is learning here); then over every decision
pair, against the teacher's approved actions:

- **acc**: accuracy of p > 0.5, beside **base**, the accuracy of calling every pair bad;
- **ECE**: expected calibration error of p (10 bins);
- **sure**: the share of pairs with κ ≥ c (where Active AMPS would not ask), and **acc|sure**,
  p's accuracy there (the confidence's calibration where it matters; nan where no pair is sure);
- **greedy**: the share of states whose most likely approved action (argmax p) the teacher
  approves: how often φ alone would act as the teacher does.

Mean over `--seeds` draws of the labels. No learning, no processes: a few seconds a task.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass

import numpy as np

from services.oracle.teacher import TabularModel, TeacherKind, teacher_policy
from services.sim.envs.tasks import make_task
from services.sim.messages import noop_actions
from services.trainer.model import (
    CLASSIFIER_NAMES,
    ClassifierName,
    FeedbackModel,
    accuracy_and_calibration,
)


@dataclass(frozen=True)
class Task:
    env_id: str
    kwargs: dict[str, object]
    teacher: TeacherKind


TASKS = {
    "grid": Task("amps/CautiousGrid-v0", {}, "cautious"),
    "cliff": Task("CliffWalking-v1", {}, "optimal"),
    "taxi": Task("Taxi-v4", {}, "optimal"),
    "frozenlake": Task("FrozenLake-v1", {"is_slippery": False}, "optimal"),
    "blocks": Task("amps/BlocksSymbolic-v0", {}, "optimal"),
}
"""The headline's and the tasks sweep's environments, with their studies' teachers."""


@dataclass(frozen=True)
class Reach:
    accuracy: float
    base: float
    ece: float
    sure: float
    accuracy_sure: float
    greedy: float


class Probe:
    """A task's decision pairs and its teacher's approved actions."""

    def __init__(self, task: Task) -> None:
        env = make_task(task.env_id, seed=0, **task.kwargs)
        self.name = task.env_id
        self.n_actions = env.n_actions
        self.features = env.feature_matrix()
        policy = teacher_policy(TabularModel.from_object(env.model()), task.teacher)
        self.states = np.asarray(policy.relevant_states, dtype=np.int64)
        skip = {(int(s), int(a)) for s, a in noop_actions(env, self.states.tolist())}
        self.mask = np.array(
            [[(int(s), a) not in skip for a in range(self.n_actions)] for s in self.states]
        )
        rows, actions = np.nonzero(self.mask)
        self.pairs = np.column_stack([rows, actions])
        self.truth = np.asarray(policy.approved, dtype=bool)[self.states]

    def measure(
        self, classifier: ClassifierName, n_labels: int, c: float, consistency: float, seed: int
    ) -> Reach:
        rng = np.random.default_rng(seed)
        phi = FeedbackModel(
            self.n_actions, self.features.shape[1], classifier=classifier, seed=seed, value_weight=0
        )
        for row, action in self.pairs[rng.integers(len(self.pairs), size=n_labels)]:
            approved = bool(self.truth[row, action])
            right = rng.random() < consistency
            label = 1 if approved == right else -1
            phi.add_label(self.features[self.states[row]], 0.0, int(action), label)
        phi.fit()
        p, kappa = phi.predict(self.features[self.states], np.zeros(len(self.states)))
        report = accuracy_and_calibration(p[self.mask], self.truth[self.mask])
        right_call = (p > 0.5) == self.truth
        sure = (kappa >= c) & self.mask
        choice = np.where(self.mask, p, -1.0).argmax(axis=1)
        return Reach(
            accuracy=report["accuracy"],
            base=float(np.mean(~self.truth[self.mask])),
            ece=report["ece"],
            sure=float(sure.sum() / self.mask.sum()),
            accuracy_sure=float(right_call[sure].mean()) if sure.any() else float("nan"),
            greedy=float(self.truth[np.arange(len(self.states)), choice].mean()),
        )


def mean_reach(reaches: list[Reach]) -> Reach:
    def avg(name: str) -> float:
        values = [getattr(r, name) for r in reaches if not np.isnan(getattr(r, name))]
        return float(np.mean(values)) if values else float("nan")

    return Reach(*(avg(name) for name in Reach.__dataclass_fields__))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=(__doc__ or "").splitlines()[0],
        epilog="Columns: acc, p > 0.5 right; base, calling every pair bad right; ECE; sure, "
        "the share of pairs with κ ≥ c; acc|sure, acc there (nan: none sure); greedy, the "
        "share of states whose likeliest approved action the teacher approves. "
        "docs/feedback-model.md has a table.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--tasks", default=",".join(TASKS), help=f"of {', '.join(TASKS)}")
    parser.add_argument("--labels", default="25,75,200,600", help="label counts N, comma-separated")
    parser.add_argument(
        "--classifiers",
        default="knn,bagging,logistic,svm",
        help=f"of {', '.join(CLASSIFIER_NAMES)} (gp is slow: ~1 s a fit)",
    )
    parser.add_argument("--seeds", type=int, default=5, help="draws of the labels per cell")
    parser.add_argument("--c", type=float, default=0.9, help="confidence threshold c")
    parser.add_argument("--consistency", type=float, default=0.9, help="C_T of the oracle")
    args = parser.parse_args(argv)
    try:
        tasks = [TASKS[name] for name in args.tasks.split(",")]
        counts = [int(n) for n in args.labels.split(",")]
    except (KeyError, ValueError) as exc:
        parser.error(f"bad --tasks or --labels: {exc}")
    classifiers = args.classifiers.split(",")
    unknown = [name for name in classifiers if name not in CLASSIFIER_NAMES]
    if unknown:
        parser.error(f"unknown classifier {', '.join(unknown)}: of {', '.join(CLASSIFIER_NAMES)}")
    if args.seeds < 1 or min(counts) < 1:
        parser.error("--seeds and every --labels count must be 1 or more")
    if not 0 < args.c <= 1 or not 0.5 <= args.consistency <= 1:
        parser.error("--c must lie in (0, 1] and --consistency in [0.5, 1]")
    for task in tasks:
        started = time.perf_counter()
        probe = Probe(task)
        print(
            f"\n{probe.name}: {len(probe.states)} states, {int(probe.mask.sum())} decision "
            f"pairs, {task.teacher} teacher right w.p. {args.consistency}, c = {args.c}"
        )
        header = (
            f"{'classifier':<10} {'N':>5} {'acc':>6} {'base':>6} {'ECE':>6} {'sure':>6} "
            f"{'acc|sure':>8} {'greedy':>7}"
        )
        print(header)
        print("-" * len(header))
        for classifier in classifiers:
            for n in counts:
                r = mean_reach(
                    [
                        probe.measure(classifier, n, args.c, args.consistency, seed)
                        for seed in range(args.seeds)
                    ]
                )
                print(
                    f"{classifier:<10} {n:>5} {r.accuracy:>6.3f} {r.base:>6.3f} {r.ece:>6.3f} "
                    f"{r.sure:>6.3f} {r.accuracy_sure:>8.3f} {r.greedy:>7.3f}"
                )
                sys.stdout.flush()
        print(f"({time.perf_counter() - started:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
