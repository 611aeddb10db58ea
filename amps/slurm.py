"""`amps sweep SWEEP --backend slurm`: a sweep's points as one SLURM job array, through submitit.

The driver (on a login node) writes each unfinished point's folder as the local backend does and
submits the points as one job array, one task per point (`executor.map_array`). Each task runs
`amps run` on its point with the chosen engine, exactly as a local sweep does, and marks it done
(with its job id) or failed, in the sweep folder on the cluster's shared filesystem. The driver
watches the array with squeue and scontrol (no accounting daemon needed) and the points'
markers, and at the end writes the same results.csv, sweep_summary.csv and plots.

The array's job ids are kept in `slurm/jobs.json` and each point's `slurm.json`: a driver that died
(kill -9, a lost login session) is replaced by running the same command. Finished points are
kept, tasks still queued or running are watched again, and only the other points are submitted.
Ctrl-C offers to cancel the array's unfinished tasks (`--on-interrupt`). submitit's pickles and
each task's own log are in `slurm/logs/`.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from rich.console import Console

from amps.progress import PipedLines, progress_bar
from amps.sweep import (
    PROCESSES_POINT_CORES,
    PROGRESS_NAME,
    STOP_TIMEOUT_S,
    EpisodeTally,
    Outcome,
    Point,
    SlurmSettings,
    Sweep,
    SweepRunner,
    _sigterm_as_interrupt,
    _tail,
    expected_cost,
    failure_detail,
    point_argv,
    point_env,
    run_folders,
    settle_point,
    sweep_columns,
    write_point,
)
from amps.text import count

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = ("sbatch", "squeue", "scontrol", "scancel", "srun")
"""What the driver calls (submitit submits with sbatch and runs each task with srun)."""
POLL_S = 2.0
"""How often the driver asks squeue about the array."""
MARKER_GRACE_S = 60.0
"""How long a task that left the queue may take to show its point's marker (a shared
filesystem's caches may lag behind the compute node that wrote it)."""
CANCEL_TIMEOUT_S = 120.0
"""How long cancelled tasks get to leave the queue (SLURM's KillWait is 30 s by default)."""
SQUEUE_SILENCE_S = 120.0
"""After this long without an answer from squeue, the driver says so (and goes on asking)."""
STUCK_REASONS = {
    "PartitionConfig": "the partition cannot give a task what it asks (--cpus-per-task, "
    "--mem-gb, --partition)",
    "PartitionTimeLimit": "the partition's time limit is shorter than --time-min",
    "PartitionNodeLimit": "the partition cannot give a task its nodes",
    "BadConstraints": "no node can give a task what it asks (--cpus-per-task, --mem-gb)",
}
"""squeue's reasons for a wait that will not end by itself, and what to change."""
RUNNING_STATES = ("RUNNING", "COMPLETING", "CONFIGURING", "STAGE_OUT", "SUSPENDED", "RESIZING")
"""squeue states counted as running; any other state of a listed task counts as queued."""


class SlurmError(RuntimeError):
    """SLURM cannot be used (a command or submitit missing) or refused the array: one line."""


def missing() -> str | None:
    """What `--backend slurm` lacks on this machine, or None."""
    absent = [c for c in COMMANDS if shutil.which(c) is None]
    if absent:
        return f"--backend slurm: no {absent[0]} on PATH (run it on a SLURM login node)"
    try:
        import submitit  # noqa: F401
    except ImportError:
        return "--backend slurm needs submitit: pip install 'active-amps[slurm]'"
    return None


@dataclass(frozen=True)
class SlurmOptions:
    """The job array's resources (the sweep file's `[sweep.slurm]` with the flags over it) and
    what Ctrl-C does."""

    settings: SlurmSettings
    on_interrupt: str = "ask"
    """ask (on a terminal; elsewhere keep), cancel (scancel the unfinished tasks) or keep."""
    poll_s: float = POLL_S


def cpus_per_task(settings: SlurmSettings, engine: str) -> int:
    if settings.cpus_per_task is not None:
        return settings.cpus_per_task
    return 1 if engine == "inprocess" else PROCESSES_POINT_CORES


# ------------------------------------------------------------------------------------------
# One array task, on a compute node.
# ------------------------------------------------------------------------------------------


