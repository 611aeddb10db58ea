"""Every message the services exchange: the wire contract.

Each message is a pydantic model encoded as JSON. It carries the protocol version and a ``type``
tag, so any payload can be decoded without knowing its key (see `schemas.codec`). Field
docstrings are the protocol reference: `docs/protocol.md` is generated from them.
"""

from __future__ import annotations

import random
import time
from typing import Annotated, Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from schemas.version import PROTOCOL_VERSION

RobotId = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]
StateId = Annotated[int, Field(ge=0)]
ActionId = Annotated[int, Field(ge=0)]


_IDS = random.Random()
"""Seeded from the system's entropy once per process; ids need uniqueness, not secrecy, and a
read of the system's entropy per id costs more than the rest of a robot's step."""


def new_id() -> str:
    """A fresh unique id for a query, label or request: 128 random bits, as 32 hex digits."""
    return f"{_IDS.getrandbits(128):032x}"


class Message(BaseModel):
    """Fields every message has."""

    model_config = ConfigDict(
        extra="ignore", frozen=True, use_attribute_docstrings=True, allow_inf_nan=False
    )

    must_arrive: ClassVar[bool] = True
    """Published with congestion control BLOCK (never dropped) when true."""
    resend_after_reconnect: ClassVar[bool] = False
    """Sent again when a client's router comes back after a loss (see Bus): only for messages
    every receiver takes once by their id."""

    protocol: str = PROTOCOL_VERSION
    """Protocol version of the sender, "major.minor"."""
    sent_at: float = Field(default_factory=time.time)
    """Sender's wall clock when the message was made, seconds since the Unix epoch."""


# ------------------------------------------------------------------------------------------
# Environment: requests the learner sends to the simulator, and the replies.
# ------------------------------------------------------------------------------------------


class EnvDescribeRequest(Message):
    """Asks the simulator to create (or look up) the robot's environment and describe it."""

    type: Literal["env.describe.request"] = "env.describe.request"
    """Type tag: always "env.describe.request"."""
    robot: RobotId
    """The robot whose environment this is."""
    env_id: str
    """Gymnasium id of the environment, e.g. "amps/CautiousGrid-v0" or "CliffWalking-v1"."""
    env_kwargs: dict[str, Any] = Field(default_factory=dict)
    """Keyword arguments passed to the environment's constructor."""
    seed: int | None = None
    """Seed of the environment's random number generator."""


class EnvDescription(Message):
    """What a learner needs to know of its environment."""

    type: Literal["env.description"] = "env.description"
    """Type tag: always "env.description"."""
    robot: RobotId
    """The robot whose environment this is."""
    env_id: str
    """Gymnasium id of the environment."""
    n_states: int = Field(ge=1)
    """Number of discrete states; states are 0 .. n_states-1."""
    n_actions: int = Field(ge=1)
    """Number of discrete actions; actions are 0 .. n_actions-1."""
    action_names: list[str]
    """A short name per action, for consoles and logs."""
    feature_names: list[str]
    """Names of the state features f_s, in order."""
    features: list[list[float]] | None = None
    """f_s for every state (n_states rows), when the states can be listed; else null."""
    states_listable: bool
    """Whether every state id is known in advance (all grid worlds)."""
    start_states: list[StateId]
    """States an episode can start in."""
    max_episode_steps: int | None = None
    """Steps after which an episode is truncated, if the environment has a limit."""
    decision_states: list[StateId] | None = None
    """The states a robot can act in: reachable from a start state and not terminal, sorted;
    null where the environment's model does not list them (protocol 1.5). A robot may ask its
    teacher about any of them, also one it has never been in."""
    noop_actions: list[tuple[StateId, int]] | None = None
    """The (state, action) pairs of the decision states where the action surely does nothing:
    every outcome the model gives it is that same state, the episode going on (a move into a
    wall, a pick with a full hand), by state and action; null where the environment's model
    does not list them (protocol 1.6). What an action mask tells an agent, in the other sense."""


