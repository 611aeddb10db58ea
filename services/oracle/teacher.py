"""The simulated teacher: a teacher policy from the true model, and a noisy, part-time oracle.

Pure numpy. The model arrives as plain arrays (``TabularModel``), so this module does not depend
on the simulator. The optimal teacher approves the actions that are best by value iteration; the
cautious one plans on a reward that also charges for entering risky states and for hazards.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from schemas.study import TeacherPolicyKind

TeacherKind = TeacherPolicyKind


class InvalidModelError(ValueError):
    """The tabular model's arrays are inconsistent (lengths, ranges, probabilities)."""


class ConvergenceError(RuntimeError):
    """Value iteration did not converge within its iteration budget."""


@dataclass(frozen=True)
class TabularModel:
    """The true model, sparse: one row per (s, a, s') outcome with nonzero probability."""

    n_states: int
    n_actions: int
    state: np.ndarray
    """int64 (K,): the state the transition leaves."""
    action: np.ndarray
    """int64 (K,): the action taken."""
    prob: np.ndarray
    """float64 (K,): probability of this outcome given (state, action); sums to 1 per pair."""
    next_state: np.ndarray
    """int64 (K,): the state reached."""
    reward: np.ndarray
    """float64 (K,): the reward received."""
    terminated: np.ndarray
    """bool (K,): the episode ends with this transition (not bootstrapped)."""
    hazard: np.ndarray
    """bool (K,): the transition is a hazardous event."""
    start_states: np.ndarray
    """int64: support of the initial state distribution."""

    def __post_init__(self) -> None:
        coerce = {
            "state": np.int64,
            "action": np.int64,
            "prob": np.float64,
            "next_state": np.int64,
            "reward": np.float64,
            "terminated": bool,
            "hazard": bool,
            "start_states": np.int64,
        }
        for name, dtype in coerce.items():
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=dtype).ravel())
        self._validate()

    @classmethod
    def from_object(cls, source: Any) -> TabularModel:
        """Build from any object with attributes of the same names (e.g. a simulator's model)."""
        return cls(**{f.name: getattr(source, f.name) for f in fields(cls)})

    def _validate(self) -> None:
        if self.n_states <= 0 or self.n_actions <= 0:
            raise InvalidModelError("n_states and n_actions must be positive")
        k = self.state.size
        for name in ("action", "prob", "next_state", "reward", "terminated", "hazard"):
            if getattr(self, name).size != k:
                raise InvalidModelError(
                    f"{name} has {getattr(self, name).size} rows, state has {k}"
                )
        for name, limit in (
            ("state", self.n_states),
            ("next_state", self.n_states),
            ("start_states", self.n_states),
            ("action", self.n_actions),
        ):
            values = getattr(self, name)
            if values.size and (values.min() < 0 or values.max() >= limit):
                raise InvalidModelError(f"{name} has values outside [0, {limit})")
        if self.start_states.size == 0:
            raise InvalidModelError("start_states is empty")
        if np.any(self.prob < 0) or not np.all(np.isfinite(self.reward)):
            raise InvalidModelError("probabilities must be >= 0 and rewards finite")
        totals = np.bincount(self.pair_index, weights=self.prob, minlength=self.n_pairs)
        bad = np.flatnonzero(np.abs(totals - 1.0) > 1e-6)
        if bad.size:
            s, a = divmod(int(bad[0]), self.n_actions)
            raise InvalidModelError(
                f"{bad.size} (state, action) pairs do not sum to probability 1, "
                f"e.g. ({s}, {a}) sums to {totals[bad[0]]:.6f}"
            )

    @property
    def n_pairs(self) -> int:
        return self.n_states * self.n_actions

    @property
    def pair_index(self) -> np.ndarray:
        """Flat (state, action) index of each row."""
        return self.state * self.n_actions + self.action

    def terminal_states(self) -> np.ndarray:
        """States entered by a terminating transition, sorted."""
        return np.unique(self.next_state[self.terminated])

    def terminal_mask(self) -> np.ndarray:
        mask = np.zeros(self.n_states, dtype=bool)
        mask[self.terminal_states()] = True
        return mask


