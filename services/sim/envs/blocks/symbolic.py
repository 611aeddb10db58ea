"""The blocks task as symbols: states, actions, rules and the exact transition table.

Three blocks (red, green, blue) stand on four table slots in a row; slot 3, the pad, is at the
table's edge. A state says where each block is: on a slot, on another block, or held; or, for the
terminal states, which block fell off the table. The goal is the stack red on green on blue on
the pad. Actions that make no sense in a state fail harmlessly: the state does not change.

Pushing a block into the pad is one action where pick-and-place is two, but with probability
``push_off_prob`` the block overshoots the edge and falls: the episode ends with a penalty.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Literal

import numpy as np

BLOCKS: tuple[str, ...] = ("red", "green", "blue")
N_BLOCKS = len(BLOCKS)
RED, GREEN, BLUE = 0, 1, 2
N_SLOTS = 4
PAD_SLOT = N_SLOTS - 1
"""The goal pad, at the table's edge: a push into it can overshoot and knock the block off."""
EDGE_DIRECTION = +1
"""Pushing right moves a block toward the table's edge."""

# A block's location: a slot 0..N_SLOTS-1, on block j (ON_BLOCK + j), or held.
ON_BLOCK = N_SLOTS
HELD = ON_BLOCK + N_BLOCKS

Config = tuple[int, int, int]
"""Location of red, green and blue."""

START: Config = (0, 1, 2)
"""Red on slot 0, green on slot 1, blue on slot 2 (next to the empty pad)."""
GOAL: Config = (ON_BLOCK + GREEN, ON_BLOCK + BLUE, PAD_SLOT)
"""Red on green, green on blue, blue on the pad."""

STEP_REWARD = -1.0
GOAL_REWARD = 10.0
FALL_REWARD = -10.0
PUSH_OFF_PROB = 0.038
"""Chance that a push into the pad knocks the block off: the physics' rate (docs/blocks.md)."""

ActionKind = Literal["pick", "place_on_block", "place_on_slot", "push"]
Transition = tuple[float, int, float, bool]


@dataclass(frozen=True)
class Action:
    """One high-level action: ``target`` is a block, a slot or a direction (-1 left, +1 right)."""

    kind: ActionKind
    block: int
    target: int = 0

    @property
    def name(self) -> str:
        block = BLOCKS[self.block]
        if self.kind == "pick":
            return f"pick {block}"
        if self.kind == "place_on_block":
            return f"place {block} on {BLOCKS[self.target]}"
        if self.kind == "place_on_slot":
            pad = " (pad)" if self.target == PAD_SLOT else ""
            return f"place {block} on slot {self.target}{pad}"
        return f"push {block} {'left' if self.target < 0 else 'right'}"


def _all_actions() -> tuple[Action, ...]:
    actions = [Action("pick", b) for b in range(N_BLOCKS)]
    actions += [
        Action("place_on_block", b, c) for b in range(N_BLOCKS) for c in range(N_BLOCKS) if b != c
    ]
    actions += [Action("place_on_slot", b, k) for b in range(N_BLOCKS) for k in range(N_SLOTS)]
    actions += [Action("push", b, d) for b in range(N_BLOCKS) for d in (-1, +1)]
    return tuple(actions)


ACTIONS: tuple[Action, ...] = _all_actions()
ACTION_NAMES: tuple[str, ...] = tuple(a.name for a in ACTIONS)


def is_valid(config: Config) -> bool:
    """At most one block held, one block per slot and per block, every tower on a slot."""
    if sum(loc == HELD for loc in config) > 1:
        return False
    supports = [loc for loc in config if loc != HELD]
    if len(supports) != len(set(supports)):
        return False
    for b in range(N_BLOCKS):
        seen, loc = {b}, config[b]
        while ON_BLOCK <= loc < HELD:
            below = loc - ON_BLOCK
            if below in seen or config[below] == HELD:
                return False
            seen.add(below)
            loc = config[below]
    return True


def held_block(config: Config) -> int | None:
    return next((b for b in range(N_BLOCKS) if config[b] == HELD), None)


def is_clear(config: Config, block: int) -> bool:
    """Nothing stands on ``block``."""
    return ON_BLOCK + block not in config


