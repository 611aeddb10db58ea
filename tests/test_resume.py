"""A learner killed and restarted with the same robot id resumes from its checkpoint."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from schemas.messages import EpisodeSummary, FeedbackLabel
from schemas.study import EnvSpec, LearnerParams, RobotRun, TeacherSpec
from services.learner.checkpoint import CheckpointError, CheckpointStore
from services.learner.service import run as run_learner
from tests.conftest import BusFactory
from tests.helpers import wait_for, wait_sim, wait_until
from tests.test_integration import start_oracle

pytestmark = pytest.mark.zenoh


def spec(episodes: int, condition: str = "policy_shaping") -> RobotRun:
    return RobotRun(
        study="t",
        robot="ps-0",
        condition=condition,  # type: ignore[arg-type]
        env=EnvSpec(id="amps/CautiousGrid-v0"),
        learner=LearnerParams(label_timeout_s=3.0),
        episodes=episodes,
        seed=4,
        teacher="oracle",
    )


def test_resume_continues_the_episode_count_and_keeps_every_label(
    make_bus: BusFactory, sim_service: object, tmp_path: Path
) -> None:
    observer = make_bus("launcher", "observer")
    episodes: list[EpisodeSummary] = []
    labels: list[FeedbackLabel] = []
    observer.subscribe(observer.keys.episode("*"), EpisodeSummary, lambda m, _: episodes.append(m))
    observer.subscribe(observer.keys.label("*", "*"), FeedbackLabel, lambda m, _: labels.append(m))
    stop, thread = start_oracle(make_bus, TeacherSpec(consistency=1.0))
    try:
        first = run_learner(make_bus("learner", "a"), spec(3), tmp_path)
        second = run_learner(make_bus("learner", "b"), spec(6), tmp_path)
    finally:
        stop.set()
        thread.join(5)
    wait_for(lambda: len(episodes) == 6)
    assert [e.episode for e in episodes] == list(range(6))
    given = sum(lab.label is not None for lab in labels)
    counted = sum(e.labels_positive + e.labels_negative for e in episodes)
    assert counted == given
    assert np.abs(second.delta).sum() >= np.abs(first.delta).sum()
    assert second.delta.sum() == pytest.approx(sum(lab.label or 0 for lab in labels))


def test_journal_labels_survive_a_crash_mid_episode(tmp_path: Path) -> None:
    store = CheckpointStore(tmp_path, "r")
    store.journal("a", 1, 2, 1)
    store.journal("b", 1, 2, -1)
    with (tmp_path / "r.labels.jsonl").open("a") as f:
        f.write('{"label_id": "c", "sta')  # torn by the crash
    assert [e.label_id for e in CheckpointStore(tmp_path, "r").journal_entries()] == ["a", "b"]


def test_a_checkpoint_of_another_spec_is_refused(tmp_path: Path) -> None:
    store = CheckpointStore(tmp_path, "r")
    store.path.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="unreadable"):
        store.load("{}")


@pytest.mark.e2e
def test_kill_9_mid_study_and_resume(tmp_path: Path, endpoint: str, make_bus: BusFactory) -> None:
    """A learner process killed with SIGKILL and restarted goes on from its checkpoint."""
    root = Path(__file__).resolve().parents[1]
    spec_file = tmp_path / "robot.json"
    spec_file.write_text(
        spec(400, condition="q_learning").model_copy(update={"teacher": None}).model_dump_json()
    )
    flags = ["--connect", endpoint]
    procs: list[subprocess.Popen[bytes]] = []

    def start(*argv: str) -> subprocess.Popen[bytes]:
        proc = subprocess.Popen([sys.executable, "-m", *argv], cwd=root)
        procs.append(proc)
        return proc

    observer = make_bus("launcher", "observer")
    episodes: list[EpisodeSummary] = []
    observer.subscribe(observer.keys.episode("*"), EpisodeSummary, lambda m, _: episodes.append(m))
    try:
        start("services.sim", "--study", "t", *flags)
        wait_sim(observer, "ps-0")
        ckpts = tmp_path / "ckpt"
        learner = start(
            "services.learner", "--spec", str(spec_file), "--checkpoints", str(ckpts), *flags
        )
        # a checkpoint, and the episode it was written after heard
        wait_until(lambda: (ckpts / "ps-0.npz").exists() and episodes, "a checkpoint")
        os.kill(learner.pid, signal.SIGKILL)
        learner.wait(10)
        seen_before_kill = len(episodes)
        assert 0 < seen_before_kill < 400
        resumed = start(
            "services.learner", "--spec", str(spec_file), "--checkpoints", str(ckpts), *flags
        )
        assert resumed.wait(120) == 0
        wait_for(lambda: len({e.episode for e in episodes}) == 400)
        numbers = sorted({e.episode for e in episodes})
        assert numbers == list(range(400)), "a gap in the episode count"
        assert episodes[-1].total_steps == sum({e.episode: e.steps for e in episodes}.values()), (
            "steps counted twice or lost"
        )
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()


def test_label_bookkeeping_stays_bounded() -> None:
    """A long study's learner remembers only its recent label and query ids (they come twice
    only within seconds), so its memory and its checkpoints stay the same size."""
    from services.learner.service import RECENT_IDS, BoundedClock, RecentIds

    seen = RecentIds()
    for i in range(3 * RECENT_IDS):
        seen.add(f"id-{i}")
        seen.add(f"id-{i}")  # twice: kept once
    assert len(seen) == RECENT_IDS
    assert f"id-{3 * RECENT_IDS - 1}" in seen and "id-0" not in seen
    assert next(iter(seen)) == f"id-{2 * RECENT_IDS}"
    seen.discard(f"id-{3 * RECENT_IDS - 1}")
    assert f"id-{3 * RECENT_IDS - 1}" not in seen and len(seen) == RECENT_IDS - 1
    clock = BoundedClock()
    for i in range(2 * RECENT_IDS):
        clock[f"q-{i}"] = i
    assert len(clock) == RECENT_IDS and "q-0" not in clock and clock[f"q-{2 * RECENT_IDS - 1}"]


def test_a_checkpoint_of_the_earlier_layout_still_loads(tmp_path: Path) -> None:
    """Checkpoints once held their metadata as a numpy string; they still resume."""
    import json

    store = CheckpointStore(tmp_path, "ps-0")
    meta = {
        "spec": "k",
        "episodes_done": 3,
        "clock": 30,
        "transitions": [[0, 1, 2, 4]],
        "known": [0, 2],
        "t": 1,
        "since_request": 0,
        "snapshots": 0,
        "labels_seen": ["a", "b"],
        "pending_labels": [],
        "agent_rng": {},
        "robot_rng": {},
    }
    zeros = np.zeros((2, 2))
    np.savez(
        store.path, q=zeros, delta=zeros, judged=zeros.astype(int), meta=np.array(json.dumps(meta))
    )
    ckpt = store.load("k")
    assert ckpt is not None and ckpt.episodes_done == 3 and ckpt.labels_seen == ["a", "b"]
    store.close()
