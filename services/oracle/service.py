"""The oracle service: a headless teacher with the same wire behaviour as the console.

It answers the feedback queries of every robot of the study, one at a time, in arrival order.
For each robot it fetches the environment's true model from the sim once, builds its teacher
policy (optimal or cautious) and labels with consistency C_T and likelihood L_T. It also serves
its policy for evaluation (agreement, the teacher's path).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import OrderedDict, deque

from schemas import decode, encode
from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    EnvModel,
    EnvModelRequest,
    FeedbackLabel,
    FeedbackQuery,
    LabelsReply,
    LabelsRequest,
    Message,
    TeacherPolicyRequest,
    TeacherStatus,
)
from schemas.study import TeacherSpec
from services.bus import Bus
from services.oracle import desk
from services.oracle.desk import RobotPolicy
from services.oracle.fleet import LIMITED_TIME_OVER_PROCESSES
from services.oracle.teacher import OracleTeacher

log = logging.getLogger(__name__)

LEDGER_PER_ROBOT = 2_000
"""Labels kept per robot for those who ask what was given (a restarted learner asks for those
since its last checkpoint, a restarted trainer for all): the last ones, so memory stays flat."""
ANSWERS_KEPT = 2_000
"""Answers remembered by query id, for queries asked again."""
STATUS_PERIOD_S = 2.0


class Oracle:
    """The teacher's state: a policy and a labelling teacher per robot, and the query queue."""

    def __init__(self, bus: Bus, spec: TeacherSpec, seed: int = 0) -> None:
        self.bus = bus
        self.spec = spec
        self.seed = seed
        self.queries: queue.Queue[FeedbackQuery | AttentionRequest | AttentionRelease | None] = (
            queue.Queue()
        )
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

    def on_message(
        self, message: FeedbackQuery | AttentionRequest | AttentionRelease, _key: str
    ) -> None:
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

    def serve_queries(self) -> None:
        """Answer queries one at a time, in arrival order, until a None arrives."""
        while True:
            query = self.queries.get()
            if query is None:
                return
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
            with self._lock:
                ledger = self.given.setdefault(query.robot, deque(maxlen=LEDGER_PER_ROBOT))
                ledger.append((label.sent_at, encode(label)))
            self.bus.publish(self.bus.keys.label(self.spec.name, query.robot), label)
            self.labels_given += label.label is not None

    def describe_policy(self, req: TeacherPolicyRequest, _key: str) -> Message:
        return self.policy_for(req.robot).message(req.robot, self.spec.name)

    def labels_since(self, req: LabelsRequest, _key: str) -> Message:
        with self._lock:
            found = [raw for sent, raw in self.given.get(req.robot, ()) if sent >= req.since]
        labels = [decode(raw, FeedbackLabel) for raw in found]
        return LabelsReply(robot=req.robot, teacher=self.spec.name, labels=labels)

    def status(self) -> TeacherStatus:
        serving = self.serving
        return TeacherStatus(
            teacher=self.spec.name,
            present=True,
            serving=serving.robot if serving else None,
            queue_length=self.queries.qsize(),
        )


def run(bus: Bus, spec: TeacherSpec, seed: int = 0, stop: threading.Event | None = None) -> Oracle:
    """Serve as the study's oracle until `stop` is set (or forever)."""
    if spec.answer_actions is not None:
        raise ValueError(LIMITED_TIME_OVER_PROCESSES)
    oracle = Oracle(bus, spec, seed)
    bus.subscribe(bus.keys.query("*"), FeedbackQuery, oracle.on_message)
    bus.subscribe(bus.keys.attention_request("*"), AttentionRequest, oracle.on_message)
    bus.subscribe(bus.keys.attention_release("*"), AttentionRelease, oracle.on_message)
    bus.serve(bus.keys.teacher_policy(spec.name, "*"), TeacherPolicyRequest, oracle.describe_policy)
    bus.serve(bus.keys.labels_given(spec.name, "*"), LabelsRequest, oracle.labels_since)
    worker = threading.Thread(target=oracle.serve_queries, name="oracle-queries", daemon=True)
    worker.start()
    stop = stop or threading.Event()
    try:
        while not stop.wait(STATUS_PERIOD_S):
            bus.publish(bus.keys.teacher_status(spec.name), oracle.status())
    finally:
        oracle.queries.put(None)
        worker.join(timeout=2.0)
    return oracle
