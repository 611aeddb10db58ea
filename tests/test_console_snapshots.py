"""Snapshots of the console's main screens (pytest-textual-snapshot), at the two common terminal
sizes: 120x40 and 80x24. Every column, key and legend must be there, uncut, at both."""

from __future__ import annotations

from typing import Any

import pytest

from schemas.messages import AttentionRelease
from services.teacher_console.app import BusConnection, BusEvent, TeacherConsole
from tests.test_console_app import episode, make_console, query, request

pytest.importorskip("pytest_textual_snapshot")

SIZES = pytest.mark.parametrize("size", [(120, 40), (80, 24)], ids=["120x40", "80x24"])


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
    """The robots of deploy/studies/human.toml: two policy-shaping robots some episodes in, two
    Active AMPS robots in their first episode (their condition known from their requests), one
    of which gave up waiting twice."""
    app: TeacherConsole = pilot.app
    clock = app.state.clock
    for i, name in enumerate(["policy-shaping-0", "policy-shaping-1"]):
        for n, ret in enumerate([-112.0, -108.0, -25.0 + i, -11.0, 2.0 - i]):
            app.post_message(BusEvent(episode(name, n, ret)))
    await pilot.pause()
    for _ in range(2):
        gone = request("active-amps-1", wait_s=5, condition="active_amps")
        app.post_message(BusEvent(gone))
        await pilot.pause()
        clock.now += 6.0  # type: ignore[attr-defined]
        app.post_message(
            BusEvent(
                AttentionRelease(
                    request_id=gone.request_id,
                    robot="active-amps-1",
                    by="active-amps-1",
                    reason="expired",
                )
            )
        )
        await pilot.pause()
    for name, conf in [("active-amps-0", 0.42), ("active-amps-1", 0.13)]:
        app.post_message(BusEvent(request(name, n=3, confidence=conf, condition="active_amps")))
        await pilot.pause()
        clock.now += 2.5  # type: ignore[attr-defined]
    app.state.glance("policy-shaping-0").labels_given = 31
    app.state.glance("policy-shaping-1").labels_given = 27
    app.state.labels_given = 58


async def settle(pilot: Any) -> None:
    """Let every posted message (and the picture) land, whatever the machine's load: no
    fixed pause, each waits until the screen has processed what is pending."""
    await pilot.pause()
    await pilot.wait_for_scheduled_animations()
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


async def away_watching(pilot: Any) -> None:
    """Away, watching a policy-shaping robot whose action waits for a label."""
    await fill(pilot)
    pilot.app.post_message(BusEvent(query("policy-shaping-0")))
    await pilot.press("w", "w", "w", "p")
    await settle(pilot)


async def lost(pilot: Any) -> None:
    await fill(pilot)
    pilot.app.post_message(BusConnection(False))
    await settle(pilot)


@SIZES
def test_snapshot_queue(snap_compare: Any, size: tuple[int, int]) -> None:
    assert snap_compare(busy_console(), terminal_size=size, run_before=idle)


@SIZES
def test_snapshot_serving_a_request(snap_compare: Any, size: tuple[int, int]) -> None:
    assert snap_compare(busy_console(), terminal_size=size, run_before=serving)


@SIZES
def test_snapshot_away_watching(snap_compare: Any, size: tuple[int, int]) -> None:
    assert snap_compare(busy_console(), terminal_size=size, run_before=away_watching)


@SIZES
def test_snapshot_bus_lost(snap_compare: Any, size: tuple[int, int]) -> None:
    assert snap_compare(busy_console(), terminal_size=size, run_before=lost)


@SIZES
def test_snapshot_help(snap_compare: Any, size: tuple[int, int]) -> None:
    assert snap_compare(
        busy_console(), terminal_size=size, press=["question_mark"], run_before=settle
    )
