"""At least 10,000 random and malformed payloads on every key a service listens to: no crash,
each one rejected and counted, and the services still answer afterwards."""

from __future__ import annotations

import json
import random
import threading
import time

import pytest
import zenoh

from schemas import DecodeError, decode, encode
from schemas.messages import (
    AttentionRelease,
    AttentionRequest,
    EnvDescribeRequest,
    EnvDescription,
    FeatureTable,
    FeedbackLabel,
    FeedbackQuery,
    Message,
    ValueSnapshot,
)
from schemas.study import TeacherSpec, TrainerSpec
from services.bus import Bus
from services.oracle.service import run as run_oracle
from services.trainer.service import run as run_trainer
from tests.conftest import BusFactory
from tests.test_integration import wait_for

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
    sim_bus, _ = sim_service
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
    time.sleep(0.5)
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
        # Queries to the sim: each bad one answered with an error reply.
        sim_key = k.sim("r0", "step")
        for payload in payloads(rng, 2_000):
            replies = list(vandal.session.get(sim_key, payload=payload, timeout=5.0))
            assert replies and b'"error"' in replies[0].ok.payload.to_bytes()  # type: ignore[union-attr]
        assert sim_bus.rejected_total >= 2_000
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
