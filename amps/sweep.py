"""`amps sweep SWEEP.toml`: a grid of studies (conditions × parameters × seeds), run in parallel.

Each point of the grid is one study with one robot group, written out as a study file and run by
`amps run` in a subprocess, so a sweep takes exactly the code path of a study. Points run
`--parallel` at a time; a point whose run finished is not run again (resume); a point that fails is
reported with where its log is and the others go on. At the end the sweep writes `results.csv`
(one row per robot run), `sweep_summary.csv` (one row per point: mean ± std, ratios against the
reference condition) and `sweep.png` (area under the learning curve against labels, one dot per
run), and prints the summary. With `--backend slurm` the points run as one SLURM job array
instead, with the same results (amps/slurm.py, docs/cluster.md).

A sweep file (TOML); every field is optional except `id`, `study` and `points`:

    [sweep]
    id = "headline"                  # names the output folder and the points' study ids
    study = "../studies/demo.toml"   # base study, relative to this file; or a list of them
    seeds = 10                       # robots per point, seeded study.seed + i; or a list of
                                     # seeds, one study per seed
    reference = "amps"               # condition (or point name) the ratios are taken against
    set = { "study.episodes" = 100 } # overrides for every point: dotted paths into the study
    grid = { "teacher.consistency" = [0.8, 1.0] }   # crossed with every point's grid

    [[sweep.points]]                 # one robot group of the base study each
    condition = "q_learning"

    [[sweep.points]]
    condition = "active_amps"
    name = "active_amps"             # label in the tables (default: the condition)
    set = { "learner.t_schedule" = "constant" }
    grid = { "learner.confidence_threshold" = [0.5, 0.8], "learner.n_states" = [1, 3] }

    [[sweep.points]]                 # the last robot starts late (ids late-0, ...)
    condition = "active_amps"
    name = "late"
    late = { robots = 1, start_after_actions = 1000 }

A dotted path names a field of the study file (`learner.tau`, `teacher.consistency`,
`env.kwargs.max_episode_steps`, `study.episodes`); `robots`, `study.id` and `study.seed` belong
to the sweep. Every generated point is validated as a study before anything runs.

Output folder (default `runs/sweeps/<id>/`): `points/<name>-<hash>/` per point, holding
`study.toml` (the resolved study), `amps-run.log`, `runs/` (the study's run folder),
`progress.json` (its episodes done so far, which the sweep's progress adds up) and `done` once it
finished; the hash is of the resolved study, so an edited point runs afresh.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np
import tomli_w
from pydantic import Field, ValidationError, field_validator, model_validator
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    ProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from amps.measures import pareto_front
from amps.progress import PROGRESS_FILE, PipedLines, progress_bar, read_progress
from amps.results import mean_std, sweep_fleet_columns, write_csv, write_fleet_summary
from amps.text import count, fitting_tables
from schemas.keys import check_id
from schemas.study import (
    Condition,
    Strict,
    StudyFileError,
    StudySpec,
    format_validation_error,
    load_study,
    parse_study,
    uses_model,
)

if TYPE_CHECKING:
    from amps.slurm import SlurmOptions, SlurmSweep

ROOT = Path(__file__).resolve().parents[1]
RESERVED_PATHS = ("robots", "study.id", "study.seed")
"""Parts of a study the sweep itself sets."""
STOP_TIMEOUT_S = 30.0
"""How long a point stopped on a SLURM task (its time limit near) gets to stop its services and
write partial results."""
STOP_GRACE_S = 5.0
"""How long a sweep stopped by Ctrl-C (or SIGTERM) gives its running points to stop by
themselves and write their partial results before it kills them: the more a point ran, the
longer its partial results take, and the sweep runs it again from its start anyway."""
LOG_TAIL = 12
"""Lines of a failed point's log shown."""


class SweepFileError(ValueError):
    """A sweep file that cannot be read, does not validate, or makes an invalid study."""


# ------------------------------------------------------------------------------------------
# The sweep file.
# ------------------------------------------------------------------------------------------


def _check_paths(paths: list[str]) -> None:
    for path in paths:
        if not path or any(not part for part in path.split(".")):
            raise ValueError(f"{path!r} is not a dotted path into the study (like 'learner.tau')")
        if any(path == r or path.startswith(r + ".") for r in RESERVED_PATHS):
            raise ValueError(f"{path!r} is set by the sweep itself (robots, study.id, study.seed)")


class LateRobots(Strict):
    """`late`: some of a point's robots start late (`RobotGroup.start_after_actions`)."""

    robots: int = Field(1, ge=1)
    """How many of the point's robots (the last ones, ids late-0, late-1, ...) start late."""
    start_after_actions: int = Field(ge=1)
    """They start once every other robot of their team has taken this many actions."""


class PointSpec(Strict):
    condition: Condition
    """The condition this point's robots run."""
    name: str | None = None
    """The point's label in the tables (default: the condition)."""
    fixed: dict[str, Any] = Field(default_factory=dict, alias="set")
    """`set`: overrides for this point, by dotted path into the study."""
    grid: dict[str, list[Any]] = Field(default_factory=dict)
    """Values to cross, by dotted path into the study: one study per combination."""
    late: LateRobots | None = None
    """`late = { robots = 1, start_after_actions = 1000 }`: the point's last robots start late
    (with one model per teacher: from what the teacher taught the others until then)."""

    @model_validator(mode="after")
    def _valid(self) -> PointSpec:
        _check_paths([*self.fixed, *self.grid])
        both = sorted(set(self.fixed) & set(self.grid))
        if both:
            raise ValueError(f"{both[0]!r} is both in set and in grid")
        empty = [k for k, values in self.grid.items() if not values]
        if empty:
            raise ValueError(f"grid {empty[0]!r} has no values")
        if self.name is not None:
            check_id(self.name, "point name")
        return self

    @property
    def label(self) -> str:
        return self.name or self.condition


class SlurmSettings(Strict):
    """`[sweep.slurm]`: how `amps sweep --backend slurm` submits the sweep's job array, a task
    per point or per `points_per_task` points (each flag of the same name wins over the file)."""

    partition: str | None = None
    """The partition the array is queued in (default: the cluster's default partition)."""
    time_min: int = Field(60, ge=1)
    """Time limit of each task (its points, one after the other), in minutes."""
    mem_gb: float = Field(4.0, gt=0)
    """Memory of each task, in GB."""
    cpus_per_task: int | None = Field(None, ge=1)
    """CPUs of each task (default: 1 in process, PROCESSES_POINT_CORES with --engine processes)."""
    array_parallelism: int = Field(64, ge=1)
    """At most this many of the array's tasks run at the same time."""
    points_per_task: int = Field(1, ge=1)
    """Points each task runs, one after the other (small points then share a job's start-up;
    `time_min` is the limit of the task, all its points)."""
    account: str | None = None
    """The account the array is charged to (sbatch --account), on clusters that ask for one."""
    setup: list[str] = Field(default_factory=list)
    """Shell lines each task runs before its point, e.g. "module load python/3.11"."""


