"""At least 10,000 random and malformed payloads on every key a service listens to: no crash,
each one rejected and counted, and the services still answer afterwards."""

from __future__ import annotations

import json
import random
import threading
import time
from pathlib import Path

import pytest
import zenoh

from schemas import DecodeError, Keys, decode, decode_any, encode
from schemas.keys import SimOp, misplaced
from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    EnvDescribeRequest,
    EnvDescription,
    EpisodeSummary,
    FeatureTable,
    FeedbackLabel,
    FeedbackPredictions,
    FeedbackQuery,
    Message,
    StepEvent,
    TeacherStatus,
    ValueSnapshot,
)
from schemas.study import EnvSpec, LearnerParams, RobotRun, TeacherSpec, TrainerSpec
from services.bus import Bus
from services.learner.service import Robot, describe
from services.oracle.service import run as run_oracle
from services.recorder.service import Recorder, RecorderConfig
from services.recorder.service import run as run_recorder
from services.recorder.store import ID_FIELDS, Store, StoreError
from services.trainer.service import run as run_trainer
from tests.conftest import BusFactory
from tests.helpers import wait_for, wait_sim, wait_subscribed

pytestmark = pytest.mark.zenoh

PER_KEY = 10_000


def payloads(rng: random.Random, n: int) -> list[bytes]:
    """Random bytes, broken JSON, wrong types, and real messages with fields made invalid."""
    good = [
        encode(FeedbackQuery(robot="r0", episode=0, step=0, total_steps=0, state=1, action=0)),
        encode(FeedbackLabel(robot="r0", teacher="oracle", state=1, action=0, label=1)),
        encode(EnvDescribeRequest(robot="r0", env_id="amps/CautiousGrid-v0")),
    ]
    out = []
    for i in range(n):
        kind = i % 4
        if kind == 0:
            out.append(rng.randbytes(rng.randrange(0, 64)))
        elif kind == 1:
            text = rng.choice(good).decode()
            cut = rng.randrange(0, len(text))
            out.append(text[:cut].encode())
        elif kind == 2:
            raw = json.loads(rng.choice(good))
            field = rng.choice(sorted(raw))
            raw[field] = rng.choice([None, -1, "x" * 5, [1], {"a": 1}, 1e308, True])
            if field in ("protocol", "type") or raw.get(field) is None:
                raw["protocol"] = "9.9"
            out.append(json.dumps(raw).encode())
        else:
            out.append(json.dumps(rng.choice([[], 0, "s", None, {"protocol": 1}])).encode())
    return out


def decodes(payload: bytes, cls: type[Message]) -> bool:
    try:
        decode(payload, cls)
    except DecodeError:
        return False
    return True


def spray(sender: Bus, key: str, data: list[bytes]) -> None:
    deadline = time.monotonic() + 60  # bounded in time as well as in count
    for payload in data:
        if time.monotonic() > deadline:
            raise AssertionError(f"spraying {key} took over a minute")
        # BLOCK, so that none is dropped on the way: every one must reach the service.
        sender.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def test_ten_thousand_bad_payloads_per_key(
    make_bus: BusFactory, sim_service: tuple[Bus, object]
) -> None:
    stop = threading.Event()
    oracle_bus = make_bus("teacher", "oracle")
    trainer_bus = make_bus("trainer", "trainer")
    threads = [
        threading.Thread(
            target=run_oracle, args=(oracle_bus, TeacherSpec()), kwargs={"stop": stop}
        ),
        threading.Thread(
            target=run_trainer, args=(trainer_bus, TrainerSpec(), 0.8, None), kwargs={"stop": stop}
        ),
    ]
    for t in threads:
        t.start()
    vandal = make_bus("vandal", "vandal")
    k = vandal.keys
    rng = random.Random(7)
    try:
        listened: list[tuple[Bus, str, type[Message]]] = [
            (oracle_bus, k.query("r0"), FeedbackQuery),
            (oracle_bus, k.attention_request("r0"), AttentionRequest),
            (oracle_bus, k.attention_release("r0"), AttentionRelease),
            (trainer_bus, k.features("r0"), FeatureTable),
            (trainer_bus, k.values("r0"), ValueSnapshot),
            (trainer_bus, k.label("oracle", "r0"), FeedbackLabel),
        ]
        for _, key, _ in listened:  # the oracle and the trainer are up and listening
            wait_subscribed(vandal, key)
        for bus, key, cls in listened:
            data = payloads(rng, PER_KEY)
            undecodable = sum(1 for payload in data if not decodes(payload, cls))
            assert undecodable > PER_KEY // 2
            before = bus.rejected[key]
            spray(vandal, key, data)
            wait_for(lambda b=bus, kk=key, n=before + undecodable: b.rejected[kk] >= n, timeout=60)
            # Every payload that does not decode is rejected (and one that decodes but makes no
            # sense, like a label for a state the robot does not have, may be rejected too).
            assert undecodable <= bus.rejected[key] - before <= PER_KEY, key
        # Everyone still answers.
        desc = vandal.request(
            k.sim("r0", "describe"),
            EnvDescribeRequest(robot="r0", env_id="amps/CautiousGrid-v0"),
            EnvDescription,
        )
        assert desc.n_states > 0
    finally:
        stop.set()
        for t in threads:
            t.join(10)
    assert not any(t.is_alive() for t in threads)


