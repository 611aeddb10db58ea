"""Q-learning with Boltzmann exploration and policy shaping: the learner's algorithm core.

Pure numpy, no Zenoh: the service around it talks to the bus. DESIGN.md section 3 is the
specification. Notation: Q(s, a) learned values, Δ(s, a) = #positive - #negative labels, C the
assumed consistency of the teacher's feedback, τ the Boltzmann temperature.

    Pr_q(a) = softmax(Q(s, ·) / τ)(a)
    Pr_c(a) = C^Δ / (C^Δ + (1-C)^Δ) = sigmoid(Δ · logit C)      (per_action form)
    Pr(a)   ∝ Pr_q(a) · Pr_c(a)

Everything is computed in log space, so C near 0 or 1 and large |Δ| neither overflow nor divide
by zero. Griffith et al.'s form for one optimal action per state,
Pr_c(a) ∝ C^Δa (1-C)^Σ_{j≠a} Δj, simplifies to softmax(Δ · logit C): the factor (1-C)^ΣΔ is the
same for every action and cancels (the single_optimal form).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

ShapingForm = Literal["per_action", "single_optimal"]
FloatArray = NDArray[np.float64]


def log_softmax(x: FloatArray) -> FloatArray:
    """log(softmax(x)), stable for any finite x."""
    shifted = x - np.max(x)
    return shifted - np.log(np.sum(np.exp(shifted)))


def softmax(x: FloatArray) -> FloatArray:
    """softmax(x), stable for any finite x."""
    return np.exp(log_softmax(x))


def logit(c: float) -> float:
    """log(c / (1 - c)) for 0 < c < 1."""
    if not 0.0 < c < 1.0:
        raise ValueError(f"the feedback consistency C must lie strictly between 0 and 1, not {c}")
    return float(np.log(c) - np.log1p(-c))


def log_sigmoid(x: FloatArray) -> FloatArray:
    """log(sigmoid(x)) = -log(1 + exp(-x)), stable for large |x|."""
    return -np.logaddexp(0.0, -x)


def boltzmann_probs(q_row: FloatArray, tau: float) -> FloatArray:
    """Pr_q(a) = softmax(Q(s, ·) / τ)."""
    if tau <= 0:
        raise ValueError(f"the temperature τ must be positive, not {tau}")
    return softmax(np.asarray(q_row, dtype=np.float64) / tau)


def feedback_log_weights(
    delta_row: FloatArray, consistency: float, form: ShapingForm = "per_action"
) -> FloatArray:
    """log Pr_c(a) for every action (unnormalised in the single_optimal form)."""
    scaled = np.asarray(delta_row, dtype=np.float64) * logit(consistency)
    if form == "per_action":
        return log_sigmoid(scaled)
    if form == "single_optimal":
        return scaled
    raise ValueError(f"unknown shaping form {form!r}: use per_action or single_optimal")


def feedback_probs(
    delta_row: FloatArray, consistency: float, form: ShapingForm = "per_action"
) -> FloatArray:
    """Pr_c(a): per action, C^Δ/(C^Δ+(1-C)^Δ); single_optimal, normalised over the actions."""
    weights = feedback_log_weights(delta_row, consistency, form)
    return np.exp(weights) if form == "per_action" else softmax(weights)


def shaped_log_scores(
    q_row: FloatArray,
    delta_row: FloatArray,
    tau: float,
    consistency: float,
    form: ShapingForm = "per_action",
) -> FloatArray:
    """log(Pr_q(a) · Pr_c(a)) up to a constant: Q/τ + log Pr_c."""
    return np.asarray(q_row, dtype=np.float64) / tau + feedback_log_weights(
        delta_row, consistency, form
    )


def shaped_probs(
    q_row: FloatArray,
    delta_row: FloatArray,
    tau: float,
    consistency: float,
    form: ShapingForm = "per_action",
) -> FloatArray:
    """Pr(a) = Pr_q(a) Pr_c(a) / Σ_α Pr_q(α) Pr_c(α)."""
    if tau <= 0:
        raise ValueError(f"the temperature τ must be positive, not {tau}")
    return softmax(shaped_log_scores(q_row, delta_row, tau, consistency, form))


@dataclass
class PolicyShapingAgent:
    """Tabular Q-learning with Boltzmann exploration, shaped by the teacher's labels.

    With no labels (Δ = 0) Pr_c is the same for every action and the agent is plain Q-learning.
    """

    n_states: int
    n_actions: int
    alpha: float = 0.5
    gamma: float = 0.95
    tau: float = 0.5
    consistency: float = 0.9
    form: ShapingForm = "per_action"
    q_init: float = 0.0
    seed: int | None = None
    q: FloatArray = field(init=False)
    delta: FloatArray = field(init=False)
    rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        if self.n_states < 1 or self.n_actions < 1:
            raise ValueError("an agent needs at least one state and one action")
        if not 0 < self.alpha <= 1:
            raise ValueError(f"the step size α must lie in (0, 1], not {self.alpha}")
        if not 0 <= self.gamma <= 1:
            raise ValueError(f"the discount γ must lie in [0, 1], not {self.gamma}")
        if self.tau <= 0:
            raise ValueError(f"the temperature τ must be positive, not {self.tau}")
        logit(self.consistency)
        self.q = np.full((self.n_states, self.n_actions), float(self.q_init))
        self.delta = np.zeros((self.n_states, self.n_actions))
        self.rng = np.random.default_rng(self.seed)

    def _check(self, state: int, action: int | None = None) -> None:
        if not 0 <= state < self.n_states:
            raise IndexError(f"state {state} is out of range 0..{self.n_states - 1}")
        if action is not None and not 0 <= action < self.n_actions:
            raise IndexError(f"action {action} is out of range 0..{self.n_actions - 1}")

    def probs(self, state: int) -> FloatArray:
        """The shaped action distribution Pr(a) in `state`."""
        self._check(state)
        return shaped_probs(self.q[state], self.delta[state], self.tau, self.consistency, self.form)

    def act(self, state: int) -> int:
        """Sample an action from the shaped distribution."""
        p = self.probs(state)
        return int(self.rng.choice(self.n_actions, p=p))

    def update(
        self, state: int, action: int, reward: float, next_state: int, terminated: bool
    ) -> float:
        """One Q-learning update; returns the TD error. A terminal next state is not
        bootstrapped (a truncated episode is: its next state is not terminal)."""
        self._check(state, action)
        self._check(next_state)
        target = reward if terminated else reward + self.gamma * float(np.max(self.q[next_state]))
        td = target - self.q[state, action]
        self.q[state, action] += self.alpha * td
        return float(td)

    def add_label(self, state: int, action: int, label: int, weight: float = 1.0) -> None:
        """Count a label: Δ(s, a) += weight · label, label +1 (good) or -1 (bad)."""
        self._check(state, action)
        if label not in (1, -1):
            raise ValueError(f"a label is +1 or -1, not {label!r}")
        if not 0 < weight <= 1:
            raise ValueError(f"a label's weight must lie in (0, 1], not {weight}")
        self.delta[state, action] += weight * label

    def greedy_action(self, state: int) -> int:
        """The most probable action of the shaped policy."""
        self._check(state)
        scores = shaped_log_scores(
            self.q[state], self.delta[state], self.tau, self.consistency, self.form
        )
        return int(np.argmax(scores))

    def greedy_policy(self) -> NDArray[np.int64]:
        """The most probable shaped action in every state."""
        scores = self.q / self.tau + feedback_log_weights(self.delta, self.consistency, self.form)
        return np.argmax(scores, axis=1).astype(np.int64)

    def values(self) -> FloatArray:
        """v_s = max_a Q(s, a) for every state."""
        return np.max(self.q, axis=1)
