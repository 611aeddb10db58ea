"""Task declarations (services/sim/envs/specs.py): each shipped task is served as declared, a
table step is exactly Gymnasium's own step, the cautious grid's step is its table, and a task
declared from outside the project is served by its declaration."""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from services.sim.envs import CautiousGridEnv, list_environments, make_task, specs
from services.sim.envs.specs import GENERIC, TASKS
from services.sim.envs.tasks import resolve_env_id

TABLE_CASES: list[tuple[str, dict[str, Any]]] = [
    ("CliffWalking-v1", {"max_episode_steps": 60}),
    ("CliffWalking-v1", {"is_slippery": True, "max_episode_steps": 60}),
    ("FrozenLake-v1", {}),
    ("FrozenLake-v1", {"is_slippery": False, "max_episode_steps": 30}),
    ("FrozenLake-v1", {"map_name": "8x8"}),
    ("amps/CautiousGrid-v0", {"max_episode_steps": 40}),
    ("amps/CautiousGrid-v0", {"slip": 0.2}),
    ("amps/CautiousGrid-v0", {"slip": 0.5, "layout": ["S.#.G", "..H..", "H...."]}),
]
STEPS = 400


def test_every_shipped_task_is_declared_once_and_served_as_declared() -> None:
    kinds = [spec.kind for spec in TASKS]
    assert len(set(kinds)) == len(kinds) and GENERIC.kind not in kinds
    available = list_environments()
    served = [(spec, i) for spec in TASKS for i in spec.ids if resolve_env_id(i) in available]
    assert len(served) == len(available)
    for spec, env_id in served:
        with make_task(env_id, seed=0) as task:
            assert task.spec is spec and task.kind == spec.kind
            assert task.action_names == list(spec.action_names)
            assert task._by_table == (spec.step == "table")


def test_every_table_stepped_task_is_checked_against_gymnasium() -> None:
    checked = {make_task(env_id).kind for env_id, _ in TABLE_CASES}
    assert checked == {spec.kind for spec in TASKS if spec.step == "table"}


@pytest.mark.parametrize(("env_id", "kwargs"), TABLE_CASES)
def test_a_table_step_is_gymnasiums_own_step(env_id: str, kwargs: dict[str, Any]) -> None:
    """Same seeds, same actions: the same next states, rewards, terminated and truncated as the
    environment made and stepped by Gymnasium alone."""
    for seed in (0, 7):
        task = make_task(env_id, **kwargs)
        own = gym.make(task.env_id, **kwargs)
        assert task._by_table
        assert task.reset(seed=seed) == own.reset(seed=seed)[0]
        actions = np.random.default_rng(seed)
        ends = 0
        for _ in range(STEPS):
            action = int(actions.integers(task.n_actions))
            by_table = task.step(action)
            state, reward, terminated, truncated, info = own.step(action)
            assert by_table[:4] == (state, reward, terminated, truncated)
            if "hazard" in info:
                assert by_table.hazard == info["hazard"]
            if terminated or truncated:
                ends += 1
                assert task.reset() == own.reset()[0]
        assert ends > 0
        own.close()
        task.close()


@pytest.mark.parametrize("slip", [0.0, 0.2, 0.5])
@pytest.mark.parametrize("layout", [None, ["S.#.G", "..H..", "H#..G"]])
def test_the_cautious_grids_step_is_its_table(slip: float, layout: list[str] | None) -> None:
    """From every state, by every action, over several draws, `CautiousGridEnv.step` gives the
    entry of its table `P` that the draw picks, and says it is a hazard where the model does:
    the sim steps the grid by its table, so a step that disagreed would change no study."""
    env = CautiousGridEnv(layout=layout, slip=slip)
    env.reset(seed=3)
    hazard_of = {
        (int(s), int(a), int(ns)): bool(h) for s, a, ns, h in zip(*_model_columns(env), strict=True)
    }
    for state in range(env.nS):
        for action in range(env.nA):
            outcomes = env.P[state][action]
            assert sum(p for p, *_ in outcomes) == pytest.approx(1.0)
            for _ in range(4):
                draw = copy.deepcopy(env.np_random).random()
                cumulative = np.cumsum([p for p, *_ in outcomes])
                expected = outcomes[int(np.argmax(cumulative > draw))]
                env.s = state
                next_state, reward, terminated, truncated, info = env.step(action)
                assert (info["prob"], next_state, reward, terminated) == expected
                assert not truncated and env.s == next_state and env.lastaction == action
                assert info["hazard"] == hazard_of[(state, action, next_state)]


def _model_columns(env: CautiousGridEnv) -> tuple[np.ndarray, ...]:
    with make_task("amps/CautiousGrid-v0", layout=env.desc, slip=env.slip) as task:
        model = task.model()
        return model.state, model.action, model.next_state, model.hazard


def test_an_undeclared_environment_is_served_as_generic() -> None:
    from tests.test_task_descriptions import STONES_ID, register_stones

    register_stones()
    with make_task(STONES_ID, seed=0) as stones:
        assert stones.spec is GENERIC and stones.kind == "generic"
        assert stones.action_names == ["a0", "a1"] and not stones.model().hazard.any()
        assert not stones._by_table


def test_the_own_task_pages_declaration_is_served_as_declared(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """docs/own-task.md's declaration of the stepping stones: its names, features and hazards
    are the task's, and it leaves the shipped declarations alone."""
    from tests.test_task_descriptions import DOCS, STONES_ID, register_stones

    monkeypatch.setattr(specs, "_registered", [])
    register_stones()
    page = DOCS.read_text("utf-8")
    code = page.split("## Telling the sim about your task", 1)[1]
    code = code.split("```python\n", 1)[1].split("```")[0]
    stones_class: Any = gym.spec(STONES_ID).entry_point
    namespace = dict(stones_class.__init__.__globals__)  # the page's stones.py, run
    exec(compile(code, str(DOCS), "exec"), namespace)  # as the end of stones.py
    with make_task(STONES_ID, seed=0) as stones:
        assert stones.kind == "stones" and stones.action_names == ["step", "jump"]
        assert stones.feature_names == ["across", "in_water"]
        matrix = stones.feature_matrix()
        assert matrix.shape == (9, 2) and len(np.unique(matrix, axis=0)) == 9
        model = stones.model()
        np.testing.assert_array_equal(model.hazard, (model.next_state == 8) & (model.state != 8))
    with make_task("CliffWalking-v1") as cliff:
        assert cliff.spec is specs.CLIFF_WALKING