class EnvResetRequest(Message):
    """Starts a new episode of the robot's environment."""

    type: Literal["env.reset.request"] = "env.reset.request"
    """Type tag: always "env.reset.request"."""
    robot: RobotId
    """The robot whose environment to reset."""
    seed: int | None = None
    """Reseeds the environment when given."""


class EnvResetReply(Message):
    """The first state of the new episode."""

    type: Literal["env.reset.reply"] = "env.reset.reply"
    """Type tag: always "env.reset.reply"."""
    robot: RobotId
    """The robot whose environment was reset."""
    state: StateId
    """The state the episode starts in."""


class EnvStepRequest(Message):
    """Carries out one action in the robot's environment."""

    type: Literal["env.step.request"] = "env.step.request"
    """Type tag: always "env.step.request"."""
    robot: RobotId
    """The robot acting."""
    action: int
    """The action, 0 .. n_actions-1 (a value out of range gets an error reply)."""


class EnvStepReply(Message):
    """The outcome of one action."""

    type: Literal["env.step.reply"] = "env.step.reply"
    """Type tag: always "env.step.reply"."""
    robot: RobotId
    """The robot that acted."""
    state: StateId
    """The state after the action."""
    reward: float
    """The environment's reward for the action."""
    terminated: bool
    """The episode ended in a terminal state (goal, pit)."""
    truncated: bool
    """The episode was cut short by the step limit."""
    hazard: bool = False
    """The action caused a hazardous event (a cliff fall, a pit, a block knocked off)."""


class EnvRenderRequest(Message):
    """Asks for a picture of the robot's environment."""

    type: Literal["env.render.request"] = "env.render.request"
    """Type tag: always "env.render.request"."""
    robot: RobotId
    """The robot whose environment to draw."""
    state: StateId | None = None
    """Draw this state instead of the current one, where the environment allows it."""


class EnvRender(Message):
    """A drawing of the environment."""

    type: Literal["env.render"] = "env.render"
    """Type tag: always "env.render"."""
    robot: RobotId
    """The robot whose environment this is."""
    state: StateId | None
    """The state drawn."""
    text: str
    """A text drawing (grid worlds draw themselves as text)."""
    image_png_base64: str | None = None
    """A PNG image, base64-encoded, where the simulator renders images; else null."""


class EnvModelRequest(Message):
    """Asks for the true transition model of the robot's environment (for the oracle)."""

    type: Literal["env.model.request"] = "env.model.request"
    """Type tag: always "env.model.request"."""
    robot: RobotId
    """The robot whose environment's model is wanted."""


class EnvModel(Message):
    """The true model, sparse: entry k of each list describes one (s, a, s') with P > 0."""

    type: Literal["env.model"] = "env.model"
    """Type tag: always "env.model"."""
    robot: RobotId
    """The robot whose environment this is."""
    n_states: int = Field(ge=1)
    """Number of states."""
    n_actions: int = Field(ge=1)
    """Number of actions."""
    state: list[int]
    """s of each transition."""
    action: list[int]
    """a of each transition."""
    prob: list[float]
    """P(s' | s, a) of each transition."""
    next_state: list[int]
    """s' of each transition."""
    reward: list[float]
    """Reward of each transition."""
    terminated: list[bool]
    """Whether s' ends the episode."""
    hazard: list[bool]
    """Whether the transition is a hazardous event."""
    start_states: list[int]
    """States an episode can start in."""
    max_episode_steps: int | None = None
    """Steps after which an episode is truncated, if the environment has a limit."""


# ------------------------------------------------------------------------------------------
# Learner: what a robot publishes about itself.
# ------------------------------------------------------------------------------------------


