"""The in-process engine: a whole study in one process, with no bus.

`amps run STUDY --engine inprocess` (and `amps sweep --engine inprocess`, the sweeps' default)
runs the very cores the services run: the sim's task (`services/sim/envs`), the robot and its
condition's rule (`services/learner/robot.py`, `conditions.py`), the oracle's decisions
(`services/oracle/desk.py`) and the feedback model (`services/trainer/model.py`), with the same
random streams, connected by direct calls instead of Zenoh. The robots run one after another;
each robot's teacher and model are its own (the oracle's time is each robot's clock), so the
order does not change a number.

A study run here gives the same episodes.csv and labels.csv as the same study run as separate
processes over Zenoh in repeatable mode (every column but wall-clock times and ids; a test
checks it for every condition). It writes the same run folder, and a store that `amps report`
reads: every message the processes engine's recorder would store but the per-step events (too
many to be worth their cost here) and all but each robot's last predictions.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from schemas import Keys, Message, encode
from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    EpisodeSummary,
    FeatureTable,
    FeedbackLabel,
    FeedbackPredictions,
    FeedbackQuery,
    RobotStatus,
    TeacherPolicy,
    ValueSnapshot,
)
from schemas.study import RobotRun, StudySpec, TeacherSpec, TrainerSpec
from services.learner.robot import LabelInbox, Ports, Robot, Transition
from services.oracle import desk
from services.oracle.teacher import OracleTeacher
from services.recorder.store import Store, record_of
from services.sim.envs import DiscreteTask, make_task
from services.sim.messages import description_of, model_of

if TYPE_CHECKING:
    from services.trainer.model import Label

Record = Callable[[str, Message], None]


class LocalEnv:
    """The robot's task, stepped directly."""

    def __init__(self, task: DiscreteTask) -> None:
        self.task = task

    def reset(self, seed: int | None) -> int:
        return self.task.reset(seed=seed)

    def step(self, action: int) -> Transition:
        out = self.task.step(action)
        return Transition(out.next_state, out.reward, out.terminated, out.truncated, out.hazard)

    def recover(self, why: Exception) -> None:
        raise RuntimeError(f"the in-process environment failed: {why}") from why


class LocalModel:
    """The robot's feedback model, as the trainer service keeps it."""

    def __init__(self, robot: str, features: list[list[float]], n_actions: int, spec: TrainerSpec):
        from services.trainer.model import FeedbackModel  # scikit-learn: only where a robot uses it

        self.robot, self.spec = robot, spec
        self.features = np.asarray(features, dtype=np.float64)
        self.model = FeedbackModel(
            n_actions, self.features.shape[1], classifier=spec.classifier, **spec.options
        )
        self.values = np.zeros(self.features.shape[0])
        self.values_seq = -1
        self.new_labels: list[Label] = []
        self.seq = 0
        self.basis: tuple[int, int] | None = None
        self.last: FeedbackPredictions | None = None

    def on_label(self, label: FeedbackLabel) -> None:
        from services.trainer.model import Label

        if label.label is not None:
            value = float(self.values[label.state])
            self.new_labels.append(Label(label.state, label.action, value, label.label))

    def send_features(self, table: FeatureTable) -> None:
        pass

    def send_values(self, snapshot: ValueSnapshot) -> None:
        self.values = np.asarray(snapshot.values, dtype=np.float64)
        self.values_seq = snapshot.seq

    def predictions(self, labels: int, values_seq: int, wait: bool) -> FeedbackPredictions | None:
        basis = (self.model.n_labels + len(self.new_labels), self.values_seq)
        if basis == self.basis:
            return None
        self.basis = basis
        from services.trainer.model import learn_and_predict

        p, kappa, _ = learn_and_predict(self.model, self.features, self.new_labels, self.values)
        self.new_labels = []
        self.last = FeedbackPredictions(
            robot=self.robot,
            trainer=self.spec.name,
            seq=self.seq,
            values_seq=self.values_seq,
            labels_used=self.model.n_labels,
            classifier=self.spec.classifier,
            p=p.tolist(),
            kappa=kappa.tolist(),
        )
        self.seq += 1
        return self.last


