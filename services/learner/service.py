"""The learner service: one robot learning in the simulator, taught over the bus.

The robot itself (`robot.py`) and its condition's rule (`conditions.py`) know no bus; this module
gives it its ports over Zenoh: the sim's queryables for its environment, the teacher's keys for
queries, labels and attention, the trainer's for the feedback model, and the study's keys for
step events, episode summaries and status.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

from schemas.codec import encode
from schemas.keys import segment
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
    Receipt,
    ReceiptRequest,
    RobotClock,
    RobotStatus,
    StepEvent,
    TakenLabels,
    TeacherStatus,
    ValueSnapshot,
)
from schemas.study import RobotRun
from services.bus import Bus, RemoteError, RequestTimeout
from services.learner.checkpoint import CheckpointStore
from services.learner.core import PolicyShapingAgent
from services.learner.robot import (
    RECENT_IDS,
    REPEATABLE_WAIT_S,
    BoundedClock,
    EnvLost,
    LabelInbox,
    Ports,
    RecentIds,
    Transition,
)
from services.learner.robot import Robot as RobotCore

__all__ = ["RECENT_IDS", "BoundedClock", "RecentIds", "Robot", "describe", "run"]

log = logging.getLogger(__name__)

SIM_WAIT_S = 30.0
"""How long a learner waits for the simulator to come up."""
PEERS_WAIT_S = 120.0
"""How long a learner waits for the services it was told to wait for (`--wait-for`)."""
SIM_LOST_CODES = frozenset({"unknown_robot", "not_started"})
"""Error codes that mean the simulator restarted and no longer holds this robot's episode."""
SIM_RECOVERY_WAIT_S = 120.0
"""How long a robot waits for a lost simulator to come back before it gives up (an outside
environment, one it was told to wait for to join, it waits for however long)."""
CLOCK_SKEW_S = 5.0
"""Margin on the teacher's clock when asking for the labels given since a checkpoint."""
RESEND_EVERY_S = 2.0
"""Repeatable mode: while waiting for predictions, the features and last values go again this
often (a restarted trainer needs them)."""
DELIVERY_WAIT_S = 60.0
"""A robot that is done waits this long, at most without progress, for every collector of
results it has met (the launcher, the recorder: the queryables of `Keys.receipt`) to hold all
its episode summaries."""
TAKEN_LABELS_CHUNK = 500
"""Most labels in one TakenLabels message."""
RECEIPT_TIMEOUT_S = 5.0
"""How long one round of receipts waits for the collectors' answers."""
CONFIRM_EVERY = 100
"""Episode summaries sent after which a robot asks the collectors what they hold and forgets
what all of them have (else it keeps every summary and label of a long study, for receipts)."""
MISMATCH_GRACE_S = 10.0
"""Repeatable mode: predictions of the last snapshot built on another count of labels for this
long mean the trainer lost or gained labels (it restarted): the robot stops waiting."""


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


JOIN_NOTICE_S = 30.0
"""While a robot waits for an outside program to join, it says so this often."""


def wait_for_joins(bus: Bus, joins: set[str], notice_s: float = JOIN_NOTICE_S) -> None:
    """Return once every outside program in `joins` (`role/name` of its liveliness token) has
    joined, however long that takes (the launcher's stop ends the wait), saying every
    `notice_s` seconds which it still waits for."""
    started = time.monotonic()
    missing = set(joins)
    while missing:
        log.info("robot %s waits for %s to join", bus.name, ", ".join(sorted(missing)))
        missing = bus.wait_alive(missing, notice_s)
    if joins:
        log.info("robot %s: joined after %.0f s", bus.name, time.monotonic() - started)


def describe_request(run: RobotRun) -> EnvDescribeRequest:
    return EnvDescribeRequest(
        robot=run.robot, env_id=run.env.id, env_kwargs=run.env.kwargs, seed=run.seed
    )


def describe(bus: Bus, run: RobotRun, wait_s: float = SIM_WAIT_S) -> EnvDescription:
    """Ask the sim for the robot's environment, waiting for the sim to come up."""
    request = describe_request(run)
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


