"""Study files: what a study runs, as data. `amps run STUDY.toml` reads one.

A study names an environment, a teacher, learner parameters and groups of robots, each group a
condition run by `count` robots (one seed each). `StudySpec.robot_runs()` expands it into one
`RobotRun` per learner process; the launcher hands each learner its `RobotRun` as JSON.
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from ipaddress import ip_address
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from schemas.keys import check_id
from schemas.roles import Role, fixed_name


def _known_condition(name: str) -> str:
    # The decision core declares the conditions (services/learner/conditions.py); it is pure
    # Python and numpy, so a study file can be checked wherever schemas is installed.
    from services.learner.conditions import REGISTRY

    if name not in REGISTRY:
        raise ValueError(f"unknown condition {name!r}; known: {', '.join(sorted(REGISTRY))}")
    return name


Condition = Annotated[str, AfterValidator(_known_condition)]
"""A learning condition, by the name its class registers in services/learner/conditions.py
(`amps conditions` lists them): q_learning, policy_shaping, amps, active_amps,
active_amps_no_requests, random_requests, and any added there."""


def _traits(name: str) -> Any:
    from services.learner.conditions import condition_class

    return condition_class(name)


def uses_teacher(condition: str) -> bool:
    """Whether robots of this condition talk to a teacher."""
    return bool(_traits(condition).uses_teacher)


def uses_model(condition: str) -> bool:
    """Whether robots of this condition use the feedback model (a trainer)."""
    return bool(_traits(condition).uses_model)


def scheduled_conditions() -> list[str]:
    """Conditions where the teacher decides when to attend (an oracle's schedule applies)."""
    from services.learner.conditions import REGISTRY

    return [name for name, cls in REGISTRY.items() if cls.scheduled]


ClassifierName = Literal["svm", "gp", "bagging", "knn", "logistic"]
ShapingForm = Literal["per_action", "single_optimal"]
"""How labels shape the policy (see `LearnerParams.shaping_form`)."""
TSchedule = Literal["constant", "increasing", "adaptive"]
"""How t, the spacing of attention requests, moves (see `LearnerParams.t_schedule`)."""
TeacherPolicyKind = Literal["optimal", "cautious"]
"""The oracle's teacher policy (see `TeacherSpec.policy`)."""


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, frozen=True)


class StudyFileError(ValueError):
    """A study file that cannot be read or does not validate; the message names file and field."""


class StudyMeta(Strict):
    id: str
    """The study's id: it becomes part of every key on the bus and the run folder's name."""
    seed: int = 0
    """Base seed: robot i of the study is seeded with seed + i."""
    episodes: int = Field(default=200, ge=1)
    """Episodes each robot runs, unless its group says otherwise."""
    description: str = ""
    """A line for people reading the results."""

    @field_validator("id")
    @classmethod
    def _valid_id(cls, value: str) -> str:
        return check_id(value, "study id")


class EnvSpec(Strict):
    id: str = "amps/CautiousGrid-v0"
    """Gymnasium id of the environment."""
    kwargs: dict[str, Any] = Field(default_factory=dict)
    """Keyword arguments for the environment's constructor."""


class SimSpec(Strict):
    kind: Literal["builtin", "external"] = "builtin"
    """Who serves the robots' environments: the built-in simulator (services/sim), or an outside
    program that answers the simulator's keys over Zenoh by the protocol alone (docs/protocol.md,
    "An outside environment"; the shape of a bridge to a real robot): `amps run --listen`
    starts everything but the simulator and waits for it to join; across hosts, `amps run
    --host` on the host [hosts] places the sim on writes its configuration (from the study's
    security bundle) and the robots wait for it. Not with `--engine inprocess`."""


