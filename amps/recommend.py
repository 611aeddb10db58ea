"""`amps recommend SWEEP_FOLDER`: the setting to run for a budget, from a finished sweep.

A sweep's `sweep_summary.csv` has one row per point: its swept settings, and the mean ± std over
its seeds of the area under the learning curve (AUC) and of the teacher's labels per robot. Per
base study (task), the points of one condition form an effort-vs-AUC plane; its Pareto front is
the points no other point beats (no more labels and no lower AUC, one of them strictly;
`amps.measures.pareto_front`, as `fronts.png` draws it). For a budget this picks one point:

- `--labels N`: the highest mean AUC among the points whose mean labels are at most N (a tie:
  the fewer labels);
- `--auc X`: the fewest mean labels among the points whose mean AUC is at least X (a tie: the
  higher AUC);
- `--teacher-share S`: the highest mean AUC among the points whose teacher of limited time was
  busy at most S of the fleet's time (1 − `fleet_idle_share`), on the front against that share.

Whichever the budget, the point chosen is on its front. It prints the front and the choice per
study, with the spread over seeds from `results.csv` when the folder has one, and draws the
fronts with the choice marked (`recommend.png` in the sweep folder, or `--out`). Exit code 0
with a choice for every study, 1 when some study has no point that meets the budget (a one-line
reason each), 2 on bad input. docs/recommend.md has an example.

The top of this module is pure (reading, the front, the choice); printing and drawing follow.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import textwrap
import tomllib
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich import box
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from amps.measures import pareto_front
from amps.progress import stdout_console
from amps.sweep import LATE_ROBOTS
from amps.text import count

SUMMARY = "sweep_summary.csv"
RESULTS = "results.csv"
DEFAULT_PNG = "recommend.png"
DEFAULT_CONDITION = "active_amps"
"""The condition recommended over when the sweep has it and no --condition is given."""
ALL = "all"
"""--condition all: every point of the study, whatever its condition."""
REQUIRED = ("study", "point", "condition", "auc_mean", "labels_mean")
NOT_PARAMS = {
    "study",
    "env",
    "point",
    "label",
    "condition",
    "runs",
    "robots",
    "episodes_to_teacher_path",
    "reached_teacher_path",
    "acting_episodes_to_path",
    "acting_reached_path",
}
"""Columns of sweep_summary.csv that are neither a swept setting nor a measure's mean/std/ratio."""


class RecommendError(ValueError):
    """Input no recommendation can be made from (a missing folder or file, an unknown name)."""


# ------------------------------------------------------------------------------------------
# Reading a sweep.
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepPoint:
    """One row of sweep_summary.csv: a point of the sweep on one base study."""

    study: str
    point: str
    condition: str
    auc_mean: float
    labels_mean: float
    auc_std: float | None = None
    labels_std: float | None = None
    runs: int | None = None
    env: str = ""
    settings: dict[str, str] = field(default_factory=dict)
    """The swept parameters this point sets (dotted path -> value, as in the CSV)."""
    seeds: tuple[tuple[float, float], ...] = ()
    """(AUC, labels) of each of its robot runs, from results.csv (empty without it)."""
    run_dirs: tuple[str, ...] = ()
    """Its robot runs' run folders, relative to the sweep folder (results.csv's run_dir)."""
    teacher_share: float | None = None
    """With a teacher of limited time (`[teacher] answer_actions`): the share of the fleet's
    time its teacher was busy, mean over its runs (1 − sweep_summary.csv's fleet_idle_share);
    None without one (an instant teacher's time is not measured)."""

    def effort(self, axis: str) -> float | None:
        """What the point costs the teacher on `axis`: labels per robot, or teacher_share."""
        return self.labels_mean if axis == "labels" else self.teacher_share


@dataclass
class SweepData:
    folder: Path
    points: list[SweepPoint]
    """The points with both a mean AUC and mean labels, in the file's order."""
    skipped: list[tuple[str, str]]
    """(study, point) of the rows without both means."""
    studies: list[str]
    conditions: list[str]
    param_columns: list[str]
    used_seeds: frozenset[int] = frozenset()
    """The seeds of every robot run of the sweep (results.csv's seed column)."""
    has_results: bool = False
    """Whether the folder has a results.csv."""
    unmarked_late: bool = False
    """results.csv has late robots and no `robots` column (`_Runs.unmarked_late`)."""


def _number(row: dict[str, str], column: str, where: str) -> float | None:
    text = (row.get(column) or "").strip()
    if not text:
        return None
    try:
        value = float(text)
    except ValueError:
        raise RecommendError(f"{where}: {column} is {text!r}, not a number") from None
    return value if math.isfinite(value) else None


def _read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    try:
        with path.open(encoding="utf-8", newline="") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
            return list(reader.fieldnames or []), rows
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise RecommendError(f"cannot read {path}: {exc}") from None


@dataclass
class _Runs:
    """What results.csv says of each (study, point): its runs' values and run folders."""

    values: dict[tuple[str, str], list[tuple[float, float]]] = field(
        default_factory=lambda: defaultdict(list)
    )
    run_dirs: dict[tuple[str, str], list[str]] = field(default_factory=lambda: defaultdict(list))
    seeds: set[int] = field(default_factory=set)
    unmarked_late: bool = False
    """It has late robots (ids late-N) but no `robots` column to tell them (written before
    there was one): they are counted in their point's spread."""


def _read_runs(path: Path) -> _Runs:
    """(study, point) -> the (AUC, labels) and run folder of each robot run in results.csv, and
    every seed it names; empty without one."""
    runs = _Runs()
    if not path.is_file():
        return runs
    header, rows = _read_csv(path)
    runs.unmarked_late = "robots" not in header and any(
        str(row.get("robot", "")).startswith("late-") for row in rows
    )
    for n, row in enumerate(rows, start=2):
        where = f"{path}, line {n}"
        key = (row.get("study", ""), row.get("point", ""))
        seed = _number(row, "seed", where)
        if seed is not None:
            runs.seeds.add(int(seed))
        if row.get("robots") == LATE_ROBOTS:  # a late point's late robots: not its promise
            continue
        auc, labels = _number(row, "auc", where), _number(row, "labels", where)
        if auc is not None and labels is not None:
            runs.values[key].append((auc, labels))
        if row.get("run_dir"):
            runs.run_dirs[key].append(row["run_dir"])
    return runs


