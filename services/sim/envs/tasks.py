"""One discrete-task interface over Gymnasium environments with Discrete spaces.

A ``DiscreteTask`` steps an environment by integer states and actions, names its actions, gives
each state a feature vector that lets a classifier generalise across similar states, flags
hazardous transitions (cliff falls, pits, holes) and exports the true transition model, each as
the task's declaration in ``specs.py`` says.
"""

from __future__ import annotations

import importlib.util
import inspect
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import load_env_creator

from services.sim.envs.registration import register_envs
from services.sim.envs.specs import TASKS, TaskSpec, spec_of, state_id_features

SUPPORTED_IDS: tuple[str, ...] = tuple(env_id for spec in TASKS for env_id in spec.ids)
NEEDS_MUJOCO: frozenset[str] = frozenset(i for spec in TASKS for i in spec.needs_mujoco)
"""The ids whose environment needs MuJoCo (each task declares its own: TaskSpec.needs_mujoco)."""
ID_ALIASES: dict[str, tuple[str, ...]] = {
    i: tuple(other for other in group if other != i)
    for group in ((spec.ids[0], *spec.aliases) for spec in TASKS if spec.aliases)
    for i in group
}
"""Ids accepted in place of one another when the installed Gymnasium lacks the one asked for
(each task declares its own: TaskSpec.aliases)."""


class TaskError(Exception):
    """Base class of the errors a DiscreteTask raises."""


class UnknownEnvironmentError(TaskError, ValueError):
    """The environment id is not registered, or its spaces are not Discrete."""


class InvalidActionError(TaskError, ValueError):
    """The action is not an integer in [0, n_actions)."""


class InvalidStateError(TaskError, ValueError):
    """The state is not an integer in [0, n_states)."""


class EpisodeNotStartedError(TaskError, RuntimeError):
    """step() was called before reset() or after the episode ended."""


class ModelUnavailableError(TaskError, RuntimeError):
    """The environment does not expose a toy-text transition table ``P``."""


class EnvironmentArgumentsError(TaskError, ValueError):
    """The environment's constructor refused the keyword arguments it was given."""


@dataclass(frozen=True)
class TransitionModel:
    """The true model, sparse: one row per distinct (s, a, s', reward, terminated) outcome."""

    n_states: int
    n_actions: int
    state: np.ndarray
    """int64 (K,): the state the transition leaves."""
    action: np.ndarray
    """int64 (K,): the action taken."""
    prob: np.ndarray
    """float64 (K,): probability of this outcome given (state, action); sums to 1 per pair."""
    next_state: np.ndarray
    """int64 (K,): the state reached."""
    reward: np.ndarray
    """float64 (K,): the reward received."""
    terminated: np.ndarray
    """bool (K,): the episode ends with this transition."""
    hazard: np.ndarray
    """bool (K,): the transition is a hazardous event (cliff fall, pit, hole)."""
    start_states: np.ndarray
    """int64: support of the initial state distribution."""


class StepOutcome(NamedTuple):
    """What one step did."""

    next_state: int
    reward: float
    terminated: bool
    """The episode ended inside the task (goal, pit, hole, drop-off)."""
    truncated: bool
    """The episode was cut by the time limit."""
    hazard: bool
    """The step was a hazardous event."""


_INTEGER_TYPES = (int, np.integer)


def resolve_env_id(env_id: str) -> str:
    """The registered id an environment id stands for (aliases resolved); UnknownEnvironmentError
    if there is none."""
    return _resolve_env_id(env_id)


def _resolve_env_id(env_id: str) -> str:
    for candidate in (env_id, *ID_ALIASES.get(env_id, ())):
        if candidate in gym.registry:
            return candidate
    raise UnknownEnvironmentError(
        f"unknown environment id {env_id!r}; supported ids: {', '.join(list_environments())} "
        "(any other registered environment with Discrete spaces and a transition table P works "
        "too: docs/own-task.md)"
    )