class StepEvent(Message):
    """One action of a robot, as it happened (telemetry: may be dropped under load)."""

    must_arrive: ClassVar[bool] = False

    type: Literal["robot.step"] = "robot.step"
    """Type tag: always "robot.step"."""
    robot: RobotId
    """The robot."""
    episode: int = Field(ge=0)
    """Episode number, from 0."""
    step: int = Field(ge=0)
    """Step within the episode, from 0."""
    total_steps: int = Field(ge=0)
    """Actions the robot has taken in the whole run, this one included."""
    state: StateId
    """The state the action was taken in."""
    action: ActionId
    """The action taken."""
    reward: float
    """The reward received."""
    next_state: StateId
    """The state reached."""
    terminated: bool
    """The episode ended in a terminal state."""
    truncated: bool
    """The episode was cut by the step limit."""
    hazard: bool = False
    """The action caused a hazardous event."""


class EpisodeSummary(Message):
    """The result of one finished episode of a robot."""

    resend_after_reconnect: ClassVar[bool] = True

    type: Literal["robot.episode"] = "robot.episode"
    """Type tag: always "robot.episode"."""
    summary_id: str = Field(default_factory=new_id)
    """Unique id of this summary: one received twice (sent again after a lost link) is taken
    once."""
    robot: RobotId
    """The robot."""
    condition: str
    """The learning condition the robot runs (q_learning, policy_shaping, ...)."""
    episode: int = Field(ge=0)
    """Episode number, from 0."""
    episodes_total: int = Field(ge=1)
    """Episodes the robot will run in all."""
    return_: float = Field(alias="return")
    """Sum of the environment's rewards in the episode."""
    steps: int = Field(ge=0)
    """Actions taken in the episode."""
    total_steps: int = Field(ge=0)
    """Actions taken in the run so far."""
    hazards: int = Field(ge=0)
    """Hazardous events in the episode."""
    terminated: bool
    """The episode ended in a terminal state (rather than by the step limit)."""
    queries: int = Field(ge=0)
    """Feedback queries the robot sent in the episode."""
    labels_positive: int = Field(ge=0)
    """Positive labels from the teacher received in the episode."""
    labels_negative: int = Field(ge=0)
    """Negative labels from the teacher received in the episode."""
    model_labels: int = Field(default=0, ge=0)
    """Labels the feedback model gave in the teacher's place in the episode."""
    attention_requests: int = Field(default=0, ge=0)
    """Attention requests the robot made in the episode."""
    greedy_policy: list[int] | None = None
    """The greedy shaped action in every state after the episode (listable states only)."""
    acting_policy: list[int] | None = None
    """The most probable action of the rule the robot acts by on its own (the teacher away) in
    every state after the episode; differs from `greedy_policy` where the rule keeps to the
    teacher's approved actions (AMPS, Active AMPS). Listable states only."""
    wall_time_s: float = Field(ge=0)
    """Wall-clock duration of the episode."""

    model_config = ConfigDict(populate_by_name=True)


RobotPhase = Literal["starting", "running", "done", "failed"]


class RobotStatus(Message):
    """A robot's life cycle: published on start, at the end and on failure."""

    type: Literal["robot.status"] = "robot.status"
    """Type tag: always "robot.status"."""
    robot: RobotId
    """The robot."""
    phase: RobotPhase
    """starting, running, done or failed."""
    episodes_done: int = Field(ge=0)
    """Episodes finished so far."""
    episodes_total: int = Field(ge=0)
    """Episodes the robot will run in all."""
    detail: str = ""
    """Why it failed, or other news."""


class RobotClock(Message):
    """With a teacher of limited time (`teacher.answer_actions`): how far the robot's fleet
    clock has got. Published every few actions, before each value snapshot and at the end, so
    that the oracle knows which robots can still ask before a time (protocol 1.7)."""

    type: Literal["robot.clock"] = "robot.clock"
    """Type tag: always "robot.clock"."""
    robot: RobotId
    """The robot."""
    fleet_time: int = Field(ge=0)
    """The fleet's clock for this robot: its start, its actions and its waits for the teacher.
    It asks nothing before this time."""
    total_steps: int = Field(ge=0)
    """The robot's own clock (its actions)."""
    done: bool = False
    """The robot has finished: it asks nothing more."""


