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

The in-process engine (`amps/inprocess.py`, `LocalTeam`) holds the robots at those points.
Over the bus (`FleetDesk`, in the oracle service) each robot keeps its own fleet clock: it
stamps its queries, requests, releases and value snapshots with it, publishes it every few
actions (`RobotClock`), and takes the time it goes on from the teacher's answer, grant or
release. The oracle knows each robot's clock only as far as the robot has said, a lower bound:
so it decides later in wall time than the in-process engine, but the same, whatever order the
robots' messages reach it in (a robot's own messages keep their order).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    FeedbackLabel,
    FeedbackQuery,
    FleetItem,
    FleetLog,
    FleetProgress,
    Message,
    RobotClock,
)
from schemas.study import FleetMember, TeacherSpec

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
        in (None when free): it releases it at that time or later. At most one item is granted
        a call: its robot then goes on, and may ask before the next item's time, so the caller
        calls again with that robot's new clock among the others."""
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
            break  # its robot goes on from here: it may ask before the next item's time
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
        at = max(at, item.decided)  # a release sent before the grant came (the robot gave up)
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

    @classmethod
    def of(
        cls, teacher: str, robots: list[str], shared: SharedTeacher, fleet_actions: int
    ) -> FleetRecord:
        """The record of `shared`, its items by the time they were made (then the robots'
        order): the order in which they reached the teacher is the engine's, not the study's."""
        items = sorted(shared.log, key=lambda item: (item.arrival, item.order))
        return cls(teacher, robots, items, shared.busy, fleet_actions)

    def message(self) -> FleetLog:
        return FleetLog(
            teacher=self.teacher,
            robots=self.robots,
            items=[FleetItem(**vars(item)) for item in self.items],
            teacher_actions=self.teacher_actions,
            fleet_actions=self.fleet_actions,
        )

    @classmethod
    def from_message(cls, log: FleetLog) -> FleetRecord:
        items = [Item(**item.model_dump()) for item in log.items]
        return cls(log.teacher, list(log.robots), items, log.teacher_actions, log.fleet_actions)


DECISIONS_KEPT = 4_096
"""The last decisions a teacher of limited time remembers, for a query or request sent again."""

Answer = Callable[[FeedbackQuery], FeedbackLabel]
"""The oracle's label for a query (desk.answer with the robot's labeller)."""


