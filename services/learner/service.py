"""The learner service: one robot learning in the simulator, taught over the bus.

It describes and resets its environment through the sim's queryables, acts by policy shaping,
publishes a step event per action and a summary per episode, and in the policy_shaping condition
asks its teacher to judge every action.
"""

from __future__ import annotations

import heapq
import logging
import queue
import time
from dataclasses import dataclass, field

from schemas import Keys
from schemas.messages import (
    EnvDescribeRequest,
    EnvDescription,
    EnvResetReply,
    EnvResetRequest,
    EnvStepReply,
    EnvStepRequest,
    EpisodeSummary,
    FeedbackLabel,
    FeedbackQuery,
    RobotStatus,
    StepEvent,
)
from schemas.study import CONDITIONS_WITH_TEACHER, RobotRun
from services.bus import Bus, RequestTimeout
from services.learner.core import PolicyShapingAgent

log = logging.getLogger(__name__)

SIM_WAIT_S = 30.0
"""How long a learner waits for the simulator to come up."""


@dataclass
class LabelInbox:
    """Labels from the teacher, each counted once, applied when their delay has passed."""

    seen: set[str] = field(default_factory=set)
    arrived: queue.Queue[FeedbackLabel] = field(default_factory=queue.Queue)
    due: list[tuple[int, int, FeedbackLabel]] = field(default_factory=list)
    query_clock: dict[str, int] = field(default_factory=dict)
    duplicates: int = 0
    _order: int = 0

    def on_label(self, label: FeedbackLabel, _key: str) -> None:
        self.arrived.put(label)

    def _accept(self, label: FeedbackLabel) -> bool:
        if label.label_id in self.seen:
            self.duplicates += 1
            return False
        self.seen.add(label.label_id)
        if label.label is None:
            return True
        asked_at = self.query_clock.get(label.query_id or "", -1)
        due_at = asked_at + label.delay_actions if asked_at >= 0 else -1
        self._order += 1
        heapq.heappush(self.due, (due_at, self._order, label))
        return True

    def wait_for(self, query_id: str, timeout: float) -> bool:
        """Take in labels until the one answering `query_id` has come, or `timeout` passes."""
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            try:
                label = self.arrived.get(timeout=remaining)
            except queue.Empty:
                return False
            if self._accept(label) and label.query_id == query_id:
                return True

    def drain(self) -> None:
        """Take in whatever labels have arrived, without waiting."""
        while True:
            try:
                self._accept(self.arrived.get_nowait())
            except queue.Empty:
                return

    def pop_due(self, clock: int) -> list[FeedbackLabel]:
        """The labels whose time has come at the robot's clock `clock`."""
        ready = []
        while self.due and self.due[0][0] <= clock:
            ready.append(heapq.heappop(self.due)[2])
        return ready


def describe(bus: Bus, run: RobotRun, wait_s: float = SIM_WAIT_S) -> EnvDescription:
    """Ask the sim for the robot's environment, waiting for the sim to come up."""
    request = EnvDescribeRequest(
        robot=run.robot, env_id=run.env.id, env_kwargs=run.env.kwargs, seed=run.seed
    )
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return bus.request(bus.keys.sim(run.robot, "describe"), request, EnvDescription)
        except RequestTimeout:
            if time.monotonic() > deadline:
                raise RequestTimeout(
                    f"no simulator answered for robot {run.robot} within {wait_s:.0f} s: "
                    "start `amps sim` on the same Zenoh network"
                ) from None
            time.sleep(0.2)


