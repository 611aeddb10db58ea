"""`amps report RUN_OR_SWEEP_FOLDER`: a study's report, computed from its recorded store.

Every number comes from the store(s) the recorder wrote (``store.sqlite``), never from a
process's memory; but for a teacher of limited time (``[teacher] answer_actions``), whose
fleet's clock the store does not hold: its measures are read from the run's ``fleet.csv`` and
``requests.csv`` (amps/results.py's `write_fleet`, from the in-process teacher's log).
A run folder holds one store; a sweep folder holds run folders, and the report
aggregates over the runs of the sweep's results (its results.csv), titled by the sweep (its
sweep.toml) and with the sweep's own figures. Written into the folder (or ``--out``):
``report.md``, ``report.html`` (one file: every figure embedded as a data URI),
``report.json`` (the headline numbers) and ``figures/`` (each figure as PNG and as PDF).

Every measure (normalised return, AUC, final return, agreement, episodes to the teacher's path,
labels, hazards, mean ± std, smoothing, the Pareto front) is computed by ``amps/measures.py``, as
for the results `amps run` writes (docs/measures.md), from the stored episode summaries and
teacher policies. The statistics across robots (bootstrap confidence intervals, the paired test
between conditions) are ``amps/stats.py``'s. Only the report's own numbers are computed here:
waits (request -> grant, or -> release when never granted), the teacher's time (grant ->
release), the feedback model's.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import csv
import html
import json
import math
import re
import sys
import tomllib
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from amps.measures import (
    SMOOTHING_STEPS,
    RobotMeasures,
    curve_band,
    labels_given,
    mean_std,
    mean_std_of_all,
    measure_episode,
    normalised_curve,
    pareto_front,
    smooth,
    smoothing_window,
    summarise_condition,
    summarise_robot,
)
from amps.stats import RESAMPLES, PairedTest, bootstrap_band, bootstrap_ci, paired_test
from amps.text import count, group_labels
from schemas.study import StudyFileError, parse_study
from services.recorder.store import STORE_NAME, Store, StoreError

MAX_TIMELINE_ROBOTS = 24
MAX_TIMELINE_RUNS = 4
CALIBRATION_BINS = 10


class ReportError(RuntimeError):
    """No report can be made; the message says why."""


# ------------------------------------------------------------------------------------------
# Loading
# ------------------------------------------------------------------------------------------


@dataclass
class RunData:
    """What a report needs of one recorded run, read from its store."""

    name: str
    path: Path
    study: str
    counts: dict[str, int]
    sessions: int
    episodes: list[dict[str, Any]]
    greedy: dict[tuple[str, int], list[int]]
    policies: dict[str, dict[str, Any]]
    labels: list[dict[str, Any]]
    queries: list[dict[str, Any]]
    requests: list[dict[str, Any]]
    reports: list[dict[str, Any]]
    predictions: dict[str, dict[str, Any]]
    teacher_status: list[dict[str, Any]]
    start: float
    end: float
    settings: dict[str, Any] = field(default_factory=dict)
    """The study's settings from ``study.json`` beside the store (flattened), to name groups."""
    distractor: list[dict[str, Any]] = field(default_factory=list)
    """The teacher's answers to the distractor task (a person at the console), once each."""
    acting: dict[tuple[str, int], list[int]] = field(default_factory=dict)
    """Each episode's acting policy (the rule the robot acts by on its own), where sent."""
    refused: list[dict[str, Any]] = field(default_factory=list)
    """Messages a service refused, counted by service and reason (the store's `refused`)."""
    seeds: dict[str, int] = field(default_factory=dict)
    """Each robot's seed, from ``study.json`` (none without it): pairs robots across runs."""
    label: str = ""
    """The run's name in figures and tables (its sweep point's folder, in a sweep)."""
    point: str | None = None
    """The name (label) of the sweep point the run is of, from its ``point.json``, if any."""
    base: str | None = None
    """The study the sweep point is of (its ``point.json``'s base: the task), if any."""
    teacher_kind: str | None = None
    """The study's teacher, from ``study.json``: "oracle", "human", or None if unknown."""
    teacher_name: str | None = None
    """The study's teacher's name, from ``study.json``."""
    description: str = ""
    """The study's description, from ``study.json``."""
    fleet: list[dict[str, Any]] = field(default_factory=list)
    """fleet.csv beside the store, one row per teacher of limited time (`[teacher]
    answer_actions`, docs/measures.md); none without it."""
    fleet_items: list[dict[str, Any]] = field(default_factory=list)
    """requests.csv beside fleet.csv: every request and plain query the teacher queued."""

    @property
    def oracles(self) -> set[str]:
        """The teachers of the run known to be oracles: those that served a teacher policy,
        and the study's teacher if study.json says it is an oracle."""
        names = {str(p.get("teacher")) for p in self.policies.values() if p.get("teacher")}
        if self.teacher_kind == "oracle" and self.teacher_name:
            names.add(self.teacher_name)
        return names


def find_stores(path: Path) -> list[Path]:
    """The store of a run folder (or the file itself), or every store below a sweep folder."""
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise ReportError(f"{path}: no such file or folder")
    if (path / STORE_NAME).is_file():
        return [path / STORE_NAME]
    stores = sorted(path.rglob(STORE_NAME))
    if not stores:
        raise ReportError(f"{path}: no study store ({STORE_NAME}) in it or below it")
    return stores


def load_run(path: Path, name: str) -> RunData:
    """Read one store; raises StoreError (one line) if it is not a whole study store."""
    study = read_study_json(path.parent / "study.json")
    settings = flatten_settings(study)
    fleet, fleet_items = read_fleet(path.parent)
    with Store.open_readonly(path) as store:
        meta = store.meta()
        episodes = store.rows("SELECT * FROM episodes ORDER BY robot, episode")
        greedy: dict[tuple[str, int], list[int]] = {}
        acting: dict[tuple[str, int], list[int]] = {}
        for row in store.rows(
            "SELECT robot, json_extract(payload, '$.episode') AS episode, "
            "json_extract(payload, '$.greedy_policy') AS greedy, "
            "json_extract(payload, '$.acting_policy') AS acting FROM messages "
            "WHERE seq IN (SELECT seq FROM episodes)"
        ):
            if row["greedy"] is not None:
                greedy[(row["robot"], int(row["episode"]))] = json.loads(row["greedy"])
            if row["acting"] is not None:
                acting[(row["robot"], int(row["episode"]))] = json.loads(row["acting"])
        policies = {}
        for row in store.rows("SELECT robot, payload FROM teacher_policies"):
            policies[row["robot"]] = json.loads(row["payload"])
        predictions = {}
        for row in store.rows(
            "SELECT robot, payload FROM messages WHERE seq IN (SELECT max(seq) FROM messages "
            "WHERE type = 'trainer.predictions' GROUP BY robot)"
        ):
            predictions[row["robot"]] = json.loads(row["payload"])
        span = store.rows(
            "SELECT min(received_at) AS start, max(received_at) AS end FROM messages "
            "WHERE type LIKE 'robot.%' OR type LIKE 'feedback.%' OR type LIKE 'attention.%'"
        )[0]
        sessions = store.rows("SELECT count(*) AS n FROM sessions")[0]["n"]
        return RunData(
            name=name,
            path=path,
            study=meta.get("study", "?"),
            counts=store.counts(),
            sessions=int(sessions),
            episodes=episodes,
            greedy=greedy,
            acting=acting,
            policies=policies,
            labels=store.rows("SELECT * FROM labels ORDER BY seq"),
            queries=store.rows("SELECT robot, received_at FROM queries ORDER BY seq"),
            requests=store.rows("SELECT * FROM requests ORDER BY requested_at"),
            reports=store.rows("SELECT * FROM model_reports ORDER BY seq"),
            predictions=predictions,
            teacher_status=store.payloads("teacher.status"),
            distractor=list(
                {a["answer_id"]: a for a in store.payloads("teacher.distractor")}.values()
            ),
            start=float(span["start"] or 0.0),
            end=float(span["end"] or 0.0),
            settings=settings,
            seeds=study_seeds(study),
            label=name,
            point=point_label(path.parent),
            base=point_base(path.parent),
            teacher_kind=(study.get("teacher") or {}).get("kind"),
            teacher_name=(study.get("teacher") or {}).get("name"),
            description=str((study.get("study") or {}).get("description") or ""),
            refused=store.rows(
                "SELECT json_extract(payload, '$.service') AS service, "
                "json_extract(payload, '$.reason') AS reason, count(*) AS n FROM messages "
                "WHERE type = 'error.rejected' GROUP BY service, reason ORDER BY n DESC"
            ),
            fleet=fleet,
            fleet_items=fleet_items,
        )


FLEET_FILE = "fleet.csv"
FLEET_ITEMS_FILE = "requests.csv"
FLEET_ITEM_NUMBERS = ("arrival", "decided", "wait", "answers", "ended")
"""requests.csv's numbers (`ended`, when the teacher was done with a granted item, is missing
from the files of runs made before it was written: their teacher's busy spans are not drawn)."""


def _csv_number(value: Any) -> float | None:
    return None if value in ("", None) else float(value)


def read_fleet(run_dir: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """A run's fleet.csv and requests.csv (a teacher of limited time: amps/results.py's
    `write_fleet`), their numbers as numbers; nothing without fleet.csv. ReportError (one
    line) if they cannot be read."""
    path = run_dir / FLEET_FILE
    if not path.is_file():
        return [], []
    fleet: list[dict[str, Any]] = []
    items: list[dict[str, Any]] = []
    try:
        with path.open(encoding="utf-8", newline="") as f:
            for row in csv.DictReader(f):
                fleet.append(
                    {
                        k: (v if k == "teacher" else _csv_number(v))
                        for k, v in row.items()
                        if k is not None
                    }
                )
        requests = run_dir / FLEET_ITEMS_FILE
        if requests.is_file():
            with requests.open(encoding="utf-8", newline="") as f:
                for row in csv.DictReader(f):
                    item: dict[str, Any] = {
                        k: row[k] for k in ("teacher", "robot", "kind", "outcome")
                    }
                    item.update({k: _csv_number(row.get(k)) for k in FLEET_ITEM_NUMBERS})
                    items.append(item)
    except (OSError, UnicodeDecodeError, csv.Error, ValueError, KeyError, TypeError) as exc:
        raise ReportError(
            f"{run_dir}: its {FLEET_FILE} or {FLEET_ITEMS_FILE} cannot be read "
            f"({type(exc).__name__}: {exc})"
        ) from None
    return fleet, items


IGNORED_SETTINGS = ("study.id", "study.seed", "study.description")


def read_study_json(path: Path) -> dict[str, Any]:
    """The resolved study the launcher wrote beside the store (``study.json``), or {}."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def study_settings(path: Path) -> dict[str, Any]:
    """The study file's fields as dotted paths (robot groups' counts and ids left out)."""
    return flatten_settings(read_study_json(path))


def flatten_settings(data: dict[str, Any]) -> dict[str, Any]:
    """A study's fields as dotted paths, each value as JSON (robot groups' counts and ids, and
    the study's id, seed and description, left out)."""
    flat: dict[str, Any] = {}

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        elif isinstance(value, list) and prefix == "robots":
            for group in value:
                if isinstance(group, dict):
                    for k, v in group.items():
                        if k not in ("count", "id", "condition", "episodes"):
                            walk(f"robots.{k}", v)
        else:
            flat[prefix] = json.dumps(value, sort_keys=True)

    walk("", data)
    return {k: v for k, v in flat.items() if k not in IGNORED_SETTINGS}


def study_seeds(data: dict[str, Any]) -> dict[str, int]:
    """Each robot's seed, as the launcher gave it (`StudySpec.robot_runs`); {} if the study
    does not read back."""
    if not data:
        return {}
    try:
        spec = parse_study(data, "study.json")
    except StudyFileError:
        return {}
    return {run.robot: run.seed for run in spec.robot_runs()}