def own_job_id() -> str:
    """This task's job id as squeue shows it: `<array>_<index>`, or the job's id if no array."""
    array = os.environ.get("SLURM_ARRAY_JOB_ID")
    index = os.environ.get("SLURM_ARRAY_TASK_ID")
    if array and index is not None:
        return f"{array}_{index}"
    return os.environ.get("SLURM_JOB_ID", "")


def run_point_task(folder: str, out: str, engine: str) -> str:
    """An array task: `amps run` on the point in `folder`, as a local sweep runs it; marks the
    point done (with the task's job id) or failed. Returns the point's status."""
    point_dir, out_dir = Path(folder), Path(out)
    job = own_job_id()
    (point_dir / "failed").unlink(missing_ok=True)
    (point_dir / PROGRESS_NAME).unlink(missing_ok=True)  # an earlier, unfinished run's
    before = run_folders(point_dir)
    with (point_dir / "amps-run.log").open("wb") as log:
        child = subprocess.Popen(
            point_argv(point_dir, engine),
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=point_env(point_dir),  # its episodes done, in the point's folder
            preexec_fn=_ignore_warning_signal,
        )
        try:
            code = child.wait()
        except BaseException:
            # submitit's handler of SLURM's warning signal (the time limit near, or preemption):
            # stop the point as Ctrl-C does (partial results, not done), then let it go on
            _stop(child)
            raise
    status, run_dir = settle_point(
        point_dir, out_dir, before, code, slurm_job=job, slurm_array=job.split("_")[0]
    )
    if status == "failed":
        failed = {"code": code, "slurm_job": job, "run_dir": str(run_dir or "")}
        (point_dir / "failed").write_text(json.dumps(failed), encoding="utf-8")
    return status


def _ignore_warning_signal() -> None:
    """In the point's process: SLURM signals every process of the task before its time limit
    (or on preemption); only submitit's handler in the task should act on it."""
    signal.signal(signal.SIGUSR2, signal.SIG_IGN)