class LearnerParams(Strict):
    alpha: float = Field(default=0.5, gt=0.0, le=1.0)
    """Q-learning step size α."""
    gamma: float = Field(default=0.95, ge=0.0, le=1.0)
    """Discount factor γ."""
    tau: float = Field(default=0.5, gt=0.0)
    """Boltzmann temperature τ: Pr_q(a) ∝ exp(Q(s,a)/τ)."""
    q_init: float = 0.0
    """Initial Q-values."""
    consistency: float = Field(default=0.9, gt=0.0, lt=1.0)
    """C, the assumed consistency of the teacher's feedback, strictly between 0 and 1."""
    shaping_form: ShapingForm = "single_optimal"
    """per_action: Pr_c(a) = C^Δ/(C^Δ+(1-C)^Δ) per action (the paper's form, the default until
    2026-12-24). single_optimal (the default since): Griffith et al.'s form for one optimal
    action, Pr_c(a) ∝ C^Δa (1-C)^Σ_{j≠a}Δj: an approval of one action counts against the
    others, so an action never labelled no longer outscores an approved one by its untried Q
    (deploy/sweeps/active-single-optimal.toml)."""
    label_timeout_s: float = Field(default=5.0, gt=0.0)
    """How long the robot waits for the teacher's answer to a query before it goes on."""
    confidence_threshold: float = Field(default=0.9, ge=0.0, le=1.0)
    """c: the robot asks where the model's confidence κ(s, a) < c, and lets the model label for
    the teacher where κ ≥ c."""
    t_schedule: TSchedule = "adaptive"
    """How the time threshold t (minimum actions between requests) moves after each request:
    constant; increasing (× t_growth, up to t_cap); adaptive (the default: × t_growth when the
    feedback model had predicted every teacher label of the request, ÷ t_growth down to t_start
    otherwise; deploy/sweeps/active-requests.toml measures why)."""
    t_agreement: float = Field(default=1.0, ge=0.0, le=1.0)
    """With the adaptive schedule, the share of a request's teacher labels the feedback model
    must have predicted for t to grow (1.0: every one)."""
    t_judged_on: Literal["label", "net"] = "label"
    """With the adaptive schedule, what the model's prediction is judged against: label (each
    label of the request) or net (the teacher's net judgement of the pair, the sum of all its
    labels there with this one; a tie counts as predicted), so that an inconsistent teacher's
    stray label does not count against a model that is right."""
    t_start: int = Field(default=1, ge=1)
    """t at the start (the paper starts at 1 action)."""
    t_growth: float = Field(default=1.5, ge=1.0)
    """With the increasing schedule, t ← min(t_cap, ceil(t · t_growth)) after each request."""
    t_cap: int = Field(default=50, ge=1)
    """The largest t the increasing and adaptive schedules reach."""
    audit_cap: int = Field(default=800, ge=1)
    """With unsure_of = choice: the longest spacing of the questions asked however sure the
    model is (audits). The first comes t_cap actions after the last request; each audit the
    model got right doubles the spacing up to audit_cap, one it got wrong sets it back to t_cap
    (audit_cap ≤ t_cap: an audit every t_cap actions, the rule before)."""
    audit_on_hazard: bool = True
    """A hazard (a fall, a pit: the environment says so) sets the audit spacing back to t_cap: a
    fall is a sign the model may be confidently wrong somewhere on the way."""
    ask_after_failure: bool = True
    """After a failure, the next attention request asks first about the pairs it points at, in
    the states they were taken in (without taking them again; up to n, before the request's n
    questions where the robot is). After a hazard: the action that led into it, unless the
    teacher approved it and it slipped (the hazard is not where it most often led); if the robot
    held it bad already and had no approved action there, the action the model thinks the
    teacher most likely approves there instead. After an episode that ran out of time: in the
    state it repeated most, the action its own experience (Q) rates best where the labels hold
    it bad, then the approved actions it kept repeating. A fall or a loop says where the model,
    or a stray label it amplifies, may be wrong (deploy/sweeps/active-failure.toml)."""
    request_follows: Literal["net", "label"] = "net"
    """In an attention request, what the robot does after the teacher's label: net (the
    default) acts on the teacher's net judgement of the pair with the label counted: a
    disapproved action whose Δ stays positive (the teacher's earlier labels outweigh this one)
    is taken, without more questions in that state, and an approved one whose Δ stays ≤ 0 is
    not (the robot acts by its rule); label takes an approved action and never a disapproved
    one, whatever came before."""
    labels_settle: bool = True
    """With unsure_of = choice: a pair whose teacher labels settle it counts as sure, however
    unsure φ is of it (the posterior that the action is good, given the teacher's net judgement
    there and the consistency C, is at least (1 + c)/2 away from even: with C = c = 0.9, two
    more labels one way than the other), and audits skip it; held bad, only where the teacher
    approves some action of the state. The default since 2026-12-18
    (deploy/sweeps/active-settle.toml); false asks wherever φ is unsure, as before."""
    settle_consistency: Literal["estimated", "assumed"] = "estimated"
    """With labels_settle, the consistency the teacher's labels are weighed by: estimated (from
    how often two labels of one pair agree, starting from C) or assumed (C itself)."""
    n_states: int = Field(default=3, ge=1, le=100)
    """n: states asked about in one attention request."""
    model_label_weight: float = Field(default=1.0, gt=0.0, le=1.0)
    """Weight of a label the feedback model gives in the teacher's place (a teacher's is 1)."""
    attention_wait_s: float = Field(default=5.0, gt=0.0)
    """How long the robot waits for a grant before it goes on learning and asks again later."""
    values_every: int = Field(default=25, ge=1)
    """Actions between two value snapshots sent to the trainer."""
    pace_s: float = Field(default=0.0, ge=0.0)
    """Seconds the robot waits after each action, so that a person can follow it (a human
    teacher's study; the console's watch mode streams actions at this pace). 0: full speed."""
    amps_unjudged_bonus: float = Field(default=2.0, ge=1.0)
    """AMPS: while the teacher attends, actions it has not judged are this much more likely."""
    model_labels: Literal["defer", "until_taught", "accumulate", "stand_in", "everywhere"] = "defer"
    """How the feedback model's confident labels enter Δ: defer (the default: each confident
    visit adds one, except where the teacher's net judgement of the pair, the sum of its labels
    there, says otherwise; when a teacher's label makes it say otherwise, what the model added
    there is taken out: the model amplifies the teacher and never outvotes it), until_taught
    (each confident visit adds one as long as the teacher has not labelled the pair; its first
    label there takes out what the model added), accumulate (each visit adds one, the paper's
    reading, also where the teacher has said otherwise: on FrozenLake a move into a hole the
    teacher disapproved of once had Δ = +26 from the model's labels, and the robot kept falling
    there), stand_in (the
    model's current opinion stands where the teacher has not labelled the pair, counted once:
    it moves as the model changes, and gives way to the teacher's first label) or everywhere
    (stands in the same way at every pair of every state, visited or not, each time the model's
    predictions change: the model "distributed over the entire state space")."""
    away_rule: Literal["shaping", "approved"] = "approved"
    """Active AMPS outside an attention request: keep to approved actions where the state has
    any (the default: AMPS's rule without the teacher's attention), or act by plain policy
    shaping. Approved counts the model's confident labels too."""
    ask_about: Literal["least_confident", "policy", "until_approved"] = "until_approved"
    """What an attention request asks about: until_approved (the default) asks about the action
    the robot's policy picks and, when the teacher disapproves, about its next choice in the same
    state, up to n questions in all; policy asks once per state about the action the policy
    picks (what it is about to do); least_confident about the one the model is least sure of."""
    ask_next: Literal["policy", "model"] = "policy"
    """With ask_about = until_approved, what a request asks about after the teacher disapproves
    of an action: policy (the default) the robot's next choice by its rule; model the action
    the feedback model thinks the teacher most likely approves, among those not yet disapproved
    there (deploy/sweeps/active-ask-next.toml: better on Taxi, 0.982 with 1,258 labels against
    0.975 with 1,402, but a confidently wrong model collapses robots on the blocks task and
    FrozenLake 8×8)."""
    unsure_of: Literal["state", "choice"] = "choice"
    """When Active AMPS asks (request_at = here): state requests attention where the model is
    unsure of some action of the state (κ(s, a) < c for some a), and asks every question of the
    request; choice requests it only where the model is unsure of the action the robot is about to
    take, and in a request asks only where it is unsure of that step's action (a step whose
    action the model is sure of is taken without a question, the model labelling it); once t_cap
    actions have passed without a request it asks about its action however sure (an audit,
    spaced further while the model proves right: audit_cap), so that a model made confidently
    wrong by a stray label is found out."""
    ask_elsewhere: Literal["never", "spare", "spare_and_audits"] = "spare_and_audits"
    """What the questions of an attention request that its own steps left unused ask about (a
    step whose action the model is sure of is taken without one; an episode may end). spare
    asks about states the robot is not in (the environment's decision states), one question
    each, without acting: first where the teacher approves nothing, about the action the model
    thinks it most likely approves among those it has not judged; then, where the model is
    unsure (κ < c), the greedy action of a state where the teacher approves another.
    spare_and_audits (the default since 2026-12-24) asks so too, and also, last, about a greedy
    action whose one label, an approval, the model holds bad; and an audit that falls due
    where the teacher's labels settle the robot's choice asks its n questions so instead (the
    audit spacing doubled by each). never leaves them unused. deploy/sweeps/active-elsewhere.toml
    measured spare against never (a higher AUC on 8 of 10 tasks, within a std on the others, a
    higher final agreement on all, -2% to +38% labels); deploy/sweeps/active-single-optimal.toml
    measures spare_and_audits."""
    ask_open_elsewhere: Literal["always", "while_coverable"] = "while_coverable"
    """Whether a question elsewhere (`ask_elsewhere`) asks about a state where the teacher
    approves nothing (its first rank): always (before), or while_coverable (the default since
    2026-12-25): only while such states number no more than the teacher's labels the robot has
    counted. A state space too large to teach at the robot's rate of asking is then taught where
    the robot goes (the blocks task: 179 decision states, a robot acting in 5 to 11 of them),
    one small enough is taught everywhere (the cautious grid: 19). Questions about states where
    the teacher approves an action (the other ranks) are asked either way.
    deploy/sweeps/active-open-elsewhere.toml measures it on ten tasks."""
    ask_again_if_all_disapproved: bool = True
    """Where the teacher has disapproved every action of a state the robot is not in (one label
    each is all a question elsewhere asks), whether a question elsewhere asks again about the
    least disapproved of them, the one the model thinks likeliest approved first: a teacher
    approves some action in every state, so one of those labels is likely wrong (one in ten
    with C_T = 0.9). Without it (before 2026-12-25) such a state keeps its tie, and its greedy
    action is whichever comes first. deploy/sweeps/grid-agreement.toml measures it."""
    declared_noops: Literal["skip", "ask"] = "skip"
    """What Active AMPS does with the actions its environment declares do nothing in a state
    (`EnvDescription.noop_actions`, from the environment's model: every outcome the same
    state): skip them (the default since 2026-12-24), as `ask_noops = false` skips those its
    own steps say do nothing (a request neither asks about nor takes one, unless the teacher
    disapproved every other action there; a spare question passes over it unless it is the
    state's greedy action), or ask about them as about any other (before). Where the
    environment declares none (no model, or an outside one that does not say), nothing is
    skipped. Measured on ten tasks (deploy/sweeps/active-declared-noops.toml): fewer labels on
    all eight that declare any (the blocks task -56%, Taxi -29%, rainy Taxi -23%, the grid
    -16%), the same episodes on the slippery FrozenLakes (nothing is sure to do nothing there),
    AUC within a std."""
    team_labels: bool = True
    """With one model per teacher (`trainer.scope = "teacher"`): whether a label the teacher
    gave a teammate counts as the robot's own once its model has learnt from it (it arrives
    with the model's predictions, so when does not depend on timing): it shapes the robot's
    policy and settles the pair as the robot's own labels do (`labels_settle`), so a robot does
    not ask what the teacher already taught its team. false: the teammates' labels reach the
    robot only through the shared model (as before 2026-12-24)."""
    ask_noops: bool = True
    """Whether Active AMPS asks about an action its own steps say does nothing: one that never
    led elsewhere where the robot took it in that state, or, never taken there, in the nearest
    state (by the states' features) where it was taken. true (the default) asks about it as
    about any other; false neither asks about nor takes it in an attention request (the robot
    asks about its next choice instead, as after a disapproval), and a spare question about a
    state where the teacher approves nothing passes over it unless it is that state's greedy
    action. Measured on ten tasks (deploy/sweeps/active-noops.toml): fewer labels on Taxi
    (-17%) and rainy Taxi (-14%), within a std on the blocks task (-5% over 40 seeds), more on
    slippery CliffWalking (+10%), slippery FrozenLake (+8%) and FrozenLake 8x8 (+6%), the AUC
    within a std everywhere: a trade, not the default."""
    block_questions: Literal["all", "unsure"] = "all"
    """In an attention request: all asks at every one of its n steps; unsure asks at the first
    and then only where the model is unsure of the step's action (κ < c), taking the others
    without a question."""
    request_at: Literal["least_confident", "here"] = "here"
    """Where Active AMPS asks: here (the default) asks in the state it is in when the model is
    unsure there, and otherwise keeps to its policy; least_confident walks (on its learned
    transitions) to the known state where the model is least sure, and asks there (into hazards
    on the way, and never to the goal on tasks where moves slip)."""


