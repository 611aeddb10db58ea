"""Registers this project's environments with Gymnasium (idempotent)."""

from __future__ import annotations

import gymnasium as gym

CAUTIOUS_GRID_ID = "amps/CautiousGrid-v0"
CAUTIOUS_GRID_MAX_STEPS = 100


def register_envs() -> None:
    """Register ``amps/CautiousGrid-v0``; calling it again does nothing."""
    if CAUTIOUS_GRID_ID not in gym.registry:
        gym.register(
            id=CAUTIOUS_GRID_ID,
            entry_point="services.sim.envs.grid:CautiousGridEnv",
            max_episode_steps=CAUTIOUS_GRID_MAX_STEPS,
        )
