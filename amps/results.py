"""A study's results: collected from the bus while it runs, then written to the run folder.

Files written:
- ``episodes.csv``: one row per robot and episode (return, normalised return, steps, hazards,
  labels, agreement with the teacher's policy, whether the greedy policy follows the teacher's
  path);
- ``labels.csv``: every label a teacher gave, once each (by label id);
- ``summary.csv``: one row per robot (final return, area under the learning curve, episodes to
  reach the teacher's path, labels, attention requests, ...);
- ``learning_curve.png``: return per episode, mean over each condition's robots, with a band.

The measures are defined in docs/measures.md. Normalised return is
(R - R_random) / (R_teacher - R_random): 0 is a uniformly random policy, 1 the teacher's.
"""

from __future__ import annotations

import csv
import math
import threading
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from schemas.messages import EpisodeSummary, FeedbackLabel, RobotStatus, TeacherPolicy

FINAL_SHARE = 0.1
"""Final return = mean return over this last share of the episodes (at least one)."""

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
]


@dataclass
class Collector:
    """Everything the launcher hears of a study's robots and teachers."""

    episodes: dict[str, dict[int, EpisodeSummary]] = field(
        default_factory=lambda: defaultdict(dict)
    )
    labels: dict[str, FeedbackLabel] = field(default_factory=dict)
    status: dict[str, RobotStatus] = field(default_factory=dict)
    policies: dict[str, TeacherPolicy] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def on_episode(self, msg: EpisodeSummary, _key: str) -> None:
        with self._lock:
            self.episodes[msg.robot][msg.episode] = msg

    def on_label(self, msg: FeedbackLabel, _key: str) -> None:
        with self._lock:
            self.labels.setdefault(msg.label_id, msg)

    def on_status(self, msg: RobotStatus, _key: str) -> None:
        with self._lock:
            self.status[msg.robot] = msg

    def episodes_done(self) -> int:
        with self._lock:
            return sum(len(e) for e in self.episodes.values())

    def labels_given(self) -> int:
        with self._lock:
            return sum(1 for lab in self.labels.values() if lab.label is not None)

    def robot_episodes(self, robot: str) -> list[EpisodeSummary]:
        with self._lock:
            return [self.episodes[robot][k] for k in sorted(self.episodes[robot])]


def _approved_sets(policy: TeacherPolicy) -> list[set[int]]:
    return [set(actions) for actions in policy.approved]


def agreement(greedy: list[int], policy: TeacherPolicy, approved: list[set[int]]) -> float:
    """Share of the teacher's relevant states where the greedy action is one it approves."""
    states = policy.relevant_states
    if not states:
        return 1.0
    return sum(greedy[s] in approved[s] for s in states) / len(states)


def on_path(greedy: list[int], policy: TeacherPolicy, approved: list[set[int]]) -> bool:
    """Whether the greedy action is approved in every non-final state of the teacher's path."""
    return all(greedy[s] in approved[s] for s in policy.path[:-1])


def episodes_to_path(flags: list[bool]) -> int | None:
    """Episodes until the greedy policy follows the teacher's path and keeps to it to the end
    (1-based count), or None if it does not end on it."""
    if not flags or not flags[-1]:
        return None
    first = len(flags)
    while first > 0 and flags[first - 1]:
        first -= 1
    return first + 1


def normalised_return(value: float, teacher_return: float, random_return: float) -> float | None:
    """(R - R_random) / (R_teacher - R_random): 0 = a uniformly random policy, 1 = the teacher's
    policy. None when the two reference returns coincide (nothing to scale by)."""
    span = teacher_return - random_return
    if abs(span) < 1e-9:
        return None
    return (value - random_return) / span


def area_under_curve(normalised: list[float]) -> float | None:
    """Area under the learning curve: the mean normalised return over the episodes, so 1.0 is
    the teacher's policy from the first episode and 0.0 a random policy throughout."""
    if not normalised:
        return None
    return float(np.mean(normalised))


def mean_std(values: list[float]) -> tuple[float, float] | None:
    """Mean and population standard deviation, or None for no values."""
    if not values:
        return None
    data = np.asarray(values, dtype=float)
    return float(data.mean()), float(data.std())


def _number(value: Any) -> float | None:
    """A CSV cell as a float: None for the empty cell of a measure that does not apply."""
    if value in ("", None):
        return None
    return float(value)


def episode_rows(collector: Collector) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for robot in sorted(collector.episodes):
        policy = collector.policies.get(robot)
        approved = _approved_sets(policy) if policy else []
        for ep in collector.robot_episodes(robot):
            row = ep.model_dump(by_alias=True, include=set(EPISODE_FIELDS) | {"return_"})
            row["agreement"] = row["on_teacher_path"] = row["normalised_return"] = ""
            if policy is not None:
                scaled = normalised_return(ep.return_, policy.expected_return, policy.random_return)
                row["normalised_return"] = "" if scaled is None else round(scaled, 4)
            if policy is not None and ep.greedy_policy is not None:
                row["agreement"] = round(agreement(ep.greedy_policy, policy, approved), 4)
                row["on_teacher_path"] = on_path(ep.greedy_policy, policy, approved)
            rows.append(row)
    return rows


