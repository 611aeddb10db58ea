"""Command line of the teacher console, and the entry point the study launcher calls."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from schemas.keys import check_id
from schemas.roles import bus_role
from services.bus import Bus, ZenohOptions, add_zenoh_arguments
from services.teacher_console.settings import ConsoleSettings
from services.teacher_console.state import QUEUE_POLICIES

log = logging.getLogger("services.teacher_console")


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="python -m services.teacher_console")
    parser.description = (
        "The teacher console: join a study as a named teacher, serve the robots' attention "
        "requests, label their actions, and work on the distractor task in between."
    )
    parser.add_argument("--study", required=True, help="study id")
    parser.add_argument("--name", default=None, help="the teacher's name (default: teacher)")
    parser.add_argument(
        "--order", choices=QUEUE_POLICIES, default=None, help="queue order (default: arrival)"
    )
    parser.add_argument(
        "--auto-next", action="store_true", default=None, help="take the next request by itself"
    )
    parser.add_argument("--away", action="store_true", help="start away rather than present")
    parser.add_argument("--watch", metavar="ROBOT", help="watch this robot from the start")
    parser.add_argument("--no-distractor", action="store_true", help="hide the distractor task")
    parser.add_argument("--distractor-seed", type=int, default=None, help="seed of the problems")
    parser.add_argument(
        "--log",
        type=Path,
        metavar="FILE",
        help="write the console's log to FILE (the screen is "
        "the terminal's, so nothing is logged by default)",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    add_zenoh_arguments(parser)
    return parser


def settings_from_args(args: argparse.Namespace) -> ConsoleSettings:
    """Flags over AMPS_CONSOLE_* environment variables over defaults."""
    given: dict[str, Any] = {"study": args.study}
    if args.name is not None:
        given["teacher"] = args.name
    if args.order is not None:
        given["order"] = args.order
    if args.auto_next:
        given["auto_next"] = True
    if args.away:
        given["start_away"] = True
    if args.watch:
        given["watch"] = args.watch
    if args.no_distractor:
        given["distractor"] = False
    if args.distractor_seed is not None:
        given["distractor_seed"] = args.distractor_seed
    settings = ConsoleSettings(**given)
    check_id(settings.study, "study id")
    check_id(settings.teacher, "teacher name")
    return settings


def run_console(
    settings: ConsoleSettings, options: ZenohOptions, stop: threading.Event | None = None
) -> int:
    """Open the bus as teacher `settings.teacher` and run the console until the teacher quits
    (or `stop` is set: the console then goes away and closes)."""
    from services.teacher_console.app import TeacherConsole
    from services.teacher_console.bridge import Bridge, Publisher, Sink

    with Bus(options, settings.study, bus_role("teacher"), settings.teacher) as bus:
        bridges: list[Bridge] = []

        def link(sink: Sink) -> Publisher:
            bridge = Bridge(
                bus,
                settings.teacher,
                sink,
                render_timeout_s=settings.render_timeout_s,
                check_period_s=settings.bus_check_period_s,
            )
            bridges.append(bridge)
            bridge.start()
            return bridge

        try:
            TeacherConsole(settings, link, stop=stop).run()
        finally:
            for bridge in bridges:
                bridge.close()
    return 0


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = build_parser(argparse.ArgumentParser(prog=prog) if prog else None)
    args = parser.parse_args(argv)
    if args.log is not None:
        logging.basicConfig(
            filename=args.log,
            level=logging.DEBUG if args.verbose else logging.INFO,
            format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
        )
    else:
        logging.getLogger().addHandler(logging.NullHandler())
        logging.lastResort = None
    try:
        settings = settings_from_args(args)
    except (ValidationError, ValueError) as exc:
        raise SystemExit(f"console options: {exc}") from None
    stop = threading.Event()  # SIGTERM (the study launcher at the study's end): leave cleanly
    signal.signal(signal.SIGTERM, lambda _signum, _frame: stop.set())
    try:
        return run_console(settings, ZenohOptions.from_args(args), stop=stop)
    except KeyboardInterrupt:
        return 130
