"""`amps sweep --backend slurm`, against a real one-node SLURM (deploy/slurm/test-cluster.sh).

The cluster tests bring the test cluster up in their own folder, on free ports, and stop the
daemons they started, by pid, at the end (also when a test fails). Where the cluster cannot be
brought up (slurm or munge not installed, not root, no submitit) they skip, saying why, except
in CI (CI=true), where they fail: `.ci/run` installs the packages first.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from amps.sweep import load_sweep
from tests import helpers
from tests.helpers import ROOT, amps

SCRIPT = ROOT / "deploy" / "slurm" / "test-cluster.sh"
SMOKE = ROOT / "deploy" / "sweeps" / "smoke.toml"
SBIN = ("/usr/sbin", "/sbin")
DAEMONS = ("munge/munged.pid", "slurmctld.pid", "slurmd.pid")
WAIT_S = 120.0
"""The longest any wait of these tests may take."""


def write_sweep(tmp_path: Path, body: str, episodes: int = 30) -> Path:
    return helpers.write_sweep(tmp_path, body, episodes)


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(encoding="utf-8") as f:
        return list(csv.DictReader(f))


def wait_until(what: str, condition: Callable[[], bool], timeout: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.2)


# ------------------------------------------------------------------------------------------
# Without a cluster: the sweep file's [sweep.slurm] and the flags' errors.
# ------------------------------------------------------------------------------------------


def test_the_slurm_table_reads_and_names_a_bad_field(tmp_path: Path) -> None:
    body = """
[sweep]
id = "s"
study = "base.toml"
seeds = 1
[sweep.slurm]
partition = "cpu"
time_min = 30
mem_gb = 2.5
array_parallelism = 8
setup = ["module load python"]
[[sweep.points]]
condition = "q_learning"
"""
    slurm = load_sweep(write_sweep(tmp_path, body)).meta.slurm
    assert (slurm.partition, slurm.time_min, slurm.mem_gb) == ("cpu", 30, 2.5)
    assert slurm.array_parallelism == 8 and slurm.setup == ["module load python"]
    assert slurm.cpus_per_task is None
    bad = write_sweep(tmp_path, body.replace("time_min = 30", "time = 30"))
    result = amps("sweep", str(bad), "--dry-run")
    assert result.returncode == 2
    assert "sweep.slurm.time" in result.stdout and "Traceback" not in result.stdout


def test_slurm_without_sbatch_says_what_is_missing(tmp_path: Path) -> None:
    empty = tmp_path / "bin"
    empty.mkdir()
    result = subprocess.run(
        [sys.executable, "-m", "amps.cli", "sweep", str(SMOKE), "--backend", "slurm"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PATH": str(empty)},
    )
    assert result.returncode == 2
    lines = [line for line in result.stdout.splitlines() if line.strip()]
    assert lines == [lines[0]] and "no sbatch" in lines[0], result.stdout
    assert "Traceback" not in result.stdout + result.stderr


def test_backend_flags_belong_to_their_backend(tmp_path: Path) -> None:
    local = amps("sweep", str(SMOKE), "--partition", "cpu", "--out", str(tmp_path / "a"))
    assert local.returncode == 2 and "--partition is for --backend slurm" in local.stdout
    slurm = amps("sweep", str(SMOKE), "--backend", "slurm", "--parallel", "2")
    assert slurm.returncode == 2 and "--array-parallelism" in slurm.stdout
    assert not (tmp_path / "a").exists()


# ------------------------------------------------------------------------------------------
# The test cluster.
# ------------------------------------------------------------------------------------------


def _why_no_cluster() -> str | None:
    path = os.pathsep.join([os.environ.get("PATH", ""), *SBIN])
    needed = ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "srun")
    absent = [b for b in needed if shutil.which(b, path=path) is None]
    if absent:
        return (
            f"slurm or munge is not installed (no {', '.join(absent)}): "
            f"{SCRIPT.relative_to(ROOT)} install, as root"
        )
    if os.geteuid() != 0:
        return "the test cluster's daemons run as root"
    try:
        import submitit  # noqa: F401
    except ImportError:
        return "submitit is not installed: pip install -e '.[slurm]'"
    return None


def _hold(port: int) -> socket.socket:
    """A socket holding `port` on every address (where the daemons listen): bound with
    SO_REUSEADDR and not listening, so that no other program is given it, while a daemon,
    which binds with SO_REUSEADDR too, may listen on it."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("", port))
    except OSError:
        sock.close()
        raise
    return sock


