"""Key expressions of the bus, built in one place.

Every key starts with ``amps/<study>/`` and then names the role that publishes (or answers)
under it,
so that access control can be written per role:

- ``sim/<robot>/<op>``: queryables the simulator answers (describe, reset, step, render, model);
- ``robot/<robot>/...``: what the robot's learner publishes (step events, episodes, queries,
  attention requests and releases, status);
- ``teacher/<teacher>/...``: what a teacher publishes (labels and grants addressed to a robot,
  its status) and, for the oracle, its policy for evaluation;
- ``trainer/<trainer>/...``: the feedback-model trainer's predictions and reports per robot;
- ``alive/<role>/<name>``: liveliness tokens, one per running service;
- ``errors/<service>``: rejected payloads and failures a service reports.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
"""Study, robot and teacher ids: they become key segments, so no '/', '*', '$', '#' or '?'."""

SimOp = Literal["describe", "reset", "step", "render", "model"]
SIM_OPS: tuple[SimOp, ...] = ("describe", "reset", "step", "render", "model")


class InvalidIdError(ValueError):
    """An id that cannot be used as a key segment."""


def check_id(value: str, what: str = "id") -> str:
    """Return `value` if it is a valid id, else raise InvalidIdError saying what is allowed."""
    if not ID_PATTERN.match(value):
        raise InvalidIdError(
            f"{what} {value!r} is not valid: use 1-64 letters, digits, '_', '-' or '.', "
            "starting with a letter or digit"
        )
    return value


@dataclass(frozen=True)
class Keys:
    """All key expressions of one study."""

    study: str

    def __post_init__(self) -> None:
        check_id(self.study, "study id")

    @property
    def root(self) -> str:
        return f"amps/{self.study}"

    @property
    def everything(self) -> str:
        """Every key of the study (for the recorder and the launcher)."""
        return f"{self.root}/**"

    # -- simulator --------------------------------------------------------------------------
    def sim(self, robot: str, op: SimOp) -> str:
        return f"{self.root}/sim/{robot}/{op}"

    def sim_all(self, op: SimOp) -> str:
        """What the simulator declares: one queryable per op for every robot."""
        return f"{self.root}/sim/*/{op}"

    # -- robot (learner) --------------------------------------------------------------------
    def robot(self, robot: str, topic: str) -> str:
        return f"{self.root}/robot/{robot}/{topic}"

    def step_event(self, robot: str = "*") -> str:
        return self.robot(robot, "step")

    def episode(self, robot: str = "*") -> str:
        return self.robot(robot, "episode")

    def taken_labels(self, robot: str = "*") -> str:
        return self.robot(robot, "labels/taken")

    def robot_status(self, robot: str = "*") -> str:
        return self.robot(robot, "status")

    def query(self, robot: str = "*") -> str:
        return self.robot(robot, "query")

    def attention_request(self, robot: str = "*") -> str:
        return self.robot(robot, "attention/request")

    def attention_release(self, robot: str = "*") -> str:
        return self.robot(robot, "attention/release")

    def features(self, robot: str = "*") -> str:
        return self.robot(robot, "features")

    def values(self, robot: str = "*") -> str:
        return self.robot(robot, "values")

    def robot_clock(self, robot: str = "*") -> str:
        """A robot's fleet clock, for a teacher of limited time."""
        return self.robot(robot, "clock")

    # -- trainer (feedback model) -----------------------------------------------------------
    def trainer(self, trainer: str, topic: str) -> str:
        return f"{self.root}/trainer/{trainer}/{topic}"

    def predictions(self, trainer: str = "*", robot: str = "*") -> str:
        return self.trainer(trainer, f"predictions/{robot}")

    def model_report(self, trainer: str = "*", robot: str = "*") -> str:
        return self.trainer(trainer, f"report/{robot}")

    # -- teacher ----------------------------------------------------------------------------
    def teacher(self, teacher: str, topic: str) -> str:
        return f"{self.root}/teacher/{teacher}/{topic}"

    def label(self, teacher: str = "*", robot: str = "*") -> str:
        return self.teacher(teacher, f"label/{robot}")

    def labels_given(self, teacher: str = "*", robot: str = "*") -> str:
        """Where a teacher answers LabelsRequests (queryable)."""
        return self.teacher(teacher, f"labels/{robot}")

    def grant(self, teacher: str = "*", robot: str = "*") -> str:
        return self.teacher(teacher, f"grant/{robot}")

    def teacher_status(self, teacher: str = "*") -> str:
        return self.teacher(teacher, "status")

    def teacher_policy(self, teacher: str = "*", robot: str = "*") -> str:
        return self.teacher(teacher, f"policy/{robot}")

    def fleet_progress(self, teacher: str = "*") -> str:
        """A teacher of limited time: how far each robot of its fleet has got."""
        return self.teacher(teacher, "fleet/progress")

    def fleet_log(self, teacher: str = "*") -> str:
        """Where a teacher of limited time answers FleetLogRequests (queryable)."""
        return self.teacher(teacher, "fleet/log")

    # -- collectors of results (the launcher, the recorder) -----------------------------------
    def receipt(self, collector: str = "*", robot: str = "*") -> str:
        """Where a collector answers ReceiptRequests (queryable)."""
        return f"{self.root}/collector/{collector}/receipt/{robot}"

    # -- service plumbing -------------------------------------------------------------------
    def alive(self, role: str = "*", name: str = "*") -> str:
        return f"{self.root}/alive/{role}/{name}"

    def errors(self, service: str = "*") -> str:
        return f"{self.root}/errors/{service}"


