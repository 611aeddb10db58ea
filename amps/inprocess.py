"""The in-process engine: a whole study in one process, with no bus.

`amps run STUDY --engine inprocess` (and `amps sweep --engine inprocess`, the sweeps' default)
runs the very cores the services run: the sim's task (`services/sim/envs`), the robot and its
condition's rule (`services/learner/robot.py`, `conditions.py`), the oracle's decisions
(`services/oracle/desk.py`) and the feedback model (`services/trainer/model.py`), with the same
random streams, connected by direct calls instead of Zenoh. The robots run one after another;
each robot's teacher and model are its own (the oracle's time is each robot's clock), so the
order does not change a number. With `[trainer] scope = "teacher"` the robots of one task share
their teacher's model (services/trainer/shared.py): they run as a team, one thread each, one at a
time, a robot handing over to the others where its predictions wait for theirs. With a teacher
of limited time (`[teacher] answer_actions`) every robot of the teacher is of one team, and a
robot also hands over where it waits for the teacher: the teacher decides whom it serves next at
fleet time T only once every other robot has passed T or waits in its queue
(services/oracle/fleet.py), so that too is the same every time.

A study run here gives the same episodes.csv and labels.csv as the same study run as separate
processes over Zenoh in repeatable mode (every column but wall-clock times and ids; a test
checks it for every condition). It writes the same run folder, and a store that `amps report`
reads: every message the processes engine's recorder would store but the per-step events (too
many to be worth their cost here) and all but each robot's last predictions.
"""

from __future__ import annotations

import threading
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
    ModelReport,
    RobotClock,
    RobotStatus,
    TeacherPolicy,
    ValueSnapshot,
)
from schemas.study import RobotRun, StudySpec, TeacherSpec, TrainerSpec
from services.learner.robot import LabelInbox, Ports, Robot, Transition
from services.oracle import desk
from services.oracle.fleet import INFINITE, FleetRecord, Item, SharedTeacher
from services.oracle.teacher import OracleTeacher
from services.recorder.store import Store, record_of
from services.sim.envs import DiscreteTask, make_task
from services.sim.messages import description_of, model_of

if TYPE_CHECKING:
    from services.trainer.model import Label
    from services.trainer.shared import TeacherPool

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