def _held_port_pair(hold: contextlib.ExitStack) -> int:
    """A port p with p and p + 1 (slurmctld's and slurmd's) held until `hold` closes (not
    found free and let go, for another program to take before the daemons start)."""
    for _ in range(200):
        first = _hold(0)
        port = int(first.getsockname()[1])
        if port >= 65535:
            first.close()
            continue
        try:
            second = _hold(port + 1)
        except OSError:
            first.close()
            continue
        hold.enter_context(first)
        hold.enter_context(second)
        return port
    raise RuntimeError("no two free consecutive ports")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """The test cluster, up for this module's tests; the environment that reaches it."""
    reason = _why_no_cluster()
    if reason:
        if os.environ.get("CI"):
            pytest.fail(f"the SLURM tests must run in CI: {reason}")
        pytest.skip(reason)
    folder = tmp_path_factory.mktemp("slurm")
    with contextlib.ExitStack() as ports:  # the daemons' ports, held until they are down
        env = {
            **os.environ,
            "AMPS_SLURM_PORT": str(_held_port_pair(ports)),
            "PATH": os.pathsep.join([os.environ.get("PATH", ""), *SBIN]),
            "SLURM_CONF": str(folder / "slurm.conf"),
        }
        pids: list[int] = []
        try:
            up = subprocess.run(
                [str(SCRIPT), "up", str(folder)],
                capture_output=True,
                text=True,
                timeout=WAIT_S,
                env=env,
            )
            pids = [int(p.read_text()) for name in DAEMONS if (p := folder / name).exists()]
            if up.returncode != 0:
                message = f"cannot bring up the test cluster: {up.stderr.strip()}"
                if os.environ.get("CI"):
                    pytest.fail(message)
                pytest.skip(message)
            yield env
        finally:
            subprocess.run(
                [str(SCRIPT), "down", str(folder)],
                capture_output=True,
                text=True,
                timeout=3 * WAIT_S,
                env=env,
            )
            for pid in pids:  # the daemons this fixture started, whatever `down` managed
                if _alive(pid):
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGKILL)
            assert not [pid for pid in pids if _alive(pid)], (
                "a test cluster daemon is still running"
            )


def sweep_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "amps.cli", "sweep", *args]


def run_sweep(env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        sweep_cmd(*args), cwd=ROOT, capture_output=True, text=True, timeout=4 * WAIT_S, env=env
    )


def sweep_in_background(
    env: dict[str, str], *args: str
) -> contextlib.AbstractContextManager[subprocess.Popen[str]]:
    """`amps sweep ARGS` started in the background; killed, by its pid, if it still runs when
    the block ends."""
    return helpers.running_amps("sweep", *args, env=env)


