"""`amps run`'s results table: every cell whole at 80 and 120 columns (in parts, each with the
condition's column, when too wide) and in one table when piped (PIPED_WIDTH)."""

from __future__ import annotations

import io
from pathlib import Path

import pytest
from rich.console import Console

from amps.launcher import RunResult, print_table
from amps.progress import PIPED_WIDTH
from amps.text import fitting_tables

CONDITIONS = ["q_learning", "policy_shaping", "active_amps_no_requests", "random_requests"]


def row(condition: str, robots: int) -> dict[str, object]:
    return {
        "condition": condition,
        "robots": robots,
        "final_return": -13.25,
        "auc": 0.8312,
        "auc_std": 0.1234,
        "episodes_to_teacher_path": 123,
        "final_agreement": 0.875,
        "acting_to_path": "n/a",
        "final_acting_agreement": 1.0,
        "labels": 1234.0,
        "hazards": 12.5,
    }


def printed(width: int, tmp_path: Path) -> str:
    out = io.StringIO()
    result = RunResult(tmp_path, [], [row(c, 12) for c in CONDITIONS])
    print_table(Console(file=out, width=width), result)
    return out.getvalue()


@pytest.mark.parametrize("width", [80, 120, PIPED_WIDTH])
def test_the_results_table_prints_every_cell_whole(width: int, tmp_path: Path) -> None:
    text = printed(width, tmp_path)
    lines = text.splitlines()
    # the run folder's paths are printed whole (soft-wrapped, to be copied), however long
    lines = [line for line in lines if str(tmp_path) not in line]
    assert "…" not in text and max(len(line) for line in lines) <= width
    headers = ["final ret.", "AUC", "to path", "agr.", "acting path", "acting agr.", "labels"]
    for cell in [*headers, "hazards", "-13.2", "0.83 ± 0.12", "88%", "100%", "1234", "12.5"]:
        assert cell in text, (width, cell)
    parts = text.count("Results per condition")
    for condition in CONDITIONS:  # the condition on one line, in every part
        assert text.count(f"{condition} (12)") == parts, (width, condition)
    assert (parts == 1) == (width == PIPED_WIDTH)
    assert text.count("Results per condition (continued)") == parts - 1


def test_a_table_in_parts_has_parts_about_as_wide_as_each_other() -> None:
    """Split, the columns go into as few parts as the greedy fill needs, but spread so that
    no part is left with a lone column."""
    headers = ["condition", *(f"measure {i}" for i in range(8))]
    rows = [["policy_shaping (12)", *(f"{i}.25 ± 0.01" for i in range(8))]]
    console = Console(file=io.StringIO(), width=120)
    parts = fitting_tables(console, "title", headers, rows)
    assert [len(part.columns) for part in parts] == [5, 5]  # greedy: 7 measures, then 1 alone
    assert all(part.columns[0].header == "condition" for part in parts)
    assert [part.title for part in parts] == ["title", "title (continued)"]