class SweepMeta(Strict):
    id: str
    """The sweep's id: names the output folder and prefixes the points' study ids."""
    description: str = ""
    """A line for people reading the results."""
    study: str | list[str]
    """Base study file(s), relative to the sweep file; every point runs on each."""
    seeds: int | list[int] = 10
    """Robots per point (seeded study.seed + i, one study), or a list of seeds (one study each)."""
    reference: str | None = None
    """The condition (or point name) that AUC and labels ratios are taken against."""
    fixed: dict[str, Any] = Field(default_factory=dict, alias="set")
    """`set`: overrides for every point, by dotted path into the study."""
    grid: dict[str, list[Any]] = Field(default_factory=dict)
    """Values crossed with every point's grid."""
    points: list[PointSpec] = Field(min_length=1)
    """The points: one robot group of the base study each."""
    slurm: SlurmSettings = Field(default_factory=SlurmSettings)
    """`[sweep.slurm]`: the job array's resources with `--backend slurm` (not part of a point)."""

    @field_validator("id")
    @classmethod
    def _valid_id(cls, value: str) -> str:
        if len(value) > 48:
            raise ValueError("use at most 48 characters (a hash is appended to name each point)")
        return check_id(value, "sweep id")

    @field_validator("seeds")
    @classmethod
    def _valid_seeds(cls, value: int | list[int]) -> int | list[int]:
        if isinstance(value, int):
            if not 1 <= value <= 256:
                raise ValueError("give between 1 and 256 seeds")
        elif not value or len(set(value)) != len(value):
            raise ValueError("give a non-empty list of distinct seeds")
        return value

    @model_validator(mode="after")
    def _valid(self) -> SweepMeta:
        _check_paths([*self.fixed, *self.grid])
        names = {p.label for p in self.points} | {p.condition for p in self.points}
        if self.reference is not None and self.reference not in names:
            raise ValueError(
                f"reference {self.reference!r} is not a point's condition or name "
                f"({', '.join(sorted(names))})"
            )
        return self

    @property
    def studies(self) -> list[str]:
        return [self.study] if isinstance(self.study, str) else self.study


class SweepFile(Strict):
    sweep: SweepMeta
    """The sweep."""


@dataclass(frozen=True)
class Point:
    """One study of the sweep."""

    label: str
    """The point's name (its condition unless named)."""
    condition: str
    base: str
    """The base study's id."""
    params: dict[str, Any]
    """The point's own settings (its `set` and every grid value), by dotted path."""
    spec: StudySpec
    digest: str
    """Hash of the resolved study: the point's identity for resume."""

    @property
    def title(self) -> str:
        """The label with the parameter values, for tables and logs."""
        extra = " ".join(f"{_short(k)}={_fmt_value(v)}" for k, v in self.params.items())
        return f"{self.label} {extra}".strip()

    @property
    def folder(self) -> str:
        return f"{self.base}-{self.label}-{self.digest[:10]}"

    def seeds(self) -> dict[str, int]:
        return {run.robot: run.seed for run in self.spec.robot_runs()}


@dataclass
class Sweep:
    path: Path
    meta: SweepMeta
    points: list[Point]

    @property
    def param_columns(self) -> list[str]:
        columns: dict[str, None] = {}
        for point in self.points:
            columns.update(dict.fromkeys(point.params))
        return list(columns)


def _short(path: str) -> str:
    return path.rsplit(".", 1)[-1]


def _fmt_value(value: Any) -> str:
    return (
        json.dumps(value, separators=(",", ":")) if isinstance(value, dict | list) else str(value)
    )


def _set_path(raw: dict[str, Any], path: str, value: Any) -> None:
    *parents, last = path.split(".")
    node = raw
    for i, part in enumerate(parents):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ValueError(f"{path!r}: {'.'.join(parents[: i + 1])} is not a table")
        node = child
    node[last] = value


def _combinations(grid: dict[str, list[Any]]) -> Iterator[dict[str, Any]]:
    keys = list(grid)
    for values in itertools.product(*(grid[k] for k in keys)):
        yield dict(zip(keys, values, strict=True))