class TeacherSpec(Strict):
    kind: Literal["oracle", "human", "external"] = "oracle"
    """Who teaches: the headless oracle; a person at the teacher console; or an outside program
    that joins the study over Zenoh by the protocol alone (docs/protocol.md, "An outside
    teacher"): `amps run` starts everything but the teacher and waits for it to join. With a
    person or an outside program the oracle-only fields below are ignored, and time is the wall
    clock's."""
    name: str = "oracle"
    """The teacher's name on the bus."""
    policy: TeacherPolicyKind = "cautious"
    """The teacher's own policy: optimal by value iteration, or cautious (avoids risky states)."""
    consistency: float = Field(default=1.0, ge=0.0, le=1.0)
    """C_T: probability that a label is correct."""
    likelihood: float = Field(default=1.0, ge=0.0, le=1.0)
    """L_T: probability that the teacher answers a query at all."""
    delay_actions: int = Field(default=0, ge=0)
    """Response delay, in the robot's actions."""
    delay_s: float = Field(default=0.0, ge=0.0)
    """Extra wall-clock delay before each answer (to mimic a person's pace)."""
    risk_penalty: float = Field(default=20.0, ge=0.0)
    """The cautious teacher's extra cost for entering a risky state (halved as often as needed
    for its policy to reach a goal as often as the optimal teacher's)."""
    gamma: float = Field(default=0.99, gt=0.0, le=1.0)
    """Discount of the teacher's value iteration."""
    present_actions: int | None = Field(default=None, ge=1)
    """Attention schedule, in each robot's actions: present for this many actions, then away for
    `away_actions`, and so on, starting present. None: always present."""
    away_actions: int = Field(default=0, ge=0)
    """Away stretch of the attention schedule."""
    schedule_conditions: list[Condition] = Field(default_factory=scheduled_conditions)
    """The conditions whose robots the schedule applies to: those where the teacher decides
    when to attend. A policy_shaping robot's teacher always attends, and an Active AMPS robot's
    comes when summoned, unless their condition is listed here too."""

    answer_actions: int | None = Field(default=None, ge=0)
    """A teacher's limited time (oracle; either engine): None (the default) gives each
    robot the oracle's full attention in its own time, answering at once. A number makes the
    oracle ONE teacher shared by all its robots: it serves one request (or plain query) at a
    time, from a queue, each answer taking it this many actions of the fleet's time, during
    which the robot asked waits; a granted request holds it until the robot releases it. Time
    is the fleet's action clock (a robot's actions plus what it waited for the teacher), so a
    seeded study repeats exactly (services/oracle/fleet.py; docs/measures.md, "A teacher's
    limited time")."""
    allocation: Literal["arrival", "least_confident", "longest_waiting", "value"] = "arrival"
    """With `answer_actions`: whom the teacher serves next when it is free. arrival: the
    request made first; least_confident: the one whose model is least sure (its confidence; a
    plain query counts as 0); longest_waiting: the one whose robot has gone longest without the
    teacher (since its last grant, or the start); value: the highest (1 - confidence) x m / (1 +
    n), m the robots that learn from the label (its model's team), n the teacher's labels its
    robot has had. Ties: the earlier request, then the robot first in the study."""
    expire_actions: int = Field(default=30, ge=0)
    """With `answer_actions`: how long (in the fleet's actions) a request or plain query waits
    in the teacher's queue before it expires; the robot waits for it, and then goes on learning
    without the teacher (asking again later, as when the teacher is away)."""

    @model_validator(mode="after")
    def _time_settings_need_time(self) -> TeacherSpec:
        if self.answer_actions is None and self.allocation != "arrival":
            raise ValueError(
                "teacher.allocation chooses among queued requests: it needs teacher.answer_actions"
            )
        if self.answer_actions is not None and self.kind != "oracle":
            raise ValueError(
                "teacher.answer_actions is the oracle's (kind = \"oracle\"): a person's or an "
                "outside program's time is its own"
            )
        expire_default = type(self).model_fields["expire_actions"].default
        if self.answer_actions is None and self.expire_actions != expire_default:
            raise ValueError(
                "teacher.expire_actions is how long a request waits in the queue of a teacher "
                "of limited time: it needs teacher.answer_actions"
            )
        return self

    def attending(self, robot_clock: int, condition: str = "") -> bool:
        """Whether the teacher attends a robot of `condition` at this point of its clock."""
        if self.present_actions is None or self.away_actions == 0:
            return True
        if condition and condition not in self.schedule_conditions:
            return True
        return robot_clock % (self.present_actions + self.away_actions) < self.present_actions

    @field_validator("name")
    @classmethod
    def _valid_name(cls, value: str) -> str:
        return check_id(value, "teacher name")


