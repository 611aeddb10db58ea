"""`amps recommend SWEEP_FOLDER`: the setting to run for a budget, from a finished sweep.

A sweep's `sweep_summary.csv` has one row per point: its swept settings, and the mean ± std over
its seeds of the area under the learning curve (AUC) and of the teacher's labels per robot. Per
base study (task), the points of one condition form an effort-vs-AUC plane; its Pareto front is
the points no other point beats (no more labels and no lower AUC, one of them strictly;
`amps.measures.pareto_front`, as `fronts.png` draws it). For a budget this picks one point:

- `--labels N`: the highest mean AUC among the points whose mean labels are at most N (a tie:
  the fewer labels);
- `--auc X`: the fewest mean labels among the points whose mean AUC is at least X (a tie: the
  higher AUC).

Either way the point chosen is on the front. It prints the front and the choice per study, with
the spread over seeds from `results.csv` when the folder has one, and draws the fronts with the
choice marked (`recommend.png` in the sweep folder, or `--out`). Exit code 0 with a choice for
every study, 1 when some study has no point that meets the budget (a one-line reason each), 2 on
bad input. docs/recommend.md has an example.

The top of this module is pure (reading, the front, the choice); printing and drawing follow.
"""

from __future__ import annotations

import argparse
import csv
import math
import textwrap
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


def _seed_values(path: Path) -> dict[tuple[str, str], list[tuple[float, float]]]:
    """(study, point) -> the (AUC, labels) of each robot run in results.csv; {} without one."""
    if not path.is_file():
        return {}
    _, rows = _read_csv(path)
    seeds: dict[tuple[str, str], list[tuple[float, float]]] = defaultdict(list)
    for n, row in enumerate(rows, start=2):
        where = f"{path}, line {n}"
        auc, labels = _number(row, "auc", where), _number(row, "labels", where)
        if auc is not None and labels is not None:
            seeds[(row.get("study", ""), row.get("point", ""))].append((auc, labels))
    return seeds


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
        c for c in header if c not in NOT_PARAMS and not c.endswith(("_mean", "_std", "_ratio"))
    ]
    seeds = _seed_values(folder / RESULTS)
    points: list[SweepPoint] = []
    skipped: list[tuple[str, str]] = []
    for n, row in enumerate(rows, start=2):
        where = f"{summary}, line {n}"
        auc, labels = _number(row, "auc_mean", where), _number(row, "labels_mean", where)
        if auc is None or labels is None:
            skipped.append((row["study"], row["point"]))
            continue
        runs = _number(row, "runs", where)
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
                seeds=tuple(seeds.get((row["study"], row["point"]), ())),
            )
        )
    return SweepData(
        folder=folder,
        points=points,
        skipped=skipped,
        studies=list(dict.fromkeys(r["study"] for r in rows)),
        conditions=list(dict.fromkeys(r["condition"] for r in rows)),
        param_columns=params,
    )


# ------------------------------------------------------------------------------------------
# The front and the choice.
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Budget:
    """At most `labels` mean labels per robot, or at least `auc` mean AUC: exactly one."""

    labels: float | None = None
    auc: float | None = None

    def __post_init__(self) -> None:
        if (self.labels is None) == (self.auc is None):
            raise RecommendError("give exactly one budget: --labels N or --auc X")

    def meets(self, point: SweepPoint) -> bool:
        return self.allows(point.auc_mean, point.labels_mean)

    def allows(self, auc: float, labels: float) -> bool:
        if self.labels is not None:
            return labels <= self.labels
        assert self.auc is not None
        return auc >= self.auc

    def describe(self) -> str:
        if self.labels is not None:
            return f"at most {_g(self.labels)} mean labels per robot"
        return f"mean AUC at least {_g(self.auc)}"


def _g(value: float | None) -> str:
    return "n/a" if value is None else f"{value:g}"


def front(points: list[SweepPoint]) -> list[SweepPoint]:
    """The points on the effort-vs-AUC Pareto front (no other point has labels no higher and AUC
    no lower, one of them strictly), by labels."""
    indices = pareto_front([(p.labels_mean, p.auc_mean) for p in points])
    return [points[i] for i in indices]


def choose(points: list[SweepPoint], budget: Budget) -> SweepPoint | None:
    """The point the budget recommends, None if none meets it: with --labels the highest AUC
    within the labels (a tie: fewer labels), with --auc the fewest labels reaching the AUC (a
    tie: higher AUC). Either is on the front; a full tie goes to the earlier row."""
    meeting = [p for p in points if budget.meets(p)]
    if not meeting:
        return None
    if budget.labels is not None:
        return min(meeting, key=lambda p: (-p.auc_mean, p.labels_mean))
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
                front=front(candidates),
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
    missing = sum(1 for a, n in point.seeds if not budget.allows(a, n))
    miss = (
        f"used more than {_g(budget.labels)} labels"
        if budget.labels is not None
        else f"had an AUC below {_g(budget.auc)}"
    )
    return (
        f"over its {len(point.seeds)} seeds: AUC {min(aucs):.4f} to {max(aucs):.4f}, labels "
        f"{min(labels):.0f} to {max(labels):.0f}; {missing} of the {len(point.seeds)} {miss}"
    )


