"""A study's results: collected from the bus while it runs, then written to the run folder.

Files written:
- ``episodes.csv``: one row per robot and episode (return, normalised return, steps, hazards,
  labels, agreement with the teacher's policy, whether the greedy policy follows the teacher's
  path);
- ``labels.csv``: every label a teacher gave, once each (by label id);
- ``summary.csv``: one row per robot (final return, area under the learning curve, episodes to
  reach the teacher's path, labels, attention requests, ...);
- ``learning_curve.png``: return per episode, mean over each condition's robots, with a band.

Every number is computed by ``amps/measures.py`` (definitions: docs/measures.md); this module
collects the messages, lays the numbers out as rows and draws the plots.
"""

from __future__ import annotations

import csv
import threading
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from amps.measures import (
    COUNTS,
    FINAL_SHARE,
    EpisodeMeasures,
    RobotMeasures,
    agreement,
    area_under_curve,
    curve_band,
    episodes_to_path,
    mean_std,
    measure_episode,
    measure_fleet,
    normalised_return,
    on_path,
    smooth,
    summarise_condition,
    summarise_robot,
)
from amps.text import count, group_labels
from schemas.keys import segment
from schemas.messages import (
    EpisodeSummary,
    FeedbackLabel,
    Receipt,
    ReceiptRequest,
    RobotStatus,
    TakenLabels,
    TeacherPolicy,
)
from services.oracle.fleet import FleetRecord

__all__ = [
    "EPISODE_FIELDS",
    "FINAL_SHARE",
    "LABEL_FIELDS",
    "SUMMARY_FIELDS",
    "Collector",
    "agreement",
    "area_under_curve",
    "condition_table",
    "episode_rows",
    "episodes_to_path",
    "label_rows",
    "mean_std",
    "normalised_return",
    "on_path",
    "plot_learning_curves",
    "plot_normalised_curves",
    "smooth",
    "summary_row",
    "summary_rows",
    "write_csv",
]

EPISODE_FIELDS = [
    "robot",
    "condition",
    "episode",
    "return",
    "normalised_return",
    "steps",
    "total_steps",
    "hazards",
    "terminated",
    "queries",
    "labels_positive",
    "labels_negative",
    "model_labels",
    "attention_requests",
    "agreement",
    "on_teacher_path",
    "acting_agreement",
    "acting_on_path",
    "wall_time_s",
]
LABEL_FIELDS = ["robot", "teacher", "label_id", "query_id", "state", "action", "label", "sent_at"]
SUMMARY_FIELDS = [
    "robot",
    "condition",
    "episodes",
    "final_return",
    "mean_return",
    "episodes_to_teacher_path",
    "final_agreement",
    "labels",
    "queries",
    "hazards",
    "steps",
    "auc",
    "final_normalised_return",
    "attention_requests",
    "model_labels",
    "final_acting_agreement",
    "acting_episodes_to_path",
]

MEASURES_KEY = "_measures"
"""An episode row's unrounded measures (not written to the CSV), so that summary_rows computes
from the same numbers as `amps report` does; rows read back from episodes.csv do without."""


