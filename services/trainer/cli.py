"""Command line of the trainer service."""

from __future__ import annotations

import argparse
import gc
import json
import logging
from typing import Any, get_args

import zenoh

from schemas.roles import bus_role
from schemas.study import (
    ClassifierName,
    StudyFileError,
    TrainerRun,
    TrainerSpec,
    field_default,
    run_spec,
)
from services.bus import Bus, ZenohOptions, add_spec_arguments, add_zenoh_arguments
from services.bus.service import setup_logging, stop_on_signals
from services.trainer.service import check_options, run

log = logging.getLogger("services.trainer")


TRAINER_SETTINGS = ("name", "classifier", "options", "scope")
"""The flags that set a field of the trainer (TrainerSpec) of the same name."""
SETTINGS = ("study", "threshold", "teacher", *TRAINER_SETTINGS)
"""The flags a spec file stands for (None: not given)."""


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="python -m services.trainer")
    parser.description = (
        "The feedback-model trainer: learns each robot's model of its teacher's labels and "
        "publishes P(positive) and a confidence for every (state, action)."
    )
    settings = add_spec_arguments(parser, "the trainer's TrainerRun")
    settings.add_argument("--study", help="study id")
    name = field_default(TrainerSpec, "name")
    settings.add_argument("--name", default=name, help=f"the trainer's name (default: {name})")
    classifier = field_default(TrainerSpec, "classifier")
    settings.add_argument(
        "--classifier",
        choices=get_args(ClassifierName),
        default=classifier,
        help=f"the feedback model's classifier (default: {classifier})",
    )
    settings.add_argument(
        "--options",
        default=json.dumps(field_default(TrainerSpec, "options")),
        metavar="JSON",
        help="classifier options as a JSON object, e.g. '{\"knn_k\": 7}' (docs/feedback-model.md)",
    )
    scope = field_default(TrainerSpec, "scope")
    settings.add_argument(
        "--scope",
        choices=("robot", "teacher"),
        default=scope,
        help="whose labels a robot's model learns from: its own, or those its teacher gives "
        "every robot of the study on the same task, pooled as they come (by hand there is no "
        f"roster to synchronise on; default: {scope})",
    )
    threshold = field_default(TrainerRun, "threshold")
    settings.add_argument(
        "--threshold",
        type=float,
        default=threshold,
        help="confidence threshold c at which the reports' confident share is measured "
        f"(default: the learner's, {threshold})",
    )
    settings.add_argument(
        "--teacher",
        metavar="NAME",
        help="the oracle whose policy is the ground truth of the reports (default: none)",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    add_zenoh_arguments(parser)
    return parser


def parse_options(text: str) -> dict[str, Any]:
    try:
        options = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SystemExit(f"--options is not valid JSON: {exc}") from None
    if not isinstance(options, dict):
        raise SystemExit("--options must be a JSON object, e.g. '{\"knn_k\": 7}'")
    return options


def _fields(given: dict[str, Any]) -> dict[str, Any]:
    trainer = {k: v for k, v in given.items() if k in TRAINER_SETTINGS}
    if "options" in trainer:
        trainer["options"] = parse_options(trainer["options"])
    return {**{k: v for k, v in given.items() if k not in TRAINER_SETTINGS}, "trainer": trainer}


def open_bus(args: argparse.Namespace, study: str, name: str) -> Bus:
    try:
        return Bus(ZenohOptions.from_args(args), study, bus_role("trainer"), name)
    except (OSError, zenoh.ZError) as exc:
        raise SystemExit(f"cannot open the Zenoh session: {exc}") from None


def load_spec(parser: argparse.ArgumentParser, args: argparse.Namespace) -> TrainerRun:
    """The trainer's TrainerRun, from --spec FILE or the settings flags, its classifier's
    options checked. A bad spec file ends the program with a one-line error (exit 2); bad
    options given as flags end it with what is wrong with them."""
    given = {k: v for k in SETTINGS if (v := getattr(args, k)) is not None}
    try:
        spec = run_spec(TrainerRun, args.spec, given, _fields)
    except StudyFileError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    try:
        check_options(spec.trainer)
    except ValueError as exc:
        if args.spec is not None:
            parser.exit(2, f"{parser.prog}: error: {args.spec}: trainer.options: {exc}\n")
        raise SystemExit(f"trainer options: {exc}") from None
    return spec


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = build_parser(argparse.ArgumentParser(prog=prog) if prog else None)
    args = parser.parse_args(argv, namespace=argparse.Namespace(**dict.fromkeys(SETTINGS)))
    setup_logging(args.verbose)
    job = load_spec(parser, args)
    spec = job.trainer
    stop_on_signals()
    try:
        with open_bus(args, job.study, spec.name) as bus:
            log.info(
                "trainer %s (%s) for study %s%s",
                spec.name,
                spec.classifier,
                job.study,
                f", ground truth from {job.teacher}" if job.teacher else "",
            )
            # Long-lived objects (imports, session) out of the collector's sight: a full
            # collection over them took 50-250 ms, a pause in the middle of a fit.
            gc.freeze()
            run(
                bus,
                spec,
                threshold=job.threshold,
                teacher=job.teacher,
                teams=job.teams,
                synchronised=job.synchronised,
                fleet=job.fleet,
            )
    except KeyboardInterrupt:
        log.info("trainer stopped")
    return 0
