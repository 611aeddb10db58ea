"""The feedback model φ(f_s, v_s, a): a classifier of the teacher's labels with a confidence κ.

Pure numpy and scikit-learn, no Zenoh: the trainer service around it talks to the bus.
docs/feedback-model.md describes it. For every (state, action) φ gives p = P(positive | s, a)
and a confidence κ ∈ [0, 1]; the robot asks for attention where κ is below its threshold c.

Before φ has seen both a positive and a negative label, p = 0.5 and κ = 0 everywhere (the paper's
uniform start); so too before the first ``fit()``.

**Input encoding.** A labelled input is (f_s, v_s, a). The continuous part is
z = [f_s, w · (v_s − μ_v) / σ_v]: the features are used as given (the environment normalises them
to [0, 1]), the value is standardised by the mean μ_v and standard deviation σ_v of the labelled
values (σ_v floored at ``min_value_scale``, or fixed by ``value_scale``) and weighted by
``value_weight`` (0 ignores the value). The action is one-hot. How each classifier uses the action:
svm and gp take [z, one-hot(a)] into an RBF kernel; bagging splits on [z, one-hot(a)]; logistic
fits one linear model per action (inputs one-hot(a) ⊗ [1, z]); knn looks for neighbours among the
labels of the same action.

**Duplicates.** Labels with identical (f_s, v_s, a) are merged into one input with counts of
positive and negative labels; svm, logistic and bagging fit the merged inputs with those counts as
sample weights (the same fit as on the raw rows, far fewer rows), knn weighs each neighbour's votes
by its counts. The GP takes the raw labels (it has no sample weights), capped at ``gp_max_labels``.

**Data support.** A classifier whose raw confidence does not fall off away from its data (svm,
logistic, bagging, knn) has κ multiplied by s = exp(−d² / ℓ²): d is the distance in z from the
state to the nearest labelled input with the same action, ℓ = ``support_scale`` × the RMS spread
of the labelled inputs' z about their mean (at least ``min_support_length``). An action never
labelled has no support: κ = 0. So κ → 0 far from any label.

**Confidence per classifier** (details in each class's docstring):

- svm: κ = |2p − 1| · s, p from an RBF SVM with Platt calibration on out-of-fold decision values;
- gp: κ = |2p − 1|, p the GP's predictive probability averaged over the latent variance, which
  falls back to 0.5 far from the data by itself (no support factor);
- bagging: κ = |2q − 1| · s, q the share of trees voting positive (agreement of the ensemble);
- knn: κ = |2p − 1| · s, p the count-weighted share of positive labels among the k neighbours;
- logistic: κ = |2p − 1| · s.

**Default: svm** (the paper's suggestion): with the calibration on a capped sample, a numpy
decision function and one BLAS thread, add one label + fit + predict 10,000 pairs takes ~30 ms
(p50) at 1,000 labels (``python -m bench.bench_feedback_model``; docs/feedback-model.md). The GP,
capped at 200 labels, takes ~130 ms.

The value v_s changes as Q learns, so ``predict`` is cheap: it is called with the current values of
all known states, without refitting.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, fields
from typing import Any, ClassVar, Literal, Protocol, TypedDict, get_args

import numpy as np
import sklearn
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessClassifier
from sklearn.gaussian_process.kernels import RBF, ConstantKernel
from sklearn.linear_model import LogisticRegression
from sklearn.metrics.pairwise import rbf_kernel
from sklearn.model_selection import StratifiedKFold
from sklearn.neighbors import NearestNeighbors
from sklearn.svm import SVC
from sklearn.tree import DecisionTreeRegressor
from threadpoolctl import ThreadpoolController

from schemas.messages import ModelReport, TeacherPolicy
from schemas.study import ClassifierName, TrainerSpec, field_default

CLASSIFIER_NAMES: tuple[ClassifierName, ...] = get_args(ClassifierName)
DEFAULT_CLASSIFIER: ClassifierName = field_default(TrainerSpec, "classifier")
"""The study files' default (`schemas.study.TrainerSpec`), stated there once."""

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_THREADPOOLS = ThreadpoolController()


class InvalidLabelError(ValueError):
    """A label's features, value, action or sign is malformed or out of range."""


class InvalidQueryError(ValueError):
    """The states passed to ``predict`` have the wrong shape or non-finite entries."""


class UnknownClassifierError(ValueError):
    """The classifier name is not one of ``CLASSIFIER_NAMES``."""


class InvalidOptionError(ValueError):
    """An option of the feedback model is unknown or out of range."""


