"""The learner core's speed on CliffWalking against a minimal pure-Python loop, in steps/s.

    .venv/bin/python -m bench.bench_learner [--steps 30000] [--repeats 5]

Both loops choose an action from the Boltzmann distribution shaped by the labels, step the task
(`make_task`'s own `step`), update Q and, with a teacher, take a label per step from the oracle's
core. (a) is written here with lists of lists, math.exp and random.random; (b) is
`PolicyShapingAgent`. The runs alternate (a, b, a, b, ...), since the machine may be shared:
each figure is the median over the repeats, the ratio the median of each pair's ratio.

(c) is the whole robot as the in-process engine runs it (`amps/inprocess.py`: the condition's
rule, episode bookkeeping, and with a teacher a FeedbackQuery and a FeedbackLabel message per
step, the oracle's decision and the label inbox), q_learning and policy_shaping on the same task.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import random
import statistics
import time

import numpy as np

from amps.inprocess import Engine
from schemas.messages import EpisodeSummary
from schemas.study import parse_study
from services.learner.core import PolicyShapingAgent
from services.oracle.teacher import OracleTeacher, TabularModel, teacher_policy
from services.sim.envs import make_task

ENV = "CliffWalking-v1"
ALPHA, GAMMA, TAU, C = 0.5, 0.95, 0.5, 0.9


def make_teacher(with_teacher: bool, model: object) -> OracleTeacher | None:
    if not with_teacher:
        return None
    policy = teacher_policy(TabularModel.from_object(model), "cautious")
    return OracleTeacher(policy, 0.9, 1.0, np.random.default_rng(0))


def minimal(steps: int, with_teacher: bool) -> float:
    """(a): the loop in plain Python."""
    task = make_task(ENV, seed=0)
    teacher = make_teacher(with_teacher, task.model())
    n_states, n_actions = task.n_states, task.n_actions
    q = [[0.0] * n_actions for _ in range(n_states)]
    d = [[0.0] * n_actions for _ in range(n_states)]
    lc = math.log(C / (1 - C))
    draw = random.Random(0).random
    exp, step = math.exp, task.step
    state = task.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        qs, ds = q[state], d[state]
        m = max(qs)
        if teacher is None:
            w = [exp((x - m) / TAU) for x in qs]
        else:
            w = []
            for x, y in zip(qs, ds, strict=True):
                z = y * lc
                if z >= 0:
                    f = 1.0 / (1.0 + exp(-z))
                else:
                    e = exp(z)
                    f = e / (1.0 + e)
                w.append(exp((x - m) / TAU) * f)
        u = draw() * sum(w)
        action = 0
        for wa in w:
            u -= wa
            if u < 0:
                break
            action += 1
        action = min(action, n_actions - 1)
        out = step(action)
        target = out.reward if out.terminated else out.reward + GAMMA * max(q[out.next_state])
        qs[action] += ALPHA * (target - qs[action])
        if teacher is not None:
            label = teacher.label(state, action)
            if label is not None:
                ds[action] += label
        state = task.reset() if out.terminated or out.truncated else out.next_state
    return steps / (time.perf_counter() - t0)


def learner(steps: int, with_teacher: bool) -> float:
    """(b): the same loop with the learner's core."""
    task = make_task(ENV, seed=0)
    teacher = make_teacher(with_teacher, task.model())
    agent = PolicyShapingAgent(
        task.n_states, task.n_actions, alpha=ALPHA, gamma=GAMMA, tau=TAU, consistency=C, seed=0
    )
    act, update, add_label, step = agent.act, agent.update, agent.add_label, task.step
    state = task.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        action = act(state)
        out = step(action)
        update(state, action, out.reward, out.next_state, out.terminated)
        if teacher is not None:
            label = teacher.label(state, action)
            if label is not None:
                add_label(state, action, label)
        state = task.reset() if out.terminated or out.truncated else out.next_state
    return steps / (time.perf_counter() - t0)


def whole_robot(steps: int, with_teacher: bool) -> float:
    """(c): the robot of the in-process engine, run for about `steps` steps."""
    condition = "policy_shaping" if with_teacher else "q_learning"
    study = parse_study(
        {
            "study": {"id": "bench", "episodes": 10_000},
            "env": {"id": ENV, "kwargs": {"max_episode_steps": 200}},
            "teacher": {"policy": "cautious", "consistency": 0.9},
            "learner": {"alpha": ALPHA, "gamma": GAMMA, "tau": TAU, "consistency": C},
            "robots": [{"condition": condition}],
        }
    )
    run = study.robot_runs()[0]
    engine = Engine(study, lambda _key, _message: None)
    marks: list[tuple[int, float]] = []  # (clock, time) at each episode's end, after set-up

    class Enough(Exception):
        pass

    def on_episode(summary: EpisodeSummary) -> None:
        marks.append((summary.total_steps, time.perf_counter()))
        if summary.total_steps - marks[0][0] >= steps:
            raise Enough

    with contextlib.suppress(Enough):
        engine.run_robot(run, on_episode)
    (first, t0), (last, t1) = marks[0], marks[-1]
    return (last - first) / (t1 - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=9)
    args = parser.parse_args()
    print(f"{ENV}, {args.steps:,} steps a run, median of {args.repeats} interleaved runs")
    print(f"{'loop':34s} {'(a) minimal':>12s} {'(b) learner':>12s} {'(b)/(a)':>8s}")
    for name, with_teacher in (("Q-learning", False), ("policy shaping + oracle label", True)):
        a: list[float] = []
        b: list[float] = []
        for _ in range(args.repeats):
            a.append(minimal(args.steps, with_teacher))
            b.append(learner(args.steps, with_teacher))
        ratio = statistics.median(y / x for x, y in zip(a, b, strict=True))
        ma, mb = statistics.median(a), statistics.median(b)
        print(f"{name:34s} {ma:12,.0f} {mb:12,.0f} {ratio:7.2f}x")
    print(f"{'whole robot (c), in process':34s} {'(c)':>12s} {'(c)/(a)':>12s}")
    for name, with_teacher in (("q_learning", False), ("policy_shaping", True)):
        a, c = [], []
        for _ in range(max(3, args.repeats // 3)):
            a.append(minimal(args.steps, with_teacher))
            c.append(whole_robot(args.steps, with_teacher))
        ratio = statistics.median(y / x for x, y in zip(a, c, strict=True))
        print(f"{name:34s} {statistics.median(c):12,.0f} {ratio:11.2f}x")


if __name__ == "__main__":
    main()
