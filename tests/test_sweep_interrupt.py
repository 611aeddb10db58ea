"""Ctrl-C stops a local `amps sweep` promptly: its running points get STOP_GRACE_S to stop by
themselves, then are killed; finished points are kept, and a re-run resumes."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from amps.progress import read_progress
from amps.sweep import PROGRESS_NAME, STOP_GRACE_S
from tests.helpers import amps, running_amps, wait_for, wait_until, write_sweep

SITE = """
import signal
import sys

# The fork server of a sweep's in-process points: it and the points it starts ignore Ctrl-C,
# as a point busy a long time writing a long run's partial results would seem to.
if "multiprocessing.forkserver" in " ".join(getattr(sys, "orig_argv", [])):
    signal.signal(signal.SIGINT, signal.SIG_IGN)
"""


def descendants(pid: int) -> set[int]:
    """The processes under `pid` (its children, theirs, ...), from /proc."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        with contextlib.suppress(OSError, ValueError, IndexError):
            stat = (entry / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            children.setdefault(ppid, []).append(int(entry.name))
    found: set[int] = set()
    todo = [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def alive(pid: int) -> bool:
    with contextlib.suppress(OSError):
        stat = (Path("/proc") / str(pid) / "stat").read_text()
        return stat.rsplit(")", 1)[1].split()[0] != "Z"
    return False


@contextlib.contextmanager
def killed_at_the_end(pids: set[int]) -> Iterator[set[int]]:
    """Kill, by pid, whatever of `pids` (filled in by the test) still runs when the block ends."""
    try:
        yield pids
    finally:
        for pid in pids:
            if alive(pid):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)


def point(out: Path, label: str) -> Path:
    found = list(out.glob(f"points/base-{label}-*"))
    return found[0] if found else out / "missing"


@pytest.mark.e2e
@pytest.mark.timeout(400)
def test_ctrl_c_kills_points_slow_to_stop_and_a_rerun_resumes(tmp_path: Path) -> None:
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(SITE, encoding="utf-8")
    path = write_sweep(
        tmp_path,
        """
[sweep]
id = "ctrl-c"
study = "base.toml"
seeds = 1
[[sweep.points]]
condition = "q_learning"
set = { "study.episodes" = 50000 }
[[sweep.points]]
condition = "q_learning"
name = "other"
set = { "study.episodes" = 40000, "learner.tau" = 0.3 }
[[sweep.points]]
condition = "q_learning"
name = "short"
set = { "study.episodes" = 20 }
""",
    )
    out = tmp_path / "out"
    paths = [str(site), *filter(None, [os.environ.get("PYTHONPATH")])]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(paths)}
    args = ("sweep", str(path), "--out", str(out), "--parallel", "3", "--no-progress")

    def running(label: str) -> bool:
        folder = point(out, label)
        return not (folder / "done").exists() and (read_progress(folder / PROGRESS_NAME) or 0) > 0

    with killed_at_the_end(set()) as started, running_amps(*args, env=env) as sweep:
        wait_until(
            lambda: (
                (point(out, "short") / "done").exists()
                and running("q_learning")
                and running("other")
            ),
            "the short point done, the two long ones running",
            timeout=120,
        )
        started |= descendants(sweep.pid)
        assert started, "no point processes under the sweep"
        sent = time.monotonic()
        sweep.send_signal(signal.SIGINT)
        stdout, _ = sweep.communicate(timeout=120)
        took = time.monotonic() - sent
        assert sweep.returncode == 130, stdout
        # the points ignore SIGINT: killed after STOP_GRACE_S, not waited for
        assert took < STOP_GRACE_S + 20, f"the sweep took {took:.1f} s to stop:\n{stdout}"
        assert wait_for(lambda: not [p for p in started if alive(p)], timeout=30)
    assert "interrupted: stopping the 2 running points" in stdout, stdout
    for label in ("q_learning episodes=50000", "other episodes=40000 tau=0.3"):
        assert f"stopped {label} on base: killed after {STOP_GRACE_S:g} s" in stdout, stdout
    assert "1 done" in stdout and "2 interrupted" in stdout
    short = json.loads((point(out, "short") / "done").read_text())

    again = amps("sweep", str(path), "--out", str(out), "--no-progress", timeout=300)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "1 cached" in again.stdout and "2 done" in again.stdout
    assert json.loads((point(out, "short") / "done").read_text()) == short  # not run again
    assert len(list(point(out, "short").glob("runs/*/*"))) == 1
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 4  # the header and a robot of each point
