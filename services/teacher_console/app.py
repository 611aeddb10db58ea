"""The teacher console: a Textual app over `ConsoleState`, talking to the bus through a bridge.

Zenoh's threads reach the app only through `post_message` (see `BusEvent` and friends); every
change of state happens on the app's own thread.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import threading
import time
from collections.abc import Callable
from typing import ClassVar, ParamSpec

from rich.text import Text
from textual import on
from textual.app import App, ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical
from textual.css.query import NoMatches
from textual.message import Message as TextualMessage
from textual.screen import ModalScreen
from textual.widgets import DataTable, Footer, Header, Input, Static

from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    EnvRender,
    EpisodeSummary,
    FeedbackQuery,
    FeedbackValue,
    Message,
    RobotStatus,
)
from services.teacher_console.bridge import Publisher, Sink
from services.teacher_console.picture import png_to_text
from services.teacher_console.settings import ConsoleSettings
from services.teacher_console.state import ConsoleState, Distractor, sparkline

TICK_S = 0.25
"""How often waiting times, expiries and the tables are brought up to date."""


class BusEvent(TextualMessage):
    """A message from the bus (posted from a Zenoh thread)."""

    def __init__(self, message: Message) -> None:
        super().__init__()
        self.message = message


class BusConnection(TextualMessage):
    """The bus became reachable, or was lost."""

    def __init__(self, connected: bool) -> None:
        super().__init__()
        self.connected = connected


class RenderArrived(TextualMessage):
    """The simulator's drawing of a state (or why there is none)."""

    def __init__(self, token: int, render: EnvRender | None, error: str) -> None:
        super().__init__()
        self.token = token
        self.render = render
        self.error = error


KEY_HELP: list[tuple[str, str]] = [
    ("a", "approve the action shown (+1)"),
    ("d", "disapprove the action shown (-1)"),
    (
        "s",
        "skip: end the request being served, else pass on the action shown, else drop the "
        "first request of the queue",
    ),
    ("n", "take the next request of the queue (grant it)"),
    ("p", "switch between present and away (away: no robot is served, no label is given)"),
    ("w", "watch mode: cycle the watched robot (AMPS); after the last robot, watch none"),
    ("o", "cycle the queue order: arrival, least confidence, longest waiting"),
    ("digits, Enter", "answer the distractor problem"),
    ("? or F1", "this help"),
    ("Ctrl+Q", "quit (goes away first, so no robot waits for you)"),
]


class HelpScreen(ModalScreen[None]):
    """Every key of the console."""

    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("escape,question_mark,f1,q", "dismiss_help", "Close", priority=True)
    ]

    def compose(self) -> ComposeResult:
        with Vertical(id="help"):
            yield Static("Keys", classes="title")
            table: DataTable[str] = DataTable(id="help-keys", show_cursor=False)
            table.add_columns("key", "what it does")
            for key, what in KEY_HELP:
                table.add_row(key, what)
            yield table
            yield Static("Esc closes this screen.", classes="hint")

    def action_dismiss_help(self) -> None:
        self.dismiss(None)


class AnswerInput(Input):
    """The distractor's answer box: it takes digits and a sign, and leaves every letter to the
    console's keys."""

    def check_consume_key(self, key: str, character: str | None) -> bool:
        return character is not None and (character.isdigit() or character in "-+")

    def on_mount(self) -> None:
        self.cursor_blink = False  # nothing blinks in the corner of the teacher's eye


P = ParamSpec("P")


def while_shown(method: Callable[P, None]) -> Callable[P, None]:
    """A redraw that does nothing once the panes are gone (a timer or message while closing)."""

    @functools.wraps(method)
    def redraw(*args: P.args, **kwargs: P.kwargs) -> None:
        with contextlib.suppress(NoMatches):
            method(*args, **kwargs)

    return redraw


def add_columns(table: DataTable[str], *columns: tuple[str, int]) -> None:
    """Columns of fixed widths: the layout does not move as rows come and go."""
    for label, width in columns:
        table.add_column(label, width=width, key=label)


