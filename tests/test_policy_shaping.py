"""The learner's formulas against hand-computed values, and their edge cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.learner.core import (
    PolicyShapingAgent,
    boltzmann_probs,
    feedback_probs,
    logit,
    shaped_probs,
)


def test_boltzmann_matches_hand_computation() -> None:
    q = np.array([1.0, 2.0, 0.0])
    tau = 0.5
    e = [math.exp(v / tau) for v in q]
    expected = np.array(e) / sum(e)
    np.testing.assert_allclose(boltzmann_probs(q, tau), expected)


def test_boltzmann_is_stable_for_huge_values() -> None:
    p = boltzmann_probs(np.array([1e6, 1e6 - 1.0, -1e6]), 0.01)
    assert np.all(np.isfinite(p))
    assert p[0] == pytest.approx(1.0)


@pytest.mark.parametrize("delta", [-3, -1, 0, 1, 2, 5])
def test_per_action_feedback_matches_the_paper(delta: int) -> None:
    c = 0.8
    expected = c**delta / (c**delta + (1 - c) ** delta)
    assert feedback_probs(np.array([float(delta)]), c)[0] == pytest.approx(expected)


def test_per_action_feedback_with_no_labels_is_one_half() -> None:
    np.testing.assert_allclose(feedback_probs(np.zeros(4), 0.9), 0.5)


@pytest.mark.parametrize("c", [1e-12, 1 - 1e-12])
@pytest.mark.parametrize("delta", [-1e6, -50.0, 50.0, 1e6])
def test_feedback_is_safe_at_extreme_c_and_delta(c: float, delta: float) -> None:
    p = feedback_probs(np.array([delta, 0.0]), c)
    assert np.all(np.isfinite(p))
    assert 0.0 <= p[0] <= 1.0
    probs = shaped_probs(np.array([0.0, 0.0]), np.array([delta, 0.0]), 1.0, c)
    assert np.all(np.isfinite(probs))
    assert probs.sum() == pytest.approx(1.0)


@pytest.mark.parametrize("c", [0.0, 1.0, -0.1, 1.5])
def test_consistency_outside_the_open_interval_is_refused(c: float) -> None:
    with pytest.raises(ValueError, match="strictly between 0 and 1"):
        logit(c)


def test_shaped_probs_multiply_and_renormalise() -> None:
    q = np.array([0.0, 1.0])
    delta = np.array([2.0, -1.0])
    tau, c = 1.0, 0.9
    pq = boltzmann_probs(q, tau)
    pc = np.array([c**2 / (c**2 + 0.1**2), c**-1 / (c**-1 + 0.1**-1)])
    expected = pq * pc / np.sum(pq * pc)
    np.testing.assert_allclose(shaped_probs(q, delta, tau, c), expected)


def test_single_optimal_form_matches_griffith() -> None:
    delta = np.array([2.0, -1.0, 0.0])
    c = 0.7
    raw = np.array([c ** delta[a] * (1 - c) ** (delta.sum() - delta[a]) for a in range(len(delta))])
    np.testing.assert_allclose(feedback_probs(delta, c, "single_optimal"), raw / raw.sum())


def test_approved_action_lift_is_bounded_in_the_per_action_form() -> None:
    # DESIGN.md: with C = 0.9 one approval lifts an action at most ~1.8x over an unlabelled one.
    probs = shaped_probs(np.zeros(2), np.array([1.0, 0.0]), 1.0, 0.9)
    assert probs[0] / probs[1] == pytest.approx(1.8)


def test_q_update_hand_computed() -> None:
    agent = PolicyShapingAgent(n_states=3, n_actions=2, alpha=0.5, gamma=0.9, seed=0)
    agent.q[1] = [2.0, 4.0]
    td = agent.update(0, 1, reward=-1.0, next_state=1, terminated=False)
    assert td == pytest.approx(-1.0 + 0.9 * 4.0)
    assert agent.q[0, 1] == pytest.approx(0.5 * (-1.0 + 3.6))
    agent.update(0, 0, reward=10.0, next_state=2, terminated=True)
    assert agent.q[0, 0] == pytest.approx(5.0)


def test_labels_shift_the_policy_and_greedy_action() -> None:
    agent = PolicyShapingAgent(n_states=1, n_actions=3, tau=1.0, consistency=0.9, seed=1)
    assert agent.greedy_action(0) == 0
    agent.add_label(0, 2, 1)
    agent.add_label(0, 0, -1)
    assert agent.greedy_action(0) == 2
    assert agent.greedy_policy().tolist() == [2]
    assert agent.delta[0].tolist() == [-1.0, 0.0, 1.0]
    assert agent.probs(0)[2] > agent.probs(0)[1] > agent.probs(0)[0]


def test_seeded_agent_repeats() -> None:
    a = PolicyShapingAgent(n_states=2, n_actions=4, seed=7)
    b = PolicyShapingAgent(n_states=2, n_actions=4, seed=7)
    assert [a.act(0) for _ in range(50)] == [b.act(0) for _ in range(50)]


def test_sampling_follows_the_shaped_distribution() -> None:
    agent = PolicyShapingAgent(n_states=1, n_actions=2, tau=1.0, consistency=0.9, seed=3)
    agent.add_label(0, 1, 1)
    agent.add_label(0, 1, 1)
    expected = agent.probs(0)[1]
    draws = np.mean([agent.act(0) for _ in range(20_000)])
    assert draws == pytest.approx(expected, abs=0.015)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda a: a.add_label(0, 0, 0), r"\+1 or -1"),
        (lambda a: a.add_label(0, 5, 1), "action 5 is out of range"),
        (lambda a: a.add_label(9, 0, 1), "state 9 is out of range"),
        (lambda a: a.add_label(0, 0, 1, weight=0.0), "weight"),
    ],
)
def test_bad_labels_get_clear_errors(call, match: str) -> None:  # type: ignore[no-untyped-def]
    agent = PolicyShapingAgent(n_states=2, n_actions=2)
    with pytest.raises((ValueError, IndexError), match=match):
        call(agent)


def test_bad_parameters_are_refused() -> None:
    with pytest.raises(ValueError, match="temperature"):
        PolicyShapingAgent(n_states=1, n_actions=1, tau=0.0)
    with pytest.raises(ValueError, match="step size"):
        PolicyShapingAgent(n_states=1, n_actions=1, alpha=0.0)
    with pytest.raises(ValueError, match="consistency"):
        PolicyShapingAgent(n_states=1, n_actions=1, consistency=1.0)
