"""The decision core: one class per learning condition, registered by name.

A condition decides, at every step of a robot (`services/learner/robot.py`), which action to
take, whether to ask the teacher about it, when to request the teacher's attention and about
what, and whether the feedback model's confident labels stand in for the teacher's. It reads the
robot's state (Q and Δ in `robot.agent`, the model's beliefs in `robot.belief`, the judged pairs,
the transitions seen, the time threshold) and acts through `robot.take`, `robot.ask` and
`robot.request_attention`; it knows nothing of the bus.

A new condition is a subclass of `Condition` with a `name`, its traits (`uses_teacher`,
`uses_model`, `scheduled`) and a docstring, decorated with `@register`: study files accept it by
that name, and both engines run it. The paper's conditions (its section IV) are below.

The paper's Algorithm 1 reads ``if min(confidence) > c then ask``: reversed. Its text (and this
code) asks when some (s, a) is *below* c, and stops asking once φ is confident everywhere.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from services.learner.active import (
    amps_act,
    amps_weights,
    approved_greedy_policy,
    predicted_right,
)
from services.learner.core import sample_index

if TYPE_CHECKING:
    from services.learner.robot import Robot, Transition

RANDOM_REQUEST_RATE = 0.1
"""random_requests: once t actions have passed, the chance per action of a request."""


class Condition:
    """A learning condition's rule. The base acts by policy shaping and never asks."""

    name: ClassVar[str] = ""
    uses_teacher: ClassVar[bool] = False
    """Whether the robot talks to a teacher (queries, attention requests)."""
    uses_model: ClassVar[bool] = False
    """Whether the robot uses the feedback model φ (its features, values and predictions)."""
    scheduled: ClassVar[bool] = False
    """Whether the teacher decides when to attend (an oracle's present/away schedule applies)."""

    def __init__(self, robot: Robot) -> None:
        self.robot = robot

    def start_episode(self) -> None:
        """Called before each episode."""

    def choose(self, state: int) -> int:
        """The action by the condition's own rule (no planning)."""
        return self.robot.agent.act(state)

    def queries_every_action(self) -> bool:
        """Whether this step's action is put to the teacher."""
        return False

    def weights(self, state: int) -> list[float]:
        """The condition's action weights in `state` (up to a constant), as `choose` samples."""
        return self.robot.agent.weights(state)

    def acting_policy(self) -> list[int]:
        """The most probable action of the rule the robot acts by on its own, in every state
        (the first of equals, as the greedy policy)."""
        return self.robot.agent.greedy_policy().tolist()

    def choose_other(self, state: int, excluded: set[int]) -> int:
        """An action by the condition's rule among those not in `excluded`."""
        w = [0.0 if a in excluded else x for a, x in enumerate(self.weights(state))]
        if not any(w):  # the rule gives the rest no weight: any of them alike
            w = [0.0 if a in excluded else 1.0 for a in range(len(w))]
        return sample_index(w, self.robot.agent.rng.random())

    def step(self, episode: int, state: int, fresh: bool) -> Transition | None:
        """One decision; None ends the episode."""
        return self.robot.take(
            episode, state, self.choose(state), query=self.queries_every_action()
        )

    def attention_block(
        self,
        episode: int,
        state: int,
        confidence: float,
        first: int | None = None,
        skip_confident: bool = False,
        recall: Sequence[tuple[int, int]] = (),
        here: bool = True,
    ) -> Transition | None:
        """Request attention here; once granted, n questions (see `LearnerParams.ask_about`):
        the first about `first` when given. With `skip_confident`, a later step whose action
        the model is sure of (κ ≥ c) is taken without a question (still one of the n). With
        `recall`, (state, action) pairs taken before, it first asks about them (up to n more
        questions), without taking them again. With `here` false it asks nothing about where it
        is: every question goes elsewhere (`ask_elsewhere`), and it takes no step (None)."""
        robot = self.robot
        request_id = robot.request_attention(confidence)
        if request_id is None:
            return None
        out = None
        right = answered = 0
        ask_about = robot.params.ask_about
        c = robot.params.confidence_threshold
        asked = 0
        disapproved_here: set[int] = set()
        follows_net = robot.params.request_follows == "net"

        def put(at: int, action: int, recalled: bool = False) -> int | None:
            """Ask about (at, action); the label, counted against the model's prediction."""
            nonlocal right, answered, asked
            predicted = 1 if robot.belief.p.item(at, action) >= 0.5 else -1
            net_before = robot.taught.item(at, action)
            label = robot.ask(at, action, episode, robot.stats.steps, request_id, recalled)
            asked += 1
            if label is not None and label.label is not None:
                answered += 1
                judged_on = robot.params.t_judged_on
                right += predicted_right(predicted, label.label, net_before, judged_on)
            robot.apply_labels()
            return None if label is None else label.label

        try:
            for at, action in recall[: robot.params.n_states]:
                put(at, action, recalled=True)
            asked = 0  # the request's n questions about where the robot is follow
            asked_here = 0
            while here and asked < robot.params.n_states:
                # The robot asks about the action it is about to take (or the one its model is
                # least sure of); an action the teacher disapproves of is not carried out: the
                # robot acts by its rule instead, with the new label counted (until_approved: asks
                # about that choice too, in the same state, while questions are left).
                if ask_about == "least_confident":
                    action = robot.belief.least_confident_action(state)
                elif disapproved_here:
                    action = self.next_to_ask(state, disapproved_here)
                elif first is not None:
                    action, first = first, None
                else:
                    action = self.choose(state)
                noops = self.does_nothing(state)
                if action in noops and len(disapproved_here | noops) < robot.env.n_actions:
                    disapproved_here |= noops  # as if disapproved: asked about last, not taken
                    action = self.next_to_ask(state, disapproved_here)
                skip = asked > 0 and (skip_confident or robot.params.block_questions == "unsure")
                if skip and robot.confidence(state, action) >= c:
                    asked += 1
                    out = robot.take(episode, state, action, query=False, request_id=request_id)
                    state = out.state
                    if out.terminated or out.truncated:
                        break
                    continue
                judged_before = robot.judged.item(state, action)
                label = put(state, action)
                asked_here += 1
                # request_follows = net: where the teacher's earlier labels outweigh this one (it is
                # counted, and Δ's sign disagrees with it), the robot acts on the net judgement
                overruled = (
                    follows_net
                    and label is not None
                    and robot.judged.item(state, action) > judged_before
                    and (label > 0) != (robot.agent.delta.item(state, action) > 0)
                )
                disapproved = label == -1 and not overruled
                if disapproved and ask_about == "until_approved" and asked < robot.params.n_states:
                    disapproved_here.add(action)
                    if len(disapproved_here) < robot.env.n_actions:
                        continue
                refused = (label == -1) != overruled  # not carried out: the rule acts instead
                disapproved_here.clear()
                if refused:
                    action = self.choose(state)
                out = robot.take(episode, state, action, query=False, request_id=request_id)
                state = out.state
                if out.terminated or out.truncated:
                    break
            if robot.params.ask_elsewhere != "never" and self.uses_model:
                for _ in range(robot.params.n_states - asked_here):
                    pair = self.elsewhere_question(state)
                    if pair is None:
                        break
                    put(*pair, recalled=True)
        except BaseException:  # a lost environment (or Ctrl-C) ends the request too
            robot.release(request_id, "cancelled")
            raise
        robot.release(request_id, "done")
        share_right = right / answered if answered else 1.0
        robot.threshold.after_request(share_right)
        self.after_block(share_right)
        return out

    def elsewhere_question(self, here: int) -> tuple[int, int] | None:
        """The pair a spare question asks about (`ask_elsewhere`), in a decision state other
        than `here`, by rank, least sure first within a rank; None when nothing is left:

        0. a state where the teacher approves nothing (open: what to do there is unknown, and
           the model's guess enters the policy only where the robot goes): the model's likeliest
           approved action of those not judged, however sure the model is; with
           ask_open_elsewhere = while_coverable, only while the open states number no more than
           the teacher's labels counted so far; where the teacher has disapproved every action
           (`ask_again_if_all_disapproved`), the least disapproved again, the likeliest first;
        1. a state where the teacher approves another action than the greedy one, which it has
           not judged: the greedy action, where the model is unsure of it (κ < c);
        2. (spare_and_audits) a state whose greedy action has a single label, an approval, that
           the model (its neighbours outvoting it) holds bad: that action again (a stray label
           is likelier there; one label in ten is wrong with C_T = 0.9)."""
        robot = self.robot
        states = robot.env.decision_states
        if not states:
            return None
        c = robot.params.confidence_threshold
        greedy = robot.agent.greedy_policy()
        taught, judged, p = robot.taught, robot.judged, robot.belief.p
        strays = robot.params.ask_elsewhere == "spare_and_audits"
        open_states = taught.max(axis=1) <= 0
        ask_open = robot.params.ask_open_elsewhere == "always" or int(
            open_states[states].sum()
        ) <= int(judged.sum())
        again = robot.params.ask_again_if_all_disapproved
        best: tuple[int, float, int, int] | None = None
        for s in states:
            if s == here:
                continue
            g = int(greedy[s])
            if open_states[s]:
                if not ask_open:
                    continue
                skip = self.does_nothing(s) - {g}
                askable = [b for b in range(robot.env.n_actions) if b not in skip]
                unjudged = [b for b in askable if not taught.item(s, b)]
                if unjudged:
                    rank, a = 0, max(unjudged, key=lambda b: (p.item(s, b), -b))
                elif askable and again:
                    # every action disapproved: a teacher approves some action in every state,
                    # so one of these labels is likely wrong
                    rank, a = 0, max(askable, key=lambda b: (taught.item(s, b), p.item(s, b), -b))
                else:
                    continue
            elif taught.item(s, g) == 0:
                rank, a = 1, g
            elif strays and taught.item(s, g) > 0 and judged.item(s, g) == 1 and p.item(s, g) < 0.5:
                rank, a = 2, g
            else:
                continue
            sure = robot.confidence(s, a)
            if rank == 1 and sure >= c:
                continue
            if best is None or (rank, sure) < best[:2]:
                best = (rank, sure, s, a)
        return None if best is None else (best[2], best[3])

    def does_nothing(self, state: int) -> set[int]:
        """The actions not asked about in `state`: those the robot's own steps say do nothing
        there (`ask_noops = false`), and those its environment declares do nothing
        (`declared_noops = "skip"`); none for a condition without a model of the teacher."""
        robot = self.robot
        if not self.uses_model:
            return set()
        noops = set() if robot.params.ask_noops else robot.model.does_nothing(state)
        if robot.params.declared_noops == "skip":
            noops |= robot.declared_noops.get(state, set())
        return noops

    def next_to_ask(self, state: int, disapproved: set[int]) -> int:
        """After a disapproval in `state`, the action asked about next (`ask_next`): the one
        the model thinks the teacher most likely approves (the first of equals), or the rule's
        next choice."""
        robot = self.robot
        if robot.params.ask_next == "model" and self.uses_model:
            row = robot.belief.p[state].tolist()
            rest = [a for a in range(len(row)) if a not in disapproved]
            return max(rest, key=lambda a: (row[a], -a))
        return self.choose_other(state, disapproved)

    def after_block(self, share_right: float) -> None:
        """Called after an attention block, with the share of its teacher labels the model had
        predicted (1.0 when there were none)."""

    def checkpoint_state(self) -> dict[str, Any]:
        """What the condition keeps between steps, for a robot's checkpoint (JSON)."""
        return {}

    def restore_state(self, state: dict[str, Any]) -> None:
        """Take back what `checkpoint_state` gave."""


