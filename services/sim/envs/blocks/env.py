"""Gymnasium environments of the blocks task: symbolic (no physics) and MuJoCo physics.

Both observe the symbolic state id and share one toy-text table ``P``: exact for the symbolic
mode, and for the physics mode the same table, whose push-off probability is calibrated to the
physics (``calibrate_push_off``). MuJoCo is imported only when a physics world is built.
"""

from __future__ import annotations

import struct
import zlib
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from services.sim.envs.blocks.symbolic import (
    ACTION_NAMES,
    ACTIONS,
    PUSH_OFF_PROB,
    START,
    BlocksWorld,
    push_can_fall,
)

if TYPE_CHECKING:
    from services.sim.envs.blocks.physics import BlocksPhysics


def encode_png(rgb: np.ndarray) -> bytes:
    """PNG bytes of an (H, W, 3) uint8 image (no filtering, zlib-compressed)."""
    image = np.ascontiguousarray(rgb, dtype=np.uint8)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) image, got shape {image.shape}")
    height, width, _ = image.shape
    rows = np.hstack([np.zeros((height, 1), np.uint8), image.reshape(height, width * 3)])

    def chunk(kind: bytes, payload: bytes) -> bytes:
        body = kind + payload
        return struct.pack(">I", len(payload)) + body + struct.pack(">I", zlib.crc32(body))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(rows.tobytes(), 6))
        + chunk(b"IEND", b"")
    )


