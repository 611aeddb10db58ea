"""The trainer service: learns the feedback model φ of each robot's teacher and publishes it.

Per robot it keeps the learner's feature table and latest values and the teacher's labels. Zenoh
callbacks only record what arrived and mark the robot dirty; one worker thread takes the dirty
robots, refits φ when new labels came (once for a whole burst), predicts p and κ over all states
with the latest values, and publishes them (also when only the values changed). Before labels of
both kinds the predictions are the uniform start, p = 0.5 and κ = 0, published all the same so the
learner knows the trainer is up. Predictions are numbered per robot from the trainer's start time
in ms, so a restarted trainer's are newer than its predecessor's; p and κ are rounded to 6
decimals.

With a teacher named (an oracle), the worker asks it once per robot for its policy and, after each
fit, publishes a `ModelReport`: φ's accuracy and calibration against the teacher's approval.

With `scope = "teacher"` the robots of a team (one task, one teacher) share their labels: each
robot's model is its view of the team's `TeacherPool` (services/trainer/shared.py says by which
rule), and, synchronised, a robot's predictions after its k-th snapshot wait until every other
robot of its team has sent its k-th snapshot or is done (its status says so).
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import zenoh
from numpy.typing import NDArray

from schemas import DecodeError
from schemas.keys import segment
from schemas.messages import (
    FeatureTable,
    FeedbackLabel,
    FeedbackPredictions,
    FleetProgress,
    LabelsReply,
    LabelsRequest,
    ModelReport,
    RobotStatus,
    TeacherPolicy,
    TeacherPolicyRequest,
    TeacherStatus,
    ValueSnapshot,
)
from schemas.study import TrainerRun, TrainerSpec, field_default
from services.bus import Bus, RemoteError, RequestTimeout
from services.trainer.model import (
    FeedbackModel,
    Label,
    learn_and_predict,
    model_report,
)
from services.trainer.shared import TeacherPool, teams_of

log = logging.getLogger(__name__)

MAX_WAITING_LABELS = 10_000
"""Labels kept for robots whose feature table has not arrived yet; more are rejected."""
MAX_PAIRS = 1_000_000
"""Largest states × actions a robot may have (its predictions are ~40 MB of JSON then)."""
POLICY_TIMEOUT_S = 5.0
"""How long one request for the teacher's policy may take."""
POLICY_RETRY_S = (1.0, 30.0)
"""First and longest wait before asking the teacher for its policy again (doubling)."""
IDLE_WAKE_S = 0.5
"""The worker wakes at least this often (to see the stop flag and policy retries)."""

FloatArray = NDArray[np.float64]


class InvalidInputError(ValueError):
    """A message that is well-formed but cannot be used (wrong size, out of range)."""


def check_options(spec: TrainerSpec) -> None:
    """Raise ValueError with a reason if the classifier's options are invalid."""
    try:
        FeedbackModel(1, 1, classifier=spec.classifier, **spec.options)
    except TypeError as exc:  # an option of the wrong type
        raise ValueError(f"invalid classifier option: {exc}") from None


@dataclass
class RobotModel:
    """Everything the trainer knows about one robot. Fields marked (lock) change under the
    trainer's lock; the model itself is touched only by the worker."""

    robot: str
    features: FloatArray
    n_actions: int
    model: FeedbackModel
    values: FloatArray
    """Latest v_s for every state (lock); zeros before any snapshot."""
    values_seq: int = -1
    """The snapshot `values` came from (lock); -1: none yet."""
    known_states: list[int] | None = None
    """The robot's known states from the latest snapshot (lock)."""
    new_labels: list[Label] = field(default_factory=list)
    """Accepted labels not yet given to the model (lock)."""
    label_ids: set[str] = field(default_factory=set)
    """Ids of the labels seen, so a label received twice counts once (lock)."""
    seq: int = 0
    """Number of the next predictions published (worker)."""
    fit_ms: float = 0.0
    """Milliseconds the last fit and prediction took."""
    policy: TeacherPolicy | None = None
    """The teacher's policy, once fetched (worker)."""
    policy_next_try: float = 0.0
    policy_wait_s: float = POLICY_RETRY_S[0]
    report_due: bool = False
    """A report is to be published after the next prediction (worker)."""
    pool: TeacherPool | None = None
    """With scope teacher: the labels of the robot's team, of which its model is a view."""
    blocked: bool = False
    """Its predictions wait for the other robots of its team to reach its snapshot (lock)."""
    snapshot_at: int = 0
    """A teacher of limited time: the fleet's clock at its latest snapshot (lock)."""

    @property
    def n_states(self) -> int:
        return int(self.features.shape[0])

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.n_states, int(self.features.shape[1]), self.n_actions


