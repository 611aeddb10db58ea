"""The oracle's teacher model: value iteration, optimal and cautious policies, noisy labels."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest

from services.oracle.teacher import (
    GOAL_TOLERANCE,
    InvalidModelError,
    OracleTeacher,
    TabularModel,
    TeacherPolicy,
    goal_probability,
    policy_return,
    random_policy_return,
    risky_mask,
    teacher_policy,
    value_iteration,
)
from services.sim.envs import CAUTIOUS_GRID_ID, make_task


def model_of(env_id: str) -> TabularModel:
    source = make_task(env_id).model()
    return TabularModel(**{f.name: getattr(source, f.name) for f in fields(TabularModel)})


def chain_model() -> TabularModel:
    """0 -> 1 -> 2 (goal). Action 0 moves right (-1, or +10 entering 2), action 1 stays (0)."""
    rows = [
        # state, action, prob, next_state, reward, terminated
        (0, 0, 1.0, 1, -1.0, False),
        (0, 1, 1.0, 0, 0.0, False),
        (1, 0, 1.0, 2, 10.0, True),
        (1, 1, 1.0, 1, 0.0, False),
        (2, 0, 1.0, 2, 0.0, True),
        (2, 1, 1.0, 2, 0.0, True),
    ]
    s, a, p, ns, r, t = (np.array(c) for c in zip(*rows, strict=True))
    return TabularModel(
        n_states=3,
        n_actions=2,
        state=s,
        action=a,
        prob=p,
        next_state=ns,
        reward=r,
        terminated=t,
        hazard=np.zeros(len(rows), dtype=bool),
        start_states=np.array([0]),
    )


def test_value_iteration_on_a_chain() -> None:
    gamma = 0.9
    v, q = value_iteration(chain_model(), gamma=gamma)
    v1 = 10.0
    v0 = -1.0 + gamma * v1
    expected_q = np.array([[v0, gamma * v0], [v1, gamma * v1], [0.0, 0.0]])
    np.testing.assert_allclose(q, expected_q, atol=1e-7)
    np.testing.assert_allclose(v, [v0, v1, 0.0], atol=1e-7)


def test_value_iteration_is_fast_on_taxi() -> None:
    model = model_of("Taxi-v3")
    v, q = value_iteration(model)
    assert q.shape == (500, 6) and np.all(np.isfinite(v))


def test_invalid_model_raises() -> None:
    model = chain_model()
    with pytest.raises(InvalidModelError, match="sum to probability 1"):
        TabularModel(
            **{**{f.name: getattr(model, f.name) for f in fields(model)}, "prob": 0.5 * model.prob}
        )


def grid_cells(path: list[int], ncols: int) -> list[tuple[int, int]]:
    return [divmod(s, ncols) for s in path]


def test_optimal_teacher_takes_the_short_path_on_the_grid() -> None:
    model = model_of(CAUTIOUS_GRID_ID)
    policy = teacher_policy(model, "optimal")
    cells = grid_cells(policy.path, 9)
    assert cells == [(2, c) for c in range(9)]


def test_cautious_teacher_takes_the_safe_path_on_the_grid() -> None:
    model = model_of(CAUTIOUS_GRID_ID)
    policy = teacher_policy(model, "cautious")
    cells = grid_cells(policy.path, 9)
    assert cells[0] == (2, 0) and cells[-1] == (2, 8)
    assert any(row == 0 for row, _ in cells)
    risky = risky_mask(model)
    assert not any(risky[s] for s in policy.path[1:])
    assert len(policy.path) - 1 >= 8 + 4


def test_cautious_teacher_keeps_off_the_cliff_edge() -> None:
    model = model_of("CliffWalking-v1")
    optimal = grid_cells(teacher_policy(model, "optimal").path, 12)
    cautious = grid_cells(teacher_policy(model, "cautious").path, 12)
    edge = {(2, c) for c in range(1, 11)}
    assert edge <= set(optimal)
    assert not edge & set(cautious)
    assert cautious[0] == (3, 0) and cautious[-1] == (3, 11)


def test_risky_states_on_the_cliff() -> None:
    model = model_of("CliffWalking-v1")
    risky = np.flatnonzero(risky_mask(model)[:37])  # 37..46 are the (unreachable) cliff
    assert risky.tolist() == [*range(25, 35), 36]


def test_approves_ties() -> None:
    model = chain_model()
    # From state 2 (terminal) both actions are worth 0: both approved.
    policy = teacher_policy(model, "optimal", gamma=0.9)
    assert policy.is_approved(2, 0) and policy.is_approved(2, 1)
    assert policy.is_approved(0, 0) and not policy.is_approved(0, 1)
    np.testing.assert_array_equal(policy.greedy, [0, 0, 0])


def test_agreement_and_follows_path() -> None:
    model = chain_model()
    policy = teacher_policy(model, "optimal", gamma=0.9)
    np.testing.assert_array_equal(policy.relevant_states, [0, 1])
    assert policy.path == [0, 1, 2]
    assert policy.agreement(np.array([0, 0, 1])) == 1.0
    assert policy.agreement(np.array([0, 1, 0])) == 0.5
    assert policy.follows_path(np.array([0, 0, 1]))
    assert not policy.follows_path(np.array([1, 0, 0]))
    with pytest.raises(ValueError):
        policy.agreement(np.array([0, 0]))


def test_agreement_on_the_grid_between_teachers() -> None:
    model = model_of(CAUTIOUS_GRID_ID)
    optimal = teacher_policy(model, "optimal")
    cautious = teacher_policy(model, "cautious")
    assert optimal.agreement(optimal.greedy) == 1.0
    assert optimal.follows_path(optimal.greedy)
    assert not cautious.follows_path(optimal.greedy)
    assert cautious.agreement(optimal.greedy) < 1.0


def make_oracle(consistency: float, likelihood: float, seed: int = 0) -> OracleTeacher:
    policy: TeacherPolicy = teacher_policy(chain_model(), "optimal", gamma=0.9)
    return OracleTeacher(policy, consistency, likelihood, np.random.default_rng(seed))


def test_oracle_label_statistics() -> None:
    oracle = make_oracle(consistency=0.8, likelihood=0.5)
    n = 20_000
    labels = [oracle.label(0, 0) for _ in range(n)]  # an approved action
    answered = [label for label in labels if label is not None]
    assert abs(len(answered) / n - 0.5) < 0.02
    assert abs(answered.count(1) / len(answered) - 0.8) < 0.02
    wrong = [oracle.label(0, 1) for _ in range(n)]  # a disapproved action
    answered_wrong = [label for label in wrong if label is not None]
    assert abs(answered_wrong.count(-1) / len(answered_wrong) - 0.8) < 0.02


def test_perfect_oracle_always_answers_correctly() -> None:
    oracle = make_oracle(consistency=1.0, likelihood=1.0)
    assert {oracle.label(0, 0) for _ in range(100)} == {1}
    assert {oracle.label(0, 1) for _ in range(100)} == {-1}


def test_oracle_is_reproducible_with_seed() -> None:
    first, second = make_oracle(0.7, 0.6, seed=5), make_oracle(0.7, 0.6, seed=5)
    labels = [first.label(1, s % 2) for s in range(50)]
    assert labels == [second.label(1, s % 2) for s in range(50)]
    assert None in labels and {1, -1} <= set(labels)


@pytest.mark.parametrize(("consistency", "likelihood"), [(1.5, 0.5), (-0.1, 0.5), (0.8, 2.0)])
def test_invalid_oracle_parameters_raise(consistency: float, likelihood: float) -> None:
    with pytest.raises(ValueError, match="must be in"):
        make_oracle(consistency, likelihood)


@pytest.mark.parametrize("slippery", [False, True])
def test_cautious_teacher_still_reaches_a_goal_bordered_by_hazards(slippery: bool) -> None:
    """FrozenLake's goal borders holes and pays 1: a fixed risk penalty of 20 made the cautious
    teacher stay away from it for ever; it must reach it as often as the optimal teacher."""
    task = make_task("FrozenLake-v1", is_slippery=slippery)
    model = TabularModel.from_object(task.model())
    optimal = teacher_policy(model, "optimal")
    cautious = teacher_policy(model, "cautious")
    best = goal_probability(model, optimal.greedy, 100)
    assert best > 0.7
    assert goal_probability(model, cautious.greedy, 100) >= best - GOAL_TOLERANCE
    assert policy_return(model, cautious.greedy, 100) > random_policy_return(model, 100)


def test_cautious_teacher_keeps_its_full_penalty_where_the_goal_is_reached() -> None:
    for env_id in (CAUTIOUS_GRID_ID, "CliffWalking-v1", "Taxi-v4"):
        model = model_of(env_id)
        cautious = teacher_policy(model, "cautious")
        _, q = value_iteration(
            model,
            gamma=0.99,
            reward=model.reward
            - 20.0 * (risky_mask(model)[model.next_state].astype(float) + model.hazard),
        )
        assert np.array_equal(cautious.q, q), env_id