class LocalTeam:
    """Robots that run together, one thread each, one at a time: those that share their
    teacher's model (scope teacher), and, with a teacher of limited time (`answer_actions`),
    every robot of that teacher. The turn passes only where a robot waits (for its team's
    labels, or for the teacher) or is done, to the first robot, in the roster's order, that
    can go on: what happens, and in which order it is recorded, is the same every time."""

    def __init__(
        self,
        robots: list[str],
        pools: list[list[str]] | None = None,
        teacher: TeacherSpec | None = None,
        starts: dict[str, int] | None = None,
    ) -> None:
        from services.trainer.shared import TeacherPool

        self.robots = robots
        self.pools: dict[str, TeacherPool] = {}
        """Each robot's pool of its teacher's labels (scope teacher)."""
        for members in [robots] if pools is None else pools:
            pool = TeacherPool(tuple(members), synchronised=True)
            self.pools.update(dict.fromkeys(members, pool))
        self.shared: SharedTeacher | None = None
        """The teacher's limited time, when it has (answer_actions)."""
        if teacher is not None and teacher.answer_actions is not None:
            sharers = {r: len(self.pools[r].members) if r in self.pools else 1 for r in robots}
            self.shared = SharedTeacher(teacher, sharers=sharers)
        self.order = {robot: i for i, robot in enumerate(robots)}
        self.clocks: dict[str, Callable[[], int]] = {}
        """Each started robot's action clock."""
        self.waited: dict[str, int] = dict.fromkeys(robots, 0)
        """Each robot's actions' worth of time waited for the teacher (answer_actions)."""
        self.starts: dict[str, int] = starts or {}
        """With answer_actions: the fleet time a late robot starts at (its clock's start)."""
        self.queued: dict[str, Item] = {}
        """Robots waiting in the teacher's queue, with their item."""
        self.turn = threading.Condition(threading.Lock())
        self.current: str | None = robots[0] if robots else None
        """The robot whose thread runs."""
        self.waiting: dict[str, int] = {}
        """Robots whose predictions wait, with the snapshot they wait at."""
        self.over: set[str] = set()
        """Robots that have finished (or failed)."""
        self.finished: dict[str, Robot] = {}
        self.failure: BaseException | None = None
        self.stopping = False
        """Set on Ctrl-C: each robot stops at its next wait for predictions."""

    @property
    def pool(self) -> TeacherPool:
        """The team's one pool (a team of one model)."""
        return next(iter(self.pools.values()))

    def fleet(self, robot: str) -> int:
        """`robot`'s fleet clock: its start (a late robot's), its actions and its waits for
        the teacher."""
        clock = self.clocks.get(robot)
        start = self.starts.get(robot, 0)
        return start + (clock() if clock is not None else 0) + self.waited[robot]

    def progress(self, robot: str) -> float:
        """The earliest fleet time `robot` can next receive a label: its clock, or, waiting in
        the teacher's queue, the earliest it can be served or expire; done, never."""
        if robot in self.over:
            return INFINITE
        item = self.queued.get(robot)
        if item is not None and item.outcome == "queued":
            assert self.shared is not None
            return self.shared.lower_bound(item, self.serving_clock())
        return self.fleet(robot)

    def serving_clock(self) -> int | None:
        shared = self.shared
        if shared is None or shared.serving is None:
            return None
        return self.fleet(shared.serving.robot)

    def ready(self, robot: str, snapshot: int) -> bool:
        """Whether `robot`'s predictions after `snapshot` can be made: by its pool's rule, or,
        in fleet time (answer_actions), once every other robot of its pool has got so far."""
        pool = self.pools[robot]
        if self.shared is None:
            return pool.ready(robot, snapshot)
        return all(self.progress(other) >= snapshot for other in pool.members if other != robot)

    def settle(self) -> None:
        """The teacher's decisions that can be made now, the robots decided for moved on to
        the time they were served (or gave up)."""
        shared = self.shared
        if shared is None:
            return
        while True:
            others = [
                self.fleet(r)
                for r in self.robots
                if r not in self.over
                and not (r in self.queued and self.queued[r].outcome == "queued")
            ]
            decided = shared.settle(min(others, default=INFINITE), self.serving_clock())
            if not decided:
                return
            for item in decided:
                assert item.decided is not None
                done = item.decided
                if item.kind == "query" and item.outcome == "granted":
                    done += shared.answer_actions
                self.waited[item.robot] += done - item.arrival

    def can_go_on(self, robot: str) -> bool:
        item = self.queued.get(robot)
        if item is not None:
            return item.outcome != "queued"
        return robot not in self.waiting or self.ready(robot, self.waiting[robot])

    def hand_over(self) -> None:
        """Give the turn to the first robot that can go on (the turn's lock held); were none
        able to (it cannot be: the one furthest behind can), to the first not done, which
        then fails rather than have them all wait for ever."""
        self.settle()
        left = [robot for robot in self.robots if robot not in self.over]
        self.current = next(
            (robot for robot in left if self.can_go_on(robot)), left[0] if left else None
        )
        self.turn.notify_all()

    def take_turn(self, robot: str) -> None:
        """Wait until the turn is `robot`'s (the turn's lock held)."""
        while self.current != robot:
            self.turn.wait()

    def wait_ready(self, robot: str, snapshot: int) -> None:
        """Hand the turn over until `robot`'s predictions after `snapshot` can be made."""
        if self.ready(robot, snapshot):
            return
        self.waiting[robot] = snapshot
        self.hand_over()
        self.take_turn(robot)
        del self.waiting[robot]
        if self.stopping:
            raise KeyboardInterrupt
        if not self.ready(robot, snapshot):
            raise RuntimeError(f"robot {robot}: the robots of its team wait for each other")

    def wait_teacher(self, item: Item) -> Item:
        """Queue `item` and hand the turn over until the teacher has served it or it expired."""
        assert self.shared is not None
        self.shared.arrive(item)
        self.queued[item.robot] = item
        self.hand_over()
        self.take_turn(item.robot)
        del self.queued[item.robot]
        if self.stopping:
            raise KeyboardInterrupt
        if item.outcome == "queued":
            raise RuntimeError(f"robot {item.robot}: the teacher's queue waits for ever")
        return item

    def finish(self, robot: str) -> None:
        if robot in self.pools:
            self.pools[robot].finish(robot)
        self.over.add(robot)
        self.hand_over()


