"""One robot's learning loop, with no bus: the condition decides, ports carry the messages.

`Robot` holds what a robot learns and counts (Q and Δ in the agent, the judged pairs, the feedback
model's beliefs, the transitions seen, the time threshold, the clock) and runs episodes. What it
says to and hears from the world goes through four ports:

- `EnvPort`: reset and step its environment;
- `TeacherPort`: send feedback queries (labels come back into the robot's `LabelInbox`), request
  and release the teacher's attention;
- `ModelPort`: send the feature table and value snapshots to the feedback model, and take its
  predictions;
- `EventPort`: step events and episode summaries, for the study's record.

The service (`services/learner/service.py`) implements the ports over Zenoh; the in-process
engine (`amps/inprocess.py`) with direct calls to the same cores. Which action to take, when to
ask and what is the condition's rule (`services/learner/conditions.py`).

**Repeatable mode** (`RobotRun.repeatable`, set for oracle studies, whose time is counted in the
robot's actions): the robot waits for every label it asked for and, before each decision, for
the feedback model's predictions made from exactly the labels it has received and the value
snapshot it last sent. So the same study file and seed give the same episodes whatever the
machine's load. Each wait is bounded (`REPEATABLE_WAIT_S`); a wait that runs out is logged as a
warning, and the robot goes on with what it has (that run may then differ). Outside it (a
person teaching, in wall-clock time) the robot keeps going on the predictions it has.
"""

from __future__ import annotations

import heapq
import logging
import queue
import time
from collections import Counter, OrderedDict, deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple, Protocol

import numpy as np

from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    EnvDescription,
    EpisodeSummary,
    FeatureTable,
    FeedbackLabel,
    FeedbackPredictions,
    FeedbackQuery,
    ReleaseReason,
    RobotClock,
    ValueSnapshot,
)
from schemas.study import RobotRun
from services.learner.active import FeedbackBelief, LearnedModel, TimeThreshold
from services.learner.checkpoint import Checkpoint, CheckpointStore
from services.learner.core import PolicyShapingAgent

if TYPE_CHECKING:
    from services.learner.conditions import Condition

log = logging.getLogger(__name__)

REPEATABLE_WAIT_S = 120.0
"""Repeatable mode: the longest a robot waits for a label, a grant or the model's predictions."""
CLOCK_EVERY = 10
"""A teacher of limited time: the robot tells it its fleet clock every this many actions (and
before each value snapshot), so that the teacher can decide whom it serves at a time once
every robot has passed it."""
RECENT_IDS = 2_000
"""Label and query ids a learner remembers: a label comes twice only within seconds (sent
again after a lost router, or given again to a restarted robot since its last checkpoint)."""


SETTLE_PRIOR = 4.0
"""Repeated labels the assumed consistency counts for in the consistency estimate."""
SETTLE_Z = 1.645
"""The estimate is the one-sided 95% lower bound of the teachers' agreement: a teacher is
trusted to settle a pair only once its labels show it consistent."""
MAX_CONSISTENCY = 0.999
"""The estimate's ceiling: a teacher never wrong so far may still be."""


class Transition(NamedTuple):
    """What one action did."""

    state: int
    reward: float
    terminated: bool
    truncated: bool
    hazard: bool


class EnvLost(Exception):
    """The environment is gone (its simulator restarted or stopped answering)."""


class EnvPort(Protocol):
    def reset(self, seed: int | None) -> int: ...

    def step(self, action: int) -> Transition: ...

    def recover(self, why: Exception) -> None:
        """Wait for a lost environment to come back (raises if it does not)."""


class TeacherPort(Protocol):
    def send_query(self, query: FeedbackQuery) -> None:
        """Send a query; its label arrives in the robot's inbox."""

    def request_attention(
        self, request: AttentionRequest, wait_s: float
    ) -> AttentionGrant | AttentionRelease | None:
        """Ask for the teacher's attention: its grant, or the release that refused it, within
        `wait_s` (None: neither came)."""

    def release(self, release: AttentionRelease) -> None: ...

    def present(self) -> bool:
        """Whether the teacher says it is present."""

    def tick(self, clock: RobotClock) -> None:
        """Say how far the robot's fleet clock has got (a teacher of limited time)."""