def list_environments() -> list[str]:
    """The supported environment ids, as registered in the installed Gymnasium."""
    register_envs()
    found: list[str] = []
    has_mujoco = importlib.util.find_spec("mujoco") is not None
    for env_id in SUPPORTED_IDS:
        if env_id in NEEDS_MUJOCO and not has_mujoco:
            continue
        for candidate in (env_id, *ID_ALIASES.get(env_id, ())):
            if candidate in gym.registry:
                found.append(candidate)
                break
    return found


def describe_space(space: spaces.Space[Any]) -> str:
    """A space in a few words, on one line: Discrete(16), Box of shape (4,), Tuple of 3 spaces."""
    if isinstance(space, spaces.Discrete):
        return f"Discrete({int(space.n)})"
    name = type(space).__name__
    if isinstance(space, spaces.Tuple | spaces.Dict):
        return f"{name} of {len(space.spaces)} spaces"
    shape = getattr(space, "shape", None)
    return f"{name} of shape {tuple(shape)}" if shape else name


def _not_discrete(
    env_id: str, observation_space: spaces.Space[Any], action_space: spaces.Space[Any]
) -> str:
    """The one-line reason an environment whose spaces are not both Discrete is refused."""
    wrong = [
        f"its {role} space is {describe_space(space)}"
        for role, space in (("observation", observation_space), ("action", action_space))
        if not isinstance(space, spaces.Discrete)
    ]
    return (
        f"{env_id!r}: {' and '.join(wrong)}, not Discrete: the sim serves environments with "
        "Discrete observation and action spaces (`amps envs`; docs/own-task.md)"
    )


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def check_environment(env_id: str, env_kwargs: Mapping[str, Any] | None = None) -> None:
    """Everything the sim needs of a study's environment, checked before anything starts (by
    `amps check` and `amps run` alike): the id is registered, the environment can be made with
    the study's keyword arguments, its observation and action spaces are Discrete, and it has a
    true model (a toy-text transition table ``P``: the sim's description of the task takes the
    start states from it, and the oracle teacher plans on it). Its features need nothing of
    the environment (tasks it does not know get one-hot features of the state id). Raises a
    TaskError whose message is one line."""
    try:
        task = make_task(env_id, **dict(env_kwargs or {}))
    except TaskError:
        raise
    except Exception as exc:  # the environment's own constructor: anything it raises
        refused = _refused_kwargs(env_id, env_kwargs or {})
        if refused:
            raise EnvironmentArgumentsError(refused) from None
        given = f"kwargs {dict(env_kwargs)}" if env_kwargs else "no kwargs"
        raise EnvironmentArgumentsError(
            f"{env_id!r} cannot be made with {given}: {_one_line(exc)}"
        ) from None
    try:
        task.model()
    except ModelUnavailableError:
        raise ModelUnavailableError(
            f"{env_id!r} has no transition table P (P[s][a]: a list of (probability, next "
            "state, reward, terminated), as Gymnasium's toy-text environments have): the sim "
            "describes a task by it and the teacher plans on it (docs/own-task.md)"
        ) from None
    finally:
        task.close()


def _refused_kwargs(env_id: str, env_kwargs: Mapping[str, Any]) -> str | None:
    """The keyword arguments neither the environment's constructor nor ``gym.make`` takes, in
    one line with those the constructor does take; None if there are none (or the constructor
    takes any keyword, or has no signature to read)."""
    entry_point = gym.spec(_resolve_env_id(env_id)).entry_point
    creator = load_env_creator(entry_point) if isinstance(entry_point, str) else entry_point
    if creator is None:
        return None
    try:
        parameters = list(inspect.signature(creator).parameters.values())
        make_takes = set(inspect.signature(gym.make).parameters) - {"id", "kwargs"}
    except (TypeError, ValueError):
        return None
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
        return None
    named = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    takes = [p.name for p in parameters if p.kind in named]
    unknown = [k for k in env_kwargs if k not in takes and k not in make_takes]
    if not unknown:
        return None
    # render_mode is the sim's to set (it draws the task as text)
    offered = ", ".join(t for t in takes if t != "render_mode") or "none"
    noun = "argument" if len(unknown) == 1 else "arguments"
    return (
        f"{env_id!r} takes no keyword {noun} {', '.join(repr(k) for k in unknown)} "
        f"(it takes {offered})"
    )


