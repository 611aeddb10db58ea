"""The learner service: one robot learning in the simulator, taught over the bus.

It describes and resets its environment through the sim's queryables, acts by policy shaping,
publishes a step event per action and a summary per episode, and in the policy_shaping condition
asks its teacher to judge every action.
"""

from __future__ import annotations

import heapq
import logging
import queue
import time
from collections import OrderedDict, deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from schemas import Keys
from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    EnvDescribeRequest,
    EnvDescription,
    EnvResetReply,
    EnvResetRequest,
    EnvStepReply,
    EnvStepRequest,
    EpisodeSummary,
    FeatureTable,
    FeedbackLabel,
    FeedbackPredictions,
    FeedbackQuery,
    LabelsReply,
    LabelsRequest,
    ReleaseReason,
    RobotStatus,
    StepEvent,
    TeacherStatus,
    ValueSnapshot,
)
from schemas.study import CONDITIONS_WITH_MODEL, CONDITIONS_WITH_TEACHER, RobotRun
from services.bus import Bus, RemoteError, RequestTimeout
from services.learner.active import FeedbackBelief, LearnedModel, TimeThreshold, amps_probs
from services.learner.checkpoint import Checkpoint, CheckpointStore
from services.learner.core import PolicyShapingAgent

log = logging.getLogger(__name__)

SIM_WAIT_S = 30.0
"""How long a learner waits for the simulator to come up."""
PEERS_WAIT_S = 120.0
"""How long a learner waits for the services it was told to wait for (`--wait-for`)."""


def wait_for_services(bus: Bus, needed: set[str], timeout: float = PEERS_WAIT_S) -> None:
    """Return once every `role/name` in `needed` has its liveliness token up; RequestTimeout
    naming those still missing after `timeout` seconds."""
    if needed:
        log.info("robot %s waits for %s", bus.name, ", ".join(sorted(needed)))
    missing = bus.wait_alive(needed, timeout)
    if missing:
        raise RequestTimeout(
            f"not up after {timeout:.0f} s: {', '.join(sorted(missing))} "
            "(is the host that runs them started?)"
        )


RECENT_IDS = 2_000
"""Label and query ids a learner remembers: a label comes twice only within seconds (sent
again after a lost router, or given again to a restarted robot since its last checkpoint)."""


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
    arrived: queue.Queue[FeedbackLabel] = field(default_factory=queue.Queue)
    due: list[tuple[int, int, FeedbackLabel]] = field(default_factory=list)
    query_clock: BoundedClock = field(default_factory=BoundedClock)
    duplicates: int = 0
    _order: int = 0

    def on_label(self, label: FeedbackLabel, _key: str) -> None:
        self.arrived.put(label)

    def _accept(self, label: FeedbackLabel) -> bool:
        if label.label_id in self.seen:
            self.duplicates += 1
            return False
        self.seen.add(label.label_id)
        if label.label is None:
            return True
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
        while True:
            try:
                self._accept(self.arrived.get_nowait())
            except queue.Empty:
                return

    def pop_due(self, clock: int) -> list[FeedbackLabel]:
        """The labels whose time has come at the robot's clock `clock`."""
        ready = []
        while self.due and self.due[0][0] <= clock:
            ready.append(heapq.heappop(self.due)[2])
        return ready