@dataclass(frozen=True)
class FeedbackModelOptions:
    """Tuning of the feedback model; the defaults suit normalised grid-world features."""

    value_weight: float = 1.0
    """Weight of the standardised value in z; 0 ignores v_s."""
    value_scale: float | None = None
    """Fixed σ_v for the value; None: the labelled values' standard deviation."""
    min_value_scale: float = 0.1
    """Floor of the fitted σ_v, so the near-constant values of an untrained Q do not blow up."""
    support_scale: float = 0.5
    """ℓ of the data-support factor, as a multiple of the labelled inputs' RMS spread in z."""
    min_support_length: float = 0.05
    """Floor of ℓ (in z units), for labels that all sit at one point."""
    svm_c: float = 1.0
    """Regularisation C of the SVM."""
    calibration_folds: int = 3
    """Folds for the SVM's Platt calibration; each class needs this many distinct inputs."""
    calibration_max_rows: int = 300
    """The calibration folds use at most this many rows (a seeded, sign-stratified sample)."""
    fallback_link_slope: float = 2.0
    """Without calibration the SVM uses p = sigmoid(slope · decision)."""
    gp_max_labels: int = 200
    """The GP fits at most this many labels (a seeded, class-stratified subsample)."""
    n_estimators: int = 25
    """Trees in the bagging ensemble."""
    bootstrap: Literal["labels", "inputs"] = "labels"
    """What a bagged tree's bootstrap draws: labels (the default: a pair labelled often is
    almost always in, so the trees agree where the teacher has said the same thing many times)
    or distinct inputs (the rule before: each input and sign left out of 37% of the trees
    however many labels it has, so κ stayed near 0.5 on a pair labelled 40 times)."""
    knn_k: int = 5
    """Neighbours (distinct labelled inputs of the same action) in knn."""
    knn_confidence: Literal["agreement", "evidence"] = "agreement"
    """knn's κ (before the support factor): agreement, |2p − 1| of the neighbours' labels (the
    default; with a teacher right a share C of the time it stays near 2C − 1 however many
    labels there are: 0.8 for C = 0.9); evidence, the more of that and of how far the
    neighbours' net count of labels (good minus bad) settles the judgement under a teacher of
    consistency `knn_consistency` (1 − 2 / (1 + (C / (1 − C))^|net|): 0.98 at a net of two),
    so that a pair taught many times, by one robot or by a teacher's many, is sure."""
    knn_consistency: float = 0.9
    """The teacher's consistency C that knn_confidence = evidence assumes."""
    logistic_c: float = 1.0
    """Inverse L2 regularisation of the logistic model."""
    refit_growth: float = 0.02
    """Refit once the labels have grown by this share since the last fit (and by at least one
    label); 0: at every new label (the rule until 2026-12-18). A fit costs time in the labels so
    far, so refitting at every label costs time in their square: with 0.02 a robot with n labels
    is fitted about 50 · ln(n / 50) + 50 times (n = 6,000: ~290 fits, not 6,000), predictions
    lagging at most 2% of its labels. Counted in labels, so a study repeats exactly."""
    blas_threads: int | None = 1
    """BLAS/OpenMP threads inside fit and predict; None keeps the process's setting. With the
    default threads, a busy core made the SVM 2-4× slower (the matrices here are small)."""

    def __post_init__(self) -> None:
        positive = ("support_scale", "min_support_length", "svm_c", "logistic_c")
        for name in positive:
            if not getattr(self, name) > 0:
                raise InvalidOptionError(
                    f"option {name} must be positive, not {getattr(self, name)}"
                )
        if self.knn_confidence not in ("agreement", "evidence"):
            raise InvalidOptionError(
                "option knn_confidence must be 'agreement' or 'evidence', "
                f"not {self.knn_confidence!r}"
            )
        if not 0.5 < self.knn_consistency < 1:
            raise InvalidOptionError(
                f"option knn_consistency must lie in (0.5, 1), not {self.knn_consistency}"
            )
        if self.bootstrap not in ("labels", "inputs"):
            raise InvalidOptionError(
                f"option bootstrap must be 'labels' or 'inputs', not {self.bootstrap!r}"
            )
        if self.value_weight < 0:
            raise InvalidOptionError(f"option value_weight must be ≥ 0, not {self.value_weight}")
        if not 0 <= self.refit_growth <= 1:
            raise InvalidOptionError(
                f"option refit_growth must lie in [0, 1], not {self.refit_growth}"
            )
        if self.value_scale is not None and not self.value_scale > 0:
            raise InvalidOptionError(f"option value_scale must be positive, not {self.value_scale}")
        if not self.min_value_scale > 0 or not self.fallback_link_slope > 0:
            raise InvalidOptionError("options min_value_scale and fallback_link_slope must be > 0")
        minimum = {
            "calibration_folds": 2,
            "calibration_max_rows": 4,
            "gp_max_labels": 2,
            "n_estimators": 1,
            "knn_k": 1,
        }
        if self.blas_threads is not None:
            minimum["blas_threads"] = 1
        for name, low in minimum.items():
            if getattr(self, name) < low:
                raise InvalidOptionError(
                    f"option {name} must be ≥ {low}, not {getattr(self, name)}"
                )


