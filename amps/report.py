"""`amps report RUN_OR_SWEEP_FOLDER`: a study's report, computed from its recorded store.

Every number comes from the store(s) the recorder wrote (``store.sqlite``), never from a
process's memory. A run folder holds one store; a sweep folder holds run folders, and the report
aggregates over all of them. Written into the folder (or ``--out``): ``report.md``,
``report.html``, ``report.json`` (the headline numbers) and ``figures/*.png``.

Every measure (normalised return, AUC, final return, agreement, episodes to the teacher's path,
labels, hazards, mean ± std, smoothing, the Pareto front) is computed by ``amps/measures.py``, as
for the results `amps run` writes (docs/measures.md), from the stored episode summaries and
teacher policies. Only the report's own numbers are computed here: waits (request -> grant, or
-> release when never granted), the teacher's time (grant -> release), the feedback model's.
"""

from __future__ import annotations

import argparse
import html
import json
import math
import sys
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from amps.measures import (
    RobotMeasures,
    curve_band,
    labels_given,
    mean_std,
    mean_std_of_all,
    measure_episode,
    normalised_curve,
    pareto_front,
    summarise_condition,
    summarise_robot,
)
from amps.text import count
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
            settings=study_settings(path.parent / "study.json"),
            refused=store.rows(
                "SELECT json_extract(payload, '$.service') AS service, "
                "json_extract(payload, '$.reason') AS reason, count(*) AS n FROM messages "
                "WHERE type = 'error.rejected' GROUP BY service, reason ORDER BY n DESC"
            ),
        )


IGNORED_SETTINGS = ("study.id", "study.seed", "study.description")


def study_settings(path: Path) -> dict[str, Any]:
    """The study file's fields as dotted paths (robot groups' counts and ids left out)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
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


def group_names(runs: list[RunData]) -> dict[str, str]:
    """Per run, what tells it apart from the others (settings that differ), for group labels."""
    keys = sorted({k for run in runs for k in run.settings})
    differing = [k for k in keys if len({run.settings.get(k) for run in runs}) > 1]
    names = {}
    for run in runs:
        if differing:
            names[run.name] = ", ".join(f"{k}={run.settings.get(k, '-')}" for k in differing)
        elif len({r.study for r in runs}) > 1 and not any(r.settings for r in runs):
            names[run.name] = run.study
        else:
            names[run.name] = ""
    return names


def load_runs(path: Path) -> list[RunData]:
    stores = find_stores(path)
    base = path if path.is_dir() else path.parent
    runs = []
    for store in stores:
        name = str(store.parent.relative_to(base)) if store.parent != base else base.name
        runs.append(load_run(store, name or base.name))
    return runs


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
        """AUC if every robot of the report is normalised, else mean raw return."""
        auc = self.measures.auc
        return auc if self.normalised and auc is not None else self.measures.mean_return


def robot_results(runs: list[RunData]) -> list[RobotResult]:
    """Every robot of every run; curves normalised only if every robot's can be."""
    names = group_names(runs)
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
    results = []
    for run, robot, episodes, m, reqs in measured:
        returns = [e.return_ for e in episodes]
        curve = normalised_curve(episodes) if everyone_normalised else None
        group = f"{m.condition} ({names[run.name]})" if names[run.name] else m.condition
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
            )
        )
    return results


def request_wait(req: dict[str, Any]) -> float | None:
    """Seconds a robot waited: request -> grant, or -> release when never granted."""
    end = req["granted_at"] if req["granted_at"] is not None else req["released_at"]
    return None if end is None else max(0.0, float(end) - float(req["requested_at"]))


