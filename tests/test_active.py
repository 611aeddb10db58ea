"""The Active AMPS rules on tiny deterministic cases: t gate, schedules, planner, belief, AMPS."""

from __future__ import annotations

import numpy as np
import pytest

from services.learner.active import (
    FeedbackBelief,
    LearnedModel,
    TimeThreshold,
    amps_act,
    amps_probs,
    amps_weights,
)
from services.learner.core import PolicyShapingAgent, ShapingForm


def test_constant_schedule_stays() -> None:
    t = TimeThreshold("constant", start=10)
    for _ in range(5):
        t.increase()
    assert t.t == 10


def test_increasing_schedule_starts_at_one_grows_and_caps() -> None:
    t = TimeThreshold("increasing", start=1, growth=2.0, cap=10)
    seen = [t.t]
    for _ in range(6):
        t.increase()
        seen.append(t.t)
    assert seen == [1, 2, 4, 8, 10, 10, 10]


def test_increasing_schedule_always_grows_by_at_least_one() -> None:
    t = TimeThreshold("increasing", start=1, growth=1.0, cap=3)
    t.increase()
    t.increase()
    t.increase()
    assert t.t == 3


def test_adaptive_schedule_grows_while_the_model_is_right_and_shrinks_when_not() -> None:
    t = TimeThreshold("adaptive", start=2, growth=2.0, cap=50)
    seen = [t.t]
    for right in (True, True, True, False, False, False, True):
        t.after_request(1.0 if right else 0.0)
        seen.append(t.t)
    assert seen == [2, 4, 8, 16, 8, 4, 2, 4]
    for schedule in ("constant", "increasing"):  # the others ignore what the model did
        other = TimeThreshold(schedule, start=2, growth=2.0, cap=50)  # type: ignore[arg-type]
        other.after_request(0.0)
        assert other.t == (2 if schedule == "constant" else 4)


def test_bad_schedule_values() -> None:
    with pytest.raises(ValueError):
        TimeThreshold("constant", start=0)


def chain() -> LearnedModel:
    # 0 -right-> 1 -right-> 2 -right-> 3; left goes back; action 2 stays.
    model = LearnedModel(n_states=5, n_actions=3)
    for s in range(3):
        model.record(s, 1, s + 1)
        model.record(s + 1, 0, s)
        model.record(s, 2, s)
    return model


def test_planner_finds_the_shortest_path() -> None:
    model = chain()
    assert model.path(0, 3) == [1, 1, 1]
    assert model.path(3, 0) == [0, 0, 0]
    assert model.path(2, 2) == []


def test_planner_says_none_when_unreachable() -> None:
    assert chain().path(0, 4) is None


def test_planner_follows_the_most_often_seen_successor() -> None:
    model = LearnedModel(n_states=3, n_actions=1)
    model.record(0, 0, 1)
    model.record(0, 0, 2)
    model.record(0, 0, 2)
    assert model.likely_next(0, 0) == 2
    assert model.path(0, 2) == [0]
    assert model.path(0, 1) is None


def test_belief_starts_uniform_and_unsure() -> None:
    belief = FeedbackBelief(4, 2)
    assert np.all(belief.p == 0.5) and np.all(belief.kappa == 0)
    known = np.array([0, 1])
    assert belief.unsure_somewhere(known, 0.5)
    assert belief.model_label(0, 0, 0.0) is None, "κ = 0 never labels, even at c = 0"


def test_belief_argmins() -> None:
    belief = FeedbackBelief(3, 2)
    kappa = np.array([[0.9, 0.8], [0.95, 0.2], [0.1, 0.05]])
    belief.update(np.full((3, 2), 0.7), kappa, seq=1)
    assert belief.least_confident(np.array([0, 1])) == (1, 0.2)
    assert belief.least_confident(np.array([0, 1, 2]))[0] == 2
    assert belief.least_confident_action(1) == 1
    assert not belief.unsure_somewhere(np.array([0]), 0.8)
    assert belief.unsure_somewhere(np.array([0]), 0.85)