def run(bus: Bus, spec: RobotRun) -> PolicyShapingAgent:
    """Run the robot's episodes to the end; returns the trained agent."""
    keys: Keys = bus.keys
    robot = spec.robot
    bus.publish(
        keys.robot_status(robot),
        RobotStatus(robot=robot, phase="starting", episodes_done=0, episodes_total=spec.episodes),
    )
    env = describe(bus, spec)
    p = spec.learner
    agent = PolicyShapingAgent(
        n_states=env.n_states,
        n_actions=env.n_actions,
        alpha=p.alpha,
        gamma=p.gamma,
        tau=p.tau,
        consistency=p.consistency,
        form=p.shaping_form,
        q_init=p.q_init,
        seed=spec.seed,
    )
    asks_teacher = spec.condition in CONDITIONS_WITH_TEACHER
    inbox = LabelInbox()
    if asks_teacher:
        bus.subscribe(keys.label("*", robot), FeedbackLabel, inbox.on_label)
    reset = bus.requester(keys.sim(robot, "reset"), EnvResetReply)
    step = bus.requester(keys.sim(robot, "step"), EnvStepReply)
    bus.publish(
        keys.robot_status(robot),
        RobotStatus(robot=robot, phase="running", episodes_done=0, episodes_total=spec.episodes),
    )
    log.info("robot %s: %s on %s, %d episodes", robot, spec.condition, env.env_id, spec.episodes)

    clock = 0
    for episode in range(spec.episodes):
        started = time.monotonic()
        state = reset(EnvResetRequest(robot=robot, seed=spec.seed if episode == 0 else None)).state
        ret, steps, hazards, queries, positive, negative = 0.0, 0, 0, 0, 0, 0
        terminated = truncated = False
        while not (terminated or truncated):
            action = agent.act(state)
            outcome = step(EnvStepRequest(robot=robot, action=action))
            terminated, truncated = outcome.terminated, outcome.truncated
            agent.update(state, action, outcome.reward, outcome.state, terminated)
            clock += 1
            ret += outcome.reward
            hazards += int(outcome.hazard)
            bus.publish(
                keys.step_event(robot),
                StepEvent(
                    robot=robot,
                    episode=episode,
                    step=steps,
                    total_steps=clock,
                    state=state,
                    action=action,
                    reward=outcome.reward,
                    next_state=outcome.state,
                    terminated=terminated,
                    truncated=truncated,
                    hazard=outcome.hazard,
                ),
            )
            if asks_teacher:
                query = FeedbackQuery(
                    robot=robot,
                    episode=episode,
                    step=steps,
                    total_steps=clock,
                    state=state,
                    action=action,
                    action_name=env.action_names[action],
                )
                inbox.query_clock[query.query_id] = clock
                bus.publish(keys.query(robot), query)
                queries += 1
                if not inbox.wait_for(query.query_id, p.label_timeout_s):
                    log.debug("robot %s: no label for query %s", robot, query.query_id)
            inbox.drain()
            for label in inbox.pop_due(clock):
                assert label.label is not None
                agent.add_label(label.state, label.action, label.label)
                positive += label.label > 0
                negative += label.label < 0
            steps += 1
            state = outcome.state
        bus.publish(
            keys.episode(robot),
            EpisodeSummary(
                robot=robot,
                condition=spec.condition,
                episode=episode,
                episodes_total=spec.episodes,
                return_=ret,
                steps=steps,
                total_steps=clock,
                hazards=hazards,
                terminated=terminated,
                queries=queries,
                labels_positive=positive,
                labels_negative=negative,
                greedy_policy=agent.greedy_policy().tolist() if env.states_listable else None,
                wall_time_s=time.monotonic() - started,
            ),
        )
    bus.publish(
        keys.robot_status(robot),
        RobotStatus(
            robot=robot, phase="done", episodes_done=spec.episodes, episodes_total=spec.episodes
        ),
    )
    log.info(
        "robot %s: done (%d steps, %d duplicate labels ignored)", robot, clock, inbox.duplicates
    )
    return agent


def report_failure(bus: Bus, spec: RobotRun, detail: str) -> None:
    """Tell the study that this robot stopped before its end."""
    bus.publish(
        bus.keys.robot_status(spec.robot),
        RobotStatus(
            robot=spec.robot,
            phase="failed",
            episodes_done=0,
            episodes_total=spec.episodes,
            detail=detail[:500],
        ),
    )