@dataclass(frozen=True)
class TrainingSet:
    """The labels so far, encoded: distinct inputs with label counts, and the raw labels."""

    z: FloatArray
    """(m, dz) continuous part of each distinct labelled input."""
    action: IntArray
    """(m,) its action."""
    n_pos: FloatArray
    """(m,) positive labels at that input."""
    n_neg: FloatArray
    """(m,) negative labels at that input."""
    label_input: IntArray
    """(n_labels,) the distinct input each label belongs to, in arrival order."""
    label_sign: IntArray
    """(n_labels,) each label, +1 or -1."""
    n_actions: int

    def weighted_rows(self) -> tuple[FloatArray, IntArray, IntArray, FloatArray]:
        """(z, action, sign, weight): one row per distinct input and sign it received."""
        pos = self.n_pos > 0
        neg = self.n_neg > 0
        z = np.concatenate([self.z[pos], self.z[neg]])
        action = np.concatenate([self.action[pos], self.action[neg]])
        sign = np.concatenate([np.ones(pos.sum(), np.int64), -np.ones(neg.sum(), np.int64)])
        weight = np.concatenate([self.n_pos[pos], self.n_neg[neg]])
        return z, action, sign, weight


def one_hot_rows(z: FloatArray, action: IntArray, n_actions: int) -> FloatArray:
    """[z, one-hot(action)] per row."""
    return np.hstack([z, np.eye(n_actions)[action]])


def all_pairs(z_states: FloatArray, n_actions: int) -> FloatArray:
    """[z_s, one-hot(a)] for every state s and action a, state-major: row s·A + a."""
    n = z_states.shape[0]
    z = np.repeat(z_states, n_actions, axis=0)
    action = np.tile(np.arange(n_actions), n)
    return one_hot_rows(z, action, n_actions)


class Classifier(Protocol):
    """One classifier behind φ: fit on a training set, predict p and a raw confidence."""

    uses_data_support: ClassVar[bool]

    def fit(self, train: TrainingSet) -> None: ...

    def predict(self, z_states: FloatArray) -> tuple[FloatArray, FloatArray]:
        """p and raw κ, each (n_states, n_actions)."""
        ...


def _sigmoid(x: FloatArray) -> FloatArray:
    out: FloatArray = 0.5 * (1.0 + np.tanh(0.5 * x))
    return out


def _margin_confidence(p: FloatArray) -> FloatArray:
    return np.asarray(np.abs(2.0 * p - 1.0), dtype=np.float64)


def stratified_subsample(sign: IntArray, cap: int, seed: int) -> IntArray:
    """Sorted indices of at most ``cap`` rows, a seeded sample keeping both signs' shares."""
    if sign.size <= cap:
        return np.arange(sign.size)
    rng = np.random.default_rng(seed)
    pos, neg = np.flatnonzero(sign > 0), np.flatnonzero(sign < 0)
    n_pos = int(np.clip(round(cap * pos.size / sign.size), 1, cap - 1))
    n_pos = min(n_pos, pos.size)
    n_neg = min(cap - n_pos, neg.size)
    chosen = np.concatenate(
        [rng.choice(pos, n_pos, replace=False), rng.choice(neg, n_neg, replace=False)]
    )
    return np.sort(chosen)


class SvmClassifier:
    """An RBF SVM (``SVC``) with Platt-calibrated probabilities.

    Calibration: out-of-fold decision values from ``calibration_folds`` stratified folds are mapped
    to probabilities by a 1-D logistic regression (Platt scaling), then the SVM is refitted on all
    inputs. Two parameters need few points, so the folds use at most ``calibration_max_rows`` rows
    (a seeded sample): the calibration costs a few ms instead of three more full fits.
    ``SVC(probability=True)`` is deprecated in scikit-learn 1.9 and its predict is slow, so this
    is done by hand. With fewer rows of a class than folds (the first few labels),
    or when the fitted slope is not positive, it falls back to a fixed link
    p = sigmoid(``fallback_link_slope`` · f): the margin |f| = 1 maps to p ≈ 0.88.

    Prediction evaluates the RBF decision function with numpy: the kernel over z is computed once
    per state and the one-hot action enters as a factor exp(−2γ) between different actions.

    κ = |2p − 1| · s with s the data-support factor: a plain SVM stays confident far from its data.
    """

    uses_data_support: ClassVar[bool] = True

    def __init__(self, options: FeedbackModelOptions, seed: int) -> None:
        self._options = options
        self._seed = seed
        self._gamma = 1.0
        self._n_actions = 1
        self._sv_z = np.zeros((0, 0))
        self._sv_weights = np.zeros((0, 1))
        self._intercept = 0.0
        self._slope = options.fallback_link_slope
        self._offset = 0.0
        self.calibrated = False
        """Whether the last fit used Platt calibration (else the fixed fallback link)."""

    def _fit_svc(
        self, z: FloatArray, action: IntArray, sign: IntArray, weight: FloatArray
    ) -> tuple[FloatArray, FloatArray, float]:
        svc = SVC(C=self._options.svm_c, kernel="rbf", gamma=self._gamma)
        svc.fit(one_hot_rows(z, action, self._n_actions), sign, sample_weight=weight)
        sv = np.asarray(svc.support_vectors_)
        sv_action = np.argmax(sv[:, z.shape[1] :], axis=1)
        coef = np.asarray(svc.dual_coef_[0], dtype=np.float64)
        cross = np.exp(-2.0 * self._gamma)
        mixing = np.where(np.eye(self._n_actions, dtype=bool), 1.0, cross)[sv_action]
        # decision_function's sign: positive means classes_[1] (= +1).
        return sv[:, : z.shape[1]], coef[:, None] * mixing, float(svc.intercept_[0])

    def _decision(
        self, z_states: FloatArray, sv_z: FloatArray, sv_weights: FloatArray, intercept: float
    ) -> FloatArray:
        kernel = rbf_kernel(z_states, sv_z, gamma=self._gamma)
        out: FloatArray = kernel @ sv_weights + intercept
        return out

    def fit(self, train: TrainingSet) -> None:
        opts = self._options
        self._n_actions = train.n_actions
        z, action, sign, weight = train.weighted_rows()
        encoded = one_hot_rows(z, action, train.n_actions)
        variance = float(encoded.var())
        self._gamma = 1.0 / (encoded.shape[1] * variance) if variance > 0 else 1.0
        self._slope, self._offset, self.calibrated = opts.fallback_link_slope, 0.0, False
        rows = stratified_subsample(sign, opts.calibration_max_rows, self._seed)
        c_z, c_action, c_sign, c_weight = z[rows], action[rows], sign[rows], weight[rows]
        per_class = min(int((c_sign > 0).sum()), int((c_sign < 0).sum()))
        if per_class >= opts.calibration_folds:
            folds = StratifiedKFold(opts.calibration_folds, shuffle=True, random_state=self._seed)
            out_of_fold = np.zeros(c_sign.size)
            for fit_rows, held_rows in folds.split(c_z, c_sign):
                sv_z, sv_w, b = self._fit_svc(
                    c_z[fit_rows], c_action[fit_rows], c_sign[fit_rows], c_weight[fit_rows]
                )
                decision = self._decision(c_z[held_rows], sv_z, sv_w, b)
                out_of_fold[held_rows] = decision[np.arange(held_rows.size), c_action[held_rows]]
            platt = LogisticRegression(C=1.0)
            platt.fit(out_of_fold[:, None], c_sign, sample_weight=c_weight)
            slope = float(platt.coef_[0, 0])
            if slope > 0:
                self._slope, self._offset = slope, float(platt.intercept_[0])
                self.calibrated = True
        self._sv_z, self._sv_weights, self._intercept = self._fit_svc(z, action, sign, weight)

    def predict(self, z_states: FloatArray) -> tuple[FloatArray, FloatArray]:
        decision = self._decision(z_states, self._sv_z, self._sv_weights, self._intercept)
        p = _sigmoid(self._slope * decision + self._offset)
        return p, _margin_confidence(p)