def read_sweep(folder: Path) -> SweepData:
    """The points of a finished sweep's output folder (or of its sweep_summary.csv itself).
    RecommendError if the folder or its summary is missing or cannot be read."""
    if folder.is_file() and folder.name == SUMMARY:
        folder = folder.parent
    if not folder.exists():
        raise RecommendError(f"no such sweep folder: {folder}")
    if not folder.is_dir():
        raise RecommendError(f"{folder} is not a folder (give a sweep's output folder)")
    summary = folder / SUMMARY
    if not summary.is_file():
        raise RecommendError(
            f"no {SUMMARY} in {folder}: not a sweep output folder, or its sweep has not finished "
            "(`amps sweep` writes it at the end)"
        )
    header, rows = _read_csv(summary)
    lacking = [c for c in REQUIRED if c not in header]
    if lacking:
        raise RecommendError(f"{summary} has no column {', '.join(lacking)}")
    params = [
        c
        for c in header
        if c not in NOT_PARAMS
        and not c.endswith(("_mean", "_std", "_ratio"))
        and not c.startswith("fleet_")  # a teacher of limited time's measures
    ]
    results = _read_runs(folder / RESULTS)
    points: list[SweepPoint] = []
    skipped: list[tuple[str, str]] = []
    for n, row in enumerate(rows, start=2):
        where = f"{summary}, line {n}"
        if row.get("robots") == LATE_ROBOTS:  # a late point's late robots: part of a point, not one
            continue
        auc, labels = _number(row, "auc_mean", where), _number(row, "labels_mean", where)
        if auc is None or labels is None:
            skipped.append((row["study"], row["point"]))
            continue
        runs = _number(row, "runs", where)
        idle = _number(row, "fleet_idle_share", where) if "fleet_idle_share" in row else None
        points.append(
            SweepPoint(
                study=row["study"],
                point=row["point"],
                condition=row["condition"],
                auc_mean=auc,
                labels_mean=labels,
                auc_std=_number(row, "auc_std", where),
                labels_std=_number(row, "labels_std", where),
                runs=None if runs is None else int(runs),
                env=row.get("env") or "",
                settings={p: row[p] for p in params if (row.get(p) or "") != ""},
                seeds=tuple(results.values.get((row["study"], row["point"]), ())),
                run_dirs=tuple(
                    dict.fromkeys(results.run_dirs.get((row["study"], row["point"]), ()))
                ),
                teacher_share=None if idle is None else round(1.0 - idle, 6),
            )
        )
    return SweepData(
        folder=folder,
        points=points,
        skipped=skipped,
        studies=list(dict.fromkeys(r["study"] for r in rows)),
        conditions=list(dict.fromkeys(r["condition"] for r in rows)),
        param_columns=params,
        used_seeds=frozenset(results.seeds),
        has_results=(folder / RESULTS).is_file(),
        unmarked_late=results.unmarked_late,
    )


# ------------------------------------------------------------------------------------------
# The front and the choice.
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Budget:
    """At most `labels` mean labels per robot, at least `auc` mean AUC, or at most a share
    `teacher_share` of the fleet's time with its teacher busy: exactly one."""

    labels: float | None = None
    auc: float | None = None
    teacher_share: float | None = None

    def __post_init__(self) -> None:
        given = [b for b in (self.labels, self.auc, self.teacher_share) if b is not None]
        if len(given) != 1:
            raise RecommendError(
                "give exactly one budget: --labels N, --auc X or --teacher-share S"
            )

    @property
    def axis(self) -> str:
        """The teacher's effort the budget weighs: labels (a labels or an AUC budget), or
        teacher_share."""
        return "labels" if self.teacher_share is None else "teacher_share"

    def meets(self, point: SweepPoint) -> bool:
        if self.teacher_share is not None:
            share = point.teacher_share
            return share is not None and share <= self.teacher_share + 1e-9
        return self.allows(point.auc_mean, point.labels_mean)

    def allows(self, auc: float, labels: float) -> bool:
        """Whether a run's AUC and labels meet a labels or an AUC budget (always, for a
        teacher-share budget: a run's share is its fleet's)."""
        if self.labels is not None:
            return labels <= self.labels
        if self.auc is not None:
            return auc >= self.auc
        return True

    def describe(self) -> str:
        if self.labels is not None:
            return f"at most {_g(self.labels)} mean labels per robot"
        if self.auc is not None:
            return f"mean AUC at least {_g(self.auc)}"
        return f"the teacher busy at most {_share(self.teacher_share)} of the fleet's time"


def _g(value: float | None) -> str:
    return "n/a" if value is None else f"{value:g}"


def _share(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:.1f}%"


def front(points: list[SweepPoint], axis: str = "labels") -> list[SweepPoint]:
    """The points on the effort-vs-AUC Pareto front (no other point has an effort no higher and
    AUC no lower, one of them strictly), by effort: labels, or teacher_share (points without
    one left out)."""
    known = [p for p in points if p.effort(axis) is not None]
    indices = pareto_front([(float(p.effort(axis) or 0.0), p.auc_mean) for p in known])
    return [known[i] for i in indices]


def choose(points: list[SweepPoint], budget: Budget) -> SweepPoint | None:
    """The point the budget recommends, None if none meets it: with --labels the highest AUC
    within the labels (a tie: fewer labels), with --auc the fewest labels reaching the AUC (a
    tie: higher AUC), with --teacher-share the highest AUC within the teacher's share (a tie:
    the less busy). Each is on its front; a full tie goes to the earlier row."""
    meeting = [p for p in points if budget.meets(p)]
    if not meeting:
        return None
    if budget.labels is not None:
        return min(meeting, key=lambda p: (-p.auc_mean, p.labels_mean))
    if budget.teacher_share is not None:
        return min(meeting, key=lambda p: (-p.auc_mean, p.teacher_share or 0.0))
    return min(meeting, key=lambda p: (p.labels_mean, -p.auc_mean))


def why_none(points: list[SweepPoint], budget: Budget, condition: str) -> str:
    """One line: why no point of `points` meets the budget."""
    if not points:
        which = "point" if condition == ALL else f"point of condition {condition}"
        return f"no {which} here has both a mean AUC and mean labels"
    if budget.labels is not None:
        best = min(points, key=lambda p: (p.labels_mean, -p.auc_mean))
        return (
            f"no point uses at most {_g(budget.labels)} labels per robot; the fewest is "
            f"{best.labels_mean:.1f} ({best.point})"
        )
    if budget.teacher_share is not None:
        timed = [p for p in points if p.teacher_share is not None]
        if not timed:
            return (
                "no point here had a teacher of limited time ([teacher] answer_actions), so "
                "none measures the teacher's time; give --labels or --auc"
            )
        least = min(timed, key=lambda p: (p.teacher_share or 0.0, -p.auc_mean))
        return (
            f"no point keeps the teacher busy at most {_share(budget.teacher_share)} of the "
            f"time; the least is {_share(least.teacher_share)} ({least.point})"
        )
    best = max(points, key=lambda p: (p.auc_mean, -p.labels_mean))
    return (
        f"no point reaches AUC {_g(budget.auc)}; the highest is {best.auc_mean:.4f} ({best.point})"
    )


