"""The teacher console's figures: key press to label arrival, and frame time with 16 robots.

1. Latency: a robot (its own Zenoh session, over TCP on loopback) publishes a query; once the
   console shows it, the bench presses "a" through Textual's Pilot and times the press until the
   robot's subscriber receives the label. p50 and p99 over `--presses` presses.
2. Frame time: 16 robots with a pending request each, episodes streaming in and a query shown;
   one frame is bringing the panes up to date plus the compositor's full render of the screen.

Run: .venv/bin/python -m bench.bench_console [--presses 300]
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import threading
import time
from typing import Any

from bench import percentile
from schemas.messages import AttentionRequest, EpisodeSummary, FeedbackLabel, FeedbackQuery
from services.bus import Bus, ZenohOptions, held_tcp_endpoint
from services.teacher_console.app import BusEvent, TeacherConsole
from services.teacher_console.bridge import Bridge, Publisher, Sink
from services.teacher_console.settings import ConsoleSettings

STUDY = "bench"
TEACHER = "tutor"


def make_app(bus: Bus) -> tuple[TeacherConsole, list[Bridge]]:
    bridges: list[Bridge] = []

    def link(sink: Sink) -> Publisher:
        bridge = Bridge(bus, TEACHER, sink, check_period_s=0.1)
        bridges.append(bridge)
        bridge.start()
        return bridge

    return TeacherConsole(ConsoleSettings(study=STUDY, teacher=TEACHER), link), bridges


async def wait_until(pilot: Any, done: Any, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not done():
        if time.monotonic() > deadline:
            raise TimeoutError("bench timed out")
        await pilot.pause(0.001)


def latency(presses: int) -> list[float]:
    with held_tcp_endpoint() as endpoint:  # held until this session listens on it
        robot = Bus(ZenohOptions(listen=[endpoint]), STUDY, "learner", "r0")
    teacher = Bus(ZenohOptions(connect=[endpoint]), STUDY, "teacher", TEACHER)
    arrived: dict[str, float] = {}
    got = threading.Event()

    def on_label(label: FeedbackLabel, _key: str) -> None:
        arrived[label.query_id or ""] = time.perf_counter()
        got.set()

    robot.subscribe(robot.keys.label("*", "r0"), FeedbackLabel, on_label)
    app, bridges = make_app(teacher)
    times: list[float] = []

    async def drive() -> None:
        async with app.run_test(size=(120, 40)) as pilot:
            await wait_until(pilot, lambda: app.connected)
            await pilot.pause(0.3)
            for i in range(presses):
                q = FeedbackQuery(
                    robot="r0", episode=0, step=i, total_steps=i, state=i % 40, action=1
                )
                got.clear()
                robot.publish(robot.keys.query("r0"), q)
                await wait_until(pilot, lambda q=q: app.shown_query_id == q.query_id)
                start = time.perf_counter()
                await pilot.press("a")
                while not got.is_set():
                    await asyncio.sleep(0)
                times.append(arrived[q.query_id] - start)

    try:
        asyncio.run(drive())
    finally:
        for bridge in bridges:
            bridge.close()
        teacher.close()
        robot.close()
    return times


def frame_times(frames: int, robots: int = 16) -> tuple[list[float], list[float]]:
    """Per frame: (the panes' update + Textual's frame callbacks that drew it, which lay out and
    render the changed regions), and (the update + a full repaint of the screen)."""
    app = TeacherConsole(ConsoleSettings(study=STUDY, teacher=TEACHER), lambda sink: _Null())
    times: list[float] = []
    full: list[float] = []

    async def drive() -> None:
        async with app.run_test(size=(160, 50)) as pilot:
            for r in range(robots):
                app.post_message(
                    BusEvent(
                        AttentionRequest(
                            robot=f"r{r}",
                            n_states=3,
                            confidence=r / robots,
                            total_steps=0,
                            wait_s=600,
                        )
                    )
                )
            app.post_message(
                BusEvent(
                    FeedbackQuery(robot="r0", episode=0, step=0, total_steps=0, state=1, action=0)
                )
            )
            await pilot.pause()
            screen = app.screen
            drawing: list[float] = []
            frame = screen._on_timer_update

            def timed_frame() -> None:
                start = time.perf_counter()
                frame()
                drawing.append(time.perf_counter() - start)

            screen._on_timer_update = timed_frame  # type: ignore[method-assign]
            screen._update_timer._callback = timed_frame
            for f in range(frames):
                summary = EpisodeSummary(
                    robot=f"r{f % robots}",
                    condition="active_amps",
                    episode=f // robots,
                    episodes_total=1000,
                    return_=float(f % 13 - 6),
                    steps=20,
                    total_steps=20 * f,
                    hazards=0,
                    terminated=True,
                    queries=0,
                    labels_positive=0,
                    labels_negative=0,
                    wall_time_s=0.1,
                )
                app.state.on_episode(summary)
                drawing.clear()
                start = time.perf_counter()
                app._refresh_tables()
                app._refresh_active()
                update = time.perf_counter() - start
                await pilot.pause()
                times.append(update + sum(drawing))
                app.state.on_episode(summary.model_copy(update={"episode": summary.episode + 1}))
                start = time.perf_counter()
                app._refresh_tables()
                app.screen._refresh_layout()
                app.screen._compositor.render_full_update()
                full.append(time.perf_counter() - start)
                await pilot.pause()

    asyncio.run(drive())
    return times, full


class _Null:
    connected = True

    def publish(self, message: object) -> bool:
        return True

    def request_render(self, robot: str, state: int | None, token: int) -> None:
        return None


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_console")
    parser.add_argument("--presses", type=int, default=300)
    parser.add_argument("--frames", type=int, default=200)
    args = parser.parse_args()
    times = [t * 1000 for t in latency(args.presses)]
    print(
        f"key press -> label at the robot ({len(times)} presses, separate Zenoh sessions over "
        f"TCP loopback): p50 {statistics.median(times):.2f} ms, p99 {percentile(times, 99):.2f} "
        f"ms, max {max(times):.2f} ms"
    )
    partial, full = frame_times(args.frames)
    for name, values in (("frame (update + draw)", partial), ("full repaint", full)):
        ms = [t * 1000 for t in values]
        print(
            f"{name} with 16 robots queueing ({len(ms)} frames, 160x50): p50 "
            f"{statistics.median(ms):.2f} ms, p99 {percentile(ms, 99):.2f} ms"
        )


if __name__ == "__main__":
    main()