def point_info(run_dir: Path) -> dict[str, Any]:
    """The ``point.json`` of the sweep point a run folder is of
    (``points/<point>/runs/<study>/<time>/``), or {}."""
    try:
        info = json.loads((point_folder(run_dir) / "point.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return info if isinstance(info, dict) else {}


def point_label(run_dir: Path) -> str | None:
    """The name of the sweep point a run folder is of (its ``point.json``'s label), or None."""
    info = point_info(run_dir)
    return str(info["label"]) if "label" in info else None


def point_base(run_dir: Path) -> str | None:
    """The study (base) of the sweep point a run folder is of, from its ``point.json``, or
    None."""
    base = point_info(run_dir).get("base")
    return str(base) if base else None


def point_folder(run_dir: Path) -> Path:
    """The sweep point's folder a run folder would be in (``points/<point>/runs/<study>/<t>``)."""
    return run_dir.parent.parent.parent


def differing_settings(runs: list[RunData]) -> dict[str, dict[str, Any]]:
    """Per run, the settings whose values differ between the runs (what tells groups apart)."""
    keys = sorted({k for run in runs for k in run.settings})
    differing = [k for k in keys if len({run.settings.get(k) for run in runs}) > 1]
    return {run.name: {k: run.settings.get(k, "-") for k in differing} for run in runs}


def group_names(runs: list[RunData]) -> dict[str, str]:
    """Per run, what tells it apart from the others (settings that differ), for group labels."""
    differing = differing_settings(runs)
    names = {}
    for run in runs:
        if differing[run.name]:
            names[run.name] = ", ".join(f"{k}={v}" for k, v in differing[run.name].items())
        elif len({r.study for r in runs}) > 1 and not any(r.settings for r in runs):
            names[run.name] = run.study
        else:
            names[run.name] = ""
    return names


@dataclass
class SweepInfo:
    """What a sweep folder (`amps sweep`'s output, amps/sweep.py) says of itself."""

    folder: Path
    id: str
    description: str
    reference: str | None
    """The condition (or point name) the sweep's ratios are taken against, if it names one."""
    run_dirs: set[Path] | None
    """The run folders of the sweep's results (results.csv's, or the points' done markers);
    None if the folder lists neither."""
    has_results: bool
    """Whether results.csv is there (the sweep figure is drawn from it)."""
    has_summary: bool
    """Whether sweep_summary.csv is there (the fronts are drawn from it)."""
    text: str = ""
    """The sweep file, as the folder keeps it."""


def read_sweep(folder: Path) -> SweepInfo | None:
    """The sweep a folder holds (its copy of the sweep file, ``sweep.toml``), or None if it is
    not a sweep's folder."""
    if not folder.is_dir() or not (folder / "sweep.toml").is_file():
        return None
    text = ""
    try:
        text = (folder / "sweep.toml").read_text(encoding="utf-8")
        meta = tomllib.loads(text).get("sweep")
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        meta = None
    meta = meta if isinstance(meta, dict) else {}
    reference = meta.get("reference")
    run_dirs: set[Path] | None = None
    results = folder / "results.csv"
    if results.is_file():
        with results.open(encoding="utf-8", newline="") as f:
            run_dirs = {(folder / row["run_dir"]).resolve() for row in csv.DictReader(f)}
    else:
        markers = sorted(folder.glob("points/*/done"))
        if markers:
            run_dirs = set()
            for marker in markers:
                with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
                    done = json.loads(marker.read_text(encoding="utf-8"))
                    run_dirs.add((folder / done["run_dir"]).resolve())
    return SweepInfo(
        folder=folder,
        id=str(meta.get("id") or folder.name),
        description=str(meta.get("description") or ""),
        reference=str(reference) if reference else None,
        run_dirs=run_dirs,
        has_results=results.is_file(),
        has_summary=(folder / "sweep_summary.csv").is_file(),
        text=text,
    )


def load_runs(path: Path, sweep: SweepInfo | None = None) -> tuple[list[RunData], list[Path]]:
    """The runs of every store under `path`; of a sweep, only those of its results (its
    results.csv, else its points' done markers). Also the stores left out."""
    stores = find_stores(path)
    left_out: list[Path] = []
    if sweep is not None and sweep.run_dirs:
        kept = [s for s in stores if s.parent.resolve() in sweep.run_dirs]
        if kept:
            left_out = [s for s in stores if s not in kept]
            stores = kept
    base = path if path.is_dir() else path.parent
    runs = []
    for store in stores:
        name = str(store.parent.relative_to(base)) if store.parent != base else base.name
        runs.append(load_run(store, name or base.name))
    # In a sweep, a run is named by its point's folder (unless two runs share one).
    points = [point_folder(run.path.parent).name if run.point else None for run in runs]
    for run, point in zip(runs, points, strict=True):
        if point is not None and points.count(point) == 1:
            run.label = point
    return runs, left_out


# ------------------------------------------------------------------------------------------
# Numbers
# ------------------------------------------------------------------------------------------


@dataclass
class RobotResult:
    """One robot's learning run: its measures (amps/measures.py) and what only the store has
    (attention requests granted, waits)."""

    run: str
    robot: str
    condition: str
    group: str
    returns: list[float]
    curve: list[float]
    """Normalised return per episode if every robot of the report has one, else raw return."""
    normalised: bool
    measures: RobotMeasures
    granted: int = 0
    waits: list[float] = field(default_factory=list)
    seed: int | None = None
    """The robot's seed (from study.json), which pairs it with robots of other conditions."""
    settings: dict[str, Any] = field(default_factory=dict)
    """The settings that tell its group apart from the others (see `differing_settings`)."""
    point: str | None = None
    """The name of the sweep point it ran in, if any."""
    has_policy: bool = True
    """Whether a teacher policy is stored for the robot (none when a person taught)."""
    task: str = ""
    """The task the robot learnt (its sweep point's study, else its study or env id), which
    gives it its panel in the figures; see `task_names`."""

    @property
    def auc(self) -> float | None:
        return self.measures.auc

    @property
    def final_return(self) -> float:
        return self.measures.final_return

    @property
    def labels(self) -> int:
        """Teacher labels the robot received (from its episode summaries)."""
        return self.measures.labels

    @property
    def hazards(self) -> int:
        return self.measures.hazards

    @property
    def agreement(self) -> float | None:
        return self.measures.final_agreement

    @property
    def performance(self) -> float:
        """AUC if every robot of the report is normalised, else mean raw return (the effort
        figure's y axis, labelled as such)."""
        auc = self.measures.auc
        return auc if self.normalised and auc is not None else self.measures.mean_return

    def value(self, measure: str) -> float | None:
        """A headline measure (`HEADLINE`) of the robot; None where it has none (no AUC
        without a teacher policy)."""
        if measure == "auc":
            return self.measures.auc
        return float(getattr(self.measures, measure))


def robot_results(runs: list[RunData]) -> list[RobotResult]:
    """Every robot of every run; curves normalised only if every robot's can be."""
    names = group_names(runs)
    differing = differing_settings(runs)
    tasks = task_names(runs)
    measured = []
    for run in runs:
        by_robot: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for ep in run.episodes:
            at = (ep["robot"], int(ep["episode"]))
            summary = dict(ep, greedy_policy=run.greedy.get(at), acting_policy=run.acting.get(at))
            by_robot[ep["robot"]].append(summary)
        labels: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for lab in run.labels:
            labels[lab["robot"]].append(lab)
        requests: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for req in run.requests:
            requests[req["robot"]].append(req)
        for robot, eps in sorted(by_robot.items()):
            eps.sort(key=lambda e: int(e["episode"]))
            policy = run.policies.get(robot)
            episodes = [measure_episode(e, policy) for e in eps]
            condition = str(eps[0]["condition"])
            m = summarise_robot(robot, condition, episodes, labels_given(labels.get(robot, [])))
            measured.append((run, robot, episodes, m, requests.get(robot, [])))
    everyone_normalised = all(m.auc is not None for _, _, _, m, _ in measured)
    rows_of: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for run, robot, _, m, _ in measured:
        rows_of[run.name].append({"robot": robot, "condition": m.condition})
    label_of = {name: group_labels(rows) for name, rows in rows_of.items()}
    results = []
    for run, robot, episodes, m, reqs in measured:
        returns = [e.return_ for e in episodes]
        curve = normalised_curve(episodes) if everyone_normalised else None
        label = label_of[run.name][robot]  # the condition, or two groups of it apart
        group = f"{label} ({names[run.name]})" if names[run.name] else label
        results.append(
            RobotResult(
                run=run.name,
                robot=robot,
                condition=m.condition,
                group=group,
                returns=returns,
                curve=returns if curve is None else curve,
                normalised=curve is not None,
                measures=m,
                granted=sum(r["granted_at"] is not None for r in reqs),
                waits=[w for w in (request_wait(r) for r in reqs) if w is not None],
                seed=run.seeds.get(robot),
                settings=differing[run.name],
                point=run.point,
                has_policy=robot in run.policies,
                task=tasks[run.name],
            )
        )
    return results


def _unquoted(value: Any) -> str:
    """A setting's value (JSON, as `flatten_settings` keeps it) as short text: strings bare."""
    text = str(value)
    if len(text) >= 2 and text.startswith('"') and text.endswith('"'):
        with contextlib.suppress(ValueError):
            return str(json.loads(text))
    return text


def task_names(runs: list[RunData]) -> dict[str, str]:
    """Per run, the task it is of: its sweep point's study (base), else its study's id, else
    its env id; with the env id added where one such name covers runs of several envs."""
    named = {}
    for run in runs:
        env = _unquoted(run.settings["env.id"]) if "env.id" in run.settings else ""
        study = run.base or (run.study if run.study not in ("", "?") else "")
        named[run.name] = (study or env, env)
    envs: dict[str, set[str]] = defaultdict(set)
    for name, env in named.values():
        envs[name].add(env)
    return {
        run: f"{name} ({env})" if len(envs[name]) > 1 and env and env != name else name
        for run, (name, env) in named.items()
    }


def request_wait(req: dict[str, Any]) -> float | None:
    """Seconds a robot waited: request -> grant, or -> release when never granted."""
    end = req["granted_at"] if req["granted_at"] is not None else req["released_at"]
    return None if end is None else max(0.0, float(end) - float(req["requested_at"]))


HEADLINE = [("auc", "AUC"), ("labels", "labels"), ("hazards", "hazards")]
HEADLINE += [("final_return", "final return")]
"""The measures given with a confidence interval and tested between conditions: (key, name)."""


def by_group(results: list[RobotResult]) -> dict[str, list[RobotResult]]:
    groups: dict[str, list[RobotResult]] = defaultdict(list)
    for r in results:
        groups[r.group].append(r)
    return dict(sorted(groups.items()))


def group_values(rs: list[RobotResult], measure: str) -> list[float] | None:
    """The measure over the robots, or None unless every robot has it."""
    values = [r.value(measure) for r in rs]
    return None if any(v is None for v in values) else [float(v) for v in values if v is not None]


def condition_rows(results: list[RobotResult]) -> list[dict[str, Any]]:
    """The headline numbers per condition: mean and std across robots (seeds), and for the
    `HEADLINE` measures the bootstrap 95% confidence interval of the mean (`<measure>_ci`;
    None for one robot, or where not every robot has the measure)."""
    rows = []
    for group, rs in by_group(results).items():
        c = summarise_condition([r.measures for r in rs])
        waits = [w for r in rs for w in r.waits]
        cis = {}
        for measure, _ in HEADLINE:
            values = group_values(rs, measure)
            cis[f"{measure}_ci"] = None if values is None else bootstrap_ci(values)
        rows.append(
            {
                "condition": group,
                "robots": c.robots,
                "runs": len({r.run for r in rs}),
                "episodes": int(c.episodes),
                "auc": c.auc,
                "mean_return": c.mean_return,
                "final_return": c.final_return,
                "final_normalised_return": c.final_normalised_return,
                "episodes_to_teacher_path": c.reached_text(),
                "labels": c.labels,
                "labels_given": mean_std_of_all([r.measures.labels_given for r in rs]),
                "queries": c.queries,
                "requests": c.attention_requests,
                "model_labels": c.model_labels,
                "hazards": c.hazards,
                "agreement": c.final_agreement,
                "acting_to_path": c.acting_reached_text(),
                "acting_agreement": c.final_acting_agreement,
                "median_wait_s": float(np.median(waits)) if waits else None,
                "robots_with_auc": sum(r.auc is not None for r in rs),
                **cis,
            }
        )
    return rows


@dataclass
class Comparison:
    """A condition (group) against its reference, robot by robot where they share a seed."""

    group: str
    reference: str
    seeds: list[int]
    """The seeds both have a robot of (the pairs)."""
    tests: dict[str, PairedTest | None]
    """Per `HEADLINE` measure, the paired test of group - reference; None where a robot of the
    pairs has no value (no AUC without a teacher policy)."""

    def numbers(self) -> dict[str, Any]:
        """For report.json."""
        return {
            "condition": self.group,
            "reference": self.reference,
            "seeds": self.seeds,
            "tests": {
                measure: None if t is None else {**asdict(t), "smallest_p": t.smallest_p}
                for measure, t in self.tests.items()
            },
        }


def reference_name(results: list[RobotResult], asked: str | None = None) -> str | None:
    """The condition the others are tested against: `asked` (a sweep's reference, a condition
    or a point name) if some robot has it, else `amps` if some robot ran it, else the first
    condition."""
    conditions = sorted({r.condition for r in results})
    if not conditions:
        return None
    if asked is not None and any(asked in (r.condition, r.point) for r in results):
        return asked
    return "amps" if "amps" in conditions else conditions[0]


def comparisons(
    results: list[RobotResult], reference: str | None
) -> tuple[list[Comparison], list[str]]:
    """Each group against its reference group, paired by seed; also, for each group that gets
    no test, why. A group's reference group is the reference condition's (or point's) group
    whose settings agree with it on those that tell the reference groups apart (one grid value
    against the same grid value), if there is exactly one; groups of the reference are not
    tested."""
    if reference is None:
        return [], []
    groups = by_group(results)
    refs = [g for g, rs in groups.items() if any(reference in (r.condition, r.point) for r in rs)]
    settings = {g: rs[0].settings for g, rs in groups.items()}
    varying = sorted(
        {k for g in refs for k in settings[g] if len({settings[o].get(k) for o in refs}) > 1}
    )
    out: list[Comparison] = []
    untested: list[str] = []
    for group, rs in groups.items():
        if group in refs:
            continue
        matching = [
            g for g in refs if all(settings[g].get(k) == settings[group].get(k) for k in varying)
        ]
        if len(matching) != 1:
            untested.append(f"{group}: no single reference group has its settings")
            continue
        (ref,) = matching
        mine, theirs = _by_seed(rs), _by_seed(groups[ref])
        seeds = sorted(set(mine) & set(theirs))
        if not seeds:
            untested.append(f"{group}: no robot shares a seed with one of {ref}")
            continue
        tests: dict[str, PairedTest | None] = {}
        for measure, _ in HEADLINE:
            x = group_values([mine[s] for s in seeds], measure)
            y = group_values([theirs[s] for s in seeds], measure)
            tests[measure] = None if x is None or y is None else paired_test(x, y)
        out.append(Comparison(group, ref, seeds, tests))
    return out, untested


def _by_seed(rs: list[RobotResult]) -> dict[int, RobotResult]:
    """The group's robots by seed, leaving out seeds two of its robots share (no one pair)."""
    seeds = [r.seed for r in rs]
    return {r.seed: r for r in rs if r.seed is not None and seeds.count(r.seed) == 1}


def union_length(intervals: list[tuple[float, float]]) -> float:
    """Total length covered by the intervals."""
    total, end = 0.0, -math.inf
    for lo, hi in sorted(intervals):
        if hi <= end:
            continue
        total += hi - max(lo, end)
        end = hi
    return total


def subtract(
    intervals: list[tuple[float, float]], cut: list[tuple[float, float]]
) -> list[tuple[float, float]]:
    """`intervals` with the parts covered by `cut` removed."""
    out = []
    for lo, hi in intervals:
        pieces = [(lo, hi)]
        for clo, chi in cut:
            pieces = [
                p for a, b in pieces for p in ((a, min(b, clo)), (max(a, chi), b)) if p[1] > p[0]
            ]
        out.extend(pieces)
    return out


def teacher_time(run: RunData) -> list[dict[str, Any]]:
    """Per teacher of a run: seconds attending (grant -> release), waited for (a request
    pending, not attending), free (the rest of the study's span), labels and grants, and
    whether it is an oracle (for which the times do not apply)."""
    teachers: set[str] = {lab["teacher"] for lab in run.labels if lab["teacher"]}
    teachers |= {r["teacher"] for r in run.requests if r["teacher"]}
    teachers |= {s["teacher"] for s in run.teacher_status if s.get("teacher")}
    span = max(0.0, run.end - run.start)
    scores: dict[str, Any] = {}
    for teacher in {a["teacher"] for a in run.distractor}:
        answers = [a for a in run.distractor if a["teacher"] == teacher]
        right = sum(1 for a in answers if a["correct"])
        on_task = sum(float(a["time_on_task_s"]) for a in answers)
        scores[teacher] = f"{right}/{len(answers)} right, {on_task:.0f} s on task"
    teachers |= set(scores)
    rows = []
    for teacher in sorted(teachers):
        mine = [r for r in run.requests if r["teacher"] == teacher]
        attending = [(float(r["granted_at"]), float(r["released_at"] or run.end)) for r in mine]
        waiting = [
            (float(r["requested_at"]), float(r["granted_at"] or r["released_at"] or run.end))
            for r in run.requests
            if r["teacher"] in (teacher, None)
        ]
        attend_s = union_length(attending)
        wait_s = union_length(subtract(waiting, attending))
        rows.append(
            {
                "run": run.name,
                "teacher": teacher,
                "span_s": span,
                "attending_s": attend_s,
                "waiting_s": wait_s,
                "free_s": max(0.0, span - attend_s - wait_s),
                "labels": sum(
                    1
                    for lab in run.labels
                    if lab["teacher"] == teacher and lab["label"] is not None
                ),
                "unanswered": sum(
                    1 for lab in run.labels if lab["teacher"] == teacher and lab["label"] is None
                ),
                "granted": len(mine),
                "distractor_score": scores.get(teacher),
                "oracle": teacher in run.oracles,
                "label": run.label,
            }
        )
    return rows


def calibration(runs: list[RunData]) -> dict[str, list[tuple[float, float]]]:
    """Per condition: (p, truth) over the teacher's relevant states and every action, from the
    last predictions of each robot's feedback model and the teacher policy's approvals."""
    conditions = {
        (run.name, ep["robot"]): str(ep["condition"]) for run in runs for ep in run.episodes
    }
    pairs: dict[str, list[tuple[float, float]]] = defaultdict(list)
    for run in runs:
        for robot, pred in run.predictions.items():
            policy = run.policies.get(robot)
            if policy is None:
                continue
            condition = conditions.get((run.name, robot), "?")
            for s in policy["relevant_states"]:
                approved = set(policy["approved"][s])
                for a, p in enumerate(pred["p"][s]):
                    pairs[condition].append((float(p), float(a in approved)))
    return pairs


@dataclass
class Fleet:
    """One teacher of limited time in one run (a fleet of robots sharing it): its fleet.csv
    row (amps/measures.py's `measure_fleet`), the items it queued (requests.csv) and its
    robots' results."""

    run: str
    label: str
    group: str
    """What the fleet is of: its sweep point's name, else the run's name."""
    task: str
    teacher: str
    measures: dict[str, Any]
    items: list[dict[str, Any]]
    robots: list[RobotResult]

    def value(self, name: str) -> float | None:
        """A fleet.csv measure; `auc_min` (its worst robot's AUC), `robot_labels` (the labels
        its robots received, summed) and `expired_share` (of its requests) computed here."""
        if name == "auc_min":
            aucs = [r.auc for r in self.robots]
            known = [a for a in aucs if a is not None]
            return min(known) if known and len(known) == len(aucs) else None
        if name == "robot_labels":
            return float(sum(r.labels for r in self.robots))
        if name == "expired_share":
            requests = self.measures.get("requests")
            expired = self.measures.get("expired")
            return None if not requests or expired is None else float(expired) / requests
        value = self.measures.get(name)
        return None if value is None else float(value)

    @property
    def waits(self) -> list[float]:
        """Actions of fleet time from each granted item's request to its grant."""
        return [
            float(i["wait"])
            for i in self.items
            if i["outcome"] == "granted" and i["wait"] is not None
        ]

    @property
    def expired(self) -> int:
        return sum(1 for i in self.items if i["outcome"] == "expired")

    @property
    def busy(self) -> list[tuple[float, float]] | None:
        """The teacher's busy spans (a granted item from its grant to its end), in fleet time;
        None when requests.csv does not say when each ended (written before it did)."""
        granted = [i for i in self.items if i["outcome"] == "granted"]
        if any(i["ended"] is None or i["decided"] is None for i in granted):
            return None
        return [(float(i["decided"]), float(i["ended"])) for i in granted]


def fleets_of(runs: list[RunData], results: list[RobotResult]) -> list[Fleet]:
    """Every teacher of limited time of the runs (their fleet.csv), with its robots: all of the
    run's if it is the run's one teacher, else those that queued an item to it."""
    fleets = []
    for run in runs:
        robots = [r for r in results if r.run == run.name]
        tasks = {r.task for r in robots}
        for row in run.fleet:
            teacher = str(row.get("teacher") or "")
            items = [i for i in run.fleet_items if i["teacher"] == teacher]
            mine = robots
            if len(run.fleet) > 1:
                asked = {i["robot"] for i in items}
                mine = [r for r in robots if r.robot in asked]
            fleets.append(
                Fleet(
                    run=run.name,
                    label=run.label,
                    group=run.point or run.label,
                    task=", ".join(sorted(tasks)),
                    teacher=teacher,
                    measures=row,
                    items=items,
                    robots=mine,
                )
            )
    return fleets


FLEET_MEASURES = [
    "robots",
    "auc_mean",
    "auc_min",
    "robot_labels",
    "teacher_actions",
    "fleet_actions",
    "idle_share",
    "wait_mean",
    "wait_median",
    "wait_max",
    "requests",
    "expired_share",
    "labels",
    "auc_per_label",
    "auc_per_kaction",
]
"""The fleet measures the report gives per group of fleets (mean and std over its fleets):
fleet.csv's (docs/measures.md, "A teacher's limited time"), and `auc_min`, `robot_labels` and
`expired_share` (`Fleet.value`)."""
FLEET_REFERENCE_MEASURES = ["robots", "auc_mean", "auc_min", "robot_labels"]
"""What the reference's runs (robots that shared no teacher: alone, say) have of them."""


def _run_values(rs: list[RobotResult]) -> dict[str, float | None]:
    """A run's robots (of no fleet) as one fleet would be measured: their number, mean and
    worst AUC, and labels summed."""
    aucs = [r.auc for r in rs]
    known = [a for a in aucs if a is not None]
    every = bool(known) and len(known) == len(aucs)
    return {
        "robots": float(len(rs)),
        "auc_mean": float(np.mean(known)) if every else None,
        "auc_min": min(known) if every else None,
        "robot_labels": float(sum(r.labels for r in rs)),
    }


def fleet_groups(
    fleets: list[Fleet], results: list[RobotResult], reference: str | None
) -> list[dict[str, Any]]:
    """Per group of fleets (a sweep point, else a run), over its fleets: each of
    `FLEET_MEASURES` as (mean, std), None where no fleet has it. First, when the report's
    reference condition (or point) has runs that share no teacher of limited time (the
    robots taught alone), those runs measured as fleets (`FLEET_REFERENCE_MEASURES`), as
    `reference`: the fleets' AUC and labels are put against them (`auc_ratio`,
    `labels_ratio`)."""
    fleet_runs = {f.run for f in fleets}
    by_run: dict[str, list[RobotResult]] = defaultdict(list)
    for r in results:
        if (
            r.run not in fleet_runs
            and reference is not None
            and reference in (r.condition, r.point)
        ):
            by_run[r.run].append(r)
    table: list[dict[str, Any]] = []
    if by_run:
        runs = [_run_values(rs) for rs in by_run.values()]
        entry: dict[str, Any] = {"group": reference, "fleets": len(runs), "reference": True}
        for name in FLEET_MEASURES:
            known = [float(x) for v in runs if (x := v.get(name)) is not None]
            entry[name] = mean_std(known) if known and name in FLEET_REFERENCE_MEASURES else None
        table.append(entry)
    for group, fs in _by_fleet_group(fleets).items():
        entry = {"group": group, "fleets": len(fs), "reference": False}
        for name in FLEET_MEASURES:
            known = [x for f in fs if (x := f.value(name)) is not None]
            entry[name] = mean_std(known) if known else None
        table.append(entry)
    ref = table[0] if table and table[0]["reference"] else None
    for entry in table:
        for name, ratio in (("auc_mean", "auc_ratio"), ("robot_labels", "labels_ratio")):
            mine, theirs = entry[name], None if ref is None else ref[name]
            entry[ratio] = (
                mine[0] / theirs[0]
                if mine is not None and theirs is not None and theirs[0] > 0
                else None
            )
    return table


def alone_pairs(
    fleets: list[Fleet], results: list[RobotResult], reference: str | None
) -> list[dict[str, Any]]:
    """Each robot of a fleet beside the robot of the reference condition (or point) with its
    task and seed that shared no teacher of limited time (itself taught alone, say): both
    AUCs and labels. None where no such robot ran, or it has no AUC."""
    if reference is None:
        return []
    fleet_runs = {f.run for f in fleets}
    alone: dict[tuple[str, int], list[RobotResult]] = defaultdict(list)
    for r in results:
        if r.run not in fleet_runs and r.seed is not None and reference in (r.condition, r.point):
            alone[(r.task, r.seed)].append(r)
    pairs = []
    for f in fleets:
        for r in f.robots:
            if r.seed is None or len(alone.get((r.task, r.seed), [])) != 1:
                continue
            (other,) = alone[(r.task, r.seed)]
            if r.auc is None or other.auc is None:
                continue
            pairs.append(
                {
                    "group": f.group,
                    "run": f.label,
                    "teacher": f.teacher,
                    "task": r.task,
                    "robot": r.robot,
                    "seed": r.seed,
                    "auc": r.auc,
                    "alone_auc": other.auc,
                    "ratio": r.auc / other.auc if other.auc > 0 else None,
                    "labels": r.labels,
                    "alone_labels": other.labels,
                }
            )
    return pairs


def fleet_numbers(f: Fleet) -> dict[str, Any]:
    """A fleet's numbers for report.json."""
    return {
        "run": f.run,
        "group": f.group,
        "task": f.task,
        "teacher": f.teacher,
        **{name: f.value(name) for name in FLEET_MEASURES},
        "granted": f.value("granted"),
        "expired": f.value("expired"),
    }


# ------------------------------------------------------------------------------------------
# Figures
# ------------------------------------------------------------------------------------------


PAPER_RC = {"pdf.fonttype": 42, "ps.fonttype": 42, "svg.fonttype": "none"}
"""Fonts embedded as TrueType in PDFs (no Type 3 fonts, which some publishers refuse), text
kept as text in SVGs."""


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _finish(fig: Any, path: Path, formats: Sequence[str] = ()) -> None:
    """Save the figure to `path` and beside it in each of `formats` ("pdf", "svg"), nothing
    cut off at its edges, and close it."""
    plt = _pyplot()
    with plt.rc_context(PAPER_RC):
        for target in [path, *(path.with_suffix(f".{fmt}") for fmt in formats)]:
            fig.savefig(target, bbox_inches="tight", pad_inches=0.05)
    plt.close(fig)


BAND_POINTS = 200
"""The learning curves' confidence band is computed at up to this many episodes along each curve
(evenly spaced, the first and the last among them): the curves are moving averages, so the band
drawn straight between those episodes shows what the band at every episode would."""
BAND_LABEL = "band: bootstrap 95% CI\nof the mean across robots"
"""The learning curves' legend entry for the band."""


def curve_ci(curves: Sequence[Sequence[float]]) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """A group's learning-curve band: (episodes, low, high), the bootstrap 95% confidence
    interval (amps/stats.py) of the mean across robots of their moving-average curves, the very
    curves whose mean is drawn (amps/measures.py's `curve_band`), at up to BAND_POINTS
    episodes. None for one robot, which gives no interval."""
    band = curve_band(curves)
    length = len(band.x)
    window = smoothing_window(length)
    smoothed = np.array([smooth(c, window) for c in band.raw])
    columns = np.unique(np.linspace(0, length - 1, min(length, BAND_POINTS)).round().astype(int))
    ci = bootstrap_band(smoothed[:, columns])
    if ci is None:
        return None
    return band.x[columns], ci[0], ci[1]


def by_task(results: Sequence[RobotResult]) -> dict[str, list[RobotResult]]:
    """The robots per task (`RobotResult.task`; "" when unknown), tasks in name order."""
    tasks: dict[str, list[RobotResult]] = defaultdict(list)
    for r in results:
        tasks[getattr(r, "task", "")].append(r)
    return dict(sorted(tasks.items()))


def short_labels(results: Sequence[RobotResult]) -> dict[str, str]:
    """Per group of the robots of one task, a short name for figures: its sweep point's name
    (else its condition), and the settings in which it differs from the task's other groups,
    those where its value is not the one most of them share, e.g. ``amps
    present_actions=100 away_actions=100`` (the settings that differ between tasks, such as
    the env, are left to the panel's title)."""
    groups = by_group(list(results))
    base = {
        g: str(getattr(rs[0], "point", None) or getattr(rs[0], "condition", None) or g)
        for g, rs in groups.items()
    }
    settings = {g: dict(getattr(rs[0], "settings", None) or {}) for g, rs in groups.items()}
    keys = sorted({k for values in settings.values() for k in values})
    values = {g: {k: settings[g].get(k, "-") for k in keys} for g in groups}
    differing = [k for k in keys if len({values[g][k] for g in groups}) > 1]
    common: dict[str, Any] = {}
    for k in differing:
        tally: dict[Any, int] = defaultdict(int)
        for g in groups:
            tally[values[g][k]] += 1
        ranked = sorted(tally.values(), reverse=True)
        if ranked[0] > ranked[1]:
            common[k] = max(tally, key=lambda v: tally[v])
    ends = [k.rsplit(".", 1)[-1] for k in differing]
    shown = {k: end if ends.count(end) == 1 else k for k, end in zip(differing, ends, strict=True)}

    def label(g: str, keys: list[str]) -> str:
        return " ".join([base[g], *(f"{shown[k]}={_unquoted(values[g][k])}" for k in keys)])

    labels = {g: label(g, [k for k in differing if values[g][k] != common.get(k)]) for g in groups}
    for g in groups:  # two groups named alike: every differing setting, else the whole group
        if list(labels.values()).count(labels[g]) > 1:
            labels[g] = label(g, differing)
    for g in groups:
        if list(labels.values()).count(labels[g]) > 1:
            labels[g] = g
    return labels


def plot_learning_curves(
    results: list[RobotResult], path: Path, formats: Sequence[str] = ()
) -> None:
    """Each condition's mean learning curve across its robots, with the bootstrap 95%
    confidence interval of that mean as a band (none for a condition of one robot): one panel
    per task (a sweep's studies), sharing the y axis, each curve named by `short_labels`."""
    from matplotlib.patches import Patch

    plt = _pyplot()
    tasks = by_task(results)
    panels = max(1, len(tasks))
    cols = min(panels, 3)
    rows = math.ceil(panels / cols)
    if panels == 1:
        fig, ax0 = plt.subplots(figsize=(9, 4.5), dpi=110)
        axes = [ax0]
    else:
        fig, grid = plt.subplots(
            rows,
            cols,
            figsize=(5.4 * cols, 3.6 * rows + 0.8),
            dpi=110,
            sharey=True,
            squeeze=False,
            layout="constrained",
        )
        axes = list(grid.flat)
        for ax in axes[panels:]:
            ax.set_visible(False)
    normalised = bool(results) and results[0].normalised
    colours: dict[str, str] = {}
    drawn: list[list[Any]] = []
    banded = False
    for ax, (task, rs_task) in zip(axes, tasks.items(), strict=False):
        names = short_labels(rs_task)
        drawn.append([])
        for group, rs in by_group(rs_task).items():
            curves = [r.curve for r in rs]
            band = curve_band(curves)
            colour = colours.setdefault(names[group], f"C{len(colours) % 10}")
            label = f"{names[group]} ({count(len(rs), 'robot')})"
            (line,) = ax.plot(band.x, band.mean, color=colour, label=label)
            drawn[-1].append(line)
            ci = curve_ci(curves)
            if ci is not None:
                x, lo, hi = ci
                ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
                banded = True
        if normalised:
            ax.axhline(1.0, color="grey", linestyle="--", linewidth=1, label="teacher's policy")
            ax.axhline(0.0, color="grey", linestyle=":", linewidth=1, label="random policy")
        ax.set_xlabel("episode")
        ax.grid(alpha=0.3)
        if panels > 1:
            ax.set_title(task or "?", fontsize="medium")
    handles, labels = axes[0].get_legend_handles_labels()
    if banded:
        handles.append(Patch(color="grey", alpha=0.25, linewidth=0))
        labels.append(BAND_LABEL)
    ylabel = "normalised return" if normalised else "return (raw: no teacher policy)"
    title = "learning curves: mean across robots (moving average)" + (
        "; band: bootstrap 95% CI of the mean" if banded else ""
    )
    if panels == 1:
        axes[0].set_ylabel(ylabel)
        axes[0].set_title(title)
        axes[0].legend(
            handles,
            labels,
            loc="upper left",
            bbox_to_anchor=(1.01, 1.0),
            fontsize="small",
            frameon=False,
        )
    else:
        for i, (ax, lines) in enumerate(zip(axes, drawn, strict=False)):
            if i % cols == 0:
                ax.set_ylabel(ylabel)
            ax.legend(
                handles=lines,
                loc="upper center",
                bbox_to_anchor=(0.5, -0.16),
                fontsize="small",
                frameon=False,
            )
        shared = [
            (h, t.replace("\n", " "))
            for h, t in zip(handles, labels, strict=True)
            if h not in drawn[0]
        ]
        fig.suptitle(title)
        if shared:
            fig.legend(
                [h for h, _ in shared],
                [t for _, t in shared],
                loc="outside lower center",
                ncols=len(shared),
                fontsize="small",
                frameon=False,
            )
    _finish(fig, path, formats)


LEARNING_CURVES_CAPTION = (
    "Each line is the mean across a condition's robots (seeds) of their learning curves, each "
    f"a trailing moving average over 1/{SMOOTHING_STEPS} of the episodes. The band is the "
    "bootstrap 95% confidence interval of that mean (percentile bootstrap over the robots, "
    f"{RESAMPLES:,} resamples, seeded, at up to {BAND_POINTS} episodes along the curve), not "
    "the spread of the robots: none for a condition of one robot, and with a handful of seeds "
    "narrower than it should be."
)


def plot_effort(
    results: list[RobotResult], front: list[int], path: Path, formats: Sequence[str] = ()
) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
    tasks = by_task(results)
    markers = "osD^v<>Pp*"
    for i, (task, rs_task) in enumerate(tasks.items()):
        names = short_labels(rs_task)
        for group, rs in by_group(rs_task).items():
            label = f"{task}: {names[group]}" if len(tasks) > 1 else names[group]
            ax.scatter(
                [r.labels for r in rs],
                [r.performance for r in rs],
                label=label,
                alpha=0.8,
                marker=markers[i % len(markers)],
            )
    if front:
        xs = [results[i].labels for i in front]
        ys = [results[i].performance for i in front]
        ax.step(xs, ys, where="post", color="black", linewidth=1, label="Pareto front")
        ax.scatter(xs, ys, facecolors="none", edgecolors="black", s=120, linewidths=1.2)
    ax.set_xlabel("teacher effort: teacher labels the robot received")
    ax.set_ylabel(
        "AUC (normalised return)"
        if results[0].normalised
        else "mean return (raw: no teacher policy, no AUC)"
    )
    ax.set_title("teacher effort against robot performance (one point per robot)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small", frameon=False)
    _finish(fig, path, formats)


def plot_timeline(run: RunData, path: Path, formats: Sequence[str] = ()) -> list[str]:
    """Per robot: labels (ticks: green good, red bad, grey none), requests' waits (orange)
    and attended spans (blue). Returns the robots drawn."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    plt = _pyplot()
    robots = sorted({ep["robot"] for ep in run.episodes} | {lab["robot"] for lab in run.labels})
    robots = robots[:MAX_TIMELINE_ROBOTS]
    fig, ax = plt.subplots(figsize=(10, 1.2 + 0.45 * max(1, len(robots))), dpi=110)
    t0 = run.start
    colours = {1: "tab:green", -1: "tab:red", None: "tab:grey"}
    for row, robot in enumerate(robots):
        for req in (r for r in run.requests if r["robot"] == robot):
            start = float(req["requested_at"]) - t0
            wait = request_wait(req)
            if wait:
                ax.broken_barh([(start, wait)], (row - 0.35, 0.7), color="tab:orange", alpha=0.6)
            if req["granted_at"] is not None:
                g = float(req["granted_at"]) - t0
                end = float(req["released_at"] or run.end) - t0
                ax.broken_barh([(g, end - g)], (row - 0.35, 0.7), color="tab:blue", alpha=0.6)
        for value, colour in colours.items():
            ts = [
                float(lab["received_at"]) - t0
                for lab in run.labels
                if lab["robot"] == robot and lab["label"] == value
            ]
            if ts:
                ax.scatter(ts, [row] * len(ts), marker="|", color=colour, s=60, linewidths=0.8)
    ax.set_yticks(range(len(robots)), robots)
    ax.set_ylim(-0.7, len(robots) - 0.3)
    ax.set_xlabel("seconds since the study's first robot message")
    ax.set_title(f"timeline of {run.label}", loc="left", fontsize="medium")

    def tick(colour: str, label: str) -> Line2D:
        return Line2D(
            [], [], color=colour, label=label, marker="|", linestyle="none", markersize=10,
            markeredgewidth=1.5,
        )  # fmt: skip

    handles = [
        tick("tab:green", "label +1"),
        tick("tab:red", "label −1"),
        tick("tab:grey", "no answer"),
        Patch(color="tab:orange", alpha=0.6, label="request waiting"),
        Patch(color="tab:blue", alpha=0.6, label="teacher attending"),
    ]
    ax.legend(
        handles=handles,
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
        fontsize="small",
        frameon=False,
    )
    ax.grid(axis="x", alpha=0.3)
    _finish(fig, path, formats)
    return robots


def plot_teacher_time(rows: list[dict[str, Any]], path: Path, formats: Sequence[str] = ()) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 1.4 + 0.5 * len(rows)), dpi=110)
    names = [f"{r['label']} / {r['teacher']}" for r in rows]
    left = np.zeros(len(rows))
    for part, colour in (
        ("attending_s", "tab:blue"),
        ("waiting_s", "tab:orange"),
        ("free_s", "tab:green"),
    ):
        share = np.array([r[part] / r["span_s"] if r["span_s"] else 0.0 for r in rows])
        ax.barh(names, share, left=left, color=colour, label=part.removesuffix("_s"))
        left += share
    ax.set_xlim(0, 1)
    ax.set_xlabel("share of the study's time")
    ax.set_title("how the teacher's time was spent", loc="left", fontsize="medium")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small", frameon=False)
    _finish(fig, path, formats)


def _by_fleet_group(fleets: list[Fleet]) -> dict[str, list[Fleet]]:
    groups: dict[str, list[Fleet]] = defaultdict(list)
    for f in fleets:
        groups[f.group].append(f)
    return groups


def plot_fleet_waits(fleets: list[Fleet], path: Path, formats: Sequence[str] = ()) -> bool:
    """The waits of the granted requests, per group of fleets (one outline each); False (and
    nothing drawn) when no request was granted."""
    groups = {g: [w for f in fs for w in f.waits] for g, fs in _by_fleet_group(fleets).items()}
    waits = [w for ws in groups.values() for w in ws]
    if not waits:
        return False
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    top = max(waits)
    bins = np.linspace(0.0, max(top, 1.0), min(40, int(top) + 2) if top >= 1 else 2)
    for group, ws in groups.items():
        expired = sum(f.expired for f in fleets if f.group == group)
        if ws:
            ax.hist(
                ws,
                bins=bins,
                histtype="step",
                linewidth=1.6,
                label=f"{group}: {len(ws)} granted, {expired} expired",
            )
    ax.set_xlabel("wait for the teacher: actions of fleet time from request to grant")
    ax.set_ylabel("granted requests and plain queries")
    ax.set_title("how long the robots waited for the teacher", loc="left", fontsize="medium")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small", frameon=False)
    _finish(fig, path, formats)
    return True


FLEET_CLOCK_BINS = 100
"""The fleet clock figure cuts each fleet's time into this many equal spans."""


def _overlaps(spans: list[tuple[float, float]], edges: np.ndarray) -> np.ndarray:
    """Per span between consecutive `edges`, the length of `spans` inside it, summed."""
    if not spans:
        return np.zeros(len(edges) - 1)
    starts, ends = (np.array(x, dtype=float)[:, None] for x in zip(*spans, strict=True))
    inside = np.minimum(ends, edges[None, 1:]) - np.maximum(starts, edges[None, :-1])
    return np.clip(inside, 0.0, None).sum(axis=0)


def fleet_clock(
    f: Fleet, bins: int = FLEET_CLOCK_BINS
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """The fleet's clock (0 to its latest robot's clock) cut into `bins` equal spans: their
    edges, the share of each the teacher was busy (None when requests.csv does not say when
    grants ended), and the items queued in each on average (an item is queued from when it was
    made until it was granted or expired)."""
    decided = [float(i["decided"]) for i in f.items if i["decided"] is not None]
    end = f.value("fleet_actions") or max(decided, default=0.0) or 1.0
    edges = np.linspace(0.0, end, bins + 1)
    width = edges[1:] - edges[:-1]
    busy = f.busy
    share = None if busy is None else _overlaps(busy, edges) / width
    queued = [
        (float(i["arrival"]), float(i["decided"]))
        for i in f.items
        if i["arrival"] is not None and i["decided"] is not None
    ]
    return edges, share, _overlaps(queued, edges) / width


def shown_fleets(fleets: list[Fleet]) -> list[Fleet]:
    """The fleets a figure of a few shows (MAX_TIMELINE_RUNS): the first of each group, then
    the next of each, and so on."""
    groups = list(_by_fleet_group(fleets).values())
    order = [fs[i] for i in range(max(map(len, groups), default=0)) for fs in groups if i < len(fs)]
    return order[:MAX_TIMELINE_RUNS]


def plot_fleet_clock(fleets: list[Fleet], path: Path, formats: Sequence[str] = ()) -> None:
    """Per fleet shown (`shown_fleets`): over the fleet's action clock, the share of each span
    of it the teacher was busy (filled; the rest idle), and the items in its queue on average
    (line)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    plt = _pyplot()
    shown = shown_fleets(fleets)
    fig, axes = plt.subplots(
        len(shown), 1, figsize=(10, height := 0.7 + 1.8 * len(shown)), dpi=110, squeeze=False
    )
    for ax, f in zip(axes[:, 0], shown, strict=True):
        edges, busy, queued = fleet_clock(f)
        if busy is not None:
            ax.stairs(busy, edges, fill=True, color="tab:blue", alpha=0.5)
        ax.set_xlim(edges[0], edges[-1])
        ax.set_ylim(0, 1.02)
        ax.set_ylabel("busy share", fontsize="small")
        idle = f.value("idle_share")
        share = "" if idle is None else f": busy {1 - idle:.0%} of {edges[-1]:,.0f} actions"
        ax.set_title(f"{f.label} / {f.teacher}{share}", loc="left", fontsize="small")
        twin = ax.twinx()
        twin.stairs(queued, edges, color="tab:orange", linewidth=1.4)
        twin.set_ylim(0, max(1.0, float(queued.max(initial=0.0))) * 1.1)
        twin.set_ylabel("queued (mean)", fontsize="small")
    axes[-1, 0].set_xlabel(f"fleet time (actions), in {FLEET_CLOCK_BINS} equal spans")
    handles = [
        Patch(color="tab:blue", alpha=0.5, label="teacher busy (share of the span)"),
        Patch(facecolor="white", edgecolor="grey", label="teacher idle"),
        Line2D([], [], color="tab:orange", label="items queued (mean over the span)"),
    ]
    fig.legend(handles=handles, loc="upper right", fontsize="small", frameon=False, ncol=3)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / height))  # the legend above the first title
    _finish(fig, path, formats)


def plot_fleet_robots(fleets: list[Fleet], path: Path, formats: Sequence[str] = ()) -> None:
    """Per fleet shown (`shown_fleets`), per robot: its requests granted and expired
    (bars) and its AUC (diamonds): whom the teacher served, and how each learnt."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    plt = _pyplot()
    shown = shown_fleets(fleets)
    cols = min(2, len(shown))
    rows = math.ceil(len(shown) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 3.4 * rows), dpi=110, squeeze=False)
    for ax, f in zip(axes.flat, shown, strict=False):
        robots = sorted({r.robot for r in f.robots} | {i["robot"] for i in f.items})
        granted = [
            sum(1 for i in f.items if i["robot"] == r and i["outcome"] == "granted") for r in robots
        ]
        expired = [
            sum(1 for i in f.items if i["robot"] == r and i["outcome"] == "expired") for r in robots
        ]
        x = np.arange(len(robots))
        ax.bar(x, granted, color="tab:blue", alpha=0.7)
        ax.bar(x, expired, bottom=granted, color="tab:grey", alpha=0.5)
        ax.set_xticks(x, robots, rotation=60, ha="right", fontsize="x-small")
        ax.set_ylabel("requests", fontsize="small")
        ax.set_title(f"{f.label} / {f.teacher}", loc="left", fontsize="small")
        auc = {r.robot: r.auc for r in f.robots}
        twin = ax.twinx()
        ys = [auc.get(r) for r in robots]
        twin.scatter(
            [xi for xi, y in zip(x, ys, strict=True) if y is not None],
            [y for y in ys if y is not None],
            marker="D",
            color="black",
            zorder=3,
        )
        twin.set_ylim(min([0.0, *(y for y in ys if y is not None)]), 1.05)
        twin.set_ylabel("AUC", fontsize="small")
    for ax in list(axes.flat)[len(shown) :]:
        ax.set_visible(False)
    handles = [
        Patch(color="tab:blue", alpha=0.7, label="granted"),
        Patch(color="tab:grey", alpha=0.5, label="expired"),
        Line2D([], [], marker="D", color="black", linestyle="none", label="robot's AUC"),
    ]
    fig.legend(handles=handles, loc="upper right", fontsize="small", frameon=False, ncol=3)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    _finish(fig, path, formats)


def plot_fleet_alone(pairs: list[dict[str, Any]], path: Path, formats: Sequence[str] = ()) -> None:
    """Per group of fleets, each robot's AUC in its fleet as a share of its AUC taught alone
    (one dot per robot, spread sideways): at 100% it kept all of it, above the dotted line 90%."""
    plt = _pyplot()
    groups: dict[str, list[float]] = defaultdict(list)
    for p in pairs:
        if p["ratio"] is not None:
            groups[p["group"]].append(100.0 * p["ratio"])
    fig, ax = plt.subplots(figsize=(max(5.0, 1.4 * len(groups) + 2.5), 4.5), dpi=110)
    spread = np.random.default_rng(0)  # the dots' sideways spread only, drawn the same each time
    for x, kept in enumerate(groups.values()):
        jitter = spread.uniform(-0.18, 0.18, len(kept))
        ax.scatter(x + jitter, kept, alpha=0.7, s=22)
        ax.plot([x - 0.3, x + 0.3], [np.mean(kept)] * 2, color="black", linewidth=1.5)
    ax.axhline(100.0, color="grey", linestyle="--", linewidth=1, label="as alone")
    ax.axhline(90.0, color="grey", linestyle=":", linewidth=1, label="90% of alone")
    ax.set_xticks(range(len(groups)), list(groups), rotation=20, ha="right", fontsize="small")
    ax.set_ylabel("AUC in the fleet, % of its AUC alone")
    ax.set_title(
        "each robot in its fleet against itself alone (bar: the mean)",
        loc="left",
        fontsize="medium",
    )
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="lower left", fontsize="small")
    _finish(fig, path, formats)


def plot_model(
    runs: list[RunData],
    pairs: dict[str, list[tuple[float, float]]],
    path: Path,
    formats: Sequence[str] = (),
) -> None:
    plt = _pyplot()
    fig, (ax, ax_c) = plt.subplots(1, 2, figsize=(11, 4.5), dpi=110)
    conditions = {
        (run.name, ep["robot"]): str(ep["condition"]) for run in runs for ep in run.episodes
    }
    colour_of: dict[str, Any] = {}
    for run in runs:
        by_robot: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for rep in run.reports:
            if rep["accuracy"] is not None:
                by_robot[rep["robot"]].append(rep)
        for robot, reps in by_robot.items():
            condition = conditions.get((run.name, robot), "?")
            kwargs: dict[str, Any] = {"alpha": 0.7}
            if condition in colour_of:
                kwargs["color"] = colour_of[condition]
            else:
                kwargs["label"] = condition
            (line,) = ax.plot(
                [r["labels_used"] for r in reps], [r["accuracy"] for r in reps], **kwargs
            )
            colour_of.setdefault(condition, line.get_color())
    ax.set_xlabel("labels the model was trained on")
    ax.set_ylabel("accuracy against the oracle")
    ax.set_title("feedback model accuracy")
    ax.grid(alpha=0.3)
    if colour_of:
        ax.legend(fontsize="small")
    edges = np.linspace(0, 1, CALIBRATION_BINS + 1)
    for condition, pts in sorted(pairs.items()):
        p = np.array([x for x, _ in pts])
        truth = np.array([y for _, y in pts])
        bins = np.clip(np.digitize(p, edges) - 1, 0, CALIBRATION_BINS - 1)
        xs, ys = [], []
        for b in range(CALIBRATION_BINS):
            inside = bins == b
            if inside.any():
                xs.append(float(p[inside].mean()))
                ys.append(float(truth[inside].mean()))
        ax_c.plot(xs, ys, marker="o", label=condition)
    ax_c.plot([0, 1], [0, 1], color="grey", linestyle="--", linewidth=1)
    ax_c.set_xlabel("predicted P(approved)")
    ax_c.set_ylabel("share the teacher approves")
    ax_c.set_title("calibration (last predictions)")
    ax_c.grid(alpha=0.3)
    if pairs:
        ax_c.legend(fontsize="small")
    fig.tight_layout()
    _finish(fig, path, formats)


# ------------------------------------------------------------------------------------------
# The document: blocks rendered to Markdown and HTML
# ------------------------------------------------------------------------------------------

Block = tuple[str, Any]
"""("h1"|"h2"|"p"|"pre"|"table"|"img", content); a table is (header, rows), an image (path, alt)
with its path relative to the report's folder. In a paragraph, **bold** and `code` are marked
up as in Markdown."""


def _fmt(value: Any, digits: int = 2) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, tuple):
        mean, std = value
        return f"{mean:.{digits}f} ± {std:.{digits}f}"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _fmt_ci(stats: tuple[float, float] | None, ci: tuple[float, float] | None, digits: int) -> str:
    """'0.865 [0.861, 0.869]': the mean and its confidence interval; the mean alone for one
    robot; n/a without a mean."""
    if stats is None:
        return "n/a"
    mean = f"{stats[0]:.{digits}f}"
    return mean if ci is None else f"{mean} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def _fmt_p(p: float) -> str:
    return "< 0.0001" if p < 1e-4 else f"{p:.4f}" if p < 0.01 else f"{p:.3f}"


