"""A teacher's limited time (`[teacher] answer_actions`): ONE oracle shared by many robots.

Pure, no bus. The teacher serves one robot at a time from a queue of attention requests and
plain queries (those outside a request), by an allocation policy (`TeacherSpec.allocation`).
Time is the fleet's action clock: a robot's clock is its actions plus the actions' worth of
time it waited for the teacher, so ten robots that never wait step in lockstep, and a robot
that waits falls into step again at the time it is served.

- A request or plain query made at fleet time T enters the queue at T; the robot waits.
- The teacher decides at D, the first time it is free with something queued, among the items
  made by D, and only once no robot can still add one made by D: every robot not waiting in
  the queue is past D (conservative synchronisation; `decidable`). So what it decides does not
  depend on which thread ran first.
- A granted request holds the teacher until its robot releases it; every answer in it takes
  the teacher `answer_actions`, and the robot waits for each. A granted plain query holds it for
  one answer. An item still queued `expire_actions` after it was made expires: its robot goes on
  without the teacher (a request: asks again later).

The in-process engine (`amps/inprocess.py`, `LocalTeam`) holds the robots at those points; the
oracle service refuses the setting (robots over the bus do not tell the oracle their waits).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from schemas.study import TeacherSpec

LIMITED_TIME_OVER_PROCESSES = (
    "teacher.answer_actions (a teacher's limited time) runs in one process only: use "
    "--engine inprocess (over the bus the robots do not tell the oracle their waits)"
)
"""Why the oracle service, and `amps run --engine processes`, refuse a teacher of limited time."""

Outcome = Literal["queued", "granted", "expired"]
INFINITE = math.inf


@dataclass
class Item:
    """A request (or plain query) in the teacher's queue."""

    robot: str
    kind: Literal["request", "query"]
    arrival: int
    """Fleet time it was made."""
    confidence: float
    """The asking robot's model's confidence (a plain query: 0)."""
    order: int
    """The robot's place in the study (ties)."""
    item_id: str
    outcome: Outcome = "queued"
    decided: int | None = None
    """Fleet time it was granted, or expired."""
    answers: int = 0
    ended: int | None = None
    """Fleet time the teacher was done with it (granted)."""

    @property
    def wait(self) -> int | None:
        """Actions from the request to its grant (or its expiry)."""
        return None if self.decided is None else self.decided - self.arrival


@dataclass
class SharedTeacher:
    """The teacher's queue, whom it serves, and its log (every item, in the order made)."""

    spec: TeacherSpec
    sharers: dict[str, int] = field(default_factory=dict)
    """Per robot, how many robots learn from a label it is given (its model's team)."""
    queue: list[Item] = field(default_factory=list)
    serving: Item | None = None
    """The granted request the teacher is in, until its robot releases it."""
    free_since: int = 0
    """When the teacher last became free (with no one served)."""
    last_grant: dict[str, int] = field(default_factory=dict)
    labels: dict[str, int] = field(default_factory=dict)
    """The teacher's labels each robot has had (answers given)."""
    log: list[Item] = field(default_factory=list)
    busy: int = 0
    """Fleet actions the teacher spent serving (granted requests from grant to release, and
    plain queries' answers)."""

    @property
    def answer_actions(self) -> int:
        return self.spec.answer_actions or 0

    def arrive(self, item: Item) -> None:
        self.queue.append(item)
        self.log.append(item)

    def lower_bound(self, item: Item, clock_of_serving: int | None) -> int:
        """The earliest fleet time `item`'s robot can next receive a label (or act again)."""
        teacher = self.free_since if clock_of_serving is None else clock_of_serving
        return min(item.arrival + self.spec.expire_actions, max(item.arrival, teacher))

    def rank(self, item: Item) -> tuple[float, ...]:
        """The allocation policy's key: the smallest is served first."""
        policy = self.spec.allocation
        ties = (float(item.arrival), float(item.order))
        if policy == "least_confident":
            return (item.confidence, *ties)
        if policy == "longest_waiting":
            return (float(self.last_grant.get(item.robot, -1)), *ties)
        if policy == "value":
            value = (1.0 - item.confidence) * self.sharers.get(item.robot, 1)
            return (-value / (1.0 + self.labels.get(item.robot, 0)), *ties)
        return ties

    def settle(self, earliest_other: float, clock_of_serving: int | None) -> list[Item]:
        """Make every decision that can be made now; the items decided, in order.

        `earliest_other`: the smallest fleet clock of the robots that are not waiting in the
        queue and not done (they may still queue an item made at that time or later; infinite
        if none). `clock_of_serving`: the fleet clock of the robot whose request the teacher is
        in (None when free): it releases it at that time or later."""
        decided: list[Item] = []
        expire = self.spec.expire_actions
        while self.queue:
            if self.serving is not None:
                assert clock_of_serving is not None
                late = [i for i in self.queue if i.arrival + expire < clock_of_serving]
                if not late:
                    break
                for item in late:  # the teacher is in another's request past their expiry
                    self._expire(item)
                    decided.append(item)
                continue
            at = max(self.free_since, min(i.arrival for i in self.queue))
            late = [i for i in self.queue if i.arrival + expire < at]
            if late:
                for item in late:
                    self._expire(item)
                    decided.append(item)
                break  # their robots go on from their expiry: earlier than `at`
            if not at < earliest_other:
                break
            ready = [i for i in self.queue if i.arrival <= at]
            chosen = min(ready, key=self.rank)
            self.queue.remove(chosen)
            chosen.outcome, chosen.decided = "granted", at
            self.last_grant[chosen.robot] = at
            if chosen.kind == "request":
                self.serving = chosen
            else:
                self.answered(chosen)
                self.end(chosen, at + self.answer_actions)
            decided.append(chosen)
            if self.serving is not None:
                break
        return decided

    def _expire(self, item: Item) -> None:
        self.queue.remove(item)
        item.outcome, item.decided = "expired", item.arrival + self.spec.expire_actions

    def answered(self, item: Item) -> None:
        """The teacher gives one answer in `item` (its robot waits `answer_actions`)."""
        item.answers += 1
        self.labels[item.robot] = self.labels.get(item.robot, 0) + 1

    def end(self, item: Item, at: int) -> None:
        """The teacher is done with granted `item` at fleet time `at`."""
        assert item.decided is not None
        item.ended = at
        self.busy += at - item.decided
        self.free_since = max(self.free_since, at)
        if self.serving is item:
            self.serving = None


@dataclass(frozen=True)
class FleetRecord:
    """What a teacher of limited time did in a study: its log and its time, and the fleet's."""

    teacher: str
    robots: list[str]
    items: list[Item]
    teacher_actions: int
    fleet_actions: int
