"""Command line of the learner service."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from pydantic import ValidationError

from schemas.study import RobotRun, format_validation_error
from services.bus import Bus, RemoteError, RequestTimeout, ZenohOptions, add_zenoh_arguments
from services.bus.service import setup_logging, stop_on_signals
from services.learner.checkpoint import CheckpointError
from services.learner.conditions import REGISTRY
from services.learner.service import PEERS_WAIT_S, report_failure, run, wait_for_services

log = logging.getLogger("services.learner")


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="python -m services.learner")
    parser.description = (
        "Run one robot: Q-learning with Boltzmann exploration and policy shaping, "
        "against the simulator and teacher on the bus."
    )
    parser.add_argument(
        "--spec",
        type=Path,
        help="the robot's RobotRun as a JSON file (what `amps run` writes for each robot)",
    )
    parser.add_argument("--study", help="study id (with no --spec)")
    parser.add_argument("--robot", help="robot id (with no --spec)")
    parser.add_argument(
        "--condition",
        choices=sorted(REGISTRY),
        default="q_learning",
        help="learning condition (with no --spec; default: q_learning; `amps conditions` "
        "describes them)",
    )
    parser.add_argument(
        "--env", default="amps/CautiousGrid-v0", help="Gymnasium environment id (with no --spec)"
    )
    parser.add_argument("--episodes", type=int, default=200, help="episodes (with no --spec)")
    parser.add_argument("--seed", type=int, default=0, help="seed (with no --spec)")
    parser.add_argument("--teacher", default="oracle", help="teacher name (with no --spec)")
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
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    add_zenoh_arguments(parser)
    return parser


def load_spec(args: argparse.Namespace) -> RobotRun:
    if args.spec is not None:
        try:
            return RobotRun.model_validate_json(args.spec.read_text(encoding="utf-8"))
        except OSError as exc:
            raise SystemExit(f"cannot read {args.spec}: {exc}") from None
        except ValidationError as exc:
            raise SystemExit(format_validation_error(exc, str(args.spec))) from None
    if not args.study or not args.robot:
        raise SystemExit("give --spec FILE, or --study and --robot")
    raw = {
        "study": args.study,
        "robot": args.robot,
        "condition": args.condition,
        "env": {"id": args.env},
        "learner": {},
        "episodes": args.episodes,
        "seed": args.seed,
        "teacher": args.teacher if REGISTRY[args.condition].uses_teacher else None,
        "trainer": "trainer" if REGISTRY[args.condition].uses_model else None,
    }
    try:
        return RobotRun.model_validate(raw)
    except ValidationError as exc:
        raise SystemExit(format_validation_error(exc, "command line")) from None


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = build_parser(argparse.ArgumentParser(prog=prog) if prog else None)
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    spec = load_spec(args)
    stop_on_signals()
    with Bus(ZenohOptions.from_args(args), spec.study, "learner", spec.robot) as bus:
        try:
            wait_for_services(bus, set(args.wait_for))
            run(bus, spec, args.checkpoints)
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
