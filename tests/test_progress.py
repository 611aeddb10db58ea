"""amps/progress.py: a command's progress bar keeps its counts in the file its parent names."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest
from rich.console import Console

from amps import progress
from amps.progress import PROGRESS_FILE, progress_bar, read_progress, write_progress


def quiet() -> Console:
    return Console(file=io.StringIO())


def test_the_bar_keeps_its_counts_in_the_named_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "progress.json"
    monkeypatch.setenv(PROGRESS_FILE, str(target))
    monkeypatch.setattr(progress, "MIRROR_S", 3600.0)  # only the forced writes, in this test
    with progress_bar(console=quiet(), show=False) as bar:
        task = bar.add_task("s", total=40)
        assert json.loads(target.read_text()) == {"completed": 0, "total": 40}
        for _ in range(12):
            bar.advance(task)
        assert read_progress(target) == 0  # not written again within MIRROR_S
    assert json.loads(target.read_text()) == {"completed": 12, "total": 40}  # as it stopped
    assert not target.with_name("progress.json.part").exists()


def test_the_bar_writes_at_most_every_mirror_s(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "progress.json"
    monkeypatch.setenv(PROGRESS_FILE, str(target))
    monkeypatch.setattr(progress, "MIRROR_S", 0.0)
    with progress_bar(console=quiet(), show=False) as bar:
        task = bar.add_task("s", total=10)
        bar.update(task, completed=7)
        assert read_progress(target) == 7


def test_without_the_variable_nothing_is_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv(PROGRESS_FILE, raising=False)
    monkeypatch.chdir(tmp_path)
    with progress_bar(console=quiet()) as bar:
        bar.advance(bar.add_task("s", total=2))
    assert list(tmp_path.iterdir()) == []


def test_reading_counts_that_are_not_there_gives_none(tmp_path: Path) -> None:
    assert read_progress(tmp_path / "missing.json") is None
    for text in ("", "{", '{"completed": "3"}', '{"completed": -1}', "[1]"):
        (tmp_path / "bad.json").write_text(text)
        assert read_progress(tmp_path / "bad.json") is None
    write_progress(tmp_path / "no-such-folder" / "p.json", 1, 2)  # let go, not raised
    write_progress(tmp_path / "p.json", 3, 9)
    assert read_progress(tmp_path / "p.json") == 3