def _supports_ansi(env_id: str) -> bool:
    entry_point = gym.spec(env_id).entry_point
    creator = load_env_creator(entry_point) if isinstance(entry_point, str) else entry_point
    metadata = getattr(creator, "metadata", {}) or {}
    return "ansi" in metadata.get("render_modes", [])


def make_task(env_id: str, seed: int | None = None, **env_kwargs: Any) -> DiscreteTask:
    """Build a DiscreteTask for a registered environment; ``seed`` seeds the first reset."""
    register_envs()
    resolved = _resolve_env_id(env_id)
    if _supports_ansi(resolved):
        env_kwargs = {"render_mode": "ansi", **env_kwargs}
    env = gym.make(resolved, **env_kwargs)
    try:
        return DiscreteTask(env, resolved, seed=seed)
    except TaskError:
        env.close()
        raise


def _certain(table: Any, unwrapped: Any) -> bool:
    """Every transition of the table certain and one start state: no random draw changes what
    happens, so the table step may skip the draws (the trajectories stay the env's own)."""
    start = getattr(unwrapped, "initial_state_distrib", None)
    if start is not None and np.count_nonzero(start) != 1:
        return False
    return all(
        len(outcomes) == 1 for by_action in table.values() for outcomes in by_action.values()
    )


def _outcome(transition: Any, unwrapped: Any, action: int) -> tuple[int, float, bool]:
    """Carry out one (probability, next state, reward, terminated) entry of a P table."""
    _, next_state, reward, terminated = transition
    unwrapped.s, unwrapped.lastaction = int(next_state), action
    return int(next_state), float(reward), bool(terminated)


