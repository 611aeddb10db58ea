"""The Active AMPS helpers and the AMPS action choice: the rest of the learner's core.

No Zenoh. The rule that uses them is `ActiveAmps` in conditions.py; in short, at every step:

1. If at least t actions have passed since the last request and the feedback model φ is unsure
   (κ(s, a) < c for some a) in the state the robot is in, request the teacher's attention there
   for n questions: about the action its policy picks and, when the teacher disapproves, about
   its next choice in the same state (`ask_about = "until_approved"`, the default; `"policy"`
   asks once per state, `"least_confident"` about the least confident action); one the teacher
   disapproves of is not taken. With `learner.request_at = "least_confident"` the robot instead
   walks, on a transition model learned from experience, to the known state where φ is least
   sure and asks there (the paper's planner; measured worse: it walks into hazards and, where
   moves slip, away from the goal).
   After a failure (a hazard, or an episode that ran out of time) the next request asks first
   about what it points at, without taking it again (`ask_after_failure`, the default): the
   action that led into the hazard; after a loop, the approved actions it kept repeating and the
   action Q rates best where the labels hold it bad.
2. After a request t moves: with the adaptive schedule (the default) it grows by t_growth when φ
   had predicted (a share `t_agreement` of) the teacher's labels of the request and shrinks back
   towards t_start when it had not, so a robot asks less as its model of the teacher proves
   right; the increasing schedule grows it after every request.
3. Otherwise act as AMPS does without the teacher (`away_rule = "approved"`, the default): by
   policy shaping, kept to approved actions where the state has any; where φ is confident
   (κ ≥ c), its label stands in for the teacher's.

The paper's Algorithm 1 reads ``if min(confidence) > c then ask``: reversed. Its text (and this
code) asks when some (s, a) is *below* c, and stops asking once φ is confident everywhere.

"Known states" (for the walk) are the states the robot has acted in. Listing every state instead
would include walls and terminal cells that no action reaches, and the planner would chase them.
"""

from __future__ import annotations

import math
from collections import defaultdict, deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from schemas.study import TSchedule
from services.learner.core import (
    LEARNER_DEFAULTS,
    FloatArray,
    PolicyShapingAgent,
    feedback_log_weights,
    log_sigmoid_scalar,
    logit,
    sample_index,
    shaped_log_scores,
    softmax,
)

Schedule = TSchedule


@dataclass
class TimeThreshold:
    """t, the least number of actions between two attention requests, and its schedule."""

    schedule: Schedule = LEARNER_DEFAULTS.t_schedule
    start: int = LEARNER_DEFAULTS.t_start
    growth: float = LEARNER_DEFAULTS.t_growth
    cap: int = LEARNER_DEFAULTS.t_cap
    agreement: float = LEARNER_DEFAULTS.t_agreement
    t: int = field(init=False)

    def __post_init__(self) -> None:
        if self.start < 1 or self.cap < 1 or self.growth < 1:
            raise ValueError("t starts at 1 or more, grows by a factor of 1 or more, caps at 1+")
        if not 0 <= self.agreement <= 1:
            raise ValueError("the agreement that grows t is a share, between 0 and 1")
        self.t = self.start

    def increase(self) -> None:
        """t ← min(cap, ceil(t · growth)), at least one more (constant: t stays)."""
        if self.schedule != "constant":
            self.t = min(self.cap, max(self.t + 1, math.ceil(self.t * self.growth)))

    def after_request(self, share_right: float) -> None:
        """After each request: constant stays; increasing grows; adaptive grows when the
        feedback model had predicted at least `agreement` of the teacher's labels of the request
        (`share_right`; 1.0 when there were none) and shrinks back towards the start otherwise."""
        if self.schedule == "adaptive" and share_right < self.agreement:
            self.t = max(self.start, math.floor(self.t / self.growth))
        else:
            self.increase()


def predicted_right(predicted: int, label: int, net_before: int, judged_on: str) -> bool:
    """Whether φ's prediction (±1) of a pair counts as right for the adaptive t: against the
    label (`judged_on = "label"`) or the teacher's net judgement of the pair with it (`"net"`:
    the sum of its labels there; a tie counts as right)."""
    if judged_on == "label":
        return label == predicted
    net = net_before + label
    return net == 0 or (net > 0) == (predicted > 0)


