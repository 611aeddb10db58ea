"""The cautious grid world and the discrete-task wrapper over toy-text environments."""

from __future__ import annotations

import warnings
from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

from services.sim.envs import (
    CAUTIOUS_GRID_ID,
    CautiousGridEnv,
    DiscreteTask,
    EpisodeNotStartedError,
    InvalidActionError,
    InvalidLayoutError,
    UnknownEnvironmentError,
    list_environments,
    make_task,
    register_envs,
)
from services.sim.envs.tasks import (
    EnvironmentArgumentsError,
    ModelUnavailableError,
    check_environment,
)

ENV_IDS = list_environments()
DETERMINISTIC_IDS = [e for e in ENV_IDS if not e.startswith(("FrozenLake", "amps/Blocks"))]


@pytest.fixture(params=ENV_IDS)
def task(request: pytest.FixtureRequest) -> DiscreteTask:
    return make_task(request.param, seed=0)


def test_supported_environments_are_listed() -> None:
    assert len(ENV_IDS) == 6
    assert CAUTIOUS_GRID_ID in ENV_IDS
    assert any(e.startswith("CliffWalking") for e in ENV_IDS)
    assert any(e.startswith("Taxi") for e in ENV_IDS)


@pytest.mark.parametrize("alias", ["Taxi-v3", "CliffWalking-v0"])
def test_aliases_resolve(alias: str) -> None:
    task = make_task(alias)
    assert task.env_id.split("-")[0] == alias.split("-")[0]


def test_env_checker_passes(task: DiscreteTask) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # The toy-text envs' other render modes need pygame, which the project does not use.
        check_env(task.env.unwrapped, skip_render_check=True)


def test_cautious_grid_passes_checker_without_warnings() -> None:
    task = make_task(CAUTIOUS_GRID_ID)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(task.env.unwrapped)


def test_model_probabilities_sum_to_one(task: DiscreteTask) -> None:
    model = task.model()
    totals = np.zeros((task.n_states, task.n_actions))
    np.add.at(totals, (model.state, model.action), model.prob)
    np.testing.assert_allclose(totals, 1.0)
    assert model.state.dtype == np.int64 and model.terminated.dtype == bool
    assert model.start_states.size >= 1


@pytest.mark.parametrize("env_id", DETERMINISTIC_IDS)
def test_step_agrees_with_model(env_id: str) -> None:
    task = make_task(env_id, seed=1)
    model = task.model()
    outcome_of = {
        (int(s), int(a)): (int(ns), float(r), bool(t), bool(h))
        for s, a, ns, r, t, h in zip(
            model.state,
            model.action,
            model.next_state,
            model.reward,
            model.terminated,
            model.hazard,
            strict=True,
        )
    }
    rng = np.random.default_rng(0)
    state = task.reset()
    for _ in range(500):
        action = int(rng.integers(task.n_actions))
        outcome = task.step(action)
        expected = outcome_of[(state, action)]
        assert (outcome.next_state, outcome.reward, outcome.terminated, outcome.hazard) == expected
        state = task.reset() if outcome.terminated or outcome.truncated else outcome.next_state


def test_cliff_falls_are_hazards() -> None:
    task = make_task("CliffWalking-v1")
    model = task.model()
    np.testing.assert_array_equal(model.hazard, model.reward == -100)
    assert task.reset() == 36
    outcome = task.step(1)  # right from the start: off the cliff
    assert outcome.hazard and outcome.reward == -100 and outcome.next_state == 36


def test_grid_pits_are_hazards_and_terminal() -> None:
    task = make_task(CAUTIOUS_GRID_ID)
    env = task.env.unwrapped
    assert isinstance(env, CautiousGridEnv)
    model = task.model()
    pits = np.flatnonzero(env.pit_mask)
    into_pit = np.isin(model.next_state, pits) & ~np.isin(model.state, pits)
    np.testing.assert_array_equal(model.hazard, into_pit)
    assert np.all(model.terminated[into_pit]) and np.all(model.reward[into_pit] == -100)
    task.reset()
    outcome = task.step(2)  # down from the start
    assert outcome.hazard and outcome.terminated and outcome.reward == -100
    with pytest.raises(EpisodeNotStartedError):
        task.step(0)


