"""The oracle service: a headless teacher with the same wire behaviour as the console.

It answers the feedback queries of every robot of the study, one at a time, in arrival order.
For each robot it fetches the environment's true model from the sim once, builds its teacher
policy (optimal or cautious) and labels with consistency C_T and likelihood L_T. It also serves
its policy for evaluation (agreement, the teacher's path). With a teacher of limited time
(`teacher.answer_actions`) it is one teacher the robots share, in the fleet's clock
(`FleetDesk`, services/oracle/fleet.py): it listens to the robots' clocks too, publishes how far
each has got (`FleetProgress`, for one model per teacher) and serves its log at the end.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import OrderedDict, deque

from schemas import decode, encode
from schemas.keys import segment
from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    EnvModel,
    EnvModelRequest,
    ErrorReply,
    FeedbackLabel,
    FeedbackQuery,
    FleetLogRequest,
    FleetProgress,
    LabelsReply,
    LabelsRequest,
    Message,
    RobotClock,
    RobotStatus,
    TeacherPolicyRequest,
    TeacherStatus,
)
from schemas.study import FleetMember, TeacherSpec
from services.bus import Bus, RemoteError, RequestTimeout
from services.oracle import desk
from services.oracle.desk import RobotPolicy
from services.oracle.fleet import DECISIONS_KEPT, FleetDesk
from services.oracle.teacher import OracleTeacher

log = logging.getLogger(__name__)

LEDGER_PER_ROBOT = 2_000
"""Labels kept per robot for those who ask what was given (a restarted learner asks for those
since its last checkpoint, a restarted trainer for all): the last ones, so memory stays flat."""
ANSWERS_KEPT = 2_000
"""Answers remembered by query id, for queries asked again."""
STATUS_PERIOD_S = 2.0
LOG_WAIT_S = 5.0
"""A teacher of limited time: the longest its log waits for the messages that came before
(well within the 10 s the launcher waits for it)."""


Incoming = FeedbackQuery | AttentionRequest | AttentionRelease | RobotClock | RobotStatus


class Oracle:
    """The teacher's state: a policy and a labelling teacher per robot, and the query queue."""

    def __init__(
        self,
        bus: Bus,
        spec: TeacherSpec,
        seed: int = 0,
        fleet: list[FleetMember] | None = None,
    ) -> None:
        self.bus = bus
        self.spec = spec
        self.seed = seed
        self.queries: queue.Queue[Incoming | None] = queue.Queue()
        self.fleet: FleetDesk | None = None
        """A teacher of limited time: its queue in the fleet's clock."""
        if spec.answer_actions is not None:
            self.fleet = FleetDesk(spec, fleet or [], self.answer)
        self._progress: FleetProgress | None = None
        """The last FleetProgress published."""
        self.serving: AttentionRequest | None = None
        self.grants = 0
        self.given: dict[str, deque[tuple[float, bytes]]] = {}
        """Each robot's last LEDGER_PER_ROBOT labels, encoded (sent_at, payload): small."""
        self.policies: dict[str, RobotPolicy] = {}
        self.teachers: dict[str, OracleTeacher] = {}
        self.labels_given = 0
        self.answers: OrderedDict[str, FeedbackLabel] = OrderedDict()
        """The last ANSWERS_KEPT answers by query id: a query asked again gets the same label."""
        self._lock = threading.Lock()
        self._fleet_lock = threading.Lock()
        """Held while the fleet's queue changes (the worker) or is read (status, log)."""
        self._told: OrderedDict[int, Message] = OrderedDict()
        """The last decisions published (a teacher of limited time), to count each once."""
        self.robots_done: set[str] = set()
        """The robots that said they are done or failed, and have not started again since
        (`_done_lock`): its status says so, for a trainer started anew."""
        self._done_lock = threading.Lock()

    def policy_for(self, robot: str) -> RobotPolicy:
        """The teacher policy for a robot's environment (cached)."""
        with self._lock:
            if robot not in self.policies:
                model_msg = self.bus.request(
                    self.bus.keys.sim(robot, "model"), EnvModelRequest(robot=robot), EnvModel
                )
                self.policies[robot] = RobotPolicy(model_msg, self.spec)
                log.info("robot %s: %s teacher policy ready", robot, self.spec.policy)
            return self.policies[robot]

    def teacher_for(self, robot: str) -> OracleTeacher:
        if robot not in self.teachers:
            policy = self.policy_for(robot).policy
            self.teachers[robot] = desk.labelling_teacher(policy, self.spec, self.seed, robot)
        return self.teachers[robot]

    def on_message(self, message: Incoming, key: str) -> None:
        if isinstance(message, RobotStatus):
            if segment(key, -2) != message.robot:
                self.bus.reject(key, f"status of robot {message.robot!r} sent on {key}")
                return
            with self._done_lock:
                if message.phase in ("done", "failed"):
                    self.robots_done.add(message.robot)
                else:  # started again (a failed robot restarted)
                    self.robots_done.discard(message.robot)
            if self.fleet is None:
                return
        self.queries.put(message)

    def answer(self, query: FeedbackQuery) -> FeedbackLabel:
        return desk.answer(self.spec, lambda: self.teacher_for(query.robot), query)

    def on_request(self, request: AttentionRequest) -> None:
        """Grant at once when attending at the robot's clock (each robot has the oracle's
        attention in its own time); else say it is away."""
        decision = desk.decide(self.spec, request)
        if isinstance(decision, AttentionGrant):
            self.serving = request
            self.grants += 1
            self.bus.publish(self.bus.keys.grant(self.spec.name, request.robot), decision)
        else:
            self.bus.publish(self.bus.keys.attention_release(request.robot), decision)

    def on_release(self, release: AttentionRelease) -> None:
        """The robot is done with (or gave up) a request."""
        if release.by == self.spec.name:
            return
        if self.serving is not None and self.serving.request_id == release.request_id:
            self.serving = None

    def _keep(self, label: FeedbackLabel) -> None:
        """A label given: into its robot's ledger (for those who ask what was given), counted."""
        with self._lock:
            ledger = self.given.setdefault(label.robot, deque(maxlen=LEDGER_PER_ROBOT))
            ledger.append((label.sent_at, encode(label)))
        self.labels_given += label.label is not None

    def serve_queries(self) -> None:
        """Answer queries one at a time, in arrival order, until a None arrives."""
        while True:
            query = self.queries.get()
            if query is None:
                return
            if self.fleet is not None:
                try:
                    self.serve_fleet(query, self.fleet)
                finally:
                    self.queries.task_done()  # the teacher's log waits for what came before
                continue
            if isinstance(query, RobotClock | RobotStatus):
                continue
            if isinstance(query, AttentionRequest):
                self.on_request(query)
                continue
            if isinstance(query, AttentionRelease):
                self.on_release(query)
                continue
            label = self.answers.get(query.query_id)
            if label is not None:  # asked again (the robot waited long): the same answer
                self.bus.publish(self.bus.keys.label(self.spec.name, query.robot), label)
                continue
            try:
                label = self.answer(query)
            except Exception as exc:
                log.error("cannot answer robot %s's query: %s", query.robot, exc)
                continue
            self.answers[query.query_id] = label
            if len(self.answers) > ANSWERS_KEPT:
                self.answers.popitem(last=False)
            if self.spec.delay_s > 0 and label.attending:
                time.sleep(self.spec.delay_s)
            self._keep(label)
            self.bus.publish(self.bus.keys.label(self.spec.name, query.robot), label)

    def serve_fleet(self, message: Incoming, fleet: FleetDesk) -> None:
        """A teacher of limited time: the message into its queue, what it decides published,
        then (once nothing else waits) how far each robot has got."""
        try:
            if isinstance(message, FeedbackQuery | AttentionRequest):
                self.teacher_for(message.robot)  # the policy fetched before the queue changes
            with self._fleet_lock:
                if isinstance(message, FeedbackQuery):
                    out = fleet.on_query(message)
                elif isinstance(message, AttentionRequest):
                    out = fleet.on_request(message)
                elif isinstance(message, AttentionRelease):
                    out = [] if message.by == self.spec.name else fleet.on_release(message)
                elif isinstance(message, RobotClock):
                    out = fleet.on_clock(message)
                elif message.phase in ("done", "failed"):
                    out = fleet.on_done(message.robot)
                else:
                    out = []
        except Exception as exc:  # it asks again: nothing of it is in the queue
            log.error("cannot serve robot %s's %s: %s", message.robot, message.type, exc)
            return
        try:  # the worker goes on whatever a publication does (the session closing, say)
            for decided in out:
                self.publish_decision(decided)
            if self.queries.empty():
                self.publish_progress(fleet, changed_only=True)
        except Exception as exc:
            log.error("cannot tell robot %s what the teacher decided: %s", message.robot, exc)

    def publish_progress(self, fleet: FleetDesk, changed_only: bool = False) -> None:
        """How far each robot of the fleet has got (for one model per teacher): on a change,
        and again with the status, for a trainer that missed it (one started anew)."""
        with self._fleet_lock:
            progress, last = fleet.progress(), self._progress
            said = (progress.progress, progress.labels)
            if changed_only and last is not None and said == (last.progress, last.labels):
                return
            self._progress = progress  # published under the lock: never an older after a newer
            self.bus.publish(self.bus.keys.fleet_progress(self.spec.name), progress)

    def publish_decision(self, message: Message) -> None:
        """Tell a robot what the teacher decided: a decision sent again (its robot asked
        again) is counted once."""
        keys, name = self.bus.keys, self.spec.name
        again = self._told.get(id(message)) is message
        self._told[id(message)] = message
        if len(self._told) > DECISIONS_KEPT:
            self._told.popitem(last=False)
        if isinstance(message, FeedbackLabel):
            if not again:
                self._keep(message)
            self.bus.publish(keys.label(name, message.robot), message)
        elif isinstance(message, AttentionGrant):
            self.grants += not again
            self.bus.publish(keys.grant(name, message.robot), message)
        elif isinstance(message, AttentionRelease):
            self.bus.publish(keys.attention_release(message.robot), message)

    def fleet_log(self, _req: FleetLogRequest, _key: str) -> Message:
        """The teacher's log, once what had come in before the request is served (the
        robots' last clocks: the fleet's time), or after LOG_WAIT_S."""
        assert self.fleet is not None
        deadline = time.monotonic() + LOG_WAIT_S
        with self.queries.all_tasks_done:
            while self.queries.unfinished_tasks and (left := deadline - time.monotonic()) > 0:
                self.queries.all_tasks_done.wait(left)
        with self._fleet_lock:
            return self.fleet.record().message()

    def describe_policy(self, req: TeacherPolicyRequest, _key: str) -> Message:
        try:
            return self.policy_for(req.robot).message(req.robot, self.spec.name)
        except (RemoteError, RequestTimeout) as exc:  # the sim no longer has its environment
            log.info("no teacher policy for robot %s: %s", req.robot, exc)
            return ErrorReply(code="unknown_robot", message=f"no teacher policy: {exc}")

    def labels_since(self, req: LabelsRequest, _key: str) -> Message:
        with self._lock:
            found = [raw for sent, raw in self.given.get(req.robot, ()) if sent >= req.since]
        labels = [decode(raw, FeedbackLabel) for raw in found]
        return LabelsReply(robot=req.robot, teacher=self.spec.name, labels=labels)

    def status(self) -> TeacherStatus:
        with self._done_lock:
            done = sorted(self.robots_done)
        serving_robot = self.serving.robot if self.serving else None
        if self.fleet is not None:
            with self._fleet_lock:
                serving = self.fleet.shared.serving
                serving_robot = serving.robot if serving is not None else None
        return TeacherStatus(
            teacher=self.spec.name,
            present=True,
            serving=serving_robot,
            queue_length=self.queries.qsize(),
            robots_done=done,
        )