class GpClassifier:
    """A Gaussian process classifier (Laplace approximation) with kernel C · RBF(ℓ) on [z, a].

    The kernel's amplitude and isotropic length scale are fitted by maximum marginal likelihood at
    every fit. Its p is the predictive probability averaged over the latent variance, so p → 0.5,
    and κ = |2p − 1| → 0, away from the labelled inputs without a data-support factor.

    Fitting costs O(m³) and needs raw rows (no sample weights), so the GP fits at most
    ``gp_max_labels`` labels: all of them while there are fewer, else a seeded subsample stratified
    by sign (so both signs stay in). Too slow to be the default at 1,000 labels.
    """

    uses_data_support: ClassVar[bool] = False

    def __init__(self, options: FeedbackModelOptions, seed: int) -> None:
        self._options = options
        self._seed = seed
        self._n_actions = 1
        self._gp: GaussianProcessClassifier | None = None

    def fit(self, train: TrainingSet) -> None:
        self._n_actions = train.n_actions
        rows = stratified_subsample(train.label_sign, self._options.gp_max_labels, self._seed)
        inputs = train.label_input[rows]
        encoded = one_hot_rows(train.z[inputs], train.action[inputs], train.n_actions)
        kernel = ConstantKernel(1.0, (1e-2, 1e2)) * RBF(1.0, (1e-2, 1e2))
        gp = GaussianProcessClassifier(kernel, random_state=self._seed)
        with warnings.catch_warnings():
            # Hyperparameters at their bounds are expected with few labels.
            warnings.simplefilter("ignore", ConvergenceWarning)
            gp.fit(encoded, train.label_sign[rows])
        self._gp = gp

    def predict(self, z_states: FloatArray) -> tuple[FloatArray, FloatArray]:
        assert self._gp is not None, "fit before predict"
        proba = self._gp.predict_proba(all_pairs(z_states, self._n_actions))
        positive = int(np.flatnonzero(self._gp.classes_ == 1)[0])
        p = proba[:, positive].reshape(z_states.shape[0], self._n_actions)
        return p, _margin_confidence(p)


