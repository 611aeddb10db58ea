"""The learner's formulas against hand-computed values, and their edge cases."""

from __future__ import annotations

import copy
import math
import pickle

import numpy as np
import pytest

from services.learner.core import (
    PolicyShapingAgent,
    ShapingForm,
    boltzmann_probs,
    feedback_probs,
    log_sigmoid,
    log_sigmoid_scalar,
    logit,
    sample_index,
    shaped_log_scores,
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
    # With C = 0.9 one approval lifts an action at most ~1.8x over an unlabelled one.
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


# The agent's pure-Python per-step path against the numpy formulas above.

EXTREME_C = [1e-12, 0.1, 0.5, 0.9, 1 - 1e-12]


def random_agent(
    rng: np.random.Generator, n_actions: int, c: float, form: ShapingForm
) -> PolicyShapingAgent:
    agent = PolicyShapingAgent(
        n_states=3,
        n_actions=n_actions,
        tau=float(rng.choice([0.01, 0.5, 3.0])),
        consistency=c,
        form=form,
        seed=0,
    )
    agent.q[:] = rng.normal(0, 50, agent.q.shape)
    scale = rng.choice([1.0, 30.0, 1e6])
    agent.delta[:] = np.round(rng.normal(0, 1, agent.q.shape) * scale)
    agent.delta[0] = 0.0  # a row without labels
    agent.delta[1, 0] = 0.0
    return agent


@pytest.mark.parametrize("form", ["per_action", "single_optimal"])
@pytest.mark.parametrize("c", EXTREME_C)
def test_fast_probs_equal_the_reference(c: float, form: ShapingForm) -> None:
    rng = np.random.default_rng(11)
    for n_actions in (1, 2, 4, 6, 27):
        for _ in range(20):
            agent = random_agent(rng, n_actions, c, form)
            for s in range(agent.n_states):
                ref = shaped_probs(agent.q[s], agent.delta[s], agent.tau, c, form)
                got = agent.probs(s)
                assert got.dtype == np.float64 and got.shape == (n_actions,)
                np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-300)
                scores = shaped_log_scores(agent.q[s], agent.delta[s], agent.tau, c, form)
                assert agent.greedy_action(s) == int(np.argmax(scores))
            assert agent.greedy_policy().tolist() == [agent.greedy_action(s) for s in range(3)]


@pytest.mark.parametrize(
    "z", [-1e308, -1e6, -745.0, -40.0, -1.0, -1e-300, 0.0, 1e-300, 2.5, 40.0, 1e6]
)
def test_scalar_log_sigmoid_equals_the_reference(z: float) -> None:
    assert log_sigmoid_scalar(z) == pytest.approx(float(log_sigmoid(np.array(z))), rel=1e-12)


def test_probs_see_writes_to_delta_and_a_new_consistency() -> None:
    agent = PolicyShapingAgent(
        n_states=2, n_actions=3, tau=1.0, consistency=0.9, form="per_action", seed=0
    )
    agent.add_label(0, 1, 1)
    before = agent.probs(0)
    agent.delta[:] = [[0.0, 0.0, 3.0], [1.0, 0.0, 0.0]]  # as a checkpoint restores it
    np.testing.assert_allclose(agent.probs(0), shaped_probs(agent.q[0], agent.delta[0], 1.0, 0.9))
    assert not np.allclose(agent.probs(0), before)
    agent.consistency = 0.6
    np.testing.assert_allclose(agent.probs(0), shaped_probs(agent.q[0], agent.delta[0], 1.0, 0.6))
    agent.form = "single_optimal"
    np.testing.assert_allclose(
        agent.probs(1), shaped_probs(agent.q[1], agent.delta[1], 1.0, 0.6, "single_optimal")
    )


