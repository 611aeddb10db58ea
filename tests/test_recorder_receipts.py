"""What the recorder keeps to answer receipts stays bounded, and its receipts stay exact.

The 32-robot soak (docs/deploy.md, section 9) found the recorder growing by ~400 B of RSS per
label: tracemalloc (`bench/bench_recorder_memory.py`) showed every label id it had stored, kept
to say which of a robot's answers it holds (`labels_stored`, ~170 B per label), and every id of
the answers robots took, kept to write each once (`_taken_stored`, ~200 B). Now the store itself
says which answers it holds (committed rows, of this session and earlier ones), episode numbers
are kept as ranges, and of the ids a robot's requests repeat only its last request's are kept.
"""

from __future__ import annotations

import json
import random
import time
from pathlib import Path

import pytest

from schemas import encode
from schemas.messages import EpisodeSummary, FeedbackLabel, ReceiptRequest
from services.bus import Bus
from services.recorder.service import EpisodeRanges, Recorder, RecorderConfig
from services.recorder.store import Store
from tests.conftest import BusFactory

LABELS = 3000
"""Labels the robot takes in the long run."""
PER_EPISODE = 10
ROUND = 5
"""Episodes between two receipt requests (the learner's is 100)."""
BOUND = 3 * ROUND * PER_EPISODE
"""The most ids the recorder may keep at once here, whatever LABELS: a request's answers, and
a few ids and episode ranges besides (not one per label)."""


def kept(value: object) -> int:
    """The items in `value`'s containers, nested ones too (an episode range counts one)."""
    if isinstance(value, EpisodeRanges):
        return len(value)
    if isinstance(value, dict):
        return len(value) + sum(kept(v) for v in value.values())
    if isinstance(value, (set, frozenset, list, tuple)):
        return len(value) + sum(kept(v) for v in value)
    return 0


def held(recorder: Recorder) -> int:
    """Everything the recorder keeps in containers of its own (its queue aside), once it has
    committed all it received: a set of ids per label, wherever it was put, would show here."""
    return sum(kept(v) for v in vars(recorder).values())


def label(i: int, robot: str = "r0") -> FeedbackLabel:
    return FeedbackLabel(
        label_id=f"a{i:06d}", query_id=f"q{i:06d}", robot=robot, teacher="oracle",
        state=i % 7, action=0, label=1,
    )  # fmt: skip


def summary(episode: int, robot: str = "r0") -> EpisodeSummary:
    return EpisodeSummary(
        robot=robot, condition="policy_shaping", episode=episode, episodes_total=10**6,
        return_=0.0, steps=PER_EPISODE, total_steps=PER_EPISODE * (episode + 1), hazards=0,
        terminated=True, queries=PER_EPISODE, labels_positive=PER_EPISODE, labels_negative=0,
        greedy_policy=[0], wall_time_s=0.0,
    )  # fmt: skip


def put(recorder: Recorder, key: str, message: FeedbackLabel | EpisodeSummary) -> None:
    """`message` as the recorder's subscriber hands it on."""
    recorder.queue.put((key, encode(message), time.time()))


def ask(recorder: Recorder, taken: list[str], robot: str = "r0") -> tuple[list[int], list[str]]:
    request = ReceiptRequest(robot=robot, labels_taken=taken)
    receipt = recorder.receipt(request, recorder.bus.keys.receipt("recorder", robot))
    return receipt.episodes, receipt.labels_missing


def started(bus: Bus, path: Path) -> Recorder:
    recorder = Recorder(bus, RecorderConfig(store=path, drain_s=0.0, fetch_policies=False))
    recorder.start()
    return recorder


@pytest.mark.zenoh
def test_the_recorders_receipt_bookkeeping_stays_bounded_over_many_labels(
    make_bus: BusFactory, tmp_path: Path
) -> None:
    path = tmp_path / "store.sqlite"
    recorder = started(make_bus("recorder", "recorder"), path)
    keys = recorder.bus.keys
    taken: list[str] = ["never-heard"]  # an answer the recorder never got: missing each time
    most = 0
    try:
        for i in range(LABELS):
            put(recorder, keys.label("oracle", "r0"), label(i))
            taken.append(label(i).label_id)
            if i % PER_EPISODE == PER_EPISODE - 1:
                episode = i // PER_EPISODE
                put(recorder, keys.episode("r0"), summary(episode))
                if episode % ROUND == ROUND - 1:  # a round of receipts, as a robot asks
                    assert recorder.flush(10)
                    episodes, missing = ask(recorder, taken)
                    assert episodes == list(range(episode + 1))
                    assert missing == ["never-heard"]
                    taken = missing  # the robot forgets what the recorder holds
                    most = max(most, held(recorder))  # its writer idle: all committed
        assert recorder.flush(10)
        most = max(most, held(recorder))
        assert most <= BOUND, f"the recorder kept {most} items for {LABELS} labels"
    finally:
        recorder.stop()
    # stopped, the store is one file: its journal folded in (its receipts' reader closed first)
    assert not path.with_name(path.name + "-wal").exists()
    with Store.open_readonly(path) as store:
        named = [i for p in store.payloads("labels.taken") for i in p["labels"]]
        labels = store.rows("SELECT label_id FROM labels")
    assert sorted(named) == sorted(["never-heard", *(label(i).label_id for i in range(LABELS))])
    assert len(labels) == LABELS  # each answer once, by its id


@pytest.mark.zenoh
def test_receipts_confirm_only_what_is_committed_in_this_session_or_an_earlier_one(
    make_bus: BusFactory, tmp_path: Path
) -> None:
    path = tmp_path / "store.sqlite"
    bus = make_bus("recorder", "recorder")
    first = started(bus, path)
    try:
        for i in range(20):
            put(first, bus.keys.label("oracle", "r0"), label(i))
        for episode in (0, 1, 2, 5):
            put(first, bus.keys.episode("r0"), summary(episode))
        put(first, bus.keys.label("oracle", "r1"), label(99, robot="r1"))  # another robot's
        assert first.flush(10)
    finally:
        first.stop()
    ids = [label(i).label_id for i in range(20)]
    # Restarted, not yet writing: what it holds is what earlier sessions committed.
    second = Recorder(bus, RecorderConfig(store=path, drain_s=0.0, fetch_policies=False))
    try:
        assert ask(second, [*ids, label(99).label_id]) == ([0, 1, 2, 5], [label(99).label_id])
        put(second, bus.keys.label("oracle", "r0"), label(20))  # received, not committed
        put(second, bus.keys.episode("r0"), summary(3))
        assert ask(second, [label(20).label_id]) == ([0, 1, 2, 5], [label(20).label_id])
        second.start()
        assert second.flush(10)
        assert ask(second, [label(20).label_id]) == ([0, 1, 2, 3, 5], [])
    finally:
        second.stop()


def test_episode_ranges_hold_every_number_added_in_any_order() -> None:
    rng = random.Random(7)
    for _ in range(200):
        numbers = [rng.randrange(60) for _ in range(rng.randrange(80))]
        ranges = EpisodeRanges()
        for n in numbers:
            ranges.add(n)
        assert ranges.numbers() == sorted(set(numbers)), json.dumps(numbers)
        assert len(ranges) <= len(set(numbers))
    in_order = EpisodeRanges()
    for n in range(10_000):
        in_order.add(n)
    assert len(in_order) == 1 and in_order.numbers() == list(range(10_000))
