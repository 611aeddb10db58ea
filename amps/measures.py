"""The measures of a study, computed in one place (definitions: docs/measures.md).

Both the results `amps run` writes (``amps/results.py``, from the messages the launcher heard)
and `amps report` (``amps/report.py``, from the recorder's store) compute every number here, from
the same record of a robot: its episode summaries (``EpisodeSummary`` messages, or their dicts:
``return`` or ``return_``, the counts, ``greedy_policy``), its teacher policy (a
``TeacherPolicy`` or its dict) and, optionally, the labels its teacher gave it.

Pure: numpy only, no Zenoh, no matplotlib.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

FINAL_SHARE = 0.1
"""Final return = mean return over this last share of the episodes (at least one)."""
MIN_SPAN = 1e-9
"""R_teacher - R_random below this: nothing to normalise by."""
SMOOTHING_STEPS = 25
"""Learning curves are smoothed over a trailing window of 1/25 of their length."""

COUNTS = (
    "steps",
    "hazards",
    "queries",
    "labels_positive",
    "labels_negative",
    "model_labels",
    "attention_requests",
)
"""Per-episode counts of an episode summary, summed per robot."""


def _get(record: Any, name: str, default: Any = None) -> Any:
    if isinstance(record, Mapping):
        return record.get(name, default)
    return getattr(record, name, default)


# ------------------------------------------------------------------------------------------
# The teacher's policy
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Policy:
    """What the measures need of a teacher policy."""

    approved: tuple[frozenset[int], ...]
    path: tuple[int, ...]
    relevant_states: tuple[int, ...]
    expected_return: float
    random_return: float


def teacher_policy(policy: Any) -> Policy | None:
    """A TeacherPolicy message, its dict (as stored) or a Policy as a Policy; None for None."""
    if policy is None or isinstance(policy, Policy):
        return policy
    return Policy(
        approved=tuple(frozenset(int(a) for a in acts) for acts in _get(policy, "approved") or []),
        path=tuple(int(s) for s in _get(policy, "path") or []),
        relevant_states=tuple(int(s) for s in _get(policy, "relevant_states") or []),
        expected_return=float(_get(policy, "expected_return")),
        random_return=float(_get(policy, "random_return", 0.0) or 0.0),
    )


# ------------------------------------------------------------------------------------------
# Per episode
# ------------------------------------------------------------------------------------------


def normalised_return(value: float, teacher_return: float, random_return: float) -> float | None:
    """(R - R_random) / (R_teacher - R_random): 0 = a uniformly random policy, 1 = the teacher's
    policy. None when the two reference returns coincide (nothing to scale by)."""
    span = teacher_return - random_return
    if abs(span) < MIN_SPAN:
        return None
    return (value - random_return) / span


def _covers(greedy: Sequence[int], policy: Policy) -> bool:
    return len(greedy) >= len(policy.approved)


def agreement(
    greedy: Sequence[int], policy: Any, approved: Sequence[Iterable[int]] | None = None
) -> float | None:
    """Share of the teacher's relevant states where the greedy action is one it approves.
    None when there is nothing to measure: no relevant states, or a greedy policy that does not
    cover the teacher's states. (`approved` is accepted for older callers and not needed.)"""
    p = teacher_policy(policy)
    assert p is not None
    if not p.relevant_states or not _covers(greedy, p):
        return None
    return sum(greedy[s] in p.approved[s] for s in p.relevant_states) / len(p.relevant_states)


def on_path(
    greedy: Sequence[int], policy: Any, approved: Sequence[Iterable[int]] | None = None
) -> bool | None:
    """Whether the greedy action is approved in every non-final state of the teacher's path;
    None if the greedy policy does not cover the teacher's states."""
    p = teacher_policy(policy)
    assert p is not None
    if not _covers(greedy, p):
        return None
    return all(greedy[s] in p.approved[s] for s in p.path[:-1])


@dataclass(frozen=True)
class EpisodeMeasures:
    """One episode's measures (a row of episodes.csv)."""

    episode: int
    return_: float
    normalised_return: float | None
    agreement: float | None
    on_teacher_path: bool | None
    steps: int = 0
    hazards: int = 0
    queries: int = 0
    labels_positive: int = 0
    labels_negative: int = 0
    model_labels: int = 0
    attention_requests: int = 0
    acting_agreement: float | None = None
    """`agreement` of the robot's acting policy (the rule it acts by on its own)."""
    acting_on_path: bool | None = None
    """`on_teacher_path` of the robot's acting policy."""

    @property
    def labels(self) -> int:
        """Teacher labels the robot received in the episode."""
        return self.labels_positive + self.labels_negative


def episode_return(summary: Any) -> float:
    value = _get(summary, "return_")
    return float(_get(summary, "return") if value is None else value)