@dataclass
class Recommendation:
    """One base study's candidates (the points of the condition), its front and the choice."""

    study: str
    env: str
    condition: str
    """The condition recommended over, or ALL."""
    candidates: list[SweepPoint]
    front: list[SweepPoint]
    choice: SweepPoint | None
    reason: str = ""
    """Why there is no choice (when there is none)."""

    def promised_std(self, measure: str) -> float | None:
        """The spread the choice promises for `measure` (auc or labels): `promised_std` over
        the candidates."""
        return None if self.choice is None else promised_std(self.choice, self.candidates, measure)


def promised_std(choice: SweepPoint, candidates: list[SweepPoint], measure: str) -> float | None:
    """The std a choice promises for `measure` (auc or labels): the larger of its own std over
    its seeds and the candidates' (the condition's points on the study) typical one, the median
    of their AUC stds, or for labels the median of their stds relative to their means, times
    the choice's mean (a count's spread grows with the count). A std from ten seeds is itself
    uncertain by about a quarter; the settings of one condition on one task spread alike, so
    the median of theirs is the steadier figure. None without the point's own std."""
    own: float | None = getattr(choice, f"{measure}_std")
    if own is None:
        return None
    if measure == "auc":
        typical = [p.auc_std for p in candidates if p.auc_std is not None]
        return max(own, statistics.median(typical)) if typical else own
    relative = [
        p.labels_std / p.labels_mean
        for p in candidates
        if p.labels_std is not None and p.labels_mean > 0
    ]
    return max(own, statistics.median(relative) * choice.labels_mean) if relative else own


def default_condition(data: SweepData, studies: list[str]) -> str:
    """active_amps when the sweep ran it on one of these studies, else ALL."""
    has = any(p.condition == DEFAULT_CONDITION and p.study in studies for p in data.points)
    return DEFAULT_CONDITION if has else ALL


def recommend(
    data: SweepData, budget: Budget, study: str | None = None, condition: str | None = None
) -> list[Recommendation]:
    """Per base study (or only `study`), the front of the points of `condition` (default:
    `default_condition`; ALL for every point) and the point the budget recommends.
    RecommendError for an unknown study or condition, naming the known ones."""
    if study is not None and study not in data.studies:
        raise RecommendError(f"no study {study!r} in this sweep; it has {', '.join(data.studies)}")
    if condition is not None and condition != ALL and condition not in data.conditions:
        raise RecommendError(
            f"no condition {condition!r} in this sweep; it has {', '.join(data.conditions)} "
            f"(or {ALL}: every point)"
        )
    studies = [study] if study is not None else data.studies
    condition = condition or default_condition(data, studies)
    if budget.teacher_share is not None and not any(
        p.teacher_share is not None and p.study in studies and condition in (ALL, p.condition)
        for p in data.points
    ):
        raise RecommendError(
            "--teacher-share needs points with a teacher of limited time ([teacher] "
            "answer_actions), whose sweep_summary.csv has fleet_idle_share; none here has: give "
            "--labels or --auc"
        )
    recommendations = []
    for name in studies:
        here = [p for p in data.points if p.study == name]
        candidates = [p for p in here if condition in (ALL, p.condition)]
        choice = choose(candidates, budget)
        recommendations.append(
            Recommendation(
                study=name,
                env=next((p.env for p in here if p.env), ""),
                condition=condition,
                candidates=candidates,
                front=front(candidates, budget.axis),
                choice=choice,
                reason="" if choice else why_none(candidates, budget, condition),
            )
        )
    return recommendations


def seed_spread(point: SweepPoint, budget: Budget) -> str:
    """The point's range over its seeds (from results.csv), and how many of them miss the
    budget; '' without per-seed values."""
    if not point.seeds:
        return ""
    aucs = [a for a, _ in point.seeds]
    labels = [n for _, n in point.seeds]
    spread = (
        f"over its {len(point.seeds)} seeds: AUC {min(aucs):.4f} to {max(aucs):.4f}, labels "
        f"{min(labels):.0f} to {max(labels):.0f}"
    )
    if budget.teacher_share is not None:  # a seed's share is its fleet's: not per seed
        return spread
    missing = sum(1 for a, n in point.seeds if not budget.allows(a, n))
    miss = (
        f"used more than {_g(budget.labels)} labels"
        if budget.labels is not None
        else f"had an AUC below {_g(budget.auc)}"
    )
    return f"{spread}; {missing} of the {len(point.seeds)} {miss}"


def settings_text(point: SweepPoint) -> str:
    """'path = value, ...' of the point's swept settings, or its condition's defaults."""
    if not point.settings:
        return f"{point.condition} with the base study's settings (none swept)"
    return ", ".join(f"{k} = {v}" for k, v in point.settings.items())


# ------------------------------------------------------------------------------------------
# Rerunning a choice on fresh seeds (--rerun).
# ------------------------------------------------------------------------------------------

DEFAULT_RERUN_SEEDS = 10
FEW_RERUN_SEEDS = 5
"""Reruns on fewer seeds than this are warned of: their verdict says little."""
RERUN_FOLDER = "rerun"
"""The reruns' folder in the sweep folder (default of --rerun-out)."""
RERUN_CSV = "rerun.csv"
EXIT_NO_CHOICE = 1
EXIT_BAD_INPUT = 2
EXIT_MISSED = 3
"""--rerun: some rerun's mean AUC or mean labels lies outside one promised std of the promise."""
EXIT_RERUN_FAILED = 4
"""--rerun: some rerun's seeds failed to run, so it has no numbers to judge (or too few)."""
EXIT_INTERRUPTED = 130


def fresh_seeds(used: frozenset[int], n: int, first: int | None = None) -> list[int]:
    """`n` consecutive seeds from `first`, by default from one past the largest seed the sweep
    used (so none of them is the sweep's; from 0 for a sweep without seeds)."""
    start = first if first is not None else (max(used) + 1 if used else 0)
    return list(range(start, start + n))


def seed_range(seeds: list[int]) -> str:
    """'10 to 19', or '10, 12, 15' when they are not consecutive."""
    if len(seeds) >= 2 and seeds == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]} to {seeds[-1]}"
    return ", ".join(str(s) for s in seeds)