class TrainerSpec(Strict):
    name: str = "trainer"
    """The trainer's name on the bus."""
    classifier: ClassifierName = "knn"
    """The feedback model's classifier: k nearest neighbours (since 2026-12-24; bagged trees
    before, which the sweeps measured until then pin). docs/feedback-model.md compares them,
    deploy/sweeps/active-classifiers.toml measures the two in learning."""
    options: dict[str, Any] = Field(default_factory=dict)
    """Classifier options (see docs/feedback-model.md)."""
    scope: Literal["robot", "teacher"] = "robot"
    """Whose labels a robot's feedback model learns from. robot: its own (one model per robot).
    teacher: every label the study's teacher gives any of its robots that use a model on the
    same task (the same [env] spec): one model per teacher and task, each robot's predictions
    made with its own features and values, and a robot that comes late starts from what the
    teacher has taught. What another robot taught enters a robot's model at its value snapshots
    (every `values_every` actions): after its k-th, the labels every other robot had received
    before its own k-th; in an oracle study (repeatable) the robots wait for each other there,
    so a seed gives the same episodes on any machine and in either engine
    (services/trainer/shared.py; docs/feedback-model.md, "One model per teacher"). Its
    predictions' `labels_used` counts the robot's own labels."""

    @field_validator("name")
    @classmethod
    def _valid_name(cls, value: str) -> str:
        return check_id(value, "trainer name")