def measure_episode(summary: Any, policy: Any = None) -> EpisodeMeasures:
    """The measures of one episode summary (message or dict) against the teacher's policy."""
    p = teacher_policy(policy)
    ret = episode_return(summary)
    greedy = _get(summary, "greedy_policy")
    acting = _get(summary, "acting_policy")
    scaled = agree = path = acting_agree = acting_path = None
    if p is not None:
        scaled = normalised_return(ret, p.expected_return, p.random_return)
        if greedy is not None:
            agree = agreement(greedy, p)
            path = on_path(greedy, p)
        if acting is not None:
            acting_agree = agreement(acting, p)
            acting_path = on_path(acting, p)
    return EpisodeMeasures(
        episode=int(_get(summary, "episode", 0)),
        return_=ret,
        normalised_return=scaled,
        agreement=agree,
        on_teacher_path=path,
        acting_agreement=acting_agree,
        acting_on_path=acting_path,
        **{name: int(_get(summary, name, 0) or 0) for name in COUNTS},
    )


# ------------------------------------------------------------------------------------------
# Per robot
# ------------------------------------------------------------------------------------------


def final_count(episodes: int) -> int:
    """How many of the last episodes the final return is taken over: 10%, at least one."""
    return max(1, math.ceil(episodes * FINAL_SHARE))


def final_mean(values: Sequence[float]) -> float | None:
    """Mean over the last 10% of the values (at least one); None for no values."""
    if not values:
        return None
    return float(np.mean(values[-final_count(len(values)) :]))


def area_under_curve(normalised: Sequence[float]) -> float | None:
    """Area under the learning curve: the mean normalised return over the episodes, so 1.0 is
    the teacher's policy from the first episode and 0.0 a random policy throughout."""
    if not normalised:
        return None
    return float(np.mean(normalised))


def episodes_to_path(flags: Sequence[bool]) -> int | None:
    """Episodes until the greedy policy follows the teacher's path and keeps to it to the end
    (1-based count), or None if it does not end on it."""
    if not flags or not flags[-1]:
        return None
    first = len(flags)
    while first > 0 and flags[first - 1]:
        first -= 1
    return first + 1


def normalised_curve(episodes: Sequence[EpisodeMeasures]) -> list[float] | None:
    """The learning curve in normalised return, or None unless every episode has one."""
    curve = [e.normalised_return for e in episodes]
    if not curve or any(x is None for x in curve):
        return None
    return [float(x) for x in curve if x is not None]


@dataclass(frozen=True)
class RobotMeasures:
    """One robot's measures (a row of summary.csv). None: nothing to measure (no teacher
    policy, no greedy policy, no relevant states); `episodes_to_teacher_path` is None also when
    the robot did not end on the teacher's path: `path_measured` tells the two apart."""

    robot: str
    condition: str
    episodes: int
    final_return: float
    mean_return: float
    auc: float | None
    final_normalised_return: float | None
    episodes_to_teacher_path: int | None
    path_measured: bool
    final_agreement: float | None
    labels: int
    queries: int
    hazards: int
    steps: int
    attention_requests: int
    model_labels: int
    final_acting_agreement: float | None = None
    """`final_agreement` of the robot's acting policy (None where episodes carry none)."""
    acting_episodes_to_path: int | None = None
    """`episodes_to_teacher_path` of the robot's acting policy."""
    labels_given: int | None = None
    """Answers the teacher gave the robot (from its labels, not its summaries); None without
    them. Not a measure of summary.csv: labels given after the robot's last episode, or while it
    was down and resent, make it differ from `labels`."""


def summarise_robot(
    robot: str,
    condition: str,
    episodes: Sequence[EpisodeMeasures],
    labels_given: int | None = None,
) -> RobotMeasures:
    """A robot's measures from its episodes' measures, in episode order (at least one)."""
    if not episodes:
        raise ValueError(f"{robot}: no episodes to measure")
    returns = [e.return_ for e in episodes]
    curve = normalised_curve(episodes)
    flags = [e.on_teacher_path for e in episodes]
    path_measured = flags[-1] is not None
    acting_flags = [e.acting_on_path is True for e in episodes]
    final_return = final_mean(returns)
    assert final_return is not None
    return RobotMeasures(
        robot=robot,
        condition=condition,
        episodes=len(episodes),
        final_return=final_return,
        mean_return=float(np.mean(returns)),
        auc=None if curve is None else area_under_curve(curve),
        final_normalised_return=None if curve is None else final_mean(curve),
        episodes_to_teacher_path=episodes_to_path([f is True for f in flags])
        if path_measured
        else None,
        path_measured=path_measured,
        final_agreement=episodes[-1].agreement,
        labels=sum(e.labels for e in episodes),
        queries=sum(e.queries for e in episodes),
        hazards=sum(e.hazards for e in episodes),
        steps=sum(e.steps for e in episodes),
        attention_requests=sum(e.attention_requests for e in episodes),
        model_labels=sum(e.model_labels for e in episodes),
        final_acting_agreement=episodes[-1].acting_agreement,
        acting_episodes_to_path=episodes_to_path(acting_flags),
        labels_given=labels_given,
    )


