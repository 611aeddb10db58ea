"""Progress of the long commands (`amps run`, `amps sweep`).

On a terminal, rich's live bar. Elsewhere (piped, to a file, CI) rich draws no live bar (no
carriage returns, no escape codes) and prints the bar once, as it ends; `PipedLines` adds a
plain line of progress now and then, so that a log shows the run going. `--no-progress`
(`show=False`) turns both off; what else the commands print is kept.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

from rich.console import Console
from rich.progress import Progress, ProgressColumn

PIPED_WIDTH = 250
"""Columns the results tables may take when the output is not a terminal (a log file, a pipe):
wide enough that no column of the widest table is cut."""

PIPED_PROGRESS_S = 30.0
"""With the output not on a terminal, a line of progress this often (the first at once)."""


def progress_bar(*columns: str | ProgressColumn, console: Console, show: bool = True) -> Progress:
    """Rich's progress bar on `console`, left on the screen when done; none with `show` off."""
    return Progress(*columns, console=console, transient=False, disable=not show)


@dataclass
class PipedLines:
    """A plain line of progress every PIPED_PROGRESS_S when `console` is not a terminal (and
    `show` is on); nothing on a terminal, where the live bar says it."""

    console: Console
    show: bool = True
    every_s: float = field(default_factory=lambda: PIPED_PROGRESS_S)
    _said_at: float = -math.inf

    @property
    def on(self) -> bool:
        return self.show and not self.console.is_terminal

    def say(self, line: str) -> None:
        """Print `line` (plain text) if the last line was said at least `every_s` ago."""
        if self.on and time.monotonic() - self._said_at >= self.every_s:
            self._said_at = time.monotonic()
            self.console.print(line, markup=False, highlight=False, soft_wrap=True)


def stdout_console() -> Console:
    """The console results are printed on: the terminal's width, or PIPED_WIDTH when piped."""
    return Console() if sys.stdout.isatty() else Console(width=PIPED_WIDTH)
