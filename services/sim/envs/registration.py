"""Registers this project's environments with Gymnasium (idempotent)."""

from __future__ import annotations

import gymnasium as gym

CAUTIOUS_GRID_ID = "amps/CautiousGrid-v0"
CAUTIOUS_GRID_MAX_STEPS = 100
BLOCKS_ID = "amps/Blocks-v0"
BLOCKS_SYMBOLIC_ID = "amps/BlocksSymbolic-v0"
BLOCKS_MAX_STEPS = 50


def register_envs() -> None:
    """Register this project's environments; calling it again does nothing."""
    entries = (
        (CAUTIOUS_GRID_ID, "services.sim.envs.grid:CautiousGridEnv", CAUTIOUS_GRID_MAX_STEPS),
        (BLOCKS_ID, "services.sim.envs.blocks.env:BlocksPhysicsEnv", BLOCKS_MAX_STEPS),
        (BLOCKS_SYMBOLIC_ID, "services.sim.envs.blocks.env:BlocksSymbolicEnv", BLOCKS_MAX_STEPS),
    )
    for env_id, entry_point, max_steps in entries:
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=max_steps)
