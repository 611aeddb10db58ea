"""What every service's main needs: logging and a clean stop on SIGTERM."""

from __future__ import annotations

import logging
import signal
import sys
from collections.abc import Callable
from types import FrameType


def setup_logging(verbose: bool = False) -> None:
    """Log to stderr with the time, the level and the logger's name."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    logging.getLogger("zenoh").setLevel(logging.WARNING)


def _interrupt(signum: int, _frame: FrameType | None) -> None:
    # Once: a second SIGTERM while shutting down would interrupt the clean-up itself.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise KeyboardInterrupt(f"signal {signum}")


def stop_on_signals() -> None:
    """Turn SIGTERM into KeyboardInterrupt, so `with` blocks close their sessions on the way out."""
    signal.signal(signal.SIGTERM, _interrupt)


def run_main(main: Callable[[], int]) -> int:
    """Run a service's main: a stop (SIGTERM after `stop_on_signals`, or Ctrl-C) that comes
    before the service handles it itself, as while its session opens, ends it quietly (130)."""
    try:
        return main()
    except KeyboardInterrupt as exc:
        logging.getLogger("service").info("interrupted (%s)", exc or "Ctrl-C")
        return 130