class ModelPort(Protocol):
    def send_features(self, table: FeatureTable) -> None: ...

    def send_values(self, snapshot: ValueSnapshot) -> None: ...

    def predictions(self, labels: int, values_seq: int, wait: bool) -> FeedbackPredictions | None:
        """With `wait`, the predictions made from `labels` teacher labels and the snapshot
        `values_seq` (-1: none yet), waited for; without, the latest (None if none new)."""


class EventPort(Protocol):
    def step_event(
        self, episode: int, step: int, clock: int, state: int, action: int, out: Transition
    ) -> None: ...

    def episode(self, summary: EpisodeSummary) -> None: ...


@dataclass
class Ports:
    env: EnvPort
    teacher: TeacherPort | None = None
    model: ModelPort | None = None
    events: EventPort | None = None


class RecentIds:
    """The last `keep` ids added, for `in` tests, in bounded memory."""

    def __init__(self, ids: Iterable[str] = (), keep: int = RECENT_IDS) -> None:
        self._order: deque[str] = deque(maxlen=keep)
        self._ids: set[str] = set()
        for label_id in ids:
            self.add(label_id)

    def __contains__(self, label_id: object) -> bool:
        return label_id in self._ids

    def __iter__(self) -> Iterator[str]:
        return iter(self._order)

    def __len__(self) -> int:
        return len(self._order)

    def add(self, label_id: str) -> None:
        if label_id in self._ids:
            return
        if len(self._order) == self._order.maxlen:
            self._ids.discard(self._order[0])
        self._order.append(label_id)
        self._ids.add(label_id)

    def discard(self, label_id: str) -> None:
        if label_id in self._ids:
            self._ids.discard(label_id)
            self._order.remove(label_id)


class BoundedClock(OrderedDict[str, int]):
    """The robot's clock when each recent query was sent; the oldest go beyond RECENT_IDS."""

    def __setitem__(self, key: str, value: int) -> None:
        super().__setitem__(key, value)
        if len(self) > RECENT_IDS:
            self.popitem(last=False)


@dataclass
class LabelInbox:
    """Labels from the teacher, each counted once, applied when their delay has passed."""

    seen: RecentIds = field(default_factory=RecentIds)
    answered: RecentIds = field(default_factory=RecentIds)
    """Queries answered: one label per query (a second answer is a duplicate)."""
    arrived: queue.Queue[FeedbackLabel] = field(default_factory=queue.Queue)
    due: list[tuple[int, int, FeedbackLabel]] = field(default_factory=list)
    query_clock: BoundedClock = field(default_factory=BoundedClock)
    duplicates: int = 0
    received: int = 0
    """Teacher labels (good or bad, not 'no answer') taken in so far: what the model learns from."""
    on_taken: Callable[[FeedbackLabel], None] | None = None
    """Called with each answer taken in (one per query)."""
    on_refused: Callable[[FeedbackLabel], None] | None = None
    """Called with each label refused as a duplicate."""
    _order: int = 0

    def on_label(self, label: FeedbackLabel, _key: str = "") -> None:
        self.arrived.put(label)

    def _accept(self, label: FeedbackLabel) -> bool:
        if label.label_id in self.seen or (label.query_id and label.query_id in self.answered):
            self.duplicates += 1
            if self.on_refused is not None and label.label_id not in self.seen:
                self.on_refused(label)
            return False
        self.seen.add(label.label_id)
        if label.query_id:
            self.answered.add(label.query_id)
        if self.on_taken is not None:
            self.on_taken(label)
        if label.label is None:
            return True
        self.received += 1
        asked_at = self.query_clock.pop(label.query_id or "", -1)
        due_at = asked_at + label.delay_actions if asked_at >= 0 else -1
        self._order += 1
        heapq.heappush(self.due, (due_at, self._order, label))
        return True

    def wait_for(self, query_id: str, timeout: float) -> FeedbackLabel | None:
        """Take in labels until the one answering `query_id` has come (returned), or `timeout`
        passes (None)."""
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:
                label = self.arrived.get(timeout=remaining)
            except queue.Empty:
                return None
            if self._accept(label) and label.query_id == query_id:
                return label

    def drain(self) -> None:
        """Take in whatever labels have arrived, without waiting."""
        while self.arrived.queue:  # a look without the queue's lock (the common case: none)
            try:
                self._accept(self.arrived.get_nowait())
            except queue.Empty:
                return

    def take_rest(self) -> list[FeedbackLabel]:
        """Take in what has arrived, and hand back every answer not yet applied (the robot is
        done: these are counted nowhere)."""
        self.drain()
        rest = [label for _, _, label in sorted(self.due)]
        self.due.clear()
        return rest

    def pop_due(self, clock: int) -> list[FeedbackLabel]:
        """The labels whose time has come at the robot's clock `clock`."""
        ready = []
        while self.due and self.due[0][0] <= clock:
            ready.append(heapq.heappop(self.due)[2])
        return ready


