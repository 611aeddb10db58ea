"""The oracle's decisions, with no bus: its policy per robot, its labels, its grants.

Pure: schemas' messages in and out. The oracle service (`service.py`) and the in-process engine
(`amps/inprocess.py`) both answer through these functions, so a seeded study gives the same
labels either way. Time is each robot's own clock (its actions): whether the teacher attends a
query or a request depends on that clock and the teacher's schedule, not on the wall clock or on
other robots. Each robot has the oracle's full attention in its own time (a request is granted
at once when the teacher attends at that robot's clock). With `answer_actions` the oracle is
one teacher whose time the robots share: `fleet.py` (`SharedTeacher`; over the bus, `FleetDesk`).
"""

from __future__ import annotations

import zlib
from collections.abc import Callable

import numpy as np

from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    EnvModel,
    FeedbackLabel,
    FeedbackQuery,
)
from schemas.messages import TeacherPolicy as TeacherPolicyMessage
from schemas.study import TeacherSpec
from services.oracle.teacher import (
    OracleTeacher,
    TabularModel,
    TeacherPolicy,
    policy_return,
    random_policy_return,
    teacher_policy,
)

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


class RobotPolicy:
    """A robot's teacher policy, its expected return and a random policy's."""

    def __init__(self, model_msg: EnvModel, spec: TeacherSpec) -> None:
        model = tabular_model(model_msg)
        horizon = model_msg.max_episode_steps or DEFAULT_HORIZON
        self.policy: TeacherPolicy = teacher_policy(
            model, spec.policy, gamma=spec.gamma, risk_penalty=spec.risk_penalty, horizon=horizon
        )
        self.expected_return = policy_return(model, self.policy.greedy, horizon=horizon)
        self.random_return = random_policy_return(model, horizon=horizon)

    def message(self, robot: str, teacher: str) -> TeacherPolicyMessage:
        policy = self.policy
        return TeacherPolicyMessage(
            robot=robot,
            teacher=teacher,
            kind=policy.kind,
            approved=[np.flatnonzero(row).tolist() for row in policy.approved],
            path=[int(s) for s in policy.path],
            relevant_states=[int(s) for s in policy.relevant_states],
            expected_return=self.expected_return,
            random_return=self.random_return,
        )


def labelling_teacher(
    policy: TeacherPolicy, spec: TeacherSpec, seed: int, robot: str
) -> OracleTeacher:
    """The noisy labeller of one robot: its own random stream, from the study seed and its id."""
    rng = np.random.default_rng([seed, zlib.crc32(robot.encode())])
    return OracleTeacher(policy, spec.consistency, spec.likelihood, rng)


def answer(
    spec: TeacherSpec, teacher: Callable[[], OracleTeacher], query: FeedbackQuery
) -> FeedbackLabel:
    """The oracle's label for a query: attended within a granted request, or by its schedule
    at the robot's clock; None (no answer) when not attending or by L_T. `teacher` gives the
    robot's labeller, asked for only when the query is attended."""
    attending = query.request_id is not None or spec.attending(query.total_steps, query.condition)
    label = teacher().label(query.state, query.action) if attending else None
    return FeedbackLabel(
        query_id=query.query_id,
        robot=query.robot,
        teacher=spec.name,
        state=query.state,
        action=query.action,
        label=label,
        delay_actions=spec.delay_actions,
        attending=attending,
    )


def decide(spec: TeacherSpec, request: AttentionRequest) -> AttentionGrant | AttentionRelease:
    """Grant a request when the teacher attends at the robot's clock; else it is away."""
    if spec.attending(request.total_steps, request.condition):
        return AttentionGrant(request_id=request.request_id, robot=request.robot, teacher=spec.name)
    return AttentionRelease(
        request_id=request.request_id, robot=request.robot, by=spec.name, reason="away"
    )
