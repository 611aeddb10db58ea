"""Command line of the oracle service."""

from __future__ import annotations

import argparse
import logging

from pydantic import ValidationError

from schemas.study import TeacherSpec, format_validation_error
from services.bus import Bus, ZenohOptions, add_zenoh_arguments
from services.bus.service import setup_logging, stop_on_signals
from services.oracle.service import run

log = logging.getLogger("services.oracle")


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="python -m services.oracle")
    parser.description = (
        "A headless teacher: labels the robots' actions from a teacher policy computed by value "
        "iteration on the true model (optimal or cautious)."
    )
    parser.add_argument("--study", required=True, help="study id")
    parser.add_argument("--name", default="oracle", help="the teacher's name (default: oracle)")
    parser.add_argument(
        "--policy", choices=["optimal", "cautious"], default="cautious", help="teacher policy"
    )
    parser.add_argument(
        "--consistency", type=float, default=1.0, help="C_T, probability a label is right"
    )
    parser.add_argument(
        "--likelihood", type=float, default=1.0, help="L_T, probability of answering at all"
    )
    parser.add_argument(
        "--delay-actions", type=int, default=0, help="response delay in the robot's actions"
    )
    parser.add_argument(
        "--delay-s", type=float, default=0.0, help="wall-clock pause before each answer"
    )
    parser.add_argument(
        "--spec", type=str, help="the whole teacher spec as JSON (overrides the flags above)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the labels' randomness")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    add_zenoh_arguments(parser)
    return parser


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = build_parser(argparse.ArgumentParser(prog=prog) if prog else None)
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    try:
        if args.spec:
            spec = TeacherSpec.model_validate_json(args.spec)
        else:
            spec = TeacherSpec(
                name=args.name,
                policy=args.policy,
                consistency=args.consistency,
                likelihood=args.likelihood,
                delay_actions=args.delay_actions,
                delay_s=args.delay_s,
            )
    except ValidationError as exc:
        raise SystemExit(format_validation_error(exc, "teacher options")) from None
    stop_on_signals()
    with Bus(ZenohOptions.from_args(args), args.study, "teacher", spec.name) as bus:
        log.info("oracle %s (%s) teaching study %s", spec.name, spec.policy, args.study)
        try:
            run(bus, spec, seed=args.seed)
        except KeyboardInterrupt:
            log.info("oracle stopping")
    return 0