# ------------------------------------------------------------------------------------------
# Teaching: queries, labels, attention.
# ------------------------------------------------------------------------------------------


class FeedbackQuery(Message):
    """A robot asks its teacher to judge one action it took (or proposes) in a state."""

    type: Literal["feedback.query"] = "feedback.query"
    """Type tag: always "feedback.query"."""
    query_id: str = Field(default_factory=new_id)
    """Unique id; the label that answers it names it."""
    robot: RobotId
    """The robot asking."""
    episode: int = Field(ge=0)
    """The robot's episode."""
    step: int = Field(ge=0)
    """The robot's step within the episode."""
    total_steps: int = Field(ge=0)
    """Actions the robot has taken in the run (the robot's clock)."""
    state: StateId
    """The state."""
    action: ActionId
    """The action to judge."""
    action_name: str = ""
    """The action's name, for a human teacher."""
    request_id: str | None = None
    """The attention request this query belongs to, if any."""
    condition: str = ""
    """The robot's learning condition (an oracle's attention schedule may apply to some)."""
    recalled: bool = False
    """The robot is not in this state now: it asks about a step it took earlier (what led to a
    failure; protocol 1.4) or about another state (1.5), and does not take the action."""
    fleet_time: int | None = Field(default=None, ge=0)
    """With a teacher of limited time (`teacher.answer_actions`): the fleet's clock when the robot
    asked (its start, its actions and its waits for the teacher); null otherwise (protocol 1.7)."""


FeedbackValue = Literal[1, -1]


class FeedbackLabel(Message):
    """A teacher's judgement of one (state, action): good (+1), bad (-1), or no answer."""

    resend_after_reconnect: ClassVar[bool] = True

    type: Literal["feedback.label"] = "feedback.label"
    """Type tag: always "feedback.label"."""
    label_id: str = Field(default_factory=new_id)
    """Unique id of this label: a label received twice is counted once."""
    query_id: str | None = None
    """The query answered, if the label answers one (a watching teacher may label unasked)."""
    robot: RobotId
    """The robot the label is for."""
    teacher: str
    """The teacher who gave it."""
    state: StateId
    """The state judged."""
    action: ActionId
    """The action judged."""
    label: FeedbackValue | None
    """+1 good, -1 bad, null when the teacher saw the query and chose not to answer."""
    delay_actions: int = Field(default=0, ge=0)
    """The teacher's response delay in the robot's actions: the learner applies the label this
    many of its actions after the query (the oracle's simulated delay; 0 for a person)."""
    attending: bool = True
    """False when the teacher was away and did not see the query (then label is null)."""
    fleet_time: int | None = Field(default=None, ge=0)
    """With a teacher of limited time: the fleet's clock when the robot has the answer (it waited
    for the teacher until then, and goes on from it); null otherwise (protocol 1.7)."""


class LabelsRequest(Message):
    """A (re)started robot asks a teacher for the labels it gave the robot since a time, so that
    none sent while the robot was down is lost."""

    type: Literal["feedback.labels.request"] = "feedback.labels.request"
    """Type tag: always "feedback.labels.request"."""
    robot: RobotId
    """The robot."""
    since: float
    """Labels sent at or after this time (seconds since the Unix epoch)."""


class LabelsReply(Message):
    """The labels a teacher gave a robot since the time asked; the robot counts each label id
    once, so a label it already has does no harm."""

    type: Literal["feedback.labels"] = "feedback.labels"
    """Type tag: always "feedback.labels"."""
    robot: RobotId
    """The robot."""
    teacher: str
    """The teacher."""
    labels: list[FeedbackLabel]
    """The labels, oldest first."""


