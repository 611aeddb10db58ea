"""Command line of the simulator service."""

from __future__ import annotations

import argparse
import logging
import threading

from schemas.roles import bus_role
from schemas.study import SimRun, StudyFileError, field_default, run_spec
from services.bus import Bus, ZenohOptions, add_spec_arguments, add_zenoh_arguments
from services.bus.service import setup_logging, stop_on_signals
from services.sim.envs import list_environments
from services.sim.service import serve

log = logging.getLogger("services.sim")


def description() -> str:
    """What the simulator serves, with the environments `amps envs` lists (the same list)."""
    return (
        "Serve one environment per robot (describe, reset, step, render, model) on the bus. "
        f"Environments: {', '.join(list_environments())} (`amps envs` shows their sizes), and "
        "any other registered Gymnasium environment with Discrete spaces and a transition "
        "table P (docs/own-task.md)."
    )


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="python -m services.sim")
    parser.description = description()
    settings = add_spec_arguments(parser, "the simulator's SimRun")
    settings.add_argument("--study", help="study id")
    name = field_default(SimRun, "name")
    settings.add_argument("--name", default=name, help=f"this simulator's name (default: {name})")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    add_zenoh_arguments(parser)
    return parser


SETTINGS = ("study", "name")
"""The flags a spec file stands for (None: not given)."""


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = build_parser(argparse.ArgumentParser(prog=prog) if prog else None)
    args = parser.parse_args(argv, namespace=argparse.Namespace(**dict.fromkeys(SETTINGS)))
    setup_logging(args.verbose)
    given = {k: v for k in SETTINGS if (v := getattr(args, k)) is not None}
    try:
        spec = run_spec(SimRun, args.spec, given)
    except StudyFileError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    stop_on_signals()
    with Bus(ZenohOptions.from_args(args), spec.study, bus_role("sim"), spec.name) as bus:
        sim = serve(bus)
        log.info("simulator %s serving study %s", spec.name, spec.study)
        try:
            threading.Event().wait()
        except KeyboardInterrupt:
            served = len(sim.slots)
            log.info("simulator stopping (%d robot%s served)", served, "" if served == 1 else "s")
        finally:
            sim.close()
    return 0