ROBOT, TEACHER, TRAINER = "{robot}", "{teacher}", "{trainer}"
"""Placeholders in a message type's home key: the segment must equal that field of the payload."""
_FIELD = {ROBOT: "robot", TEACHER: "teacher", TRAINER: "trainer"}


def homes(keys: Keys) -> dict[str, str]:
    """Where the protocol publishes each message type that is published (not a query's reply):
    its key, with the payload's robot, teacher or trainer in their segments."""
    return {
        "robot.step": keys.step_event(ROBOT),
        "robot.episode": keys.episode(ROBOT),
        "robot.status": keys.robot_status(ROBOT),
        "robot.labels.taken": keys.taken_labels(ROBOT),
        "robot.features": keys.features(ROBOT),
        "robot.values": keys.values(ROBOT),
        "robot.clock": keys.robot_clock(ROBOT),
        "feedback.query": keys.query(ROBOT),
        "feedback.label": keys.label(TEACHER, ROBOT),
        "attention.request": keys.attention_request(ROBOT),
        "attention.grant": keys.grant(TEACHER, ROBOT),
        "attention.release": keys.attention_release(ROBOT),
        "teacher.status": keys.teacher_status(TEACHER),
        "teacher.fleet": keys.fleet_progress(TEACHER),
        "teacher.distractor": keys.teacher(TEACHER, "distractor"),
        "teacher.policy": keys.teacher_policy(TEACHER, ROBOT),
        "trainer.predictions": keys.predictions(TRAINER, ROBOT),
        "trainer.report": keys.model_report(TRAINER, ROBOT),
        "error.rejected": keys.errors("*"),
    }


@lru_cache(maxsize=16)
def _home_segments(keys: Keys) -> dict[str, tuple[str, list[str]]]:
    """`homes`, each with its segments: built once per study (the recorder asks per message)."""
    return {kind: (home, home.split("/")) for kind, home in homes(keys).items()}


def misplaced(keys: Keys, kind: str, key: str, payload: object) -> str | None:
    """Why a message of type `kind` (with `payload`'s fields) does not belong on `key`, or None
    when it does: a type the protocol does not publish, another key, or a payload that names
    another robot, teacher or trainer than its key."""
    found = _home_segments(keys).get(kind)
    if found is None:
        return f"a {kind!r} message is a query's or a reply's, never published (on {key})"
    home, want = found
    got = key.split("/")
    if len(want) != len(got):
        return f"a {kind!r} message on {key}: the protocol puts it on {home}"
    for expected, actual in zip(want, got, strict=True):
        field = _FIELD.get(expected)
        if field is not None:
            named = getattr(payload, field, None)
            if named is not None and named != actual:
                return f"a {kind!r} message for {field} {named!r} on {field} {actual!r}'s key"
        elif expected != "*" and expected != actual:
            return f"a {kind!r} message on {key}: the protocol puts it on {home}"
    return None


def segment(key: str, index: int) -> str:
    """The `index`-th '/'-separated segment of a concrete key (negative counts from the end)."""
    return key.split("/")[index]
