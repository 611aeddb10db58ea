"""Figures of the blocks task: physics actions/s, symbolic transitions/s, render time, the
symbolic/physics agreement, and the physics push-off rate against the symbolic probability.

Run: ``.venv/bin/python -m bench.bench_blocks [--agreement-n 500] [--calibration-n 1000]``.
"""

from __future__ import annotations

import argparse
import math
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from services.sim.envs import BLOCKS_SYMBOLIC_ID, make_task
from services.sim.envs.blocks import (
    ACTIONS,
    PUSH_OFF_PROB,
    BlocksPhysicsEnv,
    BlocksSymbolicEnv,
    calibrate_push_off,
    encode_png,
)
from services.sim.envs.blocks.agreement import compare_modes
from services.sim.envs.blocks.symbolic import preconditions_hold


def physics_actions_per_second(n: int, seed: int) -> tuple[float, float, float]:
    """(actions/s, mj steps per action, mj steps/s) over ``n`` random sensible actions."""
    env = BlocksPhysicsEnv()
    rng = np.random.default_rng(seed)
    state, _ = env.reset(seed=seed)
    steps = 0
    start = time.perf_counter()
    for _ in range(n):
        config = env.world.configs[state]
        valid = [a for a in range(env.nA) if preconditions_hold(config, ACTIONS[a])]
        state, _, terminated, _, info = env.step(int(rng.choice(valid)))
        steps += info["mj_steps"]
        if terminated:
            state, _ = env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return n / elapsed, steps / n, steps / elapsed


def symbolic_transitions_per_second(n: int, seed: int) -> tuple[float, float]:
    """(raw env steps/s, DiscreteTask steps/s) over uniformly random actions."""
    env = BlocksSymbolicEnv()
    env.reset(seed=seed)
    actions = np.random.default_rng(seed).integers(env.nA, size=n).tolist()
    start = time.perf_counter()
    for action in actions:
        if env.step(action)[2]:
            env.reset()
    raw = n / (time.perf_counter() - start)
    task = make_task(BLOCKS_SYMBOLIC_ID, seed=seed)
    task.reset()
    m = n // 10
    start = time.perf_counter()
    for action in actions[:m]:
        out = task.step(action)
        if out.terminated or out.truncated:
            task.reset()
    wrapped = m / (time.perf_counter() - start)
    return raw, wrapped


def render_milliseconds(frames: int) -> tuple[float, float]:
    """(ms per 320x240 frame, ms per PNG encode)."""
    env = BlocksPhysicsEnv()
    env.reset(seed=0)
    image = env.render_rgb(320, 240)
    start = time.perf_counter()
    for _ in range(frames):
        image = env.render_rgb(320, 240)
    frame_ms = 1000 * (time.perf_counter() - start) / frames
    start = time.perf_counter()
    for _ in range(frames):
        encode_png(image)
    png_ms = 1000 * (time.perf_counter() - start) / frames
    env.close()
    return frame_ms, png_ms


def main(agreement_n: int, calibration_n: int, seed: int) -> None:
    actions_s, steps_per_action, steps_s = physics_actions_per_second(200, seed)
    print(
        f"physics: {actions_s:.1f} high-level actions/s (target >= 25); "
        f"{steps_per_action:.0f} mj_steps per action; {steps_s:,.0f} mj_steps/s"
    )
    raw, wrapped = symbolic_transitions_per_second(300_000, seed)
    print(
        f"symbolic: {raw:,.0f} transitions/s (env.step; target >= 100,000); "
        f"{wrapped:,.0f}/s through DiscreteTask and Gymnasium's wrappers"
    )
    frame_ms, png_ms = render_milliseconds(30)
    print(
        f"render: {frame_ms:.1f} ms per 320x240 frame (MUJOCO_GL={os.environ['MUJOCO_GL']}, "
        f"shadows off); PNG encode {png_ms:.1f} ms"
    )
    started = time.perf_counter()
    report = compare_modes(agreement_n, seed=seed)
    print(f"({agreement_n} random transitions in {time.perf_counter() - started:.1f} s)")
    print("\n".join(report.lines()))
    share, falls = calibrate_push_off(calibration_n, seed=seed)
    half_width = 1.96 * math.sqrt(max(share * (1 - share), 1e-12) / calibration_n)
    print(
        f"push-off: {falls}/{calibration_n} physics pushes into the pad fell = {share:.4f} "
        f"± {half_width:.4f} (95%); the symbolic model uses {PUSH_OFF_PROB}"
    )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--agreement-n", type=int, default=500, help="random transitions")
    parser.add_argument("--calibration-n", type=int, default=1000, help="pushes into the pad")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    main(args.agreement_n, args.calibration_n, args.seed)