class RobotGroup(Strict):
    condition: Condition
    """The learning condition of this group's robots."""
    count: int = Field(default=1, ge=1, le=256)
    """How many robots (seeds) run this condition."""
    id: str | None = None
    """Prefix of the robots' ids (default: the condition); robots are PREFIX-0, PREFIX-1, ..."""
    episodes: int | None = Field(default=None, ge=1)
    """Episodes for this group, overriding the study's."""
    env: EnvSpec | None = None
    """An environment for this group, overriding the study's."""
    learner: dict[str, Any] = Field(default_factory=dict)
    """Learner parameters for this group, overriding the study's one by one."""
    start_after_actions: int = Field(default=0, ge=0)
    """A late start, in a repeatable study with one model per teacher (`trainer.scope =
    "teacher"`): this group's robots start once every other robot of their team has taken this
    many actions (rounded up to a whole value snapshot, `values_every` actions) or is done,
    from all the teacher taught the team until then; with a teacher of limited time
    (`teacher.answer_actions`), at that time of the fleet's clock, whatever the
    scope. Only for conditions that use the model, in a team with a robot that is not late and
    one `values_every`; refused where the robots share nothing (scope "robot" and a teacher
    whose time is not limited: a robot's results then do not depend on when it starts)."""

    @field_validator("id")
    @classmethod
    def _valid_prefix(cls, value: str | None) -> str | None:
        return None if value is None else check_id(value, "robot id prefix")


class RobotRun(Strict):
    """Everything one learner process needs to run one robot."""

    study: str
    """The study id."""
    robot: str
    """The robot's id."""
    condition: Condition
    """The learning condition."""
    env: EnvSpec
    """The environment."""
    learner: LearnerParams
    """Learner parameters."""
    episodes: int = Field(ge=1)
    """Episodes to run."""
    seed: int
    """The robot's seed (agent and environment)."""
    teacher: str | None
    """The teacher's name, when the condition uses one."""
    trainer: str | None = None
    """The feedback-model trainer's name, when the condition uses one."""
    repeatable: bool = False
    """Wait for every label and for the model's predictions of the labels so far before each
    decision, so that a seeded run repeats exactly (oracle studies; see robot.py)."""
    start_after_snapshots: int = Field(default=0, ge=0)
    """A late start (`RobotGroup.start_after_actions`, with one model per teacher): the robot's
    value snapshots count from this one, and it takes its first action once every other robot
    of its team has sent this many snapshots or is done (services/trainer/shared.py)."""
    fleet_clock: bool = False
    """Its teacher's time is limited (`teacher.answer_actions`): the robot keeps the fleet's
    clock (its start, its actions, its waits for the teacher), stamps its queries, requests and
    snapshots with it and publishes it every few actions (services/oracle/fleet.py)."""

    @property
    def start_after_actions(self) -> int:
        """A late start in the robot's actions: its snapshots' worth (0: it starts at once)."""
        return self.start_after_snapshots * self.learner.values_every


# -- what each service runs with --------------------------------------------------------------
# `amps run` writes a service's part of the study into the run folder as JSON (one of these, or
# RobotRun for a learner) and starts the service with `--spec FILE`; the service validates the
# file with the same model.


def field_default(model: type[BaseModel], name: str) -> Any:
    """The default of `model`'s field `name`: what a command line offers as its own default,
    so that the default is stated once, in the model."""
    return model.model_fields[name].get_default(call_default_factory=True)


class SimRun(Strict):
    """Everything the simulator service needs."""

    study: str
    """The study id."""
    name: str = fixed_name("sim")
    """The simulator's name on the bus."""

    @field_validator("study")
    @classmethod
    def _valid_study(cls, value: str) -> str:
        return check_id(value, "study id")