class BusEnv:
    """The robot's environment in the sim service; `outside` when an outside program serves it
    (the robot was told to wait for it to join: `--wait-for-join sim/NAME`)."""

    def __init__(self, bus: Bus, spec: RobotRun, outside: bool = False) -> None:
        self.bus, self.spec, self.outside = bus, spec, outside
        self._reset = bus.requester(bus.keys.sim(spec.robot, "reset"), EnvResetReply)
        self._step = bus.requester(bus.keys.sim(spec.robot, "step"), EnvStepReply)

    @staticmethod
    def _lost(exc: RequestTimeout | RemoteError) -> EnvLost:
        if isinstance(exc, RemoteError) and exc.code not in SIM_LOST_CODES:
            raise exc
        return EnvLost(str(exc))

    def reset(self, seed: int | None) -> int:
        try:
            return self._reset(EnvResetRequest(robot=self.spec.robot, seed=seed)).state
        except (RequestTimeout, RemoteError) as exc:
            raise self._lost(exc) from exc

    def step(self, action: int) -> Transition:
        try:
            out = self._step(EnvStepRequest(robot=self.spec.robot, action=action))
        except (RequestTimeout, RemoteError) as exc:
            raise self._lost(exc) from exc
        return Transition(out.state, out.reward, out.terminated, out.truncated, out.hazard)

    def recover(self, why: Exception) -> None:
        """The simulator went away (or restarted and forgot this robot): wait for it, and make
        the robot's environment again. The episode it was in ends there."""
        log.warning("robot %s: simulator lost (%s); waiting for it", self.spec.robot, why)
        if self.outside:  # an outside environment may take however long to join again
            started = time.monotonic()
            while True:
                try:
                    describe(self.bus, self.spec, wait_s=JOIN_NOTICE_S)
                    break
                except RequestTimeout:
                    log.info(
                        "robot %s waits for the outside environment to join again (%.0f s)",
                        self.spec.robot,
                        time.monotonic() - started,
                    )
        else:
            describe(self.bus, self.spec, wait_s=SIM_RECOVERY_WAIT_S)
        log.info("robot %s: simulator back; the interrupted episode ends here", self.spec.robot)


def keep_env(bus: Bus, run: RobotRun) -> None:
    """Make sure the sim holds the robot's environment (describe is idempotent there): a
    restarted sim forgets it until asked, and until then the oracle, which builds the robot's
    teacher policy from the sim's model, cannot answer its queries, while the robot, waiting
    for an answer, does not step and so does not find out. Its episode ends at its next step,
    as after any restart of the sim."""
    try:
        bus.request(bus.keys.sim(run.robot, "describe"), describe_request(run), EnvDescription)
    except (RequestTimeout, RemoteError) as exc:
        log.debug("robot %s: no simulator to describe its environment: %s", run.robot, exc)


class BusTeacher:
    """The robot's teacher on the bus: queries out, grants and status in."""

    def __init__(
        self,
        bus: Bus,
        spec: RobotRun,
        unanswered: Callable[[], None] | None = None,
        asked: Callable[[str], None] | None = None,
    ) -> None:
        self.bus, self.spec = bus, spec
        self.grants: queue.Queue[AttentionGrant | AttentionRelease] = queue.Queue()
        self.teacher_present = True
        self.unanswered = unanswered
        """Called before a query the teacher has not answered is sent again."""
        self.asked = asked
        """Called with the id of each query when it is first sent (`BusEvents.asked`)."""
        self._last_query: str | None = None

    def connect(self, on_label: Callable[[FeedbackLabel, str], None]) -> None:
        k, name = self.bus.keys, self.spec.robot
        self.bus.subscribe(k.label("*", name), FeedbackLabel, on_label)
        self.bus.subscribe(k.grant("*", name), AttentionGrant, self._on_grant)
        self.bus.subscribe(k.attention_release(name), AttentionRelease, self._on_release)
        self.bus.subscribe(k.teacher_status("*"), TeacherStatus, self._on_status)

    def _on_grant(self, grant: AttentionGrant, _key: str) -> None:
        self.grants.put(grant)

    def _on_release(self, release: AttentionRelease, _key: str) -> None:
        if release.by != self.spec.robot:
            self.grants.put(release)

    def _on_status(self, status: TeacherStatus, _key: str) -> None:
        if self.spec.teacher in (None, status.teacher):
            self.teacher_present = status.present

    def present(self) -> bool:
        return self.teacher_present

    def send_query(self, query: FeedbackQuery) -> None:
        if query.query_id == self._last_query:
            if self.unanswered is not None:
                self.unanswered()
        elif self.asked is not None:
            self.asked(query.query_id)
        self._last_query = query.query_id
        self.bus.publish(self.bus.keys.query(self.spec.robot), query)

    def request_attention(
        self, request: AttentionRequest, wait_s: float
    ) -> AttentionGrant | AttentionRelease | None:
        while not self.grants.empty():
            self.grants.get_nowait()
        key = self.bus.keys.attention_request(self.spec.robot)
        self.bus.publish(key, request)
        deadline = time.monotonic() + wait_s
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                answer = self.grants.get(timeout=min(remaining, request.wait_s))
            except queue.Empty:
                if remaining > request.wait_s:  # a long wait: the teacher may have restarted
                    self.bus.publish(key, request)
                continue
            if answer.request_id != request.request_id:
                continue
            if isinstance(answer, AttentionRelease):
                log.debug(
                    "robot %s: request %s ended: %s",
                    request.robot,
                    answer.request_id,
                    answer.reason,
                )
            return answer
        self.release(
            AttentionRelease(
                request_id=request.request_id,
                robot=request.robot,
                by=request.robot,
                reason="expired",
                fleet_time=request.fleet_time,
            )
        )
        return None

    def tick(self, clock: RobotClock) -> None:
        self.bus.publish(self.bus.keys.robot_clock(self.spec.robot), clock)

    def release(self, release: AttentionRelease) -> None:
        self.bus.publish(self.bus.keys.attention_release(self.spec.robot), release)


