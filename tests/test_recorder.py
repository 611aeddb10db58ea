"""The recorder: the store alone, the service over in-process Zenoh, kill -9 and restart as a
subprocess, and replay."""

from __future__ import annotations

import contextlib
import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from amps.replay import rekey, replay
from schemas import Message, decode_any, encode
from schemas.keys import ROBOT, TEACHER, TRAINER, Keys, homes
from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    FeedbackLabel,
    Receipt,
    ReceiptRequest,
    RobotStatus,
    StepEvent,
    TakenLabels,
    TeacherPolicy,
    TeacherPolicyRequest,
    new_id,
)
from services.bus import Bus
from services.learner.robot import LabelInbox
from services.recorder.service import Recorder, RecorderConfig
from services.recorder.store import (
    ID_FIELDS,
    CorruptStoreError,
    NotAStoreError,
    Store,
    record_of,
)
from tests.conftest import BusFactory
from tests.helpers import WAIT_S, wait_for, wait_subscribed, wait_until
from tests.test_schemas import EXAMPLES

ROOT = Path(__file__).resolve().parents[1]


def fresh(message: Message) -> Message:
    """A copy of `message` with a new id, where its type has one."""
    kind = str(getattr(message, "type", ""))
    field = ID_FIELDS.get(kind)
    return message.model_copy(update={field: new_id()}) if field else message


def key_of(message: Message) -> str:
    return f"amps/t/test/{getattr(message, 'type', 'x')}"


def home_of(message: Message) -> str | None:
    """The key the protocol publishes `message` on (None: a query's or a reply's)."""
    home = homes(Keys("t")).get(str(getattr(message, "type", "")))
    if home is None:
        return None
    for placeholder, field in ((ROBOT, "robot"), (TEACHER, "teacher"), (TRAINER, "trainer")):
        home = home.replace(placeholder, str(getattr(message, field, "x")))
    return home.replace("*", "publisher")


def label(i: int) -> FeedbackLabel:
    return FeedbackLabel(
        label_id=f"label-{i:05d}", robot="r0", teacher="oracle", state=i % 7, action=0, label=1
    )


def step(i: int) -> StepEvent:
    return StepEvent(
        robot="r0",
        episode=0,
        step=i,
        total_steps=i + 1,
        state=0,
        action=0,
        reward=-1.0,
        next_state=1,
        terminated=False,
        truncated=False,
    )


# -- the store alone --------------------------------------------------------------------------


def test_every_message_type_round_trips_through_the_store(tmp_path: Path) -> None:
    n = 5
    sent = [fresh(m) for m in EXAMPLES for _ in range(n)]
    with Store.create_or_append(tmp_path / "s.sqlite", study="t") as store:
        added = store.append(record_of(key_of(m), m, encode(m), time.time()) for m in sent)
    assert added == len(sent)
    with Store.open_readonly(tmp_path / "s.sqlite") as store:
        counts = store.counts()
        assert counts == {str(m.type): n for m in EXAMPLES}  # type: ignore[attr-defined]
        back = [decode_any(payload.encode()) for *_, payload in store.iter_messages()]
        keys = [key for _, _, key, _, _ in store.iter_messages()]
    assert back == sent
    assert keys == [key_of(m) for m in sent]


def test_labels_requests_grants_releases_are_stored_once(tmp_path: Path) -> None:
    request = AttentionRequest(robot="r0", n_states=2, confidence=0.1, total_steps=3, wait_s=1.0)
    once = [
        label(1),
        request,
        AttentionGrant(request_id=request.request_id, robot="r0", teacher="oracle"),
        AttentionRelease(request_id=request.request_id, robot="r0", by="oracle", reason="done"),
    ]
    steps = [step(0), step(0)]  # no id: both are kept
    with Store.create_or_append(tmp_path / "s.sqlite") as store:
        rows = [record_of("k", m, encode(m), 1.0) for m in once + once + steps]
        assert store.append(rows[:4]) == 4
        assert store.append(rows[4:]) == 2
        assert store.duplicates == 4
    with Store.open_readonly(tmp_path / "s.sqlite") as store:
        assert store.count() == 6
        (req,) = store.rows("SELECT * FROM requests")
    assert req["reason"] == "done" and req["teacher"] == "oracle"


