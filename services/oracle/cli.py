"""Command line of the oracle service."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any, get_args

from schemas.roles import bus_role
from schemas.study import (
    StudyFileError,
    TeacherRun,
    TeacherSpec,
    field_default,
    run_spec,
)
from services.bus import Bus, ZenohOptions, add_zenoh_arguments
from services.bus.service import setup_logging, stop_on_signals
from services.oracle.service import run

log = logging.getLogger("services.oracle")

TEACHER_SETTINGS = ("name", "policy", "consistency", "likelihood", "delay_actions", "delay_s")
"""The flags that set a field of the teacher (TeacherSpec) of the same name."""
SETTINGS = ("study", "seed", *TEACHER_SETTINGS)
"""The flags a spec file stands for (None: not given)."""


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="python -m services.oracle")
    parser.description = (
        "A headless teacher: labels the robots' actions from a teacher policy computed by value "
        "iteration on the true model (optimal or cautious)."
    )
    parser.add_argument(
        "--spec",
        metavar="FILE",
        help="the oracle's TeacherRun as a JSON file (what `amps run` and `amps security init` "
        "write), instead of the settings below",
    )
    settings = parser.add_argument_group("settings (without --spec)")
    settings.add_argument("--study", help="study id")

    def setting(flag: str, field: str, help_text: str, **kwargs: Any) -> None:
        default = field_default(TeacherSpec, field)
        settings.add_argument(
            flag, default=default, help=f"{help_text} (default: {default})", **kwargs
        )

    setting("--name", "name", "the teacher's name")
    policies = get_args(TeacherSpec.model_fields["policy"].annotation)
    setting("--policy", "policy", "teacher policy", choices=policies)
    setting("--consistency", "consistency", "C_T, probability a label is right", type=float)
    setting("--likelihood", "likelihood", "L_T, probability of answering at all", type=float)
    setting("--delay-actions", "delay_actions", "response delay in the robot's actions", type=int)
    setting("--delay-s", "delay_s", "wall-clock pause before each answer", type=float)
    seed = field_default(TeacherRun, "seed")
    settings.add_argument(
        "--seed", type=int, default=seed, help=f"seed of the labels' randomness (default: {seed})"
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    add_zenoh_arguments(parser)
    return parser


def _fields(given: dict[str, Any]) -> dict[str, Any]:
    teacher = {k: v for k, v in given.items() if k in TEACHER_SETTINGS}
    return {**{k: v for k, v in given.items() if k not in TEACHER_SETTINGS}, "teacher": teacher}


def load_spec(args: argparse.Namespace) -> TeacherRun:
    """The oracle's TeacherRun, from --spec FILE or the settings flags; StudyFileError in one
    line when it does not validate."""
    given = {k: v for k in SETTINGS if (v := getattr(args, k)) is not None}
    spec: str | None = args.spec
    return run_spec(TeacherRun, None if spec is None else Path(spec), given, _fields)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = build_parser(argparse.ArgumentParser(prog=prog) if prog else None)
    args = parser.parse_args(argv, namespace=argparse.Namespace(**dict.fromkeys(SETTINGS)))
    setup_logging(args.verbose)
    try:
        spec = load_spec(args)
    except StudyFileError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    teacher = spec.teacher
    stop_on_signals()
    with Bus(ZenohOptions.from_args(args), spec.study, bus_role("teacher"), teacher.name) as bus:
        log.info("oracle %s (%s) teaching study %s", teacher.name, teacher.policy, spec.study)
        try:
            run(bus, teacher, seed=spec.seed, fleet=spec.fleet)
        except KeyboardInterrupt:
            log.info("oracle stopping")
    return 0