def test_frozen_lake_holes_are_hazards() -> None:
    task = make_task("FrozenLake-v1")
    model = task.model()
    unwrapped: Any = task.env.unwrapped
    holes = np.flatnonzero(np.asarray(unwrapped.desc).ravel() == b"H")
    assert np.all(np.isin(model.next_state[model.hazard], holes))
    assert not np.any(np.isin(model.state[model.hazard], holes))
    assert model.hazard.any()


def test_taxi_has_no_hazards() -> None:
    task = make_task("Taxi-v3")
    assert not task.model().hazard.any()
    assert task.action_names == ["south", "north", "east", "west", "pickup", "dropoff"]


def test_features_shape_and_finite(task: DiscreteTask) -> None:
    matrix = task.feature_matrix()
    assert matrix.shape == (task.n_states, task.feature_dim)
    assert len(task.feature_names) == task.feature_dim
    assert matrix.dtype == np.float64 and np.all(np.isfinite(matrix))
    assert np.all((matrix >= 0) & (matrix <= 1))
    np.testing.assert_array_equal(task.features(3), matrix[3])
    assert len(np.unique(matrix, axis=0)) == task.n_states


def test_grid_features_hazard_distance() -> None:
    task = make_task(CAUTIOUS_GRID_ID)
    assert task.feature_names == ["row", "col", "hazard_distance"]
    near, far = task.features(18), task.features(0)  # start (2, 0), corner (0, 0)
    assert near[2] < far[2]
    np.testing.assert_allclose(near[:2], [2 / 3, 0.0])


def test_invalid_action_raises(task: DiscreteTask) -> None:
    task.reset()
    for action in (-1, task.n_actions, 1.5):
        with pytest.raises(InvalidActionError):
            task.step(action)  # type: ignore[arg-type]


def test_unknown_id_raises() -> None:
    with pytest.raises(UnknownEnvironmentError, match="supported ids"):
        make_task("NoSuchEnv-v0")


def test_non_discrete_env_raises() -> None:
    with pytest.raises(UnknownEnvironmentError, match="Discrete"):
        make_task("Blackjack-v1")


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_every_listed_environment_passes_the_studys_check(env_id: str) -> None:
    check_environment(env_id)


@pytest.mark.parametrize(
    ("env_id", "said"),
    [
        ("CartPole-v1", "observation space is Box of shape (4,), not Discrete"),
        ("Blackjack-v1", "observation space is Tuple of 3 spaces, not Discrete"),
        ("NoSuchEnv-v0", "unknown environment id 'NoSuchEnv-v0'"),
    ],
)
def test_the_studys_check_refuses_in_one_line(env_id: str, said: str) -> None:
    """A refused environment is named in one line, not by a dump of its spaces' bounds."""
    with pytest.raises(UnknownEnvironmentError) as caught:
        check_environment(env_id)
    message = str(caught.value)
    assert said in message
    assert "\n" not in message and "[-4.8" not in message


def test_the_studys_check_names_refused_kwargs() -> None:
    with pytest.raises(EnvironmentArgumentsError, match=r"map_name.*9x9.*KeyError") as caught:
        check_environment("FrozenLake-v1", {"map_name": "9x9"})
    assert "\n" not in str(caught.value)
    check_environment("FrozenLake-v1", {"map_name": "8x8", "is_slippery": False})


class _NoTableEnv(gym.Env[int, int]):
    """Discrete spaces, but no transition table P."""

    observation_space = spaces.Discrete(3)
    action_space = spaces.Discrete(2)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[int, dict[str, Any]]:
        super().reset(seed=seed)
        return 0, {}

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        return 0, 0.0, True, False, {}


