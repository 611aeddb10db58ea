"""Snapshots of the console's main screens (pytest-textual-snapshot)."""

from __future__ import annotations

from typing import Any

import pytest

from schemas.messages import AttentionRelease
from services.teacher_console.app import BusConnection, BusEvent, TeacherConsole
from tests.test_console_app import episode, make_console, query, request

pytest.importorskip("pytest_textual_snapshot")

SIZE = (120, 40)


class FrozenClock:
    """Waiting times that do not move, so a snapshot is the same on every run."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def busy_console() -> TeacherConsole:
    app, _ = make_console(distractor_seed=7)
    clock = FrozenClock()
    app.state.clock = clock
    app.distractor.clock = clock
    return app


async def fill(pilot: Any) -> None:
    app: TeacherConsole = pilot.app
    clock = app.state.clock
    for i, name in enumerate(["arm-0", "arm-1", "arm-2", "arm-3"]):
        for n, ret in enumerate([-12.0, -8.0, -5.0 + i, -1.0, 2.0 - i]):
            app.post_message(BusEvent(episode(name, n, ret)))
    await pilot.pause()
    gone = request("arm-3", wait_s=5)
    for name, conf in [("arm-1", 0.42), ("arm-2", 0.13), ("arm-3", 0.77)]:
        app.post_message(BusEvent(request(name, n=3, confidence=conf)))
        await pilot.pause()
        clock.now += 2.5  # type: ignore[attr-defined]
    app.post_message(BusEvent(gone))
    await pilot.pause()
    app.post_message(
        BusEvent(
            AttentionRelease(
                request_id=gone.request_id, robot="arm-3", by="arm-3", reason="expired"
            )
        )
    )
    await pilot.pause()


async def settle(pilot: Any) -> None:
    """Let every posted message (and the picture) land, whatever the machine's load."""
    await pilot.pause(0.2)
    pilot.app._refresh_tables()
    await pilot.pause()


async def serving(pilot: Any) -> None:
    await fill(pilot)
    app: TeacherConsole = pilot.app
    await pilot.press("n")
    active = app.state.active
    assert active is not None
    app.post_message(BusEvent(query(active.robot, active.request_id)))
    await settle(pilot)


async def idle(pilot: Any) -> None:
    await fill(pilot)
    await settle(pilot)


async def lost(pilot: Any) -> None:
    await fill(pilot)
    pilot.app.post_message(BusConnection(False))
    await settle(pilot)


def test_snapshot_queue(snap_compare: Any) -> None:
    assert snap_compare(busy_console(), terminal_size=SIZE, run_before=idle)


def test_snapshot_serving_a_request(snap_compare: Any) -> None:
    assert snap_compare(busy_console(), terminal_size=SIZE, run_before=serving)


def test_snapshot_bus_lost(snap_compare: Any) -> None:
    assert snap_compare(busy_console(), terminal_size=SIZE, run_before=lost)


def test_snapshot_help(snap_compare: Any) -> None:
    assert snap_compare(
        busy_console(), terminal_size=SIZE, press=["question_mark"], run_before=settle
    )