@dataclass
class Collector:
    """Everything the launcher hears of a study's robots and teachers."""

    episodes: dict[str, dict[int, EpisodeSummary]] = field(
        default_factory=lambda: defaultdict(dict)
    )
    labels: dict[str, FeedbackLabel] = field(default_factory=dict)
    status: dict[str, RobotStatus] = field(default_factory=dict)
    policies: dict[str, TeacherPolicy] = field(default_factory=dict)
    _answered: dict[str, str] = field(default_factory=dict)
    """Each answered query's label id."""
    _refused: set[tuple[str, str]] = field(default_factory=set)
    """(robot, label id) of the labels a robot refused: left out also when they arrive after
    the robot said so (a label reaches the robot and this collector by different links)."""
    _closed: set[tuple[str, str]] = field(default_factory=set)
    """(robot, query id) of the queries a robot, done, took no answer to: an answer to one that
    comes later is left out."""
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _given: int = 0
    """How many of `labels` carry a label (not a skip): kept as they change, since progress asks
    for it several times a second and a study can hold tens of thousands of labels."""

    def _keep(self, label: FeedbackLabel) -> None:
        self._drop(label.label_id)
        self.labels[label.label_id] = label
        self._given += label.label is not None

    def _drop(self, label_id: str) -> None:
        old = self.labels.pop(label_id, None)
        if old is not None:
            self._given -= old.label is not None

    def on_episode(self, msg: EpisodeSummary, _key: str) -> None:
        with self._lock:
            self.episodes[msg.robot][msg.episode] = msg

    def on_label(self, msg: FeedbackLabel, _key: str) -> None:
        """Each label once (by id), and one answer per query, as a robot takes them."""
        with self._lock:
            if (msg.robot, msg.label_id) in self._refused:
                return
            if msg.query_id is not None and (msg.robot, msg.query_id) in self._closed:
                return
            if msg.query_id is not None:
                if msg.query_id in self._answered:
                    return
                self._answered[msg.query_id] = msg.label_id
            if msg.label_id not in self.labels:
                self._keep(msg)

    def on_taken(self, msg: TakenLabels, key: str) -> None:
        """Answers a robot took that this collector lacked: each stands as its query's answer
        (in place of another this collector heard first)."""
        if segment(key, -3) != msg.robot:
            return
        with self._lock:
            for label in msg.labels:
                if label.robot != msg.robot:
                    continue
                if label.query_id is not None:
                    other = self._answered.get(label.query_id)
                    if other is not None and other != label.label_id:
                        self._drop(other)
                    self._answered[label.query_id] = label.label_id
                self._keep(label)

    def on_status(self, msg: RobotStatus, _key: str) -> None:
        with self._lock:
            self.status[msg.robot] = msg

    def episodes_done(self) -> int:
        with self._lock:
            return sum(len(e) for e in self.episodes.values())

    def labels_given(self) -> int:
        with self._lock:
            return self._given

    def receipt(self, request: ReceiptRequest, _key: str) -> Receipt:
        """Which of the robot's episode summaries have arrived here, and which of the answers
        it took have not; the labels it refused, and answers to the queries it took none to,
        are dropped from its results."""
        with self._lock:
            for label_id in request.labels_refused:
                label = self.labels.get(label_id)
                self._refused.add((request.robot, label_id))
                if label is not None and label.robot == request.robot:
                    self._drop(label_id)
            for query_id in request.queries_unanswered:
                self._closed.add((request.robot, query_id))
                held = self._answered.get(query_id)
                label = self.labels.get(held) if held is not None else None
                if label is not None and label.robot == request.robot:
                    self._drop(label.label_id)
            episodes = sorted(self.episodes.get(request.robot, ()))
            missing = [i for i in request.labels_taken if i not in self.labels]
        return Receipt(
            collector="launcher", robot=request.robot, episodes=episodes, labels_missing=missing
        )

    def robot_episodes(self, robot: str) -> list[EpisodeSummary]:
        with self._lock:
            return [self.episodes[robot][k] for k in sorted(self.episodes[robot])]


def _number(value: Any) -> float | None:
    """A CSV cell as a float: None for the empty cell of a measure that does not apply."""
    if value in ("", None):
        return None
    return float(value)


def _flag(value: Any) -> bool | None:
    """A CSV cell as a bool ("True"/"False" read back), None if empty."""
    if value in ("", None):
        return None
    if isinstance(value, str):
        return value.strip().lower() == "true"
    return bool(value)


def _cell(value: float | None, digits: int) -> float | str:
    return "" if value is None else round(value, digits)


def episode_rows(collector: Collector) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for robot in sorted(collector.episodes):
        policy = collector.policies.get(robot)
        for ep in collector.robot_episodes(robot):
            m = measure_episode(ep, policy)
            row = ep.model_dump(by_alias=True, include=set(EPISODE_FIELDS) | {"return_"})
            row["normalised_return"] = _cell(m.normalised_return, 4)
            row["agreement"] = _cell(m.agreement, 4)
            row["on_teacher_path"] = "" if m.on_teacher_path is None else m.on_teacher_path
            row["acting_agreement"] = _cell(m.acting_agreement, 4)
            row["acting_on_path"] = "" if m.acting_on_path is None else m.acting_on_path
            row[MEASURES_KEY] = m
            rows.append(row)
    return rows