def decodes_any(payload: bytes) -> bool:
    try:
        decode_any(payload)
    except DecodeError:
        return False
    return True


def covers(subscribed: set[str], sprayed: list[str]) -> None:
    """Every key expression a service declared is hit by a sprayed key, and every sprayed key
    reaches one of them: the test sprays exactly what the service listens to."""
    for expr in subscribed:
        assert any(zenoh.KeyExpr(expr).intersects(key) for key in sprayed), expr
    for key in sprayed:
        assert any(zenoh.KeyExpr(expr).intersects(key) for expr in subscribed), key


# -- the learner ------------------------------------------------------------------------------

ROBOT = "r0"  # the robot the payloads' real messages name


def fuzz_robot() -> RobotRun:
    """An Active AMPS robot: the one condition that uses both a teacher and a trainer, so it
    subscribes to every key a learner can listen to. Short waits keep its episodes quick."""
    return RobotRun(
        study="t",
        robot=ROBOT,
        condition="active_amps",
        env=EnvSpec(id="amps/CautiousGrid-v0"),
        learner=LearnerParams(
            label_timeout_s=0.5, attention_wait_s=0.5, n_states=1, t_cap=10, values_every=10
        ),
        episodes=10_000,
        seed=3,
        teacher="oracle",
        trainer="trainer",
    )


def run_robot_until(
    bus: Bus,
    spec: RobotRun,
    stop: threading.Event,
    robots: list[Robot],
    errors: list[BaseException],
) -> None:
    """The learner service's `run`, with a stop flag checked between episodes."""
    try:
        robot = Robot(bus, spec, describe(bus, spec))
        robot.connect()
        robots.append(robot)
        episode = 0
        while not stop.is_set() and episode < spec.episodes:
            robot.run_episode(episode)
            episode += 1
    except BaseException as exc:  # re-raised in the test's thread
        errors.append(exc)


