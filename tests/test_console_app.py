"""Pilot tests of the console: every key path, against a fake bus."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any, TypeVar

import pytest
from rich.table import Table
from rich.text import Text
from textual.widgets import DataTable, Static

from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    DistractorAnswer,
    EnvRender,
    EpisodeSummary,
    FeedbackLabel,
    FeedbackQuery,
    Message,
    RobotStatus,
    TeacherStatus,
)
from services.teacher_console.app import (
    KEY_HELP,
    BusConnection,
    BusEvent,
    HelpScreen,
    TeacherConsole,
)
from services.teacher_console.bridge import Sink
from services.teacher_console.settings import ConsoleSettings

M = TypeVar("M", bound=Message)
GRID = "  (down)\n.........\n.#######.\n@.......G\nHHHHHHHHH\n"
"""amps/CautiousGrid-v0's drawing of a state, as the simulator sends it."""


class FakePublisher:
    """Stands in for the bridge: records what the console publishes, draws every state."""

    def __init__(self, sink: Sink) -> None:
        self.sink = sink
        self.sent: list[Message] = []
        self.connected = True
        self.unsent = 0
        self.renders: list[tuple[str, int | None]] = []

    def publish(self, message: Message) -> bool:
        self.sent.append(message)
        return True

    def request_render(self, robot: str, state: int | None, token: int) -> None:
        self.renders.append((robot, state))
        self.sink.render_arrived(token, EnvRender(robot=robot, state=state, text=GRID), "")

    def of(self, cls: type[M]) -> list[M]:
        return [m for m in self.sent if isinstance(m, cls)]


def make_console(**settings: object) -> tuple[TeacherConsole, Callable[[], FakePublisher]]:
    made: list[FakePublisher] = []

    def link(sink: Sink) -> FakePublisher:
        made.append(FakePublisher(sink))
        return made[0]

    conf = ConsoleSettings(study="t", teacher="tutor", **settings)  # type: ignore[arg-type]
    return TeacherConsole(conf, link), lambda: made[0]


def request(
    robot: str, n: int = 1, confidence: float = 0.4, wait_s: float = 30.0, condition: str = ""
) -> AttentionRequest:
    return AttentionRequest(
        robot=robot,
        n_states=n,
        confidence=confidence,
        total_steps=7,
        wait_s=wait_s,
        condition=condition,
    )


def query(
    robot: str, request_id: str | None = None, state: int = 18, recalled: bool = False
) -> FeedbackQuery:
    return FeedbackQuery(
        robot=robot,
        episode=1,
        step=2,
        total_steps=7,
        state=state,
        action=2,
        action_name="down",
        request_id=request_id,
        recalled=recalled,
    )


def episode(robot: str, n: int, ret: float, condition: str = "policy_shaping") -> EpisodeSummary:
    return EpisodeSummary(
        robot=robot,
        condition=condition,
        episode=n,
        episodes_total=20,
        return_=ret,
        steps=9,
        total_steps=9 * (n + 1),
        hazards=0,
        terminated=True,
        queries=9,
        labels_positive=3,
        labels_negative=1,
        wall_time_s=0.5,
    )


SIZE = (120, 40)


async def type_answer(pilot: Any, value: int) -> None:
    await pilot.press(*("minus" if ch == "-" else ch for ch in str(value)), "enter")


