"""A task's description and true model as the protocol's messages (no bus): what the sim
service answers, and what the in-process engine hands the same cores."""

from __future__ import annotations

from schemas.messages import EnvDescription, EnvModel
from services.sim.envs import DiscreteTask


def description_of(task: DiscreteTask, robot: str, env_id: str) -> EnvDescription:
    states = task.states()
    decisions = decision_states(task) if states is not None else None
    return EnvDescription(
        robot=robot,
        env_id=env_id,
        n_states=task.n_states,
        n_actions=task.n_actions,
        action_names=list(task.action_names),
        feature_names=list(task.feature_names),
        features=task.feature_matrix().tolist() if states is not None else None,
        states_listable=states is not None,
        start_states=[int(s) for s in task.model().start_states],
        max_episode_steps=task.max_episode_steps,
        decision_states=decisions,
        noop_actions=noop_actions(task, decisions) if decisions is not None else None,
    )


def noop_actions(task: DiscreteTask, decisions: list[int] | None = None) -> list[tuple[int, int]]:
    """The (state, action) pairs of the decision states (`decisions`, when already known) whose
    every outcome is the same state, not ending the episode: actions that surely do nothing."""
    m = task.model()
    moves = (m.next_state != m.state) | m.terminated
    moving = set(zip(m.state[moves].tolist(), m.action[moves].tolist(), strict=True))
    taken = set(zip(m.state.tolist(), m.action.tolist(), strict=True))
    states = set(decision_states(task) if decisions is None else decisions)
    return sorted((s, a) for s, a in taken - moving if s in states)


def decision_states(task: DiscreteTask) -> list[int]:
    """Reachable states a robot acts in: terminal ones left out, unless an episode starts there."""
    model = task.model()
    ends = set(task.terminal_states().tolist()) - set(model.start_states.tolist())
    return [int(s) for s in task.reachable_states() if int(s) not in ends]


def model_of(task: DiscreteTask, robot: str) -> EnvModel:
    m = task.model()
    return EnvModel(
        robot=robot,
        n_states=m.n_states,
        n_actions=m.n_actions,
        state=m.state.tolist(),
        action=m.action.tolist(),
        prob=m.prob.tolist(),
        next_state=m.next_state.tolist(),
        reward=m.reward.tolist(),
        terminated=m.terminated.tolist(),
        hazard=m.hazard.tolist(),
        start_states=m.start_states.tolist(),
        max_episode_steps=task.max_episode_steps,
    )