def test_learner_takes_ten_thousand_bad_payloads_per_key(
    make_bus: BusFactory, sim_service: tuple[Bus, object]
) -> None:
    stop = threading.Event()
    oracle_bus = make_bus("teacher", "oracle")
    learner_bus = make_bus("learner", ROBOT)
    vandal = make_bus("vandal", "vandal")
    k = vandal.keys
    episodes: list[EpisodeSummary] = []
    vandal.subscribe(k.episode(ROBOT), EpisodeSummary, lambda m, _: episodes.append(m))
    spec = fuzz_robot()
    robots: list[Robot] = []
    errors: list[BaseException] = []
    oracle = threading.Thread(
        target=run_oracle, args=(oracle_bus, TeacherSpec()), kwargs={"stop": stop}
    )
    learner = threading.Thread(
        target=run_robot_until, args=(learner_bus, spec, stop, robots, errors), daemon=True
    )
    oracle.start()
    learner.start()
    rng = random.Random(11)
    try:
        wait_for(lambda: bool(robots) or bool(errors), timeout=30)
        assert not errors, errors
        (robot,) = robots
        n_states, n_actions = robot.env.n_states, robot.env.n_actions
        wait_for(lambda: len(episodes) >= 1, timeout=30)
        assert episodes, "the learner completed no episode before the payloads"
        # Robot.connect: what an Active AMPS learner subscribes to (it serves nothing).
        listened: list[tuple[str, type[Message]]] = [
            (k.label("oracle", ROBOT), FeedbackLabel),
            (k.grant("oracle", ROBOT), AttentionGrant),
            (k.attention_release(ROBOT), AttentionRelease),
            (k.teacher_status("oracle"), TeacherStatus),
            (k.predictions("trainer", ROBOT), FeedbackPredictions),
        ]
        subscribed = {
            str(e.key_expr) for e in learner_bus._entities if isinstance(e, zenoh.Subscriber)
        }
        assert not [e for e in learner_bus._entities if isinstance(e, zenoh.Queryable)]
        covers(subscribed, [key for key, _ in listened])
        # Messages that decode but name what this robot does not have: rejected and counted
        # too, never applied (a label for a state past the robot's last would crash it).
        senseless: dict[str, list[bytes]] = {
            k.label("oracle", ROBOT): [
                encode(
                    FeedbackLabel(
                        robot=ROBOT, teacher="oracle", state=state, action=action, label=1
                    )
                )
                for state, action in [(n_states, 0), (0, n_actions), (10**9, 10**9)]
            ],
            k.predictions("trainer", ROBOT): [
                encode(
                    FeedbackPredictions(
                        robot=ROBOT,
                        trainer="trainer",
                        seq=10**6,
                        values_seq=-1,
                        labels_used=0,
                        classifier="knn",
                        p=[[0.5] * n_actions] * rows,
                        kappa=[[0.0] * n_actions] * kappa_rows,
                    )
                )
                for rows, kappa_rows in [(n_states + 1, n_states), (n_states, n_states + 1)]
            ],
        }
        for key, cls in listened:
            data = payloads(rng, PER_KEY)
            undecodable = sum(1 for payload in data if not decodes(payload, cls))
            assert undecodable > PER_KEY // 2
            extra = senseless.get(key, [])
            before = learner_bus.rejected[key]
            spray(vandal, key, data + extra)
            least = before + undecodable + len(extra)
            wait_for(lambda kk=key, n=least: learner_bus.rejected[kk] >= n, timeout=60)
            assert undecodable + len(extra) <= learner_bus.rejected[key] - before, key
            assert learner_bus.rejected[key] - before <= PER_KEY + len(extra), key
            assert not errors, errors
        # Still learning: more episodes end, a real label is applied, real predictions taken.
        after = len(episodes)
        wait_for(lambda: len(episodes) >= after + 2 or bool(errors), timeout=30)
        assert not errors, errors
        assert len(episodes) >= after + 2, "the learner stopped completing episodes"
        judged = int(robot.judged[0, 0])
        real = FeedbackLabel(robot=ROBOT, teacher="oracle", state=0, action=0, label=1)
        vandal.publish(k.label("oracle", ROBOT), real)
        wait_for(lambda: robot.judged[0, 0] > judged, timeout=30)
        assert real.label_id in robot.inbox.seen and robot.judged[0, 0] > judged
        predictions = FeedbackPredictions(
            robot=ROBOT,
            trainer="trainer",
            seq=10**7,
            values_seq=-1,
            labels_used=0,
            classifier="knn",
            p=[[0.5] * n_actions] * n_states,
            kappa=[[0.25] * n_actions] * n_states,
        )
        vandal.publish(k.predictions("trainer", ROBOT), predictions)
        wait_for(lambda: robot.belief.seq == predictions.seq, timeout=30)
        assert robot.belief.seq == predictions.seq
        assert not errors, errors
        assert learner.is_alive()
    finally:
        stop.set()
        learner.join(30)
        oracle.join(10)
    assert not learner.is_alive() and not oracle.is_alive()
    assert not errors, errors


# -- the recorder -----------------------------------------------------------------------------


def recorded_keys(k: Keys) -> list[str]:
    """The recorder has one subscriber, to every key of the study (`Keys.everything`), and one
    handler for all: a concrete key under each of the study's namespaces (sim, robot, trainer,
    teacher, alive, errors) for it."""
    return [
        k.sim(ROBOT, "step"),
        k.step_event(ROBOT),
        k.predictions("trainer", ROBOT),
        k.label("oracle", ROBOT),
        k.alive("learner", ROBOT),
        k.errors(ROBOT),
    ]