class ReceiptRequest(Message):
    """A robot that is done asks a collector of results (the launcher, the recorder) which of
    its episode summaries it holds, before the robot's process ends: a message still queued
    when a process ends is lost, so the robot sends the missing ones again until each
    collector has them all."""

    type: Literal["collector.receipt.request"] = "collector.receipt.request"
    """Type tag: always "collector.receipt.request"."""
    robot: RobotId
    """The robot."""
    labels_taken: list[str] = Field(default_factory=list)
    """The ids of the teacher's answers this robot took in (one per query) since its process
    started, less those every collector already said it holds (a robot asks every 100
    episodes, and forgets what all of them have)."""
    labels_refused: list[str] = Field(default_factory=list)
    """The ids of labels for this robot that it refused (a second answer to a query, a state or
    action it does not have): not part of its results."""
    queries_unanswered: list[str] = Field(default_factory=list)
    """Once the robot is done: the ids of its queries it took no answer to (it gave up waiting,
    or refused the answer). An answer to one of them that reaches a collector later, after the
    robot's last receipt, is not part of its results either."""


class Receipt(Message):
    """What a collector holds of one robot's results."""

    type: Literal["collector.receipt"] = "collector.receipt"
    """Type tag: always "collector.receipt"."""
    collector: str
    """The collector's name."""
    robot: RobotId
    """The robot."""
    episodes: list[int]
    """The episode numbers of the robot's summaries the collector holds (stored, for the
    recorder), in increasing order."""
    labels_missing: list[str] = Field(default_factory=list)
    """Of the request's `labels_taken`, the ids the collector does not hold."""


class TakenLabels(Message):
    """Answers a robot took in that a collector lacked (from its receipt), sent again by the
    robot on its own key: each counts once, by its id."""

    type: Literal["robot.labels.taken"] = "robot.labels.taken"
    """Type tag: always "robot.labels.taken"."""
    robot: RobotId
    """The robot."""
    labels: list[FeedbackLabel]
    """The answers, each as the teacher sent it (for this robot)."""


class AttentionRequest(Message):
    """A robot asks a teacher for attention on `n_states` states."""

    type: Literal["attention.request"] = "attention.request"
    """Type tag: always "attention.request"."""
    request_id: str = Field(default_factory=new_id)
    """Unique id of the request."""
    robot: RobotId
    """The robot asking."""
    n_states: int = Field(ge=1)
    """How many states the robot will ask about once granted."""
    confidence: float = Field(ge=0.0, le=1.0)
    """The feedback model's lowest confidence, which made the robot ask."""
    total_steps: int = Field(ge=0)
    """The robot's clock when it asked."""
    wait_s: float = Field(gt=0)
    """How long the robot will wait for a grant before it gives up and goes on learning."""
    condition: str = ""
    """The robot's learning condition (an oracle's attention schedule may apply to some)."""
    fleet_time: int | None = Field(default=None, ge=0)
    """With a teacher of limited time: the fleet's clock when the robot asked; null otherwise
    (protocol 1.7)."""


class AttentionGrant(Message):
    """A teacher attends to a robot's request."""

    type: Literal["attention.grant"] = "attention.grant"
    """Type tag: always "attention.grant"."""
    request_id: str
    """The request granted."""
    robot: RobotId
    """The robot granted."""
    teacher: str
    """The teacher attending."""
    fleet_time: int | None = Field(default=None, ge=0)
    """With a teacher of limited time: the fleet's clock when the teacher attends (the robot
    waited until then); null otherwise (protocol 1.7)."""


ReleaseReason = Literal["done", "expired", "skipped", "cancelled", "away"]


class AttentionRelease(Message):
    """The end of a request: answered, expired (the robot stopped waiting), skipped, cancelled,
    or refused because the teacher is away."""

    type: Literal["attention.release"] = "attention.release"
    """Type tag: always "attention.release"."""
    request_id: str
    """The request ended."""
    robot: RobotId
    """The robot that asked."""
    by: str
    """Who ended it: the robot's id or the teacher's name."""
    reason: ReleaseReason
    """done, expired, skipped, cancelled or away."""
    fleet_time: int | None = Field(default=None, ge=0)
    """With a teacher of limited time: the fleet's clock at the end (a robot's release), or
    when the robot goes on without the teacher (an expired or refused request); null otherwise
    (protocol 1.7)."""