class LocalModel:
    """The robot's feedback model, as the trainer service keeps it."""

    def __init__(
        self,
        robot: str,
        features: list[list[float]],
        n_actions: int,
        spec: TrainerSpec,
        team: LocalTeam | None = None,
        report: Callable[[ModelReport], None] | None = None,
        policy: TeacherPolicy | None = None,
        threshold: float = 0.9,
    ):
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
        self.report, self.policy, self.threshold = report, policy, threshold
        """Where a fit's report goes (as the trainer service publishes it), against `policy`."""
        self.known: list[int] = []
        self.team = team if team is not None and robot in team.pools else None
        """Its team, when it shares its teacher's model (scope teacher)."""
        self.fleet = team if team is not None and team.shared is not None else None
        """Its team, when the teacher's time is limited: the pool's clock is the fleet's."""
        self.snapshot_at = 0
        """The fleet time of its last snapshot (with `fleet`)."""
        self.own = 0
        """Its own labels received (scope teacher)."""
        if self.team is not None:
            self.team.pools[robot].join(robot)

    def on_label(self, label: FeedbackLabel) -> None:
        from services.trainer.model import Label

        if label.label is not None:
            value = float(self.values[label.state])
            learnt = Label(label.state, label.action, value, label.label)
            if self.team is None:
                self.new_labels.append(learnt)
            else:
                at = None if self.fleet is None else self.fleet.fleet(self.robot)
                self.team.pools[self.robot].add(self.robot, learnt, at)
                self.own += 1

    def send_features(self, table: FeatureTable) -> None:
        pass

    def send_values(self, snapshot: ValueSnapshot) -> None:
        self.values = np.asarray(snapshot.values, dtype=np.float64)
        self.values_seq = snapshot.seq
        self.known = snapshot.known_states  # the robot's own: sorted, each once
        if self.team is not None:
            self.team.pools[self.robot].at_snapshot(self.robot, snapshot.seq)
        if self.fleet is not None:
            self.snapshot_at = self.fleet.fleet(self.robot)

    def predictions(self, labels: int, values_seq: int, wait: bool) -> FeedbackPredictions | None:
        own = self.model.n_labels + len(self.new_labels) if self.team is None else self.own
        basis = (own, self.values_seq)
        if basis == self.basis:
            return None
        self.basis = basis
        from services.trainer.model import learn_and_predict, model_report

        team: list[tuple[int, int, int, int]] = []
        if self.team is None:
            new = self.new_labels
        else:  # the turn is this robot's: hand it over until its team has caught up
            if self.team.stopping:
                raise KeyboardInterrupt
            snapshot = max(self.values_seq, 0) if self.fleet is None else self.snapshot_at
            self.team.wait_ready(self.robot, snapshot)
            new = self.team.pools[self.robot].take(self.robot, snapshot)
            team = self.team.pools[self.robot].team_counts(self.robot)
        fitted_on, started = self.model.fitted_on, time.perf_counter()
        p, kappa, _ = learn_and_predict(self.model, self.features, new, self.values)
        self.new_labels = []
        if self.report is not None and self.model.fitted_on != fitted_on:
            fit_ms = (time.perf_counter() - started) * 1e3
            self.report(
                model_report(
                    self.robot,
                    self.spec.name,
                    self.model.n_labels,
                    p,
                    kappa,
                    self.known,
                    self.policy,
                    self.threshold,
                    fit_ms,
                )
            )
        self.last = FeedbackPredictions(
            robot=self.robot,
            trainer=self.spec.name,
            seq=self.seq,
            values_seq=self.values_seq,
            labels_used=self.model.n_labels if self.team is None else own,
            classifier=self.spec.classifier,
            p=p.tolist(),
            kappa=kappa.tolist(),
            team_labels=team,
        )
        self.seq += 1
        return self.last