@dataclass(frozen=True)
class RerunPlan:
    """A study's choice, to run again on other seeds: the study its point ran (the base study
    with the sweep's and the point's settings, as the point's study.toml holds it), the point's
    label and swept settings (point.json), and the seeds."""

    study: str
    choice: SweepPoint
    label: str
    params: dict[str, Any]
    resolved: dict[str, Any]
    seeds: list[int]
    source: Path
    """The point's folder in the sweep folder."""
    promised: dict[str, float | None] = field(default_factory=dict)
    """The std the choice promises, per measure (auc, labels: `promised_std`); a measure
    missing here: the point's own."""

    def promised_std(self, measure: str) -> float | None:
        own: float | None = getattr(self.choice, f"{measure}_std")
        return self.promised.get(measure, own)

    @property
    def robots(self) -> int:
        """The robots of the point's study: several (a sweep of `seeds = N`: one study of N
        robots, seeded study.seed + i) or one (`seeds = [...]`: a study per seed)."""
        groups = self.resolved.get("robots") or [{}]
        return sum(int(g.get("count", 1)) for g in groups if isinstance(g, dict))

    @property
    def late(self) -> dict[str, int] | None:
        """The point's late robots (a sweep point's `late`), from its study's robot groups:
        the rerun starts as many of its robots as late."""
        for group in self.resolved.get("robots") or []:
            start = group.get("start_after_actions", 0) if isinstance(group, dict) else 0
            if isinstance(start, int) and start > 0:
                return {"robots": int(group.get("count", 1)), "start_after_actions": start}
        return None

    @property
    def shares_model(self) -> bool:
        """Whether the point's robots share one feedback model (trainer.scope = "teacher"), so
        that how many learn together is part of the setting."""
        trainer = self.resolved.get("trainer")
        return isinstance(trainer, dict) and trainer.get("scope") == "teacher"


def plan_rerun(data: SweepData, rec: Recommendation, seeds: list[int]) -> RerunPlan:
    """The rerun of `rec`'s choice on `seeds`, from the sweep folder's results.csv (which names
    the point's run folder) and the point's folder (its study.toml and point.json).
    RecommendError when they are missing or cannot be read."""
    choice = rec.choice
    if choice is None:
        raise RecommendError(f"no recommendation for {rec.study} to rerun")
    if not data.has_results:
        raise RecommendError(
            f"--rerun needs the sweep's {RESULTS} (which names each point's folder); there is "
            f"none in {data.folder}"
        )
    if not choice.run_dirs:
        raise RecommendError(
            f"{data.folder / RESULTS} names no run folder of {choice.point} on {rec.study}"
        )
    parts = Path(choice.run_dirs[0]).parts
    if len(parts) < 2 or parts[0] != "points":
        raise RecommendError(
            f"{data.folder / RESULTS}: run_dir {choice.run_dirs[0]!r} of {choice.point} on "
            f"{rec.study} is not in the sweep's points/ folder"
        )
    folder = data.folder / parts[0] / parts[1]
    try:
        info = json.loads((folder / "point.json").read_text(encoding="utf-8"))
        resolved = tomllib.loads((folder / "study.toml").read_text(encoding="utf-8"))
        label, base, params = str(info["label"]), str(info["base"]), dict(info["params"])
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as exc:
        what = exc.strerror if isinstance(exc, OSError) else exc
        raise RecommendError(
            f"cannot read the study of {choice.point} on {rec.study} in {folder} (its "
            f"study.toml and point.json, which --rerun runs again): {what}"
        ) from None
    if base != rec.study or not isinstance(resolved.get("study"), dict):
        raise RecommendError(f"{folder} is not the folder of a point on {rec.study}")
    promised = {measure: rec.promised_std(measure) for measure in ("auc", "labels")}
    return RerunPlan(rec.study, choice, label, params, resolved, seeds, folder, promised)


def rerun_id(study: str) -> str:
    """The rerun sweep's id: the study's, '-rerun' after it (at most 48 characters)."""
    return f"{study[:42]}-rerun"


def write_rerun_sweep(plan: RerunPlan, folder: Path) -> Path:
    """Write the rerun as a sweep file in `folder` (`amps sweep` runs it as it is): its base
    study the point's resolved study under the study's id (`<study>.study.toml`), one point of
    the chosen condition, label and settings, the plan's seeds; its path. The rerun has the
    point's shape: where the point was one study of several robots (the teacher's labels drawn
    per study seed and robot, a shared feedback model among them), one study of the plan's
    seeds as robots, its study.seed the first (the sweep's own first seed gives the sweep's
    runs again); where it was a study per seed, a study per seed."""
    import tomli_w

    folder.mkdir(parents=True, exist_ok=True)
    study = json.loads(json.dumps(plan.resolved))
    study["study"]["id"] = plan.study
    one_study = plan.robots > 1
    if one_study:
        study["study"]["seed"] = plan.seeds[0]
    base = folder / f"{plan.study}.study.toml"
    base.write_text(
        f"# {plan.study} as the sweep ran {plan.choice.point}: {plan.source}/study.toml "
        "(written by amps recommend --rerun)\n" + tomli_w.dumps(study),
        encoding="utf-8",
    )
    point: dict[str, Any] = {"condition": plan.choice.condition}
    if plan.label != plan.choice.condition:
        point["name"] = plan.label
    if plan.params:
        point["set"] = plan.params
    if plan.late is not None and one_study:
        point["late"] = plan.late
    sweep = {
        "sweep": {
            "id": rerun_id(plan.study),
            "description": f"{plan.choice.point} on {plan.study}, rerun on seeds "
            f"{seed_range(plan.seeds)}",
            "study": base.name,
            "seeds": len(plan.seeds) if one_study else plan.seeds,
            "points": [point],
        }
    }
    path = folder / f"{plan.study}.sweep.toml"
    path.write_text(
        f"# The recommendation for {plan.study}, {plan.choice.point}, on seeds "
        f"{seed_range(plan.seeds)} (written "
        f"by amps recommend --rerun)\n#   amps sweep {path} --out {folder / plan.study}\n"
        + tomli_w.dumps(sweep),
        encoding="utf-8",
    )
    return path