class BaggingTreesClassifier:
    """Bagged decision trees (a random forest with all features at every split).

    Trees are fully grown on bootstrap samples of the labels (``bootstrap``), drawn as counts per
    distinct input and sign.
    p is the mean of the trees' probabilities; the ensemble's agreement is |2q − 1| with q the
    share of trees voting positive (a tree whose leaf is split evenly casts half a vote).
    κ = agreement · s, with the data-support factor s: trees extrapolate a constant far from data.
    """

    uses_data_support: ClassVar[bool] = True

    def __init__(self, options: FeedbackModelOptions, seed: int) -> None:
        self._options = options
        self._seed = seed
        self._n_actions = 1
        self._trees: list[DecisionTreeRegressor] = []

    def fit(self, train: TrainingSet) -> None:
        # The forest's own loop, without its per-tree copying and checking (most of its time on
        # a few hundred rows): a bootstrap of the labels per tree, drawn as counts per merged
        # row (a multinomial over the rows' label counts: the same as drawing raw labels, so a
        # pair labelled 40 times is almost never left out, one labelled once 37% of the time).
        # Each tree is a regression tree on 1/0 targets: for two classes its squared-error
        # splits are the Gini splits of a classification tree and its leaves the positive
        # share, without a classifier's per-fit target checks.
        self._n_actions = train.n_actions
        z, action, sign, weight = train.weighted_rows()
        x = np.ascontiguousarray(one_hot_rows(z, action, train.n_actions), dtype=np.float32)
        positive = (sign > 0).astype(np.float64)
        rng = np.random.default_rng(self._seed)
        n = x.shape[0]
        n_labels = round(float(weight.sum()))
        share = weight / weight.sum()
        by_label = self._options.bootstrap == "labels"
        self._trees = []
        # A tree draws one number from its RandomState; one object reseeded per tree gives the
        # same draw as a new RandomState(seed) without building one (a tenth of a fit's time).
        tree_rng = np.random.RandomState(0)
        with sklearn.config_context(skip_parameter_validation=True, assume_finite=True):
            for _ in range(self._options.n_estimators):
                if by_label:
                    w = rng.multinomial(n_labels, share).astype(np.float64)
                else:
                    w = weight * np.bincount(rng.integers(0, n, n), minlength=n)
                keep = w > 0
                tree_rng.seed(int(rng.integers(2**31)))
                tree = DecisionTreeRegressor(random_state=tree_rng)
                tree.fit(x[keep], positive[keep], sample_weight=w[keep], check_input=False)
                self._trees.append(tree)

    def predict(self, z_states: FloatArray) -> tuple[FloatArray, FloatArray]:
        assert self._trees, "fit before predict"
        pairs = all_pairs(z_states, self._n_actions).astype(np.float32)
        mean_proba = np.zeros(pairs.shape[0])
        votes = np.zeros(pairs.shape[0])
        for tree in self._trees:
            # a regression tree's prediction is its leaf's value (tree_ is its public structure)
            proba = tree.tree_.value[tree.tree_.apply(pairs), 0, 0]
            mean_proba += proba
            votes += np.sign(proba - 0.5) * 0.5 + 0.5
        n_trees = len(self._trees)
        shape = (z_states.shape[0], self._n_actions)
        p = (mean_proba / n_trees).reshape(shape)
        agreement = _margin_confidence(votes / n_trees).reshape(shape)
        return p, agreement


class KnnClassifier:
    """k nearest neighbours among the distinct labelled inputs of the same action.

    p is the share of positive labels among the k nearest inputs (in z) that carry the same action,
    each input counted with its number of labels; fewer than k inputs: all of them. Neighbours of
    other actions are not used, since their labels say nothing about this action. κ = |2p − 1| · s:
    agreement of the neighbours times the data-support factor. An action never labelled: p = 0.5.
    Uses scikit-learn's ``NearestNeighbors`` (what ``KNeighborsClassifier`` uses) to weigh votes by
    label counts.
    """

    uses_data_support: ClassVar[bool] = True

    def __init__(self, options: FeedbackModelOptions, seed: int) -> None:
        self._options = options
        self._n_actions = 1
        self._per_action: list[tuple[NearestNeighbors, FloatArray, FloatArray] | None] = []

    def fit(self, train: TrainingSet) -> None:
        self._n_actions = train.n_actions
        self._per_action = []
        for a in range(train.n_actions):
            rows = train.action == a
            if not rows.any():
                self._per_action.append(None)
                continue
            index = NearestNeighbors().fit(train.z[rows])
            self._per_action.append((index, train.n_pos[rows], train.n_neg[rows]))

    def predict(self, z_states: FloatArray) -> tuple[FloatArray, FloatArray]:
        p = np.full((z_states.shape[0], self._n_actions), 0.5)
        net = np.zeros_like(p)
        for a, entry in enumerate(self._per_action):
            if entry is None:
                continue
            index, n_pos, n_neg = entry
            k = min(self._options.knn_k, n_pos.size)
            neighbours = index.kneighbors(z_states, k, return_distance=False)
            pos = n_pos[neighbours].sum(axis=1)
            neg = n_neg[neighbours].sum(axis=1)
            p[:, a] = pos / (pos + neg)
            net[:, a] = pos - neg
        kappa = _margin_confidence(p)
        if self._options.knn_confidence == "evidence":
            c = self._options.knn_consistency
            settled = 1.0 - 2.0 / (1.0 + (c / (1.0 - c)) ** np.abs(net))
            kappa = np.maximum(kappa, settled)
        return p, kappa