class TeacherStatus(Message):
    """A teacher's presence, published on every change and periodically."""

    type: Literal["teacher.status"] = "teacher.status"
    """Type tag: always "teacher.status"."""
    teacher: str
    """The teacher."""
    present: bool
    """Whether the teacher is attending (present) or away."""
    serving: str | None = None
    """The robot being served, if any."""
    queue_length: int = Field(default=0, ge=0)
    """Requests and queries waiting for this teacher."""
    robots_done: list[RobotId] = Field(default_factory=list)
    """The robots that have said they are done or failed, and not started again since (an
    oracle's: every robot of the study it heard so), so that a trainer started anew mid-study
    knows which robots of a team no longer hold the others back, though it never heard them
    say it (protocol 1.8)."""


class FleetProgress(Message):
    """A teacher of limited time: per robot of its fleet, the earliest fleet time at which the
    robot can next receive a label, and how many labels it has been given, so that one model
    per teacher takes a robot's labels by the fleet's clock. Published on each change and again
    with the teacher's status (every 2 s), for a trainer that missed it (protocol 1.7)."""

    type: Literal["teacher.fleet"] = "teacher.fleet"
    """Type tag: always "teacher.fleet"."""
    teacher: str
    """The teacher."""
    robots: list[str]
    """The robots of its fleet."""
    progress: list[int | None]
    """Per robot, the earliest fleet time it can next receive a label; null when it is done."""
    labels: list[int]
    """Per robot, the labels (answers with a label) the teacher has given it so far."""

    @model_validator(mode="after")
    def _one_entry_per_robot(self) -> FleetProgress:
        if not len(self.robots) == len(self.progress) == len(self.labels):
            raise ValueError("robots, progress and labels must have one entry per robot")
        return self


class FleetLogRequest(Message):
    """Asks a teacher of limited time for what it did (its queue's log) at a study's end."""

    type: Literal["teacher.fleet.request"] = "teacher.fleet.request"
    """Type tag: always "teacher.fleet.request"."""


class FleetItem(BaseModel):
    """One request or plain query a teacher of limited time queued."""

    model_config = ConfigDict(extra="ignore", frozen=True, use_attribute_docstrings=True)

    robot: str
    """The robot that made it."""
    kind: Literal["request", "query"]
    """An attention request, or a plain query (one outside a request)."""
    arrival: int
    """The fleet time it was made."""
    confidence: float
    """The asking robot's model's confidence (a plain query: 0)."""
    order: int
    """The robot's place in the study."""
    item_id: str
    """The request's or query's id."""
    outcome: Literal["queued", "granted", "expired"]
    """What became of it."""
    decided: int | None = None
    """The fleet time it was granted, or expired."""
    answers: int = 0
    """Answers the teacher gave in it."""
    ended: int | None = None
    """The fleet time the teacher was done with it (granted)."""


class FleetLog(Message):
    """A teacher of limited time's log: every item it queued, in the order made, and its time."""

    type: Literal["teacher.fleet.log"] = "teacher.fleet.log"
    """Type tag: always "teacher.fleet.log"."""
    teacher: str
    """The teacher."""
    robots: list[str]
    """The robots that shared it."""
    items: list[FleetItem]
    """Every request and plain query it queued."""
    teacher_actions: int = Field(ge=0)
    """Fleet actions it spent serving."""
    fleet_actions: int = Field(ge=0)
    """The fleet clock's end: the latest robot's."""


class TeacherPolicyRequest(Message):
    """Asks the oracle for its teacher policy for a robot's environment (for evaluation)."""

    type: Literal["teacher.policy.request"] = "teacher.policy.request"
    """Type tag: always "teacher.policy.request"."""
    robot: RobotId
    """The robot whose environment the policy is for."""


