"""What every service's main needs: logging and a clean stop on SIGTERM."""

from __future__ import annotations

import logging
import signal
import sys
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