class LogisticClassifier:
    """L2-regularised logistic regression, one linear model in z per action.

    Inputs one-hot(a) ⊗ [1, z] (a shared intercept besides), so the preferred action may differ
    between states. κ = |2p − 1| · s: a linear model grows more confident the farther it
    extrapolates, so the data-support factor s brings κ back to 0 away from the labels.
    """

    uses_data_support: ClassVar[bool] = True

    def __init__(self, options: FeedbackModelOptions, seed: int) -> None:
        self._options = options
        self._n_actions = 1
        self._weights = np.zeros((1, 1))
        self._intercept = 0.0

    @staticmethod
    def _encode(z: FloatArray, action: IntArray, n_actions: int) -> FloatArray:
        with_bias = np.hstack([np.ones((z.shape[0], 1)), z])
        encoded = np.zeros((z.shape[0], n_actions, with_bias.shape[1]))
        encoded[np.arange(z.shape[0]), action] = with_bias
        return encoded.reshape(z.shape[0], -1)

    def fit(self, train: TrainingSet) -> None:
        self._n_actions = train.n_actions
        z, action, sign, weight = train.weighted_rows()
        model = LogisticRegression(C=self._options.logistic_c, max_iter=1000)
        model.fit(self._encode(z, action, train.n_actions), sign, sample_weight=weight)
        # classes_ is sorted, [-1, 1]: coef_ points towards +1.
        self._weights = np.asarray(model.coef_[0]).reshape(train.n_actions, -1)
        self._intercept = float(model.intercept_[0])

    def predict(self, z_states: FloatArray) -> tuple[FloatArray, FloatArray]:
        logits = self._weights[:, 0] + z_states @ self._weights[:, 1:].T + self._intercept
        p = _sigmoid(logits)
        return p, _margin_confidence(p)


CLASSIFIERS: dict[ClassifierName, type[Any]] = {
    "svm": SvmClassifier,
    "gp": GpClassifier,
    "bagging": BaggingTreesClassifier,
    "knn": KnnClassifier,
    "logistic": LogisticClassifier,
}


class DataSupport:
    """s(z, a) = exp(−d² / ℓ²), d the distance to the nearest labelled input of action a."""

    def __init__(self, train: TrainingSet, options: FeedbackModelOptions) -> None:
        spread = float(np.sqrt(np.mean(np.sum((train.z - train.z.mean(axis=0)) ** 2, axis=1))))
        self.length = max(options.support_scale * spread, options.min_support_length)
        """ℓ, in z units."""
        self._trees = [
            cKDTree(train.z[train.action == a]) if np.any(train.action == a) else None
            for a in range(train.n_actions)
        ]

    def __call__(self, z_states: FloatArray) -> FloatArray:
        """(n_states, n_actions) factors in [0, 1]."""
        support = np.zeros((z_states.shape[0], len(self._trees)))
        for a, tree in enumerate(self._trees):
            if tree is not None:
                distance, _ = tree.query(z_states)
                support[:, a] = np.exp(-((distance / self.length) ** 2))
        return support