def run(
    bus: Bus,
    spec: TeacherSpec,
    seed: int = 0,
    stop: threading.Event | None = None,
    fleet: list[FleetMember] | None = None,
) -> Oracle:
    """Serve as the study's oracle until `stop` is set (or forever); with a teacher of limited
    time, for the robots of `fleet`."""
    if spec.answer_actions is not None and not fleet:
        raise ValueError(
            "teacher.answer_actions (a teacher of limited time) needs the robots that share "
            "it: run the oracle with the TeacherRun that `amps run` writes (--spec)"
        )
    oracle = Oracle(bus, spec, seed, fleet)
    bus.subscribe(bus.keys.query("*"), FeedbackQuery, oracle.on_message)
    bus.subscribe(bus.keys.attention_request("*"), AttentionRequest, oracle.on_message)
    bus.subscribe(bus.keys.attention_release("*"), AttentionRelease, oracle.on_message)
    bus.subscribe(bus.keys.robot_status("*"), RobotStatus, oracle.on_message)
    if oracle.fleet is not None:
        bus.subscribe(bus.keys.robot_clock("*"), RobotClock, oracle.on_message)
        bus.serve(bus.keys.fleet_log(spec.name), FleetLogRequest, oracle.fleet_log)
    bus.serve(bus.keys.teacher_policy(spec.name, "*"), TeacherPolicyRequest, oracle.describe_policy)
    bus.serve(bus.keys.labels_given(spec.name, "*"), LabelsRequest, oracle.labels_since)
    worker = threading.Thread(target=oracle.serve_queries, name="oracle-queries", daemon=True)
    worker.start()
    stop = stop or threading.Event()
    try:
        while not stop.wait(STATUS_PERIOD_S):
            bus.publish(bus.keys.teacher_status(spec.name), oracle.status())
            if oracle.fleet is not None:
                oracle.publish_progress(oracle.fleet)
    finally:
        oracle.queries.put(None)
        worker.join(timeout=2.0)
    return oracle