class BusModel:
    """The robot's feedback model in the trainer service."""

    def __init__(self, bus: Bus, spec: RobotRun, shape: tuple[int, int]) -> None:
        self.bus, self.spec, self.shape = bus, spec, shape
        self.latest: FeedbackPredictions | None = None
        self.taken_seq = -1
        self.features: FeatureTable | None = None
        self.snapshot: ValueSnapshot | None = None
        self.waiting = True
        self._changed = threading.Condition()
        self.others_moved = 0.0
        """A late start: when another robot last sent a new value snapshot (the others go on)."""
        self.others_seq: dict[str, int] = {}
        self._others: Any = None
        """The subscription to the others' snapshots, while a late robot waits to start."""

    def connect(self) -> None:
        trainer = self.spec.trainer or "*"
        key = self.bus.keys.predictions(trainer, self.spec.robot)
        self.bus.subscribe(key, FeedbackPredictions, self._on_predictions)
        if self.spec.start_after_snapshots > 0:  # watched until the robot has started
            self._others = self.bus.subscribe(
                self.bus.keys.values("*"), ValueSnapshot, self._on_values_elsewhere
            )

    def _on_values_elsewhere(self, msg: ValueSnapshot, _key: str) -> None:
        """Another robot's snapshot: progress if it is a new one (not one sent again)."""
        if msg.robot == self.spec.robot or msg.seq <= self.others_seq.get(msg.robot, -1):
            return
        with self._changed:
            self.others_seq[msg.robot] = msg.seq
            self.others_moved = time.monotonic()

    def _stop_watching_others(self) -> None:
        if self._others is not None:
            self.bus.undeclare(self._others)
            self._others = None
            self.others_moved = 0.0

    def _on_predictions(self, msg: FeedbackPredictions, key: str) -> None:
        rows, cols = self.shape
        for table in (msg.p, msg.kappa):
            if len(table) != rows or any(len(row) != cols for row in table):
                self.bus.reject(key, f"predictions are not {rows} x {cols}")
                return
        with self._changed:
            if self.latest is None or msg.seq > self.latest.seq:
                self.latest = msg
            self._changed.notify_all()

    def send_features(self, table: FeatureTable) -> None:
        self.features = table
        self.bus.publish(self.bus.keys.features(self.spec.robot), table)

    def send_values(self, snapshot: ValueSnapshot) -> None:
        self.snapshot = snapshot
        self.bus.publish(self.bus.keys.values(self.spec.robot), snapshot)

    def _resend(self) -> None:
        if self.features is not None:
            self.bus.publish(self.bus.keys.features(self.spec.robot), self.features)
        if self.snapshot is not None:
            self.bus.publish(self.bus.keys.values(self.spec.robot), self.snapshot)

    def predictions(self, labels: int, values_seq: int, wait: bool) -> FeedbackPredictions | None:
        if not (wait and self.waiting):
            with self._changed:
                msg = self.latest
            if msg is None or msg.seq <= self.taken_seq:
                return None
            self.taken_seq = msg.seq
            return msg
        try:
            return self._wait_for(labels, values_seq)
        finally:
            if values_seq == self.spec.start_after_snapshots:  # a late robot has started
                self._stop_watching_others()

    def _wait_for(self, labels: int, values_seq: int) -> FeedbackPredictions | None:
        """Repeatable mode: the predictions of exactly these labels and this snapshot, waited
        for (bounded: a robot waiting to start late waits as long as the others go on)."""
        start = time.monotonic()
        resend_at = start + RESEND_EVERY_S
        mismatch_since: float | None = None
        with self._changed:
            while True:
                msg = self.latest
                if msg is not None and (msg.labels_used, msg.values_seq) == (labels, values_seq):
                    self.taken_seq = msg.seq
                    return msg
                now = time.monotonic()
                if msg is not None and msg.values_seq == values_seq:
                    mismatch_since = mismatch_since or now
                else:
                    mismatch_since = None
                lost = mismatch_since is not None and now - mismatch_since > MISMATCH_GRACE_S
                if lost or now - max(start, self.others_moved) > REPEATABLE_WAIT_S:
                    break
                if now >= resend_at:
                    resend_at = now + RESEND_EVERY_S
                    self._resend()
                self._changed.wait(0.25)
        self.waiting = False
        log.warning(
            "robot %s: the feedback model's predictions for %d labels and snapshot %d did not "
            "come within %.0f s (the trainer restarted or is overloaded): going on with the "
            "latest, and this run may not repeat exactly",
            self.spec.robot,
            labels,
            values_seq,
            time.monotonic() - start,
        )
        self.taken_seq = msg.seq if msg is not None else -1
        return msg