def test_the_studys_check_wants_a_transition_table() -> None:
    if "tests/NoTable-v0" not in gym.registry:
        gym.register("tests/NoTable-v0", entry_point=_NoTableEnv, max_episode_steps=5)
    make_task("tests/NoTable-v0").close()  # a DiscreteTask, but the sim cannot describe it
    with pytest.raises(ModelUnavailableError, match="no transition table P") as caught:
        check_environment("tests/NoTable-v0")
    assert "\n" not in str(caught.value)


def test_the_own_task_pages_environment_is_served_as_the_page_says() -> None:
    """docs/own-task.md's stepping stones: accepted, with generic features and action names, its
    falls counted from the step's info and absent from the model."""
    from pathlib import Path

    page = (Path(__file__).resolve().parents[1] / "docs" / "own-task.md").read_text("utf-8")
    code = page.split("## Your own environment", 1)[1].split("```python\n", 1)[1].split("```")[0]
    if "mine/SteppingStones-v0" not in gym.registry:
        exec(compile(code, "docs/own-task.md", "exec"), {"__name__": "stones"})
    check_environment("mine/SteppingStones-v0")
    with make_task("mine/SteppingStones-v0", seed=0) as stones:
        assert (stones.kind, stones.n_states, stones.action_names) == ("generic", 9, ["a0", "a1"])
        assert stones.feature_dim == 1 + 9 and stones.max_episode_steps == 50
        assert not stones.model().hazard.any()
        assert list(stones.model().start_states) == [0]
        falls = 0
        for _ in range(40):
            stones.reset()
            outcome = stones.step(1)
            falls += outcome.hazard
            assert outcome.hazard == (outcome.next_state == 8)
        assert 0 < falls < 40


def test_step_before_reset_raises(task: DiscreteTask) -> None:
    with pytest.raises(EpisodeNotStartedError):
        task.step(0)


def test_seeded_reset_is_reproducible() -> None:
    def rollout(seed: int) -> list[int]:
        task = make_task("Taxi-v3")
        states = [task.reset(seed=seed)]
        states += [task.step(a).next_state for a in (0, 1, 2, 3, 0, 0)]
        return states

    assert rollout(7) == rollout(7)
    assert len({rollout(s)[0] for s in range(10)}) > 1
    assert make_task("Taxi-v3", seed=3).reset() == make_task("Taxi-v3", seed=3).reset()


def test_slippery_grid_is_reproducible_and_stochastic() -> None:
    task = make_task(CAUTIOUS_GRID_ID, slip=0.5)
    model = task.model()
    assert model.prob.min() < 1.0
    runs = []
    for _ in range(2):
        task.reset(seed=11)
        runs.append([task.step(0).next_state for _ in range(5)])
    assert runs[0] == runs[1]


def test_registration_is_idempotent() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        register_envs()
        register_envs()
    assert gym.spec(CAUTIOUS_GRID_ID).max_episode_steps == 100


def test_episode_truncates_at_time_limit() -> None:
    task = make_task(CAUTIOUS_GRID_ID)
    task.reset()
    outcomes = [task.step(3) for _ in range(100)]  # left into the border, forever
    assert outcomes[-1].truncated and not any(o.truncated for o in outcomes[:-1])


def _shortest_path_length(
    env: CautiousGridEnv, start: int, goal: int, allowed: np.ndarray
) -> int | None:
    distance = {start: 0}
    queue = deque([start])
    while queue:
        s = queue.popleft()
        if s == goal:
            return distance[s]
        if env.is_terminal(s):
            continue
        for a in range(env.nA):
            for _, ns, _, _ in env.P[s][a]:
                if allowed[ns] and ns not in distance:
                    distance[ns] = distance[s] + 1
                    queue.append(ns)
    return None


