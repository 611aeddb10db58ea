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
import zlib

import numpy as np

from schemas.messages import (
    EnvModel,
    EnvModelRequest,
    FeedbackLabel,
    FeedbackQuery,
    Message,
    TeacherPolicyRequest,
    TeacherStatus,
)
from schemas.messages import TeacherPolicy as TeacherPolicyMessage
from schemas.study import TeacherSpec
from services.bus import Bus
from services.oracle.teacher import (
    OracleTeacher,
    TabularModel,
    TeacherPolicy,
    policy_return,
    random_policy_return,
    teacher_policy,
)

log = logging.getLogger(__name__)

STATUS_PERIOD_S = 2.0
DEFAULT_HORIZON = 200
"""Episode length assumed for expected returns when the environment sets no step limit."""


def tabular_model(msg: EnvModel) -> TabularModel:
    return TabularModel(
        n_states=msg.n_states,
        n_actions=msg.n_actions,
        state=np.asarray(msg.state, dtype=np.int64),
        action=np.asarray(msg.action, dtype=np.int64),
        prob=np.asarray(msg.prob, dtype=np.float64),
        next_state=np.asarray(msg.next_state, dtype=np.int64),
        reward=np.asarray(msg.reward, dtype=np.float64),
        terminated=np.asarray(msg.terminated, dtype=bool),
        hazard=np.asarray(msg.hazard, dtype=bool),
        start_states=np.asarray(msg.start_states, dtype=np.int64),
    )


class Oracle:
    """The teacher's state: a policy and a labelling teacher per robot, and the query queue."""

    def __init__(self, bus: Bus, spec: TeacherSpec, seed: int = 0) -> None:
        self.bus = bus
        self.spec = spec
        self.seed = seed
        self.queries: queue.Queue[FeedbackQuery | None] = queue.Queue()
        self.policies: dict[str, tuple[TeacherPolicy, float, float]] = {}
        self.teachers: dict[str, OracleTeacher] = {}
        self.labels_given = 0
        self._lock = threading.Lock()

    def policy_for(self, robot: str) -> tuple[TeacherPolicy, float, float]:
        """The teacher policy for a robot's environment, its expected return and a random
        policy's (cached)."""
        with self._lock:
            if robot not in self.policies:
                model_msg = self.bus.request(
                    self.bus.keys.sim(robot, "model"), EnvModelRequest(robot=robot), EnvModel
                )
                model = tabular_model(model_msg)
                horizon = model_msg.max_episode_steps or DEFAULT_HORIZON
                policy = teacher_policy(
                    model,
                    self.spec.policy,
                    gamma=self.spec.gamma,
                    risk_penalty=self.spec.risk_penalty,
                )
                self.policies[robot] = (
                    policy,
                    policy_return(model, policy.greedy, horizon=horizon),
                    random_policy_return(model, horizon=horizon),
                )
                log.info("robot %s: %s teacher policy ready", robot, self.spec.policy)
            return self.policies[robot]

    def teacher_for(self, robot: str) -> OracleTeacher:
        if robot not in self.teachers:
            policy, _, _ = self.policy_for(robot)
            rng = np.random.default_rng([self.seed, zlib.crc32(robot.encode())])
            self.teachers[robot] = OracleTeacher(
                policy, self.spec.consistency, self.spec.likelihood, rng
            )
        return self.teachers[robot]

    def on_query(self, query: FeedbackQuery, _key: str) -> None:
        self.queries.put(query)

    def answer(self, query: FeedbackQuery) -> FeedbackLabel:
        teacher = self.teacher_for(query.robot)
        label = teacher.label(query.state, query.action)
        return FeedbackLabel(
            query_id=query.query_id,
            robot=query.robot,
            teacher=self.spec.name,
            state=query.state,
            action=query.action,
            label=label,
            delay_actions=self.spec.delay_actions,
        )

    def serve_queries(self) -> None:
        """Answer queries one at a time, in arrival order, until a None arrives."""
        while True:
            query = self.queries.get()
            if query is None:
                return
            try:
                label = self.answer(query)
            except Exception as exc:
                log.error("cannot answer robot %s's query: %s", query.robot, exc)
                continue
            if self.spec.delay_s > 0:
                time.sleep(self.spec.delay_s)
            self.bus.publish(self.bus.keys.label(self.spec.name, query.robot), label)
            self.labels_given += label.label is not None

    def describe_policy(self, req: TeacherPolicyRequest, _key: str) -> Message:
        policy, expected, random = self.policy_for(req.robot)
        approved = [np.flatnonzero(row).tolist() for row in policy.approved]
        return TeacherPolicyMessage(
            robot=req.robot,
            teacher=self.spec.name,
            kind=policy.kind,
            approved=approved,
            path=[int(s) for s in policy.path],
            relevant_states=[int(s) for s in policy.relevant_states],
            expected_return=expected,
            random_return=random,
        )

    def status(self) -> TeacherStatus:
        return TeacherStatus(
            teacher=self.spec.name, present=True, queue_length=self.queries.qsize()
        )


def run(bus: Bus, spec: TeacherSpec, seed: int = 0, stop: threading.Event | None = None) -> Oracle:
    """Serve as the study's oracle until `stop` is set (or forever)."""
    oracle = Oracle(bus, spec, seed)
    bus.subscribe(bus.keys.query("*"), FeedbackQuery, oracle.on_query)
    bus.serve(bus.keys.teacher_policy(spec.name, "*"), TeacherPolicyRequest, oracle.describe_policy)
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
