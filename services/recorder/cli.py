"""Command line of the recorder service."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from pathlib import Path
from types import FrameType

from schemas.roles import bus_role, fixed_name
from schemas.study import RecorderRun, StudyFileError, field_default, run_spec
from services.bus import Bus, ZenohOptions, add_spec_arguments, add_zenoh_arguments
from services.bus.service import setup_logging
from services.recorder.service import BATCH, DRAIN_S, FLUSH_S, RecorderConfig, run
from services.recorder.store import STORE_NAME, StoreError

log = logging.getLogger("services.recorder")

DEFAULT_STORE = Path(STORE_NAME)
"""The store of a recorder started by hand without --store: in the current folder."""


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="python -m services.recorder")
    parser.description = (
        "Record every message of a study into an SQLite store (WAL), for reports and replay. "
        "A store that exists is appended to."
    )
    settings = add_spec_arguments(parser, "the recorder's RecorderRun")
    settings.add_argument("--study", help="study id")
    settings.add_argument(
        "--store",
        type=Path,
        default=DEFAULT_STORE,
        help=f"the store file (default: ./{DEFAULT_STORE})",
    )
    settings.add_argument(
        "--no-policies",
        dest="fetch_policies",
        action="store_false",
        default=field_default(RecorderRun, "fetch_policies"),
        help="do not ask the oracle for its teacher policy when a robot finishes",
    )
    parser.add_argument(
        "--flush-ms",
        type=float,
        default=FLUSH_S * 1e3,
        help=f"longest wait before a message is committed (default: {FLUSH_S * 1e3:.0f})",
    )
    parser.add_argument(
        "--batch", type=int, default=BATCH, help=f"most rows per commit (default: {BATCH})"
    )
    parser.add_argument(
        "--drain-s",
        type=float,
        default=DRAIN_S,
        help=f"on stop, how long to keep listening for messages in flight (default: {DRAIN_S})",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    add_zenoh_arguments(parser)
    return parser


SETTINGS = ("study", "store", "fetch_policies")
"""The flags a spec file stands for (None: not given)."""


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = build_parser(argparse.ArgumentParser(prog=prog) if prog else None)
    args = parser.parse_args(argv, namespace=argparse.Namespace(**dict.fromkeys(SETTINGS)))
    setup_logging(args.verbose)
    if args.flush_ms <= 0 or args.batch < 1 or args.drain_s < 0:
        parser.error("--flush-ms must be > 0, --batch >= 1 and --drain-s >= 0")
    given = {k: v for k in SETTINGS if (v := getattr(args, k)) is not None}
    try:
        spec = run_spec(RecorderRun, args.spec, given, lambda g: {"store": DEFAULT_STORE, **g})
    except StudyFileError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    config = RecorderConfig(
        store=spec.store,
        flush_s=args.flush_ms / 1e3,
        batch=args.batch,
        drain_s=args.drain_s,
        fetch_policies=spec.fetch_policies,
    )
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("signal %d: draining and stopping", signum)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        with Bus(
            ZenohOptions.from_args(args), spec.study, bus_role("recorder"), fixed_name("recorder")
        ) as bus:
            run(bus, config, stop)
    except StoreError as exc:
        log.error("%s", exc)
        return 2
    return 0