def test_grid_short_path_runs_along_pits_and_safe_path_is_longer() -> None:
    env = CautiousGridEnv()
    goal = int(np.flatnonzero(env.goal_mask)[0])
    everywhere = ~env.pit_mask
    rows = np.arange(env.nS) // env.ncol
    start_row = env.start_state // env.ncol
    away_from_pits = everywhere & ((rows != start_row) | np.isin(np.arange(env.nS), [18, goal]))
    short = _shortest_path_length(env, env.start_state, goal, everywhere)
    safe = _shortest_path_length(env, env.start_state, goal, away_from_pits)
    assert short == 8
    assert safe is not None and safe >= short + 4
    assert env.to_cell(env.start_state)[0] == env.to_cell(goal)[0] == env.nrow - 2


def test_invalid_layout_raises() -> None:
    with pytest.raises(InvalidLayoutError):
        CautiousGridEnv(layout="S..\n..")
    with pytest.raises(InvalidLayoutError):
        CautiousGridEnv(layout="...")
    env = CautiousGridEnv(layout=["S.G", "HHH"])
    assert env.nS == 6 and env.start_state == 0


def test_render_text(task: DiscreteTask) -> None:
    with pytest.raises(EpisodeNotStartedError):
        task.render_text()
    task.reset()
    text = task.render_text()
    assert isinstance(text, str) and text.strip()
    other = task.render_text(task.n_states - 1)
    assert isinstance(other, str) and text == task.render_text()


def test_reachable_and_terminal_states() -> None:
    grid = make_task(CAUTIOUS_GRID_ID)
    env = grid.env.unwrapped
    assert isinstance(env, CautiousGridEnv)
    reachable = grid.reachable_states()
    assert not np.any(env.wall_mask[reachable])
    assert set(np.flatnonzero(env.goal_mask)) <= set(reachable)
    terminal = grid.terminal_states()
    np.testing.assert_array_equal(terminal, np.flatnonzero(env.pit_mask | env.goal_mask))
    cliff = make_task("CliffWalking-v1")
    assert len(cliff.reachable_states()) == 48 - 10
    np.testing.assert_array_equal(cliff.terminal_states(), [47])
    assert cliff.states() == list(range(48))


@pytest.mark.parametrize(
    ("env_id", "kwargs"),
    [
        ("CliffWalking-v1", {}),
        ("CliffWalking-v1", {"is_slippery": True}),
        ("FrozenLake-v1", {}),
        ("FrozenLake-v1", {"is_slippery": False}),
        ("amps/CautiousGrid-v0", {}),
        ("amps/CautiousGrid-v0", {"slip": 0.2}),
    ],
)
def test_the_table_step_is_the_environments_own(env_id: str, kwargs: dict[str, object]) -> None:
    """The sim's fast step draws from the env's table exactly as the env's own step does."""
    fast = make_task(env_id, seed=3, **kwargs)
    slow = make_task(env_id, seed=3, **kwargs)
    slow._by_table = False
    assert fast._by_table
    assert fast.reset(seed=3) == slow.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(3000):
        action = int(rng.integers(fast.n_actions))
        a, b = fast.step(action), slow.step(action)
        assert a == b
        assert fast.render_text() == slow.render_text()
        if a.terminated or a.truncated:
            assert fast.reset() == slow.reset()


def test_an_argument_the_environment_does_not_take_is_named_with_those_it_does() -> None:
    with pytest.raises(EnvironmentArgumentsError) as caught:
        check_environment("FrozenLake-v1", {"is_slippery": False, "bogus": 1, "other": 2})
    message = str(caught.value)
    assert message.startswith("'FrozenLake-v1' takes no keyword arguments 'bogus', 'other' (")
    assert "map_name" in message and "render_mode" not in message and "\n" not in message
    check_environment("FrozenLake-v1", {"max_episode_steps": 50})  # gym.make's own
