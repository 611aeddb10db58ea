"""The learner's in-process speed on CliffWalking: policy-shaping steps per second.

    .venv/bin/python -m bench.bench_learner [--steps 50000]

The loop is the learner's own: choose an action from the shaped distribution, step the
environment, update Q; with a teacher, also a label per step from the oracle's core, in process.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from services.learner.core import PolicyShapingAgent
from services.oracle.teacher import OracleTeacher, TabularModel, teacher_policy
from services.sim.envs import make_task


def run(steps: int, with_teacher: bool) -> float:
    task = make_task("CliffWalking-v1", seed=0)
    agent = PolicyShapingAgent(task.n_states, task.n_actions, tau=0.5, seed=0)
    teacher = None
    if with_teacher:
        policy = teacher_policy(TabularModel.from_object(task.model()), "cautious")
        teacher = OracleTeacher(policy, 0.9, 1.0, np.random.default_rng(0))
    state = task.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        action = agent.act(state)
        out = task.step(action)
        agent.update(state, action, out.reward, out.next_state, out.terminated)
        if teacher is not None:
            label = teacher.label(state, action)
            if label is not None:
                agent.add_label(state, action, label)
        state = task.reset() if out.terminated or out.truncated else out.next_state
    return steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=50_000)
    args = parser.parse_args()
    print(f"Q-learning, in process:                 {run(args.steps, False):9,.0f} steps/s")
    print(f"policy shaping + oracle core, in process: {run(args.steps, True):7,.0f} steps/s")


if __name__ == "__main__":
    main()
