"""Command line of the learner service."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from schemas.roles import bus_role
from schemas.study import (
    EnvSpec,
    RobotRun,
    StudyFileError,
    StudyMeta,
    TeacherSpec,
    TrainerSpec,
    field_default,
    run_spec,
)
from services.bus import (
    Bus,
    RemoteError,
    RequestTimeout,
    ZenohOptions,
    add_spec_arguments,
    add_zenoh_arguments,
)
from services.bus.service import setup_logging, stop_on_signals
from services.learner.checkpoint import CheckpointError
from services.learner.conditions import REGISTRY
from services.learner.service import (
    PEERS_WAIT_S,
    report_failure,
    run,
    wait_for_joins,
    wait_for_services,
)

log = logging.getLogger("services.learner")

DEFAULT_CONDITION = "q_learning"
"""The condition of a robot started by hand without one (a study names each group's)."""


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="python -m services.learner")
    parser.description = (
        "Run one robot: Q-learning with Boltzmann exploration and policy shaping, "
        "against the simulator and teacher on the bus."
    )
    settings = add_spec_arguments(parser, "the robot's RobotRun")
    settings.add_argument("--study", help="study id")
    settings.add_argument("--robot", help="robot id")
    settings.add_argument(
        "--condition",
        choices=sorted(REGISTRY),
        default=DEFAULT_CONDITION,
        help=f"learning condition (default: {DEFAULT_CONDITION}; `amps conditions` describes them)",
    )
    env = field_default(EnvSpec, "id")
    settings.add_argument("--env", default=env, help=f"Gymnasium environment id (default: {env})")
    episodes, seed = field_default(StudyMeta, "episodes"), field_default(StudyMeta, "seed")
    settings.add_argument(
        "--episodes", type=int, default=episodes, help=f"episodes (default: {episodes})"
    )
    settings.add_argument("--seed", type=int, default=seed, help=f"seed (default: {seed})")
    teacher = field_default(TeacherSpec, "name")
    settings.add_argument(
        "--teacher",
        default=teacher,
        help=f"the teacher's name, when the condition uses one (default: {teacher})",
    )
    parser.add_argument(
        "--checkpoints",
        type=Path,
        metavar="DIR",
        help="keep a checkpoint per episode here, and resume from it when restarted",
    )
    parser.add_argument(
        "--wait-for",
        metavar="ROLE/NAME",
        action="append",
        default=[],
        help="start only once this service of the study is up (by its liveliness token; "
        f"repeatable; given up after {PEERS_WAIT_S:.0f} s): what `amps run --host` passes on a "
        "robot host, so that no episode runs before the teacher and the results are listening",
    )
    parser.add_argument(
        "--wait-for-join",
        metavar="ROLE/NAME",
        action="append",
        default=[],
        help="start only once this outside program (a teacher or an environment the study does "
        "not start) has joined, however long it takes (repeatable; by its liveliness token); "
        "an outside environment (sim/NAME) that leaves mid-study is waited for so too",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    add_zenoh_arguments(parser)
    return parser


SETTINGS = ("study", "robot", "condition", "env", "episodes", "seed", "teacher")
"""The flags a spec file stands for (None: not given)."""


def _fields(given: dict[str, Any]) -> dict[str, Any]:
    """A RobotRun's fields from the settings flags, the study's defaults for the rest."""
    condition = REGISTRY[given.get("condition", DEFAULT_CONDITION)]
    return {
        "condition": DEFAULT_CONDITION,
        "learner": {},
        "episodes": field_default(StudyMeta, "episodes"),
        "seed": field_default(StudyMeta, "seed"),
        **{k: v for k, v in given.items() if k not in ("env", "teacher")},
        "env": {"id": given["env"]} if "env" in given else {},
        "teacher": given.get("teacher", field_default(TeacherSpec, "name"))
        if condition.uses_teacher
        else None,
        "trainer": field_default(TrainerSpec, "name") if condition.uses_model else None,
    }


def load_spec(parser: argparse.ArgumentParser, args: argparse.Namespace) -> RobotRun:
    """The robot's RobotRun, from --spec FILE or the settings flags; a bad one ends the
    program with a one-line error (exit 2)."""
    given = {k: v for k in SETTINGS if (v := getattr(args, k)) is not None}
    try:
        return run_spec(RobotRun, args.spec, given, _fields)
    except StudyFileError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = build_parser(argparse.ArgumentParser(prog=prog) if prog else None)
    args = parser.parse_args(argv, namespace=argparse.Namespace(**dict.fromkeys(SETTINGS)))
    setup_logging(args.verbose)
    spec = load_spec(parser, args)
    stop_on_signals()
    with Bus(ZenohOptions.from_args(args), spec.study, bus_role("robot"), spec.robot) as bus:
        try:
            wait_for_services(bus, set(args.wait_for))
            wait_for_joins(bus, set(args.wait_for_join))
            outside_env = any(join.split("/")[0] == "sim" for join in args.wait_for_join)
            run(bus, spec, args.checkpoints, outside_env)
        except (RequestTimeout, RemoteError, CheckpointError) as exc:
            log.error("robot %s stopped: %s", spec.robot, exc)
            report_failure(bus, spec, str(exc))
            return 1
        except KeyboardInterrupt:
            log.info("robot %s interrupted", spec.robot)
            return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
