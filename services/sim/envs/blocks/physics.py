"""The blocks task in MuJoCo: scripted controllers for pick, place and push, and the read-back of
the blocks' poses into a symbolic configuration.

The gripper is a mocap target welded to a free hand (gravity-compensated) carrying two sliding,
position-actuated fingers. Each controller is a few waypoints followed with minimum-jerk motion.
Randomness, all from the generator passed in: the blocks' pose perturbations at reset, the place
controller's release error, and the push controller's stroke error; a stroke that carries the
block's centre past the table's edge tips it off.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering; the sim has no display

import mujoco
import numpy as np

from services.sim.envs.blocks.symbolic import (
    BLOCKS,
    HELD,
    N_BLOCKS,
    N_SLOTS,
    ON_BLOCK,
    Action,
    Config,
    is_valid,
    preconditions_hold,
)

SCENE_PATH = Path(__file__).with_name("scene.xml")

TIMESTEP = 0.002
SLOT_X: tuple[float, ...] = (-0.15, -0.05, 0.05, 0.15)
SLOT_PITCH = 0.1
EDGE_X = 0.17
"""The table's right edge: a block whose centre passes it falls."""
TABLE_X = (-0.30, EDGE_X)
TABLE_HALF_Y = 0.15
HALF = 0.02
"""Half the side of a block."""
FINGER_HALF_X = 0.012
CARRY_Z = 0.20
"""Hand height while moving: clear of a three-block tower with a block in hand."""
GRASP_ABOVE = 0.005
"""The hand grasps this far above the block's centre."""
PUSH_Z = 0.018
RELEASE_GAP = 0.002
PUSH_CLEARANCE = 0.015
FINGERS_OPEN = 0.035
FINGERS_CLOSED = 0.0
SPEED = 0.8
"""Hand speed for free moves, m/s."""
CHUNK = 5
"""Physics steps between two updates of the mocap target."""

RESET_POSE_NOISE = 0.002
"""Half-range (m) of the uniform offset of each block from its slot at reset."""
RESET_YAW_NOISE = 0.08
"""Half-range (rad) of each block's yaw at reset."""
PLACE_NOISE = 0.0015
"""Half-range (m) of the place controller's release error."""
PUSH_STROKE_NOISE = 0.005
"""Standard deviation (m) of the push controller's stroke error."""
HELD_MIN_Z = 0.14


@dataclass
class ActionResult:
    """What a controller did."""

    executed: bool
    """False when the action's preconditions did not hold (nothing moved)."""
    mj_steps: int
    """Physics steps taken."""


def _min_jerk(fraction: np.ndarray) -> np.ndarray:
    return fraction**3 * (10 - 15 * fraction + 6 * fraction**2)


