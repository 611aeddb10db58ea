"""Command line of the simulator service."""

from __future__ import annotations

import argparse
import logging
import threading

from services.bus import Bus, ZenohOptions, add_zenoh_arguments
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
    parser.add_argument("--study", required=True, help="study id")
    parser.add_argument("--name", default="sim", help="this simulator's name (default: sim)")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    add_zenoh_arguments(parser)
    return parser


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = build_parser(argparse.ArgumentParser(prog=prog) if prog else None)
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    stop_on_signals()
    with Bus(ZenohOptions.from_args(args), args.study, "sim", args.name) as bus:
        sim = serve(bus)
        log.info("simulator %s serving study %s", args.name, args.study)
        try:
            threading.Event().wait()
        except KeyboardInterrupt:
            served = len(sim.slots)
            log.info("simulator stopping (%d robot%s served)", served, "" if served == 1 else "s")
        finally:
            sim.close()
    return 0
