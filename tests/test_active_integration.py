"""Active AMPS end to end in process: learner + trainer + oracle + sim over loopback Zenoh."""

from __future__ import annotations

import threading
import time

import pytest

from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    EpisodeSummary,
    FeedbackLabel,
    FeedbackPredictions,
)
from schemas.study import EnvSpec, LearnerParams, RobotRun, TeacherSpec, TrainerSpec
from services.learner.service import run as run_learner
from services.trainer.service import run as run_trainer
from tests.conftest import BusFactory
from tests.helpers import wait_for
from tests.test_integration import start_oracle

pytestmark = pytest.mark.zenoh

EPISODES = 150


def active_robot(episodes: int) -> RobotRun:
    return RobotRun(
        study="t",
        robot="aa-0",
        condition="active_amps",
        env=EnvSpec(id="amps/CautiousGrid-v0"),
        learner=LearnerParams(
            label_timeout_s=3.0, attention_wait_s=3.0, n_states=2, t_cap=20, values_every=10
        ),
        episodes=episodes,
        seed=3,
        teacher="oracle",
        trainer="trainer",
    )


def start_trainer(make_bus: BusFactory) -> tuple[threading.Event, threading.Thread]:
    stop = threading.Event()
    bus = make_bus("trainer", "trainer")
    thread = threading.Thread(
        target=run_trainer,
        args=(bus, TrainerSpec(classifier="knn"), 0.8, "oracle"),
        kwargs={"stop": stop},
        daemon=True,
    )
    thread.start()
    return stop, thread


def test_active_amps_asks_is_granted_and_survives_the_trainer_going_down(
    make_bus: BusFactory, sim_service: object
) -> None:
    observer = make_bus("launcher", "observer")
    seen: dict[str, list[object]] = {"episodes": [], "requests": [], "grants": [], "releases": []}
    labels: list[FeedbackLabel] = []
    predictions: list[FeedbackPredictions] = []
    k = observer.keys
    observer.subscribe(k.episode("*"), EpisodeSummary, lambda m, _: seen["episodes"].append(m))
    observer.subscribe(
        k.attention_request("*"), AttentionRequest, lambda m, _: seen["requests"].append(m)
    )
    observer.subscribe(k.grant("*", "*"), AttentionGrant, lambda m, _: seen["grants"].append(m))
    observer.subscribe(
        k.attention_release("*"), AttentionRelease, lambda m, _: seen["releases"].append(m)
    )
    observer.subscribe(k.label("*", "*"), FeedbackLabel, lambda m, _: labels.append(m))
    observer.subscribe(
        k.predictions("*", "*"), FeedbackPredictions, lambda m, _: predictions.append(m)
    )
    oracle_stop, oracle = start_oracle(make_bus, TeacherSpec(consistency=1.0))
    trainer_stop, trainer = start_trainer(make_bus)
    result: dict[str, object] = {}

    def learn() -> None:
        result["agent"] = run_learner(make_bus("learner", "aa-0"), active_robot(EPISODES))

    learner = threading.Thread(target=learn)
    try:
        learner.start()
        wait_for(lambda: len(seen["episodes"]) >= 10, timeout=60)
        assert predictions, "the trainer published no predictions"
        trainer_stop.set()  # the trainer goes down mid-run
        at_stop = len(seen["episodes"])
        trainer.join(10)
        learner.join(120)
    finally:
        trainer_stop.set()
        oracle_stop.set()
        oracle.join(5)
    assert not learner.is_alive()
    assert at_stop < EPISODES, "the learner was done before the trainer went down"
    assert "agent" in result, "the learner did not finish without its trainer"
    wait_for(lambda: len(seen["episodes"]) == EPISODES)
    assert [e.episode for e in seen["episodes"]] == list(range(EPISODES))  # type: ignore[attr-defined]
    requests = seen["requests"]
    assert requests, "Active AMPS never asked for attention"
    granted = {g.request_id for g in seen["grants"]}  # type: ignore[attr-defined]
    assert granted <= {r.request_id for r in requests}  # type: ignore[attr-defined]
    done = [r for r in seen["releases"] if r.reason == "done"]  # type: ignore[attr-defined]
    assert len(done) == len(granted)
    asked = [lab for lab in labels if lab.query_id is not None]
    assert asked and all(lab.label is not None for lab in asked)
    episodes = seen["episodes"]
    counted = sum(e.labels_positive + e.labels_negative for e in episodes)  # type: ignore[attr-defined]
    assert counted == len(asked)
    assert sum(e.attention_requests for e in episodes) == len(requests)  # type: ignore[attr-defined]


def test_a_teacher_away_for_good_deadlocks_no_robot(
    make_bus: BusFactory, sim_service: object
) -> None:
    """No teacher answers at all (away for the whole run): every robot still runs to its end,
    giving up on each request and query after its bounded wait."""
    observer = make_bus("launcher", "observer")
    episodes: list[EpisodeSummary] = []
    releases: list[AttentionRelease] = []
    observer.subscribe(observer.keys.episode("*"), EpisodeSummary, lambda m, _: episodes.append(m))
    observer.subscribe(
        observer.keys.attention_release("*"), AttentionRelease, lambda m, _: releases.append(m)
    )
    params = LearnerParams(label_timeout_s=0.02, attention_wait_s=0.05, t_schedule="constant")
    runs = [
        active_robot(5).model_copy(update={"learner": params}),
        active_robot(5).model_copy(
            update={"robot": "ps-0", "condition": "policy_shaping", "learner": params}
        ),
    ]
    threads = [
        threading.Thread(target=run_learner, args=(make_bus("learner", r.robot), r)) for r in runs
    ]
    started = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not any(t.is_alive() for t in threads), "a robot waited for ever"
    wait_for(lambda: len(episodes) == 10)
    assert len(episodes) == 10
    assert releases and all(r.reason == "expired" for r in releases)
    assert all(e.labels_positive + e.labels_negative == 0 for e in episodes)
    assert time.monotonic() - started < 120