def _episode_of_row(row: dict[str, Any]) -> EpisodeMeasures:
    """An episode row's measures: kept from episode_rows, or read from its cells."""
    kept = row.get(MEASURES_KEY)
    if isinstance(kept, EpisodeMeasures):
        return kept
    return EpisodeMeasures(
        episode=int(row.get("episode") or 0),
        return_=float(row["return"]),
        normalised_return=_number(row.get("normalised_return")),
        agreement=_number(row.get("agreement")),
        on_teacher_path=_flag(row.get("on_teacher_path")),
        acting_agreement=_number(row.get("acting_agreement")),
        acting_on_path=_flag(row.get("acting_on_path")),
        **{name: int(row.get(name) or 0) for name in COUNTS},
    )


def summary_row(m: RobotMeasures) -> dict[str, Any]:
    """A robot's measures as a row of summary.csv (rounded; blank where nothing to measure;
    episodes_to_teacher_path None: measured, but not on the path at the end)."""
    return {
        "robot": m.robot,
        "condition": m.condition,
        "episodes": m.episodes,
        "final_return": round(m.final_return, 3),
        "mean_return": round(m.mean_return, 3),
        "episodes_to_teacher_path": m.episodes_to_teacher_path if m.path_measured else "",
        "final_agreement": _cell(m.final_agreement, 4),
        "labels": m.labels,
        "queries": m.queries,
        "hazards": m.hazards,
        "steps": m.steps,
        "auc": _cell(m.auc, 4),
        "final_normalised_return": _cell(m.final_normalised_return, 4),
        "attention_requests": m.attention_requests,
        "model_labels": m.model_labels,
        "final_acting_agreement": _cell(m.final_acting_agreement, 4),
        "acting_episodes_to_path": ""
        if m.final_acting_agreement is None or m.acting_episodes_to_path is None
        else m.acting_episodes_to_path,
    }


def summary_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    by_robot: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        by_robot[row["robot"]].append(row)
    return [
        summary_row(
            summarise_robot(robot, str(eps[0]["condition"]), [_episode_of_row(r) for r in eps])
        )
        for robot, eps in by_robot.items()
    ]


def _robot_of_row(row: dict[str, Any]) -> RobotMeasures:
    """A summary row (as summary_row made it, or read back from summary.csv) as measures."""
    reached = row.get("episodes_to_teacher_path")

    def count(name: str) -> int:
        return int(row.get(name) or 0)

    return RobotMeasures(
        robot=str(row["robot"]),
        condition=str(row["condition"]),
        episodes=count("episodes"),
        final_return=float(row["final_return"]),
        mean_return=float(row.get("mean_return") or 0.0),
        auc=_number(row.get("auc")),
        final_normalised_return=_number(row.get("final_normalised_return")),
        episodes_to_teacher_path=_number_int(reached),
        # A blank cell read back from summary.csv: "never" where the greedy policy was measured.
        path_measured=reached != "" or _number(row.get("final_agreement")) is not None,
        final_agreement=_number(row.get("final_agreement")),
        labels=count("labels"),
        queries=count("queries"),
        hazards=count("hazards"),
        steps=count("steps"),
        attention_requests=count("attention_requests"),
        model_labels=count("model_labels"),
        final_acting_agreement=_number(row.get("final_acting_agreement")),
        acting_episodes_to_path=_number_int(row.get("acting_episodes_to_path")),
    )


def _number_int(value: Any) -> int | None:
    return None if value in ("", None) else int(value)


def write_csv(path: Path, fields: list[str], rows: list[dict[str, Any]]) -> None:
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


def label_rows(collector: Collector) -> list[dict[str, Any]]:
    labels = sorted(collector.labels.values(), key=lambda lab: lab.sent_at)
    return [lab.model_dump(include=set(LABEL_FIELDS)) for lab in labels]