def condition_rows(results: list[RobotResult]) -> list[dict[str, Any]]:
    """The headline numbers per condition: mean and std across robots (seeds)."""
    groups: dict[str, list[RobotResult]] = defaultdict(list)
    for r in results:
        groups[r.group].append(r)
    rows = []
    for group, rs in sorted(groups.items()):
        c = summarise_condition([r.measures for r in rs])
        waits = [w for r in rs for w in r.waits]
        rows.append(
            {
                "condition": group,
                "robots": c.robots,
                "runs": len({r.run for r in rs}),
                "episodes": int(c.episodes),
                "auc": c.auc,
                "mean_return": c.mean_return,
                "performance": mean_std([r.performance for r in rs]),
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
            }
        )
    return rows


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
    pending, not attending), free (the rest of the study's span), labels and grants."""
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


# ------------------------------------------------------------------------------------------
# Figures
# ------------------------------------------------------------------------------------------


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_learning_curves(results: list[RobotResult], path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 4.5), dpi=110)
    groups: dict[str, list[RobotResult]] = defaultdict(list)
    for r in results:
        groups[r.group].append(r)
    for group, rs in sorted(groups.items()):
        band = curve_band([r.curve for r in rs])
        (line,) = ax.plot(band.x, band.mean, label=f"{group} ({count(len(rs), 'robot')})")
        ax.fill_between(
            band.x, band.mean - band.std, band.mean + band.std, color=line.get_color(), alpha=0.2
        )
    normalised = bool(results) and results[0].normalised
    if normalised:
        ax.axhline(1.0, color="grey", linestyle="--", linewidth=1, label="teacher's policy")
        ax.axhline(0.0, color="grey", linestyle=":", linewidth=1, label="random policy")
    ax.set_xlabel("episode")
    ax.set_ylabel("normalised return" if normalised else "return")
    ax.set_title("learning curves (moving average; band: ±1 std across robots)")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize="small")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_effort(results: list[RobotResult], front: list[int], path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
    groups = sorted({r.group for r in results})
    for group in groups:
        pts = [(r.labels, r.performance) for r in results if r.group == group]
        ax.scatter([p[0] for p in pts], [p[1] for p in pts], label=group, alpha=0.8)
    if front:
        xs = [results[i].labels for i in front]
        ys = [results[i].performance for i in front]
        ax.step(xs, ys, where="post", color="black", linewidth=1, label="Pareto front")
        ax.scatter(xs, ys, facecolors="none", edgecolors="black", s=120, linewidths=1.2)
    ax.set_xlabel("teacher effort: teacher labels the robot received")
    ax.set_ylabel("AUC (normalised return)" if results[0].normalised else "mean return")
    ax.set_title("teacher effort against robot performance (one point per robot)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_timeline(run: RunData, path: Path) -> list[str]:
    """Per robot: labels (ticks: green good, red bad, grey none), requests' waits (orange)
    and attended spans (blue). Returns the robots drawn."""
    plt = _pyplot()
    robots = sorted({ep["robot"] for ep in run.episodes} | {lab["robot"] for lab in run.labels})
    robots = robots[:MAX_TIMELINE_ROBOTS]
    fig, ax = plt.subplots(figsize=(10, 1 + 0.45 * max(1, len(robots))), dpi=110)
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
    ax.set_title(
        f"{run.name}: labels (green +1, red -1, grey none), waits (orange), attending (blue)"
    )
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return robots


def plot_teacher_time(rows: list[dict[str, Any]], path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 1.2 + 0.5 * len(rows)), dpi=110)
    names = [f"{r['run']} / {r['teacher']}" for r in rows]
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
    ax.set_title("how the teacher's time was spent")
    ax.legend(loc="lower right", fontsize="small")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_model(
    runs: list[RunData], pairs: dict[str, list[tuple[float, float]]], path: Path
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
    fig.savefig(path)
    plt.close(fig)


# ------------------------------------------------------------------------------------------
# The document: blocks rendered to Markdown and HTML
# ------------------------------------------------------------------------------------------

Block = tuple[str, Any]
"""("h1"|"h2"|"p"|"table"|"img", content); a table is (header, rows), an image (path, alt)."""


def _fmt(value: Any, digits: int = 2) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, tuple):
        mean, std = value
        return f"{mean:.{digits}f} ± {std:.{digits}f}"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def to_markdown(blocks: list[Block]) -> str:
    out = []
    for kind, content in blocks:
        if kind == "h1":
            out.append(f"# {content}\n")
        elif kind == "h2":
            out.append(f"## {content}\n")
        elif kind == "p":
            out.append(f"{content}\n")
        elif kind == "img":
            src, alt = content
            out.append(f"![{alt}]({src})\n")
        elif kind == "table":
            header, rows = content
            lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            lines += ["| " + " | ".join(cells) + " |" for cells in rows]
            out.append("\n".join(lines) + "\n")
    return "\n".join(out)


def to_html(blocks: list[Block], title: str) -> str:
    body = []
    for kind, content in blocks:
        if kind in ("h1", "h2"):
            body.append(f"<{kind}>{html.escape(content)}</{kind}>")
        elif kind == "p":
            body.append(f"<p>{html.escape(content)}</p>")
        elif kind == "img":
            src, alt = content
            body.append(f'<p><img src="{html.escape(src)}" alt="{html.escape(alt)}"></p>')
        elif kind == "table":
            header, rows = content
            head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
            cells = "".join(
                "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>"
                for row in rows
            )
            body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{cells}</tbody></table>")
    style = (
        "body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}"
        "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:4px 8px;"
        "text-align:right}td:first-child,th:first-child{text-align:left}img{max-width:100%}"
    )
    return (
        f"<!DOCTYPE html>\n<html><head><meta charset='utf-8'><title>{html.escape(title)}"
        f"</title><style>{style}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n"
    )


@dataclass
class Report:
    """What `build_report` wrote, and its headline numbers."""

    out: Path
    files: list[Path]
    conditions: list[dict[str, Any]]
    robots: list[RobotResult]
    teachers: list[dict[str, Any]]


def build_report(source: Path, out: Path | None = None) -> Report:
    """Read the store(s) under `source` and write the report into `out` (default: `source`,
    or its folder when `source` is a store file)."""
    runs = load_runs(source)
    out = out or (source if source.is_dir() else source.parent)
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    results = robot_results(runs)
    conditions = condition_rows(results)
    teachers = [row for run in runs for row in teacher_time(run)]
    files: list[Path] = []
    title = f"Study report: {', '.join(sorted({run.study for run in runs}))}"
    blocks: list[Block] = [("h1", title)]
    total = sum(sum(run.counts.values()) for run in runs)
    blocks.append(
        (
            "p",
            f"From {len(runs)} recorded run(s), {total} stored messages "
            f"({', '.join(str(run.path) for run in runs[:5])}"
            f"{', ...' if len(runs) > 5 else ''}). Every number here is read from the store.",
        )
    )
    refused = [(run.name, row) for run in runs for row in run.refused]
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
    restarted = [run.name for run in runs if run.sessions > 1]
    if restarted:
        blocks.append(("p", f"The recorder was restarted during: {', '.join(restarted)}."))

    blocks.append(("h2", "Headline numbers per condition"))
    if results:
        normalised = results[0].normalised
        blocks.append(
            (
                "p",
                "Mean ± std across robots (seeds); the measures of docs/measures.md. "
                + (
                    "AUC: mean normalised return (0 random, 1 the teacher's policy)"
                    if normalised
                    else "Mean return: raw (no teacher policy stored for every robot, no AUC)"
                )
                + "; final return: mean of the last 10% of episodes (raw); to path: median "
                "episode from which the greedy policy keeps to the teacher's path (robots that "
                "got there); acting: path and agreement of the rule the robot acts by on its "
                "own (AMPS and Active AMPS keep to approved actions); labels: teacher labels the "
                "robots received; wait: median seconds from request to grant.",
            )
        )
        header = [
            "condition",
            "robots",
            "episodes",
            "AUC" if normalised else "mean return",
            "final return",
            "to path",
            "labels",
            "queries",
            "requests",
            "hazards",
            "agreement",
            "acting: path",
            "acting: agr.",
            "wait (s)",
        ]
        rows = [
            [
                row["condition"],
                str(row["robots"]),
                str(row["episodes"]),
                _fmt(row["auc"] if normalised else row["mean_return"], 3),
                _fmt(row["final_return"]),
                row["episodes_to_teacher_path"],
                _fmt(row["labels"], 1),
                _fmt(row["queries"], 1),
                _fmt(row["requests"], 1),
                _fmt(row["hazards"], 1),
                _fmt(row["agreement"]),
                row["acting_to_path"],
                _fmt(row["acting_agreement"]),
                _fmt(row["median_wait_s"]),
            ]
            for row in conditions
        ]
        blocks.append(("table", (header, rows)))

        path = figures / "learning_curves.png"
        plot_learning_curves(results, path)
        files.append(path)
        blocks += [
            ("h2", "Learning curves"),
            ("img", ("figures/learning_curves.png", "learning curves")),
        ]

        front = pareto_front([(float(r.labels), r.performance) for r in results])
        path = figures / "effort_performance.png"
        plot_effort(results, front, path)
        files.append(path)
        blocks += [
            ("h2", "Teacher effort against robot performance"),
            ("img", ("figures/effort_performance.png", "effort against performance")),
            (
                "p",
                "On the Pareto front (no robot needed fewer labels for a higher AUC): "
                + ", ".join(f"{results[i].robot} ({results[i].group})" for i in front)
                + ".",
            ),
        ]
        summary = source / "sweep_summary.csv" if source.is_dir() else None
        if summary is not None and summary.exists():
            from amps.sweep import plot_fronts, read_summaries

            path = figures / "fronts.png"
            if plot_fronts(
                read_summaries([summary]), path, "AUC against labels, per point of the sweep"
            ):
                files.append(path)
                blocks += [
                    ("h2", "The sweep's fronts"),
                    ("img", ("figures/fronts.png", "AUC against labels per point")),
                    (
                        "p",
                        "Each point of the sweep at its mean labels and mean AUC over its seeds "
                        "(bars: std), one panel per base study; the line joins each "
                        "condition's Pareto front (no other point of it has fewer labels and a "
                        "higher AUC).",
                    ),
                ]
    else:
        blocks.append(("p", "No episode was recorded: no learning curves."))

    blocks.append(("h2", "Timelines"))
    for run in runs[:MAX_TIMELINE_RUNS]:
        name = "timeline.png" if len(runs) == 1 else f"timeline-{_slug(run.name)}.png"
        path = figures / name
        drawn = plot_timeline(run, path)
        files.append(path)
        blocks.append(("img", (f"figures/{name}", f"timeline of {run.name}")))
        if len(drawn) == MAX_TIMELINE_ROBOTS:
            blocks.append(("p", f"(first {MAX_TIMELINE_ROBOTS} robots only)"))
    if len(runs) > MAX_TIMELINE_RUNS:
        blocks.append(("p", f"Timelines of the first {MAX_TIMELINE_RUNS} runs only."))

    blocks.append(("h2", "The teacher's time"))
    if teachers:
        path = figures / "teacher_time.png"
        plot_teacher_time(teachers, path)
        files.append(path)
        blocks.append(("img", ("figures/teacher_time.png", "teacher time")))
        header = [
            "run / teacher",
            "span (s)",
            "attending (s)",
            "waited for (s)",
            "free (s)",
            "labels",
            "no answer",
            "requests granted",
            "distractor score",
        ]
        rows = [
            [
                f"{t['run']} / {t['teacher']}",
                _fmt(t["span_s"], 1),
                _fmt(t["attending_s"], 1),
                _fmt(t["waiting_s"], 1),
                _fmt(t["free_s"], 1),
                str(t["labels"]),
                str(t["unanswered"]),
                str(t["granted"]),
                _fmt(t["distractor_score"]),
            ]
            for t in teachers
        ]
        blocks.append(("table", (header, rows)))
        blocks.append(
            (
                "p",
                "Attending: time between a grant and its release; waited for: a robot's "
                "request pending while the teacher did not attend; free: the rest of the span "
                "from the first to the last robot message. An oracle answers in no time, so "
                "its effort is its labels and grants. The distractor score (problems answered "
                "right of all answered, and the time spent on them) is shown when a person "
                "taught at the console.",
            )
        )
    else:
        blocks.append(("p", "No teacher took part."))

    blocks.append(("h2", "The feedback model"))
    pairs = calibration(runs)
    has_reports = any(rep["accuracy"] is not None for run in runs for rep in run.reports)
    if has_reports or pairs:
        path = figures / "model.png"
        plot_model(runs, pairs, path)
        files.append(path)
        blocks.append(("img", ("figures/model.png", "feedback model")))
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
    else:
        blocks.append(("p", "No feedback model report was recorded (no trainer, or no oracle)."))

    md = out / "report.md"
    md.write_text(to_markdown(blocks), encoding="utf-8")
    page = out / "report.html"
    page.write_text(to_html(blocks, title), encoding="utf-8")
    numbers = out / "report.json"
    numbers.write_text(
        json.dumps(
            {
                "conditions": conditions,
                "robots": [robot_numbers(r) for r in results],
                "teachers": teachers,
            },
            indent=2,
        ),
        encoding="utf-8",
    )
    return Report(out, [md, page, numbers, *files], conditions, results, teachers)


def robot_numbers(r: RobotResult) -> dict[str, Any]:
    """A robot's numbers for report.json: its measures, and its requests granted."""
    return {
        "run": r.run,
        "group": r.group,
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
        "Write a study's report (Markdown, HTML, PNG figures) from its recorded store: learning "
        "curves, effort against performance, timelines, the teacher's time, the feedback model."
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