class FeedbackModel:
    """φ(f_s, v_s, a) → (p, κ): trained on the teacher's labels, queried for all known states.

    ``add_label`` stores a label; ``fit`` retrains on all labels so far; ``predict`` uses the last
    fit with the current values. See the module docstring for the encoding and each κ.
    """

    def __init__(
        self,
        n_actions: int,
        feature_dim: int,
        classifier: ClassifierName = DEFAULT_CLASSIFIER,
        seed: int = 0,
        **options: Any,
    ) -> None:
        if n_actions < 1 or feature_dim < 1:
            raise ValueError(
                f"n_actions and feature_dim must be ≥ 1, not {n_actions} and {feature_dim}"
            )
        if classifier not in CLASSIFIERS:
            raise UnknownClassifierError(
                f"unknown classifier {classifier!r}; choose one of {', '.join(CLASSIFIER_NAMES)}"
            )
        known = {f.name for f in fields(FeedbackModelOptions)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise InvalidOptionError(
                f"unknown option(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}"
            )
        self.n_actions = n_actions
        self.feature_dim = feature_dim
        self.classifier_name: ClassifierName = classifier
        self.seed = seed
        self.options = FeedbackModelOptions(**options)
        self._input_index: dict[bytes, int] = {}
        self._features: list[FloatArray] = []
        self._values: list[float] = []
        self._actions: list[int] = []
        self._n_pos: list[int] = []
        self._n_neg: list[int] = []
        self._label_input: list[int] = []
        self._label_sign: list[int] = []
        self._classifier: Classifier | None = None
        self._support: DataSupport | None = None
        self._value_shift = 0.0
        self._value_factor = 0.0
        self._fitted_on = 0
        """Labels the last fit used."""
        self._last_prediction: tuple[int, FloatArray, FloatArray, FloatArray, FloatArray] | None
        self._last_prediction = None
        """(labels fitted on, features, values, p, κ) of the last prediction: asked again for
        the same states and values with no fit since, the model gives the same answer."""

    # -- labels ------------------------------------------------------------------------------

    def add_label(self, features: Any, value: float, action: int, label: int) -> None:
        """Store one label (+1 approve, -1 disapprove) of action ``action`` in a state."""
        try:
            f = np.asarray(features, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise InvalidLabelError(f"features are not numeric: {error}") from None
        if f.shape != (self.feature_dim,):
            raise InvalidLabelError(
                f"features have shape {f.shape}, expected ({self.feature_dim},)"
            )
        if not np.all(np.isfinite(f)):
            raise InvalidLabelError(f"features must be finite, got {f.tolist()}")
        if isinstance(value, bool) or not isinstance(value, int | float | np.number):
            raise InvalidLabelError(f"value must be a number, not {value!r}")
        if not np.isfinite(value):
            raise InvalidLabelError(f"value must be finite, not {value}")
        if isinstance(action, bool) or not isinstance(action, int | np.integer):
            raise InvalidLabelError(f"action must be an integer, not {action!r}")
        if not 0 <= action < self.n_actions:
            raise InvalidLabelError(f"action {action} is outside 0..{self.n_actions - 1}")
        if (
            isinstance(label, bool)
            or not isinstance(label, int | np.integer)
            or label not in (1, -1)
        ):
            raise InvalidLabelError(f"label must be +1 or -1, not {label!r}")
        v, a = float(value), int(action)
        key = f.tobytes() + np.float64(v).tobytes() + a.to_bytes(4, "little")
        index = self._input_index.get(key)
        if index is None:
            index = len(self._features)
            self._input_index[key] = index
            self._features.append(f)
            self._values.append(v)
            self._actions.append(a)
            self._n_pos.append(0)
            self._n_neg.append(0)
        if label > 0:
            self._n_pos[index] += 1
        else:
            self._n_neg[index] += 1
        self._label_input.append(index)
        self._label_sign.append(int(label))

    @property
    def n_labels(self) -> int:
        """Labels stored so far (repeats included)."""
        return len(self._label_sign)

    @property
    def fitted_on(self) -> int:
        """Labels the last fit used."""
        return self._fitted_on

    @property
    def n_inputs(self) -> int:
        """Distinct labelled inputs (f_s, v_s, a)."""
        return len(self._features)

    @property
    def has_both_labels(self) -> bool:
        """Whether at least one positive and one negative label have arrived."""
        return sum(self._n_pos) > 0 and sum(self._n_neg) > 0

    @property
    def is_fitted(self) -> bool:
        """Whether a classifier is in use (else predictions are the uniform start)."""
        return self._classifier is not None

    # -- fitting and prediction --------------------------------------------------------------

    def _encode_states(self, features: FloatArray, values: FloatArray) -> FloatArray:
        scaled = (values - self._value_shift) * self._value_factor
        return np.hstack([features, scaled[:, None]])

    @contextlib.contextmanager
    def _threads(self) -> Iterator[None]:
        if self.options.blas_threads is None:
            yield
        else:
            with _THREADPOOLS.limit(limits=self.options.blas_threads):
                yield

    def fit_due(self) -> bool:
        """Whether new labels call for a refit under `refit_growth` (always while no classifier
        is in use)."""
        new = self.n_labels - self._fitted_on
        growth = self.options.refit_growth * self._fitted_on
        return new > 0 and (not self.is_fitted or new >= max(1.0, growth))

    def fit(self) -> bool:
        """Retrain on all labels so far; return whether a classifier is now in use."""
        self._fitted_on = self.n_labels
        with self._threads():
            return self._fit()

    def _fit(self) -> bool:
        if not self.has_both_labels:
            self._classifier, self._support = None, None
            return False
        opts = self.options
        values = np.asarray(self._values)
        if opts.value_scale is not None:
            scale = opts.value_scale
        else:
            scale = max(float(values.std()), opts.min_value_scale)
        self._value_shift = float(values.mean())
        self._value_factor = opts.value_weight / scale
        train = TrainingSet(
            z=self._encode_states(np.vstack(self._features), values),
            action=np.asarray(self._actions, dtype=np.int64),
            n_pos=np.asarray(self._n_pos, dtype=np.float64),
            n_neg=np.asarray(self._n_neg, dtype=np.float64),
            label_input=np.asarray(self._label_input, dtype=np.int64),
            label_sign=np.asarray(self._label_sign, dtype=np.int64),
            n_actions=self.n_actions,
        )
        classifier: Classifier = CLASSIFIERS[self.classifier_name](opts, self.seed)
        classifier.fit(train)
        self._classifier = classifier
        self._support = DataSupport(train, opts) if classifier.uses_data_support else None
        return True

    def predict(self, features: Any, values: Any) -> tuple[FloatArray, FloatArray]:
        """p and κ, each (n_states, n_actions), for states with features (n, d) and values (n,)."""
        f = np.asarray(features, dtype=np.float64)
        v = np.asarray(values, dtype=np.float64)
        if f.ndim != 2 or f.shape[1] != self.feature_dim:
            raise InvalidQueryError(
                f"features have shape {f.shape}, expected (n_states, {self.feature_dim})"
            )
        if v.shape != (f.shape[0],):
            raise InvalidQueryError(
                f"values have shape {v.shape}, expected ({f.shape[0]},): one per feature row"
            )
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(v))):
            raise InvalidQueryError("features and values must be finite")
        shape = (f.shape[0], self.n_actions)
        if self._classifier is None:
            return np.full(shape, 0.5), np.zeros(shape)
        last = self._last_prediction
        if (
            last is not None
            and last[0] == self._fitted_on
            and np.array_equal(last[1], f)
            and np.array_equal(last[2], v)
        ):
            return last[3].copy(), last[4].copy()
        z = self._encode_states(f, v)
        with self._threads():
            p, kappa = self._classifier.predict(z)
            if self._support is not None:
                kappa = kappa * self._support(z)
        kappa = np.clip(kappa, 0.0, 1.0)
        self._last_prediction = (self._fitted_on, f.copy(), v.copy(), p.copy(), kappa.copy())
        return p, kappa