class TeacherPolicy(Message):
    """The oracle's teacher policy: the actions it approves, and its path from the start."""

    type: Literal["teacher.policy"] = "teacher.policy"
    """Type tag: always "teacher.policy"."""
    robot: RobotId
    """The robot whose environment this is."""
    teacher: str
    """The oracle's name."""
    kind: str
    """optimal or cautious."""
    approved: list[list[int]]
    """For every state, the actions the teacher approves."""
    path: list[int]
    """The states the teacher's policy visits from the start state."""
    relevant_states: list[int]
    """Reachable non-terminal states, over which agreement is measured."""
    expected_return: float
    """The teacher policy's expected return from the start (normalised return 1)."""
    random_return: float = 0.0
    """A uniformly random policy's expected return from the start (normalised return 0)."""


class DistractorAnswer(Message):
    """A teacher's answer to one problem of the distractor task (the other work of the study)."""

    type: Literal["teacher.distractor"] = "teacher.distractor"
    """Type tag: always "teacher.distractor"."""
    answer_id: str = Field(default_factory=new_id)
    """Unique id of this answer: an answer received twice is counted once."""
    teacher: str
    """The teacher who answered."""
    problem: str
    """The problem as shown, e.g. "37 + 48"."""
    expected: int
    """The right answer."""
    answer: int
    """The teacher's answer."""
    correct: bool
    """Whether the answer is right."""
    started_at: float
    """Wall clock when the problem was shown, seconds since the Unix epoch."""
    answered_at: float
    """Wall clock when the answer was given, seconds since the Unix epoch."""
    teaching_s: float = Field(ge=0.0)
    """Time between shown and answered that the teacher spent serving a robot's request."""
    time_on_task_s: float = Field(ge=0.0)
    """Time spent on the problem: answered_at - started_at - teaching_s."""


# ------------------------------------------------------------------------------------------
# The feedback model: what the learner tells the trainer, and the trainer's predictions.
# ------------------------------------------------------------------------------------------


class FeatureTable(Message):
    """The robot's states and their features f_s, for the feedback-model trainer."""

    type: Literal["robot.features"] = "robot.features"
    """Type tag: always "robot.features"."""
    robot: RobotId
    """The robot."""
    n_actions: int = Field(ge=1)
    """Number of actions."""
    feature_names: list[str]
    """Names of the features, in order."""
    features: list[list[float]]
    """f_s for every state id 0 .. n_states-1."""


class ValueSnapshot(Message):
    """The robot's current state values v_s = max_a Q(s, a), for the trainer."""

    type: Literal["robot.values"] = "robot.values"
    """Type tag: always "robot.values"."""
    robot: RobotId
    """The robot."""
    seq: int = Field(ge=0)
    """Snapshot number, increasing."""
    total_steps: int = Field(ge=0)
    """The robot's clock when the snapshot was taken."""
    values: list[float]
    """v_s for every state id."""
    known_states: list[int]
    """The states the robot knows: visited so far, or all where the states can be listed."""
    fleet_time: int | None = Field(default=None, ge=0)
    """With a teacher of limited time: the fleet's clock when the snapshot was taken; null
    otherwise (protocol 1.7)."""


