"""The recorder: messages per second it stores without loss, its disk use, what kill -9 loses.

    .venv/bin/python -m bench.bench_recorder [--robots 16] [--episodes 40] [--flood 50000]

1. The store alone: step events appended in the recorder's batches (no Zenoh).
2. A flood: labels (must arrive, BLOCK) and step events (telemetry, DROP) published as fast as
   one process can, to a recorder in its own process; stored against sent.
3. A study: the sim, the recorder and `--robots` Q-learning learners, each its own process,
   stepping as fast as they can; every step event must be in the store (their count is checked
   against the episodes' step counts, which the learners report exactly).
4. kill -9: labels at a steady rate, the recorder killed mid-stream; what it had not committed.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from amps.processes import ProcessGroup
from schemas import encode
from schemas.messages import FeedbackLabel, StepEvent
from schemas.study import StudySpec
from services.bus import Bus, ZenohOptions, held_tcp_endpoint
from services.recorder.service import BATCH
from services.recorder.store import Store, record_of


def step(i: int, robot: str = "r0") -> StepEvent:
    return StepEvent(
        robot=robot,
        episode=i // 100,
        step=i % 100,
        total_steps=i + 1,
        state=i % 36,
        action=i % 4,
        reward=-1.0,
        next_state=(i + 1) % 36,
        terminated=False,
        truncated=False,
    )


def label(i: int) -> FeedbackLabel:
    return FeedbackLabel(
        label_id=f"bench-{i:08d}", robot="r0", teacher="oracle", state=i % 36, action=0, label=1
    )


def disk_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.parent.glob(path.name + "*"))


def bench_store(folder: Path, n: int) -> None:
    path = folder / "alone.sqlite"
    records = [
        record_of("amps/b/robot/r0/step", m, encode(m), time.time()) for m in map(step, range(n))
    ]
    with Store.create_or_append(path) as store:
        t0 = time.perf_counter()
        for i in range(0, n, BATCH):
            store.append(records[i : i + BATCH])
        elapsed = time.perf_counter() - t0
    per_k = disk_bytes(path) / (n / 1000)
    print(
        f"1. store alone: {n / elapsed:,.0f} step events/s appended ({BATCH} per commit); "
        f"disk {per_k / 1024:.0f} KiB per 1000 step events"
    )


def recorder(path: Path, endpoint: str, log: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.recorder",
            "--study",
            "b",
            "--store",
            str(path),
            "--connect",
            endpoint,
            "--no-policies",
        ],
        stdout=log.open("ab"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def wait_alive(bus: Bus, name: str) -> None:
    deadline = time.monotonic() + 30
    while name not in bus.alive(timeout=0.3):
        if time.monotonic() > deadline:
            raise SystemExit(f"{name} did not come up")
    time.sleep(0.3)


def stop(proc: subprocess.Popen[bytes]) -> None:
    proc.send_signal(signal.SIGTERM)
    proc.wait(60)


def count(path: Path, kind: str) -> int:
    with Store.open_readonly(path, check=False) as store:
        return store.count(kind)


def bench_flood(folder: Path, n: int) -> None:
    path = folder / "flood.sqlite"
    with (
        held_tcp_endpoint() as endpoint,
        Bus(ZenohOptions(listen=[endpoint]), "b", "bench", "publisher") as bus,
    ):
        proc = recorder(path, endpoint, folder / "flood.log")
        wait_alive(bus, "recorder/recorder")
        for name, make in (("labels (BLOCK)", label), ("step events (DROP)", step)):
            kind = "feedback.label" if make is label else "robot.step"
            messages = [make(i) for i in range(n)]
            key = bus.keys.label("oracle", "r0") if make is label else bus.keys.step_event("r0")
            t0 = time.perf_counter()
            for m in messages:
                bus.publish(key, m)
            sent_s = time.perf_counter() - t0
            deadline = time.monotonic() + 60
            last, still_since = -1, time.monotonic()
            while (now := count(path, kind)) < n and time.monotonic() < deadline:
                if now != last:
                    last, still_since = now, time.monotonic()
                elif time.monotonic() - still_since > 2.0:
                    break  # nothing more is coming: the rest was dropped
                time.sleep(0.05)
            stored_s = time.perf_counter() - t0
            stored = count(path, kind)
            print(
                f"2. flood of {name}: sent {n / sent_s:,.0f}/s; stored {stored}/{n} "
                f"({n - stored} lost), all committed after {stored_s:.2f} s "
                f"= {stored / stored_s:,.0f}/s"
            )
        stop(proc)
    print(f"   disk: {disk_bytes(path) / (2 * n / 1000) / 1024:.0f} KiB per 1000 messages")


def bench_study(folder: Path, robots: int, episodes: int) -> None:
    spec = StudySpec.model_validate(
        {
            "study": {"id": "b", "episodes": episodes},
            "env": {"id": "amps/CautiousGrid-v0"},
            "robots": [{"condition": "q_learning", "count": robots}],
        }
    )
    path = folder / "study.sqlite"
    procs = ProcessGroup(folder / "logs")
    with (
        held_tcp_endpoint() as endpoint,
        Bus(ZenohOptions(listen=[endpoint]), "b", "launcher", "bench") as bus,
    ):
        flags = ["--connect", endpoint]
        try:
            procs.start(
                "recorder",
                [
                    sys.executable,
                    "-m",
                    "services.recorder",
                    "--study",
                    "b",
                    "--store",
                    str(path),
                    "--no-policies",
                    *flags,
                ],
            )
            procs.start("sim", [sys.executable, "-m", "services.sim", "--study", "b", *flags])
            wait_alive(bus, "recorder/recorder")
            wait_alive(bus, "sim/sim")
            runs = spec.robot_runs()
            for run in runs:
                spec_path = folder / f"{run.robot}.json"
                spec_path.write_text(run.model_dump_json(), encoding="utf-8")
                procs.start(
                    run.robot,
                    [sys.executable, "-m", "services.learner", "--spec", str(spec_path), *flags],
                )
            learners = {run.robot for run in runs}
            t0 = time.monotonic()
            while not all(procs.children[r].returncode() == 0 for r in learners):
                procs.check(allowed_to_finish=learners)
                time.sleep(0.05)
            elapsed = time.monotonic() - t0
            time.sleep(1.0)
        finally:
            procs.stop_all(timeout=30)
    with Store.open_readonly(path) as store:
        steps = store.count("robot.step")
        sent = store.rows("SELECT sum(steps) AS n, count(*) AS e FROM episodes")[0]
        total = store.count()
        span = store.rows(
            "SELECT max(received_at) - min(received_at) AS s FROM messages "
            "WHERE type LIKE 'robot.%'"
        )[0]["s"]
    print(
        f"3. study of {robots} robots x {episodes} episodes ({elapsed:.1f} s with start-up, "
        f"{span:.1f} s stepping): {total} messages stored, {total / span:,.0f}/s while "
        "stepping; step events "
        f"{steps}/{sent['n']} ({sent['n'] - steps} lost), episodes {sent['e']}/"
        f"{robots * episodes}; disk {disk_bytes(path) / (total / 1000) / 1024:.0f} KiB per "
        "1000 messages"
    )


def bench_kill(folder: Path, rate: float, seconds: float) -> None:
    path = folder / "kill.sqlite"
    with (
        held_tcp_endpoint() as endpoint,
        Bus(ZenohOptions(listen=[endpoint]), "b", "bench", "publisher") as bus,
    ):
        proc = recorder(path, endpoint, folder / "kill.log")
        wait_alive(bus, "recorder/recorder")
        key = bus.keys.label("oracle", "r0")
        n = int(rate * seconds)
        t0 = time.monotonic()
        killed_after = n // 2
        for i in range(n):
            if i == killed_after:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
                break
            bus.publish(key, label(i))
            delay = t0 + (i + 1) / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    stored = count(path, "feedback.label")
    lost = killed_after - stored
    print(
        f"4. kill -9 at {rate:,.0f} labels/s: {killed_after} published, {stored} stored: "
        f"{lost} lost = the last {lost / rate * 1e3:.0f} ms before the kill"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=16)
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--flood", type=int, default=50_000)
    parser.add_argument("--store-n", type=int, default=200_000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        bench_store(folder, args.store_n)
        bench_flood(folder, args.flood)
        bench_study(folder, args.robots, args.episodes)
        bench_kill(folder, rate=2000, seconds=4)


if __name__ == "__main__":
    main()
