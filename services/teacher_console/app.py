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

from rich.table import Table
from rich.text import Text
from textual import events, on
from textual.app import App, ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical, VerticalScroll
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
from services.teacher_console.layout import (
    EXPIRED,
    GAP,
    QUEUE,
    ROBOTS,
    SHORT_CONDITIONS,
    Column,
    fit_columns,
    fit_condition,
    fit_line,
    fit_text,
)
from services.teacher_console.legend import LEGENDS, Legend, legend_for
from services.teacher_console.picture import png_to_text
from services.teacher_console.settings import ConsoleSettings
from services.teacher_console.state import ConsoleState, Distractor, sparkline

TICK_S = 0.25
"""How often waiting times, expiries and the tables are brought up to date."""
NARROW = 100
"""Below this many columns the footer is compact (and leaves out the command palette's key)."""
LOW = 32
"""Below this many rows the answer box is one line (no border)."""
PROBLEMS = "Problems (when no robot needs you)"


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
        with VerticalScroll(id="help"):
            yield Static("Keys (↓ for what the picture shows)", classes="title")
            keys = Table(box=None, padding=(0, 1), show_edge=False, header_style="bold")
            keys.add_column("key", no_wrap=True)
            keys.add_column("what it does")
            for key, what in KEY_HELP:
                keys.add_row(key, what)
            yield Static(keys, id="help-keys")
            yield Static("What the picture shows", classes="title")
            legends = Text("\n").join(
                Text.assemble((f"{legend.name}\n", "italic"), legend.line()) for legend in LEGENDS
            )
            yield Static(legends, id="help-legends")
            yield Static("Short names in the robots table", classes="title")
            shorts = " · ".join(
                f"{short} = {name}" for name, short in SHORT_CONDITIONS.items() if short != name
            )
            yield Static(shorts, id="help-conditions")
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


Row = tuple[str, dict[str, str | Text]]
"""A table row: its key (unique in the table) and its value for each column's key."""


class Refitted(TextualMessage):
    """A table's columns changed with its width: its rows are to be filled again."""


class PaneResized(TextualMessage):
    """A pane's size changed: what is fitted to its width is to be fitted again."""


class Pane(Vertical):
    """A pane that says when its size changes (a Resize does not reach the app)."""

    def on_resize(self) -> None:
        self.post_message(PaneResized())


class FittedTable(DataTable[str | Text]):
    """A table whose columns are chosen for its width from `layouts` (see layout.py): fixed
    widths, so that nothing moves as rows come and go, and no column is cut."""

    DEFAULT_CSS = """
    FittedTable {
        scrollbar-size-vertical: 1;
        overflow-x: hidden;
    }
    """

    def __init__(self, layouts: tuple[tuple[Column, ...], ...], *, id: str) -> None:
        super().__init__(id=id, show_cursor=False, cell_padding=0)
        self.layouts = layouts
        self.fitted: tuple[Column, ...] = ()
        self.refit(0)

    def on_resize(self, event: events.Resize) -> None:
        if self.refit(event.size.width):
            self.post_message(Refitted())

    def refit(self, width: int) -> bool:
        """Choose the columns for `width` cells; True if they changed (the rows are cleared)."""
        columns = fit_columns(self.layouts, width) if width else self.layouts[0]
        if columns == self.fitted:
            return False
        self.fitted = columns
        self.clear(columns=True)
        for column in columns:
            self.add_column(column.header, width=column.width + GAP, key=column.key)
        return True

    def width_of(self, key: str) -> int:
        """The width of the column `key` (0 if this layout leaves it out)."""
        return next((c.width for c in self.fitted if c.key == key), 0)

    def cells(self, values: dict[str, str | Text]) -> list[str | Text]:
        """A row's values for the columns shown, each cut to its column's width (a styled
        value keeps its style)."""
        out: list[str | Text] = []
        for c in self.fitted:
            value = values.get(c.key, "")
            plain = value.plain if isinstance(value, Text) else value
            if c.key == "condition":
                cut = fit_condition(plain, c.width)
            else:
                cut = fit_text(plain, c.width, c.cut)
            out.append(Text(cut, style=value.style) if isinstance(value, Text) else cut)
        return out


def watched(name: str, width: int) -> Text:
    """The watched robot's name: marked where there is room, else in reverse video only."""
    marked = f"{name} ◀" if len(name) + 2 <= width else name
    return Text(marked, style="reverse")