@dataclass(frozen=True)
class Label:
    """A teacher label as φ learns it: its state, action and sign, and the value its state had
    when the label arrived."""

    state: int
    action: int
    value: float
    sign: int


PREDICTION_DECIMALS = 6
"""p and κ are rounded to this many decimals (the trainer publishes them so)."""


def learn_and_predict(
    model: FeedbackModel, features: FloatArray, labels: list[Label], values: FloatArray
) -> tuple[FloatArray, FloatArray, list[str]]:
    """Add `labels` to `model` one by one, refitting wherever a fit falls due
    (`FeedbackModel.fit_due`), so the model after n labels is the same however they arrived in
    batches; then predict p and κ over every state (rounded): one robot's refresh, as the trainer
    service and the in-process engine do it. Returns (p, κ, the reasons of labels that could not
    be used)."""
    problems = []
    for label in labels:  # one at a time: where fits fall must not depend on how labels batch
        try:
            model.add_label(features[label.state], label.value, label.action, label.sign)
        except InvalidLabelError as exc:
            problems.append(str(exc))
            continue
        if model.fit_due():
            model.fit()
    p, kappa = model.predict(features, values)
    return np.round(p, PREDICTION_DECIMALS), np.round(kappa, PREDICTION_DECIMALS), problems


# -- measures ---------------------------------------------------------------------------------


class CalibrationReport(TypedDict):
    """φ against the oracle's ground truth over (s, a) pairs."""

    accuracy: float
    """Share of pairs where (p > 0.5) equals the truth."""
    brier: float
    """Mean of (p − truth)²."""
    ece: float
    """Expected calibration error: Σ_bins share · |mean p − share true|, equal-width bins."""
    n: int
    """Pairs compared."""


def accuracy_and_calibration(p: Any, truth: Any, bins: int = 10) -> CalibrationReport:
    """Accuracy, Brier score and expected calibration error of p against boolean ground truth."""
    prob = np.asarray(p, dtype=np.float64).ravel()
    approved = np.asarray(truth, dtype=bool).ravel()
    if np.shape(p) != np.shape(truth):
        raise ValueError(f"p has shape {np.shape(p)}, truth {np.shape(truth)}: they must match")
    if prob.size == 0:
        raise ValueError("no pairs to compare")
    if not np.all((prob >= 0) & (prob <= 1)):
        raise ValueError("p must lie in [0, 1]")
    if bins < 1:
        raise ValueError(f"bins must be ≥ 1, not {bins}")
    outcome = approved.astype(np.float64)
    which = np.minimum((prob * bins).astype(np.int64), bins - 1)
    counts = np.bincount(which, minlength=bins)
    gap = np.abs(
        np.bincount(which, weights=prob, minlength=bins)
        - np.bincount(which, weights=outcome, minlength=bins)
    )
    return CalibrationReport(
        accuracy=float(np.mean((prob > 0.5) == approved)),
        brier=float(np.mean((prob - outcome) ** 2)),
        ece=float(gap[counts > 0].sum() / prob.size),
        n=int(prob.size),
    )


def confident_share(kappa: Any, c: float) -> float:
    """Share of (s, a) pairs with κ ≥ c."""
    k = np.asarray(kappa, dtype=np.float64)
    if k.size == 0:
        raise ValueError("no confidences given")
    return float(np.mean(k >= c))


def model_report(
    robot: str,
    trainer: str,
    labels_used: int,
    p: Any,
    kappa: Any,
    known: list[int] | None,
    policy: TeacherPolicy | None,
    threshold: float,
    fit_ms: float,
) -> ModelReport:
    """φ against the teacher's approval over its relevant states (when its policy is known),
    and its confident share over the known states (all states when none is known)."""
    p, kappa = np.asarray(p, dtype=np.float64), np.asarray(kappa, dtype=np.float64)
    scores: dict[str, Any] = {"accuracy": None, "brier": None, "ece": None}
    if policy is not None and policy.relevant_states:
        states = np.asarray(policy.relevant_states, dtype=np.int64)
        truth = np.zeros((states.size, p.shape[1]), dtype=bool)
        for row, s in enumerate(states):
            truth[row, policy.approved[s]] = True
        measured = accuracy_and_calibration(p[states], truth)
        scores = {key: measured[key] for key in ("accuracy", "brier", "ece")}
    over = kappa[known] if known else kappa
    return ModelReport(
        robot=robot,
        trainer=trainer,
        labels_used=labels_used,
        confident_share=confident_share(over, threshold),
        threshold=threshold,
        fit_ms=fit_ms,
        **scores,
    )