REGISTRY: dict[str, type[Condition]] = {}
"""Every condition by name."""


def register(cls: type[Condition]) -> type[Condition]:
    """Make a condition known by its name (to study files and both engines)."""
    if not cls.name or cls.name in REGISTRY:
        raise ValueError(f"a condition needs a name of its own, not {cls.name!r}")
    REGISTRY[cls.name] = cls
    return cls


def condition_class(name: str) -> type[Condition]:
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(
            f"unknown condition {name!r}; known: {', '.join(sorted(REGISTRY))}"
        ) from None


def describe(name: str) -> str:
    """The first paragraph of a condition's docstring."""
    doc = condition_class(name).__doc__ or ""
    return " ".join(doc.strip().split("\n\n")[0].split())


@register
class QLearning(Condition):
    """Never any attention: Q-learning with Boltzmann exploration alone."""

    name = "q_learning"


@register
class PolicyShaping(Condition):
    """The teacher judges every action (always attends)."""

    name = "policy_shaping"
    uses_teacher = True

    def queries_every_action(self) -> bool:
        return self.robot.teacher_present()


@register
class Amps(Condition):
    """The teacher decides when to attend (its attention schedule); with attention the robot
    explores actions the teacher has not judged, without it keeps to approved ones."""

    name = "amps"
    uses_teacher = True
    scheduled = True

    def choose(self, state: int) -> int:
        robot = self.robot
        attending = robot.attending and robot.teacher_present()
        bonus = robot.params.amps_unjudged_bonus
        return amps_act(robot.agent, state, robot.judged[state], attending, bonus)

    def acting_policy(self) -> list[int]:
        return approved_greedy_policy(self.robot.agent)

    def queries_every_action(self) -> bool:
        return self.robot.teacher_present()


