"""What the recorder keeps per message of a long study: its memory, label after label.

    .venv/bin/python -m bench.bench_recorder_memory [--robots 32] [--episodes 400] [--top 12]

The soak's traffic (docs/deploy.md, section 9), without the soak's processes: per robot and
episode, step events, a query and its label per step (policy shaping), an episode summary, and
every `--confirm-every` episodes the robot's receipt request with the answers it took since the
last one (what `BusEvents` asks). Everything is put on the recorder's queue and its receipts
are asked of it directly, so what grows is the recorder's own (its queue, its writer, its
receipts), not Zenoh's. Prints the heap's growth by traceback (tracemalloc) and the RSS
(/proc/self/status) between the warm-up point and the end, per label.
"""

from __future__ import annotations

import argparse
import gc
import tempfile
import time
import tracemalloc
from pathlib import Path

from schemas import encode
from schemas.messages import (
    EpisodeSummary,
    FeedbackLabel,
    FeedbackQuery,
    ReceiptRequest,
    StepEvent,
)
from services.bus import Bus, ZenohOptions
from services.recorder.service import Recorder, RecorderConfig

STEPS = 10
"""Steps per episode (the soak's: ~10); a query and a label each."""


def status_kib() -> dict[str, int]:
    """VmRSS, RssAnon, RssFile and RssShmem of this process, in KiB."""
    out: dict[str, int] = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        name, _, rest = line.partition(":")
        if name in ("VmRSS", "RssAnon", "RssFile", "RssShmem"):
            out[name] = int(rest.split()[0])
    return out


class Traffic:
    """The messages of `robots` robots, one episode at a time, onto the recorder's queue."""

    def __init__(self, recorder: Recorder, robots: int, confirm_every: int) -> None:
        self.recorder, self.keys = recorder, recorder.bus.keys
        self.robots = [f"r-{i}" for i in range(robots)]
        self.confirm_every = confirm_every
        self.taken: dict[str, list[str]] = {r: [] for r in self.robots}
        self.episodes: dict[str, int] = dict.fromkeys(self.robots, 0)
        self.labels = 0

    def put(self, key: str, payload: bytes) -> None:
        self.recorder.queue.put((key, payload, time.time()))

    def episode(self, robot: str) -> None:
        episode = self.episodes[robot]
        for step in range(STEPS):
            clock = episode * STEPS + step
            state, action = clock % 48, clock % 4
            event = StepEvent(
                robot=robot, episode=episode, step=step, total_steps=clock + 1, state=state,
                action=action, reward=-1.0, next_state=(state + 1) % 48, terminated=False,
                truncated=False,
            )  # fmt: skip
            self.put(self.keys.step_event(robot), encode(event))
            query = FeedbackQuery(
                robot=robot, episode=episode, step=step, total_steps=clock, state=state,
                action=action, condition="policy_shaping",
            )  # fmt: skip
            self.put(self.keys.query(robot), encode(query))
            label = FeedbackLabel(
                query_id=query.query_id, robot=robot, teacher="oracle", state=state,
                action=action, label=1,
            )  # fmt: skip
            self.put(self.keys.label("oracle", robot), encode(label))
            self.taken[robot].append(label.label_id)
            self.labels += 1
        summary = EpisodeSummary(
            robot=robot, condition="policy_shaping", episode=episode, episodes_total=10**6,
            return_=-10.0, steps=STEPS, total_steps=(episode + 1) * STEPS, hazards=0,
            terminated=True, queries=STEPS, labels_positive=STEPS, labels_negative=0,
            greedy_policy=[0] * 48, acting_policy=[0] * 48, wall_time_s=0.1,
        )  # fmt: skip
        self.put(self.keys.episode(robot), encode(summary))
        self.episodes[robot] = episode + 1
        if self.episodes[robot] % self.confirm_every == 0:
            self.receipt(robot)

    def receipt(self, robot: str) -> None:
        """A round of the robot's receipts: it forgets the answers the recorder holds."""
        assert self.recorder.flush(600), "the recorder did not commit in 600 s"
        request = ReceiptRequest(robot=robot, labels_taken=self.taken[robot])
        receipt = self.recorder.receipt(request, self.keys.receipt("recorder", robot))
        missing = set(receipt.labels_missing)
        self.taken[robot] = [i for i in self.taken[robot] if i in missing]

    def run(self, episodes: int) -> None:
        for _ in range(episodes):
            for robot in self.robots:
                self.episode(robot)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--robots", type=int, default=32)
    parser.add_argument("--episodes", type=int, default=400, help="per robot (400)")
    parser.add_argument("--warmup", type=float, default=0.25, help="share of the episodes")
    parser.add_argument("--confirm-every", type=int, default=100)
    parser.add_argument("--top", type=int, default=12)
    parser.add_argument("--frames", type=int, default=4, help="traceback depth (0: RSS only)")
    args = parser.parse_args(argv)
    if args.frames:
        tracemalloc.start(args.frames)
    with tempfile.TemporaryDirectory() as folder:
        endpoint = f"unixsock-stream/{folder}/z.sock"
        bus = Bus(ZenohOptions(listen=[endpoint]), "mem", "recorder", "recorder")
        recorder = Recorder(bus, RecorderConfig(store=Path(folder) / "store.sqlite"))
        recorder.start()
        try:
            traffic = Traffic(recorder, args.robots, args.confirm_every)
            warm = max(1, int(args.episodes * args.warmup))
            traffic.run(warm)
            assert recorder.flush(600)
            gc.collect()
            before = tracemalloc.take_snapshot() if args.frames else None
            labels_before = traffic.labels
            path: list[tuple[int, int]] = []
            rss_before = status_kib()
            started = time.monotonic()
            rest = args.episodes - warm
            for part in range(10):  # the RSS every tenth of the rest: linear, or levelling off
                traffic.run((part + 1) * rest // 10 - part * rest // 10)
                path.append((traffic.labels - labels_before, status_kib()["RssAnon"]))
            assert recorder.flush(600)
            gc.collect()
            after = tracemalloc.take_snapshot() if args.frames else None
            labels = traffic.labels - labels_before
            rss_after = status_kib()
            elapsed = time.monotonic() - started
        finally:
            recorder.stop()
            bus.close()
    print(
        f"{args.robots} robots, {args.episodes} episodes each ({STEPS} steps, labels), "
        f"{labels:,} labels from the warm-up point to the end in {elapsed:.1f} s"
    )
    for name in rss_before:
        grew = rss_after[name] - rss_before[name]
        print(
            f"  {name:8s} {rss_before[name] / 1024:7.1f} -> {rss_after[name] / 1024:7.1f} MiB "
            f"({grew * 1024 / labels:+7.1f} B per label)"
        )
    print(
        "  RssAnon every tenth: "
        + ", ".join(f"{n // 1000}k {(kib - rss_before['RssAnon']) / 1024:+.1f}" for n, kib in path)
        + " MiB"
    )
    if before is None or after is None:
        return 0
    stats = after.compare_to(before, "traceback")
    total = sum(s.size_diff for s in stats)
    print(f"  Python heap {total / 2**20:+.1f} MiB ({total / labels:+.1f} B per label); top:")
    for stat in stats[: args.top]:
        print(f"    {stat.size_diff / labels:+8.1f} B/label {stat.count_diff:+9,d} blocks")
        for line in stat.traceback.format()[-2 * min(3, args.frames) :]:
            print(f"        {line.strip()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