class BusEvents:
    """Step events and episode summaries on the study's keys."""

    def __init__(self, bus: Bus, robot: str) -> None:
        self.bus, self.robot = bus, robot
        self.step_key = bus.keys.step_event(robot)
        self.episode_key = bus.keys.episode(robot)
        self.taken_key = bus.keys.taken_labels(robot)
        self.sent: dict[int, bytes] = {}
        """The episode summaries sent, encoded, by episode (sent again to a collector that
        lacks one)."""
        self.taken: dict[str, FeedbackLabel] = {}
        """The teacher's answers taken in and not yet held by every collector, by id (sent
        again to a collector that lacks one)."""
        self.confirmed: dict[str, str | None] = {}
        """The answers the last round of receipts found every collector holding, and so
        forgot but for their ids (label id -> query id); each round replaces them."""
        self.refused: set[str] = set()
        """The ids of labels refused (left out of every collector's results), until every
        collector has been told."""
        self.collectors: set[str] = set()
        """The collectors of results met so far (waited for when the robot is done)."""
        self.queries_sent: set[str] = set()
        """The ids of the queries sent (`asked`) whose answer, if it has one, not every
        collector holds yet: those answered and confirmed are forgotten, so that this holds
        the queries in flight and those never answered, not every query of a long run."""
        self.done = False
        """Set once the robot is done (`confirm_delivery`): from then on its receipt requests
        name its unanswered queries (before, their answers may still come)."""

    def step_event(
        self, episode: int, step: int, clock: int, state: int, action: int, out: Transition
    ) -> None:
        self.bus.publish(
            self.step_key,
            StepEvent(
                robot=self.robot,
                episode=episode,
                step=step,
                total_steps=clock,
                state=state,
                action=action,
                reward=out.reward,
                next_state=out.state,
                terminated=out.terminated,
                truncated=out.truncated,
                hazard=out.hazard,
            ),
        )

    def episode(self, summary: EpisodeSummary) -> None:
        payload = encode(summary)
        self.sent[summary.episode] = payload
        self.bus.publish_encoded(self.episode_key, payload, EpisodeSummary)
        if len(self.sent) >= CONFIRM_EVERY and self.collectors:
            self.forget_confirmed()

    def forget_confirmed(self) -> None:
        """Ask every collector met so far what it holds, and forget the summaries and answers
        all of them have, the queries those answer, and the refusals the round told them of:
        what a robot keeps stays bounded over a long run (in flight, or never answered). If
        one does not answer, nothing is forgotten: the end's receipts send it what it lacks."""
        refused = sorted(self.refused)  # what this round's requests tell the collectors
        receipts = [r for name, r in self.receipts(refused).items() if name in self.collectors]
        if len(receipts) < len(self.collectors):
            return
        held = set.intersection(*(set(r.episodes) for r in receipts))
        missing = set().union(*(r.labels_missing for r in receipts))
        for episode in held & set(self.sent):
            del self.sent[episode]
        self.confirmed = {}
        for label_id in [i for i in self.taken if i not in missing and i not in self.refused]:
            query = self.taken.pop(label_id).query_id
            self.confirmed[label_id] = query
            if query is not None:
                self.queries_sent.discard(query)
        # Every collector has these refusals (a label refused once is never taken in: one
        # that comes again is refused, and sent, again).
        self.refused.difference_update(refused)

    def asked(self, query_id: str) -> None:
        """A query was sent (the first time): it is open until its answer is confirmed."""
        self.queries_sent.add(query_id)

    def took(self, label: FeedbackLabel) -> None:
        self.taken[label.label_id] = label

    def refuse(self, label: FeedbackLabel, taken: bool = False) -> None:
        """Leave `label` out of the results; `taken`: an answer taken in before (it came too
        late to be applied), whose query is open again even if its answer was confirmed."""
        self.refused.add(label.label_id)
        if taken and label.query_id is not None:
            self.queries_sent.add(label.query_id)

    def unanswered(self) -> list[str]:
        """Of `queries_sent`, those with no answer taken in and kept."""
        answered = {label.query_id for i, label in self.taken.items() if i not in self.refused}
        answered |= {query for i, query in self.confirmed.items() if i not in self.refused}
        return sorted(self.queries_sent - answered)

    def receipts(self, refused: list[str] | None = None) -> dict[str, Receipt]:
        """The receipt of every collector that answers now, by collector (`refused`: the
        refusals to name, by default all)."""
        key = self.bus.keys.receipt("*", self.robot)
        taken = [i for i in self.taken if i not in self.refused]
        request = ReceiptRequest(
            robot=self.robot,
            labels_taken=taken,
            labels_refused=sorted(self.refused) if refused is None else refused,
            queries_unanswered=self.unanswered() if self.done else [],
        )
        replies = self.bus.request_all(key, request, Receipt, RECEIPT_TIMEOUT_S)
        return {r.collector: r for r in replies if r.robot == self.robot}

    def note_collectors(self) -> None:
        """Remember the collectors up now: one that does not answer when the robot is done
        (slow, or restarting) is waited for too."""
        self.collectors |= set(self.receipts())

    def confirm_delivery(
        self, wait_s: float = DELIVERY_WAIT_S, each_round: Callable[[], None] | None = None
    ) -> bool:
        """Before the robot's process ends: until every collector of results holds each
        episode summary sent (a message still queued when a process ends is lost), ask each
        for a receipt and send again what it lacks (`each_round` first: the robot refuses
        answers that came too late). False, with a warning, if `wait_s` passed without
        progress."""
        self.done = True
        pending = set(self.collectors)
        lacking_before = -1
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            if each_round is not None:
                each_round()
            receipts = self.receipts()
            pending |= set(receipts)
            lacking_now = 0
            for collector, receipt in receipts.items():
                lacking = sorted(set(self.sent) - set(receipt.episodes))
                labels = [self.taken[i] for i in receipt.labels_missing if i in self.taken]
                if not lacking and not labels:
                    pending.discard(collector)
                    continue
                lacking_now += len(lacking) + len(labels)
                log.info(
                    "robot %s: %s lacks %d episode summaries and %d labels: sending them again",
                    self.robot,
                    collector,
                    len(lacking),
                    len(labels),
                )
                for episode in lacking:
                    self.bus.publish_encoded(self.episode_key, self.sent[episode], EpisodeSummary)
                for start in range(0, len(labels), TAKEN_LABELS_CHUNK):
                    chunk = labels[start : start + TAKEN_LABELS_CHUNK]
                    self.bus.publish(self.taken_key, TakenLabels(robot=self.robot, labels=chunk))
            if not pending:
                return True
            if lacking_now != lacking_before:  # progress: the full wait again
                deadline = time.monotonic() + wait_s
                lacking_before = lacking_now
            time.sleep(0.5)
        log.warning(
            "robot %s: %s did not confirm its %d episode summaries within %.0f s",
            self.robot,
            ", ".join(sorted(pending)),
            len(self.sent),
            wait_s,
        )
        return False