@dataclass
class LearnedModel:
    """Transitions seen so far, counted; plans with the most often seen successor of (s, a),
    and says which actions do nothing (`does_nothing`), from the states' `features`."""

    n_states: int
    n_actions: int
    features: FloatArray | Sequence[Sequence[float]] | None = None
    counts: dict[tuple[int, int], dict[int, int]] = field(default_factory=lambda: defaultdict(dict))
    moved: NDArray[np.int64] = field(init=False, repr=False)
    """Per (s, a): the times it led to another state; `stayed`, the times it left s as it was."""
    stayed: NDArray[np.int64] = field(init=False, repr=False)
    nearest: NDArray[np.int64] = field(init=False, repr=False)
    """Per (s, a): the state nearest to s (by features, the first of equals) where a was taken."""
    nearest_d2: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        shape = (self.n_states, self.n_actions)
        self.moved = np.zeros(shape, dtype=np.int64)
        self.stayed = np.zeros(shape, dtype=np.int64)
        self.nearest = np.full(shape, -1, dtype=np.int64)
        self.nearest_d2 = np.full(shape, np.inf)
        if self.features is not None:
            self.features = np.asarray(self.features, dtype=np.float64)

    def record(self, state: int, action: int, next_state: int, times: int = 1) -> None:
        successors = self.counts[state, action]
        successors[next_state] = successors.get(next_state, 0) + times
        if self.moved.item(state, action) + self.stayed.item(state, action) == 0:
            self._first_taken(state, action)
        if next_state == state:
            self.stayed[state, action] += times
        else:
            self.moved[state, action] += times

    def _first_taken(self, state: int, action: int) -> None:
        """(s, a) taken for the first time: s becomes the nearest such state where it is nearer."""
        if self.features is None:
            d2 = np.full(self.n_states, np.inf)
            d2[state] = 0.0
        else:
            f = np.asarray(self.features)
            d2 = ((f - f[state]) ** 2).sum(axis=1)
        best, best_d2 = self.nearest[:, action], self.nearest_d2[:, action]
        nearer = (d2 < best_d2) | ((d2 == best_d2) & ((best < 0) | (state < best)))
        nearer &= np.isfinite(d2)
        best[nearer] = state
        best_d2[nearer] = d2[nearer]

    def does_nothing(self, state: int) -> set[int]:
        """The actions that the robot's own steps say leave `state` as it is: taken there and
        never led elsewhere; or, never taken there, never led elsewhere in the nearest state (by
        the states' features, the first of equals) where they were taken."""
        taken = (self.moved[state] + self.stayed[state]) > 0
        near = self.nearest[state]
        cols = np.arange(self.n_actions)
        nowhere = np.where(taken, self.moved[state] == 0, near >= 0)
        nowhere &= taken | (self.moved[np.maximum(near, 0), cols] == 0)
        return {int(a) for a in np.flatnonzero(nowhere)}

    def likely_next(self, state: int, action: int) -> int | None:
        successors = self.counts.get((state, action))
        if not successors:
            return None
        return max(successors.items(), key=lambda item: (item[1], -item[0]))[0]

    def path(self, start: int, goal: int) -> list[int] | None:
        """Shortest action sequence from `start` to `goal` over the likely successors
        (breadth first); [] when already there, None when the goal cannot be reached."""
        if start == goal:
            return []
        edges: dict[int, list[tuple[int, int]]] = defaultdict(list)
        for s, a in self.counts:
            nxt = self.likely_next(s, a)
            if nxt is not None and nxt != s:
                edges[s].append((a, nxt))
        parent: dict[int, tuple[int, int]] = {}
        frontier = deque([start])
        seen = {start}
        while frontier:
            s = frontier.popleft()
            for a, nxt in sorted(edges[s]):
                if nxt in seen:
                    continue
                seen.add(nxt)
                parent[nxt] = (s, a)
                if nxt == goal:
                    actions = []
                    while nxt != start:
                        prev, act = parent[nxt]
                        actions.append(act)
                        nxt = prev
                    return actions[::-1]
                frontier.append(nxt)
        return None


