"""Progress of the long commands (`amps run`, `amps sweep`).

On a terminal, rich's live bar. Elsewhere (piped, to a file, CI) rich draws no live bar (no
carriage returns, no escape codes) and prints the bar once, as it ends; `PipedLines` adds a
plain line of progress now and then, so that a log shows the run going. `--no-progress`
(`show=False`) turns both off; what else the commands print is kept.

A command run by another (each point of `amps sweep` is an `amps run`) is told by the
environment variable PROGRESS_FILE where to keep its counts: its bar writes them there, as
JSON, at most every MIRROR_S (and once as it ends), whether it is shown or not; the parent
reads them with `read_progress`. Nothing happens per step: the bar is advanced per episode,
and between writes that costs a clock reading.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import Progress, ProgressColumn, TaskID

PIPED_WIDTH = 250
"""Columns the results tables may take when the output is not a terminal (a log file, a pipe):
wide enough that no column of the widest table is cut."""

PIPED_PROGRESS_S = 30.0
"""With the output not on a terminal, a line of progress this often (the first at once)."""


PROGRESS_FILE = "AMPS_PROGRESS_FILE"
"""The environment variable naming the file a command's progress bar keeps its counts in."""

MIRROR_S = 1.0
"""The counts are written to the PROGRESS_FILE at most this often."""


def progress_bar(*columns: str | ProgressColumn, console: Console, show: bool = True) -> Progress:
    """Rich's progress bar on `console`, left on the screen when done; none with `show` off.
    With PROGRESS_FILE set, it also keeps its counts in that file (`MirroredProgress`)."""
    target = os.environ.get(PROGRESS_FILE)
    return MirroredProgress(
        *columns,
        console=console,
        transient=False,
        disable=not show,
        mirror=Path(target) if target else None,
    )


class MirroredProgress(Progress):
    """A rich Progress that writes its tasks' counts (`completed`, `total`: sums over its
    tasks) to `mirror`, at most every MIRROR_S and as it stops; a failed write is let go (the
    counts are for show, never worth stopping a run for)."""

    def __init__(
        self, *columns: str | ProgressColumn, mirror: Path | None = None, **kwargs: Any
    ) -> None:
        super().__init__(*columns, **kwargs)
        self.mirror = mirror
        self._mirrored_at = -math.inf

    def add_task(
        self,
        description: str,
        start: bool = True,
        total: float | None = 100.0,
        completed: int = 0,
        visible: bool = True,
        **fields: Any,
    ) -> TaskID:
        task = super().add_task(description, start, total, completed, visible, **fields)
        self._write(force=True)
        return task

    def update(
        self,
        task_id: TaskID,
        *,
        total: float | None = None,
        completed: float | None = None,
        advance: float | None = None,
        description: str | None = None,
        visible: bool | None = None,
        refresh: bool = False,
        **fields: Any,
    ) -> None:
        super().update(
            task_id,
            total=total,
            completed=completed,
            advance=advance,
            description=description,
            visible=visible,
            refresh=refresh,
            **fields,
        )
        self._write()

    def advance(self, task_id: TaskID, advance: float = 1) -> None:
        super().advance(task_id, advance)
        self._write()

    def stop(self) -> None:
        super().stop()
        self._write(force=True)

    def _write(self, force: bool = False) -> None:
        if self.mirror is None:
            return
        now = time.monotonic()
        if not force and now - self._mirrored_at < MIRROR_S:
            return
        self._mirrored_at = now
        tasks = self.tasks
        completed = sum(task.completed for task in tasks)
        total = sum(task.total or 0 for task in tasks)
        write_progress(self.mirror, int(completed), int(total))


def write_progress(path: Path, completed: int, total: int) -> None:
    """Write the counts to `path` whole (a reader never sees half a file); errors let go."""
    partial = path.with_name(path.name + ".part")
    with contextlib.suppress(OSError):
        partial.write_text(json.dumps({"completed": completed, "total": total}), encoding="utf-8")
        os.replace(partial, path)


def read_progress(path: Path) -> int | None:
    """The `completed` count a command last wrote to `path`; None if there is none yet (or
    the file cannot be read)."""
    with contextlib.suppress(OSError, ValueError, TypeError, KeyError):
        completed = json.loads(path.read_text(encoding="utf-8"))["completed"]
        if isinstance(completed, int) and completed >= 0:
            return completed
    return None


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


def stderr_console() -> Console:
    """The console progress is shown on (`amps sweep`'s): the terminal's width, or PIPED_WIDTH
    when the error output is not a terminal, so that the bar drawn once at the end is whole."""
    return Console(stderr=True) if sys.stderr.isatty() else Console(stderr=True, width=PIPED_WIDTH)