def labels_given(labels: Iterable[Any]) -> int:
    """Labels (FeedbackLabel messages or dicts) that carry an answer, once per label id."""
    answered = set()
    for i, lab in enumerate(labels):
        if _get(lab, "label") is not None:
            answered.add(_get(lab, "label_id") or i)
    return len(answered)


def measure_robot(
    summaries: Iterable[Any], policy: Any = None, labels: Iterable[Any] | None = None
) -> RobotMeasures:
    """One robot's record of a study: its episode summaries (any order, one per episode), its
    teacher policy (or None) and, optionally, the labels its teacher gave it."""
    ordered = sorted(summaries, key=lambda s: int(_get(s, "episode", 0)))
    if not ordered:
        raise ValueError("no episodes to measure")
    p = teacher_policy(policy)
    return summarise_robot(
        str(_get(ordered[0], "robot")),
        str(_get(ordered[0], "condition")),
        [measure_episode(s, p) for s in ordered],
        None if labels is None else labels_given(labels),
    )


# ------------------------------------------------------------------------------------------
# Across robots
# ------------------------------------------------------------------------------------------


def mean_std(values: Sequence[float]) -> tuple[float, float] | None:
    """Mean and population standard deviation, or None for no values."""
    if len(values) == 0:
        return None
    data = np.asarray(values, dtype=float)
    return float(data.mean()), float(data.std())


def mean_std_of_all(values: Sequence[float | None]) -> tuple[float, float] | None:
    """Mean and std across robots, or None unless every robot has a value."""
    if any(v is None for v in values):
        return None
    return mean_std([float(v) for v in values if v is not None])


@dataclass(frozen=True)
class ConditionMeasures:
    """Mean ± std across a group of robots (a condition); None: not every robot has one."""

    robots: int
    episodes: float
    final_return: tuple[float, float]
    mean_return: tuple[float, float]
    auc: tuple[float, float] | None
    final_normalised_return: tuple[float, float] | None
    final_agreement: tuple[float, float] | None
    reached: list[int]
    """Episodes to the teacher's path of the robots that got there."""
    path_measured: bool
    labels: tuple[float, float]
    queries: tuple[float, float]
    attention_requests: tuple[float, float]
    model_labels: tuple[float, float]
    hazards: tuple[float, float]
    final_acting_agreement: tuple[float, float] | None = None
    acting_reached: list[int] = field(default_factory=list)
    """Episodes to the teacher's path, by the acting policy, of the robots that got there."""

    @property
    def median_to_path(self) -> float | None:
        """Median episodes to the teacher's path over the robots that got there."""
        return float(np.median(self.reached)) if self.reached else None

    def reached_text(self) -> str:
        """'12 (2/3)', 'never (0/3)', or 'n/a' when it cannot be measured."""
        return _reached_text(self.reached, self.robots, self.path_measured)

    def acting_reached_text(self) -> str:
        """reached_text of the acting policy; 'n/a' where no robot's episodes carry one."""
        return _reached_text(
            self.acting_reached, self.robots, self.final_acting_agreement is not None
        )


def _reached_text(reached: list[int], robots: int, measured: bool) -> str:
    if not measured:
        return "n/a"
    if not reached:
        return f"never (0/{robots})"
    return f"{np.median(reached):.0f} ({len(reached)}/{robots})"


def summarise_condition(robots: Sequence[RobotMeasures]) -> ConditionMeasures:
    """Mean ± std (population) across the robots of a group (at least one)."""
    if not robots:
        raise ValueError("no robots to summarise")

    def stats(name: str) -> tuple[float, float]:
        result = mean_std([float(getattr(r, name)) for r in robots])
        assert result is not None
        return result

    return ConditionMeasures(
        robots=len(robots),
        episodes=float(np.mean([r.episodes for r in robots])),
        final_return=stats("final_return"),
        mean_return=stats("mean_return"),
        auc=mean_std_of_all([r.auc for r in robots]),
        final_normalised_return=mean_std_of_all([r.final_normalised_return for r in robots]),
        final_agreement=mean_std_of_all([r.final_agreement for r in robots]),
        reached=[
            r.episodes_to_teacher_path for r in robots if r.episodes_to_teacher_path is not None
        ],
        path_measured=all(r.path_measured for r in robots),
        labels=stats("labels"),
        queries=stats("queries"),
        attention_requests=stats("attention_requests"),
        model_labels=stats("model_labels"),
        hazards=stats("hazards"),
        final_acting_agreement=mean_std_of_all([r.final_acting_agreement for r in robots]),
        acting_reached=[
            r.acting_episodes_to_path for r in robots if r.acting_episodes_to_path is not None
        ],
    )


