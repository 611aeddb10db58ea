"""Wording shared by the `amps` command's output, tables and plots."""

from __future__ import annotations

from collections import defaultdict
from typing import Any

from rich.box import SIMPLE_HEAD, Box
from rich.console import Console
from rich.measure import Measurement
from rich.table import Table


def count(n: int, noun: str) -> str:
    """'1 robot', '2 robots', '0 robots': a number and its noun, in the singular for one."""
    return f"{n} {noun}{'' if n == 1 else 's'}"


def group_labels(rows: list[dict[str, Any]]) -> dict[str, str]:
    """Each robot's group in tables and plots: its condition; where the study has two groups
    of one condition (robots PREFIX-i of two prefixes: e.g. robots that start late), the
    condition and the group's prefix (but for the group the condition names), so that the
    groups stay apart."""
    prefixes: dict[str, set[str]] = defaultdict(set)
    of_robot: dict[str, tuple[str, str | None]] = {}
    for row in rows:
        robot, condition = str(row["robot"]), str(row["condition"])
        head, _, tail = robot.rpartition("-")
        prefix = head if head and tail.isdigit() else None
        of_robot[robot] = (condition, prefix)
        if prefix is not None:
            prefixes[condition].add(prefix)

    def label(condition: str, prefix: str | None) -> str:
        apart = prefix is not None and len(prefixes[condition]) > 1
        default = prefix == condition.replace("_", "-")  # the group named by its condition
        return f"{condition} · {prefix}" if apart and not default else condition

    return {robot: label(*of) for robot, of in of_robot.items()}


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