class Robot(RobotCore):
    """A robot whose ports are the bus."""

    def __init__(
        self,
        bus: Bus,
        spec: RobotRun,
        env: EnvDescription,
        store: CheckpointStore | None = None,
        outside_env: bool = False,
    ) -> None:
        from services.learner.conditions import condition_class

        self.bus = bus
        self.bus_events = BusEvents(bus, spec.robot)
        condition = condition_class(spec.condition)
        self.bus_teacher = (
            BusTeacher(
                bus, spec, unanswered=partial(keep_env, bus, spec), asked=self.bus_events.asked
            )
            if condition.uses_teacher
            else None
        )
        self.bus_model = (
            BusModel(bus, spec, (env.n_states, env.n_actions)) if condition.uses_model else None
        )
        ports = Ports(
            env=BusEnv(bus, spec, outside_env),
            teacher=self.bus_teacher,
            model=self.bus_model,
            events=self.bus_events,
        )
        inbox = LabelInbox(on_taken=self.bus_events.took, on_refused=self.bus_events.refuse)
        super().__init__(spec, env, ports, inbox, store)

    def connect(self) -> None:
        self.bus_events.note_collectors()
        if self.bus_teacher is not None:
            self.bus_teacher.connect(self._on_label)
        if self.bus_model is not None:
            self.bus_model.connect()
            self.start_model()

    def refuse_late_labels(self) -> None:
        """Answers that arrive after the last episode, or were not due by its end, are applied
        nowhere: refused, so that no collector counts them."""
        for label in self.inbox.take_rest():
            self.bus_events.refuse(label, taken=True)
            key = self.bus.keys.label(label.teacher, label.robot)
            self.bus.reject(key, "an answer after the robot's last episode", label.label_id)

    def fits(self, label: FeedbackLabel, key: str) -> bool:
        """Whether the label is this robot's to take: from the study's teacher, on that
        teacher's key, for this robot, of a state and action it has. One that is not is
        rejected with the reason (on the errors key) and left out of the results."""
        reason = self.refusal(label, key)
        if reason is None:
            return True
        self.bus_events.refuse(label)
        self.bus.reject(key, reason, label.label_id)
        return False

    def refusal(self, label: FeedbackLabel, key: str) -> str | None:
        key_teacher, key_robot = segment(key, -3), segment(key, -1)
        if label.teacher != key_teacher:
            return f"label from teacher {label.teacher!r} on teacher {key_teacher!r}'s key"
        if label.robot != self.name or key_robot != self.name:
            return f"label for robot {label.robot!r} on robot {key_robot!r}'s key"
        if label.teacher != self.spec.teacher:
            named = self.spec.teacher or "no teacher"
            return f"label from teacher {label.teacher!r}: the study names {named}"
        if label.state >= self.env.n_states or label.action >= self.env.n_actions:
            return (
                f"label for state {label.state}, action {label.action}: outside "
                f"{self.env.n_states} states x {self.env.n_actions} actions"
            )
        return None

    def _on_label(self, label: FeedbackLabel, key: str) -> None:
        if self.fits(label, key):
            self.inbox.on_label(label, key)

    def catch_up_labels(self) -> None:
        """After a restart: take the labels the teacher gave while this robot was down."""
        if self.resumed_since is None or not self.uses_teacher or self.spec.teacher is None:
            return
        key = self.bus.keys.labels_given(self.spec.teacher, self.name)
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