def digest_of(spec: StudySpec) -> str:
    text = json.dumps(spec.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def load_sweep(path: Path) -> Sweep:
    """Read a sweep file and expand it into validated studies; SweepFileError names the file,
    the field, and for a point that makes an invalid study, the point and the study's field."""
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SweepFileError(f"{path}: no such sweep file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SweepFileError(f"{path}: cannot read it: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SweepFileError(f"{path}: not valid TOML: {exc}") from None
    try:
        meta = SweepFile.model_validate(raw).sweep
    except ValidationError as exc:
        raise SweepFileError(format_validation_error(exc, str(path))) from None
    return Sweep(path, meta, list(expand(meta, path)))


def check_environments(sweep: Sweep) -> None:
    """The environment check `amps run` makes of a study (amps/launcher.py), of every point,
    before any starts: a SweepFileError in one line naming the point and the field (each
    distinct environment is made once)."""
    from amps.launcher import check_environments as check_study

    checked: set[str] = set()
    for point in sweep.points:
        try:
            check_study(
                point.spec, f"{sweep.path}: point {point.title} on {point.base}", True, checked
            )
        except StudyFileError as exc:
            raise SweepFileError(str(exc)) from None


def _robot_groups(point: PointSpec, seeds: int, where: str) -> list[dict[str, Any]]:
    """The point's robot groups: `seeds` robots of its condition, the last of them late."""
    late = point.late
    if late is None:
        return [{"condition": point.condition, "count": seeds}]
    if late.robots >= seeds:
        raise SweepFileError(
            f"{where}: late.robots: {late.robots} late of {seeds} robots leaves none to start "
            "before them (with a list of seeds, a study has one robot)"
        )
    return [
        {"condition": point.condition, "count": seeds - late.robots},
        {
            "condition": point.condition,
            "count": late.robots,
            "id": "late",
            "start_after_actions": late.start_after_actions,
        },
    ]


def expand(meta: SweepMeta, path: Path) -> Iterator[Point]:
    """Every study of the sweep: base studies × points × grid combinations × seed blocks."""
    seed_blocks: list[tuple[int | None, int]] = (
        [(None, meta.seeds)] if isinstance(meta.seeds, int) else [(s, 1) for s in meta.seeds]
    )
    seen: dict[str, str] = {}
    base_ids: set[str] = set()
    for study_file in meta.studies:
        base_path = (path.parent / study_file).resolve()
        try:
            base = load_study(base_path)
        except StudyFileError as exc:
            raise SweepFileError(f"{path}: base study {study_file!r}: {exc}") from None
        if base.study.id in base_ids:
            raise SweepFileError(
                f"{path}: sweep.study: two base studies have the id {base.study.id!r}; "
                "the tables tell them apart by it"
            )
        base_ids.add(base.study.id)
        base_raw = base.model_dump(mode="json", exclude_none=True, by_alias=True)
        base_raw.pop("robots")
        for index, point in enumerate(meta.points):
            # a point's own keys win over the sweep's
            grid = {k: v for k, v in meta.grid.items() if k not in point.fixed} | point.grid
            for combo in _combinations(grid):
                for seed, seeds in seed_blocks:
                    params = {**point.fixed, **combo}
                    where = f"{path}: sweep.points.{index} ({point.label} on {base.study.id}"
                    where += "".join(f", {k}={_fmt_value(v)}" for k, v in params.items()) + ")"
                    study = json.loads(json.dumps(base_raw))
                    try:
                        for key, value in {**meta.fixed, **params}.items():
                            _set_path(study, key, value)
                    except ValueError as exc:
                        raise SweepFileError(f"{where}: {exc}") from None
                    study["study"]["id"] = meta.id
                    if seed is not None:
                        study["study"]["seed"] = seed
                    study["robots"] = _robot_groups(point, seeds, where)
                    try:
                        spec = parse_study(study, where)
                    except StudyFileError as exc:
                        raise SweepFileError(str(exc)) from None
                    digest = digest_of(spec)
                    final = spec.model_copy(
                        update={
                            "study": spec.study.model_copy(update={"id": f"{meta.id}-{digest[:8]}"})
                        }
                    )
                    if digest in seen:
                        raise SweepFileError(f"{where}: the same study as {seen[digest]}")
                    seen[digest] = where
                    yield Point(point.label, point.condition, base.study.id, params, final, digest)


# ------------------------------------------------------------------------------------------
# A point's study file: TOML written from the resolved study.
# ------------------------------------------------------------------------------------------


def study_toml(spec: StudySpec) -> str:
    """The study as a TOML study file; reading it back gives the same study."""
    text = tomli_w.dumps(spec.model_dump(mode="json", exclude_none=True, by_alias=True))
    if parse_study(tomllib.loads(text), "generated study") != spec:
        raise RuntimeError("the generated study file does not read back as the same study")
    return text


# ------------------------------------------------------------------------------------------
# Running the points.
# ------------------------------------------------------------------------------------------


@dataclass
class Outcome:
    point: Point
    status: str
    """done, cached (finished by an earlier run), failed, interrupted, not run, or (SLURM)
    left running: its task still queued or running on the cluster when the sweep stopped."""
    run_dir: Path | None = None
    detail: str = ""


POINT_PRELOAD = (
    "amps.cli",
    "amps.launcher",
    "amps.inprocess",
    "amps.results",
    "services.trainer.model",
    "services.sim.envs",
    "matplotlib.pyplot",
)
"""What the fork server of in-process points imports once, so that each point starts without
importing it again (scikit-learn, SciPy and matplotlib: ~2.5 s of CPU a point)."""

_point_server: Any = None


def _point_context() -> Any:
    """The multiprocessing context whose fork server starts in-process points (made once)."""
    global _point_server
    if _point_server is None:
        _point_server = multiprocessing.get_context("forkserver")
        _point_server.set_forkserver_preload(list(POINT_PRELOAD))
    return _point_server


def _run_point(args: list[str], log_path: str, root: str) -> None:
    """A point's `amps run`, in a child of the fork server: its own session (Ctrl-C reaches the
    sweep only), no stdin, its output to the point's log (its folder's amps-run.log)."""
    os.setsid()
    devnull = os.open(os.devnull, os.O_RDONLY)
    log = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(devnull, 0)
    os.dup2(log, 1)
    os.dup2(log, 2)
    os.environ.update(point_env(Path(log_path).parent))
    os.chdir(root)
    from amps.cli import main

    sys.exit(main(args))


class ForkedPoint:
    """A point's `amps run` started from the fork server, with what the runner uses of Popen."""

    def __init__(self, args: list[str], log_path: Path) -> None:
        self._process = _point_context().Process(
            target=_run_point, args=(args, str(log_path), str(ROOT)), daemon=False
        )
        self._process.start()
        self.pid: int = self._process.pid

    def poll(self) -> int | None:
        return self._process.exitcode

    def wait(self, timeout: float | None = None) -> int:
        self._process.join(timeout)
        code = self._process.exitcode
        if code is None:
            raise subprocess.TimeoutExpired("amps run", timeout or 0.0)
        return code


@dataclass
class _Running:
    point: Point
    process: subprocess.Popen[bytes] | ForkedPoint
    log: IO[bytes]
    runs_before: set[Path]


MODEL_COST = 5
"""A robot that uses the feedback model costs about this many times one that does not (its
fits), for the order in which a sweep starts its points."""


def expected_cost(point: Point) -> int:
    """A rough measure of a point's run time: its robots' episodes, those with a model weighed."""
    return sum(
        run.episodes * (MODEL_COST if uses_model(run.condition) else 1)
        for run in point.spec.robot_runs()
    )


def write_point(folder: Path, sweep: Sweep, point: Point) -> None:
    """The point's folder as `amps run` takes it: its study file and point.json."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "study.toml").write_text(
        f"# {sweep.meta.id}: {point.title} on {point.base} (generated by amps sweep)\n"
        + study_toml(point.spec),
        encoding="utf-8",
    )
    info = {"label": point.label, "base": point.base, "params": point.params}
    (folder / "point.json").write_text(json.dumps(info, indent=2), encoding="utf-8")


def point_argv(folder: Path, engine: str) -> list[str]:
    """`amps run` on a point's study, its run folder under the point's `runs/`."""
    return [
        *(sys.executable, "-m", "amps.cli", "run", str(folder / "study.toml")),
        *("--runs", str(folder / "runs"), "--engine", engine),
    ]


PROGRESS_NAME = "progress.json"
"""In a point's folder: the episodes its `amps run` has done so far (amps/progress.py), which
the sweep's progress adds up."""


def point_env(folder: Path | None = None) -> dict[str, str]:
    """The environment of a point's `amps run`; with its `folder`, one that keeps its episodes
    done in the folder's PROGRESS_NAME."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "120"}
    env.pop(PROGRESS_FILE, None)
    if folder is not None:
        env[PROGRESS_FILE] = str(folder / PROGRESS_NAME)
    return env


def point_episodes(point: Point) -> int:
    """The episodes of a point: its robots' episodes, summed."""
    return sum(run.episodes for run in point.spec.robot_runs())


@dataclass
class EpisodeTally:
    """A sweep's episodes done out of its total (robots × episodes over every point): a
    finished point's all of them, a running point's as many as its `amps run` last wrote in
    its folder's PROGRESS_NAME (read at most every `every_s`), a point that failed or was
    stopped what it reached. Cheap: a small file per running point, once a second."""

    totals: dict[str, int]
    """Each point's episodes, by its digest."""
    every_s: float = 1.0
    done: dict[str, int] = field(default_factory=dict)
    _read_at: float = -math.inf

    @classmethod
    def of(cls, points: list[Point], every_s: float = 1.0) -> EpisodeTally:
        return cls({p.digest: point_episodes(p) for p in points}, every_s)

    @property
    def total(self) -> int:
        return sum(self.totals.values())

    @property
    def completed(self) -> int:
        return sum(min(n, self.totals[digest]) for digest, n in self.done.items())

    def finished(self, point: Point) -> None:
        """The point finished: all its episodes are done."""
        self.done[point.digest] = self.totals[point.digest]

    def read(self, folders: dict[str, Path], force: bool = False) -> None:
        """Read the episodes done of the running points (their folders, by digest)."""
        now = time.monotonic()
        if not force and now - self._read_at < self.every_s:
            return
        self._read_at = now
        for digest, folder in folders.items():
            episodes = read_progress(folder / PROGRESS_NAME)
            if episodes is not None:
                self.done[digest] = episodes

    def line(self, points_done: int, points: int) -> str:
        """'12/40 episodes, 1/2 points'."""
        return f"{self.completed}/{self.total} episodes, {points_done}/{points} points"


def run_folders(folder: Path) -> set[Path]:
    """The run folders under a point's `runs/` (`runs/<study id>/<time>/`)."""
    studies = [study for study in (folder / "runs").glob("*") if study.is_dir()]
    return {run for study in studies for run in study.iterdir()}


def finished_run(folder: Path, out: Path) -> Path | None:
    """The run folder of the finished run of the point in `folder` (of the sweep in `out`): the
    one its `done` marker names, if it has its summary.csv. A run that was stopped (Ctrl-C, a
    requeued or cancelled task) has no marker, whatever it wrote: it does not count."""
    marker = folder / "done"
    if not marker.exists():
        return None
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        run_dir = out / json.loads(marker.read_text(encoding="utf-8"))["run_dir"]
        if (run_dir / "summary.csv").exists():
            return run_dir
    return None


def settle_point(
    folder: Path, out: Path, before: set[Path], code: int, **marker: Any
) -> tuple[str, Path | None]:
    """After a point's `amps run` exited with `code`: mark it done (with `marker`'s items) if it
    finished; its status (done, interrupted or failed) and its new run folder. The marker is
    written whole or not at all (renamed into place), so a point stopped as it is written
    does not look finished."""
    new = sorted(run_folders(folder) - before)
    run_dir = new[-1] if new else None
    if code == 0 and run_dir is not None and (run_dir / "summary.csv").exists():
        done = {"run_dir": str(run_dir.relative_to(out)), "finished_at": time.time(), **marker}
        partial = folder / "done.part"
        partial.write_text(json.dumps(done), encoding="utf-8")
        partial.replace(folder / "done")
        return "done", run_dir
    return ("interrupted" if code == 130 else "failed"), run_dir


def failure_detail(log_path: Path, code: int | str) -> str:
    """A failed point's first line (exit code, log path), then its log's last lines."""
    tail = _tail(log_path, LOG_TAIL)
    return f"exit code {code}; its log: {log_path}\n" + "\n".join(f"    {t}" for t in tail)


WIDE_BAR = 110
"""From this many columns, the sweep's bar shows the sweep's id and the time elapsed too."""


def sweep_columns(width: int, queued: bool = False) -> list[ProgressColumn]:
    """The sweep's bar: episodes done of all, points done of all, how many run (and with
    `queued`, wait in the queue) and failed, the time left. At WIDE_BAR columns or more also
    the sweep's id and the time elapsed, and a longer bar; narrower, the line fits 80 columns
    (with `queued`, without the bar)."""
    status = "episodes · {task.fields[points]} points · {task.fields[running]} running"
    if queued:
        status += " · {task.fields[queued]}"
    status += " · {task.fields[failed]} failed"
    wide = width >= WIDE_BAR
    columns: list[ProgressColumn] = []
    if wide:
        columns += [TextColumn("[bold]{task.description}"), BarColumn(bar_width=40)]
    elif not queued:
        columns.append(BarColumn(bar_width=10))
    columns += [MofNCompleteColumn(), TextColumn(status)]
    if wide:
        columns.append(TimeElapsedColumn())
    columns.append(TimeRemainingColumn())
    return columns


@dataclass
class SweepRunner:
    sweep: Sweep
    out: Path
    parallel: int
    console: Console
    engine: str = "inprocess"
    """How each point runs (`amps run --engine`): the in-process engine by default, since an
    oracle study gives the same numbers either way and runs many times faster in one process."""
    progress: bool = True
    """Show progress (amps/progress.py): a live bar on a terminal, else a line now and then."""
    outcomes: dict[str, Outcome] = field(default_factory=dict)
    interrupted: bool = False

    def point_dir(self, point: Point) -> Path:
        return self.out / "points" / point.folder

    def finished_run(self, point: Point) -> Path | None:
        """The run folder of the point's finished run, if it has one."""
        return finished_run(self.point_dir(point), self.out)

    def _start(self, point: Point) -> _Running:
        folder = self.point_dir(point)
        write_point(folder, self.sweep, point)
        (folder / PROGRESS_NAME).unlink(missing_ok=True)  # an earlier, unfinished run's
        log = (folder / "amps-run.log").open("wb")
        before = run_folders(folder)
        if self.engine == "inprocess":
            # One process (no services): started from a fork server with the engine imported.
            argv = point_argv(folder, self.engine)
            return _Running(point, ForkedPoint(argv[3:], folder / "amps-run.log"), log, before)
        process = subprocess.Popen(
            point_argv(folder, self.engine),
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=point_env(folder),
            start_new_session=True,  # Ctrl-C reaches the sweep only; it stops the points itself
        )
        return _Running(point, process, log, before)

    def _finish(self, running: _Running, code: int) -> Outcome:
        running.log.close()
        point = running.point
        folder = self.point_dir(point)
        status, run_dir = settle_point(folder, self.out, running.runs_before, code)
        if status == "done":
            return Outcome(point, "done", run_dir)
        if status == "interrupted" or self.interrupted:
            return Outcome(point, "interrupted", run_dir, f"partial results in {run_dir}")
        return Outcome(point, "failed", run_dir, failure_detail(folder / "amps-run.log", code))

    def run(self) -> dict[str, Outcome]:
        points = self.sweep.points
        pending: list[Point] = []
        for point in points:
            run_dir = self.finished_run(point)
            if run_dir is None:
                pending.append(point)
            else:
                self.outcomes[point.digest] = Outcome(point, "cached", run_dir)
        pending.sort(key=expected_cost, reverse=True)  # the longest first: a shorter tail
        running: list[_Running] = []
        # both engines' points count their episodes (their `amps run`'s bar keeps them in the
        # point's PROGRESS_NAME), so the bar goes by episodes, the points beside it
        tally = EpisodeTally.of(points)
        for outcome in self.outcomes.values():
            tally.finished(outcome.point)
        failed = 0
        lines = PipedLines(self.console, self.progress)
        columns = sweep_columns(self.console.width)
        bar = progress_bar(*columns, console=self.console, show=self.progress)
        with bar, _sigterm_as_interrupt():
            task = bar.add_task(
                self.sweep.meta.id,
                total=tally.total,
                completed=tally.completed,
                points=f"{len(self.outcomes)}/{len(points)}",
                running=0,
                failed=0,
            )
            try:
                while pending or running:
                    while pending and len(running) < self.parallel:
                        running.append(self._start(pending.pop(0)))
                    if self.progress:
                        tally.read({r.point.digest: self.point_dir(r.point) for r in running})
                    for item in list(running):
                        code = item.process.poll()
                        if code is None:
                            continue
                        running.remove(item)
                        outcome = self._finish(item, code)
                        self.outcomes[item.point.digest] = outcome
                        if outcome.status == "done":
                            tally.finished(item.point)
                        if outcome.status == "failed":
                            failed += 1
                            bar.console.print(
                                f"[red]point failed:[/] {item.point.title} on {item.point.base}: "
                                f"{outcome.detail}",
                                highlight=False,
                            )
                    bar.update(
                        task,
                        completed=tally.completed,
                        points=f"{len(self.outcomes)}/{len(points)}",
                        running=len(running),
                        failed=failed,
                    )
                    lines.say(
                        f"{self.sweep.meta.id}: {tally.line(len(self.outcomes), len(points))}, "
                        f"{len(running)} running, {failed} failed"
                    )
                    time.sleep(0.2)
            except KeyboardInterrupt:
                self.interrupted = True
                if running:
                    bar.console.print(
                        f"[yellow]interrupted: stopping the {count(len(running), 'running point')}"
                        "[/]",
                        highlight=False,
                    )
                stopped = self._stop(running)
                bar.stop()
                for outcome in stopped:
                    what = outcome.point.title, outcome.point.base
                    self.console.print(
                        f"  {what[0]} on {what[1]}: finished before it stopped"
                        if outcome.status == "done"
                        else f"  stopped {what[0]} on {what[1]}: {outcome.detail}",
                        highlight=False,
                        soft_wrap=True,
                    )
        for point in points:
            self.outcomes.setdefault(point.digest, Outcome(point, "not run"))
        return self.outcomes

    def _stop(self, running: list[_Running]) -> list[Outcome]:
        """SIGINT each running point's process group (amps run stops its services and writes
        partial results), SIGKILL those still running after STOP_GRACE_S (at once on a second
        Ctrl-C); the points' outcomes."""
        for item in running:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(item.process.pid, signal.SIGINT)
        left = list(running)
        deadline = time.monotonic() + STOP_GRACE_S
        with contextlib.suppress(KeyboardInterrupt):  # a second Ctrl-C: kill them now
            for _ in range(int(STOP_GRACE_S / 0.05) + 2):
                left = [item for item in left if item.process.poll() is None]
                if not left or time.monotonic() > deadline:
                    break
                time.sleep(0.05)
        killed = set()
        for item in left:
            if item.process.poll() is None:
                killed.add(item.point.digest)
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(item.process.pid, signal.SIGKILL)
        stopped = []
        for item in running:
            code = item.process.wait()  # at once: it exited, or was killed
            outcome = self._finish(item, code)
            if item.point.digest in killed:
                outcome.detail = f"killed after {STOP_GRACE_S:g} s, its partial results unwritten"
            elif outcome.status == "interrupted":
                outcome.detail = f"partial results in {outcome.run_dir}"
            self.outcomes[item.point.digest] = outcome
            stopped.append(outcome)
        return stopped


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """While running, SIGTERM stops the sweep the way Ctrl-C does."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(_signum: int, _frame: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _tail(path: Path, n: int) -> list[str]:
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return []
    return [line.rstrip() for line in lines if line.strip()][-n:]


# ------------------------------------------------------------------------------------------
# Results: one row per robot run, one summary row per point, a plot.
# ------------------------------------------------------------------------------------------

MEASURES = [
    "auc",
    "episodes_to_teacher_path",
    "final_agreement",
    "labels",
    "attention_requests",
    "model_labels",
    "hazards",
    "final_return",
    "final_normalised_return",
    "final_acting_agreement",
    "acting_episodes_to_path",
]
"""Per robot, from the point's summary.csv (see amps/results.py and docs/measures.md)."""


def result_fields(sweep: Sweep) -> list[str]:
    return [
        "study",
        "env",
        "point",
        "condition",
        *sweep.param_columns,
        "robot",
        "seed",
        *MEASURES,
        "episodes",
        "run_dir",
        "robots",
    ]


SUMMARY_MEASURES = ["auc", "labels", "final_agreement", "attention_requests", "model_labels"]
SUMMARY_MEASURES += ["hazards", "final_return", "final_acting_agreement"]


LATE_ROBOTS = "late"
"""sweep_summary.csv's `robots` of the row of a point's robots that started late; its other
robots' row says ON_TIME (both blank for a point without late robots)."""
ON_TIME = "on time"


def summary_fields(sweep: Sweep) -> list[str]:
    fields = ["study", "env", "point", "condition", *sweep.param_columns, "runs", "robots"]
    for measure in SUMMARY_MEASURES:
        fields += [f"{measure}_mean", f"{measure}_std"]
        if measure in ("auc", "labels"):
            fields.append(f"{measure}_ratio")
    return [
        *fields,
        "episodes_to_teacher_path",
        "reached_teacher_path",
        "acting_episodes_to_path",
        "acting_reached_path",
    ]


def _cell(value: str) -> Any:
    if value == "":
        return ""
    for kind in (int, float):
        with contextlib.suppress(ValueError):
            return kind(value)
    return value


def result_rows(sweep: Sweep, outcomes: dict[str, Outcome], out: Path) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for point in sweep.points:
        outcome = outcomes.get(point.digest)
        if outcome is None or outcome.status not in ("done", "cached") or not outcome.run_dir:
            continue
        seeds = point.seeds()
        late = late_robots(point)
        with (outcome.run_dir / "summary.csv").open(encoding="utf-8", newline="") as f:
            for robot in csv.DictReader(f):
                row: dict[str, Any] = {
                    "study": point.base,
                    "env": point.spec.env.id,
                    "point": point.title,
                    "condition": point.condition,
                    **{k: _fmt_value(v) for k, v in point.params.items()},
                    "robot": robot["robot"],
                    "seed": seeds.get(robot["robot"], ""),
                    "episodes": _cell(robot.get("episodes", "")),
                    "run_dir": str(outcome.run_dir.relative_to(out)),
                    "robots": robots_part(late, robot["robot"]),
                }
                row.update({m: _cell(robot.get(m, "")) for m in MEASURES})
                rows.append(row)
    return rows


def late_robots(point: Point) -> set[str]:
    """The point's robots that start late (`start_after_snapshots`)."""
    return {run.robot for run in point.spec.robot_runs() if run.start_after_snapshots > 0}


def robots_part(late: set[str], robot: str) -> str:
    """Which of its point's robots `robot` is, given the point's `late` ones: LATE_ROBOTS,
    ON_TIME, or '' for a point without late robots."""
    if not late:
        return ""
    return LATE_ROBOTS if robot in late else ON_TIME


def _numbers(rows: list[dict[str, Any]], measure: str) -> list[float] | None:
    """The measure over the rows, or None if some row lacks it."""
    values = [row.get(measure, "") for row in rows]
    if any(v in ("", None) for v in values):
        return None
    return [float(v) for v in values]


def summarise(sweep: Sweep, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per point (base study and point title): mean and std of each measure over its
    robots, and the ratio of mean AUC and mean labels to the reference point's. A point with
    robots that start late has two rows, its robots on time and its late ones (`robots`:
    ON_TIME, LATE_ROBOTS), since the late start is what the point measures."""
    by_key = {(p.base, p.title): p for p in sweep.points}
    late = {key: late_robots(p) for key, p in by_key.items()}
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        key = (row["study"], row["point"])
        groups[(*key, robots_part(late[key], str(row.get("robot", ""))))].append(row)
    table: list[dict[str, Any]] = []
    for (study, title, part), robots in groups.items():
        point = by_key[(study, title)]
        entry: dict[str, Any] = {
            "study": point.base,
            "env": point.spec.env.id,
            "point": point.title if part != LATE_ROBOTS else f"{point.title} · late robots",
            "label": point.label if part != LATE_ROBOTS else f"{point.label} (late)",
            "condition": point.condition,
            **{k: _fmt_value(v) for k, v in point.params.items()},
            "runs": len(robots),
            "robots": part,
        }
        for measure in SUMMARY_MEASURES:
            values = _numbers(robots, measure)
            stats = mean_std(values) if values else None
            entry[f"{measure}_mean"] = "" if stats is None else round(stats[0], 4)
            entry[f"{measure}_std"] = "" if stats is None else round(stats[1], 4)
        for measure, reached_column in (
            ("episodes_to_teacher_path", "reached_teacher_path"),
            ("acting_episodes_to_path", "acting_reached_path"),
        ):
            reached = [v for r in robots if isinstance(v := r.get(measure, ""), int)]
            entry[measure] = float(np.median(reached)) if reached else ""
            entry[reached_column] = f"{len(reached)}/{len(robots)}"
        table.append(entry)
    reference = sweep.meta.reference
    for entry in table:
        ref = _reference_row(entry, table, reference, sweep.param_columns) if reference else None
        for measure in ("auc", "labels"):
            entry[f"{measure}_ratio"] = _ratio(entry, ref, measure)
    return table


def _reference_row(
    entry: dict[str, Any], table: list[dict[str, Any]], reference: str, params: list[str]
) -> dict[str, Any] | None:
    """The reference point on the same base study whose shared parameters agree with this one's;
    None if there is none or more than one."""
    candidates = []
    for other in table:
        if other["study"] != entry["study"] or reference not in (
            other["label"],
            other["condition"],
        ):
            continue
        if other.get("robots") == LATE_ROBOTS:  # part of a point: its robots on time stand for it
            continue
        shared = [p for p in params if p in entry and p in other]
        if all(entry[p] == other[p] for p in shared):
            candidates.append(other)
    return candidates[0] if len(candidates) == 1 else None


def _ratio(entry: dict[str, Any], ref: dict[str, Any] | None, measure: str) -> float | str:
    """mean / reference mean; blank without a reference or when its mean is not positive."""
    if ref is None or entry[f"{measure}_mean"] == "" or ref[f"{measure}_mean"] in ("", None):
        return ""
    denominator = float(ref[f"{measure}_mean"])
    if denominator <= 0:
        return ""
    return round(float(entry[f"{measure}_mean"]) / denominator, 4)


def _pm(entry: dict[str, Any], measure: str, fmt: str) -> str:
    mean, std = entry[f"{measure}_mean"], entry[f"{measure}_std"]
    if mean == "":
        return "n/a"
    return f"{format(mean, fmt)} ± {format(std, fmt)}"


def print_summary(console: Console, sweep: Sweep, table: list[dict[str, Any]]) -> None:
    """One table per base study: each point's measures, mean ± std across its runs. On a
    terminal too narrow for all its columns, the table is printed in parts, one under the
    other, each with the point's column: no column cut or left out."""
    ref = sweep.meta.reference
    headers = ["runs", "AUC", "×ref" if ref else "", "labels", "×ref" if ref else ""]
    headers += ["to path", "agree", "req.", "model", "hazards"]
    fleets = any(e.get("fleet_idle_share", "") != "" for e in table)
    if fleets:  # a teacher of limited time: its queue's measures (sweep_summary.csv's fleet_*)
        headers += ["expired", "wait", "idle"]
    headers = ["point", *(h for h in headers if h)]
    for study in dict.fromkeys(e["study"] for e in table):
        entries = [e for e in table if e["study"] == study]
        title = f"{sweep.meta.id} · {study} ({entries[0]['env']})" + (
            f"; ref = {ref}" if ref else ""
        )
        rows = []
        for entry in entries:
            cells = [entry["point"], str(entry["runs"]), _pm(entry, "auc", ".2f")]
            if ref:
                cells.append(_times(entry["auc_ratio"]))
            cells.append(_pm(entry, "labels", ".0f"))
            if ref:
                cells.append(_times(entry["labels_ratio"]))
            to_path, reached = entry["episodes_to_teacher_path"], entry["reached_teacher_path"]
            cells.append(f"{to_path:.0f} ({reached})" if to_path != "" else f"never ({reached})")
            agreement = entry["final_agreement_mean"]
            cells.append("n/a" if agreement == "" else f"{agreement:.0%}")
            cells.append(_mean(entry, "attention_requests"))
            cells.append(_mean(entry, "model_labels"))
            cells.append(_pm(entry, "hazards", ".1f"))
            if fleets:
                cells += [
                    _share(entry.get("fleet_expired_share", "")),
                    _mean(entry, "fleet_wait"),
                    _share(entry.get("fleet_idle_share", "")),
                ]
            rows.append(cells)
        more = f"{sweep.meta.id} · {study} (continued)"
        for part in fitting_tables(console, title, headers, rows, more):
            console.print(part)
    console.print(
        "AUC: mean normalised return over the episodes (0 = a random policy, 1 = the teacher's); "
        "labels, req. (attention requests), model (labels the feedback model gave), hazards: "
        "per robot run; to path: median episode from which the greedy policy keeps to the "
        "teacher's path (runs that got there); agree: final share of states where the greedy "
        "action is one the teacher approves"
        + (f"; ×ref: ratio of the means to {ref}'s" if ref else "")
        + (
            "; expired, wait, idle (a teacher of limited time): the share of its requests that "
            "expired in the queue, their mean wait in the fleet's actions, the teacher's idle "
            "share (fleet_summary.csv has the rest)."
            if fleets
            else "."
        ),
        style="dim",
    )


def _mean(entry: dict[str, Any], measure: str) -> str:
    mean = entry[f"{measure}_mean"]
    return "n/a" if mean == "" else f"{mean:.0f}"


def _share(value: Any) -> str:
    return "n/a" if value == "" else f"{value:.0%}"


def _times(value: Any) -> str:
    return "n/a" if value == "" else f"{value:.2f}×"


def plot_sweep(rows: list[dict[str, Any]], path: Path, title: str) -> bool:
    """AUC against labels, one dot per robot run, coloured by condition, one marker per base
    study. Returns False (and writes nothing) if no run has an AUC."""
    dots = [r for r in rows if r["auc"] != "" and r["labels"] != ""]
    if not dots:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5), dpi=110)
    conditions = sorted({r["condition"] for r in dots})
    studies = sorted({r["study"] for r in dots})
    markers = "osD^vP*X"
    colours = plt.get_cmap("tab10")
    for ci, condition in enumerate(conditions):
        for si, study in enumerate(studies):
            sel = [r for r in dots if r["condition"] == condition and r["study"] == study]
            if not sel:
                continue
            label = condition if len(studies) == 1 else f"{condition} · {study}"
            ax.scatter(
                [float(r["labels"]) for r in sel],
                [float(r["auc"]) for r in sel],
                color=colours(ci % 10),
                marker=markers[si % len(markers)],
                alpha=0.75,
                label=label,
            )
    ax.set_xscale("symlog", linthresh=10)
    ax.axhline(1.0, color="grey", linestyle="--", linewidth=1)
    ax.axhline(0.0, color="grey", linestyle=":", linewidth=1)
    ax.set_xlabel("teacher's labels per run (symlog)")
    ax.set_ylabel("area under the learning curve (normalised)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def read_summaries(paths: list[Path]) -> list[dict[str, str]]:
    """The rows of sweep_summary.csv files (or of the one in each folder given); OSError if one
    cannot be read."""
    rows: list[dict[str, str]] = []
    for path in paths:
        path = path / "sweep_summary.csv" if path.is_dir() else path
        with path.open(encoding="utf-8", newline="") as f:
            rows += list(csv.DictReader(f))
    return rows


MAX_NAMED_DOTS = 20
"""A fronts panel names each dot by its point when it has at most this many."""


def plot_fronts(table: list[dict[str, Any]], path: Path, title: str) -> bool:
    """The effort-vs-AUC plane per base study: each point of the sweep at its mean labels and
    mean AUC (bars: std over seeds), and per condition the Pareto front of its points (no other
    point of the condition has fewer labels and a higher AUC). Returns False (and writes
    nothing) if no point has both means."""
    dots = [e for e in table if e.get("auc_mean", "") != "" and e.get("labels_mean", "") != ""]
    if not dots:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    studies = sorted({e["study"] for e in dots})
    conditions = sorted({e["condition"] for e in dots})
    colours = plt.get_cmap("tab10")
    cols = min(3, len(studies))
    rows = math.ceil(len(studies) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.8 * rows), dpi=110, squeeze=False)
    handles: dict[str, Any] = {}
    for ax, study in zip(axes.flat, studies, strict=False):
        xs = [float(e["labels_mean"]) for e in dots if e["study"] == study]
        for ci, condition in enumerate(conditions):
            sel = [e for e in dots if e["study"] == study and e["condition"] == condition]
            if not sel:
                continue
            x = [float(e["labels_mean"]) for e in sel]
            y = [float(e["auc_mean"]) for e in sel]
            err = [float(e["auc_std"] or 0) for e in sel]
            colour = colours(ci % 10)
            handles[condition] = ax.errorbar(x, y, yerr=err, fmt="o", color=colour, alpha=0.8)
            if len(xs) <= MAX_NAMED_DOTS:  # each dot named by its point (its settings aside)
                for e, xi, yi in zip(sel, x, y, strict=True):
                    name = str(e.get("label") or e["point"]).split(" ", 1)[0]
                    name += " (late)" if e.get("robots") == LATE_ROBOTS else ""
                    ax.annotate(
                        name, (xi, yi), xytext=(3, 3), textcoords="offset points", fontsize=6
                    )
            # a late point's late robots are part of a point, not a setting on the front
            whole = [i for i, e in enumerate(sel) if e.get("robots") != LATE_ROBOTS]
            front = [whole[i] for i in pareto_front([(x[i], y[i]) for i in whole])]
            if len(front) > 1:
                ax.plot([x[i] for i in front], [y[i] for i in front], "-", color=colour)
        wide = max(xs) > 20 * max(min(xs), 1.0)
        if wide:
            ax.set_xscale("symlog", linthresh=10)
        ax.set_title(study, fontsize="medium")
        ax.set_xlabel("teacher's labels per robot (mean" + (", symlog)" if wide else ")"))
        ax.set_ylabel("AUC (mean ± std)")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(studies) :]:
        ax.set_visible(False)
    names = [c for c in conditions if c in handles]
    fig.legend([handles[c] for c in names], names, loc="lower center", ncol=min(6, len(names)))
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.06, 1, 0.97))
    fig.savefig(path)
    plt.close(fig)
    return True