def stored_label(path: Path, label_id: str) -> bool:
    """Whether the store at `path` holds the label `label_id` (read as any reader would)."""
    try:
        with Store.open_readonly(path, check=False) as store:
            return bool(store.rows("SELECT 1 FROM labels WHERE label_id = ?", (label_id,)))
    except StoreError:  # not there yet, or still being made
        return False


def test_recorder_takes_ten_thousand_bad_payloads_per_key(
    make_bus: BusFactory, tmp_path: Path
) -> None:
    path = tmp_path / "store.sqlite"
    recorder_bus = make_bus("recorder", "recorder")
    vandal = make_bus("vandal", "vandal")
    k = vandal.keys
    stop = threading.Event()
    result: list[Recorder] = []
    errors: list[BaseException] = []

    def record() -> None:
        try:
            result.append(run_recorder(recorder_bus, RecorderConfig(store=path), stop))
        except BaseException as exc:  # re-raised in the test's thread
            errors.append(exc)

    recorder = threading.Thread(target=record)
    recorder.start()
    rng = random.Random(13)
    keys = recorded_keys(k)
    expected: dict[str, int] = {}
    ids: set[tuple[str, str]] = set()
    undecodable_total = 0
    try:
        # Up and listening: a label (stored once however often sent) sent until it is stored.
        probe = FeedbackLabel(robot=ROBOT, teacher="oracle", state=0, action=0, label=1)
        deadline = time.monotonic() + 30
        while not stored_label(path, probe.label_id):
            assert time.monotonic() < deadline and not errors, errors or "no recorder"
            vandal.publish(k.label("oracle", ROBOT), probe)
            time.sleep(0.1)
        # Recorder.start: one subscriber to every key of the study, and one to its liveliness
        # tokens (which carry no payload); it serves nothing.
        assert k.everything == f"{k.root}/**"
        covers({k.everything}, keys)
        for key in keys:
            data = payloads(rng, PER_KEY)
            new = wrong_key = 0
            for payload in data:
                try:
                    message = decode_any(payload)
                except DecodeError:
                    continue
                kind = str(getattr(message, "type", ""))
                if misplaced(k, kind, key, message) is not None:  # refused, with its reason
                    wrong_key += 1
                    continue
                field = ID_FIELDS.get(kind)
                if field is not None:  # a message with an id is stored once
                    if (kind, getattr(message, field)) in ids:
                        continue
                    ids.add((kind, getattr(message, field)))
                new += 1
            expected[key] = new
            undecodable = sum(1 for payload in data if not decodes_any(payload))
            assert undecodable > PER_KEY // 2
            undecodable_total += undecodable + wrong_key
            before = recorder_bus.rejected[key]
            spray(vandal, key, data)
            refused = undecodable + wrong_key
            wait_for(lambda kk=key, n=before + refused: recorder_bus.rejected[kk] >= n, 60)
            # The recorder stores what decodes as a message that belongs on its key: it rejects
            # exactly the rest.
            assert recorder_bus.rejected[key] - before == refused, key
            assert not errors, errors
        # Still recording: a real message is stored, and a service coming up too.
        real = FeedbackLabel(robot=ROBOT, teacher="oracle", state=2, action=1, label=-1)
        vandal.publish(k.label("oracle", ROBOT), real)
        step = StepEvent(
            robot=ROBOT,
            episode=7,
            step=3,
            total_steps=99,
            state=1,
            action=0,
            reward=-1.0,
            next_state=2,
            terminated=False,
            truncated=False,
        )
        vandal.publish(k.step_event(ROBOT), step)
        token = vandal.session.liveliness().declare_token(k.alive("learner", "r9"))

        def landed() -> bool:
            if not stored_label(path, real.label_id):
                return False
            with Store.open_readonly(path, check=False) as store:
                steps = store.rows("SELECT * FROM steps WHERE total_steps = 99")
                joins = store.rows(
                    "SELECT * FROM messages WHERE type = 'alive.join' AND robot = 'r9'"
                )
            return bool(steps and joins)

        wait_for(landed, timeout=30)
        assert landed(), "the recorder stored no real message after the payloads"
        token.undeclare()
        assert recorder.is_alive() and not errors, errors
    finally:
        stop.set()
        recorder.join(30)
    assert not recorder.is_alive() and not errors, errors
    (done,) = result
    assert done.stats.rejected == undecodable_total == recorder_bus.rejected_total
    expected[k.label("oracle", ROBOT)] += 2  # the probe and the real label
    expected[k.step_event(ROBOT)] += 1  # and the real step
    with Store.open_readonly(path) as store:  # whole: the quick check passes
        rows = store.rows(
            "SELECT key, count(*) AS n FROM messages WHERE type NOT LIKE 'alive.%' GROUP BY key"
        )
        (label_row,) = store.rows("SELECT * FROM labels WHERE label_id = ?", (real.label_id,))
    # Every payload that decodes is stored (a message with an id once), under its key.
    per_key = {row["key"]: row["n"] for row in rows}
    assert {key: per_key.get(key, 0) for key in keys} == expected
    assert label_row["label"] == -1 and label_row["state"] == 2