DIGITS = {"auc": 3, "labels": 1, "hazards": 1, "final_return": 2}
"""Decimals of each headline measure in the tables."""


def to_markdown(blocks: list[Block]) -> str:
    out = []
    for kind, content in blocks:
        if kind == "h1":
            out.append(f"# {content}\n")
        elif kind == "h2":
            out.append(f"## {content}\n")
        elif kind == "p":
            out.append(f"{content}\n")
        elif kind == "pre":
            out.append(f"```\n{content.strip(chr(10))}\n```\n")
        elif kind == "img":
            src, alt = content
            out.append(f"![{alt}]({src})\n")
        elif kind == "table":
            header, rows = content
            lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            lines += ["| " + " | ".join(cells) + " |" for cells in rows]
            out.append("\n".join(lines) + "\n")
    return "\n".join(out)


def _inline(text: str) -> str:
    """A paragraph's text as HTML: escaped, with **bold** and `code` marked up."""
    escaped = html.escape(text)
    escaped = re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", escaped)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", escaped)


def data_uri(path: Path) -> str:
    """A figure as a data URI (base64), for a page that needs no other file."""
    kind = {".png": "image/png", ".svg": "image/svg+xml"}.get(path.suffix, "image/png")
    return f"data:{kind};base64,{base64.b64encode(path.read_bytes()).decode('ascii')}"