@dataclass
class Rerun:
    """A choice run again: the mean ± std over the rerun's seeds beside the promise."""

    plan: RerunPlan
    folder: Path
    runs: int = 0
    auc: tuple[float, float] | None = None
    labels: tuple[float, float] | None = None
    problem: str = ""
    """Why some of its seeds have no numbers (failed or stopped), '' when all ran."""
    interrupted: bool = False

    def within(self, measure: str) -> bool | None:
        """Whether the rerun's mean of `measure` (auc or labels) lies within one promised std
        (`promised_std`) of the promised mean; None when either is missing."""
        p = self.plan.choice
        mean = p.auc_mean if measure == "auc" else p.labels_mean
        std = self.plan.promised_std(measure)
        got = self.auc if measure == "auc" else self.labels
        if got is None or std is None:
            return None
        return abs(got[0] - mean) <= std + 1e-9

    @property
    def lands(self) -> bool:
        return not self.problem and self.within("auc") is True and self.within("labels") is True


def run_rerun(plan: RerunPlan, sweep_file: Path, out: Path, parallel: int, progress: bool) -> Rerun:
    """Run the rerun's sweep file into `out` with `amps sweep`'s machinery (its finished seeds
    are kept: the same command resumes), and read its mean ± std. RecommendError when the sweep
    file does not make a valid study (the point's study.toml no longer validates)."""
    from amps.progress import stderr_console
    from amps.sweep import SweepFileError, check_environments, load_sweep, run_sweep

    try:
        sweep = load_sweep(sweep_file)
        check_environments(sweep)
    except SweepFileError as exc:
        raise RecommendError(f"cannot rerun {plan.choice.point} on {plan.study}: {exc}") from None
    result = run_sweep(sweep, out, parallel, stderr_console(), progress=progress)
    rerun = Rerun(plan, out, interrupted=result.interrupted)
    rows = [e for e in result.table if e["study"] == plan.study and e.get("robots") != LATE_ROBOTS]
    if rows:
        row = rows[0]
        rerun.runs = int(row["runs"])
        for measure in ("auc", "labels"):
            if row[f"{measure}_mean"] != "":
                value = (float(row[f"{measure}_mean"]), float(row[f"{measure}_std"]))
                setattr(rerun, measure, value)
    unfinished = [o for o in result.outcomes.values() if o.status not in ("done", "cached")]
    if unfinished:
        first = next((o for o in unfinished if o.status == "failed"), unfinished[0])
        detail = first.detail.splitlines()[0] if first.detail else first.status
        seeds = sum(len(o.point.spec.robot_runs()) for o in unfinished)
        rerun.problem = (
            f"{seeds} of its {count(len(plan.seeds), 'seed')} did not finish "
            f"({first.status}: {detail})"
        )
    return rerun


def write_reruns_csv(path: Path, reruns: list[Rerun]) -> None:
    """One row per rerun: the promise and the rerun's mean ± std, and whether each lands."""
    fields = ["study", "point", "condition", "promised_runs", "rerun_seeds", "rerun_runs"]
    for measure in ("auc", "labels"):
        fields += [f"{measure}_promised_mean", f"{measure}_promised_std", f"{measure}_point_std"]
        fields += [f"{measure}_rerun_mean", f"{measure}_rerun_std", f"{measure}_within_std"]
    fields += ["lands", "problem"]
    with path.open("w", encoding="utf-8", newline="") as f:
        writer = csv.DictWriter(f, fields)
        writer.writeheader()
        for r in reruns:
            p = r.plan.choice
            row: dict[str, Any] = {
                "study": r.plan.study,
                "point": p.point,
                "condition": p.condition,
                "promised_runs": "" if p.runs is None else p.runs,
                "rerun_seeds": " ".join(str(s) for s in r.plan.seeds),
                "rerun_runs": r.runs,
                "lands": r.lands,
                "problem": r.problem,
            }
            for measure, mean, own, got in (
                ("auc", p.auc_mean, p.auc_std, r.auc),
                ("labels", p.labels_mean, p.labels_std, r.labels),
            ):
                within = r.within(measure)
                std = r.plan.promised_std(measure)
                row[f"{measure}_promised_mean"] = mean
                row[f"{measure}_promised_std"] = "" if std is None else std
                row[f"{measure}_point_std"] = "" if own is None else own
                row[f"{measure}_rerun_mean"] = "" if got is None else got[0]
                row[f"{measure}_rerun_std"] = "" if got is None else got[1]
                row[f"{measure}_within_std"] = "" if within is None else within
            writer.writerow(row)


# ------------------------------------------------------------------------------------------
# Printing.
# ------------------------------------------------------------------------------------------


def _pm(mean: float, std: float | None, fmt: str) -> str:
    return format(mean, fmt) + ("" if std is None else f" ± {format(std, fmt)}")


def print_recommendations(
    console: Console, recommendations: list[Recommendation], budget: Budget
) -> None:
    """Per study: its front as a table (the choice marked) and the choice, or why none."""
    for rec in recommendations:
        over = "all points" if rec.condition == ALL else f"condition {rec.condition}"
        env = f" ({rec.env})" if rec.env else ""
        title = (
            f"{rec.study}{env} · {over} · Pareto front, {len(rec.front)} of "
            f"{count(len(rec.candidates), 'point')}"
        )
        if budget.axis == "teacher_share":
            timed = sum(p.teacher_share is not None for p in rec.candidates)
            title = (
                f"{rec.study}{env} · {over} · Pareto front against the teacher's time, "
                f"{len(rec.front)} of the {count(timed, 'point')} with a teacher of limited "
                f"time ({len(rec.candidates) - timed} without, left out)"
            )
        console.print(f"[bold]{escape(title)}[/]", highlight=False, soft_wrap=True)
        if rec.front:
            table = Table(box=box.SIMPLE_HEAD, pad_edge=False)
            table.add_column("", no_wrap=True)
            table.add_column("point", min_width=18, overflow="fold")
            table.add_column("runs", justify="right", no_wrap=True)
            table.add_column("AUC", justify="right", no_wrap=True)
            table.add_column("labels", justify="right", no_wrap=True)
            timed = budget.axis == "teacher_share"
            if timed:
                table.add_column("teacher busy", justify="right", no_wrap=True)
            table.add_column("budget", justify="center", no_wrap=True)
            for p in rec.front:
                chosen = p is rec.choice
                cells = [
                    "▶" if chosen else "",
                    escape(p.point),
                    "" if p.runs is None else str(p.runs),
                    _pm(p.auc_mean, p.auc_std, ".4f"),
                    _pm(p.labels_mean, p.labels_std, ".1f"),
                ]
                if timed:
                    cells.append(_share(p.teacher_share))
                cells.append("meets" if budget.meets(p) else "-")
                table.add_row(*cells, style="bold green" if chosen else None)
            console.print(table)
        if rec.choice is None:
            console.print(
                f"[red]no recommendation[/] for {escape(rec.study)} ({budget.describe()}): "
                f"{escape(rec.reason)}",
                highlight=False,
                soft_wrap=True,
            )
        else:
            p = rec.choice
            console.print(
                f"[bold]recommended[/] for {escape(rec.study)} ({budget.describe()}): "
                f"[bold green]{escape(p.point)}[/]",
                highlight=False,
                soft_wrap=True,
            )
            console.print(f"  settings: {escape(settings_text(p))}", highlight=False)
            seeds = f" over {p.runs} seeds" if p.runs is not None else ""
            console.print(
                f"  AUC {_pm(p.auc_mean, p.auc_std, '.4f')}, labels "
                f"{_pm(p.labels_mean, p.labels_std, '.1f')} per robot (mean ± std{seeds})",
                highlight=False,
            )
            auc_std, labels_std = rec.promised_std("auc"), rec.promised_std("labels")
            if (auc_std, labels_std) != (p.auc_std, p.labels_std):
                console.print(
                    f"  promised: AUC {_pm(p.auc_mean, auc_std, '.4f')}, labels "
                    f"{_pm(p.labels_mean, labels_std, '.1f')} (stds no smaller than those "
                    f"typical of the {count(len(rec.candidates), 'point')} here, by their "
                    "medians: a std from few seeds is itself uncertain)",
                    highlight=False,
                )
            if p.teacher_share is not None:
                console.print(
                    f"  its teacher busy {_share(p.teacher_share)} of the fleet's time",
                    highlight=False,
                )
            spread = seed_spread(p, budget)
            if spread:
                console.print(f"  {spread}", style="dim", highlight=False)
        console.print()