class LocalTeacher:
    """The oracle, answering one robot at once."""

    def __init__(
        self,
        spec: TeacherSpec,
        teacher: OracleTeacher,
        inbox: LabelInbox,
        model: LocalModel | None,
        keys: Keys,
        record: Record,
    ) -> None:
        self.spec, self.teacher, self.inbox, self.model = spec, teacher, inbox, model
        self.keys, self.record = keys, record

    def present(self) -> bool:
        return True

    def send_query(self, query: FeedbackQuery) -> None:
        self.record(self.keys.query(query.robot), query)
        label = desk.answer(self.spec, lambda: self.teacher, query)
        self.record(self.keys.label(self.spec.name, query.robot), label)
        if self.model is not None:
            self.model.on_label(label)
        self.inbox.on_label(label)

    def request_attention(self, request: AttentionRequest, wait_s: float) -> bool:
        self.record(self.keys.attention_request(request.robot), request)
        decision = desk.decide(self.spec, request)
        if isinstance(decision, AttentionGrant):
            self.record(self.keys.grant(self.spec.name, request.robot), decision)
            return True
        self.record(self.keys.attention_release(request.robot), decision)
        return False

    def release(self, release: AttentionRelease) -> None:
        self.record(self.keys.attention_release(release.robot), release)


class LocalEvents:
    """Episode summaries to the results and the store; step events are not kept."""

    def __init__(self, on_episode: Callable[[EpisodeSummary], None]) -> None:
        self.on_episode = on_episode

    def step_event(
        self, episode: int, step: int, clock: int, state: int, action: int, out: Transition
    ) -> None:
        pass

    def episode(self, summary: EpisodeSummary) -> None:
        self.on_episode(summary)


class Engine:
    """Runs a study's robots in this process; hands every message to `record`."""

    def __init__(self, spec: StudySpec, record: Record) -> None:
        self.spec, self.record = spec, record
        self.keys = Keys(spec.study.id)
        self.policies: dict[str, TeacherPolicy] = {}

    def run_robot(self, run: RobotRun, on_episode: Callable[[EpisodeSummary], None]) -> Robot:
        spec, keys = self.spec, self.keys
        status = keys.robot_status(run.robot)
        self.record(
            status,
            RobotStatus(
                robot=run.robot, phase="starting", episodes_done=0, episodes_total=run.episodes
            ),
        )
        task = make_task(run.env.id, seed=run.seed, **run.env.kwargs)
        try:
            env = description_of(task, run.robot, run.env.id)
            inbox = LabelInbox()
            model = None
            teacher_port = None
            oracle = None
            if spec.teacher is not None:
                policy = desk.RobotPolicy(model_of(task, run.robot), spec.teacher)
                message = policy.message(run.robot, spec.teacher.name)
                self.policies[run.robot] = message
                self.record(keys.teacher_policy(spec.teacher.name, run.robot), message)
                oracle = desk.labelling_teacher(
                    policy.policy, spec.teacher, spec.study.seed, run.robot
                )
            if run.trainer is not None and env.features is not None:
                model = LocalModel(run.robot, env.features, env.n_actions, spec.trainer)
            if run.teacher is not None and spec.teacher is not None and oracle is not None:
                teacher_port = LocalTeacher(spec.teacher, oracle, inbox, model, keys, self.record)

            def episode(summary: EpisodeSummary) -> None:
                self.record(keys.episode(run.robot), summary)
                on_episode(summary)

            ports = Ports(LocalEnv(task), teacher_port, model, LocalEvents(episode))
            robot = Robot(run, env, ports, inbox)
            self.record(
                status,
                RobotStatus(
                    robot=run.robot, phase="running", episodes_done=0, episodes_total=run.episodes
                ),
            )
            robot.start_model()
            robot.run()
            if model is not None and model.last is not None:
                self.record(keys.predictions(spec.trainer.name, run.robot), model.last)
            self.record(
                status,
                RobotStatus(
                    robot=run.robot,
                    phase="done",
                    episodes_done=run.episodes,
                    episodes_total=run.episodes,
                ),
            )
            return robot
        finally:
            task.close()


class StoreWriter:
    """Messages into a run's store.sqlite, in batches."""

    def __init__(self, path: Path, study: str, batch: int = 2_000) -> None:
        self.store = Store.create_or_append(path, study)
        self.batch = batch
        self.pending: list[tuple[str, Message, float]] = []
        self.closed = False

    def __call__(self, key: str, message: Message) -> None:
        self.pending.append((key, message, time.time()))
        if len(self.pending) >= self.batch:
            self.flush()

    def flush(self) -> None:
        records = [record_of(key, msg, encode(msg), at) for key, msg, at in self.pending]
        self.pending = []
        if records:
            self.store.append(records)

    def close(self) -> None:
        if not self.closed:
            self.flush()
            self.store.close()
            self.closed = True