class FleetMember(Strict):
    """A robot that shares a teacher of limited time."""

    robot: str
    """The robot's id."""
    start: int = Field(default=0, ge=0)
    """The fleet time it starts at (a late start's actions; 0: at once)."""
    sharers: int = Field(default=1, ge=1)
    """How many robots learn from a label it is given (its model's team; 1: its own)."""


class TeacherRun(Strict):
    """Everything the oracle service needs."""

    study: str
    """The study id."""
    teacher: TeacherSpec = Field(default_factory=TeacherSpec)
    """The teacher."""
    seed: int = field_default(StudyMeta, "seed")
    """The seed of the labels' randomness: the study's."""
    fleet: list[FleetMember] = Field(default_factory=list)
    """With `teacher.answer_actions`: the robots that share the teacher, in the study's order
    (the order breaks ties). The oracle waits for each of them to pass a time before it decides
    whom it serves then."""

    @field_validator("study")
    @classmethod
    def _valid_study(cls, value: str) -> str:
        return check_id(value, "study id")


class TrainerRun(Strict):
    """Everything the trainer service needs: the trainer, and what it takes from the rest of
    the study."""

    study: str
    """The study id."""
    trainer: TrainerSpec = TrainerSpec()
    """The trainer."""
    threshold: float = Field(
        default=field_default(LearnerParams, "confidence_threshold"), ge=0.0, le=1.0
    )
    """The confidence threshold c at which the reports' confident share is measured: the
    learner's (`learner.confidence_threshold`)."""
    teacher: str | None = None
    """The oracle whose policy is the ground truth of the reports (None: no ground truth)."""
    teams: list[list[str]] = Field(default_factory=list)
    """With `trainer.scope = "teacher"`: the robots that share one model, a list per task (the
    study's robots that use a model, by environment). A robot in none (one started by hand)
    shares with the robots whose feature table is its own: a team's guest, which takes all it
    was taught and holds nobody back (services/trainer/shared.py)."""
    synchronised: bool = False
    """With teams: each robot's model takes the other robots' labels by their snapshots, and
    waits for them (the study is repeatable: an oracle teaches)."""
    fleet: bool = False
    """With synchronised teams and a teacher of limited time (`teacher.answer_actions`): the
    robots' snapshots and labels are placed by the fleet's clock, and a view waits for the
    teacher's word (`FleetProgress`) that every other robot of its team has got so far."""

    @field_validator("study")
    @classmethod
    def _valid_study(cls, value: str) -> str:
        return check_id(value, "study id")

    @field_validator("teacher")
    @classmethod
    def _valid_teacher(cls, value: str | None) -> str | None:
        return None if value is None else check_id(value, "teacher name")


class RecorderRun(Strict):
    """Everything the recorder service needs."""

    study: str
    """The study id."""
    store: Path
    """The store file (``store.sqlite`` in the run folder); appended to if it exists."""
    fetch_policies: bool = True
    """Ask the oracle for its teacher policy for each robot that finishes."""

    @field_validator("study")
    @classmethod
    def _valid_study(cls, value: str) -> str:
        return check_id(value, "study id")


RunModel = TypeVar("RunModel", bound=BaseModel)


def validation_error_line(exc: ValidationError, source: str) -> str:
    """`format_validation_error` in one line: the problems joined by '; '."""
    problems = format_validation_error(exc, source).splitlines()[1:]
    return f"{source}: " + "; ".join(p.strip() for p in problems)


def read_run_file(path: Path, model: type[RunModel]) -> RunModel:
    """A service's spec file, validated with `model`; StudyFileError in one line naming the
    file and every bad field."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise StudyFileError(f"{path}: cannot read it: {exc}") from None
    try:
        return model.model_validate_json(text)
    except ValidationError as exc:
        raise StudyFileError(validation_error_line(exc, str(path))) from None
    except ValueError as exc:  # an invalid id
        raise StudyFileError(f"{path}: {exc}") from None


def run_spec(
    model: type[RunModel],
    path: Path | None,
    given: dict[str, Any],
    fields: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
) -> RunModel:
    """A service's run: from its spec file `path`, or without one from the settings flags its
    command line `given` (flag's dest → value; `fields` turns them into the model's fields),
    the model's defaults for the rest. StudyFileError in one line when the file or the flags
    do not validate, or when both are given (a setting is stated in one place)."""
    if path is not None:
        if given:
            flags = ", ".join(f"--{dest.replace('_', '-')}" for dest in given)
            raise StudyFileError(f"{flags}: the --spec file {path} holds every setting; give one")
        return read_run_file(path, model)
    try:
        return model.model_validate(fields(given) if fields else given)
    except ValidationError as exc:
        raise StudyFileError(validation_error_line(exc, "the flags (or --spec FILE)")) from None
    except ValueError as exc:  # an invalid id
        raise StudyFileError(f"the flags: {exc}") from None


ROUTER_PORT = 7447
"""The study router's default port."""
ServiceRole = Literal["sim", "teacher", "trainer", "recorder"]
"""Services a host can run besides robots (learners)."""


