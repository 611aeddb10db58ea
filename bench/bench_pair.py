"""Where a step's time goes: one learner against the sim and the oracle, CPU per step of each.

    .venv/bin/python -m bench.bench_pair [--episodes 150] [--condition policy_shaping] [--profile]

The soak's task (`bench.bench_soak.soak_spec`): the sim and the oracle each in its own process
(as `amps run` starts them), the learner in this one, all on a unix socket of their own (no
router, no recorder). From the robot's 10th episode on (every process past its start-up), it
counts the CPU time each process spends per step, all its threads, and the learner's by thread
(Python, and Zenoh's runtime threads: rx, tx, net, acc). With `--profile`, the learner's main
thread runs under cProfile with its CPU clock (`time.thread_time`): what its CPU goes to.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from amps.launcher import Launcher
from bench.bench_soak import soak_spec
from schemas.messages import EpisodeSummary
from services.bus import Bus, ZenohOptions
from services.learner.service import run as run_learner

ROOT = Path(__file__).resolve().parents[1]
FROM_EPISODE = 10
"""Steps count from the end of this episode on (the processes past their start-up)."""
SERVICES_WAIT_S = 60.0


def cpu_s(pid: int, task: str = "") -> float:
    """CPU seconds (user and system) of process `pid`, or of its thread `task`."""
    path = Path(f"/proc/{pid}") / (f"task/{task}" if task else "") / "stat"
    fields = path.read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def by_thread(pid: int) -> dict[str, float]:
    """CPU seconds of the threads alive in `pid`, by thread name less its number."""
    out: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        name = (task / "comm").read_text().strip().rstrip("0123456789-") or "?"
        out[name] = out.get(name, 0.0) + cpu_s(pid, task.name)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("--episodes", type=int, default=150, help="the robot's episodes (150)")
    parser.add_argument(
        "--condition", choices=["policy_shaping", "q_learning"], default="policy_shaping"
    )
    parser.add_argument("--profile", action="store_true", help="cProfile the learner's thread")
    parser.add_argument("--top", type=int, default=25)
    args = parser.parse_args(argv)
    if args.episodes <= FROM_EPISODE:
        parser.error(f"--episodes must be more than {FROM_EPISODE}")
    folder = Path(tempfile.mkdtemp(prefix="amps-pair-"))
    endpoint = f"unixsock-stream/{folder}/zenoh.sock"
    spec = soak_spec(1, 1 if args.condition == "q_learning" else 0, args.episodes)
    launcher = Launcher(spec, None, folder)
    run = spec.robot_runs()[0]
    bus = Bus(ZenohOptions(listen=[endpoint]), spec.study.id, "learner", run.robot)
    services = [("sim", "sim")] + ([("teacher", spec.teacher.name)] if spec.teacher else [])
    procs: dict[str, subprocess.Popen[bytes]] = {}
    marks: dict[str, float] = {}
    at_mark: dict[str, float] = {}
    heard = threading.Event()

    def on_episode(summary: EpisodeSummary, _key: str) -> None:
        marks["last"] = summary.total_steps
        if summary.episode == FROM_EPISODE - 1:
            at_mark.update({name: cpu_s(p.pid) for name, p in procs.items()})
            at_mark["learner"] = cpu_s(os.getpid())
            marks["first"] = summary.total_steps
        if summary.episode == args.episodes - 1:
            heard.set()

    profile = cProfile.Profile(time.thread_time) if args.profile else None
    try:
        for role, name in services:
            argv_ = [*launcher.service_argv(role, name, folder), "--connect", endpoint]
            log = (folder / f"{role}.log").open("wb")
            procs[role] = subprocess.Popen(argv_, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        bus.subscribe(bus.keys.episode(run.robot), EpisodeSummary, on_episode)
        started = time.monotonic()
        if profile is not None:
            profile.enable()
        run_learner(bus, run)  # waits for the sim (and the oracle) to be up
        if profile is not None:
            profile.disable()
        wall = time.monotonic() - started
        heard.wait(10)
        end = {name: cpu_s(p.pid) for name, p in procs.items()}
        end["learner"] = cpu_s(os.getpid())
        threads = by_thread(os.getpid())
    finally:
        for p in procs.values():
            p.terminate()
        for p in procs.values():
            p.wait(10)
        bus.close()
    steps = int(marks["last"] - marks["first"])
    print(
        f"{args.condition}, {args.episodes} episodes of {spec.env.id}: {steps:,} steps from "
        f"episode {FROM_EPISODE} on; the whole run {wall:.1f} s (folder {folder})"
    )
    print("CPU per step, all threads of each process:")
    for name in ["learner", *procs]:
        used = end[name] - at_mark[name]
        print(f"  {name:8s} {used * 1e6 / steps:7.0f} us  ({used:.2f} s)")
    total = sum(end[n] - at_mark[n] for n in end)
    most = 2 / total * steps
    print(f"  in all   {total * 1e6 / steps:7.0f} us: at most {most:,.0f} steps/s on 2 cores")
    print("the learner's threads, CPU over its whole life (its start-up included):")
    for name, used in sorted(threads.items(), key=lambda kv: -kv[1]):
        if used:
            print(f"  {name:8s} {used:.2f} s")
    if profile is not None:
        stats = pstats.Stats(profile, stream=sys.stdout)
        stats.sort_stats("cumulative").print_stats(args.top)
        stats.sort_stats("tottime").print_stats(args.top)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