def describe(bus: Bus, run: RobotRun, wait_s: float = SIM_WAIT_S) -> EnvDescription:
    """Ask the sim for the robot's environment, waiting for the sim to come up."""
    request = EnvDescribeRequest(
        robot=run.robot, env_id=run.env.id, env_kwargs=run.env.kwargs, seed=run.seed
    )
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return bus.request(bus.keys.sim(run.robot, "describe"), request, EnvDescription)
        except RequestTimeout:
            if time.monotonic() > deadline:
                raise RequestTimeout(
                    f"no simulator answered for robot {run.robot} within {wait_s:.0f} s: "
                    "start `amps sim` on the same Zenoh network"
                ) from None
            time.sleep(0.2)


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
    """One robot's learning loop: every condition of the paper's evaluation."""

    def __init__(
        self,
        bus: Bus,
        spec: RobotRun,
        env: EnvDescription,
        store: CheckpointStore | None = None,
    ) -> None:
        self.bus, self.spec, self.env, self.store = bus, spec, env, store
        self.keys: Keys = bus.keys
        self.name = spec.robot
        self.params = p = spec.learner
        self.condition = spec.condition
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
        self.inbox = LabelInbox()
        self.judged = np.zeros((env.n_states, env.n_actions), dtype=np.int64)
        self.belief = FeedbackBelief(env.n_states, env.n_actions)
        self.model = LearnedModel(env.n_states, env.n_actions)
        self.threshold = TimeThreshold(p.t_schedule, p.t_start, p.t_growth, p.t_cap)
        self.known: set[int] = set()
        self.unreachable: set[int] = set()
        self.plan: tuple[int, list[int]] | None = None
        self.clock = 0
        self.since_request = 0
        self.snapshots = 0
        self.attending = True
        self.teacher_present = True
        self.stats = EpisodeStats()
        self.resumed_since: float | None = None
        self._predictions: FeedbackPredictions | None = None
        self._grants: queue.Queue[AttentionGrant | AttentionRelease] = queue.Queue()
        self.uses_teacher = self.condition in CONDITIONS_WITH_TEACHER
        self.uses_model = self.condition in CONDITIONS_WITH_MODEL
        if self.uses_model and env.features is None:
            raise ValueError(
                f"condition {self.condition} needs the environment's states listed with their "
                f"features; {env.env_id} does not list them"
            )
        self.reset = bus.requester(self.keys.sim(self.name, "reset"), EnvResetReply)
        self.step_env = bus.requester(self.keys.sim(self.name, "step"), EnvStepReply)

    # -- wiring -----------------------------------------------------------------------------
    def connect(self) -> None:
        k, name = self.keys, self.name
        if self.uses_teacher:
            self.bus.subscribe(k.label("*", name), FeedbackLabel, self._on_label)
            self.bus.subscribe(k.grant("*", name), AttentionGrant, self._on_grant)
            self.bus.subscribe(k.attention_release(name), AttentionRelease, self._on_release)
            self.bus.subscribe(k.teacher_status("*"), TeacherStatus, self._on_status)
        if self.uses_model:
            trainer = self.spec.trainer or "*"
            self.bus.subscribe(k.predictions(trainer, name), FeedbackPredictions, self._on_pred)
            self.publish_features()

    def fits(self, label: FeedbackLabel, key: str) -> bool:
        """Whether the label's state and action are this robot's (applying it would fail
        otherwise); one that does not fit is rejected and counted."""
        if label.state < self.env.n_states and label.action < self.env.n_actions:
            return True
        self.bus.reject(
            key,
            f"label for state {label.state}, action {label.action}: outside "
            f"{self.env.n_states} states x {self.env.n_actions} actions",
        )
        return False

    def _on_label(self, label: FeedbackLabel, key: str) -> None:
        if self.fits(label, key):
            self.inbox.on_label(label, key)

    def _on_grant(self, grant: AttentionGrant, _key: str) -> None:
        self._grants.put(grant)

    def _on_release(self, release: AttentionRelease, _key: str) -> None:
        if release.by != self.name:
            self._grants.put(release)

    def _on_status(self, status: TeacherStatus, _key: str) -> None:
        if self.spec.teacher in (None, status.teacher):
            self.teacher_present = status.present

    def _on_pred(self, msg: FeedbackPredictions, key: str) -> None:
        shape = (self.env.n_states, self.env.n_actions)
        for table in (msg.p, msg.kappa):
            if len(table) != shape[0] or any(len(row) != shape[1] for row in table):
                self.bus.reject(key, f"predictions are not {shape[0]} x {shape[1]}")
                return
        self._predictions = msg

    def publish_features(self) -> None:
        assert self.env.features is not None
        self.bus.publish(
            self.keys.features(self.name),
            FeatureTable(
                robot=self.name,
                n_actions=self.env.n_actions,
                feature_names=self.env.feature_names,
                features=self.env.features,
            ),
        )

    def publish_values(self) -> None:
        self.snapshots += 1
        if self.snapshots % 10 == 0:
            self.publish_features()
        self.bus.publish(
            self.keys.values(self.name),
            ValueSnapshot(
                robot=self.name,
                seq=self.snapshots,
                total_steps=self.clock,
                values=self.agent.values().tolist(),
                known_states=sorted(self.known),
            ),
        )

    def refresh_belief(self) -> None:
        msg = self._predictions
        if msg is not None and msg.seq > self.belief.seq:
            try:
                self.belief.update(np.array(msg.p), np.array(msg.kappa), msg.seq)
            except ValueError as exc:
                log.warning("robot %s: predictions dropped: %s", self.name, exc)

    def catch_up_labels(self) -> None:
        """After a restart: take the labels the teacher gave while this robot was down."""
        if self.resumed_since is None or not self.uses_teacher or self.spec.teacher is None:
            return
        key = self.keys.labels_given(self.spec.teacher, self.name)
        since = self.resumed_since - CLOCK_SKEW_S
        try:
            reply = self.bus.request(key, LabelsRequest(robot=self.name, since=since), LabelsReply)
        except (RequestTimeout, RemoteError) as exc:
            log.warning("robot %s: could not catch up on labels: %s", self.name, exc)
            return
        fresh = [
            lab
            for lab in reply.labels
            if self.fits(lab, key) and lab.label_id not in self.inbox.seen
        ]
        for label in fresh:
            self.inbox.arrived.put(label)
        self.apply_labels()
        log.info("robot %s: %d labels given while it was down", self.name, len(fresh))

    # -- teaching ---------------------------------------------------------------------------
    def ask(
        self, state: int, action: int, episode: int, step: int, request_id: str | None
    ) -> FeedbackLabel | None:
        """Send a feedback query about (state, action) and wait for its label (bounded)."""
        query = FeedbackQuery(
            robot=self.name,
            episode=episode,
            step=step,
            total_steps=self.clock,
            state=state,
            action=action,
            action_name=self.env.action_names[action],
            request_id=request_id,
            condition=self.condition,
        )
        self.inbox.query_clock[query.query_id] = self.clock
        self.bus.publish(self.keys.query(self.name), query)
        self.stats.queries += 1
        label = self.inbox.wait_for(query.query_id, self.params.label_timeout_s)
        if label is None:
            log.debug("robot %s: no label for query %s", self.name, query.query_id)
        else:
            self.attending = label.attending
        return label

    def apply_labels(self) -> None:
        self.inbox.drain()
        for label in self.inbox.pop_due(self.clock):
            assert label.label is not None
            if self.store is not None:
                self.store.journal(label.label_id, label.state, label.action, label.label)
            self.apply_label(label.state, label.action, label.label)

    def apply_label(self, state: int, action: int, label: int) -> None:
        self.agent.add_label(state, action, label)
        self.judged[state, action] += 1
        self.stats.positive += label > 0
        self.stats.negative += label < 0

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
                extra={"saved_at": time.time()},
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
                self.model.counts[(s, a)][s2] = n
            self.known = set(ckpt.known)
            self.threshold.t = ckpt.t
            self.inbox.seen = RecentIds(ckpt.labels_seen)
            for raw in ckpt.pending_labels:
                pending = FeedbackLabel.model_validate(raw)
                self.inbox.seen.discard(pending.label_id)
                self.inbox.arrived.put(pending)
            self.agent.rng.bit_generator.state = ckpt.agent_rng
            self.rng.bit_generator.state = ckpt.robot_rng
        replayed = 0
        for entry in self.store.journal_entries():
            if entry.label_id in self.inbox.seen:
                continue
            self.inbox.seen.add(entry.label_id)
            self.apply_label(entry.state, entry.action, entry.label)
            replayed += 1
        if ckpt is not None or replayed:
            self.resumed_since = float(ckpt.extra.get("saved_at", 0.0)) if ckpt else 0.0
            log.info(
                "robot %s: resumed after episode %d (%d labels from the journal)",
                self.name,
                done,
                replayed,
            )
        return done

    def request_attention(self, state: int, confidence: float) -> str | None:
        """Ask for the teacher's attention; the request id when granted, None when not."""
        request = AttentionRequest(
            robot=self.name,
            n_states=self.params.n_states,
            confidence=max(0.0, min(1.0, confidence)),
            total_steps=self.clock,
            wait_s=self.params.attention_wait_s,
            condition=self.condition,
        )
        while not self._grants.empty():
            self._grants.get_nowait()
        self.bus.publish(self.keys.attention_request(self.name), request)
        self.stats.requests += 1
        self.since_request = 0
        deadline = time.monotonic() + self.params.attention_wait_s
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                answer = self._grants.get(timeout=remaining)
            except queue.Empty:
                break
            if answer.request_id != request.request_id:
                continue
            if isinstance(answer, AttentionGrant):
                return request.request_id
            log.debug("robot %s: request %s ended: %s", self.name, answer.request_id, answer.reason)
            return None
        self.release(request.request_id, "expired")
        return None

    def release(self, request_id: str, reason: ReleaseReason) -> None:
        self.bus.publish(
            self.keys.attention_release(self.name),
            AttentionRelease(request_id=request_id, robot=self.name, by=self.name, reason=reason),
        )

    # -- acting -----------------------------------------------------------------------------
    def choose(self, state: int) -> int:
        """The action by the condition's own rule (no planning)."""
        if self.condition == "amps":
            probs = amps_probs(
                self.agent.q[state],
                self.agent.delta[state],
                self.judged[state],
                self.attending and self.teacher_present,
                self.agent.tau,
                self.agent.consistency,
                self.params.amps_unjudged_bonus,
            )
            return int(self.agent.rng.choice(len(probs), p=probs))
        if self.condition == "active_amps_no_requests" and self.attending and self.teacher_present:
            return self.belief.least_confident_action(state)
        return self.agent.act(state)

    def take(
        self, episode: int, state: int, action: int, query: bool, request_id: str | None = None
    ) -> EnvStepReply:
        """Carry out one action: step, learn, tell the bus, ask or let the model label."""
        if query:
            self.ask(state, action, episode, self.stats.steps, request_id)
        outcome = self.step_env(EnvStepRequest(robot=self.name, action=action))
        self.agent.update(state, action, outcome.reward, outcome.state, outcome.terminated)
        self.model.record(state, action, outcome.state)
        self.known.add(state)
        self.clock += 1
        self.since_request += 1
        self.stats.ret += outcome.reward
        self.stats.hazards += int(outcome.hazard)
        self.bus.publish(
            self.keys.step_event(self.name),
            StepEvent(
                robot=self.name,
                episode=episode,
                step=self.stats.steps,
                total_steps=self.clock,
                state=state,
                action=action,
                reward=outcome.reward,
                next_state=outcome.state,
                terminated=outcome.terminated,
                truncated=outcome.truncated,
                hazard=outcome.hazard,
            ),
        )
        if self.uses_model and not query and request_id is None:
            label = self.belief.model_label(state, action, self.params.confidence_threshold)
            if label is not None:
                self.agent.add_label(state, action, label, weight=self.params.model_label_weight)
                self.stats.model_labels += 1
        self.apply_labels()
        self.stats.steps += 1
        if self.params.pace_s > 0:
            time.sleep(self.params.pace_s)
        if self.uses_model and self.clock % self.params.values_every == 0:
            self.publish_values()
        return outcome

    def attention_block(self, episode: int, state: int, confidence: float) -> EnvStepReply | None:
        """Request attention here; once granted, n queries on the least confident actions."""
        request_id = self.request_attention(state, confidence)
        if request_id is None:
            return None
        outcome = None
        for _ in range(self.params.n_states):
            # The robot proposes its least confident action and asks about it first; an action
            # the teacher disapproves of is not carried out: the robot acts by policy shaping
            # instead, with the new label counted.
            action = self.belief.least_confident_action(state)
            label = self.ask(state, action, episode, self.stats.steps, request_id)
            self.apply_labels()
            if label is not None and label.label == -1:
                action = self.choose(state)
            outcome = self.take(episode, state, action, query=False, request_id=request_id)
            state = outcome.state
            if outcome.terminated or outcome.truncated:
                break
        self.release(request_id, "done")
        self.threshold.increase()
        self.unreachable.clear()
        return outcome

    def active_step(self, episode: int, state: int, fresh: bool) -> EnvStepReply | None:
        """One decision of Active AMPS; None means: end the episode (no path to the target)."""
        c = self.params.confidence_threshold
        if self.plan is None and self.since_request >= self.threshold.t:
            known = np.array(sorted(self.known - self.unreachable | {state}), dtype=np.int64)
            if self.belief.unsure_somewhere(known, c):
                target, _ = self.belief.least_confident(known)
                path = self.model.path(state, target)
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
                confidence = float(self.belief.kappa[state].min())
                outcome = self.attention_block(episode, state, confidence)
                if outcome is not None:
                    return outcome
                return self.take(episode, state, self.choose(state), query=False)
            action = path.pop(0)
            expected = self.model.likely_next(state, action)
            outcome = self.take(episode, state, action, query=False)
            if outcome.state != expected:
                self.plan = None
            return outcome
        return self.take(episode, state, self.choose(state), query=False)

    def step(self, episode: int, state: int, fresh: bool) -> EnvStepReply | None:
        self.refresh_belief()
        if self.condition == "active_amps":
            return self.active_step(episode, state, fresh)
        due = self.condition == "random_requests" and self.since_request >= self.threshold.t
        if due and self.rng.random() < RANDOM_REQUEST_RATE:
            outcome = self.attention_block(episode, state, float(self.belief.kappa[state].min()))
            if outcome is not None:
                return outcome
        query = self.condition in ("policy_shaping", "amps", "active_amps_no_requests")
        query = query and self.teacher_present
        return self.take(episode, state, self.choose(state), query=query)

    def recover_sim(self, why: Exception) -> None:
        """The simulator went away (or restarted and forgot this robot): wait for it, and make
        the robot's environment again. The episode it was in ends there."""
        log.warning("robot %s: simulator lost (%s); waiting for it", self.name, why)
        describe(self.bus, self.spec, wait_s=SIM_RECOVERY_WAIT_S)
        log.info("robot %s: simulator back; the interrupted episode ends here", self.name)

    def run_episode(self, episode: int) -> None:
        started = time.monotonic()
        seed = self.spec.seed if episode == 0 else None
        self.plan = None
        terminated = truncated = False
        try:
            state = self.reset(EnvResetRequest(robot=self.name, seed=seed)).state
        except (RequestTimeout, RemoteError) as exc:
            if isinstance(exc, RemoteError) and exc.code not in SIM_LOST_CODES:
                raise
            self.recover_sim(exc)
            state = self.reset(EnvResetRequest(robot=self.name, seed=seed)).state
        fresh = True
        while not (terminated or truncated):
            try:
                outcome = self.step(episode, state, fresh)
            except (RequestTimeout, RemoteError) as exc:
                if isinstance(exc, RemoteError) and exc.code not in SIM_LOST_CODES:
                    raise
                self.recover_sim(exc)
                truncated = True
                break
            if outcome is None:
                truncated = True
                break
            terminated, truncated = outcome.terminated, outcome.truncated
            state = outcome.state
            fresh = False
        self.bus.publish(
            self.keys.episode(self.name),
            EpisodeSummary(
                robot=self.name,
                condition=self.condition,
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
                greedy_policy=self.agent.greedy_policy().tolist()
                if self.env.states_listable
                else None,
                wall_time_s=time.monotonic() - started,
            ),
        )
        self.stats = EpisodeStats()
        self.save_checkpoint(episode + 1)


