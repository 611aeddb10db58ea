"""The console's bookkeeping: the queue of attention requests, the queries awaiting a label, the
robots at a glance and the distractor task. Pure Python: no Textual, no Zenoh.

Every method that changes what the teacher has told the robots returns the messages to publish;
the caller publishes them. A query is answered at most once, so a key pressed twice never gives
two labels.
"""

from __future__ import annotations

import random
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    DistractorAnswer,
    EpisodeSummary,
    FeedbackLabel,
    FeedbackQuery,
    FeedbackValue,
    Message,
    ReleaseReason,
    RobotStatus,
    TeacherStatus,
)

QueuePolicy = Literal["arrival", "confidence", "waiting"]
QUEUE_POLICIES: tuple[QueuePolicy, ...] = ("arrival", "confidence", "waiting")
"""arrival: first come first served; confidence: least confident robot first; waiting: the robot
that has waited longest in all (this request and its earlier ones) first."""

RequestStatus = Literal["pending", "active", "done", "expired", "skipped", "cancelled", "away"]
"""pending: queued; active: granted, being served; the rest: how it ended (an AttentionRelease
reason, or "expired" when the robot's wait ran out without its release reaching us)."""

SPARK_BARS = "▁▂▃▄▅▆▇█"
ANSWERED_KEEP = 10_000
"""Answered query ids remembered, to refuse a second label for one query."""