class HostSpec(BaseModel):
    """One machine of a study."""

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)

    address: str
    """The address (IP or DNS name) the other hosts reach this one at; it goes in the host's
    certificate, so it must be the one they connect to."""
    router: bool = False
    """Whether the study's Zenoh router runs here (exactly one host has it)."""
    router_port: int = Field(default=ROUTER_PORT, ge=1, le=65535)
    """The router's port (on the router host)."""
    router_command: Literal["amps", "zenohd", "external"] = "amps"
    """How the router runs: `amps router` (a Zenoh session in router mode, started by `amps run
    --host`), `zenohd` (started by `amps run --host` with the same configuration file), or
    external (already running, e.g. as a systemd service: `amps run` does not start it)."""
    services: list[ServiceRole] = Field(default_factory=list)
    """Services run here: sim, teacher, trainer, recorder (each on one host at most)."""
    robots: list[str] = Field(default_factory=list)
    """Robots run here: robot ids (as `amps check` lists them) or shell patterns of them."""

    @field_validator("address")
    @classmethod
    def _valid_address(cls, value: str) -> str:
        if not value or any(c in value for c in "/ :,"):
            raise ValueError(f"{value!r} is not a host address: give an IP or a DNS name")
        return value

    @property
    def loopback(self) -> bool:
        if self.address == "localhost":
            return True
        try:
            return ip_address(self.address).is_loopback
        except ValueError:
            return False