SIM_LOST_CODES = frozenset({"unknown_robot", "not_started"})
"""Error codes that mean the simulator restarted and no longer holds this robot's episode."""
SIM_RECOVERY_WAIT_S = 120.0
"""How long a robot waits for a lost simulator to come back before it gives up."""
CLOCK_SKEW_S = 5.0
"""Margin on the teacher's clock when asking for the labels given since a checkpoint."""
RANDOM_REQUEST_RATE = 0.1
"""random_requests: once t actions have passed, the chance per action of a request."""


def run(bus: Bus, spec: RobotRun, checkpoints: Path | None = None) -> PolicyShapingAgent:
    """Run the robot's episodes to the end; returns the trained agent. With a checkpoint
    folder, resume where a previous run of the same robot stopped."""
    robot = spec.robot
    status = bus.keys.robot_status(robot)
    bus.publish(
        status,
        RobotStatus(robot=robot, phase="starting", episodes_done=0, episodes_total=spec.episodes),
    )
    env = describe(bus, spec)
    store = CheckpointStore(checkpoints, robot) if checkpoints is not None else None
    learner = Robot(bus, spec, env, store)
    first = learner.restore()
    learner.connect()
    learner.catch_up_labels()
    bus.publish(
        status,
        RobotStatus(
            robot=robot, phase="running", episodes_done=first, episodes_total=spec.episodes
        ),
    )
    log.info("robot %s: %s on %s, %d episodes", robot, spec.condition, env.env_id, spec.episodes)
    for episode in range(first, spec.episodes):
        learner.run_episode(episode)
    if store is not None:
        store.close()
    bus.publish(
        status,
        RobotStatus(
            robot=robot, phase="done", episodes_done=spec.episodes, episodes_total=spec.episodes
        ),
    )
    log.info(
        "robot %s: done (%d steps, %d duplicate labels ignored)",
        robot,
        learner.clock,
        learner.inbox.duplicates,
    )
    return learner.agent


def report_failure(bus: Bus, spec: RobotRun, detail: str) -> None:
    """Tell the study that this robot stopped before its end."""
    bus.publish(
        bus.keys.robot_status(spec.robot),
        RobotStatus(
            robot=spec.robot,
            phase="failed",
            episodes_done=0,
            episodes_total=spec.episodes,
            detail=detail[:500],
        ),
    )