# ------------------------------------------------------------------------------------------
# The command.
# ------------------------------------------------------------------------------------------


@dataclass
class SweepResult:
    out: Path
    outcomes: dict[str, Outcome]
    rows: list[dict[str, Any]]
    table: list[dict[str, Any]]
    interrupted: bool

    @property
    def failed(self) -> list[Outcome]:
        return [o for o in self.outcomes.values() if o.status == "failed"]


PROCESSES_POINT_CORES = 4
"""Cores a point of the processes engine keeps busy (its sim, oracle, trainer, recorder and
learners): its default parallelism is the cores over this."""


def default_parallel(engine: str = "inprocess") -> int:
    """Points at a time: one per core in process (each point is one busy process); with the
    processes engine, one per PROCESSES_POINT_CORES cores (each point starts several)."""
    try:
        cores = max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        cores = max(1, os.cpu_count() or 1)
    return cores if engine == "inprocess" else max(1, cores // PROCESSES_POINT_CORES)


def default_out(sweep: Sweep) -> Path:
    return Path("runs") / "sweeps" / sweep.meta.id


def run_sweep(
    sweep: Sweep,
    out: Path,
    parallel: int,
    console: Console,
    engine: str = "inprocess",
    slurm: SlurmOptions | None = None,
    progress: bool = True,
) -> SweepResult:
    """Run the sweep's unfinished points (here, `parallel` at a time, or as a SLURM job array
    with `slurm`), then write results.csv, sweep_summary.csv (and, with a teacher of limited
    time, fleet_summary.csv: `write_summaries`), sweep.png and fronts.png; `progress` off shows
    none."""
    out = out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep.toml").write_text(sweep.path.read_text(encoding="utf-8"), encoding="utf-8")
    runner: SweepRunner | SlurmSweep
    if slurm is None:
        runner = SweepRunner(sweep, out, max(1, parallel), console, engine, progress)
    else:
        from amps.slurm import SlurmSweep

        runner = SlurmSweep(sweep, out, slurm, console, engine, progress)
    outcomes = runner.run()
    rows = result_rows(sweep, outcomes, out)
    write_csv(out / "results.csv", result_fields(sweep), rows)
    table = write_summaries(sweep, out, rows)
    if not plot_sweep(rows, out / "sweep.png", f"{sweep.meta.id}: AUC against labels"):
        (out / "sweep.png").unlink(missing_ok=True)
    if not plot_fronts(table, out / "fronts.png", f"{sweep.meta.id}: AUC against labels"):
        (out / "fronts.png").unlink(missing_ok=True)
    return SweepResult(out, outcomes, rows, table, runner.interrupted)


def write_summaries(sweep: Sweep, out: Path, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """sweep_summary.csv from results.csv's `rows` (its table returned) and, when some of the
    sweep's runs had a teacher of limited time (a fleet.csv in their run folders), the fleet's
    measures too: sweep_summary.csv's `fleet_*` columns and fleet_summary.csv (as `python -m
    amps.results fleet` writes it). A sweep without such runs gets exactly the summary it got
    before."""
    table = summarise(sweep, rows)
    fleet = sweep_fleet_columns(out, rows, table)
    write_csv(out / "sweep_summary.csv", summary_fields(sweep) + fleet, table)
    if fleet:
        write_fleet_summary(out)
    return table


def describe(console: Console, sweep: Sweep, out: Path) -> None:
    """List the sweep's points, and which have finished in `out`."""
    runner = SweepRunner(sweep, out.resolve(), 1, console)
    robots = sum(len(p.spec.robot_runs()) for p in sweep.points)
    episodes = sum(point_episodes(p) for p in sweep.points)
    console.print(
        f"{sweep.path}: valid; {count(len(sweep.points), 'point')}, {count(robots, 'robot run')}, "
        f"{count(episodes, 'episode')}; output in {out}",
        highlight=False,
    )
    table = Table(title_justify="left")
    for column in ("study", "point", "robots", "episodes", "env", "status"):
        table.add_column(column, justify="right" if column in ("robots", "episodes") else "left")
    for point in sweep.points:
        runs = point.spec.robot_runs()
        done = "done" if runner.finished_run(point) else "to run"
        submitted = runner.point_dir(point) / "slurm.json"
        if done == "to run" and submitted.exists():
            with contextlib.suppress(OSError, ValueError, KeyError):
                done = f"submitted (job {json.loads(submitted.read_text(encoding='utf-8'))['job']})"
        table.add_row(
            point.base, point.title, str(len(runs)), str(runs[0].episodes), point.spec.env.id, done
        )
    console.print(table)


def report(console: Console, sweep: Sweep, result: SweepResult) -> int:
    """Print the summary, failures and output paths; return the exit code."""
    if result.table:
        print_summary(console, sweep, result.table)
    counts: dict[str, int] = defaultdict(int)
    for outcome in result.outcomes.values():
        counts[outcome.status] += 1
    console.print(
        "points: " + ", ".join(f"{n} {status}" for status, n in sorted(counts.items())),
        highlight=False,
    )
    for outcome in result.failed:
        console.print(
            f"[red]failed:[/] {outcome.point.title} on {outcome.point.base}: "
            f"{outcome.detail.splitlines()[0]}",
            highlight=False,
            soft_wrap=True,
        )
    console.print(f"results in {result.out}:", soft_wrap=True)
    for name in (
        "results.csv",
        "sweep_summary.csv",
        "fleet_summary.csv",
        "sweep.png",
        "fronts.png",
    ):
        if (result.out / name).exists():
            console.print(f"  {name:<18} {result.out / name}", soft_wrap=True)
    if result.interrupted:
        console.print("[yellow]interrupted: finished points are kept; run again to resume[/]")
        return 130
    return 1 if result.failed else 0