def pareto_front(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the points (effort, performance) no other point beats: effort no higher and
    performance no lower, one of them strictly. Sorted by effort."""
    front = []
    for i, (x, y) in enumerate(points):
        dominated = any(
            (ox <= x and oy >= y) and (ox < x or oy > y)
            for j, (ox, oy) in enumerate(points)
            if j != i
        )
        if not dominated:
            front.append(i)
    return sorted(front, key=lambda i: (points[i][0], -points[i][1]))


# ------------------------------------------------------------------------------------------
# Learning curves
# ------------------------------------------------------------------------------------------


def smoothing_window(length: int) -> int:
    """The moving average's window for a curve of `length` episodes."""
    return max(1, length // SMOOTHING_STEPS)


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average (shorter at the start)."""
    values = np.asarray(values, dtype=float)
    if window <= 1:
        return values
    cumsum = np.cumsum(np.insert(values, 0, 0.0))
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(0, idx - window)
    return np.asarray((cumsum[idx] - cumsum[lo]) / (idx - lo))


@dataclass(frozen=True)
class Band:
    """A group's learning curve: x (1-based episodes), mean and std across robots of each
    robot's smoothed curve, all cut to the shortest robot's length."""

    x: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    raw: np.ndarray
    """The curves as given (robots × episodes), cut to the same length."""


def curve_band(curves: Sequence[Sequence[float]]) -> Band:
    """Mean ± std across robots of their smoothed curves (at least one curve)."""
    length = min(len(c) for c in curves)
    raw = np.array([list(c[:length]) for c in curves], dtype=float)
    window = smoothing_window(length)
    smoothed = np.array([smooth(c, window) for c in raw])
    return Band(np.arange(1, length + 1), smoothed.mean(axis=0), smoothed.std(axis=0), raw)


# ------------------------------------------------------------------------------------------
# A teacher's limited time (docs/measures.md, "A teacher's limited time")
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FleetMeasures:
    """One teacher of limited time and the robots it served, in the fleet's actions."""

    robots: int
    requests: int
    """Attention requests and plain queries queued for the teacher."""
    granted: int
    expired: int
    """Queued items the teacher never served: expired (an interrupted study's items still
    queued at its end are neither granted nor expired)."""
    wait_mean: float | None
    """Mean actions from a granted item's request to its grant."""
    wait_median: float | None
    wait_max: int | None
    teacher_actions: int
    """The teacher's busy time: granted requests from grant to release, plain queries' answers."""
    fleet_actions: int
    """The fleet's time: the latest robot's clock at its end (its actions and its waits)."""
    idle_share: float | None
    """The share of the fleet's time the teacher was not busy."""
    labels: int
    """Answers the teacher gave (labels, the fleet's)."""
    auc_mean: float | None
    """The fleet's mean AUC (over its robots)."""
    auc_per_label: float | None
    """Fleet mean AUC per teacher label."""
    auc_per_kaction: float | None
    """Fleet mean AUC per 1,000 actions of the teacher's busy time."""


def measure_fleet(
    items: Sequence[Any], teacher_actions: int, fleet_actions: int, aucs: Sequence[float | None]
) -> FleetMeasures:
    """A teacher's log (items with `outcome`, `arrival`, `decided`, `answers`), its busy time,
    the fleet's time and its robots' AUCs."""
    waits = [
        int(_get(i, "decided")) - int(_get(i, "arrival"))
        for i in items
        if _get(i, "outcome") == "granted"
    ]
    labels = sum(int(_get(i, "answers", 0)) for i in items)
    known = [float(a) for a in aucs if a is not None]
    auc = float(np.mean(known)) if known and len(known) == len(aucs) else None
    idle = None if fleet_actions <= 0 else max(0.0, 1.0 - teacher_actions / fleet_actions)
    return FleetMeasures(
        robots=len(aucs),
        requests=len(items),
        granted=len(waits),
        expired=sum(_get(i, "outcome") == "expired" for i in items),
        wait_mean=float(np.mean(waits)) if waits else None,
        wait_median=float(np.median(waits)) if waits else None,
        wait_max=max(waits) if waits else None,
        teacher_actions=teacher_actions,
        fleet_actions=fleet_actions,
        idle_share=idle,
        labels=labels,
        auc_mean=auc,
        auc_per_label=None if auc is None or labels == 0 else auc / labels,
        auc_per_kaction=(
            None if auc is None or teacher_actions == 0 else 1000.0 * auc / teacher_actions
        ),
    )