def _stop(child: subprocess.Popen[bytes]) -> None:
    with contextlib.suppress(ProcessLookupError):
        child.send_signal(signal.SIGINT)
    try:
        child.wait(timeout=STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        child.kill()
        child.wait()


# ------------------------------------------------------------------------------------------
# The queue, through squeue, scontrol and scancel.
# ------------------------------------------------------------------------------------------


def _slurm(*argv: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout, check=False)


class Queued(NamedTuple):
    """A task in the queue, as squeue shows it."""

    state: str
    name: str
    reason: str
    """Why it waits (Priority, Resources, PartitionConfig, ...), or None."""


def queue_states(arrays: set[str]) -> dict[str, Queued] | None:
    """The tasks of these arrays still in the queue, by job id; None if squeue failed (the
    controller busy or unreachable), so nothing is concluded from it."""
    if not arrays:
        return {}
    try:
        done = _slurm("squeue", "-h", "-r", "-o", "%i|%T|%r|%j", "-j", ",".join(sorted(arrays)))
    except (OSError, subprocess.TimeoutExpired):
        return None
    if done.returncode != 0:
        # every id unknown: the arrays have left the queue
        return {} if "Invalid job id" in done.stderr else None
    states: dict[str, Queued] = {}
    for line in done.stdout.splitlines():
        fields = line.strip().split("|", 3)
        if len(fields) == 4 and fields[0]:
            states[fields[0]] = Queued(fields[1], fields[3], fields[2])
    return states


def final_state(job: str) -> str | None:
    """A task's state from scontrol once it left the queue (COMPLETED, FAILED, TIMEOUT,
    OUT_OF_MEMORY, CANCELLED, ...), while the controller remembers it; else None."""
    with contextlib.suppress(OSError, subprocess.TimeoutExpired):
        shown = _slurm("scontrol", "show", "job", "-o", job)
        for item in shown.stdout.split():
            if item.startswith("JobState="):
                return item.removeprefix("JobState=")
    return None


def cancel(jobs: list[str]) -> str:
    """scancel the tasks; what scancel said if it failed, else ''."""
    try:
        done = _slurm("scancel", *jobs)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return str(exc)
    return done.stderr.strip() if done.returncode != 0 else ""


# ------------------------------------------------------------------------------------------
# The driver.
# ------------------------------------------------------------------------------------------


@dataclass
class _Task:
    point: Point
    job: str
    """`<array>_<index>` (or the job's id when a single point was submitted)."""
    state: str = "PENDING"
    reason: str = ""
    """Why it waits, while it does (squeue's reason)."""
    gone_since: float | None = None
    """When the task was first seen out of the queue without its point's marker."""

    @property
    def array(self) -> str:
        return self.job.split("_")[0]


@dataclass
class SlurmSweep:
    sweep: Sweep
    out: Path
    options: SlurmOptions
    console: Console
    engine: str = "inprocess"
    progress: bool = True
    """Show progress (amps/progress.py): a live bar on a terminal, else a line now and then."""
    outcomes: dict[str, Outcome] = field(default_factory=dict)
    interrupted: bool = False

    def __post_init__(self) -> None:
        self.local = SweepRunner(self.sweep, self.out, 1, self.console, self.engine, self.progress)
        self.folder = self.out / "slurm"
        self.jobs_file = self.folder / "jobs.json"

    @property
    def job_name(self) -> str:
        return f"amps-{self.sweep.meta.id}"

    def point_dir(self, point: Point) -> Path:
        return self.local.point_dir(point)

    def _jobs(self) -> dict[str, dict[str, Any]]:
        """The job of every point submitted from this folder, by the point's digest."""
        with contextlib.suppress(OSError, ValueError):
            jobs = json.loads(self.jobs_file.read_text(encoding="utf-8"))
            if isinstance(jobs, dict):
                return jobs
        return {}

    def _save_jobs(self, jobs: dict[str, dict[str, Any]]) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        partial = self.jobs_file.with_suffix(".json.part")
        partial.write_text(json.dumps(jobs, indent=1), encoding="utf-8")
        partial.replace(self.jobs_file)

    def run(self) -> dict[str, Outcome]:
        jobs = self._jobs()
        unfinished: list[Point] = []
        for point in self.sweep.points:
            run_dir = self.local.finished_run(point)
            if run_dir is None:
                unfinished.append(point)
            else:
                self.outcomes[point.digest] = Outcome(point, "cached", run_dir)
        known = {jobs[p.digest]["job"] for p in unfinished if p.digest in jobs}
        live = queue_states({job.split("_")[0] for job in known})
        if live is None:
            raise SlurmError("squeue does not answer: cannot tell which points are still queued")
        watched: list[_Task] = []
        to_submit: list[Point] = []
        for point in unfinished:
            job = jobs.get(point.digest, {}).get("job")
            if job in live and live[job].name == self.job_name:
                watched.append(_Task(point, job, live[job].state))
            else:
                to_submit.append(point)
        cached = len(self.outcomes)
        if cached:
            self.console.print(
                f"{count(cached, 'point')} finished before: kept", highlight=False, soft_wrap=True
            )
        if watched:
            arrays = ", ".join(sorted({t.array for t in watched}))
            self.console.print(
                f"{count(len(watched), 'point')} still queued or running from job array {arrays}: "
                "watching them, not submitting them again",
                highlight=False,
                soft_wrap=True,
            )
        if to_submit:
            watched += self._submit(to_submit, jobs)
        self._watch(watched)
        for point in self.sweep.points:
            self.outcomes.setdefault(point.digest, Outcome(point, "not run"))
        return self.outcomes

    def _submit(self, points: list[Point], jobs: dict[str, dict[str, Any]]) -> list[_Task]:
        import submitit

        points = sorted(points, key=expected_cost, reverse=True)  # the longest first
        folders = []
        for point in points:
            folder = self.point_dir(point)
            write_point(folder, self.sweep, point)
            for stale in ("failed", "slurm.json", PROGRESS_NAME):
                (folder / stale).unlink(missing_ok=True)
            folders.append(str(folder))
        settings = self.options.settings
        executor = submitit.AutoExecutor(folder=self.folder / "logs", cluster="slurm")
        parameters: dict[str, Any] = {
            "name": self.job_name,
            "timeout_min": settings.time_min,
            "mem_gb": settings.mem_gb,
            "cpus_per_task": cpus_per_task(settings, self.engine),
            "slurm_array_parallelism": settings.array_parallelism,
            # SLURM warns a task this long before its limit (submitit's 90 s, less for short ones)
            "slurm_signal_delay_s": min(90, settings.time_min * 15),
        }
        if settings.partition:
            parameters["slurm_partition"] = settings.partition
        if settings.account:
            parameters["slurm_account"] = settings.account
        if settings.setup:
            parameters["slurm_setup"] = list(settings.setup)
        executor.update_parameters(**parameters)
        n = len(folders)
        try:
            submitted = executor.map_array(
                run_point_task, folders, [str(self.out)] * n, [self.engine] * n
            )
        except Exception as exc:  # submitit raises its own errors with sbatch's message
            lines = [line for line in str(exc).splitlines() if line.strip()]
            said = lines[-1] if lines else type(exc).__name__
            raise SlurmError(f"sbatch refused the job array: {said}") from None
        tasks = []
        now = time.time()
        for point, job in zip(points, submitted, strict=True):
            record = {"job": job.job_id, "array": job.job_id.split("_")[0], "submitted_at": now}
            jobs[point.digest] = {**record, "folder": point.folder}
            text = json.dumps(record)
            (self.point_dir(point) / "slurm.json").write_text(text, encoding="utf-8")
            tasks.append(_Task(point, job.job_id))
        self._save_jobs(jobs)
        where = f" in partition {settings.partition}" if settings.partition else ""
        self.console.print(
            f"submitted {count(n, 'point')} as job array {tasks[0].array}{where} "
            f"({min(n, settings.array_parallelism)} at a time, "
            f"{count(parameters['cpus_per_task'], 'CPU')}, {settings.mem_gb:g} GB and "
            f"{settings.time_min} min each); task logs in "
            f"{self.folder / 'logs'}",
            highlight=False,
            soft_wrap=True,
        )
        return tasks

    def _watch(self, tasks: list[_Task]) -> None:
        columns = sweep_columns(self.console.width, queued=True)
        active = list(tasks)
        failed = 0
        points = len(self.sweep.points)
        # Each task's `amps run` keeps its episodes done in its point's folder, on the shared
        # filesystem, read here once a poll: the bar goes by episodes, as a local sweep's. A
        # filesystem that shows other nodes' writes late makes the count lag, never wrong;
        # a task whose node cannot write there counts when its point is done.
        tally = EpisodeTally.of(self.sweep.points, every_s=0.0)
        for kept in self.outcomes.values():
            tally.finished(kept.point)
        lines = PipedLines(self.console, self.progress)
        bar = progress_bar(*columns, console=self.console, show=self.progress)
        with bar, _sigterm_as_interrupt():
            progress = bar.add_task(
                self.sweep.meta.id,
                total=tally.total,
                completed=tally.completed,
                points=f"{len(self.outcomes)}/{points}",
                running=0,
                queued=f"{len(active)} queued",
                failed=0,
            )
            try:
                silent_since: float | None = None
                warned: set[str] = set()
                while active:
                    states = queue_states({t.array for t in active})
                    if states is not None:
                        silent_since = None
                    elif silent_since is None:
                        silent_since = time.monotonic()
                    elif time.monotonic() - silent_since > SQUEUE_SILENCE_S:
                        bar.console.print(
                            f"[yellow]squeue has not answered for {SQUEUE_SILENCE_S:.0f} s[/]: "
                            "still watching the points' markers, and asking again",
                            highlight=False,
                        )
                        silent_since = time.monotonic()
                    if self.progress:
                        tally.read({t.point.digest: self.point_dir(t.point) for t in active})
                    for task in list(active):
                        outcome = self._check(task, states)
                        if outcome is None:
                            continue
                        active.remove(task)
                        self.outcomes[task.point.digest] = outcome
                        if outcome.status == "done":
                            tally.finished(task.point)
                        if outcome.status == "failed":
                            failed += 1
                            bar.console.print(
                                f"[red]point failed:[/] {task.point.title} on "
                                f"{task.point.base}: {outcome.detail}",
                                highlight=False,
                                soft_wrap=True,
                            )
                    running = sum(t.state in RUNNING_STATES for t in active)
                    waiting = [t for t in active if t.state not in RUNNING_STATES]
                    reasons = sorted({t.reason for t in waiting} - {"", "None", "(null)"})
                    for reason in set(reasons) & set(STUCK_REASONS) - warned:
                        warned.add(reason)
                        bar.console.print(
                            f"[yellow]tasks wait with reason {reason}[/]: "
                            f"{STUCK_REASONS[reason]}; Ctrl-C to stop",
                            highlight=False,
                            soft_wrap=True,
                        )
                    bar.update(
                        progress,
                        completed=tally.completed,
                        points=f"{len(self.outcomes)}/{points}",
                        running=running,
                        queued=f"{len(waiting)} queued"
                        + (f" ({', '.join(reasons)})" if reasons else ""),
                        failed=failed,
                    )
                    lines.say(
                        f"{self.sweep.meta.id}: {tally.line(len(self.outcomes), points)}, "
                        f"{running} running, {len(waiting)} queued, {failed} failed"
                    )
                    if active:
                        time.sleep(self.options.poll_s)
            except KeyboardInterrupt:
                self.interrupted = True
                bar.stop()
                self._interrupt(active)

    def _check(self, task: _Task, states: dict[str, Queued] | None) -> Outcome | None:
        """The task's point's outcome once it has one, else None (still queued or running)."""
        point = task.point
        folder = self.point_dir(point)
        run_dir = self.local.finished_run(point)
        if run_dir is not None:
            return Outcome(point, "done", run_dir, f"job {task.job}")
        marker = folder / "failed"
        if marker.exists():
            with contextlib.suppress(OSError, ValueError):
                code = json.loads(marker.read_text(encoding="utf-8")).get("code", "?")
                detail = failure_detail(folder / "amps-run.log", code)
                return Outcome(point, "failed", None, f"job {task.job}, {detail}")
        if states is None:
            return None  # squeue did not answer: ask again
        if task.job in states:
            task.state, task.reason = states[task.job].state, states[task.job].reason
            task.gone_since = None
            return None
        now = time.monotonic()
        task.gone_since = task.gone_since or now
        state = final_state(task.job)
        if state in (None, "COMPLETED") and now - task.gone_since < MARKER_GRACE_S:
            return None  # its marker may not have reached this node yet
        log = _task_log(self.folder / "logs", task.job)
        tail = _tail(log, 12)
        detail = (
            f"job {task.job} ended {state or 'out of the queue'} without finishing the point; "
            f"its log: {log}\n" + "\n".join(f"    {t}" for t in tail)
        )
        detail += f"\n    the point's own log: {folder / 'amps-run.log'}"
        return Outcome(point, "failed", None, detail)

    def _interrupt(self, active: list[_Task]) -> None:
        if not active:
            return
        jobs = [t.job for t in active]
        arrays = ", ".join(sorted({t.array for t in active}))
        choice = self.options.on_interrupt
        if choice == "ask":
            choice = self._ask(len(jobs), arrays)
        if choice == "cancel":
            said = cancel(jobs)
            if said:
                self.console.print(
                    f"[red]scancel failed:[/] {said}", highlight=False, soft_wrap=True
                )
            self.console.print(
                f"cancelled {count(len(jobs), 'task')} of job array {arrays}; waiting for them "
                "to stop",
                highlight=False,
                soft_wrap=True,
            )
            deadline = time.monotonic() + CANCEL_TIMEOUT_S
            left = set(jobs)
            while left and time.monotonic() < deadline:
                states = queue_states({t.array for t in active})
                if states is not None:
                    left = {j for j in left if j in states}
                if left:
                    time.sleep(self.options.poll_s)
            for task in active:
                self.outcomes[task.point.digest] = Outcome(
                    task.point, "interrupted", None, f"job {task.job} cancelled"
                )
            if left:
                self.console.print(
                    f"[yellow]{len(left)} cancelled tasks still in the queue after "
                    f"{CANCEL_TIMEOUT_S:.0f} s[/]",
                    highlight=False,
                    soft_wrap=True,
                )
            return
        for task in active:
            self.outcomes[task.point.digest] = Outcome(
                task.point, "left running", None, f"job {task.job} still {task.state.lower()}"
            )
        self.console.print(
            f"[yellow]left {count(len(jobs), 'task')} of job array {arrays} on the cluster[/]: "
            "run the same command again to watch them and collect the results, or cancel them with "
            f"`scancel {arrays.replace(', ', ' ')}`",
            highlight=False,
            soft_wrap=True,
        )

    def _ask(self, unfinished: int, arrays: str) -> str:
        """Ask on the terminal whether to cancel the array's unfinished tasks; keep them when
        there is no terminal or no answer."""
        if not sys.stdin.isatty():
            return "keep"
        from rich.prompt import Confirm

        try:
            yes = Confirm.ask(
                f"cancel the array's {count(unfinished, 'unfinished task')} ({arrays})?",
                console=self.console,
                default=False,
            )
        except (KeyboardInterrupt, EOFError):
            return "keep"
        return "cancel" if yes else "keep"


def _task_log(folder: Path, job: str) -> Path:
    """submitit's log of an array task (its stderr, where a traceback or SLURM's reason goes)."""
    from submitit.core.utils import JobPaths

    return JobPaths(folder, job_id=job, task_id=0).stderr
