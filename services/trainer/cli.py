"""Command line of the trainer service."""

from __future__ import annotations

import argparse
import gc
import json
import logging
from typing import Any

import zenoh
from pydantic import ValidationError

from schemas.keys import InvalidIdError, check_id
from schemas.study import LearnerParams, TrainerSpec, format_validation_error
from services.bus import Bus, ZenohOptions, add_zenoh_arguments
from services.bus.service import setup_logging, stop_on_signals
from services.trainer.model import CLASSIFIER_NAMES, DEFAULT_CLASSIFIER
from services.trainer.service import check_options, run

log = logging.getLogger("services.trainer")


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="python -m services.trainer")
    parser.description = (
        "The feedback-model trainer: learns each robot's model of its teacher's labels and "
        "publishes P(positive) and a confidence for every (state, action)."
    )
    parser.add_argument("--study", required=True, help="study id")
    parser.add_argument("--name", default="trainer", help="the trainer's name (default: trainer)")
    parser.add_argument(
        "--classifier",
        choices=CLASSIFIER_NAMES,
        default=DEFAULT_CLASSIFIER,
        help=f"the feedback model's classifier (default: {DEFAULT_CLASSIFIER})",
    )
    parser.add_argument(
        "--options",
        default="{}",
        metavar="JSON",
        help="classifier options as a JSON object, e.g. '{\"knn_k\": 7}' (docs/feedback-model.md)",
    )
    parser.add_argument(
        "--threshold",
        type=float,
        default=LearnerParams().confidence_threshold,
        help="confidence threshold c at which the reports' confident share is measured "
        f"(default: the learner's, {LearnerParams().confidence_threshold})",
    )
    parser.add_argument(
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


def open_bus(args: argparse.Namespace, name: str) -> Bus:
    try:
        return Bus(ZenohOptions.from_args(args), args.study, "trainer", name)
    except (OSError, zenoh.ZError) as exc:
        raise SystemExit(f"cannot open the Zenoh session: {exc}") from None


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = build_parser(argparse.ArgumentParser(prog=prog) if prog else None)
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    if not 0.0 <= args.threshold <= 1.0:
        parser.error(f"--threshold must lie in [0, 1], not {args.threshold}")
    try:
        check_id(args.study, "study id")
        if args.teacher is not None:
            check_id(args.teacher, "teacher name")
    except InvalidIdError as exc:
        parser.error(str(exc))
    try:
        spec = TrainerSpec(
            name=args.name, classifier=args.classifier, options=parse_options(args.options)
        )
        check_options(spec)
    except ValidationError as exc:
        raise SystemExit(format_validation_error(exc, "trainer options")) from None
    except ValueError as exc:
        raise SystemExit(f"trainer options: {exc}") from None
    stop_on_signals()
    try:
        with open_bus(args, spec.name) as bus:
            log.info(
                "trainer %s (%s) for study %s%s",
                spec.name,
                spec.classifier,
                args.study,
                f", ground truth from {args.teacher}" if args.teacher else "",
            )
            # Long-lived objects (imports, session) out of the collector's sight: a full
            # collection over them took 50-250 ms, a pause in the middle of a fit.
            gc.freeze()
            run(bus, spec, threshold=args.threshold, teacher=args.teacher)
    except KeyboardInterrupt:
        log.info("trainer stopped")
    return 0