@pytest.mark.parametrize(
    ("form", "delta"),
    [
        ("per_action", None),
        ("per_action", [2.0, -1.0, 0.0, -3.0, 1.0]),
        ("per_action", [-400.0, -401.0, -399.0, -400.5, -402.0]),  # every Pr_c below 1e-300
        ("single_optimal", [2.0, -1.0, 0.0, -3.0, 1.0]),
        ("single_optimal", [400.0, 399.0, 0.0, 401.0, 1.0]),
    ],
)
def test_sampling_frequencies_match_probs(form: ShapingForm, delta: list[float] | None) -> None:
    agent = PolicyShapingAgent(n_states=1, n_actions=5, tau=0.7, consistency=0.8, form=form, seed=5)
    agent.q[0] = [0.0, 0.5, -0.3, 1.0, 0.2]
    if delta is not None:
        agent.delta[0] = delta
    n = 40_000
    counts = np.bincount([agent.act(0) for _ in range(n)], minlength=5)
    p = agent.probs(0)
    # Within 4.5 standard deviations per action.
    assert np.all(np.abs(counts / n - p) <= 4.5 * np.sqrt(p * (1 - p) / n))


def test_a_checkpointed_rng_state_repeats_the_actions() -> None:
    agent = PolicyShapingAgent(n_states=2, n_actions=4, seed=9)
    agent.add_label(1, 2, 1)
    [agent.act(1) for _ in range(10)]
    saved = dict(agent.rng.bit_generator.state)
    first = [agent.act(s % 2) for s in range(50)]
    agent.rng.bit_generator.state = saved
    assert [agent.act(s % 2) for s in range(50)] == first


def test_one_uniform_draw_per_action() -> None:
    agent = PolicyShapingAgent(n_states=1, n_actions=4, seed=2)
    check = np.random.default_rng(2)
    for _ in range(20):
        agent.act(0)
        check.random()
    assert agent.rng.random() == check.random()


def test_inverse_cdf_sampling_edges() -> None:
    assert sample_index([1.0, 0.0, 1.0], 0.0) == 0
    assert sample_index([0.0, 0.0, 1.0], 0.0) == 2
    assert sample_index([1.0, 0.0, 1.0], 0.5) == 2
    assert sample_index([1.0, 1.0, 0.0], 1 - 2**-53) == 1, "rounding never picks a 0 weight"
    with pytest.raises(ValueError, match="positive"):
        sample_index([0.0, 0.0], 0.3)
    with pytest.raises(ValueError, match="finite"):
        sample_index([1.0, math.nan], 0.3)


def test_per_step_methods_check_their_arguments() -> None:
    agent = PolicyShapingAgent(n_states=2, n_actions=2)
    for call in (agent.act, agent.probs, agent.greedy_action):
        with pytest.raises(IndexError, match="state -1 is out of range"):
            call(-1)
    with pytest.raises(IndexError, match="action 2 is out of range"):
        agent.update(0, 2, 0.0, 1, False)
    with pytest.raises(IndexError, match="state 2 is out of range"):
        agent.update(0, 1, 0.0, 2, False)
    agent.tau = 0.0
    with pytest.raises(ValueError, match="temperature"):
        agent.act(0)


def test_a_nan_value_is_refused_when_sampling() -> None:
    agent = PolicyShapingAgent(n_states=1, n_actions=3, seed=0)
    agent.q[0, 1] = math.nan
    with pytest.raises(ValueError, match="not finite"):
        agent.act(0)
    agent.add_label(0, 2, 1)
    with pytest.raises(ValueError, match="not finite"):
        agent.act(0)


def test_a_copied_or_reassigned_agent_acts_on_its_own_tables() -> None:
    agent = PolicyShapingAgent(n_states=2, n_actions=3, tau=1.0, seed=4)
    agent.add_label(0, 1, 1)
    for twin in (copy.deepcopy(agent), pickle.loads(pickle.dumps(agent))):
        twin.q[0] = [0.0, 0.0, 50.0]
        assert twin.greedy_action(0) == 2 and agent.greedy_action(0) == 1
        expected = shaped_probs(twin.q[0], twin.delta[0], 1.0, 0.9, twin.form)
        np.testing.assert_allclose(twin.probs(0), expected)
    agent.q = np.array([[0.0, 0.0, 50.0], [0.0, 0.0, 0.0]])
    agent.delta = np.zeros((2, 3))
    assert agent.act(0) == 2 and agent.greedy_action(0) == 2
    agent.update(1, 0, 1.0, 0, False)
    assert agent.q[1, 0] == pytest.approx(0.5 * (1.0 + 0.95 * 50.0))
