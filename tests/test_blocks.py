"""The blocks task: symbolic model, MuJoCo controllers, their agreement, and the sim service."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from schemas.messages import (
    EnvDescribeRequest,
    EnvDescription,
    EnvRender,
    EnvRenderRequest,
    EnvResetReply,
    EnvResetRequest,
    EnvStepReply,
    EnvStepRequest,
)
from services.bus import RemoteError
from services.oracle.teacher import TabularModel, teacher_policy
from services.sim.envs import (
    BLOCKS_ID,
    BLOCKS_SYMBOLIC_ID,
    InvalidActionError,
    list_environments,
    make_task,
)
from services.sim.envs.blocks import (
    ACTION_NAMES,
    ACTIONS,
    GOAL,
    PUSH_OFF_PROB,
    START,
    BlocksPhysicsEnv,
    BlocksWorld,
    calibrate_push_off,
    encode_png,
)
from services.sim.envs.blocks.agreement import compare_modes
from services.sim.envs.blocks.symbolic import (
    FALL_REWARD,
    GOAL_REWARD,
    HELD,
    ON_BLOCK,
    STEP_REWARD,
    Config,
    apply,
)
from tests.conftest import BusFactory
from tests.helpers import wait_sim

SAFE_ROUTE = [
    "pick blue",
    "place blue on slot 3 (pad)",
    "pick green",
    "place green on blue",
    "pick red",
    "place red on green",
]
PUSH_ROUTE = ["push blue right", *SAFE_ROUTE[2:]]
RED, GREEN, BLUE = 0, 1, 2


def _act(name: str) -> int:
    return ACTION_NAMES.index(name)


@pytest.fixture(scope="module")
def physics_env() -> BlocksPhysicsEnv:
    env = BlocksPhysicsEnv()
    env.reset(seed=0)
    return env


# -- the symbolic model -------------------------------------------------------------------------


def test_state_and_action_spaces() -> None:
    world = BlocksWorld()
    assert world.n_states == 183 and world.n_actions == 27
    assert len(set(ACTION_NAMES)) == 27
    assert {
        "pick red",
        "place red on blue",
        "push green left",
        "place blue on slot 3 (pad)",
    } <= set(ACTION_NAMES)
    assert world.configs[world.start_state] == START and world.configs[world.goal_state] == GOAL


def test_both_ids_are_listed_and_limited_to_50_steps() -> None:
    ids = list_environments()
    assert BLOCKS_ID in ids and BLOCKS_SYMBOLIC_ID in ids
    assert make_task(BLOCKS_SYMBOLIC_ID).max_episode_steps == 50


def test_features_are_unique_and_in_unit_range() -> None:
    task = make_task(BLOCKS_SYMBOLIC_ID)
    matrix = task.feature_matrix()
    assert matrix.shape == (183, len(task.feature_names)) == (183, task.feature_dim)
    assert np.all((matrix >= 0) & (matrix <= 1)) and len(np.unique(matrix, axis=0)) == 183
    start = dict(zip(task.feature_names, task.features(task.reset()), strict=True))
    assert start["push_risk"] == 1.0 and start["hand_empty"] == 1.0 and start["goal_progress"] == 0


def test_model_is_exact_and_hazards_are_falls() -> None:
    task = make_task(BLOCKS_SYMBOLIC_ID)
    model = task.model()
    totals = np.zeros((task.n_states, task.n_actions))
    np.add.at(totals, (model.state, model.action), model.prob)
    np.testing.assert_allclose(totals, 1.0)
    world = BlocksWorld()
    fell = np.isin(model.next_state, world.fell_states) & ~np.isin(model.state, world.fell_states)
    np.testing.assert_array_equal(model.hazard, fell)
    np.testing.assert_allclose(model.prob[model.hazard], PUSH_OFF_PROB)
    assert np.all(model.reward[model.hazard] == FALL_REWARD) and np.all(model.terminated[fell])


def test_nonsense_actions_fail_harmlessly() -> None:
    task = make_task(BLOCKS_SYMBOLIC_ID, seed=0)
    start = task.reset()
    for name in ("place red on blue", "place green on slot 3 (pad)", "push red left"):
        outcome = task.step(_act(name))
        assert outcome.next_state == start and outcome.reward == STEP_REWARD
        assert not outcome.terminated and not outcome.hazard
    task.step(_act("pick blue"))
    held = task.state
    for name in ("pick red", "push green right", "place red on green"):
        assert task.step(_act(name)).next_state == held


def test_symbolic_routes_reach_the_goal() -> None:
    task = make_task(BLOCKS_SYMBOLIC_ID, push_off_prob=0.0)
    for route in (SAFE_ROUTE, PUSH_ROUTE):
        task.reset(seed=1)
        outcomes = [task.step(_act(name)) for name in route]
        assert outcomes[-1].terminated and outcomes[-1].reward == GOAL_REWARD
        assert all(o.reward == STEP_REWARD for o in outcomes[:-1])


def test_cautious_teacher_picks_and_places_optimal_pushes() -> None:
    task = make_task(BLOCKS_SYMBOLIC_ID)
    model = TabularModel.from_object(task.model())
    start = int(model.start_states[0])
    optimal, cautious = teacher_policy(model, "optimal"), teacher_policy(model, "cautious")
    assert task.action_names[optimal.greedy[start]] == "push blue right"
    assert task.action_names[cautious.greedy[start]] == "pick blue"
    assert [task.action_names[cautious.greedy[s]] for s in cautious.path[:-1]] == SAFE_ROUTE
    assert [task.action_names[optimal.greedy[s]] for s in optimal.path[:-1]] == PUSH_ROUTE


def test_fall_ends_the_episode_with_a_penalty_symbolic() -> None:
    task = make_task(BLOCKS_SYMBOLIC_ID, seed=0, push_off_prob=1.0)
    task.reset()
    outcome = task.step(_act("push blue right"))
    assert outcome.hazard and outcome.terminated and outcome.reward == FALL_REWARD
    assert "BLUE FELL" in task.render_text()


def test_symbolic_push_off_rate_matches_its_probability() -> None:
    task = make_task(BLOCKS_SYMBOLIC_ID, seed=5)
    falls = 0
    for _ in range(4000):
        task.reset()
        falls += task.step(_act("push blue right")).hazard
    assert abs(falls / 4000 - PUSH_OFF_PROB) < 0.015


def test_out_of_range_action_gets_a_clear_error() -> None:
    task = make_task(BLOCKS_SYMBOLIC_ID)
    task.reset()
    with pytest.raises(InvalidActionError, match=r"out of range \[0, 27\).*pick red"):
        task.step(27)
    with pytest.raises(ValueError, match="action must be an int"):
        task.env.unwrapped.step(-1)


def test_text_rendering_draws_towers_and_the_pad() -> None:
    task = make_task(BLOCKS_SYMBOLIC_ID)
    task.reset()
    text = task.render_text()
    assert "[R]" in text and "[G]" in text and "[B]" in text and "P=|" in text
    goal_text = task.render_text(BlocksWorld().goal_state)
    lines = goal_text.splitlines()
    assert "GOAL BUILT" in goal_text and lines[1].split() == [".", ".", ".", "[R]"]


def test_symbolic_mode_does_not_import_mujoco() -> None:
    code = (
        "import sys\n"
        "from services.sim.envs import make_task\n"
        "task = make_task('amps/BlocksSymbolic-v0', seed=0)\n"
        "task.reset(); task.step(0); task.model()\n"
        "assert 'mujoco' not in sys.modules, 'mujoco was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=os.getcwd(), timeout=60)


# -- the physics --------------------------------------------------------------------------------


def test_env_checker_passes_both_modes() -> None:
    for env_id in (BLOCKS_SYMBOLIC_ID, BLOCKS_ID):
        task = make_task(env_id, seed=0)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(task.env.unwrapped)
        task.close()


@pytest.mark.parametrize(
    ("config", "action"),
    [
        (START, "pick blue"),
        (START, "pick red"),
        ((0, 1, HELD), "place blue on slot 3 (pad)"),
        ((0, 1, HELD), "place blue on red"),
        ((0, HELD, 3), "place green on blue"),
        ((ON_BLOCK + GREEN, 2, HELD), "place blue on red"),
        ((HELD, ON_BLOCK + BLUE, 3), "place red on green"),
        ((ON_BLOCK + BLUE, 0, 3), "pick red"),
        ((0, 1, 3), "push green right"),
        ((0, 2, 3), "push green left"),
        ((1, 2, 3), "push red left"),
        (START, "push blue right"),
    ],
)
def test_each_controller_succeeds_on_a_clean_scene(
    physics_env: BlocksPhysicsEnv, config: Config, action: str
) -> None:
    physics_env.reset(seed=0)
    physics_env.physics.push_stroke_bias = -0.004 if action == "push blue right" else 0.0
    physics_env.set_state(physics_env.world.state_of[config])
    next_state, reward, _, _, info = physics_env.step(_act(action))
    physics_env.physics.push_stroke_bias = 0.0
    expected = apply(config, ACTIONS[_act(action)])
    assert physics_env.world.configs[next_state] == expected, physics_env.world.describe(next_state)
    assert expected != config and not info["hazard"] and 200 <= info["mj_steps"] <= 1500
    assert reward == (GOAL_REWARD if expected == GOAL else STEP_REWARD)


def test_physics_routes_build_the_goal_stack() -> None:
    task = make_task(BLOCKS_ID, seed=2)
    task.reset()
    outcomes = [task.step(_act(name)) for name in SAFE_ROUTE]
    assert outcomes[-1].terminated and outcomes[-1].reward == GOAL_REWARD
    assert not any(o.hazard for o in outcomes)


def test_physics_fall_ends_the_episode_with_a_penalty(physics_env: BlocksPhysicsEnv) -> None:
    physics_env.reset(seed=4)
    physics_env.physics.push_stroke_bias = 0.03
    try:
        state, reward, terminated, _, info = physics_env.step(_act("push blue right"))
    finally:
        physics_env.physics.push_stroke_bias = 0.0
    assert info["hazard"] and terminated and reward == FALL_REWARD
    assert physics_env.world.fallen_block(state) == BLUE
    assert physics_env.physics.block_position(BLUE)[2] < 0.0
    again = physics_env.step(_act("pick red"))
    assert again[0] == state and again[1] == 0.0 and again[2]


def test_refused_physics_action_moves_nothing(physics_env: BlocksPhysicsEnv) -> None:
    physics_env.reset(seed=1)
    before = [physics_env.physics.block_position(b) for b in range(3)]
    state, reward, *_, info = physics_env.step(_act("place red on blue"))
    assert state == physics_env.world.start_state and reward == STEP_REWARD
    assert info["mj_steps"] == 0
    after = [physics_env.physics.block_position(b) for b in range(3)]
    np.testing.assert_allclose(before, after)


def test_seeded_physics_episode_is_reproducible() -> None:
    def episode(seed: int) -> tuple[list[int], np.ndarray]:
        task = make_task(BLOCKS_ID, seed=seed)
        states = [task.reset()]
        for name in ["push blue left", "push green right", "pick red", "place red on green"]:
            states.append(task.step(_act(name)).next_state)
        physics = task.env.unwrapped.physics  # type: ignore[attr-defined]
        poses = np.array([physics.block_position(b) for b in range(3)])
        task.close()
        return states, poses

    (states_a, poses_a), (states_b, poses_b) = episode(7), episode(7)
    assert states_a == states_b
    np.testing.assert_array_equal(poses_a, poses_b)
    _, poses_c = episode(8)
    assert not np.array_equal(poses_a, poses_c)


def test_symbolic_and_physics_agree_on_a_small_sample() -> None:
    report = compare_modes(40, seed=3)
    assert report.n == 40 and report.share >= 0.95, "\n".join(report.lines())


def test_render_rgb_and_png() -> None:
    task = make_task(BLOCKS_ID, seed=0)
    task.reset()
    env = task.env.unwrapped
    assert isinstance(env, BlocksPhysicsEnv)
    image = env.render_rgb(320, 240)
    assert image.shape == (240, 320, 3) and image.dtype == np.uint8 and image.std() > 10
    png = task.render_png()
    assert png is not None and png.startswith(b"\x89PNG\r\n\x1a\n") and b"IEND" in png[-12:]
    assert make_task("amps/CautiousGrid-v0").render_png() is None
    symbolic = make_task(BLOCKS_SYMBOLIC_ID)
    symbolic.reset()
    assert symbolic.env.unwrapped.render_rgb().shape == (240, 320, 3)  # type: ignore[attr-defined]
    task.close()


def test_png_encoder_round_trips_through_matplotlib() -> None:
    import io

    import matplotlib.image

    image = np.random.default_rng(0).integers(0, 256, size=(5, 7, 3), dtype=np.uint8)
    decoded = matplotlib.image.imread(io.BytesIO(encode_png(image)), format="png")
    np.testing.assert_array_equal(np.round(decoded[..., :3] * 255).astype(np.uint8), image)


# -- the sim service ----------------------------------------------------------------------------


@pytest.mark.zenoh
def test_sim_service_serves_the_blocks_task(make_bus: BusFactory, sim_service: object) -> None:
    client = make_bus("learner", "r0")
    wait_sim(client)
    k = client.keys
    desc = client.request(
        k.sim("r0", "describe"),
        EnvDescribeRequest(robot="r0", env_id=BLOCKS_ID, seed=1),
        EnvDescription,
        timeout=20.0,
    )
    assert desc.n_states == 183 and desc.n_actions == 27 and desc.max_episode_steps == 50
    assert desc.action_names[0] == "pick red" and desc.features is not None
    reset = client.request(k.sim("r0", "reset"), EnvResetRequest(robot="r0"), EnvResetReply)
    assert reset.state in desc.start_states
    step = client.request(
        k.sim("r0", "step"), EnvStepRequest(robot="r0", action=_act("pick blue")), EnvStepReply
    )
    assert step.reward == STEP_REWARD and not step.terminated and step.state != reset.state
    render = client.request(k.sim("r0", "render"), EnvRenderRequest(robot="r0"), EnvRender)
    assert "hand: blue" in render.text
    with pytest.raises(RemoteError, match=r"out of range \[0, 27\)"):
        client.request(k.sim("r0", "step"), EnvStepRequest(robot="r0", action=27), EnvStepReply)


# -- slow: figures on larger samples ----------------------------------------------------------


@pytest.mark.slow
def test_agreement_reaches_99_percent() -> None:
    report = compare_modes(500, seed=11)
    assert report.share >= 0.99, "\n".join(report.lines())


@pytest.mark.slow
def test_physics_push_off_rate_matches_the_symbolic_probability() -> None:
    share, _ = calibrate_push_off(1500, seed=21)
    assert abs(share - PUSH_OFF_PROB) < 0.016