HTML_STYLE = (
    "body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;line-height:1.4}"
    "table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #ccc;padding:4px 8px;"
    "text-align:right;white-space:nowrap}td:first-child,th:first-child{text-align:left}"
    ".wide{overflow-x:auto}"
    "figure{margin:1em 0}img{max-width:100%;height:auto}figcaption{color:#555;font-size:90%}"
    "code{background:#f4f4f4;padding:0 2px}pre{background:#f4f4f4;padding:0.5em;overflow-x:auto}"
    "@media print{body{max-width:none;margin:0}figure,table{break-inside:avoid}}"
)


def to_html(blocks: list[Block], title: str, base: Path) -> str:
    """The page, one file that needs no other: every figure (a file under `base`) is embedded
    as a data URI."""
    body = []
    for kind, content in blocks:
        if kind in ("h1", "h2"):
            body.append(f"<{kind}>{html.escape(content)}</{kind}>")
        elif kind == "p":
            body.append(f"<p>{_inline(content)}</p>")
        elif kind == "pre":
            body.append(f"<pre>{html.escape(content.strip(chr(10)))}</pre>")
        elif kind == "img":
            src, alt = content
            body.append(
                f'<figure><img src="{data_uri(base / src)}" alt="{html.escape(alt)}">'
                f"<figcaption>{html.escape(alt)} (<code>{html.escape(src)}</code>, also as PDF)"
                "</figcaption></figure>"
            )
        elif kind == "table":
            header, rows = content
            head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
            cells = "".join(
                "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>"
                for row in rows
            )
            body.append(
                f"<div class='wide'><table><thead><tr>{head}</tr></thead><tbody>{cells}</tbody>"
                "</table></div>"
            )
    return (
        f"<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
        f"<meta name='viewport' content='width=device-width, initial-scale=1'>"
        f"<title>{html.escape(title)}</title><style>{HTML_STYLE}</style></head><body>\n"
        + "\n".join(body)
        + "\n</body></html>\n"
    )