def _within_text(value: bool | None) -> str:
    return "n/a" if value is None else ("yes" if value else "[red]no[/]")


def print_reruns(console: Console, reruns: list[Rerun]) -> None:
    """Per rerun: the promise (the sweep's mean ± the promised std) beside the rerun's, the
    difference, and whether each lands within one promised std; then one line for all."""
    for r in reruns:
        p = r.plan.choice
        verdict = (
            f"[red]{escape(r.problem)}[/]"
            if r.problem
            else (
                "lands within one promised std"
                if r.lands
                else "[red]misses: not within one promised std[/]"
            )
        )
        console.print(
            f"[bold]rerun[/] of {escape(p.point)} on {escape(r.plan.study)}, "
            f"{count(len(r.plan.seeds), 'seed')} ({seed_range(r.plan.seeds)}): {verdict}",
            highlight=False,
            soft_wrap=True,
        )
        table = Table(box=box.SIMPLE_HEAD, pad_edge=False)
        promised = "promised" + ("" if p.runs is None else f" ({count(p.runs, 'seed')})")
        for name, justify in (
            ("", "left"),
            (promised, "right"),
            (f"rerun ({count(r.runs, 'seed')})", "right"),
            ("difference", "right"),
            ("within 1 std", "center"),
        ):
            table.add_column(name, justify=justify, no_wrap=True)  # type: ignore[arg-type]
        for measure, name, fmt, mean, got in (
            ("auc", "AUC", ".4f", p.auc_mean, r.auc),
            ("labels", "labels per robot", ".1f", p.labels_mean, r.labels),
        ):
            std = r.plan.promised_std(measure)
            table.add_row(
                name,
                _pm(mean, std, fmt),
                "n/a" if got is None else _pm(got[0], got[1], fmt),
                "n/a" if got is None else format(got[0] - mean, "+" + fmt),
                _within_text(r.within(measure)),
            )
        console.print(table)
    landed = [r for r in reruns if r.lands]
    if len(landed) == len(reruns):
        console.print(
            f"every rerun ({len(reruns)}) lands within one promised std of the AUC and labels "
            "promised",
            highlight=False,
        )
    else:
        missed = [r.plan.study for r in reruns if not r.lands]
        console.print(
            f"[red]{len(missed)} of the {len(reruns)} reruns do not land within one promised "
            f"std of the promise:[/] {escape(', '.join(missed))}",
            highlight=False,
            soft_wrap=True,
        )


# ------------------------------------------------------------------------------------------
# Drawing.
# ------------------------------------------------------------------------------------------


def plot_recommendations(
    recommendations: list[Recommendation],
    data: SweepData,
    budget: Budget,
    path: Path,
    title: str,
    reruns: list[Rerun] | None = None,
) -> None:
    """One panel per study: the candidates at mean labels and mean AUC (bars: std over seeds),
    the sweep's other points in grey, the front, the budget's line and the choice marked; with
    `reruns`, each rerun's mean ± std (labels and AUC) as a hollow diamond."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(3, len(recommendations))
    rows = math.ceil(len(recommendations) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.8 * rows), dpi=110, squeeze=False)
    colour = plt.get_cmap("tab10")(0)
    handles: dict[str, Any] = {}
    axis = budget.axis

    def x(p: SweepPoint) -> float:
        return float(p.effort(axis) or 0.0)

    for ax, rec in zip(axes.flat, recommendations, strict=False):
        ids = {id(p) for p in rec.candidates}
        others = [
            p
            for p in data.points
            if p.study == rec.study and id(p) not in ids and p.effort(axis) is not None
        ]
        candidates = [p for p in rec.candidates if p.effort(axis) is not None]
        shown = candidates + others
        if others:
            ax.scatter(
                [x(p) for p in others],
                [p.auc_mean for p in others],
                color="lightgrey",
                label="other points",
            )
        if candidates:
            ax.errorbar(
                [x(p) for p in candidates],
                [p.auc_mean for p in candidates],
                yerr=[p.auc_std or 0.0 for p in candidates],
                fmt="o",
                color=colour,
                alpha=0.8,
                label="all points" if rec.condition == ALL else rec.condition,
            )
        if len(rec.front) > 1:
            ax.plot(
                [x(p) for p in rec.front],
                [p.auc_mean for p in rec.front],
                "-",
                color=colour,
                label="Pareto front",
            )
        line = {"color": "tab:red", "linestyle": "--", "linewidth": 1, "label": "budget"}
        if budget.labels is not None:
            ax.axvline(budget.labels, **line)
        elif budget.teacher_share is not None:
            ax.axvline(budget.teacher_share, **line)
        else:
            ax.axhline(budget.auc, **line)
        if rec.choice is not None:
            c = rec.choice
            ax.scatter(
                [x(c)],
                [c.auc_mean],
                s=260,
                marker="*",
                color="gold",
                edgecolors="black",
                zorder=5,
                label="recommended",
            )
        rerun = next((r for r in reruns or [] if r.plan.study == rec.study), None)
        if (
            rerun is not None
            and rerun.auc is not None
            and rerun.labels is not None
            and axis == "labels"
        ):
            ax.errorbar(
                [rerun.labels[0]],
                [rerun.auc[0]],
                xerr=[rerun.labels[1]],
                yerr=[rerun.auc[1]],
                fmt="D",
                markersize=9,
                markerfacecolor="none",
                color="black",
                zorder=6,
                label="rerun (mean ± std)",
            )
        xs = [x(p) for p in shown] or [1.0]
        wide = axis == "labels" and max(xs) > 20 * max(min(xs), 1.0)
        if wide:
            ax.set_xscale("symlog", linthresh=10)
        chosen = f"recommended: {rec.choice.point}" if rec.choice else "none meets the budget"
        ax.set_title(f"{rec.study}\n{textwrap.fill(chosen, 52)}", fontsize="small")
        if axis == "labels":
            ax.set_xlabel("teacher's labels per robot (mean" + (", symlog)" if wide else ")"))
        else:
            ax.set_xlabel("share of the fleet's time its teacher was busy")
        ax.set_ylabel("AUC (mean ± std)")
        ax.grid(alpha=0.3)
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(label, handle)
    for ax in list(axes.flat)[len(recommendations) :]:
        ax.set_visible(False)
    ncol = min(len(handles), 2 * cols)
    legend_inches = 0.3 * math.ceil(len(handles) / ncol) + 0.1
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=ncol)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, legend_inches / (3.8 * rows), 1, 0.97))
    try:
        fig.savefig(path)
    finally:
        plt.close(fig)


# ------------------------------------------------------------------------------------------
# The command.
# ------------------------------------------------------------------------------------------


def _labels_budget(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be 0 or more, not {text}")
    return value


def _auc_budget(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, not {text}")
    return value


def _share_budget(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and 0 <= value <= 1):
        raise argparse.ArgumentTypeError(f"must be a share from 0 to 1, not {text}")
    return value


def _count(low: int, high: int | None = None) -> Any:
    """An argparse type: a whole number from `low` (to `high`)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
        if value < low or (high is not None and value > high):
            span = f"from {low}" if high is None else f"from {low} to {high}"
            raise argparse.ArgumentTypeError(f"must be {span}, not {text}")
        return value

    return parse