def condition_table(summary: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per condition (and group, where a study has two of one condition: `group_labels`):
    robots, mean final return, area under the learning curve (mean and std across robots; None
    unless every robot has one), episodes to the teacher's path, final agreement (None unless
    every robot has one), and mean labels, attention requests, model labels and hazards per
    robot."""
    groups: dict[str, list[RobotMeasures]] = defaultdict(list)
    label = group_labels(summary)
    for row in summary:
        groups[label[str(row["robot"])]].append(_robot_of_row(row))
    table = []
    for condition, robots in groups.items():
        c = summarise_condition(robots)
        table.append(
            {
                "condition": condition,
                "robots": c.robots,
                "final_return": c.final_return[0],
                "episodes_to_teacher_path": c.reached_text(),
                "final_agreement": None if c.final_agreement is None else c.final_agreement[0],
                "acting_to_path": c.acting_reached_text(),
                "final_acting_agreement": None
                if c.final_acting_agreement is None
                else c.final_acting_agreement[0],
                "auc": None if c.auc is None else c.auc[0],
                "auc_std": None if c.auc is None else c.auc[1],
                "labels": c.labels[0],
                "attention_requests": c.attention_requests[0],
                "model_labels": c.model_labels[0],
                "hazards": c.hazards[0],
            }
        )
    return table


def plot_learning_curves(
    rows: list[dict[str, Any]], path: Path, title: str, reference: float | None = None
) -> None:
    """Left: return per episode, mean over each condition's robots, a band of ±1 std across
    robots. Right: hazardous events so far (cliff falls, pits), mean per robot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    hazards: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    label = group_labels(rows)
    for row in rows:
        group = label[str(row["robot"])]
        curves[group][row["robot"]].append(float(row["return"]))
        hazards[group][row["robot"]].append(float(row["hazards"]))
    fig, (ax, ax_h) = plt.subplots(
        1, 2, figsize=(11, 4.5), dpi=110, gridspec_kw={"width_ratios": [2, 1]}
    )
    for condition, robots in sorted(curves.items()):
        band = curve_band(list(robots.values()))
        (line,) = ax.plot(band.x, band.mean, label=f"{condition} ({count(len(robots), 'robot')})")
        ax.fill_between(
            band.x, band.mean - band.std, band.mean + band.std, color=line.get_color(), alpha=0.2
        )
        length = len(band.x)
        falls = np.array([h[:length] for h in hazards[condition].values()]).cumsum(axis=1)
        ax_h.plot(band.x, falls.mean(axis=0), color=line.get_color(), label=condition)
    if reference is not None:
        ax.axhline(reference, color="grey", linestyle="--", linewidth=1, label="teacher's policy")
    ax.set_xlabel("episode")
    ax.set_ylabel("return (moving average)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    ax_h.set_xlabel("episode")
    ax_h.set_ylabel("hazardous events so far (mean per robot)")
    ax_h.set_title("safety while learning")
    ax_h.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_normalised_curves(rows: list[dict[str, Any]], path: Path, title: str) -> bool:
    """Normalised return per episode, mean over each condition's robots with a ±1 std band;
    0 is a random policy, 1 the teacher's. Writes nothing (returns False) if no row has one."""
    curves: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    label = group_labels(rows)
    for row in rows:
        value = _episode_of_row(row).normalised_return
        if value is not None:
            curves[label[str(row["robot"])]][row["robot"]].append(value)
    if not curves:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    for condition, robots in sorted(curves.items()):
        band = curve_band(list(robots.values()))
        aucs = [area_under_curve(list(c)) for c in band.raw]
        auc = float(np.mean([a for a in aucs if a is not None]))
        (line,) = ax.plot(
            band.x, band.mean, label=f"{condition} (AUC {auc:.2f}, {count(len(robots), 'robot')})"
        )
        ax.fill_between(
            band.x, band.mean - band.std, band.mean + band.std, color=line.get_color(), alpha=0.2
        )
    ax.axhline(1.0, color="grey", linestyle="--", linewidth=1, label="teacher's policy (1)")
    ax.axhline(0.0, color="grey", linestyle=":", linewidth=1, label="random policy (0)")
    ax.set_xlabel("episode")
    ax.set_ylabel("normalised return (moving average)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


FLEET_FIELDS = [
    "teacher",
    "robots",
    "requests",
    "granted",
    "expired",
    "wait_mean",
    "wait_median",
    "wait_max",
    "teacher_actions",
    "fleet_actions",
    "idle_share",
    "labels",
    "auc_mean",
    "auc_per_label",
    "auc_per_kaction",
]
"""fleet.csv: one row per teacher of limited time (docs/measures.md, "A teacher's limited
time")."""
REQUEST_FIELDS = ["teacher", "robot", "kind", "arrival", "outcome", "decided", "wait", "answers"]
REQUEST_FIELDS += ["ended"]
"""requests.csv: every request and plain query the teacher queued, in the order made; `ended`,
the fleet time the teacher was done with a granted item (its busy time: decided to ended)."""


def fleet_rows(
    records: list[FleetRecord], summary: list[dict[str, Any]]
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """fleet.csv's and requests.csv's rows, the robots' AUCs from summary.csv's rows."""
    auc = {row["robot"]: _number(row.get("auc")) for row in summary}
    fleet: list[dict[str, Any]] = []
    requests: list[dict[str, Any]] = []
    for record in records:
        m = measure_fleet(
            record.items,
            record.teacher_actions,
            record.fleet_actions,
            [auc.get(robot) for robot in record.robots],
        )
        row: dict[str, Any] = {"teacher": record.teacher}
        for name in FLEET_FIELDS[1:]:
            value = getattr(m, name)
            row[name] = "" if value is None else round(value, 6)
        fleet.append(row)
        requests += [
            {
                "teacher": record.teacher,
                "robot": i.robot,
                "kind": i.kind,
                "arrival": i.arrival,
                "outcome": i.outcome,
                "decided": "" if i.decided is None else i.decided,
                "wait": "" if i.wait is None else i.wait,
                "answers": i.answers,
                "ended": "" if i.ended is None else i.ended,
            }
            for i in record.items
        ]
    return fleet, requests


def write_fleet(run_dir: Path, records: list[FleetRecord], summary: list[dict[str, Any]]) -> None:
    """fleet.csv and requests.csv, when a teacher's time was limited (else nothing)."""
    if not records:
        return
    fleet, requests = fleet_rows(records, summary)
    write_csv(run_dir / "fleet.csv", FLEET_FIELDS, fleet)
    write_csv(run_dir / "requests.csv", REQUEST_FIELDS, requests)


FLEET_SUMMARY_MEASURES = [
    "fleet_labels",
    "auc_mean",
    "auc_min",
    "wait_mean",
    "expired_share",
    "idle_share",
    "auc_per_label",
    "auc_per_kaction",
]
"""fleet_summary.csv's measures, each as mean and std over a point's fleets (its studies)."""


def fleet_summary(sweep_dir: Path) -> list[dict[str, Any]]:
    """Per sweep point, over its fleets (its run folders, one per base study and seeds = the
    fleet's robots): the fleet's labels (every robot's own,
    summed), its mean and worst AUC, and, where the teacher's time was limited, fleet.csv's
    measures (mean wait, share of requests expired, idle share, AUC per label and per 1,000
    actions of teacher time); each mean and std over the fleets. From results.csv and each
    run folder's fleet.csv."""
    with (sweep_dir / "results.csv").open(encoding="utf-8", newline="") as f:
        robots = list(csv.DictReader(f))
    runs: dict[str, dict[str, list[dict[str, str]]]] = defaultdict(dict)
    for row in robots:  # a point's fleets: its run folders, one per base study
        runs[row["point"]].setdefault(row["run_dir"], []).append(row)
    table: list[dict[str, Any]] = []
    for point, fleets in runs.items():
        values: dict[str, list[float]] = defaultdict(list)
        for run_dir, rows in fleets.items():
            aucs = [float(r["auc"]) for r in rows if r.get("auc")]
            values["fleet_labels"].append(sum(float(r["labels"] or 0) for r in rows))
            if aucs and len(aucs) == len(rows):
                values["auc_mean"].append(float(np.mean(aucs)))
                values["auc_min"].append(min(aucs))
            path = sweep_dir / run_dir / "fleet.csv"
            if path.exists():
                for fleet in _fleet_csv(path):
                    _add_fleet_values(fleet, values)
        entry: dict[str, Any] = {"point": point, "fleets": len(fleets)}
        for name in FLEET_SUMMARY_MEASURES:
            stats = mean_std(values[name]) if values[name] else None
            entry[f"{name}_mean"] = "" if stats is None else round(stats[0], 6)
            entry[f"{name}_std"] = "" if stats is None else round(stats[1], 6)
        table.append(entry)
    return table


SWEEP_FLEET_MEASURES = [
    "requests",
    "expired_share",
    "wait_mean",
    "teacher_actions",
    "idle_share",
    "auc_per_label",
    "auc_per_kaction",
]
"""The columns (each `fleet_<name>`) a sweep's sweep_summary.csv gains when some of its runs
had a teacher of limited time: per row (base study and point), the mean over its run folders'
fleet.csv rows (one per teacher; a point's run is one fleet), blank for a point without."""


def _fleet_csv(path: Path) -> list[dict[str, str]]:
    with path.open(encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


def _add_fleet_values(fleet: dict[str, str], values: dict[str, list[float]]) -> None:
    """One fleet.csv row's measures into `values`: its requests and the share of them that
    expired (where it had any), and each other measure of `SWEEP_FLEET_MEASURES` it has."""
    requests = float(fleet.get("requests") or 0)
    if requests:
        values["requests"].append(requests)
        values["expired_share"].append(float(fleet.get("expired") or 0) / requests)
    for name in SWEEP_FLEET_MEASURES[2:]:
        if fleet.get(name):
            values[name].append(float(fleet[name]))


def sweep_fleet_columns(
    sweep_dir: Path, rows: list[dict[str, Any]], table: list[dict[str, Any]]
) -> list[str]:
    """Add the fleet measures (`SWEEP_FLEET_MEASURES`) to each of sweep_summary.csv's entries
    (`table`, keyed by study and point) from the fleet.csv of its robots' run folders
    (`rows`, results.csv's); the columns added, none (and `table` as it was) when no run folder
    of the sweep has a fleet.csv."""
    folders: dict[tuple[str, str], set[str]] = defaultdict(set)
    for row in rows:
        folders[(str(row["study"]), str(row["point"]))].add(str(row["run_dir"]))
    fleets: dict[str, list[dict[str, str]]] = {}
    for run_dirs in folders.values():
        for run_dir in run_dirs:
            path = sweep_dir / run_dir / "fleet.csv"
            if path.is_file():
                fleets[run_dir] = _fleet_csv(path)
    if not fleets:
        return []
    for entry in table:
        values: dict[str, list[float]] = defaultdict(list)
        for run_dir in sorted(folders.get((str(entry["study"]), str(entry["point"])), set())):
            for fleet in fleets.get(run_dir, []):
                _add_fleet_values(fleet, values)
        for name in SWEEP_FLEET_MEASURES:
            entry[f"fleet_{name}"] = round(float(np.mean(values[name])), 6) if values[name] else ""
    return [f"fleet_{name}" for name in SWEEP_FLEET_MEASURES]


def fleet_summary_fields() -> list[str]:
    fields = ["point", "fleets"]
    for name in FLEET_SUMMARY_MEASURES:
        fields += [f"{name}_mean", f"{name}_std"]
    return fields


def write_fleet_summary(sweep_dir: Path) -> Path:
    """fleet_summary.csv in the sweep's folder (`python -m amps.results fleet SWEEP_DIR`, and
    `amps sweep` when some of its runs had a teacher of limited time); OSError if results.csv
    cannot be read, ValueError or KeyError if it is not a sweep's."""
    table = fleet_summary(sweep_dir)
    path = sweep_dir / "fleet_summary.csv"
    write_csv(path, fleet_summary_fields(), table)
    return path


def fleet_main(argv: list[str]) -> int:
    """`python -m amps.results fleet SWEEP_DIR`: fleet_summary.csv written and printed; a
    one-line error (exit 2) when the folder is not a finished sweep's."""
    import sys

    if len(argv) != 2 or argv[0] != "fleet":
        print("usage: python -m amps.results fleet SWEEP_DIR", file=sys.stderr)
        return 2
    folder = Path(argv[1])
    try:
        out = write_fleet_summary(folder)
    except OSError as exc:
        print(f"error: {folder}: no sweep's results.csv to read ({exc.strerror})", file=sys.stderr)
        return 2
    except (KeyError, ValueError) as exc:
        print(f"error: {folder / 'results.csv'}: not a sweep's results ({exc})", file=sys.stderr)
        return 2
    with out.open(encoding="utf-8") as f:
        print(f.read(), end="")
    return 0


if __name__ == "__main__":  # python -m amps.results fleet SWEEP_DIR
    import sys

    raise SystemExit(fleet_main(sys.argv[1:]))