def summary_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    by_robot: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        by_robot[row["robot"]].append(row)
    out = []
    for robot, eps in by_robot.items():
        returns = [float(r["return"]) for r in eps]
        tail = max(1, math.ceil(len(eps) * FINAL_SHARE))
        flags = [r["on_teacher_path"] is True for r in eps]
        has_policy = eps[-1]["agreement"] != ""
        scaled = [x for x in (_number(r.get("normalised_return")) for r in eps) if x is not None]
        auc = area_under_curve(scaled) if len(scaled) == len(eps) else None
        final_scaled = (
            float(np.mean(scaled[-tail:])) if len(scaled) == len(eps) and scaled else None
        )
        out.append(
            {
                "robot": robot,
                "condition": eps[0]["condition"],
                "episodes": len(eps),
                "final_return": round(float(np.mean(returns[-tail:])), 3),
                "mean_return": round(float(np.mean(returns)), 3),
                "episodes_to_teacher_path": episodes_to_path(flags) if has_policy else "",
                "final_agreement": eps[-1]["agreement"],
                "labels": sum(int(r["labels_positive"]) + int(r["labels_negative"]) for r in eps),
                "queries": sum(int(r["queries"]) for r in eps),
                "hazards": sum(int(r["hazards"]) for r in eps),
                "steps": sum(int(r["steps"]) for r in eps),
                "auc": "" if auc is None else round(auc, 4),
                "final_normalised_return": "" if final_scaled is None else round(final_scaled, 4),
                "attention_requests": sum(int(r.get("attention_requests") or 0) for r in eps),
                "model_labels": sum(int(r.get("model_labels") or 0) for r in eps),
            }
        )
    return out


def write_csv(path: Path, fields: list[str], rows: list[dict[str, Any]]) -> None:
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


def label_rows(collector: Collector) -> list[dict[str, Any]]:
    labels = sorted(collector.labels.values(), key=lambda lab: lab.sent_at)
    return [lab.model_dump(include=set(LABEL_FIELDS)) for lab in labels]


def condition_table(summary: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per condition: robots, mean final return, area under the learning curve (mean and std
    across robots; None without a teacher policy), episodes to the teacher's path, final
    agreement, and mean labels, attention requests, model labels and hazards per robot."""
    groups: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for row in summary:
        groups[row["condition"]].append(row)
    table = []
    for condition, robots in groups.items():
        reached = [r["episodes_to_teacher_path"] for r in robots]
        numeric = [int(x) for x in reached if x not in ("", None)]
        aucs = [x for x in (_number(r.get("auc")) for r in robots) if x is not None]
        auc = mean_std(aucs) if len(aucs) == len(robots) else None
        table.append(
            {
                "condition": condition,
                "robots": len(robots),
                "final_return": float(np.mean([r["final_return"] for r in robots])),
                "episodes_to_teacher_path": _reached(numeric, len(robots))
                if robots[0]["episodes_to_teacher_path"] != ""
                else "n/a",
                "final_agreement": (
                    float(np.mean([float(r["final_agreement"]) for r in robots]))
                    if robots[0]["final_agreement"] != ""
                    else None
                ),
                "auc": None if auc is None else auc[0],
                "auc_std": None if auc is None else auc[1],
                "labels": float(np.mean([r["labels"] for r in robots])),
                "attention_requests": float(
                    np.mean([r.get("attention_requests", 0) for r in robots])
                ),
                "model_labels": float(np.mean([r.get("model_labels", 0) for r in robots])),
                "hazards": float(np.mean([r["hazards"] for r in robots])),
            }
        )
    return table


def _reached(episodes: list[int], robots: int) -> str:
    if not episodes:
        return f"never (0/{robots})"
    return f"{np.median(episodes):.0f} ({len(episodes)}/{robots})"


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average (shorter at the start)."""
    if window <= 1:
        return values
    cumsum = np.cumsum(np.insert(values, 0, 0.0))
    out = np.empty_like(values)
    for i in range(len(values)):
        lo = max(0, i + 1 - window)
        out[i] = (cumsum[i + 1] - cumsum[lo]) / (i + 1 - lo)
    return out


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
    for row in rows:
        curves[row["condition"]][row["robot"]].append(float(row["return"]))
        hazards[row["condition"]][row["robot"]].append(float(row["hazards"]))
    fig, (ax, ax_h) = plt.subplots(
        1, 2, figsize=(11, 4.5), dpi=110, gridspec_kw={"width_ratios": [2, 1]}
    )
    for condition, robots in sorted(curves.items()):
        length = min(len(r) for r in robots.values())
        data = np.array([r[:length] for r in robots.values()])
        window = max(1, length // 25)
        smoothed = np.array([smooth(r, window) for r in data])
        mean, std = smoothed.mean(axis=0), smoothed.std(axis=0)
        x = np.arange(1, length + 1)
        (line,) = ax.plot(x, mean, label=f"{condition} ({len(robots)} robots)")
        ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        falls = np.array([h[:length] for h in hazards[condition].values()]).cumsum(axis=1)
        ax_h.plot(x, falls.mean(axis=0), color=line.get_color(), label=condition)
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
    for row in rows:
        value = _number(row.get("normalised_return"))
        if value is not None:
            curves[row["condition"]][row["robot"]].append(value)
    if not curves:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    for condition, robots in sorted(curves.items()):
        length = min(len(r) for r in robots.values())
        data = np.array([r[:length] for r in robots.values()])
        smoothed = np.array([smooth(r, max(1, length // 25)) for r in data])
        mean, std = smoothed.mean(axis=0), smoothed.std(axis=0)
        x = np.arange(1, length + 1)
        auc = float(data.mean())
        (line,) = ax.plot(x, mean, label=f"{condition} (AUC {auc:.2f}, {len(robots)} robots)")
        ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2)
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
