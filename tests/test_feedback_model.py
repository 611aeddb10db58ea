"""The feedback model φ: one contract over every classifier, errors, and the model measures."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from services.trainer.model import (
    CLASSIFIER_NAMES,
    DEFAULT_CLASSIFIER,
    ClassifierName,
    FeedbackModel,
    InvalidLabelError,
    InvalidOptionError,
    InvalidQueryError,
    Label,
    UnknownClassifierError,
    accuracy_and_calibration,
    confident_share,
    learn_and_predict,
)

N_ACTIONS = 3
SIDE = 6


def grid_features(side: int = SIDE) -> np.ndarray:
    """(row, col) of every cell, normalised to [0, 1]."""
    rows, cols = np.divmod(np.arange(side * side), side)
    return np.column_stack([rows, cols]) / (side - 1)


def label_rule(model: FeedbackModel, features: np.ndarray, values: np.ndarray) -> None:
    """Every (state, action) once: positive iff action == 1."""
    for f, v in zip(features, values, strict=True):
        for a in range(N_ACTIONS):
            model.add_label(f, float(v), a, 1 if a == 1 else -1)


@pytest.mark.parametrize("name", CLASSIFIER_NAMES)
def test_uniform_start_before_any_label(name: ClassifierName) -> None:
    model = FeedbackModel(N_ACTIONS, 2, classifier=name)
    assert not model.fit()
    p, kappa = model.predict(grid_features(), np.zeros(SIDE * SIDE))
    assert p.shape == kappa.shape == (SIDE * SIDE, N_ACTIONS)
    assert np.all(p == 0.5) and np.all(kappa == 0.0)


@pytest.mark.parametrize("name", CLASSIFIER_NAMES)
def test_uniform_start_with_only_positive_labels(name: ClassifierName) -> None:
    model = FeedbackModel(N_ACTIONS, 2, classifier=name)
    for f in grid_features()[:5]:
        model.add_label(f, 0.0, 1, 1)
    assert not model.has_both_labels
    assert not model.fit()
    assert not model.is_fitted
    p, kappa = model.predict(grid_features(), np.zeros(SIDE * SIDE))
    assert np.all(p == 0.5) and np.all(kappa == 0.0)


@pytest.mark.parametrize("name", CLASSIFIER_NAMES)
def test_learns_a_separable_rule(name: ClassifierName) -> None:
    features = grid_features()
    values = np.linspace(-1.0, 0.0, len(features))
    model = FeedbackModel(N_ACTIONS, 2, classifier=name, seed=3)
    label_rule(model, features, values)
    assert model.fit()
    p, kappa = model.predict(features, values)
    truth = np.zeros_like(p, dtype=bool)
    truth[:, 1] = True
    assert np.mean((p > 0.5) == truth) >= 0.95
    assert np.all((kappa >= 0) & (kappa <= 1)) and np.all((p >= 0) & (p <= 1))
    assert np.mean(kappa) > 0.1


@pytest.mark.parametrize("name", ["svm", "logistic", "knn", "bagging", "gp"])
def test_confidence_falls_away_from_labels(name: ClassifierName) -> None:
    corner = grid_features()[grid_features().max(axis=1) <= 0.4]
    model = FeedbackModel(N_ACTIONS, 2, classifier=name)
    label_rule(model, corner, np.zeros(len(corner)))
    model.fit()
    queries = np.array([[0.1, 0.1], [3.0, 3.0]])
    _, kappa = model.predict(queries, np.zeros(2))
    assert np.all(kappa[0] > kappa[1])
    assert kappa[1].max() < 0.2


def test_never_labelled_action_has_no_confidence() -> None:
    model = FeedbackModel(N_ACTIONS, 2)
    for f in grid_features():
        model.add_label(f, 0.0, 0, -1)
        model.add_label(f, 0.0, 1, 1)
    model.fit()
    _, kappa = model.predict(grid_features(), np.zeros(SIDE * SIDE))
    assert np.all(kappa[:, 2] == 0.0)
    assert kappa[:, :2].min() > 0.3


def test_duplicates_merge_and_inconsistent_labels_vote() -> None:
    model = FeedbackModel(2, 2, classifier="knn", knn_k=1)
    f = np.array([0.5, 0.5])
    for label in [1] * 9 + [-1]:
        model.add_label(f, 0.0, 0, label)
    model.add_label(f, 0.0, 1, -1)
    assert (model.n_labels, model.n_inputs) == (11, 2)
    model.fit()
    p, kappa = model.predict(f[None, :], np.zeros(1))
    assert p[0, 0] == pytest.approx(0.9) and p[0, 1] == 0.0
    assert kappa[0, 0] == pytest.approx(0.8)


def test_knn_evidence_grows_sure_with_the_net_count_of_labels() -> None:
    """9 good and 1 bad: agreement stays at 0.8 (below c = 0.9) however often the teacher says
    it; evidence counts the net of 8 under C = 0.9; one label each way settles nothing."""
    f = np.array([0.5, 0.5])
    for confidence, expected in (("agreement", 0.8), ("evidence", 1 - 2 / (1 + 9.0**8))):
        model = FeedbackModel(2, 2, classifier="knn", knn_k=1, knn_confidence=confidence)
        for label in [1] * 9 + [-1]:
            model.add_label(f, 0.0, 0, label)
        for label in (1, -1):
            model.add_label(f, 0.0, 1, label)
        model.fit()
        p, kappa = model.predict(f[None, :], np.zeros(1))
        assert p[0, 0] == pytest.approx(0.9)
        assert kappa[0, 0] == pytest.approx(expected)
        assert kappa[0, 1] == pytest.approx(0.0)
    with pytest.raises(InvalidOptionError, match="knn_confidence"):
        FeedbackModel(2, 2, classifier="knn", knn_confidence="votes")
    with pytest.raises(InvalidOptionError, match="knn_consistency"):
        FeedbackModel(2, 2, classifier="knn", knn_consistency=0.5)


def test_bagging_grows_sure_with_repeated_labels() -> None:
    """A pair the teacher approved 40 times (and disapproved 3), next to a disapproved pair:
    bootstrapping the labels keeps it in nearly every tree, so the trees agree on it; the
    bootstrap of distinct inputs (the rule before) leaves its rows out of a third of them."""
    kappas = {}
    for bootstrap in ("labels", "inputs"):
        model = FeedbackModel(2, 2, classifier="bagging", seed=3, bootstrap=bootstrap)
        here, next_door = np.array([0.5, 0.5]), np.array([0.5, 0.7])
        for label in [1] * 40 + [-1] * 3:
            model.add_label(here, 0.0, 0, label)
        model.add_label(next_door, 0.0, 0, -1)
        model.add_label(next_door, 0.0, 1, 1)
        model.fit()
        p, kappa = model.predict(here[None, :], np.zeros(1))
        assert p[0, 0] > 0.5
        kappas[bootstrap] = kappa[0, 0]
    assert kappas["labels"] >= 0.9 > kappas["inputs"]


def test_svm_falls_back_with_few_labels() -> None:
    model = FeedbackModel(2, 2, classifier="svm")
    model.add_label(np.array([0.0, 0.0]), 0.0, 0, 1)
    model.add_label(np.array([0.0, 0.0]), 0.0, 1, -1)
    assert model.fit()
    p, _ = model.predict(np.zeros((1, 2)), np.zeros(1))
    assert p[0, 0] > 0.5 > p[0, 1]


@pytest.mark.parametrize("name", CLASSIFIER_NAMES)
def test_reproducible_with_a_seed(name: ClassifierName) -> None:
    features = grid_features()
    values = np.random.default_rng(0).random(60)
    predictions = []
    for _ in range(2):
        model = FeedbackModel(N_ACTIONS, 2, classifier=name, seed=7)
        for i in range(60):
            s, a = i % len(features), i % N_ACTIONS
            label = 1 if (a == 1) != (i % 7 == 0) else -1
            model.add_label(features[s], float(values[i]), a, label)
        model.fit()
        predictions.append(model.predict(features, np.zeros(len(features))))
    np.testing.assert_array_equal(predictions[0][0], predictions[1][0])
    np.testing.assert_array_equal(predictions[0][1], predictions[1][1])


@pytest.mark.parametrize(
    ("features", "value", "action", "label", "message"),
    [
        (np.zeros(3), 0.0, 0, 1, "shape"),
        (np.array([0.0, np.nan]), 0.0, 0, 1, "finite"),
        (np.zeros(2), float("inf"), 0, 1, "finite"),
        (np.zeros(2), 0.0, 3, 1, "outside"),
        (np.zeros(2), 0.0, -1, 1, "outside"),
        (np.zeros(2), 0.0, 0, 0, "label"),
        (np.zeros(2), 0.0, 0, 2, "label"),
        (np.zeros(2), 0.0, 0, True, "label"),
        (["a", "b"], 0.0, 0, 1, "numeric"),
    ],
)
def test_invalid_labels_raise(
    features: object, value: float, action: int, label: int, message: str
) -> None:
    model = FeedbackModel(N_ACTIONS, 2)
    with pytest.raises(InvalidLabelError, match=message):
        model.add_label(features, value, action, label)
    assert model.n_labels == 0


def test_invalid_queries_raise() -> None:
    model = FeedbackModel(N_ACTIONS, 2)
    with pytest.raises(InvalidQueryError, match="values have shape"):
        model.predict(np.zeros((4, 2)), np.zeros(3))
    with pytest.raises(InvalidQueryError, match="features have shape"):
        model.predict(np.zeros((4, 3)), np.zeros(4))
    with pytest.raises(InvalidQueryError, match="finite"):
        model.predict(np.full((1, 2), np.nan), np.zeros(1))


def test_invalid_construction_raises() -> None:
    with pytest.raises(UnknownClassifierError, match="svm"):
        FeedbackModel(N_ACTIONS, 2, classifier="forest")  # type: ignore[arg-type]
    with pytest.raises(InvalidOptionError, match="knn_kk"):
        FeedbackModel(N_ACTIONS, 2, knn_kk=3)
    with pytest.raises(InvalidOptionError, match="knn_k"):
        FeedbackModel(N_ACTIONS, 2, knn_k=0)
    assert DEFAULT_CLASSIFIER in CLASSIFIER_NAMES


def test_accuracy_and_calibration_on_known_inputs() -> None:
    p = np.array([0.9, 0.2, 0.6, 0.4])
    truth = np.array([True, False, False, True])
    report = accuracy_and_calibration(p, truth)
    assert report["accuracy"] == pytest.approx(0.5)
    assert report["brier"] == pytest.approx((0.01 + 0.04 + 0.36 + 0.36) / 4)
    assert report["ece"] == pytest.approx((0.1 + 0.2 + 0.6 + 0.6) / 4)
    assert report["n"] == 4
    assert accuracy_and_calibration(p, truth, bins=1)["ece"] == pytest.approx(0.025)
    perfect = accuracy_and_calibration(np.array([1.0, 0.0]), np.array([True, False]))
    assert (perfect["accuracy"], perfect["brier"], perfect["ece"]) == (1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="shape"):
        accuracy_and_calibration(p, truth[:3])


def test_confident_share() -> None:
    kappa = np.array([[0.0, 0.5], [0.9, 0.2]])
    assert confident_share(kappa, 0.5) == 0.5
    assert confident_share(kappa, 0.0) == 1.0
    assert confident_share(kappa, 1.0) == 0.0


def test_refits_as_the_labels_grow_by_a_share() -> None:
    features = grid_features()
    values = np.zeros(len(features))
    model = FeedbackModel(N_ACTIONS, 2, classifier="bagging", refit_growth=0.1)
    fits = []
    for i in range(200):
        state, action = i % len(features), i % N_ACTIONS
        label = Label(state, action, 0.0, 1 if action == 1 else -1)
        before = model.fitted_on
        learn_and_predict(model, features, [label], values)
        if model.fitted_on != before:
            fits.append(model.n_labels)
    assert fits[:10] == list(range(1, 11))  # every label while 10% of them is under one
    assert all(b - a >= max(1, 0.1 * a) for a, b in itertools.pairwise(fits))
    assert 30 < len(fits) < 45  # ~10 + ln(20) / ln(1.1), not 200
    every = FeedbackModel(N_ACTIONS, 2, classifier="bagging", refit_growth=0.0)
    for i in range(5):
        learn_and_predict(every, features, [Label(i, 1, 0.0, 1), Label(i, 0, 0.0, -1)], values)
        assert every.fitted_on == every.n_labels  # 0: at every new label
    with pytest.raises(InvalidOptionError, match="refit_growth"):
        FeedbackModel(N_ACTIONS, 2, refit_growth=-0.1)