class StudySpec(Strict):
    study: StudyMeta
    """Id, seed and length of the study."""
    env: EnvSpec = EnvSpec()
    """The environment every robot runs, unless its group overrides it."""
    sim: SimSpec = SimSpec()
    """Who serves the environments: the built-in simulator, or an outside program."""
    teacher: TeacherSpec | None = None
    """The teacher; required when a group's condition uses one."""
    learner: LearnerParams = LearnerParams()
    """Learner parameters of every robot, unless its group overrides some."""
    trainer: TrainerSpec = TrainerSpec()
    """The feedback-model trainer, started when a group's condition uses the model."""
    robots: list[RobotGroup] = Field(min_length=1)
    """Groups of robots, one condition each."""
    hosts: dict[str, HostSpec] | None = None
    """Machines of a study across hosts (docs/deploy.md); None: everything on this machine."""

    @field_validator("hosts")
    @classmethod
    def _valid_host_names(cls, value: dict[str, HostSpec] | None) -> dict[str, HostSpec] | None:
        for name in value or {}:
            check_id(name, "host name")
        return value

    @model_validator(mode="before")
    @classmethod
    def _default_teacher(cls, data: Any) -> Any:
        """A study whose robots need a teacher and that names none gets the oracle, with its
        defaults (every table but [study] and [[robots]] is optional)."""
        if not isinstance(data, dict) or data.get("teacher") is not None:
            return data
        robots = data.get("robots")
        conditions = (
            [g.get("condition") for g in robots if isinstance(g, dict)]
            if isinstance(robots, list)
            else []
        )
        try:
            needed = any(isinstance(c, str) and uses_teacher(c) for c in conditions)
        except ValueError:  # an unknown condition: named by the field's own check
            return data
        return {**data, "teacher": {}} if needed else data

    @model_validator(mode="after")
    def _check(self) -> StudySpec:
        needs_teacher = [g.condition for g in self.robots if uses_teacher(g.condition)]
        if needs_teacher and self.teacher is None:
            raise ValueError(
                f"condition {needs_teacher[0]!r} needs a teacher: add a [teacher] table"
            )
        if (
            self.needs_trainer
            and self.teacher is not None
            and self.teacher.name == self.trainer.name
        ):
            raise ValueError("the teacher and the trainer need different names")
        late = [g for g in self.robots if g.start_after_actions > 0]
        if late and not self.repeatable:
            raise ValueError(
                "robots.start_after_actions: a late start is counted in the other robots' "
                "actions, which a person teaching does not wait on: start a late robot by hand "
                "(`amps learner`), and it learns from all the teacher has taught (a team's guest)"
            )
        ids = [run.robot for run in self.robot_runs()]
        dupes = sorted({i for i in ids if ids.count(i) > 1})
        if dupes:
            prefixes = [g.id or g.condition.replace("_", "-") for g in self.robots]
            twice = [f"robots.{i}" for i, p in enumerate(prefixes) if prefixes.count(p) > 1]
            which = f" ({' and '.join(twice)} name their robots alike)" if twice else ""
            raise ValueError(
                f"robot ids repeat: {', '.join(dupes)}{which}: give one of the groups an id"
            )
        self._check_late_starts(late)
        return self

    def _check_late_starts(self, late: list[RobotGroup]) -> None:
        """A late start needs a model to start from and teammates to start after."""
        for group in late:
            if not uses_model(group.condition):
                raise ValueError(
                    f"robots.start_after_actions: condition {group.condition!r} uses no "
                    "feedback model, so it has nothing to start late from"
                )
        limited = self.teacher is not None and self.teacher.answer_actions is not None
        if late and self.trainer.scope != "teacher" and not limited:
            raise ValueError(
                "robots.start_after_actions: with a model per robot (trainer.scope = "
                '"robot") the robots share nothing for a late one to start from: set '
                'trainer.scope = "teacher"'
            )
        if not late or self.trainer.scope != "teacher":
            return
        runs = {run.robot: run for run in self.robot_runs()}
        for team in self.trainer_teams():
            starts = [runs[robot].start_after_snapshots for robot in team]
            if not any(starts):
                continue
            if all(starts):
                raise ValueError(
                    f"robots.start_after_actions: every robot of the team {', '.join(team)} "
                    "starts late, so none is there to start after: leave one group at 0"
                )
            if len({runs[robot].learner.values_every for robot in team}) > 1:
                raise ValueError(
                    "robots.start_after_actions: a late start is counted in the team's value "
                    f"snapshots: give the robots of the team {', '.join(team)} one "
                    "learner.values_every"
                )

    @property
    def repeatable(self) -> bool:
        """Whether the study repeats exactly for a seed: its teacher (if any) is the oracle,
        whose time is the robots' actions; a person teaches in wall-clock time."""
        return self.teacher is None or self.teacher.kind == "oracle"

    @property
    def needs_trainer(self) -> bool:
        return any(uses_model(g.condition) for g in self.robots)

    def sim_run(self) -> SimRun:
        """What the simulator service runs with."""
        return SimRun(study=self.study.id)

    def teacher_run(self) -> TeacherRun:
        """What the oracle service runs with (the study has a teacher)."""
        assert self.teacher is not None
        fleet: list[FleetMember] = []
        if self.teacher.answer_actions is not None:
            teams = self.trainer_teams() if self.trainer.scope == "teacher" else []
            sharers = {robot: len(team) for team in teams for robot in team}
            fleet = [
                FleetMember(
                    robot=run.robot,
                    start=run.start_after_actions,
                    sharers=sharers.get(run.robot, 1),
                )
                for run in self.robot_runs()
                if run.teacher is not None
            ]
        return TeacherRun(
            study=self.study.id, teacher=self.teacher, seed=self.study.seed, fleet=fleet
        )

    def trainer_run(self) -> TrainerRun:
        """What the trainer service runs with: its threshold is the learner's."""
        teacher = self.teacher.name if self.teacher is not None else None
        threshold = self.learner.confidence_threshold
        shared = self.trainer.scope == "teacher"
        return TrainerRun(
            study=self.study.id,
            trainer=self.trainer,
            threshold=threshold,
            teacher=teacher,
            teams=self.trainer_teams() if shared else [],
            synchronised=shared and self.repeatable,
            fleet=shared and self.teacher is not None and self.teacher.answer_actions is not None,
        )

    def trainer_teams(self) -> list[list[str]]:
        """The robots that share one feedback model with `trainer.scope = "teacher"`: those
        that use a model and have the teacher, one list per environment spec."""
        teams: dict[str, list[str]] = {}
        for run in self.robot_runs():
            if run.trainer is not None and run.teacher is not None:
                teams.setdefault(run.env.model_dump_json(), []).append(run.robot)
        return list(teams.values())

    def recorder_run(self, store: Path) -> RecorderRun:
        """What the recorder service runs with, recording into `store`."""
        return RecorderRun(study=self.study.id, store=store)

    def service_run(self, role: Role, name: str, store: Path | None = None) -> BaseModel:
        """The part of the study the service of `role` named `name` runs with (its spec
        file), the recorder recording into `store`."""
        if role == "sim":
            return self.sim_run()
        if role == "teacher":
            return self.teacher_run()
        if role == "trainer":
            return self.trainer_run()
        if role == "recorder" and store is not None:
            return self.recorder_run(store)
        if role == "robot":
            return next(r for r in self.robot_runs() if r.robot == name)
        raise ValueError(
            f"no spec of the {role} here" + (" (give its store)" if role == "recorder" else "")
        )

    def robot_runs(self) -> list[RobotRun]:
        runs: list[RobotRun] = []
        for group in self.robots:
            params = self.learner.model_copy(update=group.learner)
            learner = LearnerParams.model_validate(params.model_dump())
            prefix = group.id or group.condition.replace("_", "-")
            for i in range(group.count):
                runs.append(
                    RobotRun(
                        study=self.study.id,
                        robot=check_id(f"{prefix}-{i}", "robot id"),
                        condition=group.condition,
                        env=group.env or self.env,
                        learner=learner,
                        episodes=group.episodes or self.study.episodes,
                        seed=self.study.seed + len(runs),
                        teacher=self.teacher.name
                        if self.teacher and uses_teacher(group.condition)
                        else None,
                        trainer=self.trainer.name if uses_model(group.condition) else None,
                        repeatable=self.repeatable,
                        # a late start, rounded up to a whole value snapshot
                        start_after_snapshots=-(-group.start_after_actions // learner.values_every),
                        fleet_clock=self.teacher is not None
                        and self.teacher.answer_actions is not None
                        and uses_teacher(group.condition),
                    )
                )
        return runs


def format_validation_error(exc: ValidationError, source: str) -> str:
    lines = [f"{source}: {exc.error_count()} problem(s):"]
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"]) or "(top level)"
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = "unknown field (check its spelling and the documented fields)"
        lines.append(f"  {where}: {msg}")
    return "\n".join(lines)


def load_study(path: Path) -> StudySpec:
    """Read and validate a study file; StudyFileError names the file and every bad field."""
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise StudyFileError(f"{path}: no such study file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise StudyFileError(f"{path}: cannot read it: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise StudyFileError(f"{path}: not valid TOML: {exc}") from None
    return parse_study(raw, str(path))


def parse_study(raw: dict[str, Any], source: str = "study") -> StudySpec:
    try:
        return StudySpec.model_validate(raw)
    except ValidationError as exc:
        raise StudyFileError(format_validation_error(exc, source)) from None
    except ValueError as exc:  # an invalid id raised while expanding groups
        raise StudyFileError(f"{source}: {exc}") from None