class BlocksPhysics:
    """One MuJoCo world of the blocks task, with its controllers and its read-back."""

    def __init__(self) -> None:
        self.model = mujoco.MjModel.from_xml_path(str(SCENE_PATH))
        self.data = mujoco.MjData(self.model)
        self.block_qpos = [
            int(self.model.jnt_qposadr[self.model.joint(name).id]) for name in BLOCKS
        ]
        self.block_qvel = [int(self.model.jnt_dofadr[self.model.joint(name).id]) for name in BLOCKS]
        self.hand_qpos = int(self.model.jnt_qposadr[self.model.joint("hand").id])
        self.finger_qpos = [
            int(self.model.jnt_qposadr[self.model.joint(name).id])
            for name in ("finger_left", "finger_right")
        ]
        self.hand_body = self.model.body("hand").id
        self.steps_total = 0
        self.push_stroke_bias = 0.0
        """A systematic push stroke error (m), added to the random one: for tests and sweeps."""
        self._renderer: mujoco.Renderer | None = None
        self._renderer_size: tuple[int, int] = (0, 0)

    # -- poses ------------------------------------------------------------------------------

    def block_position(self, block: int) -> np.ndarray:
        adr = self.block_qpos[block]
        return self.data.qpos[adr : adr + 3].copy()

    def hand_position(self) -> np.ndarray:
        return self.data.xpos[self.hand_body].copy()

    def _set_block(self, block: int, xyz: np.ndarray, yaw: float) -> None:
        adr = self.block_qpos[block]
        self.data.qpos[adr : adr + 3] = xyz
        self.data.qpos[adr + 3 : adr + 7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        self.data.qvel[self.block_qvel[block] : self.block_qvel[block] + 6] = 0.0

    def _set_hand(self, xyz: np.ndarray, fingers: float) -> None:
        self.data.qpos[self.hand_qpos : self.hand_qpos + 3] = xyz
        self.data.qpos[self.hand_qpos + 3 : self.hand_qpos + 7] = (1.0, 0.0, 0.0, 0.0)
        self.data.mocap_pos[0] = xyz
        self.data.mocap_quat[0] = (1.0, 0.0, 0.0, 0.0)
        for adr in self.finger_qpos:
            self.data.qpos[adr] = fingers
        self.data.ctrl[:] = fingers

    def pose(self, config: Config, rng: np.random.Generator) -> None:
        """Put the world in ``config``, each block perturbed a little from its nominal pose."""
        if not is_valid(config):
            raise ValueError(f"not a valid configuration: {config}")
        mujoco.mj_resetData(self.model, self.data)
        held = next((b for b in range(N_BLOCKS) if config[b] == HELD), None)
        hand = np.array([0.0, 0.0, CARRY_Z])
        self._set_hand(hand, FINGERS_OPEN if held is None else HALF)
        placed: dict[int, np.ndarray] = {}

        def position_of(block: int) -> np.ndarray:
            if block in placed:
                return placed[block]
            loc = config[block]
            if loc < N_SLOTS:
                base = np.array([SLOT_X[loc], 0.0, HALF])
            else:
                base = position_of(loc - ON_BLOCK) + np.array([0.0, 0.0, 2 * HALF])
            offset = rng.uniform(-RESET_POSE_NOISE, RESET_POSE_NOISE, size=2)
            placed[block] = base + np.array([offset[0], offset[1], 0.0])
            return placed[block]

        for b in range(N_BLOCKS):
            if b == held:
                self._set_block(b, hand - np.array([0.0, 0.0, GRASP_ABOVE]), 0.0)
            else:
                yaw = float(rng.uniform(-RESET_YAW_NOISE, RESET_YAW_NOISE))
                self._set_block(b, position_of(b), yaw)
        if held is not None:
            self.data.ctrl[:] = FINGERS_CLOSED
        mujoco.mj_forward(self.model, self.data)
        self._step(60)

    def drop_on_floor(self, block: int) -> None:
        """Put ``block`` on the floor beside the table's edge, as after a fall (for pictures)."""
        self._set_block(block, np.array([EDGE_X + 0.08, 0.03 * (block - 1), -0.38]), 0.5)
        mujoco.mj_forward(self.model, self.data)

    # -- stepping ---------------------------------------------------------------------------

    def _step(self, n: int) -> None:
        mujoco.mj_step(self.model, self.data, nstep=n)
        self.steps_total += n

    def _hold(self, seconds: float, fingers: float) -> int:
        self.data.ctrl[:] = fingers
        n = max(1, round(seconds / TIMESTEP))
        self._step(n)
        return n

    def _move(self, target: np.ndarray, fingers: float, seconds: float | None = None) -> int:
        """Move the hand's target to ``target`` by minimum jerk; returns the steps taken."""
        start = self.data.mocap_pos[0].copy()
        distance = float(np.linalg.norm(target - start))
        if seconds is None:
            seconds = max(0.1, distance / SPEED)
        n_chunks = max(1, round(seconds / (TIMESTEP * CHUNK)))
        self.data.ctrl[:] = fingers
        waypoints = start + np.outer(
            _min_jerk(np.arange(1, n_chunks + 1) / n_chunks), target - start
        )
        for point in waypoints:
            self.data.mocap_pos[0] = point
            self._step(CHUNK)
        return n_chunks * CHUNK

    # -- controllers ------------------------------------------------------------------------

    def execute(self, config: Config, action: Action, rng: np.random.Generator) -> ActionResult:
        """Carry out ``action`` from the believed ``config``; refuse it when it makes no sense."""
        if not preconditions_hold(config, action):
            return ActionResult(executed=False, mj_steps=0)
        if action.kind == "pick":
            steps = self._pick(action.block)
        elif action.kind == "place_on_block":
            below = self.block_position(action.target)
            steps = self._place(below + np.array([0.0, 0.0, 2 * HALF]), rng)
        elif action.kind == "place_on_slot":
            steps = self._place(np.array([SLOT_X[action.target], 0.0, HALF]), rng)
        else:
            steps = self._push(
                action.block, config[action.block] + action.target, action.target, rng
            )
        return ActionResult(executed=True, mj_steps=steps)

    def _pick(self, block: int) -> int:
        at = self.block_position(block)
        steps = self._move(np.array([at[0], at[1], CARRY_Z]), FINGERS_OPEN)
        steps += self._move(at + np.array([0.0, 0.0, GRASP_ABOVE]), FINGERS_OPEN, 0.2)
        steps += self._hold(0.12, FINGERS_CLOSED)
        steps += self._move(np.array([at[0], at[1], CARRY_Z]), FINGERS_CLOSED, 0.2)
        return steps

    def _place(self, centre: np.ndarray, rng: np.random.Generator) -> int:
        error = rng.uniform(-PLACE_NOISE, PLACE_NOISE, size=2)
        release = centre + np.array([error[0], error[1], RELEASE_GAP + GRASP_ABOVE])
        steps = self._move(np.array([release[0], release[1], CARRY_Z]), FINGERS_CLOSED)
        steps += self._move(release, FINGERS_CLOSED, 0.2)
        steps += self._hold(0.1, FINGERS_OPEN)
        steps += self._move(np.array([release[0], release[1], CARRY_Z]), FINGERS_OPEN, 0.15)
        return steps

    def _push(self, block: int, slot: int, direction: int, rng: np.random.Generator) -> int:
        at = self.block_position(block)
        behind = at[0] - direction * (HALF + FINGER_HALF_X + PUSH_CLEARANCE)
        stroke_error = float(rng.normal(self.push_stroke_bias, PUSH_STROKE_NOISE))
        end = SLOT_X[slot] + stroke_error - direction * (HALF + FINGER_HALF_X)
        steps = self._move(np.array([behind, at[1], CARRY_Z]), FINGERS_CLOSED)
        steps += self._move(np.array([behind, at[1], PUSH_Z]), FINGERS_CLOSED, 0.2)
        steps += self._move(np.array([end, at[1], PUSH_Z]), FINGERS_CLOSED, 0.45)
        steps += self._hold(0.05, FINGERS_CLOSED)
        back = end - direction * 0.01
        steps += self._move(np.array([back, at[1], PUSH_Z]), FINGERS_CLOSED, 0.05)
        steps += self._move(np.array([back, at[1], CARRY_Z]), FINGERS_OPEN, 0.15)
        steps += self._hold(0.2, FINGERS_OPEN)
        return steps

    # -- read-back --------------------------------------------------------------------------

    def fallen_blocks(self) -> list[int]:
        """Blocks off the table: below its top, past its edge, or tipped over."""
        fallen = []
        for b in range(N_BLOCKS):
            x, y, z = self.block_position(b)
            adr = self.block_qpos[b]
            qx, qy = self.data.qpos[adr + 4], self.data.qpos[adr + 5]
            upright = 1.0 - 2.0 * (qx * qx + qy * qy)
            off_table = not (TABLE_X[0] < x < TABLE_X[1]) or abs(y) > TABLE_HALF_Y
            if z < HALF - 0.006 or off_table or (upright < 0.9 and z < HELD_MIN_Z):
                fallen.append(b)
        return fallen

    def read_config(self) -> Config:
        """The symbolic configuration the poses show (call when no block fell)."""
        positions = [self.block_position(b) for b in range(N_BLOCKS)]
        hand = self.hand_position()
        loc = [-1] * N_BLOCKS
        for b, (x, y, z) in enumerate(positions):
            if z > HELD_MIN_Z and np.hypot(x - hand[0], y - hand[1]) < HALF:
                loc[b] = HELD
        by_height = sorted(range(N_BLOCKS), key=lambda b: positions[b][2])
        for b in by_height:
            if loc[b] == HELD:
                continue
            x, y, z = positions[b]
            layer = round((z - HALF) / (2 * HALF))
            below = [
                c
                for c in range(N_BLOCKS)
                if c != b
                and loc[c] not in (-1, HELD)
                and round((positions[c][2] - HALF) / (2 * HALF)) == layer - 1
                and np.hypot(positions[c][0] - x, positions[c][1] - y) < 1.5 * HALF
                and ON_BLOCK + c not in loc
            ]
            if layer >= 1 and below:
                loc[b] = ON_BLOCK + below[0]
                continue
            free = [k for k in range(N_SLOTS) if k not in loc]
            loc[b] = min(free, key=lambda k: abs(SLOT_X[k] - x))
        config: Config = (loc[0], loc[1], loc[2])
        return config

    # -- rendering --------------------------------------------------------------------------

    def render_rgb(self, width: int = 320, height: int = 240) -> np.ndarray:
        """The scene from the front camera, (height, width, 3) uint8, shadows off."""
        if self._renderer is None or self._renderer_size != (width, height):
            if self._renderer is not None:
                self._renderer.close()
            self._renderer = mujoco.Renderer(self.model, height=height, width=width)
            self._renderer_size = (width, height)
        self._renderer.update_scene(self.data, camera="front")
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        return np.asarray(self._renderer.render(), dtype=np.uint8)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