class FeedbackPredictions(Message):
    """The trainer's model of the teacher for one robot: P(positive) and confidence per (s, a)."""

    type: Literal["trainer.predictions"] = "trainer.predictions"
    """Type tag: always "trainer.predictions"."""
    robot: RobotId
    """The robot the model is of."""
    trainer: str
    """The trainer's name."""
    seq: int = Field(ge=0)
    """Prediction number, increasing."""
    values_seq: int = Field(ge=-1)
    """The value snapshot the predictions were made with (-1: none yet)."""
    labels_used: int = Field(ge=0)
    """The robot's own teacher labels the model was trained on (with one model per teacher,
    `trainer.scope = "teacher"`, it learns from its teammates' labels too: not counted here)."""
    classifier: str
    """The classifier's name (svm, gp, bagging, knn, logistic)."""
    p: list[list[float]]
    """P(positive | s, a) for every state id and action; 0.5 before both labels were seen."""
    kappa: list[list[float]]
    """Confidence κ(s, a) in [0, 1] for every state id and action; 0 before both labels."""
    team_labels: list[tuple[int, int, int, int]] = Field(default_factory=list)
    """With one model per teacher (`trainer.scope = "teacher"`): the labels the teacher gave the
    robot's teammates that this model has learnt from, per (state, action), as [state, action,
    positive labels, negative labels], all of them so far (the robot takes what is new: a
    teammate's label can count as its own, `learner.team_labels`); empty with one model per
    robot (protocol 1.6)."""


class ModelReport(Message):
    """How good the trainer's model is, measured against the oracle's ground truth."""

    type: Literal["trainer.report"] = "trainer.report"
    """Type tag: always "trainer.report"."""
    robot: RobotId
    """The robot the model is of."""
    trainer: str
    """The trainer's name."""
    labels_used: int = Field(ge=0)
    """Teacher labels the model was trained on."""
    accuracy: float | None
    """Share of (s, a) over the teacher's relevant states where p > 0.5 matches the teacher's
    approval; null without an oracle."""
    brier: float | None
    """Brier score of p against the teacher's approval; null without an oracle."""
    ece: float | None
    """Expected calibration error (10 bins); null without an oracle."""
    confident_share: float
    """Share of (s, a) over the known states with κ ≥ the study's threshold c."""
    threshold: float
    """The threshold c the share is measured at."""
    fit_ms: float = Field(ge=0)
    """Milliseconds the last fit and prediction took."""


# ------------------------------------------------------------------------------------------
# Errors.
# ------------------------------------------------------------------------------------------

ErrorCode = Literal[
    "bad_request", "unknown_robot", "invalid_action", "not_started", "version", "internal"
]


class ErrorReply(Message):
    """The reply to a request that could not be carried out."""

    type: Literal["error"] = "error"
    """Type tag: always "error"."""
    code: ErrorCode
    """What kind of failure: bad_request, unknown_robot, invalid_action, not_started, version,
    internal."""
    message: str
    """What went wrong and what to do, for a person."""


class RejectedPayload(Message):
    """A service dropped a payload it could not decode; published on the errors key."""

    must_arrive: ClassVar[bool] = False

    type: Literal["error.rejected"] = "error.rejected"
    """Type tag: always "error.rejected"."""
    service: str
    """The service that dropped it."""
    key: str
    """The key the payload arrived on."""
    reason: str
    """Why it was rejected."""
    rejected_total: int = Field(ge=1)
    """Payloads this service has rejected so far."""
    message_id: str | None = None
    """The id of the message refused (a label's `label_id`), where it had one."""


ALL_MESSAGES: tuple[type[Message], ...] = (
    EnvDescribeRequest,
    EnvDescription,
    EnvResetRequest,
    EnvResetReply,
    EnvStepRequest,
    EnvStepReply,
    EnvRenderRequest,
    EnvRender,
    EnvModelRequest,
    EnvModel,
    StepEvent,
    EpisodeSummary,
    RobotStatus,
    RobotClock,
    FeedbackQuery,
    FeedbackLabel,
    LabelsRequest,
    LabelsReply,
    ReceiptRequest,
    Receipt,
    TakenLabels,
    AttentionRequest,
    AttentionGrant,
    AttentionRelease,
    TeacherStatus,
    FleetProgress,
    FleetLogRequest,
    FleetLog,
    TeacherPolicyRequest,
    TeacherPolicy,
    DistractorAnswer,
    FeatureTable,
    ValueSnapshot,
    FeedbackPredictions,
    ModelReport,
    ErrorReply,
    RejectedPayload,
)