RERUN_FLAGS = ("seeds", "first_seed", "parallel", "rerun_out", "no_progress")
"""The flags that only mean something with --rerun."""


def add_recommend_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Recommend a setting for a budget from a finished sweep: per base study, the Pareto "
        "front of mean AUC against mean teacher labels per robot over the points of one "
        "condition (from the folder's sweep_summary.csv), and the point that does best within "
        "--labels N or reaches --auc X with the fewest labels (or, with --teacher-share S, the "
        "front against the share of the fleet's time a teacher of limited time was busy, and the "
        "best point within S), with its swept settings and its "
        "spread over seeds (results.csv). Draws the fronts with the choice marked. With "
        "--rerun, runs each study's choice again on fresh seeds and says whether its mean AUC "
        "and labels land within one promised std of the promise. Exit code 1 when some study "
        "has no point that meets the budget, 2 on bad input, 3 when a rerun does not land, 4 "
        "when a rerun's seeds failed, 130 when stopped. docs/recommend.md."
    )
    parser.add_argument(
        "folder",
        type=Path,
        metavar="SWEEP_OUT_FOLDER",
        help="a finished sweep's output folder (holding sweep_summary.csv)",
    )
    budget = parser.add_mutually_exclusive_group(required=True)
    budget.add_argument(
        "--labels",
        type=_labels_budget,
        metavar="N",
        help="budget of teacher labels per robot (mean over seeds): the highest mean AUC among "
        "the points using at most N",
    )
    budget.add_argument(
        "--auc",
        type=_auc_budget,
        metavar="X",
        help="AUC to reach (mean over seeds): the fewest mean labels among the points whose "
        "mean AUC is at least X",
    )
    budget.add_argument(
        "--teacher-share",
        type=_share_budget,
        metavar="S",
        help="share of the teacher's time (0 to 1; points with a teacher of limited time, "
        "[teacher] answer_actions): the highest mean AUC among the points whose teacher was "
        "busy at most S of the fleet's time",
    )
    parser.add_argument(
        "--study",
        metavar="ID",
        help="only this base study of the sweep (the study column; default: each in turn)",
    )
    parser.add_argument(
        "--condition",
        metavar="NAME",
        help=f"recommend over this condition's points (default: {DEFAULT_CONDITION} if the "
        f"sweep ran it, else every point; '{ALL}': every point)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        metavar="PNG",
        help=f"where to draw the fronts (default: {DEFAULT_PNG} in the sweep folder)",
    )
    rerun = parser.add_argument_group(
        "rerun on fresh seeds",
        "run each study's choice again, as the sweep ran it (its point's study: the base study "
        "with the sweep's and the point's settings), on seeds the sweep did not use, with "
        "`amps sweep`'s machinery; then the promise beside the rerun, and whether each lands",
    )
    rerun.add_argument(
        "--rerun",
        action="store_true",
        help="rerun each recommendation on fresh seeds: does its mean AUC and mean labels per "
        "robot lie within one promised std of the promised means? (The promised std: the "
        "point's own over its seeds, or, when larger, the points' typical one: the median of "
        "their AUC stds, and for labels the median of their stds relative to their means, "
        "times the point's mean.)",
    )
    rerun.add_argument(
        "--seeds",
        type=_count(1, 256),
        metavar="K",
        help=f"seeds of each rerun (default {DEFAULT_RERUN_SEEDS})",
    )
    rerun.add_argument(
        "--first-seed",
        type=_count(0),
        metavar="S",
        help="the reruns' first seed, then S+1, ... (default: one past the largest seed the "
        "sweep used, so none is the sweep's; seeds the sweep used are run again, with a warning)",
    )
    rerun.add_argument(
        "--parallel",
        type=_count(1),
        metavar="N",
        help="studies of a rerun run at the same time: it is one study of K robots where the "
        "sweep's point was a study of several robots, else a study per seed (default: the "
        "number of cores)",
    )
    rerun.add_argument(
        "--rerun-out",
        type=Path,
        metavar="DIR",
        help=f"the reruns' folder (default: {RERUN_FOLDER}/ in the sweep folder): a sweep file "
        "and an `amps sweep` output folder per study, and rerun.csv; finished seeds are kept, "
        "so the same command resumes",
    )
    rerun.add_argument(
        "--no-progress",
        action="store_true",
        help="show no progress bar (or line every 30 s when not on a terminal) while rerunning",
    )