class FleetDesk:
    """A teacher of limited time over the bus: the queue (`SharedTeacher`), fed by the robots'
    messages in the order they arrive, deciding only what no message still on its way can
    change. Pure: each `on_*` returns the messages to publish (labels, grants, releases)."""

    def __init__(self, spec: TeacherSpec, members: list[FleetMember], answer: Answer) -> None:
        self.spec, self.answer = spec, answer
        self.robots = [member.robot for member in members]
        self.shared = SharedTeacher(spec, sharers={m.robot: m.sharers for m in members})
        self.order = {robot: i for i, robot in enumerate(self.robots)}
        self.clock: dict[str, int] = {m.robot: m.start for m in members}
        """Each robot's fleet clock as far as it has said (or been told): a lower bound."""
        self.done: set[str] = set()
        self.queued: dict[str, tuple[Item, FeedbackQuery | None]] = {}
        """Robots waiting in the queue: their item, and a plain query's query."""
        self.labelled: dict[str, int] = dict.fromkeys(self.robots, 0)
        """Labels given to each robot (answers with a label; `SharedTeacher.labels` counts
        every answer)."""
        self.decided: OrderedDict[str, Message] = OrderedDict()
        """The last decisions by request or query id: one asked again gets the same."""

    @property
    def answer_actions(self) -> int:
        return self.shared.answer_actions

    def _member(self, robot: str) -> None:
        if robot not in self.clock:
            raise ValueError(f"robot {robot!r} is not one of the robots that share this teacher")

    def _seen(self, robot: str, fleet_time: int | None) -> None:
        if fleet_time is not None and robot in self.clock:
            self.clock[robot] = max(self.clock[robot], fleet_time)

    def _remember(self, item_id: str, message: Message) -> None:
        self.decided[item_id] = message
        if len(self.decided) > DECISIONS_KEPT:
            self.decided.popitem(last=False)

    def _label(self, query: FeedbackQuery, at: int) -> FeedbackLabel:
        label = self.answer(query).model_copy(update={"fleet_time": at})
        self.labelled[query.robot] = self.labelled.get(query.robot, 0) + (label.label is not None)
        self._remember(query.query_id, label)
        return label

    def on_clock(self, clock: RobotClock) -> list[Message]:
        self._seen(clock.robot, clock.fleet_time)
        if clock.done and clock.robot in self.clock:
            self.done.add(clock.robot)
        return self.settle()

    def on_done(self, robot: str) -> list[Message]:
        """The robot finished (or failed): it asks nothing more."""
        if robot in self.clock:
            self.done.add(robot)
        return self.settle()

    def _arrival(
        self, robot: str, item_id: str, fleet_time: int | None
    ) -> tuple[list[Message] | None, int]:
        """A query or request coming in: for one sent again (its robot waited long), what was
        decided of it, nothing while it waits or is served (None when it is new); and the fleet
        time it was made at (the robot's clock as last said, if it does not say), noted."""
        self._member(robot)
        at = self.clock[robot] if fleet_time is None else fleet_time
        again = self.decided.get(item_id)
        if again is not None:
            return [again], at
        waiting, serving = self.queued.get(robot), self.shared.serving
        if (waiting is not None and waiting[0].item_id == item_id) or (
            serving is not None and serving.item_id == item_id
        ):
            return [], at
        self._seen(robot, at)
        return None, at

    def on_query(self, query: FeedbackQuery) -> list[Message]:
        robot = query.robot
        again, at = self._arrival(robot, query.query_id, query.fleet_time)
        if again is not None:
            return again
        serving = self.shared.serving
        if serving is not None and query.request_id == serving.item_id:
            done = at + self.answer_actions
            label = self._label(query, done)
            self.shared.answered(serving)
            self.clock[robot] = max(self.clock[robot], done)
            return [label]
        if self.spec.attending(query.total_steps, query.condition):
            out = self._abandon(robot, at)
            queued = Item(robot, "query", at, 0.0, self.order[robot], query.query_id)
            self.shared.arrive(queued)
            self.queued[robot] = (queued, query)
            return out + self.settle()
        return [*self._abandon(robot, at), self._label(query, at)]

    def on_request(self, request: AttentionRequest) -> list[Message]:
        robot = request.robot
        again, at = self._arrival(robot, request.request_id, request.fleet_time)
        if again is not None:
            return again
        if not self.spec.attending(request.total_steps, request.condition):
            away = AttentionRelease(
                request_id=request.request_id,
                robot=robot,
                by=self.spec.name,
                reason="away",
                fleet_time=at,
            )
            self._remember(request.request_id, away)
            return [*self._abandon(robot, at), away]
        out = self._abandon(robot, at)
        queued = Item(
            robot, "request", at, request.confidence, self.order[robot], request.request_id
        )
        self.shared.arrive(queued)
        self.queued[robot] = (queued, None)
        return out + self.settle()

    def _abandon(self, robot: str, at: int) -> list[Message]:
        """A robot that asks anew while its last item still waits has given up waiting for it
        (it waited longer than a repeatable run waits): that item expires where it asks now."""
        waiting = self.queued.get(robot)
        if waiting is None:
            return []
        item = waiting[0]
        self.shared.queue.remove(item)
        item.outcome, item.decided = "expired", max(item.arrival, at)
        return [self._tell(item)]

    def on_release(self, release: AttentionRelease) -> list[Message]:
        """The robot is done with its granted request, or gave up waiting for one."""
        serving = self.shared.serving
        self._seen(release.robot, release.fleet_time)
        if serving is not None and release.request_id == serving.item_id:
            end = release.fleet_time
            self.shared.end(serving, self.clock[serving.robot] if end is None else end)
            return self.settle()
        waiting = self.queued.get(release.robot)
        if waiting is not None and waiting[0].item_id == release.request_id:
            at = self.clock[release.robot] if release.fleet_time is None else release.fleet_time
            return self._abandon(release.robot, at) + self.settle()
        return self.settle()

    def serving_clock(self) -> int | None:
        serving = self.shared.serving
        return None if serving is None else self.clock[serving.robot]

    def settle(self) -> list[Message]:
        """Every decision that can be made now, as the messages that tell the robots."""
        out: list[Message] = []
        while True:
            others = [
                self.clock[r] for r in self.robots if r not in self.done and r not in self.queued
            ]
            decided = self.shared.settle(min(others, default=INFINITE), self.serving_clock())
            if not decided:
                return out
            for item in decided:
                out.append(self._tell(item))

    def _tell(self, item: Item) -> Message:
        """The message that tells `item`'s robot what became of it; the robot goes on then."""
        queued, query = self.queued.pop(item.robot)
        assert queued is item and item.decided is not None
        robot, name = item.robot, self.spec.name
        message: Message
        if item.kind == "request":
            self.clock[robot] = max(self.clock[robot], item.decided)
            if item.outcome == "granted":
                message = AttentionGrant(
                    request_id=item.item_id, robot=robot, teacher=name, fleet_time=item.decided
                )
            else:
                message = AttentionRelease(
                    request_id=item.item_id,
                    robot=robot,
                    by=name,
                    reason="expired",
                    fleet_time=item.decided,
                )
            self._remember(item.item_id, message)
            return message
        assert query is not None
        if item.outcome == "granted":
            done = item.decided + self.answer_actions
            self.clock[robot] = max(self.clock[robot], done)
            return self._label(query, done)
        self.clock[robot] = max(self.clock[robot], item.decided)
        unanswered = FeedbackLabel(
            query_id=query.query_id,
            robot=robot,
            teacher=name,
            state=query.state,
            action=query.action,
            label=None,
            delay_actions=self.spec.delay_actions,
            attending=False,
            fleet_time=item.decided,
        )
        self._remember(query.query_id, unanswered)
        return unanswered

    def progress(self) -> FleetProgress:
        """How far each robot has got: the earliest fleet time it can next receive a label."""
        serving = self.serving_clock()
        progress: list[int | None] = []
        for robot in self.robots:
            queued = self.queued.get(robot)
            if robot in self.done:
                progress.append(None)
            elif queued is not None:
                bound = self.shared.lower_bound(queued[0], serving)
                progress.append(int(bound))
            else:
                progress.append(self.clock[robot])
        return FleetProgress(
            teacher=self.spec.name,
            robots=self.robots,
            progress=progress,
            labels=[self.labelled.get(robot, 0) for robot in self.robots],
        )

    def record(self) -> FleetRecord:
        return FleetRecord.of(
            self.spec.name, self.robots, self.shared, max(self.clock.values(), default=0)
        )
