"""An Active AMPS decision step against a policy-shaping step, in the learner, in process.

    .venv/bin/python -m bench.bench_active [--steps 20000]

Both on CliffWalking with the model's predictions already in hand (a fixed set, as if the
trainer had just published). A policy-shaping decision is: sample the shaped action, step,
update Q. An Active AMPS decision adds what its controller does at every step: check whether a
request is due and where the model is unsure over the known states, pick the least confident
state, plan a path to it on the learned transition model when a request is due (t = 20 here),
and let the model label the action where it is confident. Target: at most 2x.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from services.learner.active import FeedbackBelief, LearnedModel, TimeThreshold
from services.learner.core import PolicyShapingAgent
from services.sim.envs import make_task


def run(steps: int, active: bool) -> float:
    task = make_task("CliffWalking-v1", seed=0)
    agent = PolicyShapingAgent(task.n_states, task.n_actions, tau=0.5, seed=0)
    belief = FeedbackBelief(task.n_states, task.n_actions)
    rng = np.random.default_rng(0)
    belief.update(rng.random((task.n_states, 4)), rng.random((task.n_states, 4)), seq=1)
    model = LearnedModel(task.n_states, task.n_actions)
    threshold = TimeThreshold("constant", start=20)
    known: set[int] = set()
    since, c = 0, 0.8
    state = task.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        if active and since >= threshold.t:
            known_arr = np.fromiter(known | {state}, dtype=np.int64)
            if belief.unsure_somewhere(known_arr, c):
                target, _ = belief.least_confident(known_arr)
                model.path(state, target)
            since = 0
        action = agent.act(state)
        out = task.step(action)
        agent.update(state, action, out.reward, out.next_state, out.terminated)
        if active:
            model.record(state, action, out.next_state)
            known.add(state)
            since += 1
            label = belief.model_label(state, action, c)
            if label is not None:
                agent.add_label(state, action, label, weight=0.5)
        state = task.reset() if out.terminated or out.truncated else out.next_state
    return (time.perf_counter() - t0) / steps * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    args = parser.parse_args()
    shaping = min(run(args.steps, False) for _ in range(3))
    active = min(run(args.steps, True) for _ in range(3))
    ratio = active / shaping
    print(f"policy-shaping decision step  {shaping:6.1f} µs")
    print(f"Active AMPS decision step     {active:6.1f} µs")
    verdict = "meets" if ratio <= 2 else "misses"
    print(f"ratio {ratio:.2f}x — {verdict} the 2x target")


if __name__ == "__main__":
    main()