@dataclass
class Report:
    """What `build_report` wrote, and its headline numbers."""

    out: Path
    files: list[Path]
    conditions: list[dict[str, Any]]
    robots: list[RobotResult]
    teachers: list[dict[str, Any]]
    title: str = ""
    comparisons: list[Comparison] = field(default_factory=list)
    reference: str | None = None


FIGURE_FORMATS = ("pdf",)
"""Each figure is written as PNG (embedded in report.html) and in these formats, for papers."""


class Figures:
    """The report's figures in ``figures/``: each as PNG and as PDF."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.folder = out / "figures"
        self.folder.mkdir(parents=True, exist_ok=True)
        self.files: list[Path] = []

    def path(self, name: str) -> Path:
        return self.folder / f"{name}.png"

    def added(self, name: str, alt: str) -> Block:
        """Note the figure `name` as drawn (PNG and `FIGURE_FORMATS`); its image block."""
        png = self.path(name)
        self.files += [png, *(png.with_suffix(f".{fmt}") for fmt in FIGURE_FORMATS)]
        return ("img", (f"figures/{png.name}", alt))


def headline_blocks(conditions: list[dict[str, Any]]) -> list[Block]:
    """The headline measures per condition, each with its confidence interval."""
    header = ["condition", "robots", *(f"{name} [95% CI]" for _, name in HEADLINE)]
    rows = [
        [
            row["condition"],
            str(row["robots"]),
            *(
                _fmt_ci(row[measure], row[f"{measure}_ci"], DIGITS[measure])
                for measure, _ in HEADLINE
            ),
        ]
        for row in conditions
    ]
    return [
        ("h2", "Headline numbers per condition"),
        (
            "p",
            "The mean across robots (seeds) and, in brackets, the bootstrap 95% confidence "
            "interval of the mean (percentile bootstrap, 10,000 resamples, seeded: the report "
            "repeats exactly; none for a single robot; with a handful of robots it is "
            "narrower than it should be). The measures of docs/measures.md. AUC: mean "
            "normalised return over the episodes (0 a random policy, 1 the teacher's), n/a "
            "unless a teacher policy is stored for every robot of the condition; labels: "
            "teacher labels the robot received; hazards: hazardous events (falls) per robot; "
            "final return: mean raw return of the last 10% of episodes.",
        ),
        ("table", (header, rows)),
    ]


def more_blocks(conditions: list[dict[str, Any]]) -> list[Block]:
    """The other measures per condition, mean ± std across robots."""
    header = ["condition", "episodes", "mean return", "to path", "queries", "requests"]
    header += ["agreement", "acting: path", "acting: agr.", "wall-clock wait (s)"]
    rows = [
        [
            row["condition"],
            str(row["episodes"]),
            _fmt(row["mean_return"]),
            row["episodes_to_teacher_path"],
            _fmt(row["queries"], 1),
            _fmt(row["requests"], 1),
            _fmt(row["agreement"]),
            row["acting_to_path"],
            _fmt(row["acting_agreement"]),
            _fmt(row["median_wait_s"]),
        ]
        for row in conditions
    ]
    return [
        ("h2", "More measures per condition"),
        (
            "p",
            "Mean ± std across robots. Mean return: raw return over all episodes; to path: "
            "median episode from which the greedy policy keeps to the teacher's path (robots "
            "that got there); queries: the robot's questions; requests: its attention "
            "requests; agreement: final share of states where the greedy action is one the "
            "teacher approves; acting: path and agreement of the rule the robot acts by on its "
            "own (AMPS and Active AMPS keep to approved actions); wait: median seconds from "
            "request to grant.",
        ),
        ("table", (header, rows)),
    ]


def test_blocks(
    results: list[RobotResult],
    reference: str | None,
    why: str,
    tested: list[Comparison],
    untested: list[str],
) -> list[Block]:
    """The paired tests of each condition against the reference, or why there are none."""
    blocks: list[Block] = [("h2", "Tests between conditions")]
    if reference is None or len(by_group(results)) < 2:
        blocks.append(("p", "One condition only: nothing to test."))
        return blocks
    blocks.append(
        (
            "p",
            f"Each condition against the reference, `{reference}` ({why}), robot by robot: a "
            "pair is a robot of each that ran with the same seed (a sweep gives every point "
            "the same seeds, so a pair shares its environment's and learner's random "
            "streams; a condition run over a grid is tested against the reference at the "
            "same grid values). Difference: mean over the pairs of condition − reference, "
            "with its bootstrap 95% confidence interval. p: two-sided paired sign-flip "
            "permutation test of the mean difference (under no difference, each pair's "
            "difference is as likely to have either sign; exact, over all 2^n sign patterns, "
            "up to 20 pairs, else over 100,000 random ones), not corrected for multiple "
            "comparisons. With n pairs no p can be below 2/2^n: 0.5 for 2 pairs, 0.0625 for "
            "5, 0.002 for 10.",
        )
    )
    if tested:
        header = ["condition", "reference", "measure", "pairs", "difference [95% CI]", "p"]
        rows = []
        for c in tested:
            for measure, name in HEADLINE:
                t = c.tests[measure]
                digits = DIGITS[measure]
                if t is None:
                    rows.append([c.group, c.reference, name, str(len(c.seeds)), "n/a", "n/a"])
                    continue
                diff = f"{t.mean_difference:+.{digits}f}"
                if t.ci is not None:
                    diff += f" [{t.ci[0]:+.{digits}f}, {t.ci[1]:+.{digits}f}]"
                p = _fmt_p(t.p) + ("" if t.exact else " (sampled)")
                rows.append([c.group, c.reference, name, str(t.pairs), diff, p])
        blocks.append(("table", (header, rows)))
    if untested:
        no_seed = any("shares a seed" in u for u in untested)
        blocks.append(
            (
                "p",
                "Not tested: "
                + "; ".join(untested)
                + (
                    ". In one study every robot has a seed of its own (the study's seed plus "
                    "its index), so robots of two conditions share seeds only across runs "
                    "seeded alike, as the points of a sweep are."
                    if no_seed
                    else "."
                ),
            )
        )
    return blocks


def policy_warning(results: list[RobotResult]) -> Block | None:
    """Said loudly when a robot has no AUC: which, and what is shown instead."""
    missing = [r for r in results if not r.has_policy]
    flat = [r for r in results if r.has_policy and r.auc is None]
    parts = []
    if missing:
        where = ", ".join(
            f"{sum(r.group == g for r in missing)} of {g}"
            for g in dict.fromkeys(r.group for r in missing)
        )
        everyone = len(missing) == len(results)
        parts.append(
            (
                "**No AUC: no teacher policy is stored for any robot** (a person or an "
                "outside program taught: there is no ground truth to measure against, "
                "docs/console.md)."
                if everyone
                else f"**No AUC for {len(missing)} of {count(len(results), 'robot')}: no "
                f"teacher policy is stored for them** ({where})."
            )
            + " A condition with such a robot has its AUC, agreement and episodes to the "
            "teacher's path shown as n/a, not replaced by another number; the learning curves "
            "and the effort figure show the raw return instead, and say so on their axes."
        )
    if flat:
        parts.append(
            f"**No AUC for {count(len(flat), 'robot')} whose teacher policy does no better than "
            "a random policy** (its expected return equals the random policy's): no normalised "
            "return to measure by."
        )
    return ("p", " ".join(parts)) if parts else None


def sweep_blocks(sweep: SweepInfo, figures: Figures) -> list[Block]:
    """The sweep's own figures, drawn by amps/sweep.py from its results.csv and
    sweep_summary.csv: AUC against labels per robot run, and each task's fronts."""
    from amps.sweep import plot_fronts, plot_sweep, read_summaries

    blocks: list[Block] = []
    if sweep.has_results:
        with (sweep.folder / "results.csv").open(encoding="utf-8", newline="") as f:
            rows: list[dict[str, Any]] = list(csv.DictReader(f))
        path = figures.path("sweep")
        title = f"{sweep.id}: AUC against labels"
        if all(plot_sweep(rows, p, title) for p in _with_formats(path)):
            blocks += [
                ("h2", "The sweep: AUC against labels"),
                figures.added("sweep", "AUC against labels, one dot per robot run"),
                (
                    "p",
                    "The sweep's own figure (as `amps sweep` draws sweep.png), from its "
                    "results.csv: each robot run at its labels and AUC, coloured by "
                    "condition, one marker per base study.",
                ),
            ]
    if sweep.has_summary:
        path = figures.path("fronts")
        table: list[dict[str, Any]] = list(read_summaries([sweep.folder / "sweep_summary.csv"]))
        title = f"{sweep.id}: AUC against labels, per point of the sweep"
        if all(plot_fronts(table, p, title) for p in _with_formats(path)):
            blocks += [
                ("h2", "The sweep's fronts"),
                figures.added("fronts", "AUC against labels per point"),
                (
                    "p",
                    "From the sweep's sweep_summary.csv: each point of the sweep at its mean "
                    "labels and mean AUC over its seeds (bars: std), one panel per base "
                    "study; the line joins each condition's Pareto front (no other point of "
                    "it has fewer labels and a higher AUC).",
                ),
            ]
    return blocks


