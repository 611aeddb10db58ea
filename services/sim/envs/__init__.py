"""Discrete environments for the simulator: our cautious grid, the blocks task, each task's
declaration (specs.py) and the task wrapper that serves it (tasks.py)."""

from services.sim.envs.grid import CautiousGridEnv, InvalidLayoutError
from services.sim.envs.registration import (
    BLOCKS_ID,
    BLOCKS_SYMBOLIC_ID,
    CAUTIOUS_GRID_ID,
    register_envs,
)
from services.sim.envs.specs import TaskSpec, register_task
from services.sim.envs.tasks import (
    DiscreteTask,
    EpisodeNotStartedError,
    InvalidActionError,
    InvalidStateError,
    ModelUnavailableError,
    StepOutcome,
    TaskError,
    TransitionModel,
    UnknownEnvironmentError,
    list_environments,
    make_task,
)

register_envs()

__all__ = [
    "BLOCKS_ID",
    "BLOCKS_SYMBOLIC_ID",
    "CAUTIOUS_GRID_ID",
    "CautiousGridEnv",
    "DiscreteTask",
    "EpisodeNotStartedError",
    "InvalidActionError",
    "InvalidLayoutError",
    "InvalidStateError",
    "ModelUnavailableError",
    "StepOutcome",
    "TaskError",
    "TaskSpec",
    "TransitionModel",
    "UnknownEnvironmentError",
    "list_environments",
    "make_task",
    "register_envs",
    "register_task",
]