def format_s(seconds: float) -> str:
    """A duration in at most 5 cells: 42s, 9m05s, 12m, 3h05."""
    seconds = int(max(0.0, seconds))
    if seconds < 60:
        return f"{seconds}s"
    if seconds < 600:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    if seconds < 3600:
        return f"{seconds // 60}m"
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}"


def sync_table(table: FittedTable, rows: list[Row]) -> None:
    """Show `rows`, touching only the cells that changed."""
    keys = [key for key, _ in rows]
    current = [key.value for key in table.rows]
    if keys != current:
        table.clear()
        for key, values in rows:
            table.add_row(*table.cells(values), key=key)
        return
    columns = list(table.columns)
    for key, values in rows:
        old = table.get_row(key)
        for column, value, before in zip(columns, table.cells(values), old, strict=False):
            if value != before:
                table.update_cell(key, column, value)


class TeacherConsole(App[None]):
    """One teacher's console: queue, active request, robots, distractor task."""

    CSS_PATH = "app.tcss"
    TITLE = "AMPS teacher console"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("a", "label(1)", "Approve", priority=True),
        Binding("d", "label(-1)", "Disapprove", priority=True),
        Binding("s", "skip", "Skip", priority=True),
        Binding("n", "next", "Next", priority=True),
        Binding("p", "toggle_present", "Away/back", priority=True),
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
        self._legend: Legend | None = None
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
                yield FittedTable(QUEUE, id="queue")
                yield Static("Expired (the robot gave up waiting)", classes="title")
                yield FittedTable(EXPIRED, id="expired")
            with Pane(id="active-pane"):
                yield Static(id="active-title", classes="title")
                yield Static(id="picture")
                yield Static(id="proposal")
                yield Static(id="hint")
        with Horizontal(id="bottom"):
            with Vertical(id="robots-pane"):
                yield Static("Robots", classes="title")
                yield FittedTable(ROBOTS, id="robots")
            if self.settings.distractor:
                with Pane(id="distractor-pane"):
                    yield Static(PROBLEMS, id="problems-title", classes="title")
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
        self._fit_to(self.size.width, self.size.height)

    def on_resize(self, event: events.Resize) -> None:
        self._fit_to(event.size.width, event.size.height)

    @while_shown
    def _fit_to(self, width: int, height: int) -> None:
        """What depends on the terminal's size beyond the tables' columns: a compact footer on
        a narrow terminal (every key kept), a one-line answer box on a low one."""
        footer = self.query_one(Footer)
        narrow = width < NARROW
        if footer.compact != narrow:
            footer.compact = narrow
            footer.show_command_palette = not narrow
            footer.refresh(recompose=True)
        if self.settings.distractor:
            self.query_one("#answer", Input).compact = height < LOW

    @on(PaneResized)
    @while_shown
    def _fit_panes(self) -> None:
        """What depends on the panes' widths once they are laid out."""
        if self.settings.distractor:
            title = self.query_one("#problems-title", Static)
            title.update(PROBLEMS if title.content_size.width >= len(PROBLEMS) else "Problems")
        self._show_legend()
        self._refresh_active()

    @on(Refitted)
    def _on_refitted(self) -> None:
        self._refresh_tables()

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
        status = self.query_one("#status", Static)
        width = status.content_size.width or max(1, self.size.width - 2)
        serving = s.active.robot if s.active else None
        waiting = f"{len(s.queue())} waiting"
        labels = f"labels given: {s.labels_given}"

        def line(sep: str, name: int, order: bool) -> str:
            parts = [
                f"serving {fit_text(serving, name, 'middle')}" if serving else "serving nobody",
                waiting,
                *([f"order: {s.policy}"] if order else []),
                f"watching: {fit_text(s.watching, name, 'middle') if s.watching else '-'}",
                labels,
            ]
            return sep + sep.join(parts)

        # Longest first: the queue's title says its order too, so that goes before any word.
        presence = ("● PRESENT", "b green") if s.present else ("○ AWAY", "b yellow")
        rest = fit_line(
            [
                line("  │  ", 32, True),
                line(" │ ", 32, True),
                line(" │ ", 32, False),
                line(" │ ", 12, False),
                line(" │ ", 9, False),
                line("│", 9, False),
            ],
            width - len(presence[0]),
        )
        status.update(Text.assemble(presence, rest))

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
        shown = self.query_one("#active-title", Static)
        width = shown.content_size.width
        shown.update(fit_line([title, title.split(" · ")[0]], width) if width else title)
        proposal = self.query_one("#proposal", Static)
        if query is None:
            if not s.present:
                proposal.update("You are away: press [b]p[/] to come back.")
            elif s.queue() and active is None:
                proposal.update("Press [b]n[/] to take the next request.")
            else:
                proposal.update("")
            self.shown_query_id = None
            self._render_token = 0
            self._show_picture(Text(""))
        else:
            proposal.update(self._proposal(query, proposal.content_size.width))
            if query.query_id != self.shown_query_id:
                self.shown_query_id = query.query_id
                self._request_picture(query)
        self._refresh_status()

    def _proposal(self, query: FeedbackQuery, width: int) -> Text:
        """The action to judge and the keys that judge it, on two lines; while away, no keys
        but the one that comes back."""
        name = query.action_name or f"action {query.action}"
        what = Text.assemble("Proposed: ", (name, "bold"))
        number = f" (action {query.action})" if query.action_name else ""
        where = f" in state {query.state}"
        if width and what.cell_len + len(number) + len(where) > width:
            number = ""
        what.append(number + where + "\n")
        if self.state.present:
            keys = [("a", "approve"), ("d", "disapprove"), ("s", "skip")]
            for i, (key, does) in enumerate(keys):
                what.append_text(Text.assemble(" · " if i else "", (key, "bold"), f" {does}"))
        else:
            what.append_text(Text.assemble("You are away: press ", ("p", "bold"), " to label."))
        return what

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
                self._show_picture(image, render.text, image=True)
                return
        self._show_picture(Text.from_ansi(render.text), render.text)

    @while_shown
    def _show_picture(self, content: Text, drawing: str | None = None, image: bool = False) -> None:
        """Show a picture, with the legend of the environment's drawing (`drawing`: its text)."""
        self.query_one("#picture", Static).update(content)
        self._legend = legend_for(drawing, image) if drawing is not None else None
        self._show_legend()

    @while_shown
    def _show_legend(self) -> None:
        """The picture's legend, on the lower border of its pane (no row taken from it)."""
        pane = self.query_one("#active-pane")
        legend = self._legend
        pane.border_subtitle = legend.line(max(8, pane.outer_size.width - 6)) if legend else None

    @while_shown
    def _refresh_tables(self) -> None:
        self._tables_dirty = False
        s = self.state
        now = s.clock()
        queue_rows: list[Row] = [
            (
                entry.request_id,
                {
                    "robot": entry.robot,
                    "conf": f"{entry.request.confidence:.2f}",
                    "states": str(entry.request.n_states),
                    "waiting": format_s(entry.waited(now)),
                    "left": format_s(entry.time_left(now)),
                },
            )
            for entry in s.queue()
        ]
        sync_table(self.query_one("#queue", FittedTable), queue_rows)
        title = f"Queue · {len(queue_rows)} waiting · order: {s.policy}"
        self.query_one("#queue-title", Static).update(title)
        expired_rows: list[Row] = [
            (
                entry.request_id,
                {
                    "robot": entry.robot,
                    "waited": format_s(entry.waited(now)),
                    "ago": format_s(now - (entry.ended_at or now)),
                },
            )
            for entry in s.expired()
        ]
        sync_table(self.query_one("#expired", FittedTable), expired_rows)
        robots = self.query_one("#robots", FittedTable)
        spark = robots.width_of("returns")
        robot_rows: list[Row] = []
        for name in sorted(s.robots):
            g = s.robots[name]
            episode = "-" if g.episode is None else f"{g.episode + 1}/{g.episodes_total or '?'}"
            robot_rows.append(
                (
                    name,
                    {
                        "robot": watched(name, robots.width_of("robot"))
                        if s.watching == name
                        else name,
                        "condition": g.condition or "-",
                        "episode": episode,
                        "returns": sparkline(g.returns, spark),
                        "last": f"{g.returns[-1]:.1f}" if g.returns else "-",
                        "labels": str(g.labels_given),
                        "pending": str(s.pending_for(name)),
                    },
                )
            )
        sync_table(robots, robot_rows)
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
