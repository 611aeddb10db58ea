"""The tabletop blocks task: a symbolic model, a MuJoCo physics world and their Gymnasium envs.

Importing this package does not import MuJoCo; building the physics environment does.
"""

from services.sim.envs.blocks.env import (
    BlocksEnv,
    BlocksPhysicsEnv,
    BlocksSymbolicEnv,
    calibrate_push_off,
    encode_png,
)
from services.sim.envs.blocks.symbolic import (
    ACTION_NAMES,
    ACTIONS,
    BLOCKS,
    GOAL,
    PUSH_OFF_PROB,
    START,
    Action,
    BlocksWorld,
)

__all__ = [
    "ACTIONS",
    "ACTION_NAMES",
    "BLOCKS",
    "GOAL",
    "PUSH_OFF_PROB",
    "START",
    "Action",
    "BlocksEnv",
    "BlocksPhysicsEnv",
    "BlocksSymbolicEnv",
    "BlocksWorld",
    "calibrate_push_off",
    "encode_png",
]
