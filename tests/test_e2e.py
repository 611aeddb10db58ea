"""Whole studies through `amps run`, as a user runs them: subprocesses on a loopback endpoint."""

from __future__ import annotations

import contextlib
import csv
import io
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from typing import Any

import pytest
from rich.console import Console

from amps.launcher import Launcher
from amps.results import Collector
from schemas.messages import EpisodeSummary, FeedbackLabel
from schemas.study import load_study
from services.recorder.store import Store
from tests.helpers import (
    ROOT,
    amps,
    cmdline,
    own_study_id,
    processes_with,
    running_amps,
    teaching,
    wait_until,
)

pytestmark = pytest.mark.e2e


def study_file(
    tmp_path: Path, study_id: str, episodes: int, env: str = "amps/CautiousGrid-v0"
) -> Path:
    path = tmp_path / "study.toml"
    path.write_text(
        f"""
[study]
id = "{study_id}"
episodes = {episodes}

[env]
id = "{env}"

[teacher]
policy = "cautious"

[[robots]]
condition = "q_learning"

[[robots]]
condition = "policy_shaping"
""",
        encoding="utf-8",
    )
    return path


@pytest.fixture
def study_id() -> Iterator[str]:
    yield from own_study_id("e2e")


def test_amps_run_tiny_study(tmp_path: Path, study_id: str) -> None:
    result = amps("run", str(study_file(tmp_path, study_id, 5)), "--runs", str(tmp_path / "runs"))
    assert result.returncode == 0, result.stdout + result.stderr
    [run_dir] = list((tmp_path / "runs" / study_id).iterdir())
    with (run_dir / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 10
    assert {r["condition"] for r in rows} == {"q_learning", "policy_shaping"}
    assert all(r["agreement"] != "" for r in rows)
    with (run_dir / "labels.csv").open() as f:
        labels = list(csv.DictReader(f))
    ps_labels = sum(
        int(r["labels_positive"]) + int(r["labels_negative"])
        for r in rows
        if r["condition"] == "policy_shaping"
    )
    assert len(labels) == ps_labels > 0
    assert (run_dir / "learning_curve.png").stat().st_size > 1000
    assert (run_dir / "summary.csv").exists()
    assert "policy_shaping" in result.stdout
    assert not processes_with(study_id), "the launcher left processes behind"


class LossyCollector(Collector):
    """A launcher that misses every third episode summary and every third label the first
    time (as a link lost under load, or a process that ended with its messages still queued,
    would): the robots send them again when its receipts show they are missing."""

    def __init__(self) -> None:
        super().__init__()
        self.missed: set[tuple[str, int]] = set()
        self.missed_labels: set[str] = set()
        self.heard = 0

    def on_episode(self, msg: EpisodeSummary, key: str) -> None:
        if msg.episode % 3 == 0 and (msg.robot, msg.episode) not in self.missed:
            self.missed.add((msg.robot, msg.episode))
            return
        super().on_episode(msg, key)

    def on_label(self, msg: FeedbackLabel, key: str) -> None:
        self.heard += 1
        if self.heard % 3 == 0 and msg.label_id not in self.missed_labels:
            self.missed_labels.add(msg.label_id)
            return
        super().on_label(msg, key)


def test_episode_summaries_a_launcher_missed_are_sent_again(tmp_path: Path, study_id: str) -> None:
    path = study_file(tmp_path, study_id, 30)
    spec = load_study(path)
    launcher = Launcher(spec, path, tmp_path / "runs", console=Console(file=io.StringIO()))
    launcher.collector = LossyCollector()
    result = launcher.run()
    assert not result.interrupted
    with (result.run_dir / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(launcher.collector.missed) == 20
    assert len(launcher.collector.missed_labels) > 10
    assert sorted((r["robot"], int(r["episode"])) for r in rows) == sorted(
        (robot, e) for robot in ("q-learning-0", "policy-shaping-0") for e in range(30)
    )
    with (result.run_dir / "labels.csv").open() as f:
        given = sum(1 for r in csv.DictReader(f) if r["label"] != "")
    counted = sum(int(r["labels_positive"]) + int(r["labels_negative"]) for r in rows)
    assert given == counted > 0


def test_bad_study_file_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('[study]\nid = "x"\n[[robots]]\ncondition = "nope"\n')
    result = amps("run", str(path), "--runs", str(tmp_path / "runs"))
    assert result.returncode == 2
    assert "robots.0.condition" in result.stdout and str(path) in result.stdout
    assert "Traceback" not in result.stdout + result.stderr


def test_a_dying_service_is_named_with_its_log(tmp_path: Path, study_id: str) -> None:
    """An environment registered in the launcher's process only (docs/own-task.md) passes the
    check `amps run` makes up front; the sim, a process of its own, does not know it, and the
    learners that ask for it stop: the study fails naming one and its log."""
    path = study_file(tmp_path, study_id, 3, env="tests/Wobble-v0")
    script = tmp_path / "amps_with_wobble.py"
    script.write_text(
        "import sys\n\nimport gymnasium as gym\n\nfrom amps.cli import main\n\n"
        'gym.register("tests/Wobble-v0", '
        'entry_point="gymnasium.envs.toy_text.frozen_lake:FrozenLakeEnv")\n'
        "sys.exit(main(sys.argv[1:]))\n",
        encoding="utf-8",
    )
    result = subprocess.run(
        [sys.executable, str(script), "run", str(path), "--runs", str(tmp_path / "runs")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 1, result.stdout + result.stderr
    out = result.stdout
    assert "study failed" in out and "learner-" in out and "Wobble" in out
    assert "Traceback" not in out
    assert not processes_with(study_id)


def test_an_unknown_environment_is_refused_before_anything_starts(tmp_path: Path) -> None:
    path = study_file(tmp_path, "badenv", 3, env="CliffWalkin-v9")
    for argv in (["check", str(path)], ["run", str(path), "--runs", str(tmp_path / "runs")]):
        result = amps(*argv)
        assert result.returncode == 2
        assert "env.id" in result.stdout and "CliffWalkin-v9" in result.stdout
        assert "Traceback" not in result.stdout + result.stderr
    assert not (tmp_path / "runs").exists()


def interrupt_mid_study(tmp_path: Path, study_id: str, signum: int) -> tuple[int, str, Path]:
    """Start a long study, send `signum` to `amps run` once the robots have finished an episode
    (they checkpoint after each); its exit code, what it printed, and its run folder."""
    path = study_file(tmp_path, study_id, 100_000)
    runs = tmp_path / "runs"

    def episode_stored() -> bool:
        # The recorder holds a summary (the launcher's own copy may still be queued on a loaded
        # machine: the partial results take the store's).
        stores = list(runs.glob(f"{study_id}/*/store.sqlite"))
        try:
            with Store.open_readonly(stores[0], check=False) as store:
                return bool(store.rows("SELECT 1 FROM episodes LIMIT 1"))
        except Exception:  # not there yet
            return False

    def ready() -> bool:
        return bool(list(runs.glob(f"{study_id}/*/checkpoints/*"))) and episode_stored()

    with running_amps("run", str(path), "--runs", str(runs)) as proc:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not ready():
            time.sleep(0.2)
        assert ready(), "no robot checkpointed and had its episode stored in 90 s"
        proc.send_signal(signum)
        out, _ = proc.communicate(timeout=60)
    deadline = time.monotonic() + 30  # its services may still be exiting on a loaded machine
    while processes_with(study_id) and time.monotonic() < deadline:
        time.sleep(0.1)
    [run_dir] = list((runs / study_id).iterdir())
    return proc.returncode, out, run_dir


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_an_interrupted_study_stops_everything_and_keeps_partial_results(
    tmp_path: Path, study_id: str, signum: int
) -> None:
    code, out, run_dir = interrupt_mid_study(tmp_path, study_id, signum)
    assert code == 130, out
    assert "interrupted" in out
    assert not processes_with(study_id)
    with (run_dir / "episodes.csv").open() as f:
        assert len(list(csv.DictReader(f))) > 0
    for log_file in (run_dir / "logs").glob("*.log"):
        assert "Traceback" not in log_file.read_text(), log_file


def test_an_interrupted_study_keeps_its_finished_robots_measures(
    tmp_path: Path, study_id: str
) -> None:
    path = tmp_path / "study.toml"
    path.write_text(
        f"""
[study]
id = "{study_id}"
episodes = 100000

[teacher]
policy = "cautious"

[[robots]]
condition = "q_learning"
episodes = 20

[[robots]]
condition = "policy_shaping"
""",
        encoding="utf-8",
    )
    runs = tmp_path / "runs"

    def policy_stored() -> bool:
        stores = list(runs.glob(f"{study_id}/*/store.sqlite"))
        if not stores:
            return False
        try:
            with Store.open_readonly(stores[0], check=False) as store:
                return bool(
                    store.rows("SELECT 1 FROM teacher_policies WHERE robot = 'q-learning-0'")
                )
        except Exception:  # not there yet
            return False

    with running_amps("run", str(path), "--runs", str(runs)) as proc:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not policy_stored():
            time.sleep(0.2)
        assert policy_stored(), "the finished robot's teacher policy was never stored"
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, out
    [run_dir] = list((runs / study_id).iterdir())
    with (run_dir / "summary.csv").open() as f:
        summary = {r["robot"]: r for r in csv.DictReader(f)}
    assert summary["q-learning-0"]["auc"] != "", summary["q-learning-0"]
    assert summary["q-learning-0"]["final_agreement"] != ""


def test_a_killed_learner_is_restarted_and_resumes(tmp_path: Path, study_id: str) -> None:
    path = study_file(tmp_path, study_id, 300)
    runs = tmp_path / "runs"
    with running_amps("run", str(path), "--runs", str(runs)) as proc:
        deadline = time.monotonic() + 60
        victim = None
        while victim is None and time.monotonic() < deadline:
            learners = [p for p in processes_with(study_id) if b"services.learner" in cmdline(p)]
            checkpoints = list(runs.glob(f"{study_id}/*/checkpoints/policy-shaping-0.npz"))
            if learners and checkpoints:
                victim = next(p for p in learners if b"policy-shaping-0" in cmdline(p))
            time.sleep(0.1)
        assert victim is not None, "the learner never checkpointed"
        os.kill(victim, signal.SIGKILL)
        out, _ = proc.communicate(timeout=180)
    assert proc.returncode == 0, out
    assert "restarted it from its checkpoint" in out
    [run_dir] = list((runs / study_id).iterdir())
    with (run_dir / "episodes.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r["robot"] == "policy-shaping-0"]
    assert [int(r["episode"]) for r in rows] == list(range(300))
    with (run_dir / "labels.csv").open() as f:
        labels = [r for r in csv.DictReader(f) if r["robot"] == "policy-shaping-0"]
    counted = sum(int(r["labels_positive"]) + int(r["labels_negative"]) for r in rows)
    given = sum(1 for r in labels if r["label"] != "")
    # Labels given in the killed episode were journaled before they were applied: none lost.
    assert counted == given


def pid_of(study_id: str, module: str) -> int | None:
    for pid in processes_with(study_id):
        if f"-m\0{module}\0".encode() in cmdline(pid):
            return pid
    return None


READY = {
    "services.sim": ("sim", "serving study"),
    "services.oracle": ("oracle", "teaching study"),
    "services.trainer": ("trainer", " for study "),
    "services.recorder": ("recorder", "recording study"),
}
"""Each service's log (logs/NAME.log, appended to when it is started again) and what it
writes there once it is up."""


def up_again(proc: subprocess.Popen[str], runs: Path, study_id: str, module: str) -> bool:
    """Whether `module` has come up a second time in the study `proc` runs (its log says so),
    or the study is over."""
    name, ready = READY[module]
    logs = list(runs.glob(f"{study_id}/*/logs/{name}.log"))
    up = logs[0].read_text(errors="replace").count(ready) if logs else 0
    return up >= 2 or proc.poll() is not None


def wait_store(runs: Path, study_id: str, proc: subprocess.Popen[Any]) -> None:
    """Wait until the recorder of the host `proc` runs has made its store under `runs`: it is
    connected, so the host's router is up."""
    wait_until(
        lambda: proc.poll() is not None or list(runs.glob(f"{study_id}/*/store.sqlite")),
        f"a store in {runs}",
        every=0.2,
    )
    assert proc.poll() is None, f"amps run exited with {proc.returncode}"


def test_every_service_killed_mid_study_is_restarted(tmp_path: Path, study_id: str) -> None:
    """kill -9 the sim, the oracle, the trainer and the recorder, one after another, mid-study:
    the study completes, every robot's episodes are all there, every label counted once."""
    path = tmp_path / "study.toml"
    path.write_text(
        f"""
[study]
id = "{study_id}"
episodes = 400

[teacher]
policy = "cautious"

[learner]
label_timeout_s = 2.0
attention_wait_s = 2.0

[[robots]]
condition = "policy_shaping"

[[robots]]
condition = "active_amps"
""",
        encoding="utf-8",
    )
    runs = tmp_path / "runs"
    killed = []
    with running_amps("run", str(path), "--runs", str(runs)) as proc:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not list(runs.glob("*/*/checkpoints/*.npz")):
            time.sleep(0.1)
        for module in ("services.sim", "services.oracle", "services.trainer", "services.recorder"):
            pid = pid_of(study_id, module)
            if pid is None:
                break
            os.kill(pid, signal.SIGKILL)
            killed.append(module)
            restart_deadline = time.monotonic() + 30
            while time.monotonic() < restart_deadline:
                new = pid_of(study_id, module)
                if new is not None and new != pid:
                    break
                time.sleep(0.1)
            # up again before the next is killed (or the study is over)
            again = partial(up_again, proc, runs, study_id, module)
            wait_until(again, f"{module} up again", every=0.1)
        out, _ = proc.communicate(timeout=240)
    assert len(killed) == 4, f"the study ended before every service was killed: {killed}"
    assert proc.returncode == 0, out
    assert out.count("was killed: restarted it") >= 4, out
    [run_dir] = list((runs / study_id).iterdir())
    with (run_dir / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    for robot in ("policy-shaping-0", "active-amps-0"):
        episodes = [int(r["episode"]) for r in rows if r["robot"] == robot]
        assert episodes == list(range(400)), robot
    # what the killed recorder lost, the robots sent again when they were done
    store = Store.open_readonly(run_dir / "store.sqlite")
    try:
        stored = store.con.execute(
            "SELECT robot, count(DISTINCT episode) FROM episodes GROUP BY robot"
        )
        assert dict(stored.fetchall()) == {"policy-shaping-0": 400, "active-amps-0": 400}
        stored_ids = {
            label_id
            for (label_id,) in store.con.execute(
                "SELECT DISTINCT label_id FROM labels WHERE label IS NOT NULL"
            )
        }
    finally:
        store.close()
    with (run_dir / "labels.csv").open() as f:
        given = {r["label_id"] for r in csv.DictReader(f) if r["label"] != ""}
    counted = sum(int(r["labels_positive"]) + int(r["labels_negative"]) for r in rows)
    # the killed oracle's last answer may have reached the recorder and not its robot, which
    # took the restarted oracle's answer to the query asked again: counted once, that one
    counts = {"learners": counted, "labels.csv": len(given), "store": len(stored_ids)}
    assert len(set(counts.values())) == 1, counts
    assert stored_ids == given


class TwoHosts:
    """A study across two hosts on loopback: "lab" (router, teacher, sim, recorder; it collects
    the results) and "robots" (two policy-shaping robots), with its security made by `amps
    security init`."""

    def __init__(
        self, tmp_path: Path, study_id: str, port: int, episodes: int, extra: str = ""
    ) -> None:
        self.tmp_path, self.study_id = tmp_path, study_id
        self.path = tmp_path / "study.toml"
        self.path.write_text(
            f"""
[study]
id = "{study_id}"
episodes = {episodes}
[teacher]
policy = "cautious"
{extra}
[[robots]]
condition = "policy_shaping"
count = 2
[hosts.lab]
address = "127.0.0.1"
router = true
router_port = {port}
services = ["teacher", "sim", "recorder"]
[hosts.robots]
address = "127.0.0.1"
robots = ["policy-shaping-*"]
""",
            encoding="utf-8",
        )
        self.security = tmp_path / "security"
        init = amps("security", "init", str(self.path), "--out", str(self.security))
        assert init.returncode == 0, init.stdout + init.stderr

    def host(self, name: str) -> contextlib.AbstractContextManager[subprocess.Popen[str]]:
        """`amps run --host NAME` in the background (stopped by pid when the block ends)."""
        runs = str(self.tmp_path / f"runs-{name}")
        folder = str(self.security / "hosts" / name)
        return running_amps(
            "run", str(self.path), "--host", name, "--runs", runs, "--security", folder
        )

    def run_dir(self) -> Path:
        [run_dir] = list((self.tmp_path / "runs-lab" / self.study_id).iterdir())
        return run_dir


def test_a_study_across_two_hosts_on_loopback_with_tls(
    tmp_path: Path, study_id: str, tcp_port: int
) -> None:
    """`amps security init`, then `amps run --host` on both hosts at once: TLS, passwords and
    access control through the study's router. The robots wait for the teacher, the sim, the
    recorder and the results collector, so nothing is lost however the hosts start; the
    router's host collects and writes the results, the robots' host says where they are."""
    study = TwoHosts(tmp_path, study_id, tcp_port, episodes=8)
    with study.host("robots") as robots, study.host("lab") as lab:
        robots_out, _ = robots.communicate(timeout=120)
        lab_out, _ = lab.communicate(timeout=60)
    assert robots.returncode == 0, robots_out
    assert lab.returncode == 0, lab_out
    assert "results are collected and written on the router's host" in robots_out, robots_out
    assert "lost its router" not in lab_out, lab_out
    check_labels_once(study.run_dir(), robots=2, episodes=8)
    assert not list((tmp_path / "runs-robots").glob("*/*/episodes.csv"))


def test_the_router_killed_mid_study_is_restarted(
    tmp_path: Path, study_id: str, tcp_port: int
) -> None:
    """kill -9 the study's router (TLS, access control) mid-study: `amps run --host` starts it
    again, every client reconnects, the study completes, and every label is counted once by
    the learners, in the results and in the store."""
    from services.recorder.store import STORE_NAME, Store, StoreError

    study = TwoHosts(
        tmp_path,
        study_id,
        tcp_port,
        episodes=100,
        extra="delay_s = 0.002\n[learner]\nlabel_timeout_s = 2.0",
    )
    sec, host = study.security, study.host

    def router_pid() -> int | None:
        for pid in processes_with(str(sec)):
            if b"-m\0amps.router\0" in cmdline(pid):
                return pid
        return None

    def episodes_stored() -> int:
        stores = list((tmp_path / "runs-lab").glob(f"{study_id}/*/{STORE_NAME}"))
        if not stores:
            return 0
        try:
            with Store.open_readonly(stores[0]) as store:
                return store.count("robot.episode")
        except StoreError:  # not created yet
            return 0

    with host("lab") as lab:
        wait_store(tmp_path / "runs-lab", study_id, lab)
        with host("robots") as robots:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and episodes_stored() < 20:
                time.sleep(0.2)
            victim = router_pid()
            assert victim is not None
            os.kill(victim, signal.SIGKILL)
            restart_deadline = time.monotonic() + 30
            while time.monotonic() < restart_deadline and router_pid() in (None, victim):
                time.sleep(0.1)
            assert router_pid() not in (None, victim), "the router was not started again"
            robots_out, _ = robots.communicate(timeout=180)
        lab_out, _ = lab.communicate(timeout=60)
    assert robots.returncode == 0, robots_out
    assert lab.returncode == 0, lab_out
    assert "router was killed: restarted it" in lab_out, lab_out
    run_dir = study.run_dir()
    with (run_dir / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    for robot in ("policy-shaping-0", "policy-shaping-1"):
        assert [int(r["episode"]) for r in rows if r["robot"] == robot] == list(range(100))
    counted = sum(int(r["labels_positive"]) + int(r["labels_negative"]) for r in rows)
    with (run_dir / "labels.csv").open() as f:
        given = {r["label_id"] for r in csv.DictReader(f) if r["label"] != ""}
    with Store.open_readonly(run_dir / STORE_NAME) as store:
        stored = {
            r["label_id"] for r in store.rows("SELECT label_id FROM labels WHERE label IS NOT NULL")
        }
    assert counted == len(given) == len(stored) > 0
    assert stored == given


def human_study(path: Path, study_id: str, hosts: str = "") -> Path:
    """A study taught by a person ("tutor"): two policy-shaping robots, 4 episodes."""
    path.write_text(
        f"""
[study]
id = "{study_id}"
episodes = 4
[teacher]
kind = "human"
name = "tutor"
[learner]
label_timeout_s = 1.0
[[robots]]
condition = "policy_shaping"
count = 2
{hosts}""",
        encoding="utf-8",
    )
    return path


def stored_label_ids(runs: Path, study_id: str) -> set[str]:
    """The label ids in a run's store (none while it is not there yet)."""
    from services.recorder.store import STORE_NAME, Store, StoreError

    stores = list(runs.glob(f"{study_id}/*/{STORE_NAME}"))
    try:
        with Store.open_readonly(stores[0]) as store:
            rows = store.rows("SELECT label_id FROM labels WHERE label IS NOT NULL")
    except (IndexError, StoreError):
        return set()
    return {r["label_id"] for r in rows}


def check_labels_once(run_dir: Path, robots: int, episodes: int) -> None:
    """Every robot's episodes are there; every label is counted once by the learners, in the
    results and in the store."""
    with (run_dir / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    for i in range(robots):
        robot = f"policy-shaping-{i}"
        assert [int(r["episode"]) for r in rows if r["robot"] == robot] == list(range(episodes))
    counted = sum(int(r["labels_positive"]) + int(r["labels_negative"]) for r in rows)
    with (run_dir / "labels.csv").open() as f:
        given = {r["label_id"] for r in csv.DictReader(f) if r["label"] != ""}
    stored = stored_label_ids(run_dir.parent.parent, run_dir.parent.name)
    assert counted == len(given) == len(stored) > 0
    assert stored == given


def test_the_console_killed_mid_study_is_restarted(tmp_path: Path, study_id: str) -> None:
    """A person teaches through the console on a terminal (a pty here, the keys sent to it);
    kill -9 of the console mid-study: the launcher starts it again on the same terminal, the
    study completes, and every label given is counted once by the learners and in the store."""
    path = human_study(tmp_path / "study.toml", study_id)
    runs = tmp_path / "runs"
    with teaching("run", str(path), "--runs", str(runs)) as teacher:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and len(stored_label_ids(runs, study_id)) < 5:
            time.sleep(0.2)
        assert len(stored_label_ids(runs, study_id)) >= 5, teacher.text()
        victim = pid_of(study_id, "services.teacher_console")
        assert victim is not None
        os.kill(victim, signal.SIGKILL)
        restart_deadline = time.monotonic() + 30
        while time.monotonic() < restart_deadline and pid_of(
            study_id, "services.teacher_console"
        ) in (None, victim):
            time.sleep(0.1)
        assert pid_of(study_id, "services.teacher_console") not in (None, victim)
        labels_before = len(stored_label_ids(runs, study_id))
        teacher.proc.wait(timeout=240)
    assert teacher.proc.returncode == 0, teacher.text()
    [run_dir] = list((runs / study_id).iterdir())
    assert "console was killed: restarted it" in (run_dir / "logs" / "progress.log").read_text()
    assert len(stored_label_ids(runs, study_id)) > labels_before, "no label after the restart"
    check_labels_once(run_dir, robots=2, episodes=4)


def test_a_person_teaches_robots_on_another_host(
    tmp_path: Path, study_id: str, tcp_port: int
) -> None:
    """The teacher's host (with the router, the sim and the recorder) opens the console in its
    terminal; the robots run on another host; TLS, passwords and access control on. The
    console shows the robots' states (the teacher may ask the sim for renders) and its labels
    reach them; the console closes when every robot is done."""
    hosts = f"""
[hosts.lab]
address = "127.0.0.1"
router = true
router_port = {tcp_port}
services = ["teacher", "sim", "recorder"]
[hosts.robots]
address = "127.0.0.1"
robots = ["policy-shaping-*"]
"""
    path = human_study(tmp_path / "study.toml", study_id, hosts)
    sec = tmp_path / "security"
    init = amps("security", "init", str(path), "--out", str(sec))
    assert init.returncode == 0, init.stdout + init.stderr
    lab_runs, robot_runs = tmp_path / "runs-lab", tmp_path / "runs-robots"
    lab_args = ["run", str(path), "--host", "lab", "--runs", str(lab_runs)]
    with teaching(*lab_args, "--security", str(sec / "hosts" / "lab")) as teacher:
        wait_store(lab_runs, study_id, teacher.proc)
        robot_args = ["run", str(path), "--host", "robots", "--runs", str(robot_runs)]
        with running_amps(*robot_args, "--security", str(sec / "hosts" / "robots")) as robots:
            robots_out, _ = robots.communicate(timeout=180)
        teacher.proc.wait(timeout=60)
    assert robots.returncode == 0, robots_out
    assert teacher.proc.returncode == 0, teacher.text()
    [run_dir] = list((lab_runs / study_id).iterdir())
    check_labels_once(run_dir, robots=2, episodes=4)
    assert b"HHHHHHHHH" in teacher.screen, "the console drew no robot's state (render denied?)"


def test_progress_goes_on_in_lines_when_the_output_is_not_a_terminal(
    tmp_path: Path, study_id: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    import amps.progress

    monkeypatch.setattr(amps.progress, "PIPED_PROGRESS_S", 0.0)
    path = study_file(tmp_path, study_id, 40)
    text = io.StringIO()
    launcher = Launcher(load_study(path), path, tmp_path / "runs", console=Console(file=text))
    launcher.run()
    lines = [line for line in text.getvalue().splitlines() if " episodes, " in line]
    assert lines, text.getvalue()[-2000:]
    assert lines[-1].startswith(f"{study_id}: ")
    assert "labels" in lines[-1]


def stored(runs: Path, study_id: str, sql: str) -> list[dict[str, Any]]:
    """The rows `sql` finds in a running study's store; none while it is not there yet."""
    stores = list(runs.glob(f"{study_id}/*/store.sqlite"))
    try:
        with Store.open_readonly(stores[0], check=False) as store:
            return store.rows(sql)
    except Exception:  # not there yet
        return []


def test_ctrl_c_keeps_each_robots_auc_and_the_busy_teachers_log(
    tmp_path: Path, study_id: str
) -> None:
    """Interrupted over processes, a study keeps what the oracle alone holds, as in one
    process: every robot's teacher policy (its AUC, finished or not) and a teacher of limited
    time's log (fleet.csv, requests.csv)."""
    path = tmp_path / "study.toml"
    path.write_text(
        f'[study]\nid = "{study_id}"\nepisodes = 100000\n[env]\nid = "amps/CautiousGrid-v0"\n'
        '[teacher]\npolicy = "cautious"\nanswer_actions = 5\n'
        '[[robots]]\ncondition = "active_amps"\ncount = 2\n',
        encoding="utf-8",
    )
    runs = tmp_path / "runs"

    def episodes_stored() -> int:
        return len(stored(runs, study_id, "SELECT 1 FROM episodes LIMIT 4"))

    with running_amps("run", str(path), "--runs", str(runs)) as proc:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and episodes_stored() < 4:
            time.sleep(0.2)
        assert episodes_stored() >= 4, "the robots stored no episodes in 120 s"
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=90)
    assert proc.returncode == 130, out
    [run_dir] = list((runs / study_id).iterdir())
    with (run_dir / "summary.csv").open() as f:
        summary = list(csv.DictReader(f))
    assert len(summary) == 2 and all(row["auc"] != "" for row in summary), summary
    with (run_dir / "fleet.csv").open() as f:
        [fleet] = list(csv.DictReader(f))
    assert int(fleet["requests"]) > 0 and (run_dir / "requests.csv").exists()
    assert not processes_with(study_id)
