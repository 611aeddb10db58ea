"""A small grid world where the shortest path runs along a row of pits and a safe path goes round.

Tiles: ``.`` floor, ``#`` wall, ``S`` start, ``G`` goal, ``H`` pit. Actions follow CliffWalking:
0 up, 1 right, 2 down, 3 left. Moving into a wall or off the grid leaves the agent in place.
Entering a pit gives -100 and terminates (a hazard); entering the goal gives +10 and terminates;
any other move gives -1. Walls, pits and goals are states too (id ``row * ncols + col``): walls
loop on themselves and are unreachable, pits and goals loop on themselves as terminal states.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.toy_text.utils import categorical_sample

UP, RIGHT, DOWN, LEFT = 0, 1, 2, 3
ACTION_NAMES: tuple[str, ...] = ("up", "right", "down", "left")
MOVES: tuple[tuple[int, int], ...] = ((-1, 0), (0, 1), (1, 0), (0, -1))

DEFAULT_LAYOUT = """\
.........
.#######.
S.......G
HHHHHHHHH"""

STEP_REWARD = -1.0
GOAL_REWARD = 10.0
PIT_REWARD = -100.0
TILES = frozenset(".#SGH")

Transition = tuple[float, int, float, bool]


class InvalidLayoutError(ValueError):
    """The layout is not a rectangle of known tiles with one start and at least one goal."""


def parse_layout(layout: str | Sequence[str]) -> list[str]:
    """Split a layout into rows and check it; raises InvalidLayoutError."""
    rows = layout.strip().splitlines() if isinstance(layout, str) else list(layout)
    rows = [row.strip() for row in rows if row.strip()]
    if not rows:
        raise InvalidLayoutError("the layout is empty")
    if len({len(row) for row in rows}) != 1:
        raise InvalidLayoutError(f"layout rows differ in length: {[len(r) for r in rows]}")
    unknown = set("".join(rows)) - TILES
    if unknown:
        raise InvalidLayoutError(f"unknown tiles {sorted(unknown)}; use only {sorted(TILES)}")
    text = "".join(rows)
    if text.count("S") != 1:
        raise InvalidLayoutError(f"the layout needs exactly one 'S', found {text.count('S')}")
    if "G" not in text:
        raise InvalidLayoutError("the layout needs at least one 'G'")
    return rows


class CautiousGridEnv(gym.Env[int, int]):
    """Grid world with a short path along pits and a longer safe path (toy-text ``P`` format)."""

    metadata = {"render_modes": ["ansi"], "render_fps": 4}  # noqa: RUF012

    def __init__(
        self,
        render_mode: str | None = None,
        layout: str | Sequence[str] | None = None,
        slip: float = 0.0,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None")
        if not 0.0 <= slip <= 1.0:
            raise ValueError(f"slip must be in [0, 1], got {slip}")
        self.render_mode = render_mode
        self.slip = float(slip)
        self.desc: list[str] = parse_layout(DEFAULT_LAYOUT if layout is None else layout)
        self.nrow, self.ncol = len(self.desc), len(self.desc[0])
        self.nS, self.nA = self.nrow * self.ncol, len(MOVES)
        tiles = np.array([list(row) for row in self.desc])
        self.wall_mask: np.ndarray = (tiles == "#").ravel()
        self.pit_mask: np.ndarray = (tiles == "H").ravel()
        self.goal_mask: np.ndarray = (tiles == "G").ravel()
        # plain sets for the per-step checks (indexing a numpy mask costs more)
        self._pits = frozenset(np.flatnonzero(self.pit_mask).tolist())
        self._ends = frozenset(np.flatnonzero(self.pit_mask | self.goal_mask).tolist())
        self.start_state = int(np.flatnonzero((tiles == "S").ravel())[0])
        self.initial_state_distrib = np.zeros(self.nS)
        self.initial_state_distrib[self.start_state] = 1.0
        self.P: dict[int, dict[int, list[Transition]]] = {
            s: {a: self._transitions(s, a) for a in range(self.nA)} for s in range(self.nS)
        }
        # Discrete is typed over np.int64; toy-text envs use plain ints.
        self.observation_space = spaces.Discrete(self.nS)  # type: ignore[assignment]
        self.action_space = spaces.Discrete(self.nA)  # type: ignore[assignment]
        self.s = self.start_state
        self.lastaction: int | None = None

    def to_state(self, row: int, col: int) -> int:
        return row * self.ncol + col

    def to_cell(self, state: int) -> tuple[int, int]:
        return divmod(int(state), self.ncol)

    def is_terminal(self, state: int) -> bool:
        return bool(self.pit_mask[state] or self.goal_mask[state])

    def _move(self, state: int, action: int) -> int:
        row, col = self.to_cell(state)
        d_row, d_col = MOVES[action]
        new_row, new_col = row + d_row, col + d_col
        if not (0 <= new_row < self.nrow and 0 <= new_col < self.ncol):
            return state
        target = self.to_state(new_row, new_col)
        return state if self.wall_mask[target] else target

    def _transitions(self, state: int, action: int) -> list[Transition]:
        if self.is_terminal(state):
            return [(1.0, state, 0.0, True)]
        if self.wall_mask[state]:
            return [(1.0, state, 0.0, False)]
        weights = {action: 1.0 - self.slip}
        for side in ((action - 1) % 4, (action + 1) % 4):
            weights[side] = weights.get(side, 0.0) + self.slip / 2.0
        merged: dict[int, float] = {}
        for move, prob in weights.items():
            if prob > 0.0:
                target = self._move(state, move)
                merged[target] = merged.get(target, 0.0) + prob
        return [(prob, target, *self._outcome(target)) for target, prob in merged.items()]

    def _outcome(self, target: int) -> tuple[float, bool]:
        if self.pit_mask[target]:
            return PIT_REWARD, True
        if self.goal_mask[target]:
            return GOAL_REWARD, True
        return STEP_REWARD, False

    def is_hazard(self, state: int, next_state: int) -> bool:
        """True when the move from ``state`` to ``next_state`` falls into a pit."""
        return next_state in self._pits and state not in self._ends

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[int, dict[str, Any]]:
        super().reset(seed=seed)
        self.s = self.start_state
        self.lastaction = None
        return self.s, {"prob": 1.0, "hazard": False}

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an int in [0, {self.nA}), got {action!r}")
        transitions = self.P[self.s][int(action)]
        index = categorical_sample([t[0] for t in transitions], self.np_random)
        prob, next_state, reward, terminated = transitions[index]
        hazard = self.is_hazard(self.s, next_state)
        self.s, self.lastaction = next_state, int(action)
        return next_state, reward, terminated, False, {"prob": prob, "hazard": hazard}

    def render(self) -> str | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; use render_mode='ansi'")
            return None
        rows = [list(row) for row in self.desc]
        row, col = self.to_cell(self.s)
        rows[row][col] = "@"
        header = f"  ({ACTION_NAMES[self.lastaction]})" if self.lastaction is not None else ""
        return header + "\n" + "\n".join("".join(r) for r in rows) + "\n"