def test_model_labels_only_at_or_above_c() -> None:
    belief = FeedbackBelief(1, 3)
    belief.update(np.array([[0.9, 0.2, 0.6]]), np.array([[0.8, 0.6, 0.2]]), seq=1)
    assert belief.model_label(0, 0, 0.7) == 1
    assert belief.model_label(0, 1, 0.7) is None
    assert belief.model_label(0, 1, 0.6) == -1
    assert belief.model_label(0, 2, 0.7) is None


def test_belief_refuses_bad_predictions_and_keeps_the_last() -> None:
    belief = FeedbackBelief(2, 2)
    belief.update(np.full((2, 2), 0.9), np.full((2, 2), 0.8), seq=3)
    with pytest.raises(ValueError, match="shape"):
        belief.update(np.zeros((3, 2)), np.zeros((3, 2)), seq=4)
    with pytest.raises(ValueError, match="NaN"):
        belief.update(np.full((2, 2), np.nan), np.zeros((2, 2)), seq=5)
    belief.update(np.zeros((2, 2)), np.zeros((2, 2)), seq=2)  # older: ignored
    assert belief.seq == 3 and belief.kappa[0, 0] == 0.8


def test_amps_with_attention_favours_unjudged_actions() -> None:
    q = np.zeros(3)
    delta = np.zeros(3)
    judged = np.array([1, 0, 0])
    p = amps_probs(q, delta, judged, attending=True, tau=1.0, consistency=0.9, unjudged_bonus=2.0)
    assert p[1] == pytest.approx(2 * p[0])
    assert p[1] == pytest.approx(p[2])


def test_amps_without_attention_keeps_to_approved_actions() -> None:
    q = np.array([5.0, 0.0, 0.0])
    delta = np.array([-1.0, 1.0, 0.0])
    p = amps_probs(q, delta, np.array([1, 1, 0]), attending=False, tau=1.0, consistency=0.9)
    assert p.tolist() == [0.0, 1.0, 0.0]
    none_approved = amps_probs(q, np.zeros(3), np.zeros(3, dtype=np.int64), False, 1.0, 0.9)
    assert none_approved.sum() == pytest.approx(1.0) and none_approved[0] > 0.9


@pytest.mark.parametrize("form", ["per_action", "single_optimal"])
@pytest.mark.parametrize("attending", [True, False])
@pytest.mark.parametrize("c", [1e-12, 0.7, 1 - 1e-12])
def test_amps_weights_equal_amps_probs(attending: bool, c: float, form: ShapingForm) -> None:
    rng = np.random.default_rng(4)
    for n_actions in (1, 4, 6, 27):
        for _ in range(30):
            tau = float(rng.choice([0.05, 1.0]))
            agent = PolicyShapingAgent(1, n_actions, tau=tau, consistency=c, form=form)
            agent.q[0] = rng.normal(0, 20, n_actions)
            agent.delta[0] = np.round(rng.normal(0, 1, n_actions) * rng.choice([0.0, 1.0, 1e5]))
            judged = rng.integers(0, 2, n_actions)
            w = np.array(amps_weights(agent, 0, judged, attending, 3.0))
            ref = amps_probs(agent.q[0], agent.delta[0], judged, attending, tau, c, 3.0)
            np.testing.assert_allclose(w / w.sum(), ref, rtol=1e-9, atol=1e-300)


@pytest.mark.parametrize("attending", [True, False])
def test_amps_act_samples_amps_probs(attending: bool) -> None:
    agent = PolicyShapingAgent(n_states=2, n_actions=4, tau=1.0, consistency=0.8, seed=8)
    agent.q[1] = [0.3, 0.0, -0.2, 0.5]
    agent.delta[1] = [1.0, -1.0, 2.0, 0.0]
    judged = np.array([1, 1, 0, 0])
    p = amps_probs(agent.q[1], agent.delta[1], judged, attending, 1.0, 0.8)
    n = 30_000
    counts = np.bincount([amps_act(agent, 1, judged, attending) for _ in range(n)], minlength=4)
    assert np.all(counts[p == 0] == 0)
    assert np.all(np.abs(counts / n - p) <= 4.5 * np.sqrt(p * (1 - p) / n))


