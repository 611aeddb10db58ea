"""How the console's tables and status line fit the terminal: pure functions, no Textual.

Each table has layouts from the widest to the narrowest (`QUEUE`, `EXPIRED`, `ROBOTS`); the first
that fits the table's width is used, and its growing columns take what is left. A value longer
than its column is cut with an ellipsis, a robot's name in the middle so that its number stays
(`active-am…-1`), and a condition is first given its short name (`SHORT_CONDITIONS`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

GAP = 1
"""Blank cells after each column. A table's vertical scrollbar (one cell) takes the last
column's gap, so no column is cut when a table scrolls."""

Cut = Literal["end", "middle", "left"]
"""How a value too long for its column is cut: at its end, in its middle (a robot's name, whose
number is at the end) or at its left (a sparkline, whose latest values are at the right)."""


@dataclass(frozen=True)
class Column:
    key: str
    """What the row gives for this column (the same key in every layout)."""
    header: str
    width: int
    """Cells of content, the gap not included."""
    grow: int = 0
    """Up to this many more cells when the table has room (in the layout's column order)."""
    cut: Cut = "end"


QUEUE: tuple[tuple[Column, ...], ...] = (
    (
        Column("robot", "robot", 12, grow=6, cut="middle"),
        Column("conf", "conf", 4),
        Column("states", "states", 6),
        Column("waiting", "waiting", 7),
        Column("left", "left", 5),
    ),
    (
        Column("robot", "robot", 8, grow=10, cut="middle"),
        Column("conf", "conf", 4),
        Column("states", "asks", 4),
        Column("waiting", "wait", 5),
        Column("left", "left", 5),
    ),
)
"""The queue: a robot, its confidence, the states it will ask about, how long it has waited and
how long it will wait."""

EXPIRED: tuple[tuple[Column, ...], ...] = (
    (
        Column("robot", "robot", 8, grow=10, cut="middle"),
        Column("waited", "waited", 6),
        Column("ago", "ago", 5),
    ),
)

ROBOTS: tuple[tuple[Column, ...], ...] = (
    (
        Column("robot", "robot", 12, grow=6, cut="middle"),
        Column("condition", "condition", 14),
        Column("episode", "episode", 7),
        Column("returns", "returns", 8, grow=32, cut="left"),
        Column("last", "last", 6),
        Column("labels", "labels", 6),
        Column("pending", "pending", 7),
    ),
    (
        Column("robot", "robot", 12, grow=6, cut="middle"),
        Column("condition", "cond.", 7),
        Column("episode", "episode", 7),
        Column("returns", "returns", 7, grow=32, cut="left"),
        Column("last", "last", 6),
        Column("labels", "labels", 6),
        Column("pending", "pending", 7),
    ),
    (
        Column("robot", "robot", 9, grow=9, cut="middle"),
        Column("condition", "cond.", 7),
        Column("episode", "ep.", 5),
        Column("returns", "returns", 7, grow=32, cut="left"),
        Column("labels", "labels", 6),
        Column("pending", "pending", 7),
    ),
)
"""The robots at a glance; the narrowest drops the last return (the sparkline ends with it)."""

SHORT_CONDITIONS: dict[str, str] = {
    "q_learning": "q-learn",
    "policy_shaping": "shaping",
    "amps": "amps",
    "active_amps": "active",
    "active_amps_no_requests": "no-reqs",
    "random_requests": "random",
}
"""The conditions' short names, where the robots table is narrow (the help lists them)."""


def needed(columns: Sequence[Column]) -> int:
    return sum(c.width + GAP for c in columns)


def fit_columns(layouts: Sequence[Sequence[Column]], room: int) -> tuple[Column, ...]:
    """The first layout that fits `room` cells, its growing columns widened into what is left;
    if none fits, the narrowest, its first column narrowed (to 3 cells at least)."""
    for layout in layouts:
        spare = room - needed(layout)
        if spare >= 0:
            break
    columns = list(layouts[-1] if spare < 0 else layout)
    if spare < 0:
        first = columns[0]
        columns[0] = Column(first.key, first.header, max(3, first.width + spare), 0, first.cut)
        return tuple(columns)
    for i, column in enumerate(columns):
        more = min(column.grow, spare)
        if more:
            columns[i] = Column(column.key, column.header, column.width + more, 0, column.cut)
            spare -= more
    return tuple(columns)


def fit_text(text: str, width: int, cut: Cut = "end") -> str:
    """`text` in at most `width` cells, cut with an ellipsis where it is longer."""
    if len(text) <= width:
        return text
    if width <= 1:
        return text[:width]
    if cut == "left":
        return text[len(text) - width :]
    if cut == "middle":
        keep = (width - 1) // 2
        tail = text[text.rfind("-") :] if "-" in text[1:] else text[len(text) - keep :]
        if len(tail) > keep:
            tail = text[len(text) - keep :]
        return text[: width - 1 - len(tail)] + "…" + tail
    return text[: width - 1] + "…"


def fit_condition(condition: str, width: int) -> str:
    """A condition's name, or its short name where the column is narrower."""
    if len(condition) > width:
        condition = SHORT_CONDITIONS.get(condition, condition)
    return fit_text(condition, width)


def fit_line(variants: Sequence[str], width: int) -> str:
    """The first of `variants` (longest first) that fits `width` cells, else the last, cut."""
    for line in variants:
        if len(line) <= width:
            return line
    return fit_text(variants[-1], width)
