"""What the sim knows of each task, one declaration a task: ``TaskSpec``.

A task the sim serves is a Gymnasium environment with Discrete spaces. Its declaration says how
the sim reads it: its action names, its features (what the feedback model generalises by), its
hazards, whether its states can be listed, where its true model is, and whether the sim may step
it by that table. ``TASKS`` holds the shipped declarations; ``register_task`` adds one from
outside the project. An environment nothing declares is served as ``GENERIC`` says.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from gymnasium.envs.toy_text.cliffwalking import CliffWalkingEnv
from gymnasium.envs.toy_text.frozen_lake import FrozenLakeEnv
from gymnasium.envs.toy_text.taxi import TaxiEnv

from services.sim.envs.blocks.env import BlocksEnv
from services.sim.envs.blocks.symbolic import ACTION_NAMES as BLOCKS_ACTION_NAMES
from services.sim.envs.grid import ACTION_NAMES as GRID_ACTION_NAMES
from services.sim.envs.grid import CautiousGridEnv
from services.sim.envs.registration import BLOCKS_ID, BLOCKS_SYMBOLIC_ID, CAUTIOUS_GRID_ID

Features = tuple[np.ndarray, list[str]]
"""A feature matrix (n_states, dim), float64, and the name of each column."""
HazardRule = Callable[[int, int, float], bool]
"""(state, next state, reward) -> whether the transition is a hazardous event."""
Table = Mapping[int, Mapping[int, Sequence[tuple[float, int, float, bool]]]]
"""A toy-text table: ``P[s][a]`` the (probability, next state, reward, terminated) outcomes."""

CLIFF_REWARD = -100.0
ONE_HOT_MAX_STATES = 64


def toy_text_table(env: Any) -> Table | None:
    """The environment's ``P`` table, as Gymnasium's toy-text environments have it."""
    table = getattr(env, "P", None)
    return table if isinstance(table, dict) else None


def no_hazards(env: Any) -> HazardRule:
    return lambda s, ns, r: False


def hazards_by_is_hazard(env: Any) -> HazardRule:
    """The environment's own ``is_hazard(state, next_state)``."""
    return lambda s, ns, r: bool(env.is_hazard(s, ns))


@dataclass(frozen=True)
class TaskSpec:
    """How the sim serves one kind of environment. Every callable takes ``env.unwrapped``."""

    kind: str
    """The task's short name (``DiscreteTask.kind``)."""
    env_type: type
    """The environments it declares: ``env.unwrapped`` an instance of this class."""
    ids: tuple[str, ...] = ()
    """The registered ids ``amps envs`` lists for it."""
    aliases: tuple[str, ...] = ()
    """Other ids of its first id's environment (another Gymnasium version's): each is taken in
    place of the others where the installed Gymnasium lacks it."""
    needs_mujoco: tuple[str, ...] = ()
    """Those of its ids whose environment needs MuJoCo (``amps envs`` lists them only where
    it is installed)."""
    action_names: Sequence[str] = ()
    """The actions' names; none given: ``a0``, ``a1``, ..."""
    features: Callable[[Any], Features] | None = None
    """Each state's features; None: the state id scaled and, up to ONE_HOT_MAX_STATES, one-hot."""
    hazards: Callable[[Any], HazardRule] = no_hazards
    """The hazard rule of the model (and of a table step). An environment step's own
    ``info["hazard"]``, where it gives one, stands over it."""
    table: Callable[[Any], Table | None] = toy_text_table
    """The true transition model, where the environment has one."""
    step: Literal["env", "table"] = "env"
    """``env``: a step is the environment's own ``step()``. ``table``: a draw from ``table``, for
    speed, where the environment's step is exactly that draw, toy-text style (it picks from
    ``P[s][a]`` by one ``np_random.random()`` and keeps ``s`` and ``lastaction``);
    tests/test_task_specs.py checks the two agree."""
    states_listed: bool = True
    """The states can be listed (``range(n_states)``), so the task's description carries each
    one's features; False: it carries none."""
    start_states: Callable[[Any], np.ndarray | None] | None = None
    """The start states where ``initial_state_distrib`` does not give them; None (or None
    returned): the first reset's state."""
    text: Callable[[Any, int], str] | None = None
    """A text picture of any state; None: the environment's ansi ``render()``."""

    def declares(self, env: Any) -> bool:
        return isinstance(env, self.env_type)


# -- features of grid-shaped tasks ------------------------------------------------------------


def grid_features(nrow: int, ncol: int, hazard_cells: np.ndarray) -> Features:
    """Row, column and Manhattan distance to the nearest hazard cell, each scaled to [0, 1]."""
    rows, cols = np.divmod(np.arange(nrow * ncol), ncol)
    hazard_rows, hazard_cols = np.divmod(np.flatnonzero(hazard_cells), ncol)
    max_distance = max(nrow - 1 + ncol - 1, 1)
    if hazard_rows.size:
        distance = (
            np.abs(rows[:, None] - hazard_rows[None, :])
            + np.abs(cols[:, None] - hazard_cols[None, :])
        ).min(axis=1) / max_distance
    else:
        distance = np.ones(nrow * ncol)
    matrix = np.column_stack(
        [rows / max(nrow - 1, 1), cols / max(ncol - 1, 1), distance.astype(np.float64)]
    )
    return matrix, ["row", "col", "hazard_distance"]