def test_a_reopened_store_appends_in_a_new_session(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite"
    for first in (0, 10):
        with Store.create_or_append(path, study="t") as store:
            store.append(record_of("k", label(i), encode(label(i)), 1.0) for i in range(20))
            assert store.stored == (20 if first == 0 else 0)
    with Store.open_readonly(path) as store:
        sessions = store.rows("SELECT session, stored, duplicates FROM sessions")
        assert store.count("feedback.label") == 20
    assert sessions == [
        {"session": 1, "stored": 20, "duplicates": 0},
        {"session": 2, "stored": 0, "duplicates": 20},
    ]


def test_damaged_and_foreign_files_get_a_clear_error(tmp_path: Path) -> None:
    good = tmp_path / "good.sqlite"
    with Store.create_or_append(good) as store:
        store.append(record_of("k", step(i), encode(step(i)), 1.0) for i in range(3000))
    truncated = tmp_path / "truncated.sqlite"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(CorruptStoreError, match="damaged"):
        Store.open_readonly(truncated)
    garbage = tmp_path / "garbage.sqlite"
    garbage.write_bytes(b"not a database at all" * 100)
    with pytest.raises(NotAStoreError, match="not an SQLite file"):
        Store.open_readonly(garbage)
    empty = tmp_path / "empty.sqlite"
    empty.touch()
    with pytest.raises(NotAStoreError, match="empty"):
        Store.open_readonly(empty)
    foreign = tmp_path / "foreign.sqlite"
    with contextlib.closing(sqlite3.connect(foreign)) as con:
        con.execute("CREATE TABLE x (a)")
        con.commit()
    with pytest.raises(NotAStoreError, match="not a study store"):
        Store.open_readonly(foreign)
    with pytest.raises(NotAStoreError, match="not a study store"):
        Store.create_or_append(foreign)
    with pytest.raises(NotAStoreError, match="no such"):
        Store.open_readonly(tmp_path / "missing.sqlite")


# -- the service over in-process Zenoh --------------------------------------------------------


def wait_recorded(sender: Bus) -> None:
    """Wait until the recorder's subscriber to every key of the study has reached `sender`'s
    session (a key only the recorder hears: what `sender` publishes from then on is recorded)."""
    wait_subscribed(sender, f"{sender.keys.root}/test/recorder-probe")


@contextlib.contextmanager
def recording(bus: Bus, path: Path, *senders: Bus) -> Iterator[Recorder]:
    """A recorder on `bus`, listening (its subscriber known to every one of `senders`),
    stopped (drained, closed) at the end."""
    recorder = Recorder(bus, RecorderConfig(store=path, drain_s=0.2))
    recorder.start()
    try:
        for sender in senders:
            wait_recorded(sender)
        yield recorder
    finally:
        recorder.stop()


def stored(path: Path, sql: str) -> list[dict[str, object]]:
    """Rows of the store at `path` as a reader sees them while the recorder writes."""
    with Store.open_readonly(path, check=False) as store:
        return store.rows(sql)


@pytest.mark.zenoh
def test_recorder_stores_every_message_of_every_type(make_bus: BusFactory, tmp_path: Path) -> None:
    publisher = make_bus("test", "publisher")
    n = 20
    sent = [fresh(m) for _ in range(n) for m in EXAMPLES]
    published = [m for m in sent if home_of(m) is not None]
    path = tmp_path / "s.sqlite"
    with recording(make_bus("recorder", "recorder"), path, publisher) as recorder:
        for m in sent:
            publisher.publish(home_of(m) or key_of(m), m)
        publisher.session.put("amps/t/robot/r0/step", b"{not json")

        def garbage_refused() -> bool:  # sent last: what came before is in the store too
            refusals = stored(path, "SELECT key FROM refused")
            return any(r["key"] == "amps/t/robot/r0/step" for r in refusals)

        wait_until(lambda: recorder.flush(5) and garbage_refused(), "the garbage refused")
    homes_used = {home_of(m) for m in published}
    # a robot's answers sent again are stored as the labels they are too: not what this counts
    resent = {lab.label_id for m in sent if isinstance(m, TakenLabels) for lab in m.labels}
    with Store.open_readonly(path) as store:
        counts = store.counts()
        kept = [
            message
            for _, _, key, _, p in store.iter_messages()
            if key in homes_used
            and getattr(message := decode_any(p.encode()), "label_id", None) not in resent
        ]
        rejected = store.payloads("error.rejected")
        refused = store.rows("SELECT service, key, reason FROM refused")
    assert [(r["service"], r["key"], r["reason"]) for r in rejected] == [
        (r["service"], r["key"], r["reason"]) for r in refused
    ]
    assert kept == published  # n of every published type, in order, each as sent
    assert len({type(m) for m in kept}) == len(homes(Keys("t")))
    assert counts["alive.join"] >= 2
    assert any(r["key"] == "amps/t/robot/r0/step" for r in rejected)
    # a query's or a reply's type, published: refused with the reason, not stored
    for m in sent:
        if home_of(m) is None:
            assert any(
                r["key"] == key_of(m) and "never published" in r["reason"] for r in rejected
            ), m.type  # type: ignore[attr-defined]


@pytest.mark.zenoh
def test_labels_a_robot_refused_are_left_out_of_the_labels_view(
    make_bus: BusFactory, tmp_path: Path
) -> None:
    teacher, robot = make_bus("oracle", "oracle"), make_bus("learner", "r0")
    path = tmp_path / "s.sqlite"
    with recording(make_bus("recorder", "recorder"), path, teacher, robot) as recorder:
        for i in range(3):
            teacher.publish(teacher.keys.label("oracle", "r0"), label(i))
        wait_until(
            lambda: recorder.flush(5) and len(stored(path, "SELECT * FROM labels")) == 3,
            "the three labels stored",
        )
        request = ReceiptRequest(
            robot="r0", labels_taken=["label-00000", "label-00002"], labels_refused=["label-00001"]
        )
        for _ in range(2):  # receipt requests repeat the refusals: stored once
            robot.request(robot.keys.receipt("recorder", "r0"), request, Receipt, 5.0)
        assert recorder.flush(5)
    with Store.open_readonly(path) as store:
        kept = [r["label_id"] for r in store.rows("SELECT label_id FROM labels ORDER BY seq")]
        assert store.counts()["labels.refused"] == 1
    assert kept == ["label-00000", "label-00002"]


def test_the_inbox_hands_back_the_answers_not_yet_applied() -> None:
    inbox = LabelInbox()
    inbox.query_clock["q1"] = 10
    late = label(1).model_copy(update={"query_id": "q1", "delay_actions": 5})
    inbox.on_label(label(0))
    inbox.on_label(late)
    inbox.drain()
    assert [lab.label_id for lab in inbox.pop_due(0)] == ["label-00000"]
    inbox.on_label(label(2))  # arrives after the last drain
    assert sorted(lab.label_id for lab in inbox.take_rest()) == ["label-00001", "label-00002"]
    assert inbox.take_rest() == [] and inbox.pop_due(100) == []


@pytest.mark.zenoh
def test_recorder_asks_the_oracle_for_its_policy_when_a_robot_is_done(
    make_bus: BusFactory, tmp_path: Path
) -> None:
    teacher = make_bus("teacher", "oracle")
    policy = TeacherPolicy(
        robot="r0",
        teacher="oracle",
        kind="cautious",
        approved=[[0], [1]],
        path=[0, 1],
        relevant_states=[0],
        expected_return=-1.0,
        random_return=-50.0,
    )
    teacher.serve(
        teacher.keys.teacher_policy("oracle", "*"), TeacherPolicyRequest, lambda _req, _key: policy
    )
    path = tmp_path / "s.sqlite"
    with recording(make_bus("recorder", "recorder"), path, teacher) as recorder:
        done = RobotStatus(robot="r0", phase="done", episodes_done=1, episodes_total=1)
        teacher.publish(teacher.keys.robot_status("r0"), done)
        wait_until(
            lambda: recorder.flush(5) and stored(path, "SELECT * FROM teacher_policies"),
            "the teacher policy stored",
        )
    with Store.open_readonly(path) as store:
        (row,) = store.rows("SELECT * FROM teacher_policies")
    assert row["robot"] == "r0" and row["expected_return"] == -1.0
    assert row["random_return"] == -50.0


def recorder_process(path: Path, endpoint: str, log: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.recorder",
            "--study",
            "t",
            "--store",
            str(path),
            "--connect",
            endpoint,
            "--no-policies",
        ],
        cwd=ROOT,
        stdout=log.open("ab"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def wait_alive(bus: Bus, name: str, proc: subprocess.Popen[bytes]) -> None:
    """Wait until the recorder process `proc` is up and its subscriber has reached `bus`."""
    wait_until(
        lambda: proc.poll() is not None or name in bus.alive(timeout=0.3), f"{name} up", every=0.05
    )
    assert proc.poll() is None, f"{name} exited with {proc.returncode}"
    wait_recorded(bus)


def stored_label_ids(path: Path) -> list[str]:
    with Store.open_readonly(path, check=False) as store:
        return [r["label_id"] for r in store.rows("SELECT label_id FROM labels")]


@pytest.mark.zenoh
def test_recorder_killed_and_restarted_keeps_what_it_acknowledged(
    make_bus: BusFactory, endpoint: str, tmp_path: Path
) -> None:
    bus = make_bus("test", "publisher")
    path, log = tmp_path / "store.sqlite", tmp_path / "recorder.log"
    total = 600
    proc = recorder_process(path, endpoint, log)
    try:
        wait_alive(bus, "recorder/recorder", proc)
        for i in range(total // 2):
            bus.publish(bus.keys.label("oracle", "r0"), label(i))
            time.sleep(0.001)
        wait_for(lambda: len(stored_label_ids(path)) >= total // 4)
        acknowledged = set(stored_label_ids(path))  # committed: a reader sees them
        assert len(acknowledged) >= total // 4
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        assert acknowledged <= set(stored_label_ids(path))
        proc = recorder_process(path, endpoint, log)
        wait_alive(bus, "recorder/recorder", proc)
        # The sender retries what is not stored yet (as a teacher without acknowledgements
        # would), in bounded rounds: the first may go out before the new recorder's
        # subscription has reached the router.
        deadline = time.monotonic() + WAIT_S
        missing = list(range(total))
        while missing and time.monotonic() < deadline:
            for i in missing:
                bus.publish(bus.keys.label("oracle", "r0"), label(i))
            round_ends = time.monotonic() + 5
            while missing and time.monotonic() < round_ends:
                time.sleep(0.05)
                stored = set(stored_label_ids(path))
                missing = [i for i in missing if label(i).label_id not in stored]
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        proc.wait(20)
    assert proc.returncode == 0, log.read_text()
    ids = stored_label_ids(path)
    assert len(ids) == len(set(ids)) == total
    assert acknowledged <= set(ids)
    with Store.open_readonly(path) as store:
        sessions = store.rows("SELECT stopped_at, stored FROM sessions ORDER BY session")
    assert len(sessions) == 2
    assert sessions[0]["stopped_at"] is None and sessions[1]["stopped_at"] is not None


# -- replay -----------------------------------------------------------------------------------


def small_store(path: Path, gaps: list[float]) -> list[Message]:
    sent: list[Message] = [label(i) for i in range(len(gaps))]
    at = 100.0
    with Store.create_or_append(path, study="t") as store:
        for gap, m in zip(gaps, sent, strict=True):
            at += gap
            store.append([record_of("amps/t/teacher/oracle/label/r0", m, encode(m), at)])
    return sent


def test_replay_keeps_the_spacing_divided_by_the_speed(tmp_path: Path) -> None:
    small_store(tmp_path / "s.sqlite", [0.0, 1.0, 3.0, 100.0])
    waits: list[float] = []
    now = [0.0]

    def fake_sleep(seconds: float) -> None:
        waits.append(seconds)
        now[0] += seconds

    with Store.open_readonly(tmp_path / "s.sqlite") as store:
        result = replay(
            store,
            lambda _k, _p: True,
            speed=2.0,
            max_gap_s=5.0,
            sleep=fake_sleep,
            clock=lambda: now[0],
        )
    assert result.published == 4
    assert waits == pytest.approx([0.5, 1.5, 5.0])
    assert rekey("amps/old/robot/r0/step", "new") == "amps/new/robot/r0/step"


@pytest.mark.zenoh
def test_replay_republishes_a_recorded_study(make_bus: BusFactory, tmp_path: Path) -> None:
    sent = small_store(tmp_path / "s.sqlite", [0.0] * 50)
    player = make_bus("replay", "replay", study="t2")
    watcher = make_bus("test", "watcher", study="t2")
    got: list[tuple[Message, str]] = []
    watcher.subscribe_any("amps/t2/**", lambda m, k: got.append((m, k)))
    wait_subscribed(player, "amps/t2/teacher/oracle/label/r0")

    def publish(key: str, payload: bytes) -> bool:
        player.publish(key, decode_any(payload))
        return True

    with Store.open_readonly(tmp_path / "s.sqlite") as store:
        result = replay(store, publish, speed=0, study="t2")
    wait_for(lambda: len(got) >= len(sent))
    assert result.published == 50
    assert [m for m, _ in got] == sent
    assert {k for _, k in got} == {"amps/t2/teacher/oracle/label/r0"}