def queue(env: dict[str, str]) -> dict[str, str]:
    """The test cluster's queue: job id -> state."""
    shown = subprocess.run(
        ["squeue", "-h", "-r", "-o", "%i %T"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        check=True,
    )
    return dict(line.split() for line in shown.stdout.splitlines() if line.strip())


def cancel_all(env: dict[str, str]) -> None:
    jobs = list(queue(env))
    if jobs:
        subprocess.run(["scancel", *jobs], timeout=60, env=env, check=False)
    wait_until("the queue to empty", lambda: not queue(env))


def markers(out: Path) -> dict[str, dict[str, object]]:
    """Each point folder's done marker, by the folder's name."""
    return {m.parent.name: json.loads(m.read_text()) for m in out.glob("points/*/done")}


def runs_of(out: Path) -> dict[str, list[Path]]:
    return {p.name: sorted(p.glob("runs/*/*")) for p in out.glob("points/*")}


# ------------------------------------------------------------------------------------------
# Through the test cluster.
# ------------------------------------------------------------------------------------------


@pytest.mark.e2e
def test_the_smoke_sweep_on_slurm_gives_the_local_results(
    cluster: dict[str, str], tmp_path: Path
) -> None:
    local = amps("sweep", str(SMOKE), "--out", str(tmp_path / "local"), timeout=4 * WAIT_S)
    assert local.returncode == 0, local.stdout + local.stderr
    out = tmp_path / "slurm"
    result = run_sweep(cluster, str(SMOKE), "--backend", "slurm", "--out", str(out))
    assert result.returncode == 0, result.stdout + result.stderr
    assert "submitted 2 points as job array" in result.stderr
    assert "2 done" in result.stdout

    def rows(folder: Path) -> list[dict[str, str]]:
        return [
            {k: v for k, v in r.items() if k != "run_dir"} for r in read_csv(folder / "results.csv")
        ]

    slurm_rows, local_rows = rows(out), rows(tmp_path / "local")
    assert len(slurm_rows) == 6 and slurm_rows == local_rows
    done = markers(out)
    assert len(done) == 2
    arrays = {m["slurm_array"] for m in done.values()}
    assert len(arrays) == 1  # one job array
    [array] = arrays
    assert sorted(str(m["slurm_job"]) for m in done.values()) == [f"{array}_0", f"{array}_1"]
    for name, marker in done.items():
        kept = json.loads((out / "points" / name / "slurm.json").read_text())
        assert kept["job"] == marker["slurm_job"] and kept["array"] == array
    assert (out / "sweep_summary.csv").exists() and (out / "fronts.png").exists()
    again = run_sweep(cluster, str(SMOKE), "--backend", "slurm", "--out", str(out))
    assert again.returncode == 0 and "2 cached" in again.stdout
    assert "submitted" not in again.stderr and markers(out) == done


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_a_driver_killed_mid_way_resubmits_only_the_unfinished_points(
    cluster: dict[str, str], tmp_path: Path
) -> None:
    sid = f"k9-{uuid.uuid4().hex[:6]}"
    path = write_sweep(
        tmp_path,
        f"""
[sweep]
id = "{sid}"
study = "base.toml"
seeds = 2
grid = {{ "learner.tau" = [0.3, 0.5] }}
[sweep.slurm]
array_parallelism = 1
[[sweep.points]]
condition = "q_learning"
[[sweep.points]]
condition = "policy_shaping"
""",
        episodes=400,
    )
    out = tmp_path / "out"
    args = (str(path), "--backend", "slurm", "--out", str(out))

    def next_one_running() -> bool:
        finished = {str(m["slurm_job"]) for m in markers(out).values()}
        running = [j for j, s in queue(cluster).items() if s == "RUNNING"]
        return bool(finished) and bool(set(running) - finished)

    with sweep_in_background(cluster, *args) as driver:
        wait_until("a point done and the next one running", next_one_running)
        driver.send_signal(signal.SIGKILL)
        driver.wait(timeout=WAIT_S)
    # The array goes on without its driver. Its queued tasks are lost too here (cancelled, as a
    # cluster may drop them): those points, and only those, must be submitted again.
    [array] = {m["slurm_array"] for m in markers(out).values()}
    pending = [j for j, s in queue(cluster).items() if s == "PENDING"]
    assert pending
    subprocess.run(["scancel", *pending], timeout=60, env=cluster, check=True)
    wait_until("the cancelled tasks to leave", lambda: not set(pending) & set(queue(cluster)))
    jobs = json.loads((out / "slurm" / "jobs.json").read_text())
    folder_of = {record["job"]: record["folder"] for record in jobs.values()}
    done_before, runs_before = markers(out), runs_of(out)
    in_flight = [j for j, s in queue(cluster).items() if s == "RUNNING"]

    again = run_sweep(cluster, *args)
    assert again.returncode == 0, again.stdout + again.stderr
    # A task running when the driver died may finish before the new driver looks: kept then.
    kept = re.search(r"(\d+) points? finished before: kept", again.stderr)
    assert kept, again.stderr
    assert len(done_before) <= int(kept.group(1)) <= len(done_before) + len(in_flight)
    done = markers(out)
    assert len(done) == 4
    for name, marker in done_before.items():  # finished points: not run again
        assert done[name] == marker and runs_of(out)[name] == runs_before[name]
    for job in in_flight:  # running when the driver died: watched, not submitted again
        assert done[folder_of[job]]["slurm_job"] == job
    resubmitted = {n for n, m in done.items() if m["slurm_array"] != array}
    assert resubmitted == {folder_of[j] for j in pending}, again.stderr
    [new_array] = {done[n]["slurm_array"] for n in resubmitted}
    assert f"submitted {len(pending)} point" in again.stderr
    assert f"as job array {new_array}" in again.stderr
    assert all(len(runs) == 1 for runs in runs_of(out).values())  # each point ran once
    rows = read_csv(out / "results.csv")
    assert len(rows) == 8 and all(r["auc"] != "" for r in rows)


@pytest.mark.e2e
def test_a_failing_point_is_reported_with_its_log(cluster: dict[str, str], tmp_path: Path) -> None:
    path = write_sweep(
        tmp_path,
        """
[sweep]
id = "fail"
study = "base.toml"
seeds = 1
[[sweep.points]]
condition = "q_learning"
[[sweep.points]]
condition = "q_learning"
name = "broken"
set = { "env.id" = "NoSuchEnv-v0" }
""",
    )
    out = tmp_path / "out"
    # without the check `amps sweep` makes up front, the broken point fails on the cluster
    args = ["sweep", str(path), "--backend", "slurm", "--out", str(out)]
    result = subprocess.run(
        [*helpers.amps_unchecked(tmp_path), *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=4 * WAIT_S,
        env=cluster,
    )
    assert result.returncode == 1, result.stdout + result.stderr
    assert "point failed:" in result.stderr and "broken" in result.stderr
    [log] = out.glob("points/*broken*/amps-run.log")
    assert f"its log: {log}" in result.stderr and "NoSuchEnv-v0" in result.stderr
    assert "Traceback" not in result.stdout
    assert [r["point"] for r in read_csv(out / "results.csv")] == ["q_learning"]


@pytest.mark.e2e
def test_a_task_killed_on_the_cluster_is_reported_with_its_log(
    cluster: dict[str, str], tmp_path: Path
) -> None:
    path = write_sweep(
        tmp_path,
        '[sweep]\nid = "gone"\nstudy = "base.toml"\nseeds = 1\n'
        '[[sweep.points]]\ncondition = "q_learning"\n',
        episodes=10_000_000,
    )
    out = tmp_path / "out"
    with sweep_in_background(cluster, str(path), "--backend", "slurm", "--out", str(out)) as p:
        wait_until("the task to run", lambda: list(queue(cluster).values()) == ["RUNNING"])
        subprocess.run(["scancel", *queue(cluster)], timeout=60, env=cluster, check=True)
        stdout, _ = p.communicate(timeout=WAIT_S)
    assert p.returncode == 1, stdout
    assert "point failed:" in stdout and "CANCELLED" in stdout
    assert "_log.err" in stdout and "amps-run.log" in stdout
    assert not queue(cluster)


@pytest.mark.e2e
@pytest.mark.parametrize("choice", ["cancel", "keep"])
def test_ctrl_c_cancels_or_keeps_the_array(
    cluster: dict[str, str], tmp_path: Path, choice: str
) -> None:
    path = write_sweep(
        tmp_path,
        '[sweep]\nid = "ctrlc"\nstudy = "base.toml"\nseeds = 1\n'
        '[[sweep.points]]\ncondition = "q_learning"\n'
        '[[sweep.points]]\ncondition = "policy_shaping"\n',
        episodes=10_000_000,
    )
    out = tmp_path / "out"
    args = (str(path), "--backend", "slurm", "--out", str(out), "--on-interrupt", choice)
    try:
        with sweep_in_background(cluster, *args) as p:
            wait_until(
                "both tasks to run", lambda: list(queue(cluster).values()) == ["RUNNING"] * 2
            )
            p.send_signal(signal.SIGINT)
            stdout, _ = p.communicate(timeout=WAIT_S)
        assert p.returncode == 130, stdout
        assert "interrupted" in stdout
        if choice == "cancel":
            assert "cancelled 2 tasks" in stdout and not queue(cluster)
        else:
            assert "left 2 tasks" in stdout and "scancel" in stdout
            assert list(queue(cluster).values()) == ["RUNNING"] * 2
    finally:
        cancel_all(cluster)
    assert not list(out.glob("points/*/done"))


@pytest.mark.e2e
def test_ctrl_c_on_a_terminal_asks_whether_to_cancel(
    cluster: dict[str, str], tmp_path: Path
) -> None:
    import pty
    import threading

    path = write_sweep(
        tmp_path,
        '[sweep]\nid = "ask"\nstudy = "base.toml"\nseeds = 1\n'
        '[[sweep.points]]\ncondition = "q_learning"\n',
        episodes=10_000_000,
    )
    master, slave = pty.openpty()
    screen = bytearray()

    def read() -> None:
        with contextlib.suppress(OSError):
            while chunk := os.read(master, 65536):
                screen.extend(chunk)

    with helpers.ctrl_c_reaches_children():
        proc = subprocess.Popen(
            sweep_cmd(str(path), "--backend", "slurm", "--out", str(tmp_path / "out")),
            cwd=ROOT,
            stdin=slave,
            stdout=slave,
            stderr=slave,
            env=cluster,
            start_new_session=True,
        )
    os.close(slave)
    threading.Thread(target=read, daemon=True).start()
    try:
        wait_until("the task to run", lambda: list(queue(cluster).values()) == ["RUNNING"])
        proc.send_signal(signal.SIGINT)
        wait_until("the question", lambda: b"cancel the array's 1 unfinished task" in screen)
        os.write(master, b"y\n")
        assert proc.wait(timeout=WAIT_S) == 130
        wait_until("the last words", lambda: b"interrupted: finished points" in screen)
        assert b"cancelled 1 task" in screen
        assert not queue(cluster)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        with contextlib.suppress(OSError):
            os.close(master)
        cancel_all(cluster)


@pytest.mark.e2e
def test_what_the_cluster_refuses_or_cannot_give_is_said(
    cluster: dict[str, str], tmp_path: Path
) -> None:
    out = tmp_path / "out"
    refused = run_sweep(
        cluster, str(SMOKE), "--backend", "slurm", "--out", str(out), "--partition", "nosuch"
    )
    assert refused.returncode == 1
    assert "error: sbatch refused the job array:" in refused.stdout
    assert "Invalid partition" in refused.stdout and "Traceback" not in refused.stdout
    args = ("--cpus-per-task", "4096", "--on-interrupt", "cancel")
    said = tmp_path / "said.txt"
    with said.open("w") as log, helpers.ctrl_c_reaches_children():
        p = subprocess.Popen(
            sweep_cmd(str(SMOKE), "--backend", "slurm", "--out", str(out), *args),
            cwd=ROOT,
            stdout=log,
            stderr=subprocess.STDOUT,
            text=True,
            env=cluster,
        )
        try:
            wait_until("the warning", lambda: "tasks wait with reason" in said.read_text())
            p.send_signal(signal.SIGINT)
            assert p.wait(timeout=WAIT_S) == 130, said.read_text()
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
    stdout = said.read_text()
    assert "tasks wait with reason PartitionConfig" in stdout and "--cpus-per-task" in stdout
    assert not queue(cluster)