def _with_formats(png: Path) -> list[Path]:
    return [png, *(png.with_suffix(f".{fmt}") for fmt in FIGURE_FORMATS)]


def teacher_blocks(teachers: list[dict[str, Any]], figures: Figures) -> list[Block]:
    """The teacher's time, for teachers whose time counts; for an oracle, its labels and
    grants, and why its time does not apply."""
    blocks: list[Block] = [("h2", "The teacher's time")]
    if not teachers:
        blocks.append(("p", "No teacher took part."))
        return blocks
    timed = [t for t in teachers if not t["oracle"]]
    oracles = [t for t in teachers if t["oracle"]]
    if timed:
        plot_teacher_time(timed, figures.path("teacher_time"), FIGURE_FORMATS)
        blocks.append(figures.added("teacher_time", "how the teacher's time was spent"))
        header = ["run / teacher", "span (s)", "attending (s)", "waited for (s)", "free (s)"]
        header += ["labels", "no answer", "requests granted", "distractor score"]
        rows = [
            [
                f"{t['label']} / {t['teacher']}",
                _fmt(t["span_s"], 1),
                _fmt(t["attending_s"], 1),
                _fmt(t["waiting_s"], 1),
                _fmt(t["free_s"], 1),
                str(t["labels"]),
                str(t["unanswered"]),
                str(t["granted"]),
                _fmt(t["distractor_score"]),
            ]
            for t in timed
        ]
        blocks.append(("table", (header, rows)))
        blocks.append(
            (
                "p",
                "Attending: time between a grant and its release; waited for: a robot's "
                "request pending while the teacher did not attend; free: the rest of the span "
                "from the first to the last robot message. The distractor score (problems "
                "answered right of all answered, and the time spent on them) is shown when a "
                "person taught at the console.",
            )
        )
    if oracles:
        totals: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
        for t in oracles:
            for key in ("labels", "unanswered", "granted"):
                totals[t["teacher"]][key] += int(t[key])
            totals[t["teacher"]]["runs"] += 1
        blocks.append(
            (
                "p",
                "An oracle's time is counted in the robots' actions, not the clock's: "
                "wall-clock time attending, waited for and free says nothing of it, and is "
                "not shown. Its effort is the labels it gave and the attention requests it "
                "granted:",
            )
        )
        header = ["oracle", "runs", "labels", "no answer", "requests granted"]
        rows = [
            [name, str(n["runs"]), str(n["labels"]), str(n["unanswered"]), str(n["granted"])]
            for name, n in sorted(totals.items())
        ]
        blocks.append(("table", (header, rows)))
    return blocks