def value_iteration(
    model: TabularModel,
    gamma: float = 0.99,
    tol: float = 1e-8,
    max_iter: int = 10_000,
    reward: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Optimal (V, Q) of ``model``; ``reward`` overrides the model's per-row rewards.

    Terminating transitions are not bootstrapped. Raises ConvergenceError when the largest value
    change is still above ``tol`` after ``max_iter`` sweeps.
    """
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    rewards = model.reward if reward is None else np.asarray(reward, dtype=np.float64)
    if rewards.shape != model.reward.shape:
        raise ValueError(f"reward must have shape {model.reward.shape}, got {rewards.shape}")
    pairs = model.pair_index
    expected_reward = np.bincount(pairs, weights=model.prob * rewards, minlength=model.n_pairs)
    discount = gamma * model.prob * ~model.terminated
    v = np.zeros(model.n_states)
    for _ in range(max_iter):
        future = np.bincount(pairs, weights=discount * v[model.next_state], minlength=model.n_pairs)
        q = (expected_reward + future).reshape(model.n_states, model.n_actions)
        v_new = q.max(axis=1)
        delta = float(np.max(np.abs(v_new - v)))
        v = v_new
        if delta < tol:
            return v, q
    raise ConvergenceError(f"value iteration did not converge in {max_iter} sweeps (gamma={gamma})")


def risky_mask(model: TabularModel) -> np.ndarray:
    """Bool (n_states,): non-terminal states with some hazardous transition of nonzero prob."""
    risky = np.zeros(model.n_states, dtype=bool)
    risky[model.state[model.hazard & (model.prob > 0)]] = True
    return risky & ~model.terminal_mask()


def reachable_mask(model: TabularModel) -> np.ndarray:
    """Bool (n_states,): reachable from the start states under any actions, not past terminals."""
    terminal = model.terminal_mask()
    live = model.prob > 0
    order = np.argsort(model.state[live], kind="stable")
    successors = model.next_state[live][order]
    bounds = np.searchsorted(model.state[live][order], np.arange(model.n_states + 1))
    seen = np.zeros(model.n_states, dtype=bool)
    seen[model.start_states] = True
    queue = deque(int(s) for s in model.start_states)
    starts = set(queue)
    while queue:
        s = queue.popleft()
        if terminal[s] and s not in starts:
            continue
        for ns in successors[bounds[s] : bounds[s + 1]]:
            if not seen[ns]:
                seen[ns] = True
                queue.append(int(ns))
    return seen


def _most_likely_outcome(model: TabularModel) -> tuple[np.ndarray, np.ndarray]:
    """Per (s, a) pair: the most likely next state and whether that transition terminates."""
    order = np.lexsort((-model.prob, model.pair_index))
    pairs = model.pair_index[order]
    first = order[np.r_[True, pairs[1:] != pairs[:-1]]]
    next_state = np.full(model.n_pairs, -1, dtype=np.int64)
    terminates = np.zeros(model.n_pairs, dtype=bool)
    next_state[model.pair_index[first]] = model.next_state[first]
    terminates[model.pair_index[first]] = model.terminated[first]
    return next_state, terminates


@dataclass(frozen=True)
class TeacherPolicy:
    """The actions a teacher approves, and the path it would take."""

    kind: TeacherKind
    q: np.ndarray
    """float64 (n_states, n_actions): the teacher's action values (on its own reward)."""
    approved: np.ndarray
    """bool (n_states, n_actions): actions within tie_tol of the state's best value."""
    greedy: np.ndarray
    """int64 (n_states,): the first best action per state."""
    path: list[int]
    """States from the first start state, following greedy through the most likely outcome."""
    relevant_states: np.ndarray
    """int64: reachable non-terminal states, where agreement is measured."""
    terminal: np.ndarray
    """bool (n_states,): terminal states of the model."""

    @property
    def n_states(self) -> int:
        return int(self.q.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.q.shape[1])

    def is_approved(self, state: int, action: int) -> bool:
        self._check(state, action)
        return bool(self.approved[state, action])

    def _check(self, state: int, action: int) -> None:
        if not 0 <= state < self.n_states:
            raise ValueError(f"state {state} out of range [0, {self.n_states})")
        if not 0 <= action < self.n_actions:
            raise ValueError(f"action {action} out of range [0, {self.n_actions})")

    def _check_greedy(self, greedy_actions: np.ndarray) -> np.ndarray:
        actions = np.asarray(greedy_actions)
        if actions.shape != (self.n_states,) or not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(f"greedy_actions must be ints of shape ({self.n_states},)")
        if actions.size and (actions.min() < 0 or actions.max() >= self.n_actions):
            raise ValueError(f"greedy_actions must be in [0, {self.n_actions})")
        return actions

    def agreement(self, greedy_actions: np.ndarray) -> float:
        """Share of relevant states where greedy_actions[s] is approved (1.0 if none)."""
        actions = self._check_greedy(greedy_actions)
        if self.relevant_states.size == 0:
            return 1.0
        states = self.relevant_states
        return float(np.mean(self.approved[states, actions[states]]))

    def follows_path(self, greedy_actions: np.ndarray) -> bool:
        """True when greedy_actions is approved at every non-terminal state on the path."""
        actions = self._check_greedy(greedy_actions)
        return all(bool(self.approved[s, actions[s]]) for s in self.path if not self.terminal[s])


def _greedy_path(model: TabularModel, greedy: np.ndarray, terminal: np.ndarray) -> list[int]:
    next_state, terminates = _most_likely_outcome(model)
    state = int(model.start_states[0])
    path, seen = [state], {state}
    for _ in range(10 * model.n_states):
        if terminal[state] and len(path) > 1:
            break
        pair = state * model.n_actions + int(greedy[state])
        following = int(next_state[pair])
        if following < 0 or following in seen:
            break
        path.append(following)
        seen.add(following)
        if terminates[pair]:
            break
        state = following
    return path


def goal_probability(model: TabularModel, greedy: np.ndarray, horizon: int = 200) -> float:
    """Probability that a deterministic policy ends an episode at a goal (a terminating
    transition that is not a hazard) within `horizon` steps, averaged over the start states."""
    greedy = np.asarray(greedy, dtype=np.int64)
    on_policy = model.action == greedy[model.state]
    s, p, s2 = model.state[on_policy], model.prob[on_policy], model.next_state[on_policy]
    term, hazard = model.terminated[on_policy], model.hazard[on_policy]
    goal = (term & ~hazard).astype(np.float64)
    reach: np.ndarray = np.zeros(model.n_states)
    for _ in range(horizon):
        reach = np.bincount(s, weights=p * (goal + ~term * reach[s2]), minlength=model.n_states)
    return float(np.mean(reach[model.start_states]))


GOAL_TOLERANCE = 0.01
"""The cautious teacher reaches a goal at most this much less often than the optimal one."""
PENALTY_HALVINGS = 12
"""How often the cautious teacher halves its risk penalty before it plans as the optimal one."""


def _policy_of(
    model: TabularModel, kind: TeacherKind, gamma: float, penalty: float, tie_tol: float
) -> tuple[np.ndarray, np.ndarray]:
    reward = model.reward
    if kind == "cautious" and penalty > 0:
        extra_cost = risky_mask(model)[model.next_state].astype(np.float64) + model.hazard
        reward = reward - penalty * extra_cost
    _, q = value_iteration(model, gamma=gamma, reward=reward)
    return q, q.argmax(axis=1).astype(np.int64)


def teacher_policy(
    model: TabularModel,
    kind: TeacherKind,
    gamma: float = 0.99,
    risk_penalty: float = 20.0,
    tie_tol: float = 1e-6,
    horizon: int = 200,
) -> TeacherPolicy:
    """The optimal or cautious teacher policy of ``model``.

    The cautious teacher plans on the reward less `risk_penalty` for each entry into a risky
    state and each hazard. It must still reach a goal as often as the optimal teacher does
    (within GOAL_TOLERANCE, over `horizon` steps), whatever the task's reward scale: where the
    penalty outweighs the goal (a goal bordered by hazards, a reward of 1), it is halved until
    the policy reaches the goal, down to none (the optimal policy).
    """
    if kind not in ("optimal", "cautious"):
        raise ValueError(f"kind must be 'optimal' or 'cautious', got {kind!r}")
    if risk_penalty < 0:
        raise ValueError(f"risk_penalty must be >= 0, got {risk_penalty}")
    if tie_tol < 0:
        raise ValueError(f"tie_tol must be >= 0, got {tie_tol}")
    q, greedy = _policy_of(model, kind, gamma, risk_penalty, tie_tol)
    if kind == "cautious":
        _, optimal = _policy_of(model, "optimal", gamma, 0.0, tie_tol)
        target = goal_probability(model, optimal, horizon) - GOAL_TOLERANCE
        penalty = risk_penalty
        for halving in range(PENALTY_HALVINGS + 1):
            if goal_probability(model, greedy, horizon) >= target:
                break
            penalty = 0.0 if halving == PENALTY_HALVINGS else penalty / 2
            q, greedy = _policy_of(model, kind, gamma, penalty, tie_tol)
    approved = q >= q.max(axis=1, keepdims=True) - tie_tol
    terminal = model.terminal_mask()
    relevant = np.flatnonzero(reachable_mask(model) & ~terminal).astype(np.int64)
    for array in (q, approved, greedy, relevant, terminal):
        array.setflags(write=False)
    return TeacherPolicy(
        kind=kind,
        q=q,
        approved=approved,
        greedy=greedy,
        path=_greedy_path(model, greedy, terminal),
        relevant_states=relevant,
        terminal=terminal,
    )


class OracleTeacher:
    """Labels (state, action) pairs by a teacher policy, answering with probability L_T and
    labelling correctly with probability C_T."""

    def __init__(
        self,
        policy: TeacherPolicy,
        consistency: float,
        likelihood: float,
        rng: np.random.Generator,
    ) -> None:
        if not 0.0 <= consistency <= 1.0:
            raise ValueError(f"consistency C_T must be in [0, 1], got {consistency}")
        if not 0.0 <= likelihood <= 1.0:
            raise ValueError(f"likelihood L_T must be in [0, 1], got {likelihood}")
        self.policy = policy
        self.consistency = float(consistency)
        self.likelihood = float(likelihood)
        self.rng = rng

    def label(self, state: int, action: int) -> int | None:
        """+1 (approve) or -1, possibly flipped; None when the teacher does not answer."""
        approved = self.policy.is_approved(state, action)
        if self.rng.random() >= self.likelihood:
            return None
        correct = 1 if approved else -1
        return correct if self.rng.random() < self.consistency else -correct


def policy_return(
    model: TabularModel, greedy: np.ndarray, horizon: int = 200, gamma: float = 1.0
) -> float:
    """Expected (by default undiscounted) return of a deterministic policy over `horizon`
    steps, averaged over the start states: the yardstick a learner's returns are normalised by."""
    greedy = np.asarray(greedy, dtype=np.int64)
    if greedy.shape != (model.n_states,):
        raise ValueError(f"the policy needs one action per state ({model.n_states})")
    on_policy = model.action == greedy[model.state]
    s, p = model.state[on_policy], model.prob[on_policy]
    s2, r = model.next_state[on_policy], model.reward[on_policy]
    cont = ~model.terminated[on_policy]
    value: np.ndarray = np.zeros(model.n_states)
    for _ in range(horizon):
        value = np.bincount(s, weights=p * (r + gamma * value[s2] * cont), minlength=model.n_states)
    return float(np.mean(value[model.start_states]))


def random_policy_return(model: TabularModel, horizon: int = 200, gamma: float = 1.0) -> float:
    """Expected return of the uniformly random policy over `horizon` steps, averaged over the
    start states: normalised return 0."""
    s, s2, r = model.state, model.next_state, model.reward
    weight = model.prob / model.n_actions
    cont = ~model.terminated
    value: np.ndarray = np.zeros(model.n_states)
    for _ in range(horizon):
        value = np.bincount(
            s, weights=weight * (r + gamma * value[s2] * cont), minlength=model.n_states
        )
    return float(np.mean(value[model.start_states]))
