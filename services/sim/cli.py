"""Command line of the simulator service."""

from __future__ import annotations

import argparse
import logging
import threading

from services.bus import Bus, ZenohOptions, add_zenoh_arguments
from services.bus.service import setup_logging, stop_on_signals
from services.sim.service import serve

log = logging.getLogger("services.sim")


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="python -m services.sim")
    parser.description = (
        "Serve one environment per robot (describe, reset, step, render, model) on the bus. "
        "Environments: Gymnasium toy-text ids (CliffWalking-v1, Taxi-v3, FrozenLake-v1) and "
        "amps/CautiousGrid-v0."
    )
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
            log.info("simulator stopping (%d robots served)", len(sim.slots))
        finally:
            sim.close()
    return 0