def _fmt_ms(stats: tuple[float, float] | None, n: int, spec: str) -> str:
    """A group's mean over its fleets (± std when more than one), or – without one."""
    if stats is None:
        return "–"
    mean = format(stats[0], spec)
    return mean if n < 2 else f"{mean} ± {format(stats[1], spec)}"


def _times(ratio: float | None) -> str:
    return "" if ratio is None else f" ({ratio:.3g}×)"


def fleet_blocks(numbers: Numbers, figures: Figures) -> list[Block]:
    """A teacher's limited time (`[teacher] answer_actions`), for runs with a fleet.csv: per
    group of fleets the fleet's AUC, the teacher's busy and idle time, the waits, the requests
    expired and the return on the teacher's effort; each robot against itself taught alone
    where the reference ran so; the waits, the teacher's time over the fleet clock and whom it
    served, drawn. Nothing for runs without a fleet.csv."""
    fleets = numbers.fleets
    if not fleets:
        return []
    table = numbers.fleet_table
    ref = next((e for e in table if e["reference"]), None)
    blocks: list[Block] = [
        ("h2", "A teacher's limited time: many robots, one teacher"),
        (
            "p",
            f"{count(len(fleets), 'fleet')} (a teacher of limited time, `[teacher] "
            "answer_actions`, and the robots that shared it; from each run's fleet.csv and "
            "requests.csv): the oracle answered in the fleet's time, one robot at a time, each "
            "answer taking it `answer_actions` actions of the fleet's clock; its time is "
            "measured on that clock. Idle share: the share of the fleet's time the teacher "
            "was not answering, most of it once the robots had stopped asking (the fleet "
            "clock figure shows when)"
            ' (docs/measures.md, "A teacher\'s limited time").',
        ),
    ]
    header = ["point or run", "fleets", "robots", "fleet AUC" + (" (×ref)" if ref else "")]
    header += ["worst robot's AUC", "labels" + (" (×ref)" if ref else ""), "teacher busy"]
    header += ["idle share", "wait (mean)", "requests", "expired", "AUC per label"]
    header += ["AUC per 1,000 teacher actions"]
    rows = []
    for e in table:
        n = int(e["fleets"])
        name = f"{e['group']} (reference: no shared teacher)" if e["reference"] else e["group"]
        auc = _fmt_ms(e["auc_mean"], n, ".4f")
        labels = _fmt_ms(e["robot_labels"], n, ".0f")
        if ref is not None and not e["reference"]:
            auc += _times(e["auc_ratio"])
            labels += _times(e["labels_ratio"])
        share = e["idle_share"]
        expired = e["expired_share"]
        rows.append(
            [
                name,
                str(n),
                _fmt_ms(e["robots"], 1, ".0f"),
                auc,
                _fmt_ms(e["auc_min"], n, ".3f"),
                labels,
                _fmt_ms(e["teacher_actions"], n, ",.0f"),
                "–" if share is None else f"{share[0]:.1%}",
                _fmt_ms(e["wait_mean"], n, ".1f"),
                _fmt_ms(e["requests"], n, ",.0f"),
                "–" if expired is None else f"{expired[0]:.1%}",
                _fmt_ms(e["auc_per_label"], 1, ".3g"),
                _fmt_ms(e["auc_per_kaction"], 1, ".3g"),
            ]
        )
    blocks.append(("table", (header, rows)))
    blocks.append(
        (
            "p",
            "Per group (a sweep's point, else a run), mean ± std over its fleets: the fleet's "
            "AUC (its robots' mean) and its worst robot's; labels: those its robots received, "
            "summed; teacher busy: actions of fleet time the teacher spent serving (each "
            "granted request from grant to release, each plain query's answer); idle share: "
            "the rest of the fleet's time (its latest robot's clock); wait: actions from a "
            "granted item's request to its grant; expired: the share of the requests and "
            "plain queries never served; return on the teacher's effort: the fleet's AUC per "
            "label the teacher gave, and per 1,000 actions of its busy time (the means over "
            "the fleets)."
            + (
                f" ×ref: against the means of {ref['group']}'s runs, whose robots shared no "
                "teacher of limited time (measured as fleets of the same robots)."
                if ref
                else ""
            ),
        )
    )
    pairs = numbers.fleet_pairs
    if pairs:
        plot_fleet_alone(pairs, figures.path("fleet_alone"), FIGURE_FORMATS)
        blocks += [
            ("h2", "Each robot of a fleet against itself taught alone"),
            figures.added("fleet_alone", "each robot's AUC in its fleet as a share of alone"),
        ]
        by_group: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for p in pairs:
            by_group[p["group"]].append(p)
        rows = []
        for group, ps in by_group.items():
            ratios = [p["ratio"] for p in ps if p["ratio"] is not None]
            kept = sum(1 for r in ratios if r >= 0.9)
            worst = min(ps, key=lambda p: p["auc"])
            rows.append(
                [
                    group,
                    str(len(ps)),
                    f"{float(np.mean(ratios)):.1%}" if ratios else "–",
                    f"{min(ratios):.1%}" if ratios else "–",
                    f"{kept}/{len(ratios)}",
                    f"{worst['robot']} of {worst['run']}: {worst['auc']:.3f} "
                    f"(alone {worst['alone_auc']:.3f})",
                ]
            )
        header = ["point or run", "robots", "AUC kept (mean)", "lowest kept"]
        header += ["robots keeping ≥ 90%", "worst robot"]
        blocks.append(("table", (header, rows)))
        blocks.append(
            (
                "p",
                f"Each robot of a fleet beside the reference's ({numbers.reference}) robot with "
                "its task and seed, which shared no teacher: its AUC in the fleet over its AUC "
                "alone (the target: each robot keeps at least 90% of it).",
            )
        )
    if plot_fleet_waits(fleets, figures.path("fleet_waits"), FIGURE_FORMATS):
        blocks += [
            ("h2", "The robots' waits"),
            figures.added("fleet_waits", "histogram of the waits for the teacher"),
            (
                "p",
                "Each granted request's (and plain query's) wait, in actions of fleet time "
                "from the request to its grant, per group; the expired ones waited "
                "`expire_actions` each and are counted in the legend.",
            ),
        ]
    plot_fleet_clock(fleets, figures.path("fleet_clock"), FIGURE_FORMATS)
    shown = shown_fleets(fleets)
    more = ""
    if len(fleets) > len(shown):
        more = (
            f" {count(len(shown), 'fleet')} of {len(fleets)} only (the first of each group first)."
        )
    old = [f.label for f in shown if f.busy is None]
    blocks += [
        ("h2", "The teacher's time over the fleet's clock"),
        figures.added("fleet_clock", "the teacher busy and idle over the fleet clock"),
        (
            "p",
            f"The fleet's action clock cut into {FLEET_CLOCK_BINS} equal spans: the share of "
            "each the teacher was busy (filled: from a grant to its release; the rest idle), "
            "and the items in its queue, on average over the span (line)."
            + more
            + (
                f" No busy share for {', '.join(old)}: written before requests.csv had its "
                "`ended` column, it does not say when each grant ended."
                if old
                else ""
            ),
        ),
    ]
    plot_fleet_robots(fleets, figures.path("fleet_robots"), FIGURE_FORMATS)
    blocks += [
        ("h2", "Whom the teacher served"),
        figures.added("fleet_robots", "each robot's requests granted and expired, and its AUC"),
        (
            "p",
            "Per robot of a fleet: its requests and plain queries granted and expired (bars), "
            "and its AUC (diamonds)." + more,
        ),
    ]
    return blocks


def build_report(source: Path, out: Path | None = None) -> Report:
    """Read the store(s) under `source` and write the report into `out` (default: `source`,
    or its folder when `source` is a store file): its numbers computed first, then its
    figures drawn with the markup that shows them, then report.md, .html and .json written."""
    sweep = read_sweep(source)
    runs, left_out = load_runs(source, sweep)
    out = out or (source if source.is_dir() else source.parent)
    figures = Figures(out)
    numbers = compute(runs, sweep)
    with _pyplot().rc_context(PAPER_RC):
        title, blocks = intro_blocks(source, runs, left_out, sweep, numbers.results)
        blocks += results_blocks(numbers, figures, sweep)
        blocks += timeline_blocks(runs, figures)
        blocks += teacher_blocks(numbers.teachers, figures)
        blocks += fleet_blocks(numbers, figures)
        blocks += model_blocks(runs, figures)
        blocks += paper_figures_blocks(figures)
    return write_report(out, title, blocks, numbers, sweep, left_out, figures)


@dataclass
class Numbers:
    """What a report says, computed from its runs before anything is drawn or written."""

    results: list[RobotResult]
    conditions: list[dict[str, Any]]
    teachers: list[dict[str, Any]]
    asked: str | None
    """The reference condition the sweep names, if any."""
    reference: str | None
    """The condition the others are tested against."""
    why: str
    """Why it is the reference, in words."""
    tested: list[Comparison]
    untested: list[str]
    fleets: list[Fleet] = field(default_factory=list)
    """The teachers of limited time (runs with a fleet.csv), none in most studies."""
    fleet_table: list[dict[str, Any]] = field(default_factory=list)
    """`fleet_groups`: their measures per group of fleets, the reference's first if any."""
    fleet_pairs: list[dict[str, Any]] = field(default_factory=list)
    """`alone_pairs`: each robot of a fleet beside itself taught alone, where it was."""


def compute(runs: list[RunData], sweep: SweepInfo | None) -> Numbers:
    """Every robot's measures, each condition's, the teachers' time, and the tests of each
    condition against the reference."""
    results = robot_results(runs)
    asked = sweep.reference if sweep is not None else None
    reference = reference_name(results, asked)
    if reference is not None and reference == asked:
        why = "the sweep's reference"
    elif reference == "amps":
        why = "AMPS, the reference when it ran"
    else:
        why = "the first condition; no AMPS robot ran"
    tested, untested = comparisons(results, reference)
    fleets = fleets_of(runs, results)
    return Numbers(
        results,
        condition_rows(results),
        [row for run in runs for row in teacher_time(run)],
        asked,
        reference,
        why,
        tested,
        untested,
        fleets,
        fleet_groups(fleets, results, reference) if fleets else [],
        alone_pairs(fleets, results, reference) if fleets else [],
    )