@register
class ActiveAmps(Condition):
    """The robot asks for attention where its feedback model is unsure, at least t actions
    apart (in the state it is in, or, with request_at = least_confident, after walking to the
    least confident state on a model of transitions it learned); where the model is confident
    its label stands in for the teacher's.

    "Known states" are the states the robot has acted in. Listing every state instead would
    include walls and terminal cells that no action reaches, and the planner would chase them.
    """

    name = "active_amps"
    uses_teacher = True
    uses_model = True

    def __init__(self, robot: Robot) -> None:
        super().__init__(robot)
        self.plan: tuple[int, list[int]] | None = None
        self.unreachable: set[int] = set()
        self.audit_every = robot.params.t_cap
        """Actions without a request after which the robot asks however sure (unsure_of =
        choice): doubled, up to audit_cap, by each audit the model got right."""
        self.auditing = False
        self.recall: list[tuple[int, int]] = []
        """The pairs a failure points at, asked about at the next request (ask_after_failure)."""

    def start_episode(self) -> None:
        self.plan = None

    def choose(self, state: int) -> int:
        robot = self.robot
        if robot.params.away_rule == "approved":
            bonus = robot.params.amps_unjudged_bonus
            return amps_act(robot.agent, state, robot.judged[state], False, bonus)
        return robot.agent.act(state)

    def weights(self, state: int) -> list[float]:
        robot = self.robot
        if robot.params.away_rule == "approved":
            bonus = robot.params.amps_unjudged_bonus
            return amps_weights(robot.agent, state, robot.judged[state], False, bonus)
        return robot.agent.weights(state)

    def acting_policy(self) -> list[int]:
        if self.robot.params.away_rule == "approved":
            return approved_greedy_policy(self.robot.agent)
        return super().acting_policy()

    def after_block(self, share_right: float) -> None:
        self.unreachable.clear()
        if self.auditing:
            self.auditing = False
            p = self.robot.params
            if share_right >= p.t_agreement:
                self.audit_every = max(p.t_cap, min(p.audit_cap, 2 * self.audit_every))
            else:
                self.audit_every = p.t_cap

    def checkpoint_state(self) -> dict[str, Any]:
        strikes = [[s, a, judged, n] for (s, a), (judged, n) in self.robot.strikes.items()]
        return {"audit_every": self.audit_every, "recall": self.recall, "strikes": strikes}

    def restore_state(self, state: dict[str, Any]) -> None:
        self.audit_every = int(state.get("audit_every", self.robot.params.t_cap))
        self.recall = [(int(s), int(a)) for s, a in state.get("recall") or []]
        self.robot.strikes = {
            (int(s), int(a)): (int(j), int(n)) for s, a, j, n in state.get("strikes") or []
        }

    def step(self, episode: int, state: int, fresh: bool) -> Transition | None:
        out = self._decide(episode, state, fresh)
        if out is None:
            return out
        robot = self.robot
        if out.hazard and robot.params.audit_on_hazard:
            self.audit_every = robot.params.t_cap
        if out.hazard and robot.params.labels_settle:
            robot.strike(*robot.last_pair)  # a fall counts as a label against the move
        if robot.params.ask_after_failure and (out.hazard or out.truncated):
            self.recall = self.failure_pairs(out.hazard)
        return out

    def failure_pairs(self, hazard: bool) -> list[tuple[int, int]]:
        """What a failure points at, up to n pairs. After a hazard, the action that led into
        it, unless the teacher approved it and the hazard is not where it most often led (a good
        move that slipped); if the robot held it bad already (Δ < 0) and had no approved action
        there, instead the action the model thinks the teacher most likely approves. After an
        episode that ran out of time: in the state it repeated most, the action its own
        experience rates best (the greedy action of Q) where the labels hold it bad (Δ < 0:
        experience and labels disagree), then the approved pairs (Δ > 0) it repeated (taken at
        least twice, most often first: a loop the approved actions keep it in)."""
        robot = self.robot
        delta = robot.agent.delta
        if hazard:
            s, a = robot.last_pair
            slipped = robot.model.likely_next(s, a) != robot.last_next
            if delta.item(s, a) >= 0:
                return [] if slipped and robot.taught.item(s, a) > 0 else [(s, a)]
            if (delta[s] > 0).any():
                return []
            # Held bad, and taken for want of an approved action there: ask what to do instead,
            # the action the model thinks the teacher most likely approves.
            p = robot.belief.p[s].tolist()
            return [(s, max((b for b in range(len(p)) if b != a), key=lambda b: (p[b], -b)))]
        repeated = [pair for pair, times in robot.episode_pairs.most_common() if times >= 2]
        if not repeated:
            return []
        s, a = repeated[0]
        best = int(robot.agent.q[s].argmax())
        pairs = [(s, best)] if best != a and delta.item(s, best) < 0 else []
        pairs += [pair for pair in repeated if delta.item(*pair) > 0]
        if robot.params.labels_settle:
            # The loop counts as one label against each of its pairs (`Robot.strike`); one the
            # teacher's labels settle even so is not asked about yet (on slippery tasks, a safe
            # move repeated as it slips).
            c = robot.params.confidence_threshold
            for pair in pairs:
                robot.strike(*pair)
            pairs = [pair for pair in pairs if robot.settled(*pair) < c]
        return pairs[: robot.params.n_states]

    def audit_elsewhere(self, episode: int, state: int) -> None:
        """An audit due where the teacher's labels settle the robot's choice: its n questions
        go to states elsewhere (`elsewhere_question`), without acting. Spaced as audits, the
        spacing doubled by each one granted (up to audit_cap), however the model did: once the
        robot stops asking where it goes, the teacher's spare time still teaches the states it
        does not go to, ever more rarely."""
        robot = self.robot
        pair = self.elsewhere_question(state)
        if pair is None:
            return
        self.auditing = False
        queries = robot.stats.queries
        self.attention_block(episode, state, robot.confidence(*pair), here=False)
        if robot.stats.queries > queries:
            p = robot.params
            self.audit_every = max(p.t_cap, min(p.audit_cap, 2 * self.audit_every))

    def _decide(self, episode: int, state: int, fresh: bool) -> Transition | None:
        robot = self.robot
        belief = robot.belief
        c = robot.params.confidence_threshold
        if self.recall and robot.since_request >= robot.threshold.t:
            recalled, self.recall = self.recall, []
            self.auditing = False
            queries = robot.stats.queries
            out = self.attention_block(
                episode,
                state,
                min(belief.kappa.item(*pair) for pair in recalled),
                first=None if robot.params.unsure_of == "state" else self.choose(state),
                skip_confident=robot.params.unsure_of == "choice",
                recall=recalled,
            )
            if robot.stats.queries == queries:  # not granted: asked at the next request
                self.recall = recalled
            if out is not None:
                return out
        if robot.params.request_at == "here":
            if robot.params.unsure_of == "choice" and robot.params.ask_about != "least_confident":
                action = self.choose(state)
                if robot.since_request >= robot.threshold.t:
                    confidence = robot.confidence(state, action)
                    # Sure of it: still asked once audit_every actions have passed without a
                    # request, so that a confidently wrong model (a stray label) is found out.
                    self.auditing = confidence >= c
                    spaced = robot.since_request >= self.audit_every
                    due = spaced and not (
                        robot.params.labels_settle and robot.settled(state, action) >= c
                    )  # an audit checks φ, not what the teacher's labels settled
                    if not self.auditing or due:
                        out = self.attention_block(
                            episode, state, confidence, first=action, skip_confident=True
                        )
                        if out is not None:
                            return out
                    elif spaced and robot.params.ask_elsewhere == "spare_and_audits":
                        self.audit_elsewhere(episode, state)
                return robot.take(episode, state, action, query=False)
            if robot.since_request >= robot.threshold.t:
                confidence = float(belief.kappa[state].min())
                if confidence < c:
                    out = self.attention_block(episode, state, confidence)
                    if out is not None:
                        return out
            return robot.take(episode, state, self.choose(state), query=False)
        if self.plan is None and robot.since_request >= robot.threshold.t:
            known = np.array(sorted(robot.known - self.unreachable | {state}), dtype=np.int64)
            if belief.unsure_somewhere(known, c):
                target, _ = belief.least_confident(known)
                path = robot.model.path(state, target)
                if path is not None:
                    self.plan = (target, path)
                elif fresh:
                    self.unreachable.add(target)
                else:
                    return None
        if self.plan is not None:
            target, path = self.plan
            if state == target or not path:
                self.plan = None
                confidence = float(belief.kappa[state].min())
                out = self.attention_block(episode, state, confidence)
                if out is not None:
                    return out
                return robot.take(episode, state, self.choose(state), query=False)
            action = path.pop(0)
            expected = robot.model.likely_next(state, action)
            out = robot.take(episode, state, action, query=False)
            if out.state != expected:
                self.plan = None
            return out
        return robot.take(episode, state, self.choose(state), query=False)


@register
class ActiveAmpsNoRequests(Condition):
    """No requests and no planning; while the teacher happens to attend (its schedule), the
    robot takes its least confident action."""

    name = "active_amps_no_requests"
    uses_teacher = True
    uses_model = True
    scheduled = True

    def choose(self, state: int) -> int:
        robot = self.robot
        if robot.attending and robot.teacher_present():
            return robot.belief.least_confident_action(state)
        return robot.agent.act(state)

    def queries_every_action(self) -> bool:
        return self.robot.teacher_present()


@register
class RandomRequests(Condition):
    """Requests at random times at least t actions apart, without planning."""

    name = "random_requests"
    uses_teacher = True
    uses_model = True

    def step(self, episode: int, state: int, fresh: bool) -> Transition | None:
        robot = self.robot
        due = robot.since_request >= robot.threshold.t
        if due and robot.rng.random() < RANDOM_REQUEST_RATE:
            out = self.attention_block(episode, state, float(robot.belief.kappa[state].min()))
            if out is not None:
                return out
        return robot.take(episode, state, self.choose(state), query=False)