class LocalTeacher:
    """The oracle, answering one robot at once; with a teacher of limited time
    (`answer_actions`), through the team's one queue in the fleet's time (`LocalTeam`)."""

    def __init__(
        self,
        spec: TeacherSpec,
        teacher: OracleTeacher,
        inbox: LabelInbox,
        model: LocalModel | None,
        keys: Keys,
        record: Record,
        team: LocalTeam | None = None,
    ) -> None:
        self.spec, self.teacher, self.inbox, self.model = spec, teacher, inbox, model
        self.keys, self.record = keys, record
        self.team = team if team is not None and team.shared is not None else None
        self.shared = None if self.team is None else self.team.shared
        """The teacher's queue, when its time is limited (then `team` is set)."""
        self.granted: Item | None = None
        """The request the teacher is in with this robot (limited time)."""

    def present(self) -> bool:
        return True

    def tick(self, clock: RobotClock) -> None:
        pass  # the team reads each robot's clock itself

    def send_query(self, query: FeedbackQuery) -> None:
        self.record(self.keys.query(query.robot), query)
        team, shared = self.team, self.shared
        label = None
        if team is not None and shared is not None:
            granted = self.granted
            if granted is not None and query.request_id == granted.item_id:
                shared.answered(granted)
                team.waited[query.robot] += shared.answer_actions
            elif self.spec.attending(query.total_steps, query.condition):
                item = team.wait_teacher(
                    Item(
                        query.robot,
                        "query",
                        team.fleet(query.robot),
                        0.0,
                        team.order[query.robot],
                        query.query_id,
                    )
                )
                if item.outcome == "expired":
                    label = self.unanswered(query)
        if label is None:
            label = desk.answer(self.spec, lambda: self.teacher, query)
        if team is not None:  # the time the robot goes on (as the oracle service says it)
            label = label.model_copy(update={"fleet_time": team.fleet(query.robot)})
        self.deliver(label)

    def unanswered(self, query: FeedbackQuery) -> FeedbackLabel:
        """No answer: the query expired in the teacher's queue."""
        return FeedbackLabel(
            query_id=query.query_id,
            robot=query.robot,
            teacher=self.spec.name,
            state=query.state,
            action=query.action,
            label=None,
            delay_actions=self.spec.delay_actions,
            attending=False,
        )

    def deliver(self, label: FeedbackLabel) -> None:
        self.record(self.keys.label(self.spec.name, label.robot), label)
        if self.model is not None:
            self.model.on_label(label)
        self.inbox.on_label(label)

    def request_attention(
        self, request: AttentionRequest, wait_s: float
    ) -> AttentionGrant | AttentionRelease:
        self.record(self.keys.attention_request(request.robot), request)
        decision = desk.decide(self.spec, request)
        team = self.team
        if isinstance(decision, AttentionGrant) and team is not None:
            item = team.wait_teacher(
                Item(
                    request.robot,
                    "request",
                    team.fleet(request.robot),
                    request.confidence,
                    team.order[request.robot],
                    request.request_id,
                )
            )
            if item.outcome == "granted":
                self.granted = item
            else:
                decision = AttentionRelease(
                    request_id=request.request_id,
                    robot=request.robot,
                    by=self.spec.name,
                    reason="expired",
                )
        if team is not None:  # the time the robot goes on (as the oracle service says it)
            decision = decision.model_copy(update={"fleet_time": team.fleet(request.robot)})
        if isinstance(decision, AttentionGrant):
            self.record(self.keys.grant(self.spec.name, request.robot), decision)
        else:
            self.record(self.keys.attention_release(request.robot), decision)
        return decision

    def release(self, release: AttentionRelease) -> None:
        self.record(self.keys.attention_release(release.robot), release)
        team, shared, granted = self.team, self.shared, self.granted
        if team is None or shared is None or granted is None:
            return
        if release.request_id == granted.item_id:
            shared.end(granted, team.fleet(release.robot))
            self.granted = None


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
        self.teams: dict[str, LocalTeam] = {}
        """Each robot's team: with scope teacher, the robots that share its model; with a
        teacher of limited time, every robot of the teacher (one team)."""
        self.runs = {run.robot: run for run in spec.robot_runs()}
        pools = spec.trainer_teams() if spec.trainer.scope == "teacher" else []
        teacher = spec.teacher
        if teacher is not None and teacher.answer_actions is not None:
            runs = [run for run in spec.robot_runs() if run.teacher is not None]
            fleet = [run.robot for run in runs]
            starts = {run.robot: run.start_after_actions for run in runs}
            if fleet:
                team = LocalTeam(fleet, pools, teacher, starts)
                self.teams.update(dict.fromkeys(fleet, team))
        else:
            for robots in pools:
                team = LocalTeam(robots)
                self.teams.update(dict.fromkeys(robots, team))

    def shared_teachers(self) -> list[tuple[LocalTeam, SharedTeacher]]:
        """The teachers of limited time of the study, each with its team (once run)."""
        teams = {id(team): team for team in self.teams.values()}
        return [(t, t.shared) for t in teams.values() if t.shared is not None]

    def fleet_records(self) -> list[FleetRecord]:
        """What each teacher of limited time did (for fleet.csv and requests.csv)."""
        return [
            FleetRecord.of(
                shared.spec.name,
                list(team.robots),
                shared,
                max((team.fleet(robot) for robot in team.robots), default=0),
            )
            for team, shared in self.shared_teachers()
        ]

    def run_robot(self, run: RobotRun, on_episode: Callable[[EpisodeSummary], None]) -> Robot:
        """Run one robot to its end. A robot of a team (scope teacher) that runs as the study
        has it runs with its team: the first of them asked for runs them all (every one's
        episodes go to `on_episode`), and the others' runs are then done already. A run the
        caller changed (fewer episodes, say) runs alone, its model its own."""
        team = self.teams.get(run.robot)
        if team is None or run != self.runs[run.robot]:
            return self._run(run, on_episode, None)
        if run.robot not in team.finished:
            self._run_team(team, on_episode)
        return team.finished[run.robot]

    def _run_team(self, team: LocalTeam, on_episode: Callable[[EpisodeSummary], None]) -> None:
        """The team's robots, one thread each, taking turns (`LocalTeam`): one runs at a time,
        and the order of what they do is theirs, not the scheduler's. Ctrl-C stops each robot
        at its next wait for predictions, and then goes on to the caller."""
        runs = self.runs

        def one(robot: str) -> None:
            with team.turn:
                team.take_turn(robot)
                try:
                    if team.failure is None:
                        team.finished[robot] = self._run(runs[robot], on_episode, team)
                except BaseException as exc:  # handed to the caller's thread
                    team.failure = team.failure or exc
                finally:
                    team.finish(robot)

        threads = [
            threading.Thread(target=one, args=(robot,), name=f"robot-{robot}", daemon=True)
            for robot in team.robots
        ]
        for thread in threads:
            thread.start()
        try:
            for thread in threads:
                while thread.is_alive():  # in steps: Ctrl-C reaches this thread in between
                    thread.join(timeout=0.5)
        except KeyboardInterrupt:  # the robots stop at their next wait, what they did kept
            team.stopping = True
            for thread in threads:
                thread.join()
            raise
        if team.failure is not None:
            raise team.failure

    def _run(
        self, run: RobotRun, on_episode: Callable[[EpisodeSummary], None], team: LocalTeam | None
    ) -> Robot:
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
                report_key = keys.model_report(spec.trainer.name, run.robot)
                model = LocalModel(
                    run.robot,
                    env.features,
                    env.n_actions,
                    spec.trainer,
                    team,
                    report=lambda message: self.record(report_key, message),
                    policy=self.policies.get(run.robot),
                    threshold=run.learner.confidence_threshold,
                )
            if run.teacher is not None and spec.teacher is not None and oracle is not None:
                teacher_port = LocalTeacher(
                    spec.teacher, oracle, inbox, model, keys, self.record, team
                )

            def episode(summary: EpisodeSummary) -> None:
                self.record(keys.episode(run.robot), summary)
                on_episode(summary)

            ports = Ports(LocalEnv(task), teacher_port, model, LocalEvents(episode))
            robot = Robot(run, env, ports, inbox)
            if team is not None:
                team.clocks[run.robot] = lambda: robot.clock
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