def slot_empty(config: Config, slot: int) -> bool:
    return slot not in config


def level(config: Config, block: int) -> int:
    """0 on the table, 1 on one block, 2 on two; -1 when held."""
    height, loc = 0, config[block]
    if loc == HELD:
        return -1
    while loc >= ON_BLOCK:
        height, loc = height + 1, config[loc - ON_BLOCK]
    return height


def base_slot(config: Config, block: int) -> int | None:
    """The slot under the block's tower; None when held."""
    loc = config[block]
    if loc == HELD:
        return None
    while loc >= ON_BLOCK:
        loc = config[loc - ON_BLOCK]
    return loc


def preconditions_hold(config: Config, action: Action) -> bool:
    """Whether the action would do anything; otherwise it fails harmlessly."""
    held = held_block(config)
    b = action.block
    if action.kind == "pick":
        return held is None and is_clear(config, b)
    if action.kind == "place_on_block":
        return held == b and is_clear(config, action.target)
    if action.kind == "place_on_slot":
        return held == b and slot_empty(config, action.target)
    slot, destination = config[b], config[b] + action.target
    return (
        held is None
        and slot < N_SLOTS
        and is_clear(config, b)
        and 0 <= destination < N_SLOTS
        and slot_empty(config, destination)
    )


def apply(config: Config, action: Action) -> Config:
    """The configuration after a successful action (a push that stays on the table)."""
    if not preconditions_hold(config, action):
        return config
    new = list(config)
    b = action.block
    if action.kind == "pick":
        new[b] = HELD
    elif action.kind == "place_on_block":
        new[b] = ON_BLOCK + action.target
    elif action.kind == "place_on_slot":
        new[b] = action.target
    else:
        new[b] = config[b] + action.target
    return (new[0], new[1], new[2])


def push_can_fall(config: Config, action: Action) -> bool:
    """A push toward the edge into the pad: the one action that can knock a block off."""
    return (
        action.kind == "push"
        and action.target == EDGE_DIRECTION
        and preconditions_hold(config, action)
        and config[action.block] + action.target == PAD_SLOT
    )