def settings_text(point: SweepPoint) -> str:
    """'path = value, ...' of the point's swept settings, or its condition's defaults."""
    if not point.settings:
        return f"{point.condition} with the base study's settings (none swept)"
    return ", ".join(f"{k} = {v}" for k, v in point.settings.items())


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
        console.print(f"[bold]{escape(title)}[/]", highlight=False, soft_wrap=True)
        if rec.front:
            table = Table(box=box.SIMPLE_HEAD, pad_edge=False)
            table.add_column("", no_wrap=True)
            table.add_column("point", min_width=18, overflow="fold")
            table.add_column("runs", justify="right", no_wrap=True)
            table.add_column("AUC", justify="right", no_wrap=True)
            table.add_column("labels", justify="right", no_wrap=True)
            table.add_column("budget", justify="center", no_wrap=True)
            for p in rec.front:
                chosen = p is rec.choice
                table.add_row(
                    "▶" if chosen else "",
                    escape(p.point),
                    "" if p.runs is None else str(p.runs),
                    _pm(p.auc_mean, p.auc_std, ".4f"),
                    _pm(p.labels_mean, p.labels_std, ".1f"),
                    "meets" if budget.meets(p) else "-",
                    style="bold green" if chosen else None,
                )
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
            spread = seed_spread(p, budget)
            if spread:
                console.print(f"  {spread}", style="dim", highlight=False)
        console.print()


# ------------------------------------------------------------------------------------------
# Drawing.
# ------------------------------------------------------------------------------------------


def plot_recommendations(
    recommendations: list[Recommendation],
    data: SweepData,
    budget: Budget,
    path: Path,
    title: str,
) -> None:
    """One panel per study: the candidates at mean labels and mean AUC (bars: std over seeds),
    the sweep's other points in grey, the front, the budget's line and the choice marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(3, len(recommendations))
    rows = math.ceil(len(recommendations) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.8 * rows), dpi=110, squeeze=False)
    colour = plt.get_cmap("tab10")(0)
    handles: dict[str, Any] = {}
    for ax, rec in zip(axes.flat, recommendations, strict=False):
        ids = {id(p) for p in rec.candidates}
        others = [p for p in data.points if p.study == rec.study and id(p) not in ids]
        shown = rec.candidates + others
        if others:
            ax.scatter(
                [p.labels_mean for p in others],
                [p.auc_mean for p in others],
                color="lightgrey",
                label="other points",
            )
        if rec.candidates:
            ax.errorbar(
                [p.labels_mean for p in rec.candidates],
                [p.auc_mean for p in rec.candidates],
                yerr=[p.auc_std or 0.0 for p in rec.candidates],
                fmt="o",
                color=colour,
                alpha=0.8,
                label="all points" if rec.condition == ALL else rec.condition,
            )
        if len(rec.front) > 1:
            ax.plot(
                [p.labels_mean for p in rec.front],
                [p.auc_mean for p in rec.front],
                "-",
                color=colour,
                label="Pareto front",
            )
        if budget.labels is not None:
            ax.axvline(budget.labels, color="tab:red", linestyle="--", linewidth=1, label="budget")
        else:
            ax.axhline(budget.auc, color="tab:red", linestyle="--", linewidth=1, label="budget")
        if rec.choice is not None:
            c = rec.choice
            ax.scatter(
                [c.labels_mean],
                [c.auc_mean],
                s=260,
                marker="*",
                color="gold",
                edgecolors="black",
                zorder=5,
                label="recommended",
            )
        xs = [p.labels_mean for p in shown] or [1.0]
        wide = max(xs) > 20 * max(min(xs), 1.0)
        if wide:
            ax.set_xscale("symlog", linthresh=10)
        chosen = f"recommended: {rec.choice.point}" if rec.choice else "none meets the budget"
        ax.set_title(f"{rec.study}\n{textwrap.fill(chosen, 52)}", fontsize="small")
        ax.set_xlabel("teacher's labels per robot (mean" + (", symlog)" if wide else ")"))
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


def add_recommend_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Recommend a setting for a budget from a finished sweep: per base study, the Pareto "
        "front of mean AUC against mean teacher labels per robot over the points of one "
        "condition (from the folder's sweep_summary.csv), and the point that does best within "
        "--labels N or reaches --auc X with the fewest labels, with its swept settings and its "
        "spread over seeds (results.csv). Draws the fronts with the choice marked. Exit code 1 "
        "when some study has no point that meets the budget, 2 on bad input. docs/recommend.md."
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


def recommend_main(args: argparse.Namespace) -> int:
    """`amps recommend`: 0 with a choice for every study, 1 when some study has none, 2 on bad
    input (one line on stderr)."""
    out = stdout_console()
    err = Console(stderr=True)
    try:
        budget = Budget(labels=args.labels, auc=args.auc)
        data = read_sweep(args.folder)
        recommendations = recommend(data, budget, args.study, args.condition)
    except RecommendError as exc:
        err.print(f"[red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
        return 2
    print_recommendations(out, recommendations, budget)
    shown = {r.study for r in recommendations}
    skipped = [f"{study} · {point}" for study, point in data.skipped if study in shown]
    if skipped:
        out.print(
            f"left out (no mean AUC or labels): {escape(', '.join(skipped))}",
            style="dim",
            highlight=False,
        )
    png = args.out or data.folder / DEFAULT_PNG
    try:
        plot_recommendations(
            recommendations, data, budget, png, f"{data.folder.name}: {budget.describe()}"
        )
    except OSError as exc:
        err.print(
            f"[red]error:[/] cannot write {escape(str(png))}: {exc.strerror}", highlight=False
        )
        return 2
    out.print(f"wrote {escape(str(png))}", highlight=False)
    missed = [r.study for r in recommendations if r.choice is None]
    if missed:
        out.print(
            f"[red]no point meets the budget ({budget.describe()}) for:[/] "
            + escape(", ".join(missed)),
            highlight=False,
            soft_wrap=True,
        )
        return 1
    return 0
