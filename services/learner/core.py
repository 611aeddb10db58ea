"""Q-learning with Boltzmann exploration and policy shaping: the learner's algorithm core.

No Zenoh: the service around it talks to the bus; the README's *The algorithm, as built*
describes it.
Notation: Q(s, a) learned values, Δ(s, a) = #positive - #negative labels, C the assumed
consistency of the teacher's feedback, τ the Boltzmann temperature.

    Pr_q(a) = softmax(Q(s, ·) / τ)(a)
    Pr_c(a) = C^Δ / (C^Δ + (1-C)^Δ) = sigmoid(Δ · logit C)      (per_action form)
    Pr(a)   ∝ Pr_q(a) · Pr_c(a)

Everything is computed in log space, so C near 0 or 1 and large |Δ| neither overflow nor divide
by zero. Griffith et al.'s form for one optimal action per state,
Pr_c(a) ∝ C^Δa (1-C)^Σ_{j≠a} Δj, simplifies to softmax(Δ · logit C): the factor (1-C)^ΣΔ is the
same for every action and cancels (the single_optimal form).

The module's functions are the numpy reference. The agent's per-step methods work on one row in
pure Python (with 4 to 27 actions numpy's per-call cost would dominate) and sample by inverse CDF
on one uniform draw; its whole-table methods use numpy.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from schemas.study import LearnerParams, ShapingForm

LEARNER_DEFAULTS = LearnerParams()
"""The study files' learner settings by default: this core's defaults, stated once there."""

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


_LOG2 = math.log(2.0)
_LOG_PC_CACHE = 4096  # distinct values of Δ kept; beyond, the table starts again
# A sum of weights above this leaves any weight that underflowed below 1e-28 of it.
_TINY = 1e-280


def log_sigmoid_scalar(z: float) -> float:
    """log(sigmoid(z)) for one float, the same branches as `log_sigmoid` (exp never overflows)."""
    if z > 0:
        return -math.log1p(math.exp(-z))
    if z < 0:
        return z - math.log1p(math.exp(z))
    return -_LOG2 if z == 0 else z  # z is NaN


def feedback_log_row(
    delta_row: list[float], consistency: float, form: ShapingForm = "per_action"
) -> list[float]:
    """`feedback_log_weights` of one row, in pure Python."""
    lc = logit(consistency)
    if form == "per_action":
        return [log_sigmoid_scalar(d * lc) for d in delta_row]
    if form == "single_optimal":
        return [d * lc for d in delta_row]
    raise ValueError(f"unknown shaping form {form!r}: use per_action or single_optimal")


def sample_index(weights: list[float], u: float) -> int:
    """The first index whose cumulative weight exceeds u · Σ weights (inverse CDF, 0 ≤ u < 1);
    an action of weight 0 is never chosen."""
    x = u * sum(weights)
    for i, w in enumerate(weights):
        x -= w
        if x < 0:
            return i
    if x != x:
        raise ValueError(f"the action weights are not finite: {weights}")
    # Rounding left x ≥ 0: the last action of positive weight.
    for i in range(len(weights) - 1, -1, -1):
        if weights[i] > 0:
            return i
    raise ValueError(f"no action has a positive finite weight: {weights}")


def _last_rise(cum: list[float]) -> int:
    """The last index of positive weight, given cumulative weights (u · Σ rounded up to Σ)."""
    if not math.isfinite(cum[-1]):
        raise ValueError(f"the action weights are not finite: {cum}")
    for i in range(len(cum) - 1, 0, -1):
        if cum[i] > cum[i - 1]:
            return i
    return 0


@dataclass
class PolicyShapingAgent:
    """Tabular Q-learning with Boltzmann exploration, shaped by the teacher's labels.

    With no labels (Δ = 0) Pr_c is the same for every action and the agent is plain Q-learning.
    """

    n_states: int
    n_actions: int
    alpha: float = LEARNER_DEFAULTS.alpha
    gamma: float = LEARNER_DEFAULTS.gamma
    tau: float = LEARNER_DEFAULTS.tau
    consistency: float = LEARNER_DEFAULTS.consistency
    form: ShapingForm = LEARNER_DEFAULTS.shaping_form
    q_init: float = 0.0
    seed: int | None = None
    q: FloatArray = field(init=False)
    delta: FloatArray = field(init=False)
    rng: np.random.Generator = field(init=False)
    # Caches: log Pr_c by value of Δ, and the rows of q and Δ as views (cheaper to index).
    _log_pc: dict[float, float] = field(init=False, default_factory=dict, repr=False, compare=False)
    _q_rows: list[FloatArray] = field(init=False, default_factory=list, repr=False, compare=False)
    _delta_rows: list[FloatArray] = field(
        init=False, default_factory=list, repr=False, compare=False
    )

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

    def _check_params(self) -> None:
        if self.tau <= 0:
            raise ValueError(f"the temperature τ must be positive, not {self.tau}")
        logit(self.consistency)

    def __setattr__(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)
        # The per-step caches follow what they derive from.
        if name == "q" or name == "delta":
            object.__setattr__(self, f"_{name}_rows", list(value))
        elif name == "consistency" or name == "form":
            object.__setattr__(self, "_log_pc", {})

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        del state["_q_rows"], state["_delta_rows"]  # views: a copy would not follow q and Δ
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.__dict__["_q_rows"] = list(self.q)
        self.__dict__["_delta_rows"] = list(self.delta)

    def _log_pc_row(self, drow: list[float]) -> list[float]:
        """log Pr_c of a row of Δ, from the table by value of Δ (misses computed and kept)."""
        table = self._log_pc
        try:
            return [table[d] for d in drow]
        except KeyError:
            row = feedback_log_row(drow, self.consistency, self.form)  # checks C and the form
            if len(table) > _LOG_PC_CACHE:
                table.clear()
            table.update(zip(drow, row, strict=True))
            return row

    def log_scores(self, state: int) -> list[float]:
        """`shaped_log_scores` of the state's row (up to a constant), as a list."""
        if not 0 <= state < self.n_states:
            self._check(state)
        tau = self.tau
        if not (tau > 0 and 0.0 < self.consistency < 1.0):
            self._check_params()
        qrow = self._q_rows[state].tolist()
        drow = self._delta_rows[state].tolist()
        if not any(drow):  # log Pr_c is the same for every action
            return [x / tau for x in qrow]
        table = self._log_pc
        try:
            return [x / tau + table[d] for x, d in zip(qrow, drow, strict=False)]
        except KeyError:
            fb = self._log_pc_row(drow)
            return [x / tau + f for x, f in zip(qrow, fb, strict=True)]

    def weights(self, state: int) -> list[float]:
        """Pr(a) up to a constant (the largest is 1), as a list."""
        scores = self.log_scores(state)
        m = max(scores)
        exp = math.exp
        return [exp(x - m) for x in scores]

    def probs(self, state: int) -> FloatArray:
        """The shaped action distribution Pr(a) in `state`."""
        w = np.array(self.weights(state))
        return w / w.sum()

    def act(self, state: int) -> int:
        """Sample an action from the shaped distribution (one uniform draw, inverse CDF)."""
        # `weights` in one pass, as cumulative sums, where it can: this runs once a step.
        if not 0 <= state < self.n_states:
            self._check(state)
        tau = self.tau
        if not tau > 0:
            self._check_params()
        qrow = self._q_rows[state].tolist()
        drow = self._delta_rows[state].tolist()
        exp = math.exp
        m = max(qrow)
        acc = 0.0
        if not any(drow):  # log Pr_c is the same for every action
            cum = [acc := acc + exp((x - m) / tau) for x in qrow]
        elif self.form == "per_action":
            # log Pr_c ≤ 0, so shifting by max Q/τ alone cannot overflow.
            table = self._log_pc
            try:
                pairs = zip(qrow, drow, strict=False)  # rows of one length
                cum = [acc := acc + exp((x - m) / tau + table[d]) for x, d in pairs]
            except KeyError:
                acc = 0.0
                pairs = zip(qrow, self._log_pc_row(drow), strict=False)
                cum = [acc := acc + exp((x - m) / tau + f) for x, f in pairs]
            if not acc > _TINY:  # Pr_c tiny for every action: shift by the top score instead
                return sample_index(self.weights(state), self.rng.random())
        else:
            return sample_index(self.weights(state), self.rng.random())
        i = bisect_right(cum, self.rng.random() * acc)
        return i if i < len(cum) else _last_rise(cum)

    def update(
        self, state: int, action: int, reward: float, next_state: int, terminated: bool
    ) -> float:
        """One Q-learning update; returns the TD error. A terminal next state is not
        bootstrapped (a truncated episode is: its next state is not terminal)."""
        n = self.n_states
        if not (0 <= state < n and 0 <= action < self.n_actions and 0 <= next_state < n):
            self._check(state, action)
            self._check(next_state)
        q = self.q
        old = q.item(state, action)
        if terminated:
            td = reward - old
        else:
            td = reward + self.gamma * max(self._q_rows[next_state].tolist()) - old
        q[state, action] = old + self.alpha * td
        return float(td)

    def add_label(self, state: int, action: int, label: int, weight: float = 1.0) -> None:
        """Count a label: Δ(s, a) += weight · label, label +1 (good) or -1 (bad)."""
        if not (0 <= state < self.n_states and 0 <= action < self.n_actions):
            self._check(state, action)
        if label not in (1, -1):
            raise ValueError(f"a label is +1 or -1, not {label!r}")
        if not 0 < weight <= 1:
            raise ValueError(f"a label's weight must lie in (0, 1], not {weight}")
        delta = self.delta
        delta[state, action] = delta.item(state, action) + weight * label

    def greedy_action(self, state: int) -> int:
        """The most probable action of the shaped policy (the first of equals, as argmax)."""
        scores = self.log_scores(state)
        return scores.index(max(scores))

    def greedy_policy(self) -> NDArray[np.int64]:
        """The most probable shaped action in every state."""
        scores = self.q / self.tau + feedback_log_weights(self.delta, self.consistency, self.form)
        return np.argmax(scores, axis=1).astype(np.int64)

    def values(self) -> FloatArray:
        """v_s = max_a Q(s, a) for every state."""
        return np.max(self.q, axis=1)