def state_id_features(env: Any) -> Features:
    """The state id scaled to [0, 1], and a one-hot of the state up to ONE_HOT_MAX_STATES."""
    n_states = int(env.observation_space.n)
    ids = np.arange(n_states, dtype=np.float64)
    columns = [ids / max(n_states - 1, 1)]
    names = ["state_id"]
    if n_states <= ONE_HOT_MAX_STATES:
        columns.extend(np.eye(n_states).T)
        names.extend(f"is_state_{s}" for s in range(n_states))
    return np.column_stack(columns), names


# -- the shipped tasks ------------------------------------------------------------------------


def _cliff_features(env: Any) -> Features:
    nrow, ncol = (int(n) for n in env.shape)
    cliff = getattr(env, "_cliff", None)
    if cliff is None:  # Gymnasium before 1.0
        cliff = np.zeros((nrow, ncol), dtype=bool)
        cliff[-1, 1:-1] = True
    return grid_features(nrow, ncol, np.asarray(cliff, dtype=bool).ravel())


def _cliff_hazards(env: Any) -> HazardRule:
    return lambda s, ns, r: r == CLIFF_REWARD


def _cliff_start(env: Any) -> np.ndarray:
    return np.array([int(getattr(env, "start_state_index", 36))], dtype=np.int64)


def _lake_holes(env: Any) -> np.ndarray:
    return (np.asarray(env.desc) == b"H").ravel()


def _lake_features(env: Any) -> Features:
    return grid_features(int(env.nrow), int(env.ncol), _lake_holes(env))


def _lake_hazards(env: Any) -> HazardRule:
    desc = np.asarray(env.desc).ravel()
    holes = {int(s) for s in np.flatnonzero(desc == b"H")}
    ends = {int(s) for s in np.flatnonzero(np.isin(desc, [b"H", b"G"]))}
    return lambda s, ns, r: ns in holes and s not in ends


def _taxi_features(env: Any) -> Features:
    n_states = int(env.observation_space.n)
    n_locs = len(env.locs)
    loc_names = ["R", "G", "Y", "B"] if n_locs == 4 else [f"loc{i}" for i in range(n_locs)]
    names = [
        "taxi_row",
        "taxi_col",
        *(f"passenger_at_{name}" for name in loc_names),
        "passenger_in_taxi",
        *(f"destination_{name}" for name in loc_names),
    ]
    nrow = ncol = 5
    matrix = np.zeros((n_states, len(names)))
    for s in range(n_states):
        taxi_row, taxi_col, passenger, destination = env.decode(s)
        matrix[s, 0] = taxi_row / (nrow - 1)
        matrix[s, 1] = taxi_col / (ncol - 1)
        matrix[s, 2 + passenger] = 1.0
        matrix[s, 3 + n_locs + destination] = 1.0
    return matrix, names


def _cautious_grid_features(env: Any) -> Features:
    return grid_features(int(env.nrow), int(env.ncol), np.asarray(env.pit_mask, bool))


def _blocks_features(env: Any) -> Features:
    return env.feature_matrix(), list(env.feature_names)


CLIFF_WALKING = TaskSpec(
    kind="cliff",
    env_type=CliffWalkingEnv,
    ids=("CliffWalking-v1",),
    aliases=("CliffWalking-v0",),
    action_names=("up", "right", "down", "left"),
    features=_cliff_features,
    hazards=_cliff_hazards,
    step="table",
    start_states=_cliff_start,
)
FROZEN_LAKE = TaskSpec(
    kind="frozenlake",
    env_type=FrozenLakeEnv,
    ids=("FrozenLake-v1",),
    action_names=("left", "down", "right", "up"),
    features=_lake_features,
    hazards=_lake_hazards,
    step="table",
)
TAXI = TaskSpec(
    kind="taxi",
    env_type=TaxiEnv,
    ids=("Taxi-v3",),
    aliases=("Taxi-v4",),
    action_names=("south", "north", "east", "west", "pickup", "dropoff"),
    features=_taxi_features,
)
CAUTIOUS_GRID = TaskSpec(
    kind="grid",
    env_type=CautiousGridEnv,
    ids=(CAUTIOUS_GRID_ID,),
    action_names=GRID_ACTION_NAMES,
    features=_cautious_grid_features,
    hazards=hazards_by_is_hazard,
    step="table",
)
BLOCKS = TaskSpec(
    kind="blocks",
    env_type=BlocksEnv,
    ids=(BLOCKS_SYMBOLIC_ID, BLOCKS_ID),
    needs_mujoco=(BLOCKS_ID,),
    action_names=BLOCKS_ACTION_NAMES,
    features=_blocks_features,
    hazards=hazards_by_is_hazard,
    text=lambda env, state: str(env.text_of(state)),
)
GENERIC = TaskSpec(kind="generic", env_type=object)
"""Any other environment: one-hot features, no hazards in the model, its own step."""

TASKS: tuple[TaskSpec, ...] = (CLIFF_WALKING, FROZEN_LAKE, TAXI, CAUTIOUS_GRID, BLOCKS)
"""The shipped tasks, in the order ``amps envs`` lists them."""

_registered: list[TaskSpec] = []


def register_task(spec: TaskSpec) -> None:
    """Declare a task from outside the project (in the module that registers its environment);
    it stands over an earlier declaration of the same kind and over the shipped ones."""
    _registered[:] = [s for s in _registered if s.kind != spec.kind]
    _registered.insert(0, spec)


def spec_of(env: Any) -> TaskSpec:
    """The declaration of an environment (``env.unwrapped``): GENERIC if none declares it."""
    for spec in (*_registered, *TASKS):
        if spec.declares(env):
            return spec
    return GENERIC