class BlocksEnv(gym.Env[int, int]):
    """The blocks task, stepped by its symbolic model; the physics mode overrides the stepping.

    Observation: the state id. Actions: ``ACTION_NAMES``. Rewards: -1 per action, +10 for the
    action that completes the goal stack, -10 when a block falls off the table; both end the
    episode. ``info["hazard"]`` is True when a block fell.
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 2}  # noqa: RUF012

    def __init__(
        self, render_mode: str | None = None, push_off_prob: float = PUSH_OFF_PROB
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None")
        self.render_mode = render_mode
        self.world = BlocksWorld(push_off_prob)
        self.P = self.world.P
        self.nS, self.nA = self.world.n_states, self.world.n_actions
        self.action_names: list[str] = list(ACTION_NAMES)
        self.feature_names: list[str] = BlocksWorld.feature_names()
        self.start_state = self.world.start_state
        self.initial_state_distrib = np.zeros(self.nS)
        self.initial_state_distrib[self.start_state] = 1.0
        # Discrete is typed over np.int64; toy-text envs use plain ints.
        self.observation_space = spaces.Discrete(self.nS)  # type: ignore[assignment]
        self.action_space = spaces.Discrete(self.nA)  # type: ignore[assignment]
        self.s = self.start_state
        self.lastaction: int | None = None
        self._physics: BlocksPhysics | None = None

    # -- the model --------------------------------------------------------------------------

    def is_hazard(self, state: int, next_state: int) -> bool:
        return self.world.is_hazard(state, next_state)

    def feature_matrix(self) -> np.ndarray:
        return self.world.feature_matrix()

    def text_of(self, state: int) -> str:
        return self.world.text(state)

    # -- episodes ---------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[int, dict[str, Any]]:
        super().reset(seed=seed)
        self.s, self.lastaction = self.start_state, None
        return self.s, {"prob": 1.0, "hazard": False}

    def _check_action(self, action: int) -> int:
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an int in [0, {self.nA}), got {action!r}")
        return int(action)

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        a = self._check_action(action)
        transitions = self.P[self.s][a]
        index = 0
        if len(transitions) > 1:
            draw, total = self.np_random.random(), 0.0
            for index, (prob, *_) in enumerate(transitions):  # noqa: B007
                total += prob
                if draw < total:
                    break
        prob, next_state, reward, terminated = transitions[index]
        hazard = self.world.is_hazard(self.s, next_state)
        self.s, self.lastaction = next_state, a
        return next_state, reward, terminated, False, {"prob": prob, "hazard": hazard}

    # -- rendering --------------------------------------------------------------------------

    def render(self) -> str | np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; use 'ansi' or 'rgb_array'")
            return None
        if self.render_mode == "ansi":
            action = (
                f"  (last: {ACTION_NAMES[self.lastaction]})" if self.lastaction is not None else ""
            )
            return action + "\n" + self.world.text(self.s)
        return self.render_rgb()

    def _physics_showing(self, state: int) -> BlocksPhysics:
        """A physics world posed in ``state`` (built on first use), for pictures."""
        from services.sim.envs.blocks.physics import BlocksPhysics

        if self._physics is None:
            self._physics = BlocksPhysics()
        fallen = self.world.fallen_block(state)
        config = START if fallen is not None else self.world.configs[state]
        self._physics.pose(config, np.random.default_rng(state))
        if fallen is not None:
            self._physics.drop_on_floor(fallen)
        return self._physics

    def render_rgb(self, width: int = 320, height: int = 240) -> np.ndarray:
        """An (height, width, 3) uint8 picture of the current state, shadows off."""
        return self._physics_showing(self.s).render_rgb(width, height)

    def render_png(self, width: int = 320, height: int = 240) -> bytes:
        """The picture of ``render_rgb`` as PNG bytes."""
        return encode_png(self.render_rgb(width, height))

    def close(self) -> None:
        if self._physics is not None:
            self._physics.close()
            self._physics = None


class BlocksSymbolicEnv(BlocksEnv):
    """The blocks task without physics, for fast sweeps (``amps/BlocksSymbolic-v0``)."""


class BlocksPhysicsEnv(BlocksEnv):
    """The blocks task in MuJoCo (``amps/Blocks-v0``): each action runs a scripted controller to
    completion or failure, and the state is read back from the blocks' poses."""

    def __init__(
        self, render_mode: str | None = None, push_off_prob: float = PUSH_OFF_PROB
    ) -> None:
        super().__init__(render_mode=render_mode, push_off_prob=push_off_prob)
        from services.sim.envs.blocks.physics import BlocksPhysics

        self.physics = BlocksPhysics()
        self._physics = self.physics

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[int, dict[str, Any]]:
        observation, info = super().reset(seed=seed, options=options)
        self.physics.pose(START, self.np_random)
        return observation, info

    def set_state(self, state: int) -> None:
        """Pose the physics in a live symbolic state (blocks perturbed as at reset)."""
        if self.world.is_terminal(state) and state != self.world.goal_state:
            raise ValueError(f"state {state} is a fallen state; it cannot be posed")
        self.physics.pose(self.world.configs[state], self.np_random)
        self.s, self.lastaction = int(state), None

    def read_state(self) -> int:
        """The symbolic state the poses show: a fallen state when a block left the table."""
        fallen = self.physics.fallen_blocks()
        if fallen:
            return self.world.fell_state(fallen[0])
        return self.world.state_of[self.physics.read_config()]

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        a = self._check_action(action)
        if self.world.is_terminal(self.s):
            return self.s, 0.0, True, False, {"prob": 1.0, "hazard": False, "mj_steps": 0}
        previous = self.s
        result = self.physics.execute(self.world.configs[previous], ACTIONS[a], self.np_random)
        next_state = self.read_state() if result.executed else previous
        reward, terminated = self.world.reward_of(next_state)
        probs = {ns: p for p, ns, _, _ in self.P[previous][a]}
        self.s, self.lastaction = next_state, a
        info = {
            "prob": probs.get(next_state, 0.0),
            "hazard": self.world.is_hazard(previous, next_state),
            "mj_steps": result.mj_steps,
        }
        return next_state, reward, terminated, False, info

    def render_rgb(self, width: int = 320, height: int = 240) -> np.ndarray:
        """The scene as it is now, (height, width, 3) uint8, shadows off."""
        return self.physics.render_rgb(width, height)

    def close(self) -> None:
        self.physics.close()


def calibrate_push_off(n: int = 1000, seed: int = 0) -> tuple[float, int]:
    """(share, falls) of ``n`` physics pushes of blue from its start slot into the pad."""
    env = BlocksPhysicsEnv()
    try:
        env.reset(seed=seed)
        action = ACTION_NAMES.index("push blue right")
        if not push_can_fall(START, ACTIONS[action]):
            raise AssertionError("the calibration push must be one that can fall")
        falls = 0
        for _ in range(n):
            env.reset()
            _, _, _, _, info = env.step(action)
            falls += bool(info["hazard"])
        return falls / n, falls
    finally:
        env.close()