def test_amps_act_shapes_in_the_per_action_form_for_any_agent() -> None:
    agent = PolicyShapingAgent(n_states=1, n_actions=3, form="single_optimal", seed=1)
    agent.delta[0] = [0.0, 2.0, 0.0]
    p = amps_probs(agent.q[0], agent.delta[0], np.zeros(3, dtype=np.int64), False, 0.5, 0.9)
    assert p.tolist() == [0.0, 1.0, 0.0]
    assert {amps_act(agent, 0, [0, 0, 0], False) for _ in range(50)} == {1}
    with pytest.raises(IndexError, match="state 1 is out of range"):
        amps_act(agent, 1, [0, 0, 0], True)


def test_belief_lookups_equal_numpy_over_random_tables() -> None:
    rng = np.random.default_rng(6)
    for n_actions in (1, 4, 6):
        belief = FeedbackBelief(30, n_actions)
        for seq in range(20):
            # Coarse values, so that ties between states and actions are common.
            kappa = np.round(rng.random((30, n_actions)), 1)
            p = rng.random((30, n_actions))
            belief.update(p, kappa, seq)
            known = np.sort(rng.choice(30, size=int(rng.integers(1, 30)), replace=False))
            lowest = kappa[known].min(axis=1)
            i = int(np.argmin(lowest))
            assert belief.least_confident(known) == (int(known[i]), float(lowest[i]))
            for c in (0.05, 0.3, 0.95):
                assert belief.unsure_somewhere(known, c) == bool(np.any(kappa[known] < c))
            for s in range(30):
                assert belief.least_confident_action(s) == int(np.argmin(kappa[s]))
                for a in range(n_actions):
                    expected = None
                    if kappa[s, a] >= 0.5 and kappa[s, a] > 0:
                        expected = 1 if p[s, a] >= 0.5 else -1
                    assert belief.model_label(s, a, 0.5) == expected
    assert not FeedbackBelief(2, 2).unsure_somewhere(np.array([], dtype=np.int64), 0.5)


def test_model_counts_transitions() -> None:
    model = LearnedModel(n_states=3, n_actions=2)
    for nxt in (1, 2, 1, 1):
        model.record(0, 1, nxt)
    assert model.counts[(0, 1)] == {1: 3, 2: 1}
    assert model.likely_next(0, 1) == 1


def test_the_model_says_which_actions_do_nothing_from_the_nearest_state_where_taken() -> None:
    features = np.array([[0.0], [0.1], [1.0], [0.9]])
    model = LearnedModel(n_states=4, n_actions=2, features=features)
    assert model.does_nothing(0) == set()  # nothing taken yet: nothing known
    model.record(0, 1, 0)  # action 1 left state 0 as it was
    assert model.does_nothing(0) == {1}
    assert model.does_nothing(3) == {1}  # never taken there: the nearest state where it was
    model.record(2, 1, 3)  # it moved in state 2, nearer to 3
    assert model.does_nothing(3) == set() and model.does_nothing(1) == {1}
    model.record(0, 1, 1)  # once it led elsewhere, it does something
    assert model.does_nothing(0) == set() and model.does_nothing(1) == set()
    twin = LearnedModel(n_states=4, n_actions=2, features=np.zeros((4, 1)))
    twin.record(3, 0, 3)
    twin.record(1, 0, 2)
    assert twin.does_nothing(2) == set()  # equally near: the first of equals (state 1)
    alone = LearnedModel(n_states=2, n_actions=1)  # without features: only where taken
    alone.record(0, 0, 0, times=2)
    assert alone.does_nothing(0) == {0} and alone.does_nothing(1) == set()
    assert alone.stayed[0, 0] == 2 and alone.counts[(0, 0)] == {0: 2}