IN_FLIGHT = 200
"""Bad queries the sim test keeps outstanding at once."""


def ask_all(bus: Bus, key: str, data: list[bytes]) -> list[bytes]:
    """Send every payload as a query on `key`, IN_FLIGHT at a time; the replies' payloads."""
    slots = threading.Semaphore(IN_FLIGHT)
    lock = threading.Lock()
    answers: list[bytes] = []
    done = threading.Event()

    def on_reply(reply: zenoh.Reply) -> None:
        body = reply.ok.payload.to_bytes() if reply.ok is not None else b"zenoh error"
        with lock:
            answers.append(body)
            if len(answers) == len(data):
                done.set()

    deadline = time.monotonic() + 90  # bounded in time as well as in count
    for payload in data:
        assert slots.acquire(timeout=max(0.0, deadline - time.monotonic())), key
        handler = zenoh.handlers.Callback(on_reply, slots.release)
        bus.session.get(key, payload=payload, handler=handler, timeout=10.0)
    assert done.wait(max(1.0, deadline - time.monotonic())), f"{key}: {len(answers)} answers"
    return answers


@pytest.mark.slow  # 50,000 queries: 250-310 s on this 2-core machine, against a 300 s limit
def test_the_sim_answers_ten_thousand_bad_queries_per_key(
    make_bus: BusFactory, sim_service: tuple[Bus, object]
) -> None:
    """10,000 random and malformed queries on each of the sim's keys (describe, reset, step,
    render, model), up to IN_FLIGHT at a time: every one answered (an error reply for each
    that is no request of that key), each undecodable one counted, and the sim still steps."""
    from schemas.messages import (
        EnvModelRequest,
        EnvRenderRequest,
        EnvResetRequest,
        EnvStepReply,
        EnvStepRequest,
    )

    sim_bus, _ = sim_service
    vandal = make_bus("vandal", "vandal")
    k = vandal.keys
    wait_sim(vandal)
    rng = random.Random(5)
    served: list[tuple[SimOp, type[Message]]] = [
        ("describe", EnvDescribeRequest),
        ("reset", EnvResetRequest),
        ("step", EnvStepRequest),
        ("render", EnvRenderRequest),
        ("model", EnvModelRequest),
    ]
    for what, cls in served:
        key = k.sim("r0", what)
        data = payloads(rng, PER_KEY)
        undecodable = sum(1 for payload in data if not decodes(payload, cls))
        before = sim_bus.rejected[key]
        answers = ask_all(vandal, key, data)
        errors = sum(1 for body in answers if b'"type":"error"' in body)
        assert errors >= undecodable, key
        assert b"zenoh error" not in answers, key
        assert sim_bus.rejected[key] - before == undecodable, key
    # The sim still serves a robot.
    desc = vandal.request(
        k.sim("r9", "describe"),
        EnvDescribeRequest(robot="r9", env_id="amps/CautiousGrid-v0"),
        EnvDescription,
    )
    assert desc.n_states > 0
    vandal.request(k.sim("r9", "reset"), EnvResetRequest(robot="r9"), Message)
    step = vandal.request(k.sim("r9", "step"), EnvStepRequest(robot="r9", action=1), EnvStepReply)
    assert 0 <= step.state < desc.n_states