async def until(condition: Callable[[], bool], timeout_s: float = 10.0) -> None:
    """Wait (bounded) until `condition()` holds, letting the app run: no fixed sleep."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"not so within {timeout_s} s")
        await asyncio.sleep(0.02)


async def feed(app: TeacherConsole, pilot: Any, *messages: Message) -> None:
    for m in messages:
        app.post_message(BusEvent(m))
    await pilot.pause()


@pytest.mark.asyncio
async def test_a_question_about_an_earlier_step_shows_that_state_not_the_robot_now() -> None:
    app, bus = make_console()
    async with app.run_test(size=SIZE) as pilot:
        r = request("r0", n=2)
        await feed(app, pilot, r)
        await pilot.press("n")
        await feed(app, pilot, query("r0", r.request_id, state=5, recalled=True))
        await until(lambda: bool(bus().renders))
        assert bus().renders[-1] == ("r0", 5)  # the state it fell from, drawn as listed
        await pilot.press("d")
        await feed(app, pilot, query("r0", r.request_id, state=9))
        await until(lambda: len(bus().renders) == 2)
        assert bus().renders[-1] == ("r0", None)  # where it waits now, drawn live


@pytest.mark.asyncio
async def test_request_granted_labelled_and_released() -> None:
    app, bus = make_console()
    async with app.run_test(size=SIZE) as pilot:
        r = request("r0", n=2)
        await feed(app, pilot, r)
        assert bus().of(TeacherStatus)[-1].queue_length == 1
        await pilot.press("n")
        (grant,) = bus().of(AttentionGrant)
        assert grant.request_id == r.request_id and grant.teacher == "tutor"
        q1 = query("r0", r.request_id)
        await feed(app, pilot, q1)
        assert "state 1 of 2" in str(app.query_one("#active-title").render())
        assert "down" in str(app.query_one("#proposal").render())
        assert "@" in str(app.query_one("#picture").render())
        await pilot.press("a", "a")  # pressed twice: one label
        q2 = query("r0", r.request_id, state=9)
        await feed(app, pilot, q2)
        assert "state 2 of 2" in str(app.query_one("#active-title").render())
        await pilot.press("d")
        labels = bus().of(FeedbackLabel)
        assert [(m.query_id, m.label) for m in labels] == [(q1.query_id, 1), (q2.query_id, -1)]
        await feed(
            app,
            pilot,
            AttentionRelease(request_id=r.request_id, robot="r0", by="r0", reason="done"),
        )
        assert app.state.active is None
        status = bus().of(TeacherStatus)[-1]
        assert status.serving is None and status.queue_length == 0


@pytest.mark.asyncio
async def test_skip_active_request() -> None:
    app, bus = make_console()
    async with app.run_test(size=SIZE) as pilot:
        r = request("r0")
        await feed(app, pilot, r)
        await pilot.press("n", "s")
        (release,) = bus().of(AttentionRelease)
        assert release.reason == "skipped" and release.by == "tutor"
        assert app.state.requests[r.request_id].status == "skipped"


@pytest.mark.asyncio
async def test_skip_unrequested_query_gives_null_label() -> None:
    app, bus = make_console()
    async with app.run_test(size=SIZE) as pilot:
        q = query("r1")
        await feed(app, pilot, q)
        await pilot.press("s", "s")
        (label,) = bus().of(FeedbackLabel)
        assert label.label is None and label.query_id == q.query_id


@pytest.mark.asyncio
async def test_present_away_switch() -> None:
    app, bus = make_console()
    async with app.run_test(size=SIZE) as pilot:
        r = request("r0")
        await feed(app, pilot, r)
        await pilot.press("n", "p")
        (release,) = bus().of(AttentionRelease)
        assert release.reason == "away"
        assert bus().of(TeacherStatus)[-1].present is False
        await feed(app, pilot, request("r1"), query("r2"))
        await pilot.press("n", "a", "d")
        assert len(bus().of(AttentionGrant)) == 1 and bus().of(FeedbackLabel) == []
        assert "away" in app.hint.lower()
        await pilot.press("p")
        assert bus().of(TeacherStatus)[-1].present is True
        await pilot.press("n")
        assert len(bus().of(AttentionGrant)) == 2


@pytest.mark.asyncio
async def test_start_away_and_auto_next() -> None:
    app, bus = make_console(start_away=True, auto_next=True)
    async with app.run_test(size=SIZE) as pilot:
        await feed(app, pilot, request("r0"))
        assert bus().of(AttentionGrant) == []
        await pilot.press("p")  # present: the waiting request is taken at once
        assert len(bus().of(AttentionGrant)) == 1


@pytest.mark.asyncio
async def test_watch_mode_labels_the_watched_robot() -> None:
    app, bus = make_console()
    async with app.run_test(size=SIZE) as pilot:
        qa, qb = query("ra"), query("rb")
        await feed(app, pilot, qa, qb)
        await pilot.press("w", "w")  # ra, then rb
        assert app.state.watching == "rb"
        assert "watching" in str(app.query_one("#active-title").render())
        await pilot.press("a")
        qb2 = query("rb", state=5)
        await feed(app, pilot, qb2)
        await pilot.press("d")
        labels = bus().of(FeedbackLabel)
        assert [(m.robot, m.query_id, m.label) for m in labels] == [
            ("rb", qb.query_id, 1),
            ("rb", qb2.query_id, -1),
        ]
        await pilot.press("w")
        assert app.state.watching is None


@pytest.mark.asyncio
async def test_order_key_cycles_policy() -> None:
    app, _ = make_console()
    async with app.run_test(size=SIZE) as pilot:
        await feed(app, pilot, request("r0", confidence=0.9), request("r1", confidence=0.1))
        await pilot.press("o")
        assert app.state.policy == "confidence"
        assert [e.robot for e in app.state.queue()] == ["r1", "r0"]
        await pilot.press("o", "o")
        assert app.state.policy == "arrival"


@pytest.mark.asyncio
async def test_help_screen_lists_every_key() -> None:
    app, _ = make_console()
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("question_mark")
        assert isinstance(app.screen, HelpScreen)
        keys = app.screen.query_one("#help-keys", Static).content
        assert isinstance(keys, Table) and keys.row_count == len(KEY_HELP) >= 9
        legends = str(app.screen.query_one("#help-legends", Static).content)
        for symbol in ("@ robot", "H pit", "G goal", "S start", "# wall", "C cliff", "H hole"):
            assert symbol in legends
        await pilot.press("escape")
        assert not isinstance(app.screen, HelpScreen)
        await pilot.press("f1")
        assert isinstance(app.screen, HelpScreen)


@pytest.mark.asyncio
async def test_distractor_answers_are_recorded() -> None:
    app, bus = make_console(distractor_seed=3)
    async with app.run_test(size=SIZE) as pilot:
        expected = app.distractor.current.expected
        await type_answer(pilot, expected)
        await type_answer(pilot, app.distractor.current.expected + 1)
        answers = bus().of(DistractorAnswer)
        assert (answers[0].answer, answers[0].correct) == (expected, True)
        assert answers[1].correct is False
        assert app.distractor.stats.answered == len(answers)
        assert "answered" in str(app.query_one("#score").render())


@pytest.mark.asyncio
async def test_banner_on_lost_bus_keeps_queue() -> None:
    app, _ = make_console()
    async with app.run_test(size=SIZE) as pilot:
        await feed(app, pilot, request("r0"))
        assert not app.query_one("#banner").display
        app.post_message(BusConnection(False))
        await pilot.pause()
        banner = app.query_one("#banner")
        assert banner.display and "LOST" in str(banner.render())
        app.post_message(BusConnection(True))
        await pilot.pause()
        assert not app.query_one("#banner").display
        assert len(app.state.queue()) == 1


@pytest.mark.asyncio
async def test_quit_goes_away_first() -> None:
    app, bus = make_console()
    async with app.run_test(size=SIZE) as pilot:
        await feed(app, pilot, request("r0"))
        await pilot.press("n", "ctrl+q")
    assert bus().of(AttentionRelease)[0].reason == "away"
    assert bus().of(TeacherStatus)[-1].present is False


@pytest.mark.asyncio
async def test_robots_table_and_expired() -> None:
    app, _ = make_console()
    async with app.run_test(size=SIZE) as pilot:
        r = request("r0", wait_s=0.1)
        await feed(
            app,
            pilot,
            episode("r0", 0, -9.0),
            episode("r0", 1, -3.0),
            RobotStatus(robot="r0", phase="running", episodes_done=2, episodes_total=20),
            r,
        )
        await feed(
            app,
            pilot,
            AttentionRelease(request_id=r.request_id, robot="r0", by="r0", reason="expired"),
        )
        await until(lambda: app.query_one("#expired", DataTable).row_count == 1)
        robots = app.query_one("#robots", DataTable)
        assert robots.row_count == 1
        row = robots.get_row_at(0)
        assert row[0] == "r0" and row[2] == "2/20" and row[4] == "-3.0"


@pytest.mark.asyncio
async def test_unknown_bus_messages_are_ignored() -> None:
    app, bus = make_console()
    async with app.run_test(size=SIZE) as pilot:
        # a release and a query naming nothing known, a grant from another teacher
        await feed(
            app,
            pilot,
            AttentionRelease(request_id="nope", robot="r0", by="r0", reason="done"),
            query("r0", request_id="nope"),
            AttentionGrant(request_id="nope", robot="r0", teacher="mentor"),
            TeacherStatus(teacher="mentor", present=True),
        )
        await pilot.press("a", "n", "s")
        assert bus().of(FeedbackLabel) == [] and bus().of(AttentionGrant) == []


@pytest.mark.asyncio
async def test_stop_event_closes_the_console() -> None:
    import threading

    stop = threading.Event()
    made: list[FakePublisher] = []

    def link(sink: Sink) -> FakePublisher:
        made.append(FakePublisher(sink))
        return made[0]

    app = TeacherConsole(ConsoleSettings(study="t", teacher="tutor"), link, stop=stop)
    async with app.run_test(size=SIZE):
        stop.set()
        await until(lambda: bool(made[0].of(TeacherStatus)) and not app.is_running)
    assert made[0].of(TeacherStatus)[-1].present is False


@pytest.mark.asyncio
async def test_a_robots_condition_shows_before_its_first_episode_ends() -> None:
    app, _ = make_console()
    async with app.run_test(size=SIZE) as pilot:
        await feed(app, pilot, request("active-amps-0", condition="active_amps"))
        robots = app.query_one("#robots", DataTable)
        await until(lambda: robots.row_count == 1)
        row = robots.get_row_at(0)
        assert row[0] == "active-amps-0" and row[1] == "active_amps" and row[2] == "-"


@pytest.mark.asyncio
async def test_away_shows_no_label_keys() -> None:
    app, _ = make_console()
    async with app.run_test(size=SIZE) as pilot:
        await feed(app, pilot, query("r0"))

        def proposal() -> str:
            return str(app.query_one("#proposal", Static).content)

        await until(lambda: "approve" in proposal())
        await pilot.press("p")
        await until(lambda: "away" in proposal())
        assert "approve" not in proposal() and "down" in proposal()  # the action, no keys
        await pilot.press("p")
        await until(lambda: "approve" in proposal())


@pytest.mark.asyncio
@pytest.mark.parametrize("size", [(120, 40), (80, 24)], ids=["120x40", "80x24"])
async def test_every_column_key_and_status_word_fits(size: tuple[int, int]) -> None:
    from textual.widgets._footer import FooterKey

    app, _ = make_console()
    async with app.run_test(size=size) as pilot:
        await feed(
            app,
            pilot,
            episode("policy-shaping-0", 0, -3.0),
            request("active-amps-1", condition="active_amps"),
            query("policy-shaping-0"),
        )
        await pilot.press("w", "w")  # active-amps-1, then policy-shaping-0
        queue = app.query_one("#queue", DataTable)
        robots = app.query_one("#robots", DataTable)
        await until(lambda: queue.row_count == 1 and robots.row_count == 2)
        assert {"robot", "conf", "states", "waiting", "left"} <= {k.value for k in queue.columns}
        wanted = {"robot", "condition", "episode", "returns", "labels", "pending"}
        assert wanted <= {k.value for k in robots.columns}
        for table in (queue, robots):  # the columns fit: no horizontal scrolling
            assert table.virtual_size.width <= table.scrollable_content_region.width
            for column in table.columns.values():
                assert len(column.label.plain) <= column.width
        status = str(app.query_one("#status", Static).content)
        assert "watching: " in status and "labels given: 0" in status
        keys = {"a", "d", "s", "n", "p", "w", "o", "question_mark", "ctrl+q"}
        await until(lambda: keys <= {key.key for key in app.query(FooterKey)})
        footer = app.query_one("Footer")
        assert sum(key.outer_size.width for key in app.query(FooterKey)) <= footer.size.width
        pane = app.query_one("#active-pane")
        await until(lambda: "@ robot" in Text.from_markup(str(pane.border_subtitle)).plain)