@dataclass
class FeedbackBelief:
    """The latest predictions of the feedback model: p = P(positive) and κ per (s, a)."""

    n_states: int
    n_actions: int
    p: FloatArray = field(init=False)
    kappa: FloatArray = field(init=False)
    seq: int = -1

    def __post_init__(self) -> None:
        self.p = np.full((self.n_states, self.n_actions), 0.5)
        self.kappa = np.zeros((self.n_states, self.n_actions))

    def update(self, p: FloatArray, kappa: FloatArray, seq: int) -> None:
        """Take newer predictions (an older or misshapen set is refused with ValueError)."""
        p, kappa = np.asarray(p, dtype=np.float64), np.asarray(kappa, dtype=np.float64)
        shape = (self.n_states, self.n_actions)
        if p.shape != shape or kappa.shape != shape:
            raise ValueError(f"predictions of shape {p.shape}/{kappa.shape}, expected {shape}")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(kappa))):
            raise ValueError("predictions with NaN or infinite values")
        if seq <= self.seq:
            return
        self.p, self.kappa, self.seq = np.clip(p, 0, 1), np.clip(kappa, 0, 1), seq

    def least_confident(self, known: NDArray[np.int64]) -> tuple[int, float]:
        """The known state with the lowest confidence over its actions, and that confidence."""
        if len(known) == 0:
            raise ValueError("no known states yet")
        rows = self.kappa.take(known, axis=0)
        # The first lowest entry in row order lies in the first row of lowest minimum.
        j = int(rows.argmin())
        return int(known[j // rows.shape[1]]), rows.item(j)

    def least_confident_action(self, state: int) -> int:
        row = self.kappa[state].tolist()
        return row.index(min(row))

    def unsure_somewhere(self, known: NDArray[np.int64], c: float) -> bool:
        """Whether some known (s, a) has κ < c."""
        return len(known) > 0 and bool(self.kappa.take(known, axis=0).min() < c)

    def model_label(self, state: int, action: int, c: float) -> int | None:
        """φ's label for (s, a) where it is confident (κ ≥ c), else None."""
        kappa = self.kappa.item(state, action)
        if kappa < c or kappa <= 0:
            return None
        return 1 if self.p.item(state, action) >= 0.5 else -1


def amps_probs(
    q_row: FloatArray,
    delta_row: FloatArray,
    judged_row: NDArray[np.int64],
    attending: bool,
    tau: float,
    consistency: float,
    unjudged_bonus: float = 2.0,
) -> FloatArray:
    """AMPS's action distribution (Faulkner et al., IROS 2018), on top of policy shaping.

    With the teacher's attention, actions the teacher has not judged in this state are
    `unjudged_bonus` times more likely (explore where a label can be had). Without it, the robot
    keeps to the actions the teacher approved (Δ > 0) where there are any. `amps_act` samples
    it faster.
    """
    scores = shaped_log_scores(q_row, delta_row, tau, consistency)
    if attending:
        scores = scores + np.where(judged_row == 0, math.log(unjudged_bonus), 0.0)
    else:
        approved = np.asarray(delta_row) > 0
        if approved.any():
            scores = np.where(approved, scores, -np.inf)
    return softmax(scores)


def amps_weights(
    agent: PolicyShapingAgent,
    state: int,
    judged_row: NDArray[np.int64] | Sequence[int],
    attending: bool,
    unjudged_bonus: float = 2.0,
) -> list[float]:
    """amps_probs(agent.q[state], agent.delta[state], judged_row, attending, agent.tau,
    agent.consistency, unjudged_bonus) up to a constant (the largest is 1), in pure Python."""
    scores = agent.log_scores(state)  # checks the state and the parameters
    if agent.form != "per_action":  # amps_probs shapes in the per_action form, whatever the agent's
        lc = logit(agent.consistency)
        rows = zip(agent.q[state].tolist(), agent.delta[state].tolist(), strict=True)
        scores = [x / agent.tau + log_sigmoid_scalar(d * lc) for x, d in rows]
    if attending:
        bonus = math.log(unjudged_bonus)
        judged = judged_row.tolist() if isinstance(judged_row, np.ndarray) else judged_row
        scores = [x + bonus if j == 0 else x for x, j in zip(scores, judged, strict=True)]
    else:
        delta = agent.delta[state].tolist()
        if any(d > 0 for d in delta):
            scores = [x if d > 0 else -math.inf for x, d in zip(scores, delta, strict=True)]
    m = max(scores)
    exp = math.exp
    return [exp(x - m) for x in scores]


def approved_greedy_policy(agent: PolicyShapingAgent) -> list[int]:
    """The most probable action of AMPS's rule without the teacher's attention, in every state:
    the greedy shaped action (per-action form) among the approved actions (Δ > 0) where a state
    has any, else among all."""
    scores = agent.q / agent.tau + feedback_log_weights(
        agent.delta, agent.consistency, "per_action"
    )
    approved = agent.delta > 0
    kept = np.where(approved.any(axis=1, keepdims=True) & ~approved, -np.inf, scores)
    return [int(a) for a in np.argmax(kept, axis=1)]


def amps_act(
    agent: PolicyShapingAgent,
    state: int,
    judged_row: NDArray[np.int64] | Sequence[int],
    attending: bool,
    unjudged_bonus: float = 2.0,
) -> int:
    """An action drawn from `amps_weights` by inverse CDF on one uniform draw of agent.rng."""
    w = amps_weights(agent, state, judged_row, attending, unjudged_bonus)
    return sample_index(w, agent.rng.random())