def sparkline(values: list[float] | deque[float], width: int | None = None) -> str:
    """Values as a line of block characters, scaled between their min and max."""
    data = list(values)[-width:] if width else list(values)
    if not data:
        return ""
    low, high = min(data), max(data)
    span = high - low
    if span <= 0:
        return SPARK_BARS[len(SPARK_BARS) // 2] * len(data)
    top = len(SPARK_BARS) - 1
    return "".join(SPARK_BARS[round((v - low) / span * top)] for v in data)


@dataclass
class RequestEntry:
    """One attention request as the console knows it."""

    request: AttentionRequest
    arrived_at: float
    status: RequestStatus = "pending"
    granted_at: float | None = None
    ended_at: float | None = None
    queries_seen: int = 0
    labels_given: int = 0

    @property
    def robot(self) -> str:
        return self.request.robot

    @property
    def request_id(self) -> str:
        return self.request.request_id

    def waited(self, now: float) -> float:
        """Seconds the robot waited for a grant (so far, if it still waits)."""
        end = self.granted_at or self.ended_at or now
        return max(0.0, end - self.arrived_at)

    def time_left(self, now: float) -> float:
        """Seconds until the robot gives up waiting."""
        return max(0.0, self.arrived_at + self.request.wait_s - now)


@dataclass
class RobotGlance:
    """What the robots-at-a-glance table shows of one robot."""

    robot: str
    condition: str = ""
    phase: str = ""
    episode: int | None = None
    episodes_total: int | None = None
    returns: deque[float] = field(default_factory=lambda: deque(maxlen=40))
    labels_given: int = 0
    queries_seen: int = 0
    waited_s: float = 0.0
    """Time this robot waited in requests that have ended."""
    total_steps: int = 0
    last_summary_id: str | None = None


@dataclass
class OpenQuery:
    query: FeedbackQuery
    arrived_at: float


@dataclass
class Problem:
    """One arithmetic problem of the distractor task."""

    text: str
    expected: int
    started_at: float
    started_mono: float
    teaching_at_start: float


@dataclass
class DistractorStats:
    answered: int = 0
    correct: int = 0
    time_on_task_s: float = 0.0


class Distractor:
    """A stream of small arithmetic problems (the other work a busy teacher does)."""

    def __init__(
        self,
        teacher: str,
        seed: int = 0,
        max_operand: int = 99,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
    ) -> None:
        self.teacher = teacher
        self.rng = random.Random(seed)
        self.max_operand = max(2, max_operand)
        self.clock = clock
        self.wall = wall
        self.stats = DistractorStats()
        self.current = self.new_problem(0.0)

    def new_problem(self, teaching_s: float) -> Problem:
        op = self.rng.choice("+-×")
        top = self.max_operand
        if op == "×":
            a, b = self.rng.randint(2, min(12, top)), self.rng.randint(2, min(12, top))
            expected = a * b
        else:
            a, b = self.rng.randint(2, top), self.rng.randint(2, top)
            if op == "-" and b > a:
                a, b = b, a
            expected = a + b if op == "+" else a - b
        self.current = Problem(
            text=f"{a} {op} {b}",
            expected=expected,
            started_at=self.wall(),
            started_mono=self.clock(),
            teaching_at_start=teaching_s,
        )
        return self.current

    def answer(self, value: int, teaching_s: float) -> DistractorAnswer:
        """Record the answer to the current problem and show the next one."""
        problem = self.current
        now_mono = self.clock()
        teaching = max(0.0, teaching_s - problem.teaching_at_start)
        on_task = max(0.0, now_mono - problem.started_mono - teaching)
        record = DistractorAnswer(
            teacher=self.teacher,
            problem=problem.text,
            expected=problem.expected,
            answer=value,
            correct=value == problem.expected,
            started_at=problem.started_at,
            answered_at=self.wall(),
            teaching_s=teaching,
            time_on_task_s=on_task,
        )
        self.stats.answered += 1
        self.stats.correct += record.correct
        self.stats.time_on_task_s += on_task
        self.new_problem(teaching_s)
        return record


class ConsoleState:
    """Queue, queries and robots of one teacher's console."""

    def __init__(
        self,
        teacher: str,
        policy: QueuePolicy = "arrival",
        auto_next: bool = False,
        expired_keep: int = 8,
        returns_keep: int = 40,
        grace_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.teacher = teacher
        self.policy: QueuePolicy = policy
        self.auto_next = auto_next
        self.expired_keep = expired_keep
        self.returns_keep = returns_keep
        self.grace_s = grace_s
        self.clock = clock
        self.present = True
        self.requests: OrderedDict[str, RequestEntry] = OrderedDict()
        self.active_id: str | None = None
        self.request_query: dict[str, OpenQuery] = {}
        """The latest unanswered query of each granted request, by request id."""
        self.latest_query: dict[str, OpenQuery] = {}
        """The latest unanswered query not part of a request, by robot."""
        self.answered: OrderedDict[str, None] = OrderedDict()
        self.robots: dict[str, RobotGlance] = {}
        self.watching: str | None = None
        self.labels_given = 0
        self.stray_queries = 0
        self.serving_s = 0.0
        self._serving_since: float | None = None

    # -- robots -----------------------------------------------------------------------------
    def glance(self, robot: str) -> RobotGlance:
        if robot not in self.robots:
            self.robots[robot] = RobotGlance(robot, returns=deque(maxlen=self.returns_keep))
        return self.robots[robot]

    def on_episode(self, summary: EpisodeSummary) -> None:
        g = self.glance(summary.robot)
        if summary.summary_id == g.last_summary_id or (
            g.episode is not None and summary.episode < g.episode
        ):
            return  # an older one, or the same one sent again after a lost link
        g.last_summary_id = summary.summary_id
        g.condition = summary.condition
        g.episode = summary.episode
        g.episodes_total = summary.episodes_total
        g.total_steps = max(g.total_steps, summary.total_steps)
        g.returns.append(summary.return_)

    def learn_condition(self, robot: str, condition: str) -> RobotGlance:
        """The robot's glance, with its condition as soon as any message names it (a query or an
        attention request, before its first episode ends)."""
        g = self.glance(robot)
        if condition:
            g.condition = condition
        return g

    def on_robot_status(self, status: RobotStatus) -> None:
        g = self.glance(status.robot)
        g.phase = status.phase
        g.episodes_total = status.episodes_total or g.episodes_total
        if status.phase in ("done", "failed"):
            self.latest_query.pop(status.robot, None)

    def pending_for(self, robot: str) -> int:
        return sum(1 for e in self.requests.values() if e.robot == robot and e.status == "pending")

    # -- requests ---------------------------------------------------------------------------
    def on_request(self, request: AttentionRequest) -> list[Message]:
        """Queue a request (once); with auto_next, a present idle teacher grants it at once."""
        if request.request_id in self.requests:
            return []
        self.learn_condition(request.robot, request.condition)
        self.requests[request.request_id] = RequestEntry(request, arrived_at=self.clock())
        self._prune()
        return self._auto()

    def on_release(self, release: AttentionRelease) -> list[Message]:
        """A request ended (the robot is done or gave up, or a teacher skipped it)."""
        entry = self.requests.get(release.request_id)
        if entry is None or entry.status not in ("pending", "active"):
            return []
        self._end(entry, release.reason)
        return self._auto()

    def on_grant(self, grant: AttentionGrant) -> None:
        """Another teacher took a request: it leaves this queue."""
        if grant.teacher == self.teacher:
            return
        entry = self.requests.get(grant.request_id)
        if entry is not None and entry.status == "pending":
            self._end(entry, "cancelled")

    def _end(self, entry: RequestEntry, status: RequestStatus) -> None:
        now = self.clock()
        g = self.glance(entry.robot)
        g.waited_s += entry.waited(now)
        entry.status = status
        entry.ended_at = now
        self.request_query.pop(entry.request_id, None)
        if self.active_id == entry.request_id:
            self.active_id = None
            self._stop_serving(now)

    def expire_overdue(self) -> bool:
        """Mark pending requests whose robot has surely stopped waiting; True if any."""
        now = self.clock()
        changed = False
        for entry in list(self.requests.values()):
            overdue = now > entry.arrived_at + entry.request.wait_s + self.grace_s
            if entry.status == "pending" and overdue:
                self._end(entry, "expired")
                changed = True
        return changed

    def queue(self) -> list[RequestEntry]:
        """Pending requests in the order the teacher's policy serves them."""
        now = self.clock()
        pending = [e for e in self.requests.values() if e.status == "pending"]
        if self.policy == "confidence":
            pending.sort(key=lambda e: (e.request.confidence, e.arrived_at))
        elif self.policy == "waiting":
            pending.sort(
                key=lambda e: (-(self.glance(e.robot).waited_s + e.waited(now)), e.arrived_at)
            )
        else:
            pending.sort(key=lambda e: e.arrived_at)
        return pending

    def expired(self) -> list[RequestEntry]:
        """Recently expired requests, newest first."""
        gone = [e for e in self.requests.values() if e.status == "expired"]
        gone.sort(key=lambda e: e.ended_at or 0.0, reverse=True)
        return gone[: self.expired_keep]

    @property
    def active(self) -> RequestEntry | None:
        return self.requests.get(self.active_id) if self.active_id else None

    def take_next(self) -> list[Message]:
        """Grant the first request of the queue, if the teacher is present and free."""
        if not self.present or self.active_id is not None:
            return []
        queue = self.queue()
        if not queue:
            return []
        entry = queue[0]
        now = self.clock()
        entry.status = "active"
        entry.granted_at = now
        self.active_id = entry.request_id
        self._serving_since = now
        return [
            AttentionGrant(request_id=entry.request_id, robot=entry.robot, teacher=self.teacher)
        ]

    def _auto(self) -> list[Message]:
        return self.take_next() if self.auto_next else []

    def _prune(self, keep: int = 500) -> None:
        while len(self.requests) > keep:
            oldest = next(iter(self.requests.values()))
            if oldest.status in ("pending", "active"):
                break
            self.requests.popitem(last=False)

    # -- presence ---------------------------------------------------------------------------
    def set_present(self, present: bool) -> list[Message]:
        """Switch present/away. Going away ends the request being served (reason "away")."""
        if present == self.present:
            return []
        self.present = present
        out: list[Message] = []
        entry = self.active
        if not present and entry is not None:
            out.append(self._release(entry, "away"))
        if present:
            out += self._auto()
        return out

    def _release(self, entry: RequestEntry, reason: ReleaseReason) -> AttentionRelease:
        self._end(entry, reason)
        return AttentionRelease(
            request_id=entry.request_id, robot=entry.robot, by=self.teacher, reason=reason
        )

    def _stop_serving(self, now: float) -> None:
        if self._serving_since is not None:
            self.serving_s += now - self._serving_since
            self._serving_since = None

    def teaching_s(self) -> float:
        """Time spent serving requests so far."""
        since = self._serving_since
        return self.serving_s + (self.clock() - since if since is not None else 0.0)

    def status(self) -> TeacherStatus:
        entry = self.active
        return TeacherStatus(
            teacher=self.teacher,
            present=self.present,
            serving=entry.robot if entry else None,
            queue_length=len(self.queue()),
        )

    def status_key(self) -> tuple[bool, str | None, int]:
        """What a TeacherStatus says; publish again when it changes."""
        entry = self.active
        return (self.present, entry.robot if entry else None, len(self.queue()))

    # -- queries and labels -----------------------------------------------------------------
    def on_query(self, query: FeedbackQuery) -> bool:
        """Take in a robot's query; True if it changes what the teacher may be shown."""
        if query.query_id in self.answered:
            return False
        g = self.learn_condition(query.robot, query.condition)
        g.total_steps = max(g.total_steps, query.total_steps)
        g.queries_seen += 1
        open_query = OpenQuery(query, self.clock())
        if query.request_id is None:
            self.latest_query[query.robot] = open_query
            return True
        entry = self.requests.get(query.request_id)
        if entry is None or query.request_id != self.active_id:
            self.stray_queries += 1
            return False
        entry.queries_seen += 1
        self.request_query[query.request_id] = open_query
        return True

    def current_query(self) -> FeedbackQuery | None:
        """The query to show: the served request's, else the watched robot's latest, else the
        oldest robot's latest."""
        if self.active_id is not None:
            open_query = self.request_query.get(self.active_id)
            return open_query.query if open_query else None
        if self.watching is not None:
            open_query = self.latest_query.get(self.watching)
            return open_query.query if open_query else None
        if not self.latest_query:
            return None
        return min(self.latest_query.values(), key=lambda q: q.arrived_at).query

    def label(self, value: FeedbackValue | None, query_id: str | None) -> FeedbackLabel | None:
        """Label the query shown (its id), once. None when away, or nothing is there to label."""
        query = self.current_query()
        if not self.present or query is None or query_id is None or query.query_id != query_id:
            return None
        self._mark_answered(query)
        if query.request_id is not None:
            entry = self.requests.get(query.request_id)
            if entry is not None and value is not None:
                entry.labels_given += 1
        if value is not None:
            self.labels_given += 1
            self.glance(query.robot).labels_given += 1
        return FeedbackLabel(
            query_id=query.query_id,
            robot=query.robot,
            teacher=self.teacher,
            state=query.state,
            action=query.action,
            label=value,
        )

    def _mark_answered(self, query: FeedbackQuery) -> None:
        self.answered[query.query_id] = None
        while len(self.answered) > ANSWERED_KEEP:
            self.answered.popitem(last=False)
        if query.request_id is not None:
            self.request_query.pop(query.request_id, None)
        else:
            latest = self.latest_query.get(query.robot)
            if latest is not None and latest.query.query_id == query.query_id:
                del self.latest_query[query.robot]

    def skip(self, query_id: str | None) -> list[Message]:
        """Skip: the request being served, else the query shown (a label with no value), else
        the first request of the queue."""
        entry = self.active
        if entry is not None:
            return [self._release(entry, "skipped")]
        query = self.current_query()
        if query is not None and query_id == query.query_id:
            label = self.label(None, query_id)
            return [label] if label else []
        queue = self.queue()
        if queue:
            return [self._release(queue[0], "skipped")]
        return []

    def watch_next(self) -> str | None:
        """Cycle the watched robot through the robots known, then back to none."""
        names = sorted(self.robots)
        if not names:
            self.watching = None
        elif self.watching not in names:
            self.watching = names[0]
        else:
            i = names.index(self.watching)
            self.watching = names[i + 1] if i + 1 < len(names) else None
        return self.watching

    def cycle_policy(self) -> QueuePolicy:
        i = QUEUE_POLICIES.index(self.policy)
        self.policy = QUEUE_POLICIES[(i + 1) % len(QUEUE_POLICIES)]
        return self.policy