class BlocksWorld:
    """The symbolic task: state ids, the exact toy-text table ``P`` and state features."""

    def __init__(self, push_off_prob: float = PUSH_OFF_PROB) -> None:
        if not 0.0 <= push_off_prob <= 1.0:
            raise ValueError(f"push_off_prob must be in [0, 1], got {push_off_prob}")
        self.push_off_prob = float(push_off_prob)
        self.configs: list[Config] = [
            (r, g, b)
            for r, g, b in itertools.product(range(HELD + 1), repeat=N_BLOCKS)
            if is_valid((r, g, b))
        ]
        self.n_configs = len(self.configs)
        self.fell_states: tuple[int, ...] = tuple(range(self.n_configs, self.n_configs + N_BLOCKS))
        self.n_states = self.n_configs + N_BLOCKS
        self.n_actions = len(ACTIONS)
        self.state_of: dict[Config, int] = {c: i for i, c in enumerate(self.configs)}
        self.start_state = self.state_of[START]
        self.goal_state = self.state_of[GOAL]
        self.P: dict[int, dict[int, list[Transition]]] = {
            s: {a: self._transitions(s, a) for a in range(self.n_actions)}
            for s in range(self.n_states)
        }

    def fell_state(self, block: int) -> int:
        return self.fell_states[block]

    def fallen_block(self, state: int) -> int | None:
        return state - self.n_configs if state >= self.n_configs else None

    def is_terminal(self, state: int) -> bool:
        return state == self.goal_state or state >= self.n_configs

    def is_hazard(self, state: int, next_state: int) -> bool:
        """A block left the table in this transition."""
        return next_state >= self.n_configs and not self.is_terminal(state)

    def reward_of(self, next_state: int) -> tuple[float, bool]:
        """(reward, terminated) of entering ``next_state`` from a live state."""
        if next_state >= self.n_configs:
            return FALL_REWARD, True
        if next_state == self.goal_state:
            return GOAL_REWARD, True
        return STEP_REWARD, False

    def _transitions(self, state: int, action_id: int) -> list[Transition]:
        if self.is_terminal(state):
            return [(1.0, state, 0.0, True)]
        config, action = self.configs[state], ACTIONS[action_id]
        moved = self.state_of[apply(config, action)]
        if not push_can_fall(config, action) or self.push_off_prob == 0.0:
            return [(1.0, moved, *self.reward_of(moved))]
        fell = self.fell_state(action.block)
        outcomes = [(self.push_off_prob, fell, *self.reward_of(fell))]
        if self.push_off_prob < 1.0:
            outcomes.insert(0, (1.0 - self.push_off_prob, moved, *self.reward_of(moved)))
        return outcomes

    # -- features ---------------------------------------------------------------------------

    @staticmethod
    def feature_names() -> list[str]:
        per_block = ["on_table", "on_block", "held", "fell", "level", "slot"]
        names = [f"{block}_{name}" for block in BLOCKS for name in per_block]
        return [*names, "hand_empty", "goal_progress", "pad_free", "push_risk"]

    def features(self, state: int) -> np.ndarray:
        """Per block: on table / on a block / held / fell, height level, tower slot; then the
        hand, the share of goal relations built, the pad, and whether a push could fall."""
        row = np.zeros(len(self.feature_names()))
        fallen = self.fallen_block(state)
        if fallen is not None:
            row[6 * fallen + 3] = 1.0
            return row
        config = self.configs[state]
        for b in range(N_BLOCKS):
            loc, base = config[b], base_slot(config, b)
            row[6 * b + 0] = float(loc < N_SLOTS)
            row[6 * b + 1] = float(ON_BLOCK <= loc < HELD)
            row[6 * b + 2] = float(loc == HELD)
            row[6 * b + 4] = max(level(config, b), 0) / (N_BLOCKS - 1)
            row[6 * b + 5] = 0.0 if base is None else base / (N_SLOTS - 1)
        row[18] = float(held_block(config) is None)
        row[19] = sum(config[b] == GOAL[b] for b in range(N_BLOCKS)) / N_BLOCKS
        row[20] = float(slot_empty(config, PAD_SLOT))
        row[21] = float(any(push_can_fall(config, a) for a in ACTIONS))
        return row

    def feature_matrix(self) -> np.ndarray:
        return np.array([self.features(s) for s in range(self.n_states)], dtype=np.float64)

    # -- text -------------------------------------------------------------------------------

    def describe(self, state: int) -> str:
        """One line: what is on what, what is held, what fell."""
        fallen = self.fallen_block(state)
        if fallen is not None:
            return f"{BLOCKS[fallen]} fell off the table"
        config = self.configs[state]
        parts = []
        for b in range(N_BLOCKS):
            loc = config[b]
            if loc == HELD:
                parts.append(f"{BLOCKS[b]} held")
            elif loc >= ON_BLOCK:
                parts.append(f"{BLOCKS[b]} on {BLOCKS[loc - ON_BLOCK]}")
            else:
                parts.append(f"{BLOCKS[b]} on slot {loc}")
        return ", ".join(parts)

    def text(self, state: int) -> str:
        """A drawing: towers over the slots, the pad marked P, the table's edge at the right."""
        fallen = self.fallen_block(state)
        if fallen is not None:
            return f"{BLOCKS[fallen].upper()} FELL OFF THE TABLE (episode over)\n"
        config = self.configs[state]
        held = held_block(config)
        lines = [f"hand: {BLOCKS[held] if held is not None else 'empty'}"]
        grid = [["  .  " for _ in range(N_SLOTS)] for _ in range(N_BLOCKS)]
        for b in range(N_BLOCKS):
            base = base_slot(config, b)
            if base is not None:
                grid[level(config, b)][base] = f" [{BLOCKS[b][0].upper()}] "
        for height in reversed(range(N_BLOCKS)):
            lines.append("".join(grid[height]))
        lines.append("".join(f"==={'P' if k == PAD_SLOT else k}=" for k in range(N_SLOTS)) + "|")
        goal = "  GOAL BUILT" if state == self.goal_state else ""
        lines.append(f"goal: red on green on blue on the pad (P){goal}")
        return "\n".join(lines) + "\n"
