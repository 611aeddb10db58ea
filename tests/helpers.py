"""Helpers for tests that run `amps` as a user does, and find the processes it started."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def amps(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """Run `amps ARGS` from the project's folder and capture what it prints."""
    return subprocess.run(
        [sys.executable, "-m", "amps.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def cmdline(pid: int) -> bytes:
    """A process's command line, its arguments separated by NUL ('' once it is gone)."""
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes()
    except OSError:
        return b""


def processes_with(marker: str) -> list[int]:
    """Pids of processes whose command line mentions `marker` (a test's unique study id)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        if marker.encode() in cmdline(int(entry.name)):
            pids.append(int(entry.name))
    return pids


@contextlib.contextmanager
def running_amps(*args: str) -> Iterator[subprocess.Popen[str]]:
    """`amps ARGS` started in the background (stdout and stderr together, as text); killed, by
    its pid, if it is still running when the block ends — also when the test fails."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "amps.cli", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