def intro_blocks(
    source: Path,
    runs: list[RunData],
    left_out: list[Path],
    sweep: SweepInfo | None,
    results: list[RobotResult],
) -> tuple[str, list[Block]]:
    """The report's title, and what it is made from, with every warning about its data."""
    if sweep is not None:
        title = f"Sweep report: {sweep.id}"
        description = sweep.description
    else:
        title = f"Study report: {', '.join(sorted({run.study for run in runs}))}"
        description = "; ".join(sorted({run.description for run in runs if run.description}))
    blocks: list[Block] = [("h1", title)]
    if description:
        blocks.append(("p", description))
    total = sum(sum(run.counts.values()) for run in runs)
    if sweep is not None:
        blocks.append(
            (
                "p",
                f"From the {count(len(runs), 'run')} of the sweep's results (its results.csv) "
                f"below {source}: {total} stored messages. Every number here is read from "
                "the stores, but for the sweep's own two figures, drawn from its CSV files as "
                "`amps sweep` draws them. The sweep file (the folder's sweep.toml):",
            )
        )
        blocks.append(("pre", sweep.text))
    else:
        where = ", ".join(str(run.path) for run in runs[:5]) + (", ..." if len(runs) > 5 else "")
        blocks.append(
            (
                "p",
                f"From {count(len(runs), 'recorded run')}, {total} stored messages ({where}). "
                "Every number here is read from the store.",
            )
        )
    if left_out:
        blocks.append(
            (
                "p",
                f"**Left out: {count(len(left_out), 'store')} below the folder, not of the "
                "sweep's results** (an interrupted or failed run of a point, or a point of an "
                "earlier version of the sweep): "
                + ", ".join(str(p.parent.relative_to(source)) for p in left_out[:5])
                + (", ..." if len(left_out) > 5 else "")
                + ".",
            )
        )
    return title, blocks + data_warnings(runs, results)


def data_warnings(runs: list[RunData], results: list[RobotResult]) -> list[Block]:
    """What is missing from the numbers: refused messages, dropped step events, a restarted
    recorder, teacher policies that differ."""
    blocks: list[Block] = []
    refused = [(run.label, row) for run in runs for row in run.refused]
    if refused:
        n = sum(int(row["n"]) for _, row in refused)
        shown = "; ".join(
            f"{row['n']} by {row['service']} ({run}): {row['reason']}" for run, row in refused[:5]
        )
        more = f"; and {len(refused) - 5} other reasons" if len(refused) > 5 else ""
        blocks.append(
            (
                "p",
                f"**Warning: {n} message(s) were refused and are not in these numbers** "
                f"(the store's `refused` view): {shown}{more}.",
            )
        )
    steps_taken = sum(int(e["steps"]) for run in runs for e in run.episodes)
    steps_stored = sum(run.counts.get("robot.step", 0) for run in runs)
    if 0 < steps_stored < steps_taken:
        blocks.append(
            (
                "p",
                f"**Note: {steps_taken - steps_stored} of the robots' {steps_taken} step events "
                "are not in the store** (telemetry, sent without backpressure so that a slow "
                "receiver never holds a robot up, is dropped under load): the timeline is drawn "
                "from the rest; episodes, labels, queries and requests are not affected.",
            )
        )
    restarted = [run.label for run in runs if run.sessions > 1]
    if restarted:
        blocks.append(("p", f"The recorder was restarted during: {', '.join(restarted)}."))
    warning = policy_warning(results)
    if warning is not None:
        blocks.append(warning)
    return blocks


def results_blocks(numbers: Numbers, figures: Figures, sweep: SweepInfo | None) -> list[Block]:
    """The conditions' numbers and tests, the learning curves and effort against performance
    (drawn here), and a sweep's own figures."""
    results = numbers.results
    if not results:
        return [("p", "No episode was recorded: no learning curves.")]
    blocks = headline_blocks(numbers.conditions)
    blocks += test_blocks(results, numbers.reference, numbers.why, numbers.tested, numbers.untested)
    blocks += more_blocks(numbers.conditions)

    plot_learning_curves(results, figures.path("learning_curves"), FIGURE_FORMATS)
    blocks += [
        ("h2", "Learning curves"),
        figures.added("learning_curves", "learning curves"),
        ("p", LEARNING_CURVES_CAPTION),
    ]

    front = pareto_front([(float(r.labels), r.performance) for r in results])
    plot_effort(results, front, figures.path("effort_performance"), FIGURE_FORMATS)
    measure = "AUC" if results[0].normalised else "mean raw return"
    blocks += [
        ("h2", "Teacher effort against robot performance"),
        figures.added("effort_performance", "effort against performance"),
        (
            "p",
            f"On the Pareto front (no robot needed fewer labels for a higher {measure}): "
            + ", ".join(f"{results[i].robot} ({results[i].group})" for i in front)
            + ".",
        ),
    ]
    if sweep is not None:
        blocks += sweep_blocks(sweep, figures)
    return blocks


def timeline_blocks(runs: list[RunData], figures: Figures) -> list[Block]:
    """Each run's timeline of labels and requests (drawn here), the first runs only."""
    blocks: list[Block] = [("h2", "Timelines")]
    eventful = [run for run in runs if run.labels or run.requests]
    for run in eventful[:MAX_TIMELINE_RUNS]:
        name = "timeline" if len(runs) == 1 else f"timeline-{_slug(run.label)}"
        drawn = plot_timeline(run, figures.path(name), FIGURE_FORMATS)
        blocks.append(figures.added(name, f"timeline of {run.label}"))
        if len(drawn) == MAX_TIMELINE_ROBOTS:
            blocks.append(("p", f"(first {MAX_TIMELINE_ROBOTS} robots only)"))
    if len(eventful) > MAX_TIMELINE_RUNS:
        blocks.append(("p", f"Timelines of the first {MAX_TIMELINE_RUNS} runs only."))
    if len(eventful) < len(runs):
        quiet = [run.label for run in runs if not (run.labels or run.requests)]
        blocks.append(
            (
                "p",
                f"No timeline of {count(len(quiet), 'run')} with no label and no request "
                f"(nothing to draw): {', '.join(quiet[:5])}{', ...' if len(quiet) > 5 else ''}.",
            )
        )
    blocks.append(
        (
            "p",
            "Wall-clock time, as the store received the messages. A study run in process "
            "(`--engine inprocess`, a sweep's default) runs its robots one after another, and "
            "an oracle's time is the robots' actions, not the clock's.",
        )
    )
    return blocks


def model_blocks(runs: list[RunData], figures: Figures) -> list[Block]:
    """The feedback model's accuracy and calibration against the oracle (drawn here)."""
    blocks: list[Block] = [("h2", "The feedback model")]
    pairs = calibration(runs)
    has_reports = any(rep["accuracy"] is not None for run in runs for rep in run.reports)
    if not (has_reports or pairs):
        blocks.append(("p", "No feedback model report was recorded (no trainer, or no oracle)."))
        return blocks
    plot_model(runs, pairs, figures.path("model"), FIGURE_FORMATS)
    blocks.append(figures.added("model", "feedback model"))
    model_rows = model_table(runs, pairs)
    blocks.append(
        (
            "table",
            (
                ["condition", "robots", "accuracy", "Brier", "ECE", "confident share"],
                [
                    [
                        r["condition"],
                        str(r["robots"]),
                        _fmt(r["accuracy"], 3),
                        _fmt(r["brier"], 3),
                        _fmt(r["ece"], 3),
                        _fmt(r["confident_share"], 3),
                    ]
                    for r in model_rows
                ],
            ),
        )
    )
    blocks.append(
        (
            "p",
            "From each robot's last model report (trainer.report), against "
            "the oracle's ground truth; calibration from the last predictions.",
        )
    )
    return blocks


def paper_figures_blocks(figures: Figures) -> list[Block]:
    """Where the figures are, for a paper."""
    pngs = [f for f in figures.files if f.suffix == ".png"]
    return [
        ("h2", "Figures for a paper"),
        (
            "p",
            "Every figure of this report is in `figures/`, as PNG (the ones embedded in "
            "report.html, which needs no other file) and as PDF, with its fonts embedded as "
            "TrueType: " + ", ".join(f"`{p.stem}`" for p in pngs) + ". The numbers are in "
            "report.json.",
        ),
    ]


def write_report(
    out: Path,
    title: str,
    blocks: list[Block],
    numbers: Numbers,
    sweep: SweepInfo | None,
    left_out: list[Path],
    figures: Figures,
) -> Report:
    """Write report.md, report.html and report.json into `out`."""
    md = out / "report.md"
    md.write_text(to_markdown(blocks), encoding="utf-8")
    page = out / "report.html"
    page.write_text(to_html(blocks, title, out), encoding="utf-8")
    path = out / "report.json"
    fleet: dict[str, Any] = {}
    if numbers.fleets:  # a teacher of limited time: only then is the key there
        fleet["fleet"] = {
            "fleets": [fleet_numbers(f) for f in numbers.fleets],
            "groups": numbers.fleet_table,
            "alone": numbers.fleet_pairs,
        }
    path.write_text(
        json.dumps(
            {
                "title": title,
                "sweep": None
                if sweep is None
                else {"id": sweep.id, "description": sweep.description, "reference": numbers.asked},
                "conditions": numbers.conditions,
                "reference": numbers.reference,
                "comparisons": [c.numbers() for c in numbers.tested],
                "untested": numbers.untested,
                "robots": [robot_numbers(r) for r in numbers.results],
                "teachers": numbers.teachers,
                "left_out": [str(p) for p in left_out],
                **fleet,
            },
            indent=2,
        ),
        encoding="utf-8",
    )
    return Report(
        out,
        [md, page, path, *figures.files],
        numbers.conditions,
        numbers.results,
        numbers.teachers,
        title,
        numbers.tested,
        numbers.reference,
    )


def robot_numbers(r: RobotResult) -> dict[str, Any]:
    """A robot's numbers for report.json: its measures, its seed and its requests granted."""
    return {
        "run": r.run,
        "group": r.group,
        "seed": r.seed,
        "normalised": r.normalised,
        **asdict(r.measures),
        "granted": r.granted,
    }


def model_table(
    runs: list[RunData], pairs: dict[str, list[tuple[float, float]]]
) -> list[dict[str, Any]]:
    """Per condition: the last model report of each robot, averaged."""
    conditions = {
        (run.name, ep["robot"]): str(ep["condition"]) for run in runs for ep in run.episodes
    }
    last: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for run in runs:
        final: dict[str, dict[str, Any]] = {}
        for rep in run.reports:
            final[rep["robot"]] = rep
        for robot, rep in final.items():
            last[conditions.get((run.name, robot), "?")].append(rep)

    def avg(reps: list[dict[str, Any]], name: str) -> tuple[float, float] | None:
        values = [float(r[name]) for r in reps if r[name] is not None]
        return mean_std(values)

    return [
        {
            "condition": condition,
            "robots": len(reps),
            "accuracy": avg(reps, "accuracy"),
            "brier": avg(reps, "brier"),
            "ece": avg(reps, "ece"),
            "confident_share": avg(reps, "confident_share"),
        }
        for condition, reps in sorted(last.items())
    ]


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in text).strip("-") or "run"


# ------------------------------------------------------------------------------------------
# Command line
# ------------------------------------------------------------------------------------------


def add_report_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Write a study's (or a sweep's) report from its recorded store(s): report.md, "
        "report.html (one file, figures embedded), report.json and figures/ (PNG and PDF). "
        "Headline measures with bootstrap 95% confidence intervals, paired tests between "
        "conditions across seeds, learning curves, effort against performance, a sweep's own "
        "figures, timelines, the teacher's time (and, for a teacher of limited time, its "
        "fleet's measures), the feedback model."
    )
    parser.add_argument(
        "folder", type=Path, help=f"a run folder, a sweep folder of run folders, or a {STORE_NAME}"
    )
    parser.add_argument("--out", type=Path, help="where to write the report (default: FOLDER)")


def report_main(args: argparse.Namespace) -> int:
    """`amps report`: 0 on success, 2 with a one-line error when no report can be made."""
    try:
        report = build_report(args.folder, args.out)
    except (StoreError, ReportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"report: {report.out / 'report.md'}")
    print(f"        {report.out / 'report.html'}")
    return 0


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="amps report")
    add_report_arguments(parser)
    return parser


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = build_parser(argparse.ArgumentParser(prog=prog) if prog else None)
    return report_main(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
