"""Child processes of a study: started with their logs in the run folder, stopped by pid."""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import IO

PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the child: get SIGTERM when the launcher dies, so no service outlives it (Linux)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


@dataclass
class Child:
    name: str
    process: subprocess.Popen[bytes]
    log_path: Path
    log_file: IO[bytes]
    argv: list[str]
    restarts: int = 0
    terminal: bool = False
    """Runs on the launcher's terminal (see ProcessGroup.start)."""

    @property
    def pid(self) -> int:
        return self.process.pid

    def returncode(self) -> int | None:
        return self.process.poll()

    def last_lines(self, n: int = 15) -> list[str]:
        self.log_file.flush()
        try:
            with self.log_path.open(encoding="utf-8", errors="replace") as f:
                return [line.rstrip("\n") for line in deque(f, maxlen=n)]
        except OSError:
            return []


class ServiceDied(RuntimeError):
    """A service of the study exited before its time."""

    def __init__(self, child: Child, code: int) -> None:
        lines = "\n".join(f"    {line}" for line in child.last_lines())
        super().__init__(
            f"service {child.name} (pid {child.pid}) exited with code {code}; "
            f"its last log lines ({child.log_path}):\n{lines}"
        )
        self.child = child
        self.code = code


class ProcessGroup:
    """The processes a launcher started; `stop_all` ends them, and only them, by pid."""

    def __init__(self, log_dir: Path, env: dict[str, str] | None = None) -> None:
        self.log_dir = log_dir
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.children: dict[str, Child] = {}
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}

    def start(self, name: str, argv: list[str], terminal: bool = False) -> Child:
        """Start `argv` as `name`, its output in the log folder; with `terminal`, on this
        process's terminal instead (a screen program such as the teacher console, which keeps
        its own log)."""
        log_path = self.log_dir / f"{name.replace(':', '-')}.log"
        log_file = log_path.open("ab")
        process = subprocess.Popen(
            argv,
            stdin=None if terminal else subprocess.DEVNULL,
            stdout=None if terminal else log_file,
            stderr=None if terminal else subprocess.STDOUT,
            env=self.env,
            start_new_session=not terminal,  # the terminal's own keeps its keys and resizes
            preexec_fn=_die_with_parent,
        )
        previous = self.children.get(name)
        child = Child(name, process, log_path, log_file, argv, terminal=terminal)
        if previous is not None:
            previous.log_file.close()
            child.restarts = previous.restarts + 1
        self.children[name] = child
        return child

    def restart_killed(self, names: set[str], max_restarts: int) -> list[Child]:
        """Start again those of `names` that were killed by a signal (kill -9, OOM), at most
        `max_restarts` times each; returns the restarted children."""
        restarted = []
        for name in sorted(names):
            child = self.children[name]
            code = child.returncode()
            if code is not None and code < 0 and child.restarts < max_restarts:
                restarted.append(self.start(name, child.argv, terminal=child.terminal))
        return restarted

    def check(self, allowed_to_finish: set[str] | None = None) -> None:
        """Raise ServiceDied if a child has exited, unless it may finish and exited with 0."""
        for child in self.children.values():
            code = child.returncode()
            if code is None:
                continue
            if code == 0 and allowed_to_finish is not None and child.name in allowed_to_finish:
                continue
            raise ServiceDied(child, code)

    def stop(self, name: str, timeout: float = 5.0) -> None:
        child = self.children[name]
        if child.returncode() is None:
            with contextlib.suppress(ProcessLookupError):
                child.process.send_signal(signal.SIGTERM)
            try:
                child.process.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    child.process.kill()
                child.process.wait(timeout=timeout)
        child.log_file.close()

    def stop_all(self, timeout: float = 5.0, names: set[str] | None = None) -> None:
        """SIGTERM every child still running (of `names`, when given), then SIGKILL what has
        not exited in `timeout`."""
        running = [
            c
            for name, c in self.children.items()
            if c.returncode() is None and (names is None or name in names)
        ]
        for child in running:
            with contextlib.suppress(ProcessLookupError):
                child.process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for child in running:
            try:
                child.process.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    child.process.kill()
                child.process.wait(timeout=timeout)
        for name, child in self.children.items():
            if names is None or name in names:
                child.log_file.close()