class DiscreteTask:
    """A Gymnasium environment with Discrete spaces, seen through integer states and actions,
    served as its declaration (``specs.TaskSpec``) says."""

    def __init__(self, env: gym.Env[Any, Any], env_id: str, seed: int | None = None) -> None:
        if not isinstance(env.observation_space, spaces.Discrete) or not isinstance(
            env.action_space, spaces.Discrete
        ):
            raise UnknownEnvironmentError(
                _not_discrete(env_id, env.observation_space, env.action_space)
            )
        self.env = env
        self.env_id = env_id
        self._unwrapped: Any = env.unwrapped
        self.spec: TaskSpec = spec_of(self._unwrapped)
        self.kind = self.spec.kind
        self.n_states = int(env.observation_space.n)
        self.n_actions = int(env.action_space.n)
        self.action_names: list[str] = list(self.spec.action_names) or [
            f"a{i}" for i in range(self.n_actions)
        ]
        self.max_episode_steps: int | None = env.spec.max_episode_steps if env.spec else None
        self.state: int | None = None
        self._active = False
        self._pending_seed = seed
        self._first_state: int | None = None
        self._model: TransitionModel | None = None
        features = self.spec.features or state_id_features
        self._features, self.feature_names = features(self._unwrapped)
        self._features.setflags(write=False)
        self.feature_dim = self._features.shape[1]
        self._hazard = self.spec.hazards(self._unwrapped)
        self._steps = 0
        self._transitions: Any = self.spec.table(self._unwrapped)
        self._by_table = (
            self.spec.step == "table"
            and self._transitions is not None
            and getattr(self._unwrapped, "render_mode", None) != "human"
        )
        self._rng: np.random.Generator | None = None
        self._certain = self._by_table and _certain(self._transitions, self._unwrapped)
        if seed is not None:
            env.action_space.seed(seed)

    # -- episodes ---------------------------------------------------------------------------

    def reset(self, seed: int | None = None) -> int:
        """Start an episode and return its first state."""
        if seed is None:
            seed, self._pending_seed = self._pending_seed, None
        else:
            self._pending_seed = None
        observation, _ = self.env.reset(seed=seed)
        self._rng = self._unwrapped.np_random  # reset(seed=...) makes a new one
        self.state = int(observation)
        self._steps = 0
        if self._first_state is None:
            self._first_state = self.state
        self._active = True
        return self.state

    def step(self, action: int) -> StepOutcome:
        """Take one action; raises InvalidActionError or EpisodeNotStartedError."""
        if type(action) is not int:
            if isinstance(action, bool) or not isinstance(action, _INTEGER_TYPES):
                raise InvalidActionError(f"action must be an int, got {action!r}")
            action = int(action)
        if not 0 <= action < self.n_actions:
            raise InvalidActionError(
                f"action {action} out of range [0, {self.n_actions}) for {self.env_id}: "
                f"{dict(enumerate(self.action_names))}"
            )
        if not self._active or self.state is None:
            raise EpisodeNotStartedError(
                "call reset() before step(), and again after an episode ends"
            )
        previous = self.state
        if self._by_table:
            next_state, reward, terminated = self._table_step(previous, action)
            self._steps += 1
            limit = self.max_episode_steps
            truncated = limit is not None and self._steps >= limit
            hazard = self._hazard(previous, next_state, reward)
        else:
            observation, raw_reward, terminated, truncated, info = self.env.step(action)
            next_state, reward = int(observation), float(raw_reward)
            hazard = bool(info.get("hazard", self._hazard(previous, next_state, reward)))
        self.state = next_state
        self._active = not (terminated or truncated)
        return StepOutcome(next_state, reward, bool(terminated), bool(truncated), hazard)

    def _table_step(self, state: int, action: int) -> tuple[int, float, bool]:
        """The toy-text step, from the environment's own exact table: the same transitions and
        the same draws from its random generator as its `step` (Gymnasium's categorical sample),
        without the wrappers' and numpy's per-call cost. The environment's state is kept in
        step, so it renders and resets as usual; the step limit is counted here. A table whose
        transitions are all certain needs no draw (see `_certain`)."""
        unwrapped, rng = self._unwrapped, self._rng
        assert rng is not None, "reset() sets the generator"
        transitions = self._transitions[state][action]
        if self._certain:
            return _outcome(transitions[0], unwrapped, action)
        draw = rng.random()
        chosen, cumulative = transitions[-1], 0.0
        for transition in transitions:
            cumulative += transition[0]
            if cumulative > draw:
                chosen = transition
                break
        return _outcome(chosen, unwrapped, action)

    def render_text(self, state: int | None = None) -> str:
        """The environment's text rendering of the current state, or of another given state."""
        if state is None:
            if self.state is None:
                raise EpisodeNotStartedError("no current state to render; call reset() first")
            state = self.state
        self._check_state(state)
        unwrapped = self._unwrapped
        if self.spec.text is not None:
            return self.spec.text(unwrapped, int(state))
        if getattr(unwrapped, "render_mode", None) != "ansi":
            return f"state {state}"
        if state == self.state:
            return str(unwrapped.render())
        missing = object()
        saved = {name: getattr(unwrapped, name, missing) for name in ("s", "lastaction")}
        try:
            unwrapped.s = int(state)
            if saved["lastaction"] is missing:
                unwrapped.lastaction = None
            return str(unwrapped.render())
        finally:
            for name, value in saved.items():
                if value is missing:
                    if hasattr(unwrapped, name):
                        delattr(unwrapped, name)
                else:
                    setattr(unwrapped, name, value)

    def render_png(self) -> bytes | None:
        """A PNG picture of the current state, where the environment draws images; else None."""
        render_png = getattr(self.env.unwrapped, "render_png", None)
        if render_png is None:
            return None
        if self.state is None:
            raise EpisodeNotStartedError("no current state to render; call reset() first")
        return bytes(render_png())

    def close(self) -> None:
        self.env.close()

    def __enter__(self) -> DiscreteTask:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- states and features ----------------------------------------------------------------

    def _check_state(self, state: int) -> None:
        if isinstance(state, bool) or not isinstance(state, int | np.integer):
            raise InvalidStateError(f"state must be an int, got {state!r}")
        if not 0 <= int(state) < self.n_states:
            raise InvalidStateError(f"state {state} out of range [0, {self.n_states})")

    def states(self) -> list[int] | None:
        """Every state id, where the declaration lists them; else None."""
        return list(range(self.n_states)) if self.spec.states_listed else None

    def features(self, state: int) -> np.ndarray:
        """The state's feature vector (float64, length ``feature_dim``)."""
        self._check_state(state)
        return self._features[int(state)].copy()

    def feature_matrix(self) -> np.ndarray:
        """Features of every state, shape (n_states, feature_dim)."""
        return self._features.copy()

    # -- the true model ---------------------------------------------------------------------

    def model(self) -> TransitionModel:
        """The true transition model from the declaration's table (cached)."""
        if self._model is None:
            self._model = self._build_model()
        return self._model

    def _build_model(self) -> TransitionModel:
        table = self._transitions
        if table is None:
            raise ModelUnavailableError(f"{self.env_id} has no toy-text transition table P")
        outcomes: dict[tuple[int, int, int, float, bool], float] = {}
        for s in range(self.n_states):
            for a in range(self.n_actions):
                for prob, next_state, reward, terminated in table[s][a]:
                    if prob > 0.0:
                        key = (s, a, int(next_state), float(reward), bool(terminated))
                        outcomes[key] = outcomes.get(key, 0.0) + float(prob)
        keys = list(outcomes)
        columns = list(zip(*keys, strict=True)) if keys else [(), (), (), (), ()]
        state, action, next_state, reward, terminated = (np.asarray(c) for c in columns)
        hazard = np.array([self._hazard(s, ns, r) for s, _, ns, r, _ in keys], dtype=bool)
        arrays = {
            "state": state.astype(np.int64),
            "action": action.astype(np.int64),
            "prob": np.array(list(outcomes.values()), dtype=np.float64),
            "next_state": next_state.astype(np.int64),
            "reward": reward.astype(np.float64),
            "terminated": terminated.astype(bool),
            "hazard": hazard,
            "start_states": self._start_states(),
        }
        for array in arrays.values():
            array.setflags(write=False)
        return TransitionModel(n_states=self.n_states, n_actions=self.n_actions, **arrays)

    def _start_states(self) -> np.ndarray:
        distribution = getattr(self._unwrapped, "initial_state_distrib", None)
        if distribution is not None:
            return np.flatnonzero(np.asarray(distribution) > 0).astype(np.int64)
        start_states = self.spec.start_states
        declared = start_states(self._unwrapped) if start_states is not None else None
        if declared is not None:
            return np.asarray(declared, dtype=np.int64)
        if self._first_state is None:
            self.reset()
            self._active = False
        return np.array([self._first_state], dtype=np.int64)

    def terminal_states(self) -> np.ndarray:
        """States entered by a terminating transition, sorted."""
        model = self.model()
        return np.unique(model.next_state[model.terminated]).astype(np.int64)

    def reachable_states(self) -> np.ndarray:
        """States reachable from the start states under any actions (terminal ones included)."""
        model = self.model()
        terminal = np.zeros(self.n_states, dtype=bool)
        terminal[self.terminal_states()] = True
        order = np.argsort(model.state, kind="stable")
        bounds = np.searchsorted(model.state[order], np.arange(self.n_states + 1))
        successors = model.next_state[order]
        seen = np.zeros(self.n_states, dtype=bool)
        seen[model.start_states] = True
        queue = deque(int(s) for s in model.start_states)
        while queue:
            s = queue.popleft()
            if terminal[s] and not np.isin(s, model.start_states):
                continue
            for ns in successors[bounds[s] : bounds[s + 1]]:
                if not seen[ns]:
                    seen[ns] = True
                    queue.append(int(ns))
        return np.flatnonzero(seen).astype(np.int64)