def _rerun_settings(args: argparse.Namespace, data: SweepData) -> tuple[list[int], Path, int]:
    """--rerun's seeds, folder and parallelism; RecommendError for a rerun flag without it."""
    if not args.rerun:
        given = [f for f in RERUN_FLAGS if getattr(args, f, None) not in (None, False)]
        if given:
            raise RecommendError(f"--{given[0].replace('_', '-')} is for --rerun")
        return [], Path(), 0
    from amps.sweep import default_parallel

    seeds = fresh_seeds(data.used_seeds, args.seeds or DEFAULT_RERUN_SEEDS, args.first_seed)
    return seeds, args.rerun_out or data.folder / RERUN_FOLDER, args.parallel or default_parallel()


def _exit_code(recommendations: list[Recommendation], reruns: list[Rerun]) -> int:
    """130 stopped, else 4 a rerun's seeds failed, else 3 a rerun missed, else 1 a study has
    no choice, else 0."""
    if any(r.interrupted for r in reruns):
        return EXIT_INTERRUPTED
    if any(r.problem for r in reruns):
        return EXIT_RERUN_FAILED
    if any(not r.lands for r in reruns):
        return EXIT_MISSED
    if any(r.choice is None for r in recommendations):
        return EXIT_NO_CHOICE
    return 0


def recommend_main(args: argparse.Namespace) -> int:
    """`amps recommend`: 0 with a choice for every study (and, with --rerun, every rerun within
    one promised std of its promise), 1 when some study has none, 2 on bad input (one line on
    stderr), 3 when a rerun misses, 4 when a rerun's seeds failed, 130 when stopped."""
    out = stdout_console()
    err = Console(stderr=True)

    def error(message: str) -> int:
        err.print(f"[red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
        return EXIT_BAD_INPUT

    try:
        budget = Budget(labels=args.labels, auc=args.auc, teacher_share=args.teacher_share)
        data = read_sweep(args.folder)
        seeds, rerun_dir, parallel = _rerun_settings(args, data)
        recommendations = recommend(data, budget, args.study, args.condition)
        plans = [plan_rerun(data, r, seeds) for r in recommendations if r.choice and args.rerun]
    except RecommendError as exc:
        return error(str(exc))
    print_recommendations(out, recommendations, budget)
    if data.unmarked_late:
        out.print(
            f"[yellow]warning:[/] {escape(str(data.folder / RESULTS))} was written before it "
            "said which robots started late: their runs are in their points' spread over "
            "seeds. `amps sweep` on the same sweep file and folder writes it again (nothing is "
            "run again).",
            highlight=False,
            soft_wrap=True,
        )
    shown = {r.study for r in recommendations}
    skipped = [f"{study} · {point}" for study, point in data.skipped if study in shown]
    if skipped:
        out.print(
            f"left out (no mean AUC or labels): {escape(', '.join(skipped))}",
            style="dim",
            highlight=False,
        )
    reruns: list[Rerun] = []
    if plans:
        reused = sorted(set(seeds) & data.used_seeds)
        out.print(
            f"rerunning {count(len(plans), 'recommendation')} on "
            f"{count(len(seeds), 'seed')} ({seed_range(seeds)}), up to {parallel} studies at "
            f"a time, in {escape(str(rerun_dir))}",
            highlight=False,
            soft_wrap=True,
        )
        if len(seeds) < FEW_RERUN_SEEDS:
            out.print(
                f"[yellow]warning:[/] a verdict from {count(len(seeds), 'seed')} says little: "
                f"a mean over so few spreads far more than the promise's (--seeds "
                f"{DEFAULT_RERUN_SEEDS}, the default, weighs ten against the sweep's)",
                highlight=False,
                soft_wrap=True,
            )
        if reused:
            out.print(
                f"[yellow]warning:[/] the sweep used {count(len(reused), 'of these seed')} "
                f"({seed_range(reused)}): not fresh; its runs are repeated",
                highlight=False,
                soft_wrap=True,
            )
        for plan in plans:
            if plan.shares_model and plan.robots != len(seeds):
                out.print(
                    f"[yellow]warning:[/] {escape(plan.choice.point)} on {escape(plan.study)} "
                    f"shares one feedback model among its {plan.robots} robots "
                    f'(trainer.scope = "teacher"): a rerun of {len(seeds)} is another setting',
                    highlight=False,
                    soft_wrap=True,
                )
        try:
            for plan in plans:
                sweep_file = write_rerun_sweep(plan, rerun_dir)
                shape = (
                    f"one study of {count(len(seeds), 'robot')}"
                    if plan.robots > 1
                    else f"{len(seeds)} {'study' if len(seeds) == 1 else 'studies'} of one robot"
                )
                out.print(
                    f"{escape(plan.study)}: {escape(plan.choice.point)}, {shape} "
                    f"({escape(str(sweep_file))})",
                    highlight=False,
                    soft_wrap=True,
                )
                reruns.append(
                    run_rerun(
                        plan, sweep_file, rerun_dir / plan.study, parallel, not args.no_progress
                    )
                )
                if reruns[-1].interrupted:
                    break
        except RecommendError as exc:
            return error(str(exc))
        except OSError as exc:
            return error(f"cannot write the rerun in {rerun_dir}: {exc}")
        out.print()
        print_reruns(out, reruns)
        try:
            write_reruns_csv(rerun_dir / RERUN_CSV, reruns)
        except OSError as exc:
            return error(f"cannot write {rerun_dir / RERUN_CSV}: {exc.strerror}")
        out.print(f"wrote {escape(str(rerun_dir / RERUN_CSV))}", highlight=False)
    png = args.out or data.folder / DEFAULT_PNG
    try:
        plot_recommendations(
            recommendations, data, budget, png, f"{data.folder.name}: {budget.describe()}", reruns
        )
    except OSError as exc:
        return error(f"cannot write {png}: {exc.strerror}")
    out.print(f"wrote {escape(str(png))}", highlight=False)
    missed = [r.study for r in recommendations if r.choice is None]
    if missed:
        out.print(
            f"[red]no point meets the budget ({budget.describe()}) for:[/] "
            + escape(", ".join(missed)),
            highlight=False,
            soft_wrap=True,
        )
    if any(r.interrupted for r in reruns):
        out.print(
            "[yellow]interrupted: the reruns' finished seeds are kept; run the same command "
            "again to resume[/]",
            highlight=False,
        )
    return _exit_code(recommendations, reruns)