def keyed(rows: list[tuple[str, ...]]) -> list[tuple[str, ...]]:
    """Rows whose first cells may repeat (a robot with two requests), made unique as keys."""
    seen: dict[str, int] = {}
    out: list[tuple[str, ...]] = []
    for row in rows:
        n = seen.get(row[0], 0)
        seen[row[0]] = n + 1
        out.append(((row[0] if n == 0 else f"{row[0]} ({n + 1})"), *row[1:]))
    return out


def format_s(seconds: float) -> str:
    seconds = max(0.0, seconds)
    if seconds < 60:
        return f"{int(seconds)}s"
    return f"{int(seconds // 60)}m{int(seconds % 60):02d}s"


def sync_table(table: DataTable[str], rows: list[tuple[str, ...]]) -> None:
    """Show `rows` (first cell: the row's key), touching only the cells that changed."""
    keys = [row[0] for row in rows]
    current = [key.value for key in table.rows]
    if keys != current:
        table.clear()
        for row in rows:
            table.add_row(*row, key=row[0])
        return
    columns = list(table.columns)
    for row in rows:
        old = table.get_row(row[0])
        for column, value, before in zip(columns, row, old, strict=False):
            if value != before:
                table.update_cell(row[0], column, value)


class TeacherConsole(App[None]):
    """One teacher's console: queue, active request, robots, distractor task."""

    CSS_PATH = "app.tcss"
    TITLE = "AMPS teacher console"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("a", "label(1)", "Approve", priority=True),
        Binding("d", "label(-1)", "Disapprove", priority=True),
        Binding("s", "skip", "Skip", priority=True),
        Binding("n", "next", "Next", priority=True),
        Binding("p", "toggle_present", "Present/away", priority=True),
        Binding("w", "watch", "Watch", priority=True),
        Binding("o", "order", "Order", priority=True),
        Binding("question_mark,f1", "help", "Help", priority=True),
        Binding("ctrl+q", "leave", "Quit", priority=True),
    ]

    def __init__(
        self,
        settings: ConsoleSettings,
        link: Callable[[Sink], Publisher],
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
        stop: threading.Event | None = None,
    ) -> None:
        super().__init__()
        self.settings = settings
        self._stop = stop
        self._link = link
        self.publisher: Publisher | None = None
        self.state = ConsoleState(
            settings.teacher,
            policy=settings.order,
            auto_next=settings.auto_next,
            expired_keep=settings.expired_keep,
            returns_keep=settings.returns_keep,
            grace_s=settings.expiry_grace_s,
            clock=clock,
        )
        self.state.present = not settings.start_away
        self.state.watching = settings.watch
        self.distractor = Distractor(
            settings.teacher,
            seed=settings.distractor_seed,
            max_operand=settings.distractor_max_operand,
            clock=clock,
            wall=wall,
        )
        self.connected = False
        self.shown_query_id: str | None = None
        self.hint = ""
        self._tokens = itertools.count(1)
        self._render_token = 0
        self._render_cache: dict[tuple[str, int], EnvRender] = {}
        self._tables_dirty = True
        self._last_status: tuple[bool, str | None, int] | None = None
        self.sub_title = f"teacher {settings.teacher} · study {settings.study}"

    # -- the Sink: called on Zenoh's threads, so only post ----------------------------------
    def bus_message(self, message: Message) -> None:
        self.post_message(BusEvent(message))

    def bus_connection(self, connected: bool) -> None:
        self.post_message(BusConnection(connected))

    def render_arrived(self, token: int, render: EnvRender | None, error: str) -> None:
        self.post_message(RenderArrived(token, render, error))

    # -- layout -----------------------------------------------------------------------------
    def compose(self) -> ComposeResult:
        yield Header(icon="◆")
        yield Static("Connecting to the bus…", id="banner")
        yield Static(id="status")
        with Horizontal(id="top"):
            with Vertical(id="queue-pane"):
                yield Static("Queue", id="queue-title", classes="title")
                queue: DataTable[str] = DataTable(id="queue", show_cursor=False)
                add_columns(
                    queue, ("robot", 16), ("conf", 5), ("states", 6), ("waiting", 7), ("left", 6)
                )
                yield queue
                yield Static("Expired (the robot gave up waiting)", classes="title")
                expired: DataTable[str] = DataTable(id="expired", show_cursor=False)
                add_columns(expired, ("robot", 16), ("waited", 7), ("ago", 7))
                yield expired
            with Vertical(id="active-pane"):
                yield Static(id="active-title", classes="title")
                yield Static(id="picture")
                yield Static(id="proposal")
                yield Static(id="hint")
        with Horizontal(id="bottom"):
            with Vertical(id="robots-pane"):
                yield Static("Robots", classes="title")
                robots: DataTable[str] = DataTable(id="robots", show_cursor=False)
                add_columns(
                    robots,
                    ("robot", 16),
                    ("condition", 14),
                    ("episode", 9),
                    ("returns", 20),
                    ("last", 7),
                    ("labels", 6),
                    ("pending", 7),
                )
                yield robots
            if self.settings.distractor:
                with Vertical(id="distractor-pane"):
                    yield Static("Problems (while no robot needs you)", classes="title")
                    yield Static(id="problem")
                    yield AnswerInput(
                        placeholder="answer, then Enter",
                        type="integer",
                        id="answer",
                    )
                    yield Static(id="score")
        yield Footer()

    def on_mount(self) -> None:
        self.publisher = self._link(self)
        self.connected = self.publisher.connected
        self.set_interval(TICK_S, self._tick)
        self.set_interval(self.settings.status_period_s, self._publish_status)
        self._show_banner()
        self._refresh_active()
        self._refresh_tables()
        self._refresh_distractor()
        self._publish_status(force=True)
        if self.settings.distractor:
            self.query_one("#answer", Input).focus()

    # -- sending ----------------------------------------------------------------------------
    def send(self, messages: list[Message]) -> None:
        if self.publisher is None:
            return
        for message in messages:
            self.publisher.publish(message)

    def _publish_status(self, force: bool = True) -> None:
        key = self.state.status_key()
        if force or key != self._last_status:
            self._last_status = key
            self.send([self.state.status()])

    def _changed(self, out: list[Message]) -> None:
        """After any change: send what it produced, publish a changed status, redraw."""
        self.send(out)
        self._publish_status(force=False)
        self._tables_dirty = True
        self._refresh_active()

    # -- bus events -------------------------------------------------------------------------
    @on(BusEvent)
    def _on_bus_event(self, event: BusEvent) -> None:
        message = event.message
        state = self.state
        if isinstance(message, FeedbackQuery):
            if state.on_query(message):
                self._refresh_active()
                self._tables_dirty = True
            return
        out: list[Message] = []
        if isinstance(message, AttentionRequest):
            out = state.on_request(message)
        elif isinstance(message, AttentionRelease):
            out = state.on_release(message)
        elif isinstance(message, AttentionGrant):
            state.on_grant(message)
        elif isinstance(message, EpisodeSummary):
            state.on_episode(message)
            self._tables_dirty = True
            return
        elif isinstance(message, RobotStatus):
            state.on_robot_status(message)
        self._changed(out)

    @on(BusConnection)
    def _on_bus_connection(self, event: BusConnection) -> None:
        was = self.connected
        self.connected = event.connected
        self._show_banner(lost=was and not event.connected)
        if event.connected:
            self._publish_status(force=True)

    @on(RenderArrived)
    def _on_render(self, event: RenderArrived) -> None:
        if (
            event.render is not None
            and event.render.state is not None
            and not (event.render.image_png_base64)
        ):
            self._render_cache[(event.render.robot, event.render.state)] = event.render
        if event.token != self._render_token:
            return
        if event.render is None:
            self._show_picture(Text(f"(no drawing: {event.error})", style="dim"))
        else:
            self._draw(event.render)

    # -- keys -------------------------------------------------------------------------------
    def action_label(self, value: int) -> None:
        if not self.state.present:
            self._say("You are away: press p to be present before labelling.")
            return
        label_value: FeedbackValue = 1 if value > 0 else -1
        label = self.state.label(label_value, self.shown_query_id)
        if label is None:
            self._say("Nothing to label right now.")
            return
        self._say(f"{'Approved' if value > 0 else 'Disapproved'} {label.robot}'s action.")
        self._changed([label])

    def action_skip(self) -> None:
        out = self.state.skip(self.shown_query_id)
        self._say("Skipped." if out else "Nothing to skip.")
        self._changed(out)

    def action_next(self) -> None:
        if not self.state.present:
            self._say("You are away: press p to be present to serve a robot.")
            return
        if self.state.active is not None:
            self._say("Finish (or skip) the request being served first.")
            return
        out = self.state.take_next()
        self._say("" if out else "No request is waiting.")
        self._changed(out)

    def action_toggle_present(self) -> None:
        out = self.state.set_present(not self.state.present)
        self._say(
            "Present: robots may be served."
            if self.state.present
            else "Away: no robot is served; they go on learning."
        )
        self._changed(out)

    def action_watch(self) -> None:
        robot = self.state.watch_next()
        self._say(f"Watching {robot}." if robot else "Watching no robot.")
        self._changed([])

    def action_order(self) -> None:
        policy = self.state.cycle_policy()
        self._say(f"Queue order: {policy}.")
        self._changed([])

    def action_help(self) -> None:
        if not isinstance(self.screen, HelpScreen):
            self.push_screen(HelpScreen())

    def action_leave(self) -> None:
        """Go away (ending any request served) and say so before quitting."""
        self.send(self.state.set_present(False))
        self._publish_status(force=True)
        self.exit()

    @on(Input.Submitted, "#answer")
    def _on_answer(self, event: Input.Submitted) -> None:
        try:
            value = int(event.value.strip())
        except ValueError:
            self._say("Type a whole number, then Enter.")
            return
        record = self.distractor.answer(value, self.state.teaching_s())
        event.input.clear()
        self.send([record])
        self._refresh_distractor()

    # -- drawing ----------------------------------------------------------------------------
    @while_shown
    def _say(self, text: str) -> None:
        self.hint = text
        self.query_one("#hint", Static).update(text)

    @while_shown
    def _show_banner(self, lost: bool = False) -> None:
        banner = self.query_one("#banner", Static)
        if self.connected:
            banner.display = False
            return
        if lost or self.state.requests or self.state.robots:
            unsent = getattr(self.publisher, "unsent", 0)
            banner.update(
                "⚠ BUS CONNECTION LOST: reconnecting… The queue is kept"
                + (f"; {unsent} message(s) will be sent on reconnection." if unsent else ".")
            )
        else:
            banner.update("Connecting to the bus… (no robot or service reachable yet)")
        banner.display = True

    @while_shown
    def _tick(self) -> None:
        if self._stop is not None and self._stop.is_set():  # the study is over
            self.action_leave()
            return
        if self.state.expire_overdue():
            self._changed([])
        if not self.connected:
            self._show_banner(lost=True)
        if self._tables_dirty or self.state.queue():
            self._refresh_tables()

    @while_shown
    def _refresh_status(self) -> None:
        s = self.state
        active = s.active
        parts = [
            "[b green]● PRESENT[/]" if s.present else "[b yellow]○ AWAY[/]",
            f"serving {active.robot}" if active else "serving nobody",
            f"{len(s.queue())} waiting",
            f"order: {s.policy}",
            f"watching: {s.watching or '-'}",
            f"labels given: {s.labels_given}",
        ]
        self.query_one("#status", Static).update("  │  ".join(parts))

    @while_shown
    def _refresh_active(self) -> None:
        s = self.state
        query = s.current_query()
        active = s.active
        if active is not None:
            which = f"state {active.queries_seen} of {active.request.n_states}"
            title = f"Serving {active.robot} · {which if query else 'waiting for its state'}"
        elif query is not None:
            watch = " (watching)" if s.watching == query.robot else ""
            title = f"{query.robot}{watch} · episode {query.episode}, step {query.step}"
        elif s.watching:
            title = f"Watching {s.watching} · waiting for its next action"
        else:
            title = "No robot needs you now"
        self.query_one("#active-title", Static).update(title)
        proposal = self.query_one("#proposal", Static)
        if query is None:
            proposal.update(
                "Press n to take the next request." if s.queue() and active is None else ""
            )
            self.shown_query_id = None
            self._render_token = 0
            self._show_picture(Text(""))
        else:
            name = query.action_name or f"action {query.action}"
            proposal.update(
                f"Proposed: [b]{name}[/] (action {query.action}) in state {query.state}"
                "    [b]a[/] approve · [b]d[/] disapprove · [b]s[/] skip"
            )
            if query.query_id != self.shown_query_id:
                self.shown_query_id = query.query_id
                self._request_picture(query)
        self._refresh_status()

    def _request_picture(self, query: FeedbackQuery) -> None:
        self._render_token = next(self._tokens)
        live = query.request_id is not None and not query.recalled
        cached = self._render_cache.get((query.robot, query.state))
        if cached is not None and not live:
            self._draw(cached)
            return
        # A robot answering a request waits in the state it asks about: draw it as it is now
        # (an image where the sim makes one); otherwise (a step it took earlier, or no request)
        # the state itself (text).
        state = None if live else query.state
        if self.publisher is not None:
            self.publisher.request_render(query.robot, state, self._render_token)

    @while_shown
    def _draw(self, render: EnvRender) -> None:
        picture = self.query_one("#picture", Static)
        if render.image_png_base64:
            size = picture.content_size
            image = png_to_text(render.image_png_base64, size.width, max(4, size.height))
            if image is not None:
                self._show_picture(image)
                return
        self._show_picture(Text(render.text))

    @while_shown
    def _show_picture(self, content: Text) -> None:
        self.query_one("#picture", Static).update(content)

    @while_shown
    def _refresh_tables(self) -> None:
        self._tables_dirty = False
        s = self.state
        now = s.clock()
        queue_rows: list[tuple[str, ...]] = [
            (
                entry.robot,
                f"{entry.request.confidence:.2f}",
                str(entry.request.n_states),
                format_s(entry.waited(now)),
                format_s(entry.time_left(now)),
            )
            for entry in s.queue()
        ]
        sync_table(self.query_one("#queue", DataTable), keyed(queue_rows))
        title = f"Queue · {len(queue_rows)} waiting · order: {s.policy}"
        self.query_one("#queue-title", Static).update(title)
        expired_rows: list[tuple[str, ...]] = [
            (entry.robot, format_s(entry.waited(now)), format_s(now - (entry.ended_at or now)))
            for entry in s.expired()
        ]
        sync_table(self.query_one("#expired", DataTable), keyed(expired_rows))
        robot_rows: list[tuple[str, ...]] = []
        for name in sorted(s.robots):
            g = s.robots[name]
            episode = "-" if g.episode is None else f"{g.episode + 1}/{g.episodes_total or '?'}"
            robot_rows.append(
                (
                    name + (" ◀" if s.watching == name else ""),
                    g.condition or "-",
                    episode,
                    sparkline(g.returns, 20),
                    f"{g.returns[-1]:.1f}" if g.returns else "-",
                    str(g.labels_given),
                    str(s.pending_for(name)),
                )
            )
        sync_table(self.query_one("#robots", DataTable), robot_rows)
        self._refresh_status()

    @while_shown
    def _refresh_distractor(self) -> None:
        if not self.settings.distractor:
            return
        d = self.distractor
        self.query_one("#problem", Static).update(
            f"Problem {d.stats.answered + 1}:  [b]{d.current.text} = ?[/]"
        )
        self.query_one("#score", Static).update(
            f"answered {d.stats.answered} · right {d.stats.correct} · "
            f"on task {format_s(d.stats.time_on_task_s)}"
        )
