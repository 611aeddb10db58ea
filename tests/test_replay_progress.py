"""`amps replay`'s progress: piped, a plain line at the start and every PIPED_PROGRESS_S and the
bar once as it ends, on the error output; --no-progress, none. No Zenoh: the bus is a fake."""

from __future__ import annotations

from pathlib import Path
from types import TracebackType
from typing import Any, ClassVar

import pytest

import amps.progress
import services.bus
from amps.replay import build_parser, replay_main
from schemas import Message, encode
from schemas.messages import FeedbackLabel
from services.recorder.store import Store, record_of

MESSAGES = 5


class FakeBus:
    """Stands in for services.bus.Bus: keeps what is published, opens no session."""

    published: ClassVar[list[str]] = []

    def __init__(self, *_args: Any) -> None:
        FakeBus.published = []

    def __enter__(self) -> FakeBus:
        return self

    def __exit__(self, *_exc: type[BaseException] | BaseException | TracebackType | None) -> None:
        return None

    def publish(self, key: str, _message: Message) -> None:
        FakeBus.published.append(key)


def a_store(path: Path) -> Path:
    with Store.create_or_append(path, study="rec") as store:
        for i in range(MESSAGES):
            m = FeedbackLabel(
                label_id=f"label-{i:05d}", robot="r0", teacher="oracle", state=i, action=0, label=1
            )
            store.append([record_of("amps/rec/teacher/oracle/label/r0", m, encode(m), 100.0 + i)])
    return path


def run_replay(tmp_path: Path, *flags: str) -> int:
    store = a_store(tmp_path / "s.sqlite")
    return replay_main(build_parser().parse_args([str(store), "--speed", "0", *flags]))


@pytest.fixture(autouse=True)
def fake_bus(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(services.bus, "Bus", FakeBus)


def test_replay_piped_says_a_plain_line_at_the_start_and_the_bar_as_it_ends(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert run_replay(tmp_path) == 0
    said = capsys.readouterr()
    assert "\r" not in said.err + said.out and "\x1b" not in said.err + said.out
    progress = [line for line in said.err.splitlines() if "messages" in line]
    assert progress[0] == f"replay of rec: 0/{MESSAGES} messages"  # at once
    assert len(progress) == 2  # within 30 s: no other line but rich's bar, drawn once at the end
    assert f"{MESSAGES}/{MESSAGES} messages" in progress[-1] and "━" in progress[-1]
    assert said.out == f"replayed {MESSAGES} of {MESSAGES} messages\n"
    assert len(FakeBus.published) == MESSAGES


def test_replay_piped_says_a_line_every_piped_progress_s(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(amps.progress, "PIPED_PROGRESS_S", 0.0)  # here: at each message
    assert run_replay(tmp_path, "--study", "again") == 0
    lines = [line for line in capsys.readouterr().err.splitlines() if "messages" in line]
    assert lines[:-1] == [f"replay of again: {n}/{MESSAGES} messages" for n in range(MESSAGES + 1)]


def test_replay_with_no_progress_says_none(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(amps.progress, "PIPED_PROGRESS_S", 0.0)
    assert run_replay(tmp_path, "--no-progress") == 0
    said = capsys.readouterr()
    assert said.err == ""
    assert said.out == f"replayed {MESSAGES} of {MESSAGES} messages\n"
