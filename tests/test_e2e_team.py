"""Whole studies of a team that shares one teacher, through `amps run`: across hosts, and with
its trainer killed after a teammate ended. Apart from tests/test_e2e.py so the two files run in
two workers."""

from __future__ import annotations

import contextlib
import csv
import os
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.helpers import amps, own_study_id, running_amps, wait_until
from tests.test_e2e import pid_of, stored

pytestmark = pytest.mark.e2e


@pytest.fixture
def study_id() -> Iterator[str]:
    yield from own_study_id("e2e")


def test_a_teacher_of_limited_time_across_three_hosts_gives_the_in_process_study(
    tmp_path: Path, study_id: str, tcp_port: int
) -> None:
    """A teacher of limited time (one model for it) across three hosts on loopback, TLS and
    access control on: the lab runs the router, the oracle, the trainer and the recorder, one
    robot host the sim and two robots, the other a third. Its episodes, labels, fleet.csv and
    requests.csv are those of the same study in one process."""
    body = f"""
[study]
id = "{study_id}"
episodes = 40
[env]
id = "amps/CautiousGrid-v0"
[teacher]
policy = "cautious"
answer_actions = 30
expire_actions = 30
[trainer]
scope = "teacher"
[[robots]]
condition = "active_amps"
count = 3
"""
    hosts = f"""
[hosts.lab]
address = "127.0.0.1"
router = true
router_port = {tcp_port}
services = ["teacher", "trainer", "recorder"]
[hosts.robot-a]
address = "127.0.0.1"
services = ["sim"]
robots = ["active-amps-0", "active-amps-1"]
[hosts.robot-b]
address = "127.0.0.1"
robots = ["active-amps-2"]
"""
    across, alone = tmp_path / "across.toml", tmp_path / "alone.toml"
    across.write_text(body + hosts, encoding="utf-8")
    alone.write_text(body, encoding="utf-8")
    security = tmp_path / "security"
    init = amps("security", "init", str(across), "--out", str(security))
    assert init.returncode == 0, init.stdout + init.stderr

    def host(name: str) -> contextlib.AbstractContextManager[subprocess.Popen[str]]:
        folder = str(security / "hosts" / name)
        runs = str(tmp_path / f"runs-{name}")
        return running_amps(
            "run", str(across), "--host", name, "--runs", runs, "--security", folder
        )

    with host("lab") as lab, host("robot-a") as robot_a, host("robot-b") as robot_b:
        for proc in (robot_a, robot_b, lab):
            out, _ = proc.communicate(timeout=240)
            assert proc.returncode == 0, out
    local = amps("run", str(alone), "--engine", "inprocess", "--runs", str(tmp_path / "runs"))
    assert local.returncode == 0, local.stdout + local.stderr
    [far] = list((tmp_path / "runs-lab" / study_id).iterdir())
    [near] = list((tmp_path / "runs" / study_id).iterdir())
    for name in ("fleet.csv", "requests.csv"):
        assert (far / name).read_text() == (near / name).read_text(), name

    timing = ("wall_time_s", "label_id", "query_id", "sent_at")  # ids and clocks differ

    def rows(folder: Path, name: str) -> list[dict[str, str]]:
        with (folder / name).open() as f:
            found = [{k: v for k, v in r.items() if k not in timing} for r in csv.DictReader(f)]
        return sorted(found, key=lambda r: tuple(r.values()))

    for name in ("episodes.csv", "summary.csv", "labels.csv"):
        assert rows(far, name) == rows(near, name), name
    assert len(rows(far, "episodes.csv")) == 120


def test_a_trainer_killed_after_a_teammate_ended_keeps_the_team_going(
    tmp_path: Path, study_id: str
) -> None:
    """One model for the teacher, two robots: the short one ends after 5 episodes; then the
    trainer is killed and started again. It never heard the short robot say it was done; the
    oracle's status says so, so the long robot does not wait for the short one's snapshots (it
    would wait 120 s, then go on unrepeatable), and the short one's labels come back into the
    team's model from the teacher."""
    path = tmp_path / "study.toml"
    path.write_text(
        f"""
[study]
id = "{study_id}"
episodes = 800
[env]
id = "amps/CautiousGrid-v0"
[teacher]
policy = "cautious"
[trainer]
scope = "teacher"
[[robots]]
id = "short"
condition = "active_amps"
episodes = 5
[[robots]]
id = "long"
condition = "active_amps"
""",
        encoding="utf-8",
    )
    runs = tmp_path / "runs"

    def short_done() -> bool:
        sql = "SELECT payload FROM messages WHERE type = 'robot.status' AND robot = 'short-0'"
        return any('"done"' in row["payload"] for row in stored(runs, study_id, sql))

    with running_amps("run", str(path), "--runs", str(runs)) as proc:
        wait_until(lambda: short_done() or proc.poll() is not None, "the short robot done")
        pid = pid_of(study_id, "services.trainer")
        assert pid is not None and proc.poll() is None, "the study ended before the kill"
        os.kill(pid, signal.SIGKILL)
        out, _ = proc.communicate(timeout=240)
    assert proc.returncode == 0, out
    assert "was killed: restarted it" in out, out
    [run_dir] = list((runs / study_id).iterdir())
    trainer_log = (run_dir / "logs" / "trainer.log").read_text(errors="replace")
    assert "(done before this trainer started)" in trainer_log, trainer_log[-3000:]
    long_log = (run_dir / "logs" / "learner-long-0.log").read_text(errors="replace")
    assert "did not come within" not in long_log, long_log[-3000:]