@dataclass
class EpisodeStats:
    """What one episode counts, for its summary."""

    ret: float = 0.0
    steps: int = 0
    hazards: int = 0
    queries: int = 0
    positive: int = 0
    negative: int = 0
    model_labels: int = 0
    requests: int = 0


class Robot:
    """One robot: its learning state, its episodes, and its condition's rule."""

    def __init__(
        self,
        spec: RobotRun,
        env: EnvDescription,
        ports: Ports,
        inbox: LabelInbox | None = None,
        store: CheckpointStore | None = None,
    ) -> None:
        from services.learner.conditions import condition_class

        self.spec, self.env, self.ports, self.store = spec, env, ports, store
        self.name = spec.robot
        self.params = p = spec.learner
        self.condition_name = spec.condition
        self.agent = PolicyShapingAgent(
            n_states=env.n_states,
            n_actions=env.n_actions,
            alpha=p.alpha,
            gamma=p.gamma,
            tau=p.tau,
            consistency=p.consistency,
            form=p.shaping_form,
            q_init=p.q_init,
            seed=spec.seed,
        )
        self.rng = np.random.default_rng([spec.seed, 1])
        self.inbox = inbox or LabelInbox()
        self.judged = np.zeros((env.n_states, env.n_actions), dtype=np.int64)
        self.taught = np.zeros((env.n_states, env.n_actions), dtype=np.int64)
        """The sum of the teacher's labels per (s, a): its net judgement there."""
        self.labels_counted = 0
        """Teacher labels counted so far (keys the consistency estimate's cache)."""
        self._consistency = (-1, p.consistency)
        self.strikes: dict[tuple[int, int], tuple[int, int]] = {}
        """With labels_settle: per pair, the teacher's labels of it and the failures since."""
        self.declared_noops: dict[int, set[int]] = {}
        """Per state, the actions the environment declares do nothing there (noop_actions)."""
        for state, action in env.noop_actions or []:
            self.declared_noops.setdefault(state, set()).add(action)
        self.team_taken: dict[tuple[int, int], tuple[int, int]] = {}
        """With team_labels: per pair, the teammates' (positive, negative) labels counted."""
        self.belief = FeedbackBelief(env.n_states, env.n_actions)
        self.model = LearnedModel(env.n_states, env.n_actions, env.features)
        self.threshold = TimeThreshold(p.t_schedule, p.t_start, p.t_growth, p.t_cap, p.t_agreement)
        self.known: set[int] = set()
        self.model_delta = np.zeros((env.n_states, env.n_actions))
        """What φ's labels add to Δ(s, a) now (stand_in, everywhere, until_taught), taken out
        when the teacher labels the pair."""
        self.clock = 0
        self.since_request = 0
        self.last_pair = (0, 0)
        """The (state, action) of the last action taken."""
        self.last_next = 0
        """The state it led to."""
        self.episode_pairs: Counter[tuple[int, int]] = Counter()
        """How often each (state, action) was taken in this episode."""
        self.snapshots = spec.start_after_snapshots
        """Value snapshots sent, counted from the team's snapshot a late robot starts at."""
        self.fleet_base: int | None = spec.start_after_actions if spec.fleet_clock else None
        """A teacher of limited time: the fleet's clock less the robot's (its start and its
        waits for the teacher, as the teacher's answers, grants and releases say)."""
        self.attending = True
        self.stats = EpisodeStats()
        self.resumed_since: float | None = None
        self.repeatable = spec.repeatable
        self.wait_s = REPEATABLE_WAIT_S if spec.repeatable else 0.0
        self._belief_basis = (-1, -2)
        self.condition: Condition = condition_class(spec.condition)(self)
        if self.condition.uses_teacher and ports.teacher is None:
            raise ValueError(f"condition {spec.condition} needs a teacher port")
        if self.condition.uses_model:
            if env.features is None:
                raise ValueError(
                    f"condition {spec.condition} needs the environment's states listed with "
                    f"their features; {env.env_id} does not list them"
                )
            if ports.model is None:
                raise ValueError(f"condition {spec.condition} needs a feedback-model port")

    @property
    def uses_teacher(self) -> bool:
        return self.condition.uses_teacher

    @property
    def uses_model(self) -> bool:
        return self.condition.uses_model

    def confidence(self, state: int, action: int) -> float:
        """How sure the robot is of the teacher's judgement of (state, action): φ's κ, or, with
        `labels_settle`, what the teacher's own labels there settle, when that is more."""
        kappa = self.belief.kappa.item(state, action)
        return max(kappa, self.settled(state, action)) if self.params.labels_settle else kappa

    def settled(self, state: int, action: int) -> float:
        """How far the teacher's own labels of (state, action) settle it: |2P − 1|, P the
        posterior that the action is good given their net judgement, under the consistency C,
        with each failure it led to since the teacher last labelled it counted as a label
        against (`strike`). Held bad, a pair settles only where the teacher's labels approve
        some action of the state: until then what to do there instead is still open (a stray
        label against the one right action, with every other held bad, would settle a loop)."""
        taught = self.taught.item(state, action)
        if taught < 0 and not self.taught[state].max() > 0:
            return 0.0
        consistency = self.consistency_estimate()
        odds = consistency / (1.0 - consistency)
        net = max(0, abs(taught) - self.strikes_against(state, action))
        return 1.0 - 2.0 / (1.0 + odds**net)

    def strikes_against(self, state: int, action: int) -> int:
        """Failures (falls, loops) (state, action) led to since the teacher last labelled it."""
        judged, strikes = self.strikes.get((state, action), (-1, 0))
        return strikes if judged == self.judged.item(state, action) else 0

    def strike(self, state: int, action: int) -> None:
        """Count one failure against (state, action)."""
        judged = self.judged.item(state, action)
        self.strikes[(state, action)] = (judged, self.strikes_against(state, action) + 1)

    def consistency_estimate(self) -> float:
        """The teacher's consistency as its labels show it (`settle_consistency = estimated`),
        from how often two labels of one pair agree (C² + (1 − C)²), at a lower bound; else the
        assumed C."""
        assumed = self.params.consistency
        if self.params.settle_consistency == "assumed":
            return assumed
        if self._consistency[0] != self.labels_counted:
            n = self.judged
            positive = (n + self.taught) // 2
            negative = n - positive
            agree = float((positive * (positive - 1) + negative * (negative - 1)).sum())
            pairs = float((n * (n - 1)).sum())
            prior = assumed**2 + (1.0 - assumed) ** 2
            share = (agree / pairs) if pairs else prior
            # pessimistic: the share's lower bound, its spread from the repeated labels (each
            # label of a pair after its first), with the assumed C as SETTLE_PRIOR more of them
            repeats = float(np.maximum(n - 1, 0).sum())
            share = (repeats * share + SETTLE_PRIOR * prior) / (repeats + SETTLE_PRIOR)
            share -= SETTLE_Z * np.sqrt(share * (1.0 - share) / (repeats + SETTLE_PRIOR))
            estimate = 0.5 * (1.0 + np.sqrt(max(0.0, 2.0 * share - 1.0)))
            self._consistency = (self.labels_counted, float(min(estimate, MAX_CONSISTENCY)))
        return self._consistency[1]

    @property
    def teacher(self) -> TeacherPort:
        assert self.ports.teacher is not None
        return self.ports.teacher

    def teacher_present(self) -> bool:
        return self.ports.teacher is not None and self.ports.teacher.present()

    # -- the feedback model -----------------------------------------------------------------
    def feature_table(self) -> FeatureTable:
        assert self.env.features is not None
        return FeatureTable(
            robot=self.name,
            n_actions=self.env.n_actions,
            feature_names=self.env.feature_names,
            features=self.env.features,
        )

    def start_model(self) -> None:
        if self.uses_model:
            assert self.ports.model is not None
            self.ports.model.send_features(self.feature_table())

    def publish_values(self) -> None:
        assert self.ports.model is not None
        # Each label is learnt with the values its model holds when it arrives: in repeatable
        # mode the model settles the labels so far before new values, and the values before
        # the next label (two paths over the bus keep no order between them).
        self.refresh_belief()
        self.snapshots += 1
        if self.snapshots % 10 == 0:
            self.ports.model.send_features(self.feature_table())
        self.tell_clock()  # the teacher must know it when the robot waits for its team
        self.ports.model.send_values(self.value_snapshot())
        self.refresh_belief()

    def value_snapshot(self) -> ValueSnapshot:
        """The robot's values now, as its snapshot number `snapshots`."""
        return ValueSnapshot(
            robot=self.name,
            seq=self.snapshots,
            total_steps=self.clock,
            values=self.agent.values().tolist(),
            known_states=sorted(self.known),
            fleet_time=self.fleet_time,
        )

    # -- a teacher of limited time: the fleet's clock ----------------------------------------
    @property
    def fleet_time(self) -> int | None:
        """The fleet's clock (a teacher of limited time; else None)."""
        return None if self.fleet_base is None else self.fleet_base + self.clock

    def resume(self, fleet_time: int | None) -> None:
        """The robot goes on at `fleet_time` of the fleet's clock (it waited until then)."""
        if self.fleet_base is not None and fleet_time is not None:
            self.fleet_base = max(self.fleet_base, fleet_time - self.clock)

    def tell_clock(self, done: bool = False) -> None:
        """Tell the teacher how far the fleet's clock has got for this robot."""
        at = self.fleet_time
        if at is not None and self.ports.teacher is not None:
            self.ports.teacher.tick(
                RobotClock(robot=self.name, fleet_time=at, total_steps=self.clock, done=done)
            )

    def wait_for_team(self) -> None:
        """A late start: send the snapshot the robot starts at, and wait for the model's
        predictions after it, made once every other robot of its team has got so far, from
        all the teacher taught them until then."""
        if not self.uses_model:
            return
        assert self.ports.model is not None
        log.info(
            "robot %s: starts late, once its team has sent %d value snapshots",
            self.name,
            self.snapshots,
        )
        self.tell_clock()
        self.ports.model.send_values(self.value_snapshot())  # it knows no state yet
        self.refresh_belief()

    def refresh_belief(self) -> None:
        """Take the model's newest predictions; in repeatable mode, those made from exactly the
        labels received and the last snapshot sent, waited for."""
        if not self.uses_model:
            return
        assert self.ports.model is not None
        self.inbox.drain()
        basis = (self.inbox.received, self.snapshots if self.snapshots > 0 else -1)
        if self.repeatable and basis == self._belief_basis:
            return
        msg = self.ports.model.predictions(*basis, wait=self.repeatable)
        if msg is None:
            return
        self._belief_basis = basis
        try:
            self.belief.update(np.array(msg.p), np.array(msg.kappa), msg.seq)
        except ValueError as exc:
            log.warning("robot %s: predictions dropped: %s", self.name, exc)
            return
        if self.params.team_labels:
            self.take_team_labels(msg.team_labels)
        if self.params.model_labels == "everywhere":
            self.spread_model_labels()

    def take_team_labels(self, counts: list[tuple[int, int, int, int]]) -> None:
        """Count the teammates' labels the model has learnt from and this robot has not yet
        counted (`team_labels`) as its own: they shape its policy and settle their pairs."""
        n_states, n_actions = self.judged.shape
        for state, action, positive, negative in counts:
            if not (0 <= state < n_states and 0 <= action < n_actions):
                continue
            had_positive, had_negative = self.team_taken.get((state, action), (0, 0))
            self.team_taken[(state, action)] = (
                max(positive, had_positive),
                max(negative, had_negative),
            )
            for _ in range(positive - had_positive):
                self.apply_label(state, action, 1, own=False)
            for _ in range(negative - had_negative):
                self.apply_label(state, action, -1, own=False)

    def spread_model_labels(self) -> None:
        """`everywhere`: φ's confident label stands in at every pair the teacher has not
        labelled, in every state, visited or not (and moves as φ changes its mind)."""
        b, weight = self.belief, self.params.model_label_weight
        sure = (b.kappa >= self.params.confidence_threshold) & (b.kappa > 0) & (self.judged == 0)
        new = np.where(sure, np.where(b.p >= 0.5, weight, -weight), 0.0)
        changed = new != self.model_delta
        if changed.any():
            self.agent.delta += new - self.model_delta
            self.stats.model_labels += int(np.count_nonzero(changed & (new != 0)))
            self.model_delta = new

    # -- teaching ---------------------------------------------------------------------------
    def ask(
        self,
        state: int,
        action: int,
        episode: int,
        step: int,
        request_id: str | None,
        recalled: bool = False,
    ) -> FeedbackLabel | None:
        """Send a feedback query about (state, action) and wait for its label (bounded);
        `recalled`: about a step taken earlier, not the state the robot is in."""
        query = FeedbackQuery(
            robot=self.name,
            episode=episode,
            step=step,
            total_steps=self.clock,
            state=state,
            action=action,
            action_name=self.env.action_names[action],
            request_id=request_id,
            condition=self.condition_name,
            recalled=recalled,
            fleet_time=self.fleet_time,
        )
        self.inbox.query_clock[query.query_id] = self.clock
        self.teacher.send_query(query)
        self.stats.queries += 1
        timeout = max(self.params.label_timeout_s, self.wait_s)
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            label = self.inbox.wait_for(query.query_id, min(self.params.label_timeout_s, remaining))
            if label is not None or remaining <= self.params.label_timeout_s:
                break
            # Repeatable mode: the teacher may have restarted and lost the query; it answers a
            # query once, so asking again cannot give a second label.
            self.teacher.send_query(query)
        if label is None:
            if self.repeatable:
                log.warning(
                    "robot %s: no label within %.0f s for the query at step %d: this run may "
                    "not repeat exactly",
                    self.name,
                    timeout,
                    self.clock,
                )
            else:
                log.debug("robot %s: no label for query %s", self.name, query.query_id)
        else:
            self.attending = label.attending
            self.resume(label.fleet_time)
        return label

    def apply_labels(self) -> None:
        self.inbox.drain()
        for label in self.inbox.pop_due(self.clock):
            assert label.label is not None
            if self.store is not None:
                self.store.journal(label.label_id, label.state, label.action, label.label)
            self.apply_label(label.state, label.action, label.label)

    def model_label(self, state: int, action: int) -> None:
        """Where φ is confident, its label stands in for the teacher's (`model_labels`)."""
        label = self.belief.model_label(state, action, self.params.confidence_threshold)
        weight = self.params.model_label_weight
        mode = self.params.model_labels
        if mode in ("defer", "accumulate", "until_taught"):
            if label is None:
                return
            if mode == "until_taught" and self.judged[state, action] > 0:
                return
            if mode == "defer" and self.taught.item(state, action) * label < 0:
                return
            if mode != "accumulate":
                self.model_delta[state, action] += weight * label
            self.agent.add_label(state, action, label, weight=weight)
            self.stats.model_labels += 1
            return
        if mode == "everywhere" or self.judged[state, action] > 0:
            return
        new = 0.0 if label is None else weight * label
        old = self.model_delta.item(state, action)
        if new != old:
            self.agent.delta[state, action] += new - old
            self.model_delta[state, action] = new
            if new:
                self.stats.model_labels += 1

    def apply_label(self, state: int, action: int, label: int, own: bool = True) -> None:
        """Count a teacher's label of (state, action); `own`: given to this robot (else a
        teammate's, `team_labels`: not in the robot's label counts)."""
        self.judged[state, action] += 1
        self.taught[state, action] += label
        self.labels_counted += 1
        stood_in = self.model_delta.item(state, action)
        # defer: what the model added stays while the teacher's net judgement agrees with it
        keep = self.params.model_labels == "defer" and stood_in * self.taught[state, action] > 0
        if stood_in and not keep:
            self.agent.delta[state, action] -= stood_in
            self.model_delta[state, action] = 0.0
        self.agent.add_label(state, action, label)
        if own:
            self.stats.positive += label > 0
            self.stats.negative += label < 0

    def request_attention(self, confidence: float) -> str | None:
        """Ask for the teacher's attention; the request id when granted, None when not."""
        request = AttentionRequest(
            robot=self.name,
            n_states=self.params.n_states,
            confidence=max(0.0, min(1.0, confidence)),
            total_steps=self.clock,
            wait_s=self.params.attention_wait_s,
            condition=self.condition_name,
            fleet_time=self.fleet_time,
        )
        self.stats.requests += 1
        self.since_request = 0
        wait_s = max(self.params.attention_wait_s, self.wait_s)
        decision = self.teacher.request_attention(request, wait_s)
        if decision is None:
            return None
        self.resume(decision.fleet_time)
        return request.request_id if isinstance(decision, AttentionGrant) else None

    def release(self, request_id: str, reason: ReleaseReason) -> None:
        self.teacher.release(
            AttentionRelease(
                request_id=request_id,
                robot=self.name,
                by=self.name,
                reason=reason,
                fleet_time=self.fleet_time,
            )
        )

    # -- acting -----------------------------------------------------------------------------
    def take(
        self, episode: int, state: int, action: int, query: bool, request_id: str | None = None
    ) -> Transition:
        """Carry out one action: step, learn, record, ask or let the model label."""
        if query:
            self.ask(state, action, episode, self.stats.steps, request_id)
        out = self.ports.env.step(action)
        self.last_pair, self.last_next = (state, action), out.state
        self.episode_pairs[state, action] += 1
        self.agent.update(state, action, out.reward, out.state, out.terminated)
        self.model.record(state, action, out.state)
        self.known.add(state)
        self.clock += 1
        self.since_request += 1
        snapshot_due = self.uses_model and self.clock % self.params.values_every == 0
        if self.fleet_base is not None and self.clock % CLOCK_EVERY == 0 and not snapshot_due:
            self.tell_clock()  # (a snapshot tells it itself)
        self.stats.ret += out.reward
        self.stats.hazards += int(out.hazard)
        if self.ports.events is not None:
            self.ports.events.step_event(episode, self.stats.steps, self.clock, state, action, out)
        if self.uses_model and not query and request_id is None:
            self.model_label(state, action)
        self.apply_labels()
        self.stats.steps += 1
        if self.params.pace_s > 0:
            time.sleep(self.params.pace_s)
        if snapshot_due:
            self.publish_values()
        return out

    def run_episode(self, episode: int) -> None:
        started = time.monotonic()
        seed = self.spec.seed if episode == 0 else None
        self.episode_pairs.clear()
        self.condition.start_episode()
        env = self.ports.env
        terminated = truncated = False
        try:
            state = env.reset(seed)
        except EnvLost as exc:
            env.recover(exc)
            state = env.reset(seed)
        fresh = True
        while not (terminated or truncated):
            self.refresh_belief()
            try:
                out = self.condition.step(episode, state, fresh)
            except EnvLost as exc:
                env.recover(exc)
                truncated = True
                break
            if out is None:
                truncated = True
                break
            terminated, truncated, state = out.terminated, out.truncated, out.state
            fresh = False
        if self.ports.events is not None:
            self.ports.events.episode(self.summary(episode, terminated, started))
        self.stats = EpisodeStats()
        self.save_checkpoint(episode + 1)

    def summary(self, episode: int, terminated: bool, started: float) -> EpisodeSummary:
        return EpisodeSummary(
            robot=self.name,
            condition=self.condition_name,
            episode=episode,
            episodes_total=self.spec.episodes,
            return_=self.stats.ret,
            steps=self.stats.steps,
            total_steps=self.clock,
            hazards=self.stats.hazards,
            terminated=terminated,
            queries=self.stats.queries,
            labels_positive=self.stats.positive,
            labels_negative=self.stats.negative,
            model_labels=self.stats.model_labels,
            attention_requests=self.stats.requests,
            greedy_policy=self.agent.greedy_policy().tolist() if self.env.states_listable else None,
            acting_policy=self.condition.acting_policy() if self.env.states_listable else None,
            wall_time_s=time.monotonic() - started,
        )

    def run(self, first: int = 0) -> PolicyShapingAgent:
        """Run the episodes from `first` to the end; returns the trained agent."""
        if first == 0 and self.clock == 0 and self.spec.start_after_snapshots > 0:
            self.wait_for_team()
        for episode in range(first, self.spec.episodes):
            self.run_episode(episode)
        if self.repeatable:
            # the model has every label before the robot is done: a model shared with other
            # robots (trainer scope teacher) gives them this robot's labels once it is done
            self.refresh_belief()
        self.tell_clock(done=True)
        if self.store is not None:
            self.store.close()
        return self.agent

    # -- checkpoints ------------------------------------------------------------------------
    @property
    def spec_key(self) -> str:
        """What a checkpoint must match to be resumed: the spec, less the episode count (a run
        may be resumed with more episodes)."""
        return self.spec.model_dump_json(exclude={"episodes"})

    def save_checkpoint(self, episodes_done: int) -> None:
        if self.store is None:
            return
        transitions = [
            (s, a, s2, n) for (s, a), succ in self.model.counts.items() for s2, n in succ.items()
        ]
        self.store.save(
            Checkpoint(
                spec=self.spec_key,
                episodes_done=episodes_done,
                clock=self.clock,
                q=self.agent.q,
                delta=self.agent.delta,
                judged=self.judged,
                transitions=transitions,
                known=sorted(self.known),
                t=self.threshold.t,
                since_request=self.since_request,
                snapshots=self.snapshots,
                labels_seen=list(self.inbox.seen),
                pending_labels=[lab.model_dump(mode="json") for _, _, lab in self.inbox.due],
                agent_rng=dict(self.agent.rng.bit_generator.state),
                robot_rng=dict(self.rng.bit_generator.state),
                extra={
                    "saved_at": time.time(),
                    "labels_received": self.inbox.received,
                    "fleet_base": self.fleet_base,
                    "model_delta": [
                        [int(s), int(a), float(self.model_delta[s, a])]
                        for s, a in zip(*self.model_delta.nonzero(), strict=True)
                    ],
                    "condition": self.condition.checkpoint_state(),
                    "taught": [
                        [int(s), int(a), int(self.taught[s, a])]
                        for s, a in zip(*self.taught.nonzero(), strict=True)
                    ],
                    "team_taken": [
                        [s, a, pos, neg] for (s, a), (pos, neg) in self.team_taken.items()
                    ],
                },
            )
        )

    def restore(self) -> int:
        """Resume from the checkpoint and journal, if any; returns the episodes already done."""
        if self.store is None:
            return 0
        ckpt = self.store.load(self.spec_key)
        done = 0
        if ckpt is not None:
            done = ckpt.episodes_done
            self.clock, self.since_request, self.snapshots = (
                ckpt.clock,
                ckpt.since_request,
                ckpt.snapshots,
            )
            self.agent.q[:] = ckpt.q
            self.agent.delta[:] = ckpt.delta
            self.judged[:] = ckpt.judged
            for s, a, s2, n in ckpt.transitions:
                self.model.record(s, a, s2, n)
            self.known = set(ckpt.known)
            self.threshold.t = ckpt.t
            self.inbox.seen = RecentIds(ckpt.labels_seen)
            self.inbox.received = int(ckpt.extra.get("labels_received", 0))
            if self.fleet_base is not None:
                self.fleet_base = int(ckpt.extra.get("fleet_base") or self.fleet_base)
            for s, a, d in ckpt.extra.get("model_delta", []):
                self.model_delta[int(s), int(a)] = float(d)
            self.condition.restore_state(ckpt.extra.get("condition", {}))
            for s, a, net in ckpt.extra.get("taught", []):
                self.taught[int(s), int(a)] = int(net)
            for s, a, pos, neg in ckpt.extra.get("team_taken", []):
                self.team_taken[(int(s), int(a))] = (int(pos), int(neg))
            for raw in ckpt.pending_labels:
                pending = FeedbackLabel.model_validate(raw)
                self.inbox.seen.discard(pending.label_id)
                self.inbox.received -= 1
                self.inbox.arrived.put(pending)
            self.agent.rng.bit_generator.state = ckpt.agent_rng
            self.rng.bit_generator.state = ckpt.robot_rng
        replayed = 0
        for entry in self.store.journal_entries():
            if entry.label_id in self.inbox.seen:
                continue
            self.inbox.seen.add(entry.label_id)
            self.inbox.received += 1
            self.apply_label(entry.state, entry.action, entry.label)
            replayed += 1
        if ckpt is not None or replayed:
            # A resumed robot's model may be a restarted trainer's: no exact repeat to wait for.
            self.repeatable = False
            self.resumed_since = float(ckpt.extra.get("saved_at", 0.0)) if ckpt else 0.0
            log.info(
                "robot %s: resumed after episode %d (%d labels from the journal)",
                self.name,
                done,
                replayed,
            )
        return done