class Trainer:
    """The trainer's state: one `RobotModel` per robot, the dirty set and the worker."""

    def __init__(
        self,
        bus: Bus,
        spec: TrainerSpec,
        threshold: float,
        teacher: str | None,
        teams: list[list[str]] | None = None,
        synchronised: bool = False,
        fleet: bool = False,
    ) -> None:
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"threshold must lie in [0, 1], not {threshold}")
        check_options(spec)
        self.bus = bus
        self.spec = spec
        self.threshold = threshold
        self.teacher = teacher
        self.robots: dict[str, RobotModel] = {}
        self.team_of = teams_of(teams or [])
        """With scope teacher: robot → its team in the study's roster."""
        self.pools = [TeacherPool(tuple(team), synchronised) for team in teams or []]
        """With scope teacher: the roster's team pools."""
        self.fleet = fleet and synchronised
        """A teacher of limited time: the pools' clock is the fleet's (TrainerRun.fleet)."""
        self.fleet_progress: dict[str, tuple[int | None, int]] = {}
        """A teacher of limited time: per robot, the earliest fleet time it can next receive a
        label (None: done) and the labels it had been given, as the teacher last said (lock)."""
        self.fleet_received: dict[str, int] = {}
        """A teacher of limited time: per robot, the labels of it this trainer has (lock)."""
        self.tables: dict[str, TeacherPool] = {}
        """With scope teacher: the pool of the robots with each feature table (a robot in no
        team joins the one of its table: a roster's as a guest, or one of its own)."""
        self.waiting: deque[tuple[FeedbackLabel, str]] = deque()
        """Labels (with their key) for robots that have no feature table yet."""
        self.dropped_waiting = 0
        """Waiting labels dropped, oldest first, once MAX_WAITING_LABELS waited."""
        self.predictions_published = 0
        self.fits = 0
        self.first_seq = time.time_ns() // 1_000_000
        """Predictions are numbered from the start time in ms, so that a restarted trainer's
        are newer than its predecessor's to a learner that keeps the highest seq."""
        self.gone: set[str] = set()
        """Team members the teacher says are done that this trainer never saw (it started
        anew after they ended): their labels are to be asked of the teacher (lock)."""
        self._gone_next_try = 0.0
        self._gone_wait_s = POLICY_RETRY_S[0]
        self.gone_caught: set[str] = set()
        """Those of `gone` whose labels are in their pool (lock)."""
        self._dirty: set[str] = set()
        self._changed = threading.Condition()
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None

    # -- callbacks (Zenoh threads): record and mark dirty ------------------------------------

    def on_features(self, table: FeatureTable, key: str) -> None:
        try:
            robot = self._robot_of(key, -2, table.robot)
            features = np.asarray(table.features, dtype=np.float64)
            if features.ndim != 2 or features.shape[0] == 0 or features.shape[1] == 0:
                raise InvalidInputError(
                    "features must be one non-empty row of equal length per state"
                )
            if features.shape[0] * table.n_actions > MAX_PAIRS:
                raise InvalidInputError(
                    f"{features.shape[0]} states × {table.n_actions} actions is more than "
                    f"the {MAX_PAIRS} pairs a trainer models"
                )
        except (InvalidInputError, ValueError) as exc:
            self.bus.reject(key, str(exc))
            return
        shape = (features.shape[0], features.shape[1], table.n_actions)
        with self._changed:
            known = self.robots.get(robot)
            if known is not None and known.shape == shape:
                return  # the learner's periodic repeat
            seq = known.seq if known is not None else self.first_seq
            model = FeedbackModel(
                table.n_actions,
                features.shape[1],
                classifier=self.spec.classifier,
                **self.spec.options,
            )
            entry = RobotModel(
                robot=robot,
                features=features,
                n_actions=table.n_actions,
                model=model,
                values=np.zeros(features.shape[0]),
                seq=seq,
            )
            if self.spec.scope == "teacher":
                entry.pool = self._pool_of(robot, features, table.n_actions)
                entry.pool.join(robot)
            self.robots[robot] = entry
            self.gone.discard(robot)
            self._dirty.add(robot)
            waiting = [item for item in self.waiting if item[0].robot == robot]
            self.waiting = deque(item for item in self.waiting if item[0].robot != robot)
            self._changed.notify()
        if known is None:
            log.info("robot %s: %d states × %d actions", robot, shape[0], shape[2])
        else:
            log.warning(
                "robot %s: new feature table %s (was %s), model reset", robot, shape, known.shape
            )
        for label, label_key in waiting:
            self.on_label(label, label_key)

    def on_values(self, snapshot: ValueSnapshot, key: str) -> None:
        try:
            robot = self._robot_of(key, -2, snapshot.robot)
        except InvalidInputError as exc:
            self.bus.reject(key, str(exc))
            return
        with self._changed:
            entry = self.robots.get(robot)
            if entry is None:
                log.debug("robot %s: values before its feature table, dropped", robot)
                return
            if len(snapshot.values) != entry.n_states:
                reason = (
                    f"{len(snapshot.values)} values for robot {robot}, which has "
                    f"{entry.n_states} states"
                )
            elif any(not 0 <= s < entry.n_states for s in snapshot.known_states):
                reason = f"known_states of robot {robot} outside 0..{entry.n_states - 1}"
            elif self.fleet and entry.pool is not None and snapshot.fleet_time is None:
                reason = f"a snapshot of robot {robot} without the fleet's clock (fleet_time)"
            else:
                reason = ""
                entry.values = np.asarray(snapshot.values, dtype=np.float64)
                entry.values_seq = snapshot.seq
                entry.known_states = sorted(set(snapshot.known_states))
                entry.snapshot_at = snapshot.fleet_time or 0  # (required with a fleet)
                self._dirty.add(robot)
                if entry.pool is not None:
                    entry.pool.at_snapshot(robot, snapshot.seq)
                    self._unblock(entry.pool)
                self._changed.notify()
        if reason:
            self.bus.reject(key, reason)

    def on_label(self, label: FeedbackLabel, key: str) -> None:
        try:
            robot = self._robot_of(key, -1, label.robot)
        except InvalidInputError as exc:
            self.bus.reject(key, str(exc))
            return
        reason = ""
        with self._changed:
            entry = self.robots.get(robot)
            if entry is None:
                # Most are labels of robots that use no model (policy shaping, AMPS): the
                # oldest give way, counted, rather than each being reported as an error.
                if len(self.waiting) >= MAX_WAITING_LABELS:
                    self.waiting.popleft()
                    self.dropped_waiting += 1
                    if self.dropped_waiting == 1:
                        log.info(
                            "more than %d labels of robots without a feature table (robots "
                            "that use no model): the oldest are dropped",
                            MAX_WAITING_LABELS,
                        )
                self.waiting.append((label, key))
                log.debug("robot %s: label waits for the feature table", robot)
                return
            elif label.label_id in entry.label_ids:
                return
            elif label.state >= entry.n_states:
                reason = f"state {label.state} outside robot {robot}'s 0..{entry.n_states - 1}"
            elif label.action >= entry.n_actions:
                reason = f"action {label.action} outside robot {robot}'s 0..{entry.n_actions - 1}"
            elif self.fleet and entry.pool is not None and label.fleet_time is None:
                reason = f"a label for robot {robot} without the fleet's clock (fleet_time)"
            else:
                entry.label_ids.add(label.label_id)
                if label.label is None:
                    return
                value = float(entry.values[label.state])
                learnt = Label(label.state, label.action, value, label.label)
                if entry.pool is None:
                    entry.new_labels.append(learnt)
                elif self.fleet:  # placed by the fleet's clock; the team may wait for it
                    entry.pool.add(robot, learnt, label.fleet_time or 0)  # (required)
                    self.fleet_received[robot] = self.fleet_received.get(robot, 0) + 1
                    self._unblock(entry.pool)
                else:
                    entry.pool.add(robot, learnt)
                    pool = entry.pool  # the views that take it at once
                    self._dirty.update(
                        r for r in pool.robots if r in self.robots and not pool.synchronised_view(r)
                    )
                self._dirty.add(robot)
                self._changed.notify()
        if reason:
            self.bus.reject(key, reason)

    def on_status(self, status: RobotStatus, key: str) -> None:
        """A robot that is done (or failed) holds back no other robot of its team."""
        if status.phase not in ("done", "failed"):
            return
        try:
            robot = self._robot_of(key, -2, status.robot)
        except InvalidInputError as exc:
            self.bus.reject(key, str(exc))
            return
        with self._changed:
            entry = self.robots.get(robot)
            pool = entry.pool if entry is not None else self._roster_pool(robot)
            if pool is not None:
                self._finish(robot, pool)
                self._changed.notify()

    def on_teacher_status(self, status: TeacherStatus, _key: str) -> None:
        """The robots the teacher heard say they are done: a trainer started anew mid-study
        never heard them say it, and their team would wait for them for ever."""
        if not status.robots_done:
            return
        with self._changed:
            for robot in status.robots_done:
                pool = self._roster_pool(robot)
                if pool is not None and robot not in pool.done:
                    self._finish(robot, pool)
            self._changed.notify()

    def _finish(self, robot: str, pool: TeacherPool) -> None:
        """`robot` is done (lock): it holds its team back no more, and if this trainer never
        saw it (it started anew after the robot ended), its labels are to be asked of the
        teacher (`gone`)."""
        pool.finish(robot)
        if robot not in self.robots and not pool.given.get(robot):
            self.gone.add(robot)
        self._unblock(pool)

    def on_fleet(self, progress: FleetProgress, _key: str) -> None:
        """A teacher of limited time says how far each robot of its fleet has got."""
        with self._changed:
            for robot, at, labels in zip(
                progress.robots, progress.progress, progress.labels, strict=True
            ):
                self.fleet_progress[robot] = (at, labels)
            for pool in self.pools:
                self._unblock(pool)
            self._changed.notify()

    def _fleet_ready(self, robot: str, pool: TeacherPool, at: int) -> bool:
        """Whether `robot`'s view after its snapshot at fleet time `at` can be made: every
        other robot of its team is done, or can next receive a label at `at` or later, and
        this trainer has every label it had been given (lock)."""
        if not pool.synchronised_view(robot):
            return True
        for other in pool.members:
            if other == robot or other in pool.done:
                continue
            said = self.fleet_progress.get(other)
            if said is None:
                return False
            progress, labels = said
            if self.fleet_received.get(other, 0) < labels:
                return False
            if progress is not None and progress < at:
                return False
        return True

    def _roster_pool(self, robot: str) -> TeacherPool | None:
        team = self.team_of.get(robot)
        return None if team is None else self.pools[team]

    def _pool_of(self, robot: str, features: FloatArray, n_actions: int) -> TeacherPool:
        """The robot's team pool (lock): its roster's, else that of the robots with the same
        feature table (a roster's, which it joins as a guest, or a new one)."""
        digest = hashlib.sha256(features.tobytes()).hexdigest()[:16]
        table = f"{features.shape[0]}x{features.shape[1]}x{n_actions}-{digest}"
        pool = self._roster_pool(robot)
        if pool is not None:
            self.tables.setdefault(table, pool)
            return pool
        return self.tables.setdefault(table, TeacherPool())

    def _unblock(self, pool: TeacherPool) -> None:
        """Mark the team's robots whose predictions wait dirty, to see if they can go (lock)."""
        for other in pool.robots:
            entry = self.robots.get(other)
            if entry is not None and entry.blocked:
                self._dirty.add(other)

    @staticmethod
    def _robot_of(key: str, index: int, robot: str) -> str:
        """The robot named by the key, which must be the message's."""
        named = segment(key, index)
        if named != robot:
            raise InvalidInputError(f"message for robot {robot!r} sent on {key}")
        return robot

    def subscribe(self) -> list[zenoh.Subscriber[None]]:
        """Listen to what the trainer learns from; the subscribers, to undeclare."""
        keys, bus = self.bus.keys, self.bus
        subscribers = [
            bus.subscribe(keys.features("*"), FeatureTable, self.on_features),
            bus.subscribe(keys.values("*"), ValueSnapshot, self.on_values),
            bus.subscribe(keys.label("*", "*"), FeedbackLabel, self.on_label),
        ]
        if self.spec.scope == "teacher":
            subscribers.append(bus.subscribe(keys.robot_status("*"), RobotStatus, self.on_status))
            teacher = keys.teacher_status(self.teacher or "*")
            subscribers.append(bus.subscribe(teacher, TeacherStatus, self.on_teacher_status))
        if self.fleet:
            teacher = keys.fleet_progress(self.teacher or "*")
            subscribers.append(bus.subscribe(teacher, FleetProgress, self.on_fleet))
        return subscribers

    # -- worker -------------------------------------------------------------------------------

    def start(self) -> None:
        self._worker = threading.Thread(target=self._work, name="trainer-worker", daemon=True)
        self._worker.start()

    def stop(self) -> None:
        self._stop.set()
        with self._changed:
            self._changed.notify()
        if self._worker is not None:
            self._worker.join(timeout=10.0)
            if self._worker.is_alive():
                log.warning("the trainer's worker did not stop within 10 s")

    def _work(self) -> None:
        while not self._stop.is_set():
            with self._changed:
                if not self._dirty:
                    self._changed.wait(IDLE_WAKE_S)
                dirty = sorted(self._dirty)
                self._dirty.clear()
            for robot in dirty:
                if self._stop.is_set():
                    return
                try:
                    self.refresh(robot)
                except zenoh.ZError:
                    if not self._stop.is_set():
                        log.exception("robot %s: cannot publish the predictions", robot)
                except Exception:
                    log.exception("robot %s: fit or prediction failed", robot)
            if self.teacher is not None and not self._stop.is_set():
                self._fetch_policies()
                self._catch_up_gone()

    def refresh(self, robot: str) -> None:
        """Refit on new labels (if any), predict over all states, publish (worker only)."""
        with self._changed:
            entry = self.robots[robot]
            values, values_seq = entry.values, entry.values_seq
            known = entry.known_states
            own = 0
            team: list[tuple[int, int, int, int]] = []
            if entry.pool is None:
                labels, entry.new_labels = entry.new_labels, []
            else:
                if self.fleet:
                    snapshot = entry.snapshot_at
                    entry.blocked = not self._fleet_ready(robot, entry.pool, snapshot)
                else:
                    snapshot = max(values_seq, 0)
                    entry.blocked = not entry.pool.ready(robot, snapshot)
                if entry.blocked:
                    return
                labels = entry.pool.take(robot, snapshot)
                own = entry.pool.own(robot)
                team = entry.pool.team_counts(robot)
        start = time.perf_counter()
        fitted_on = entry.model.fitted_on
        p, kappa, problems = learn_and_predict(entry.model, entry.features, labels, values)
        for problem in problems:
            log.warning("robot %s: label not used: %s", robot, problem)
        fitted = entry.model.fitted_on != fitted_on
        if fitted:
            self.fits += 1
            entry.report_due = True
            entry.fit_ms = (time.perf_counter() - start) * 1e3
        message = FeedbackPredictions(
            robot=robot,
            trainer=self.spec.name,
            seq=entry.seq,
            values_seq=values_seq,
            labels_used=entry.model.n_labels if entry.pool is None else own,
            classifier=self.spec.classifier,
            p=p.tolist(),
            kappa=kappa.tolist(),
            team_labels=team,
        )
        self.bus.publish(self.bus.keys.predictions(self.spec.name, robot), message)
        entry.seq += 1
        self.predictions_published += 1
        if fitted:
            log.debug(
                "robot %s: fitted on %d labels (+%d) in %.1f ms",
                robot,
                entry.model.n_labels,
                len(labels),
                entry.fit_ms,
            )
        if entry.report_due:
            self.bus.publish(
                self.bus.keys.model_report(self.spec.name, robot),
                self.report(entry, p, kappa, known),
            )
            entry.report_due = False

    def report(
        self, entry: RobotModel, p: FloatArray, kappa: FloatArray, known: list[int] | None
    ) -> ModelReport:
        """φ against the teacher's approval (when its policy is known), and its confident share."""
        return model_report(
            entry.robot,
            self.spec.name,
            entry.model.n_labels,
            p,
            kappa,
            known,
            entry.policy,
            self.threshold,
            entry.fit_ms,
        )

    def _fetch_policies(self) -> None:
        """Ask the teacher for its policy for each robot that lacks one and is due (worker)."""
        assert self.teacher is not None
        now = time.monotonic()
        with self._changed:
            due = [e for e in self.robots.values() if e.policy is None and e.policy_next_try <= now]
        for entry in due:
            key = self.bus.keys.teacher_policy(self.teacher, entry.robot)
            try:
                policy = self.bus.request(
                    key, TeacherPolicyRequest(robot=entry.robot), TeacherPolicy, POLICY_TIMEOUT_S
                )
                problem = self._check_policy(entry, policy)
            except (RemoteError, RequestTimeout, DecodeError, zenoh.ZError) as exc:
                problem = str(exc)
            if problem:
                log.info(
                    "robot %s: no policy from teacher %s yet (%s); retrying in %.0f s",
                    entry.robot,
                    self.teacher,
                    problem,
                    entry.policy_wait_s,
                )
                entry.policy_next_try = time.monotonic() + entry.policy_wait_s
                entry.policy_wait_s = min(2 * entry.policy_wait_s, POLICY_RETRY_S[1])
                continue
            entry.policy = policy
            entry.report_due = entry.model.n_labels > 0
            log.info(
                "robot %s: %s policy of teacher %s fetched", entry.robot, policy.kind, self.teacher
            )
            self._catch_up_labels(entry.robot)
            if entry.report_due:
                with self._changed:
                    self._dirty.add(entry.robot)

    def _catch_up_gone(self) -> None:
        """The labels the teacher gave team members that ended before this trainer started
        (`gone`), into their team's pool, so the per-teacher model keeps what they were taught
        across the trainer's own restart (worker). Each label takes the value its state has for
        a robot of the team that is here (the robot it was given to has gone, and its values
        with it)."""
        assert self.teacher is not None
        now = time.monotonic()
        with self._changed:
            if not self.gone or now < self._gone_next_try:
                return
            todo = sorted(self.gone)
        for robot in todo:
            with self._changed:
                pool = self._roster_pool(robot)
                here = next((e for e in self.robots.values() if pool and e.pool is pool), None)
            if pool is None or here is None:
                continue  # no robot of its team here yet: later
            reply = self._labels_given(robot)
            if reply is None:
                self._gone_next_try = time.monotonic() + self._gone_wait_s
                self._gone_wait_s = min(2 * self._gone_wait_s, POLICY_RETRY_S[1])
                return
            self._gone_wait_s = POLICY_RETRY_S[0]
            with self._changed:
                if robot not in self.gone:  # it came back (its feature table): not gone
                    continue
                self.gone.discard(robot)
                self.gone_caught.add(robot)
                taken = 0
                for label in reply.labels:
                    if label.robot != robot or label.label is None:
                        continue
                    if not (
                        0 <= label.state < here.n_states and 0 <= label.action < here.n_actions
                    ):
                        continue
                    value = float(here.values[label.state])
                    learnt = Label(label.state, label.action, value, label.label)
                    pool.add(robot, learnt, (label.fleet_time or 0) if self.fleet else None)
                    taken += 1
                self._dirty.update(r for r in pool.robots if r in self.robots)
                self._changed.notify()
            log.info(
                "robot %s (done before this trainer started): %d labels taken in", robot, taken
            )

    def _catch_up_labels(self, robot: str) -> None:
        """Learn from the labels the teacher gave before this trainer started (a restarted
        trainer does not start from nothing); each label id is counted once (worker)."""
        assert self.teacher is not None
        with self._changed:
            if robot in self.gone_caught:  # taken in while it was thought gone
                return
        reply = self._labels_given(robot)
        if reply is None:
            return
        label_key = self.bus.keys.label(self.teacher, robot)
        for label in reply.labels:
            self.on_label(label, label_key)
        if reply.labels:
            log.info("robot %s: %d earlier labels taken in", robot, len(reply.labels))

    def _labels_given(self, robot: str) -> LabelsReply | None:
        """Every label the teacher says it gave `robot`; None when it does not answer (worker)."""
        assert self.teacher is not None
        key = self.bus.keys.labels_given(self.teacher, robot)
        try:
            return self.bus.request(key, LabelsRequest(robot=robot, since=0.0), LabelsReply)
        except (RemoteError, RequestTimeout, DecodeError, zenoh.ZError) as exc:
            log.info("robot %s: no earlier labels from teacher %s (%s)", robot, self.teacher, exc)
            return None

    @staticmethod
    def _check_policy(entry: RobotModel, policy: TeacherPolicy) -> str:
        if len(policy.approved) != entry.n_states:
            return (
                f"its policy covers {len(policy.approved)} states, the robot has {entry.n_states}"
            )
        if any(not 0 <= s < entry.n_states for s in policy.relevant_states):
            return "its relevant states are out of range"
        if any(not 0 <= a < entry.n_actions for row in policy.approved for a in row):
            return "it approves actions out of range"
        return ""


def run(
    bus: Bus,
    spec: TrainerSpec,
    threshold: float = field_default(TrainerRun, "threshold"),
    teacher: str | None = None,
    stop: threading.Event | None = None,
    teams: list[list[str]] | None = None,
    synchronised: bool = False,
    fleet: bool = False,
) -> Trainer:
    """Train and publish the feedback models of the study's robots until `stop` is set (or
    forever); the worker is joined on the way out, also on KeyboardInterrupt. With scope
    teacher, `teams`, `synchronised` and `fleet` are the TrainerRun's."""
    trainer = Trainer(bus, spec, threshold, teacher, teams, synchronised, fleet)
    subscribers = trainer.subscribe()
    trainer.start()
    stop = stop or threading.Event()
    try:
        while not stop.wait(IDLE_WAKE_S):
            pass
    finally:
        # Stop listening first: no callback may run while the process winds down.
        for subscriber in subscribers:
            with contextlib.suppress(zenoh.ZError):
                subscriber.undeclare()
        trainer.stop()
    return trainer
