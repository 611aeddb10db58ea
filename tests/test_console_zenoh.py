"""The console over in-process Zenoh: teaching real learners, the attention flow with fake
robots, garbage on its keys, and a lost bus."""

from __future__ import annotations

import asyncio
import contextlib
import queue
import random
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import zenoh
from textual.widgets import DataTable

from schemas import DecodeError, decode_any
from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    EpisodeSummary,
    FeedbackLabel,
    FeedbackQuery,
    Message,
    ReleaseReason,
    TeacherStatus,
)
from schemas.study import EnvSpec, LearnerParams, RobotRun
from services.bus import Bus, ZenohOptions
from services.learner.core import PolicyShapingAgent
from services.learner.service import run as run_learner
from services.teacher_console.app import TeacherConsole
from services.teacher_console.bridge import Bridge, Publisher, Sink
from services.teacher_console.settings import ConsoleSettings
from tests.conftest import BusFactory
from tests.helpers import WAIT_S, matching, wait_for
from tests.test_fuzz import PER_KEY, payloads, spray

pytestmark = pytest.mark.zenoh

TEACHER = "tutor"
SIZE = (120, 40)


class RecordingBridge(Bridge):
    """The real bridge, keeping every label it publishes."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.labels: list[FeedbackLabel] = []

    def publish(self, message: Message) -> bool:
        if isinstance(message, FeedbackLabel):
            self.labels.append(message)
        return super().publish(message)


def console(bus: Bus, **settings: Any) -> tuple[TeacherConsole, list[RecordingBridge]]:
    bridges: list[RecordingBridge] = []

    def link(sink: Sink) -> Publisher:
        bridge = RecordingBridge(bus, TEACHER, sink, check_period_s=0.1)
        bridges.append(bridge)
        bridge.start()
        return bridge

    app = TeacherConsole(ConsoleSettings(study="t", teacher=TEACHER, **settings), link)
    return app, bridges


async def wait_until(pilot: Any, done: Callable[[], bool], timeout: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout
    while not done():
        assert time.monotonic() < deadline, "timed out"
        await pilot.pause(0.01)


async def wait_heard(pilot: Any, bus: Bus, *keys: str) -> None:
    """Until `bus`'s session knows a subscriber to each of `keys` (the console's: Zenoh's
    matching status), so that what it publishes there reaches the console. What `bus` itself
    subscribes to does not tell, as its own subscribers match too; but the console knows
    those before anything `bus` publishes after declaring them (one link, in order)."""
    publishers = [bus.session.declare_publisher(key) for key in keys]
    try:
        await wait_until(pilot, lambda: all(matching(p) for p in publishers))
    finally:
        for publisher in publishers:
            publisher.undeclare()


async def teach(
    app: TeacherConsole, pilot: Any, done: Callable[[], bool], rng: random.Random
) -> list[str]:
    """Press a (approve) or d (disapprove) for every action shown, until `done`."""
    pressed: list[str] = []
    deadline = time.monotonic() + 60
    while not done():
        assert time.monotonic() < deadline, "learners did not finish"
        if app.shown_query_id is not None:
            key = "a" if rng.random() < 0.7 else "d"
            await pilot.press(key)
            pressed.append(key)
        else:
            await pilot.pause(0.002)
    return pressed


def test_console_teaches_real_learners(make_bus: BusFactory, sim_service: object) -> None:
    """Two policy-shaping learners taught by key presses: each Δ is exactly the labels pressed."""
    runs = [
        RobotRun(
            study="t",
            robot=f"ps-{i}",
            condition="policy_shaping",
            env=EnvSpec(id="amps/CautiousGrid-v0", kwargs={"max_episode_steps": 25}),
            learner=LearnerParams(label_timeout_s=30.0),
            episodes=2,
            seed=i,
            teacher=TEACHER,
        )
        for i in range(2)
    ]
    summaries: list[EpisodeSummary] = []
    observer = make_bus("launcher", "observer")
    observer.subscribe(observer.keys.episode("*"), EpisodeSummary, lambda m, _: summaries.append(m))
    app, bridges = console(make_bus("teacher", TEACHER))
    agents: dict[str, PolicyShapingAgent] = {}
    errors: list[BaseException] = []

    def work(spec: RobotRun) -> None:
        try:
            agents[spec.robot] = run_learner(make_bus("learner", spec.robot), spec)
        except BaseException as exc:  # re-raised in the test's thread
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(r,), daemon=True) for r in runs]

    async def drive() -> list[str]:
        async with app.run_test(size=SIZE) as pilot:
            await wait_until(pilot, lambda: app.connected)
            for t in threads:
                t.start()
            return await teach(
                app, pilot, lambda: not any(t.is_alive() for t in threads), random.Random(0)
            )

    pressed = asyncio.run(drive())
    if errors:
        raise errors[0]
    labels = bridges[0].labels
    assert len(labels) == len(pressed) > 20
    assert len({m.label_id for m in labels}) == len(labels)
    assert len({m.query_id for m in labels}) == len(labels)  # one label per query
    wait_for(lambda: len(summaries) >= sum(spec.episodes for spec in runs))  # all heard
    for spec in runs:
        agent = agents[spec.robot]
        expected = np.zeros_like(agent.delta)
        mine = [m for m in labels if m.robot == spec.robot]
        assert mine, f"{spec.robot} got no label"
        for m in mine:
            assert m.label is not None
            expected[m.state, m.action] += m.label
        np.testing.assert_array_equal(agent.delta, expected)
        episodes = [s for s in summaries if s.robot == spec.robot]
        assert len(episodes) == spec.episodes
        assert sum(s.labels_positive for s in episodes) == sum(m.label == 1 for m in mine)
        assert sum(s.labels_negative for s in episodes) == sum(m.label == -1 for m in mine)
        assert app.state.robots[spec.robot].labels_given == len(mine)


class FakeRobot:
    """A robot speaking the attention flow: request, wait for a grant, n queries, release."""

    def __init__(self, bus: Bus, name: str) -> None:
        self.bus = bus
        self.name = name
        self.grants: queue.Queue[AttentionGrant] = queue.Queue()
        self.labels: queue.Queue[FeedbackLabel] = queue.Queue()
        self.applied: Counter[str] = Counter()
        self.released: list[AttentionRelease] = []
        k = bus.keys
        bus.subscribe(k.grant("*", name), AttentionGrant, lambda m, _: self.grants.put(m))
        bus.subscribe(k.label("*", name), FeedbackLabel, lambda m, _: self.labels.put(m))
        bus.subscribe(
            k.attention_release(name), AttentionRelease, lambda m, _: self.released.append(m)
        )

    def ask(self, n: int, confidence: float, wait_s: float) -> tuple[str, list[int | None]]:
        """One request: returns how it ended and the labels received."""
        k = self.bus.keys
        req = AttentionRequest(
            robot=self.name, n_states=n, confidence=confidence, total_steps=1, wait_s=wait_s
        )
        self.bus.publish(k.attention_request(self.name), req)
        deadline = time.monotonic() + wait_s
        while True:
            try:
                grant = self.grants.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                self._release(req, "expired")
                return "expired", []
            if grant.request_id == req.request_id:
                break
        got: list[int | None] = []
        for i in range(n):
            q = FeedbackQuery(
                robot=self.name,
                episode=0,
                step=i,
                total_steps=i,
                state=i,
                action=1,
                action_name="right",
                request_id=req.request_id,
            )
            self.bus.publish(k.query(self.name), q)
            while True:
                if any(r.request_id == req.request_id for r in self.released):
                    return "skipped", got
                try:
                    label = self.labels.get(timeout=0.05)
                except queue.Empty:
                    continue
                self.applied[label.label_id] += 1
                if label.query_id == q.query_id:
                    got.append(label.label)
                    break
        self._release(req, "done")
        return "done", got

    def _release(self, req: AttentionRequest, reason: ReleaseReason) -> None:
        self.bus.publish(
            self.bus.keys.attention_release(self.name),
            AttentionRelease(
                request_id=req.request_id,
                robot=self.name,
                by=self.name,
                reason=reason,
            ),
        )


def test_attention_flow_with_fake_robots(make_bus: BusFactory) -> None:
    app, bridges = console(make_bus("teacher", TEACHER))
    robots = [FakeRobot(make_bus("learner", f"r{i}"), f"r{i}") for i in range(3)]
    statuses: list[TeacherStatus] = []
    robots[0].bus.subscribe(
        robots[0].bus.keys.teacher_status(TEACHER), TeacherStatus, lambda m, _: statuses.append(m)
    )
    outcomes: dict[str, tuple[str, list[int | None]]] = {}

    def ask(robot: FakeRobot, n: int, confidence: float, wait_s: float) -> None:
        outcomes[robot.name] = robot.ask(n, confidence, wait_s)

    async def drive() -> None:
        async with app.run_test(size=SIZE) as pilot:
            await wait_until(pilot, lambda: app.connected)
            for robot in robots:
                k = robot.bus.keys
                await wait_heard(
                    pilot, robot.bus, k.attention_request(robot.name), k.query(robot.name)
                )
            threads = [
                threading.Thread(target=ask, args=(robots[0], 3, 0.5, 20.0)),
                threading.Thread(target=ask, args=(robots[1], 1, 0.1, 20.0)),
                threading.Thread(target=ask, args=(robots[2], 1, 0.9, 0.5)),
            ]
            for t in threads:
                t.start()
            await wait_until(pilot, lambda: len(app.state.requests) == 3)
            await pilot.press("o")  # least confidence first: r1, then r0
            assert [e.robot for e in app.state.queue()][:2] == ["r1", "r0"]
            await pilot.press("n")
            await wait_until(pilot, lambda: app.shown_query_id is not None)
            await pilot.press("d", "d")
            await wait_until(pilot, lambda: app.state.active is None)
            await pilot.press("n")
            for _ in range(3):
                await wait_until(pilot, lambda: app.shown_query_id is not None)
                title = str(app.query_one("#active-title").render())
                assert "of 3" in title
                await pilot.press("a")
            await wait_until(pilot, lambda: not any(t.is_alive() for t in threads))
            await wait_until(pilot, lambda: app.state.active is None)
            assert [e.robot for e in app.state.expired()] == ["r2"]
            await wait_until(pilot, lambda: app.query_one("#expired", DataTable).row_count == 1)

    asyncio.run(drive())
    assert outcomes["r1"] == ("done", [-1])
    assert outcomes["r0"] == ("done", [1, 1, 1])
    assert outcomes["r2"] == ("expired", [])
    for robot in robots:
        assert all(count == 1 for count in robot.applied.values())
    assert len(bridges[0].labels) == 4
    assert any(s.serving == "r0" for s in statuses)


def test_skip_reaches_the_robot(make_bus: BusFactory) -> None:
    app, _ = console(make_bus("teacher", TEACHER))
    robot = FakeRobot(make_bus("learner", "r0"), "r0")
    outcome: list[tuple[str, list[int | None]]] = []

    async def drive() -> None:
        async with app.run_test(size=SIZE) as pilot:
            await wait_until(pilot, lambda: app.connected)
            k = robot.bus.keys
            await wait_heard(pilot, robot.bus, k.attention_request("r0"), k.query("r0"))
            t = threading.Thread(target=lambda: outcome.append(robot.ask(2, 0.2, 20.0)))
            t.start()
            await wait_until(pilot, lambda: bool(app.state.queue()))
            await pilot.press("n")
            await wait_until(pilot, lambda: app.shown_query_id is not None)
            await pilot.press("a", "s")
            await wait_until(pilot, lambda: not t.is_alive())

    asyncio.run(drive())
    assert outcome == [("skipped", [1])]
    assert [r.reason for r in robot.released if r.by == TEACHER] == ["skipped"]


def undecodable(rng: random.Random, n: int) -> list[bytes]:
    """`n` payloads that are no message of the protocol at all."""
    found: list[bytes] = []
    while len(found) < n:
        for payload in payloads(rng, n):
            try:
                decode_any(payload)
            except DecodeError:
                found.append(payload)
    return found[:n]


def test_console_survives_garbage(make_bus: BusFactory) -> None:
    """Garbage on every key the console hears, 10,000 payloads and more per key: each one
    rejected and counted, nothing on screen, and the console still teaches."""
    teacher_bus = make_bus("teacher", TEACHER)
    app, bridges = console(teacher_bus)
    robot = FakeRobot(make_bus("learner", "r0"), "r0")
    k = robot.bus.keys
    keys = [
        k.attention_request("r0"),
        k.attention_release("r0"),
        k.query("r0"),
        k.episode("r0"),
        k.robot_status("r0"),
        k.grant("mentor", "r0"),
    ]
    junk = [
        b"",
        b"\xff\xfe\x00",
        b"[1, 2, 3]",
        b'{"protocol": "1.0"}',
        b'{"protocol": "9.0", "type": "attention.request"}',
        b'{"protocol": "1.0", "type": "attention.request", "robot": "../x", "n_states": -1}',
        b'{"protocol": "1.0", "type": "feedback.query", "robot": "r0", "state": 1e999}',
        b"x" * 100_000,
    ]
    # and 10,000 random or broken ones per key, none of them any message of the protocol
    junk += undecodable(random.Random(11), PER_KEY)
    outcome: list[tuple[str, list[int | None]]] = []

    async def drive() -> None:
        async with app.run_test(size=SIZE) as pilot:
            await wait_until(pilot, lambda: app.connected)
            # The robot's own subscribers match its release and grant keys, so matching
            # cannot tell those two: the console declares its release subscriber before its
            # query one (declarations come in order), its grant one just after its status
            # one; and grant garbage is sprayed last.
            heard = [
                key
                for key in keys
                if key not in (k.attention_release("r0"), k.grant("mentor", "r0"))
            ]
            await wait_heard(pilot, robot.bus, *heard)
            for key in keys:
                spray(robot.bus, key, junk)
            expected = len(keys) * len(junk)
            await wait_until(pilot, lambda: teacher_bus.rejected_total >= expected, timeout=180)
            assert teacher_bus.rejected_total == expected
            assert app.state.requests == {} and app.state.robots == {}
            t = threading.Thread(target=lambda: outcome.append(robot.ask(1, 0.2, 20.0)))
            t.start()
            await wait_until(pilot, lambda: bool(app.state.queue()))
            await pilot.press("n")
            await wait_until(pilot, lambda: app.shown_query_id is not None)
            await pilot.press("a")
            await wait_until(pilot, lambda: not t.is_alive())

    asyncio.run(drive())
    assert outcome == [("done", [1])]
    assert len(bridges[0].labels) == 1


def test_lost_bus_banner_and_reconnection(endpoint: str) -> None:
    """The peer the console connects to goes away and comes back: the banner shows, the queue
    stays, and a label given meanwhile reaches the robot once."""
    study = "t"
    opened: list[Bus] = []

    def listener() -> Bus:
        bus = Bus(ZenohOptions(listen=[endpoint]), study, "learner", "r0")
        opened.append(bus)
        return bus

    hub = listener()
    teacher_bus = Bus(ZenohOptions(connect=[endpoint]), study, "teacher", TEACHER)
    app, _ = console(teacher_bus)
    received: list[FeedbackLabel] = []
    try:

        async def drive() -> None:
            async with app.run_test(size=SIZE) as pilot:
                await wait_until(pilot, lambda: app.connected)
                await wait_heard(pilot, hub, hub.keys.attention_request("r1"), hub.keys.query("r0"))
                hub.publish(
                    hub.keys.attention_request("r1"),
                    AttentionRequest(
                        robot="r1", n_states=1, confidence=0.5, total_steps=0, wait_s=60
                    ),
                )
                q = FeedbackQuery(robot="r0", episode=0, step=0, total_steps=0, state=1, action=0)
                hub.publish(hub.keys.query("r0"), q)
                await wait_until(pilot, lambda: app.shown_query_id == q.query_id)
                hub.close()
                await wait_until(pilot, lambda: not app.connected)
                banner = app.query_one("#banner")
                await wait_until(pilot, lambda: banner.display and "LOST" in str(banner.render()))
                await pilot.press("a")  # while the bus is away: kept, sent on reconnection
                await wait_until(pilot, lambda: "1 message(s) will be sent" in str(banner.render()))
                back = listener()
                back.subscribe(
                    back.keys.label("*", "r0"), FeedbackLabel, lambda m, _: received.append(m)
                )
                await wait_until(pilot, lambda: app.connected)
                await wait_until(pilot, lambda: len(received) >= 1)
                await wait_until(pilot, lambda: not app.query_one("#banner").display)
                assert len(app.state.queue()) == 1

        asyncio.run(drive())
    finally:
        teacher_bus.close()
        for bus in opened:
            with contextlib.suppress(zenoh.ZError):
                bus.close()
    assert [m.query_id for m in received] == [received[0].query_id]
    assert len({m.label_id for m in received}) == 1