def run(
    bus: Bus, spec: RobotRun, checkpoints: Path | None = None, outside_env: bool = False
) -> PolicyShapingAgent:
    """Run the robot's episodes to the end; returns the trained agent. With a checkpoint
    folder, resume where a previous run of the same robot stopped. With `outside_env`, a lost
    simulator (an outside program) is waited for however long it takes to join again."""
    robot = spec.robot
    status = bus.keys.robot_status(robot)
    bus.publish(
        status,
        RobotStatus(robot=robot, phase="starting", episodes_done=0, episodes_total=spec.episodes),
    )
    env = describe(bus, spec)
    store = CheckpointStore(checkpoints, robot) if checkpoints is not None else None
    learner = Robot(bus, spec, env, store, outside_env)
    first = learner.restore()
    learner.connect()
    learner.catch_up_labels()
    bus.publish(
        status,
        RobotStatus(
            robot=robot, phase="running", episodes_done=first, episodes_total=spec.episodes
        ),
    )
    mode = "repeatable" if learner.repeatable else "wall-clock"
    log.info(
        "robot %s: %s on %s, %d episodes (%s)",
        robot,
        spec.condition,
        env.env_id,
        spec.episodes,
        mode,
    )
    agent = learner.run(first)
    bus.publish(
        status,
        RobotStatus(
            robot=robot, phase="done", episodes_done=spec.episodes, episodes_total=spec.episodes
        ),
    )
    learner.bus_events.confirm_delivery(each_round=learner.refuse_late_labels)
    log.info(
        "robot %s: done (%d steps, %d duplicate labels ignored)",
        robot,
        learner.clock,
        learner.inbox.duplicates,
    )
    return agent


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
