"""`amps sweep SWEEP --backend slurm`: a sweep's points as one SLURM job array, through submitit.

The driver (on a login node) writes each unfinished point's folder as the local backend does and
submits the points as one job array, a task per point or per `points_per_task` points
(`executor.map_array`). Each task runs `amps run` on its points, one after the other, with the
chosen engine, exactly as a local sweep does, and marks each done (with its job id) or failed, in
the sweep folder on the cluster's shared filesystem. The driver watches the array with squeue
and scontrol (no accounting daemon needed) and the points' markers, and at the end writes the
same results.csv, sweep_summary.csv and plots.

The array's job ids are kept in `slurm/jobs.json` and each point's `slurm.json`: a driver that died
(kill -9, a lost login session) is replaced by running the same command. Finished points are
kept, tasks still queued or running are watched again, and only the other points are submitted.
Before sbatch, the driver writes what it is about to submit to `slurm/submitting.json`, with a
tag that the array carries as its comment: a driver that died between sbatch and the record of
the array is followed by one that finds the array in squeue by that tag and watches it rather
than submitting its points twice. A task that SLURM requeues (preemption, `scontrol requeue`)
runs its points again, but those it had finished. Ctrl-C offers to cancel the array's
unfinished tasks (`--on-interrupt`). submitit's pickles and each task's own log are in
`slurm/logs/`.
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
import uuid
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
    finished_run,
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
KILL_AFTER_SUBMIT = "AMPS_SLURM_KILL_AFTER_SUBMIT"
"""A test hook: with this set in its environment, the driver kills itself (SIGKILL) right after
sbatch accepted the array, before it records the array's job ids, as a driver killed at that
moment would die."""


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


def run_points_task(folders: list[str], out: str, engine: str) -> list[str]:
    """An array task: `amps run` on each point in `folders`, one after the other, as a local
    sweep runs it; marks each point done (with the task's job id) or failed. A point that has
    finished (this task ran before and was requeued) is not run again; a point that fails does
    not stop the next. SIGTERM (the task cancelled or requeued: SLURM signals every process of
    the task, the points' too) stops it: no failed mark for the point it stopped, no further
    point. Returns each point's status."""
    stopping: list[int] = []
    previous = signal.signal(signal.SIGTERM, lambda signum, _frame: stopping.append(signum))
    statuses = []
    try:
        for folder in folders:
            point_dir = Path(folder)
            if stopping:
                statuses.append("not run")
            elif finished_run(point_dir, Path(out)) is not None:
                statuses.append("done")
            else:
                statuses.append(_run_point(point_dir, Path(out), engine, stopping))
    finally:
        signal.signal(signal.SIGTERM, previous)
    return statuses


def run_point_task(folder: str, out: str, engine: str) -> str:
    """An array task of one point (arrays submitted before tasks took several)."""
    return run_points_task([folder], out, engine)[0]


def _run_point(point_dir: Path, out_dir: Path, engine: str, stopping: list[int]) -> str:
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
    if status == "failed" and stopping:
        status = "interrupted"  # stopped with its task: it runs again (requeued) or is said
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


def tagged_tasks(name: str, comment: str) -> dict[str, Queued] | None:
    """The tasks in the queue named `name` whose comment is `comment` (an array's tag), by job
    id; None if squeue failed."""
    try:
        done = _slurm("squeue", "-h", "-r", "-n", name, "-o", "%i|%T|%r|%k")
    except (OSError, subprocess.TimeoutExpired):
        return None
    if done.returncode != 0:
        return None
    found: dict[str, Queued] = {}
    for line in done.stdout.splitlines():
        fields = line.strip().split("|", 3)
        if len(fields) == 4 and fields[0] and fields[3] == comment:
            found[fields[0]] = Queued(fields[1], name, fields[2])
    return found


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
    job: str
    """`<array>_<index>` (or the job's id when a single task was submitted)."""
    points: list[Point]
    """Its points without an outcome yet, in the order it runs them."""
    state: str = "PENDING"
    reason: str = ""
    """Why it waits, while it does (squeue's reason)."""
    gone_since: float | None = None
    """When the task was first seen out of the queue without its points' markers."""

    @property
    def array(self) -> str:
        return self.job.split("_")[0]


def task_groups(points: list[Point], per_task: int) -> list[list[Point]]:
    """The points in as few tasks of at most `per_task` as can hold them, their expected run
    times spread evenly (each point, the longest first, to the task with the least so far);
    each task's points the longest first, the task with the longest point first."""
    points = sorted(points, key=expected_cost, reverse=True)
    groups: list[list[Point]] = [[] for _ in range(-(-len(points) // per_task))]
    loads = [0] * len(groups)
    for point in points:
        i = min((i for i in range(len(groups)) if len(groups[i]) < per_task), key=loads.__getitem__)
        groups[i].append(point)
        loads[i] += expected_cost(point)
    return groups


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
        self.intent_file = self.folder / "submitting.json"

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
        _write_json(self.jobs_file, jobs)

    def _reconcile(self, jobs: dict[str, dict[str, Any]]) -> None:
        """A submission whose driver died between sbatch and the record of its array (its
        intent still in `slurm/submitting.json`): find the array in squeue by its tag and
        record its tasks' points as submitted in it, so that the points of its tasks still
        queued or running are watched, not submitted again. An array no longer in the queue
        (never submitted, or all its tasks ended) leaves nothing to watch: its finished points
        are kept by their markers and the others submitted again."""
        try:
            intent = json.loads(self.intent_file.read_text(encoding="utf-8"))
            tag, tasks = str(intent["tag"]), list(intent["tasks"])
        except FileNotFoundError:
            return
        except (OSError, ValueError, KeyError, TypeError):
            self.intent_file.unlink(missing_ok=True)  # damaged: nothing to go on
            return
        if any(record.get("tag") == tag for record in jobs.values()):
            self.intent_file.unlink(missing_ok=True)  # recorded; the driver died just after
            return
        found = tagged_tasks(self.job_name, _comment(tag))
        if found is None:
            raise SlurmError("squeue does not answer: cannot tell whether the last submission ran")
        if found:
            array = next(iter(found)).split("_")[0]
            submitted_at = float(intent.get("submitted_at", time.time()))
            for index, group in enumerate(tasks):
                job = f"{array}_{index}" if len(tasks) > 1 else array
                for digest, folder in group:
                    record = {"job": job, "array": array, "tag": tag, "submitted_at": submitted_at}
                    jobs[digest] = {**record, "folder": folder}
            self._save_jobs(jobs)
            self.console.print(
                f"the last submission's driver stopped before it recorded job array {array}: "
                "found it in the queue by its tag",
                highlight=False,
                soft_wrap=True,
            )
        self.intent_file.unlink(missing_ok=True)

    def run(self) -> dict[str, Outcome]:
        jobs = self._jobs()
        self._reconcile(jobs)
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
        by_job: dict[str, list[Point]] = {}
        to_submit: list[Point] = []
        for point in unfinished:
            job = jobs.get(point.digest, {}).get("job")
            if job in live and live[job].name == self.job_name:
                by_job.setdefault(job, []).append(point)
            else:
                to_submit.append(point)
        watched = [_Task(job, points, live[job].state) for job, points in by_job.items()]
        cached = len(self.outcomes)
        if cached:
            self.console.print(
                f"{count(cached, 'point')} finished before: kept", highlight=False, soft_wrap=True
            )
        if watched:
            arrays = ", ".join(sorted({t.array for t in watched}))
            points = sum(len(t.points) for t in watched)
            self.console.print(
                f"{count(points, 'point')} still queued or running from job array {arrays}: "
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

        settings = self.options.settings
        groups = task_groups(points, settings.points_per_task)
        for point in points:
            folder = self.point_dir(point)
            write_point(folder, self.sweep, point)
            for stale in ("failed", "slurm.json", PROGRESS_NAME):
                (folder / stale).unlink(missing_ok=True)
        executor = submitit.AutoExecutor(folder=self.folder / "logs", cluster="slurm")
        tag = uuid.uuid4().hex[:12]
        parameters: dict[str, Any] = {
            "name": self.job_name,
            "timeout_min": settings.time_min,
            "mem_gb": settings.mem_gb,
            "cpus_per_task": cpus_per_task(settings, self.engine),
            "slurm_array_parallelism": settings.array_parallelism,
            # SLURM warns a task this long before its limit (submitit's 90 s, less for short ones)
            "slurm_signal_delay_s": min(90, settings.time_min * 15),
            "slurm_comment": _comment(tag),  # finds the array if its record is lost
        }
        if settings.partition:
            parameters["slurm_partition"] = settings.partition
        if settings.account:
            parameters["slurm_account"] = settings.account
        if settings.setup:
            parameters["slurm_setup"] = list(settings.setup)
        executor.update_parameters(**parameters)
        n = len(groups)
        folders = [[str(self.point_dir(p)) for p in group] for group in groups]
        submitted_at = time.time()
        intent = {
            "tag": tag,
            "submitted_at": submitted_at,
            "tasks": [[(p.digest, p.folder) for p in group] for group in groups],
        }
        _write_json(self.intent_file, intent)  # before sbatch: what a new driver looks for
        try:
            submitted = executor.map_array(
                run_points_task, folders, [str(self.out)] * n, [self.engine] * n
            )
        except Exception as exc:  # submitit raises its own errors with sbatch's message
            self.intent_file.unlink(missing_ok=True)
            lines = [line for line in str(exc).splitlines() if line.strip()]
            said = lines[-1] if lines else type(exc).__name__
            raise SlurmError(f"sbatch refused the job array: {said}") from None
        if os.environ.get(KILL_AFTER_SUBMIT):
            os.kill(os.getpid(), signal.SIGKILL)
        tasks = []
        for group, job in zip(groups, submitted, strict=True):
            array = job.job_id.split("_")[0]
            record = {"job": job.job_id, "array": array, "tag": tag, "submitted_at": submitted_at}
            for point in group:
                jobs[point.digest] = {**record, "folder": point.folder}
                text = json.dumps(record)
                (self.point_dir(point) / "slurm.json").write_text(text, encoding="utf-8")
            tasks.append(_Task(job.job_id, list(group)))
        self._save_jobs(jobs)
        self.intent_file.unlink(missing_ok=True)
        where = f" in partition {settings.partition}" if settings.partition else ""
        shape = (
            ""
            if n == len(points)
            else f" in {count(n, 'task')} of up to {settings.points_per_task} points"
        )
        self.console.print(
            f"submitted {count(len(points), 'point')} as job array {tasks[0].array}{shape}{where} "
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
                queued=f"{sum(len(t.points) for t in active)} queued",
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
                        tally.read({p.digest: self.point_dir(p) for t in active for p in t.points})
                    for task in list(active):
                        for outcome in self._check(task, states):
                            point = outcome.point
                            self.outcomes[point.digest] = outcome
                            if outcome.status == "done":
                                tally.finished(point)
                            if outcome.status == "failed":
                                failed += 1
                                bar.console.print(
                                    f"[red]point failed:[/] {point.title} on "
                                    f"{point.base}: {outcome.detail}",
                                    highlight=False,
                                    soft_wrap=True,
                                )
                        if not task.points:
                            active.remove(task)
                    # a running task runs one of its points; its others wait, as queued tasks'
                    running = sum(t.state in RUNNING_STATES for t in active)
                    waiting = [t for t in active if t.state not in RUNNING_STATES]
                    queued = sum(len(t.points) for t in active) - running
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
                        queued=f"{queued} queued" + (f" ({', '.join(reasons)})" if reasons else ""),
                        failed=failed,
                    )
                    lines.say(
                        f"{self.sweep.meta.id}: {tally.line(len(self.outcomes), points)}, "
                        f"{running} running, {queued} queued, {failed} failed"
                    )
                    if active:
                        time.sleep(self.options.poll_s)
            except KeyboardInterrupt:
                self.interrupted = True
                bar.stop()
                self._interrupt(active)

    def _check(self, task: _Task, states: dict[str, Queued] | None) -> list[Outcome]:
        """The outcomes of the task's points that have one now (taken off `task.points`): done
        or failed by their markers, or, once the task has left the queue, failed with the
        task's end for those it did not finish."""
        settled = []
        for point in list(task.points):
            outcome = self._marked(point, task.job)
            if outcome is not None:
                task.points.remove(point)
                settled.append(outcome)
        if not task.points or states is None:  # squeue did not answer: ask again
            return settled
        if task.job in states:
            task.state, task.reason = states[task.job].state, states[task.job].reason
            task.gone_since = None
            return settled
        now = time.monotonic()
        task.gone_since = task.gone_since or now
        state = final_state(task.job)
        if state in (None, "COMPLETED") and now - task.gone_since < MARKER_GRACE_S:
            return settled  # its markers may not have reached this node yet
        log = _task_log(self.folder / "logs", task.job)
        tail = "\n".join(f"    {t}" for t in _tail(log, 12))
        ended = f"job {task.job} ended {state or 'out of the queue'} without finishing the point"
        for point in task.points:
            detail = f"{ended}; its log: {log}\n{tail}"
            detail += f"\n    the point's own log: {self.point_dir(point) / 'amps-run.log'}"
            settled.append(Outcome(point, "failed", None, detail))
        task.points.clear()
        return settled

    def _marked(self, point: Point, job: str) -> Outcome | None:
        """The point's outcome by its markers (done, or failed in its task), else None."""
        folder = self.point_dir(point)
        run_dir = self.local.finished_run(point)
        if run_dir is not None:
            return Outcome(point, "done", run_dir, f"job {job}")
        marker = folder / "failed"
        if marker.exists():
            with contextlib.suppress(OSError, ValueError, AttributeError):
                code = json.loads(marker.read_text(encoding="utf-8")).get("code", "?")
                detail = failure_detail(folder / "amps-run.log", code)
                return Outcome(point, "failed", None, f"job {job}, {detail}")
        return None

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
                for point in task.points:
                    self.outcomes[point.digest] = Outcome(
                        point, "interrupted", None, f"job {task.job} cancelled"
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
            for point in task.points:
                self.outcomes[point.digest] = Outcome(
                    point, "left running", None, f"job {task.job} still {task.state.lower()}"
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


def _comment(tag: str) -> str:
    """The comment an array carries: the tag of its submission."""
    return f"amps-sweep:{tag}"


def _write_json(path: Path, value: Any) -> None:
    """Write `value` to `path` whole or not at all (renamed into place)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".part")
    partial.write_text(json.dumps(value, indent=1), encoding="utf-8")
    partial.replace(path)


def _task_log(folder: Path, job: str) -> Path:
    """submitit's log of an array task (its stderr, where a traceback or SLURM's reason goes)."""
    from submitit.core.utils import JobPaths

    return JobPaths(folder, job_id=job, task_id=0).stderr
