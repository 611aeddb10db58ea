"""Wording shared by the `amps` command's output, tables and plots."""

from __future__ import annotations

from rich.box import SIMPLE_HEAD, Box
from rich.console import Console
from rich.measure import Measurement
from rich.table import Table


def count(n: int, noun: str) -> str:
    """'1 robot', '2 robots', '0 robots': a number and its noun, in the singular for one."""
    return f"{n} {noun}{'' if n == 1 else 's'}"


def fitting_tables(
    console: Console,
    title: str,
    headers: list[str],
    rows: list[list[str]],
    continued: str | None = None,
    frame: Box = SIMPLE_HEAD,
    pad_edge: bool = False,
) -> list[Table]:
    """The table of `headers` and `rows` (its first column the row's name, the others
    numbers), or if it is wider than `console`, its columns in as few parts as fit, each
    part with the first column and the parts about as wide as each other; the parts after the
    first titled `continued` (default: the title, continued). `frame` and `pad_edge` are the
    tables' box and edge padding. `amps run`'s and `amps sweep`'s results tables."""

    def table(columns: list[int], first: bool) -> Table:
        out = Table(
            title=title if first else (continued or f"{title} (continued)"),
            title_justify="left",
            box=frame,
            pad_edge=pad_edge,
        )
        for i in columns:
            if i == 0:
                out.add_column(headers[0], min_width=min(18, console.width // 4), overflow="fold")
            else:
                out.add_column(headers[i], justify="right", no_wrap=True)
        for row in rows:
            out.add_row(*(row[i] for i in columns))
        return out

    def width(columns: list[int]) -> int:
        wide = console.options.update(width=100_000)  # the table's own width, unclamped
        return Measurement.get(console, wide, table(columns, True)).maximum

    def pack(limit: int) -> list[list[int]]:
        """The columns in order, a new part whenever the next would make one wider than
        `limit` (each part has at least one column besides the first)."""
        parts: list[list[int]] = [[0]]
        for i in range(1, len(headers)):
            if len(parts[-1]) > 1 and width([*parts[-1], i]) > limit:
                parts.append([0])
            parts[-1].append(i)
        return parts

    parts = pack(console.width)
    if len(parts) > 1:  # the least width that needs no more parts: no part of one lone column
        low, high = 1, console.width
        while low < high:
            mid = (low + high) // 2
            low, high = (low, mid) if len(pack(mid)) <= len(parts) else (mid + 1, high)
        parts = pack(low)
    return [table(columns, n == 0) for n, columns in enumerate(parts)]
