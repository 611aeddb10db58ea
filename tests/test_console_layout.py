"""The console's fitting to the terminal and its legends: pure functions, no Textual app."""

from __future__ import annotations

import pytest

from services.teacher_console.layout import (
    GAP,
    QUEUE,
    ROBOTS,
    SHORT_CONDITIONS,
    fit_columns,
    fit_condition,
    fit_line,
    fit_text,
    needed,
)
from services.teacher_console.legend import (
    BLOCKS,
    CLIFF,
    FROZEN_LAKE,
    GRID,
    TAXI,
    legend_for,
    plain,
)


def test_the_widest_layout_that_fits_and_its_growing_columns() -> None:
    wide, narrow = QUEUE
    assert fit_columns(QUEUE, needed(wide)) == wide
    roomy = fit_columns(QUEUE, needed(wide) + 100)
    assert roomy[0].width == wide[0].width + wide[0].grow  # grown as far as it may
    assert [c.key for c in fit_columns(QUEUE, needed(wide) - 1)] == [c.key for c in narrow]
    tight = fit_columns(QUEUE, needed(narrow) - 2)  # nothing fits: the first column gives way
    assert tight[0].width == narrow[0].width - 2
    assert sum(c.width + GAP for c in tight) == needed(narrow) - 2


@pytest.mark.parametrize("room", [47, 75])  # the robots table at 80 and at 120 columns
def test_robots_keep_labels_and_pending(room: int) -> None:
    columns = fit_columns(ROBOTS, room)
    assert {"robot", "condition", "episode", "returns", "labels", "pending"} <= {
        c.key for c in columns
    }
    assert needed(columns) <= room
    assert all(len(c.header) <= c.width for c in columns)


def test_values_are_cut_with_an_ellipsis_a_name_keeping_its_number() -> None:
    assert fit_text("active-amps-1", 16) == "active-amps-1"
    assert fit_text("active-amps-1", 10, "middle") == "active-…-1"
    assert fit_text("policy-shaping-12", 9, "middle") == "polic…-12"
    assert fit_text("robotwithoutdash", 8, "middle") == "robo…ash"
    assert fit_text("▁▂▃▄▅▆", 3, "left") == "▄▅▆"  # the latest returns
    assert fit_text("waiting for", 8) == "waiting…"
    assert fit_condition("policy_shaping", 14) == "policy_shaping"
    assert fit_condition("policy_shaping", 7) == SHORT_CONDITIONS["policy_shaping"]
    assert all(len(short) <= 7 for short in SHORT_CONDITIONS.values())
    assert fit_line(["a long line", "short"], 6) == "short"
    assert fit_line(["a long line", "shorter"], 4) == "sho…"


GRID_DRAWING = "  (up)\n.........\n.#######.\n@.......G\nHHHHHHHHH\n"
FROZEN_DRAWING = "  (Down)\n\x1b[41mS\x1b[0mFFF\nFHFH\nFFFH\nHFFG\n"
CLIFF_DRAWING = "o  o  o\no  o  o\nx  C  T\n\n"
TAXI_DRAWING = "+-----+\n|R: :G|\n|\x1b[43m \x1b[0m: : |\n|Y: :B|\n+-----+\n"
BLOCKS_DRAWING = "\nhand: empty\n [R]  [G]  [B]   .  \n===0====1====2====P=|\n"


def test_each_environments_drawing_has_its_legend() -> None:
    assert legend_for(GRID_DRAWING) is GRID
    assert legend_for(FROZEN_DRAWING) is FROZEN_LAKE
    assert legend_for(CLIFF_DRAWING) is CLIFF
    assert legend_for(TAXI_DRAWING) is TAXI
    assert legend_for(BLOCKS_DRAWING) is BLOCKS
    assert legend_for(BLOCKS_DRAWING, image=True) is not BLOCKS
    assert legend_for("state 17") is None and legend_for("") is None
    assert plain(FROZEN_DRAWING).splitlines()[1] == "SFFF"


def test_a_legend_fits_its_line() -> None:
    full = GRID.line().plain
    assert full.startswith("@ robot  H pit  G goal")
    assert GRID.line(len(full)).plain == full
    single = GRID.line(len(full) - 1).plain  # one space apart before any symbol is left out
    assert single.startswith("@ robot H pit G goal") and "last move" in single
    short = GRID.line(20).plain
    assert len(short) <= 20 and short.startswith("@ robot")
