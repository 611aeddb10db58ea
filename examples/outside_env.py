"""An outside environment for an Active AMPS study, written from docs/protocol.md alone.

It imports only `zenoh` and Python's standard library: no project code. It serves one small
deterministic task itself, FrozenLake-v1 4x4 without slipping (`is_slippery = false`), with the
same states, rewards, features and model as the built-in simulator, so that a study run with it
gives the same results as with the built-in one. A bridge to a real robot has the same shape:
answer the same keys, with the robot's own states and rewards.

A study whose environments are served from outside (`[sim] kind = "external"`) is started with
`amps run`, which writes the environment's Zenoh configuration into its run folder and waits for
it to join:

    .venv/bin/amps run STUDY.toml --listen tcp/127.0.0.1:7450
    python examples/outside_env.py --config runs/ID/TIME/sim-zenoh.json5 --study ID

Across hosts, `amps run STUDY.toml --host HOST` on the host the study's `[hosts]` places the sim
on writes the environment's own configuration there instead (TLS, the user sim.sim and its
password, from the study's security bundle); the same command joins with it. Stopped mid-study,
it may be started again with the same file: the robots ask every robot's `describe` again.

What it does, as docs/protocol.md ("An outside environment") asks:

1. opens a Zenoh session with the configuration given (multicast scouting forced off);
2. declares queryables under `amps/STUDY/sim/*/`: describe (makes the robot's environment),
   reset, step, model (the oracle plans its teacher policy on it) and render (optional);
3. only then declares its liveliness token, `amps/STUDY/alive/sim/sim`: the study starts its
   robots once it sees it;
4. answers every request of every robot, each robot its own episode, and a request it cannot
   serve with an `error` reply that says why;
5. ends when the study ends (the launcher's liveliness token goes), on Ctrl-C / SIGTERM, or
   after `--limit-s` seconds.
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

PROTOCOL = "1.8"
"""The protocol version this environment was written from (docs/protocol.md)."""
ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
"""Study and robot ids (docs/protocol.md, Keys)."""

ENV_ID = "FrozenLake-v1"
ENV_KWARGS: dict[str, Any] = {"is_slippery": False}
"""The one environment served: `[env] id` and `kwargs` of the study must be these."""
MAP = ("SFFF", "FHFH", "FFFH", "HFFG")
"""S start, F frozen, H hole (the episode ends, a hazard), G goal (reward 1, the episode ends)."""
NROW, NCOL = len(MAP), len(MAP[0])
N_STATES, N_ACTIONS = NROW * NCOL, 4
ACTION_NAMES = ["left", "down", "right", "up"]
MOVES = [(0, -1), (1, 0), (0, 1), (-1, 0)]
"""(row, column) change of each action; a move into the edge stays where it is."""
MAX_EPISODE_STEPS = 100
"""Steps after which an episode is truncated."""
START = 0


def cell(state: int) -> str:
    return MAP[state // NCOL][state % NCOL]


HOLES = [s for s in range(N_STATES) if cell(s) == "H"]
ENDS = {s for s in range(N_STATES) if cell(s) in "HG"}


def transition(state: int, action: int) -> tuple[int, float, bool, bool]:
    """(next state, reward, terminated, hazard) of an action: the task's whole table. In a hole
    or at the goal every action stays there, ends the episode, and is worth nothing."""
    if state in ENDS:
        return state, 0.0, True, False
    row, col = divmod(state, NCOL)
    drow, dcol = MOVES[action]
    row, col = min(max(row + drow, 0), NROW - 1), min(max(col + dcol, 0), NCOL - 1)
    after = row * NCOL + col
    kind = cell(after)
    return after, 1.0 if kind == "G" else 0.0, kind in "HG", kind == "H"


def features(state: int) -> list[float]:
    """Row, column and Manhattan distance to the nearest hole, each scaled to [0, 1]."""
    row, col = divmod(state, NCOL)
    nearest = min(abs(row - h // NCOL) + abs(col - h % NCOL) for h in HOLES)
    return [row / (NROW - 1), col / (NCOL - 1), nearest / (NROW - 1 + NCOL - 1)]


def decision_states() -> list[int]:
    """The states a robot acts in: reachable from the start, not a hole or the goal."""
    seen, frontier = {START}, [START]
    while frontier:
        state = frontier.pop()
        for action in range(N_ACTIONS):
            after = transition(state, action)[0]
            if state not in ENDS and after not in seen:
                seen.add(after)
                frontier.append(after)
    return sorted(seen - ENDS)


def noop_actions(states: list[int]) -> list[list[int]]:
    """The (state, action) pairs of the decision states (`states`) where the action does
    nothing: a move into the edge, which stays where it is (the robot need not ask about them)."""
    stays = []
    for s in states:
        for a in range(N_ACTIONS):
            after, _, terminated, _ = transition(s, a)
            if after == s and not terminated:
                stays.append([s, a])
    return stays


def message(kind: str, **fields: Any) -> dict[str, Any]:
    """A message of the protocol: its fields with the three every message has."""
    return {"protocol": PROTOCOL, "sent_at": time.time(), "type": kind, **fields}


def error(code: str, text: str) -> dict[str, Any]:
    return message("error", code=code, message=text)


def description(robot: str) -> dict[str, Any]:
    states = decision_states()
    return message(
        "env.description",
        robot=robot,
        env_id=ENV_ID,
        n_states=N_STATES,
        n_actions=N_ACTIONS,
        action_names=ACTION_NAMES,
        feature_names=["row", "col", "hazard_distance"],
        features=[features(s) for s in range(N_STATES)],
        states_listable=True,
        start_states=[START],
        max_episode_steps=MAX_EPISODE_STEPS,
        decision_states=states,
        noop_actions=noop_actions(states),
    )


def model(robot: str) -> dict[str, Any]:
    """The true model, sparse: one entry per (state, action), each certain."""
    pairs = [(s, a) for s in range(N_STATES) for a in range(N_ACTIONS)]
    outcomes = [transition(s, a) for s, a in pairs]
    return message(
        "env.model",
        robot=robot,
        n_states=N_STATES,
        n_actions=N_ACTIONS,
        state=[s for s, _ in pairs],
        action=[a for _, a in pairs],
        prob=[1.0] * len(pairs),
        next_state=[o[0] for o in outcomes],
        reward=[o[1] for o in outcomes],
        terminated=[o[2] for o in outcomes],
        hazard=[o[3] for o in outcomes],
        start_states=[START],
        max_episode_steps=MAX_EPISODE_STEPS,
    )


class Episode:
    """One robot's environment: where it is, and how many steps its episode has taken."""

    def __init__(self) -> None:
        self.state: int | None = None
        self.steps = 0
        self.active = False
        self.lock = threading.Lock()


class Environments:
    """Every robot's environment, and the answers to their requests."""

    def __init__(self) -> None:
        self.robots: dict[str, Episode] = {}
        self.lock = threading.Lock()
        self.steps = 0

    def describe(self, robot: str, request: dict[str, Any]) -> dict[str, Any]:
        env_id, kwargs = request.get("env_id"), request.get("env_kwargs") or {}
        if env_id != ENV_ID or kwargs != ENV_KWARGS:
            return error(
                "bad_request",
                f"this outside environment serves {ENV_ID} with {json.dumps(ENV_KWARGS)} only "
                f"(asked for {env_id} with {json.dumps(kwargs)})",
            )
        with self.lock:
            self.robots.setdefault(robot, Episode())
        return description(robot)

    def episode(self, robot: str) -> Episode | None:
        with self.lock:
            return self.robots.get(robot)

    def reset(self, robot: str, _request: dict[str, Any]) -> dict[str, Any]:
        episode = self.episode(robot)
        if episode is None:
            return unknown(robot)
        with episode.lock:  # (the seed changes nothing: the task has no randomness)
            episode.state, episode.steps, episode.active = START, 0, True
        return message("env.reset.reply", robot=robot, state=START)

    def step(self, robot: str, request: dict[str, Any]) -> dict[str, Any]:
        episode = self.episode(robot)
        if episode is None:
            return unknown(robot)
        action = request.get("action")
        if isinstance(action, bool) or not isinstance(action, int):
            return error("invalid_action", f"action must be an int, got {action!r}")
        if not 0 <= action < N_ACTIONS:
            names = dict(enumerate(ACTION_NAMES))
            return error("invalid_action", f"action {action} out of range [0, 4): {names}")
        with episode.lock:
            if not episode.active or episode.state is None:
                return error("not_started", "send reset before step, and again after an end")
            state, reward, terminated, hazard = transition(episode.state, action)
            episode.steps += 1
            truncated = episode.steps >= MAX_EPISODE_STEPS
            episode.state, episode.active = state, not (terminated or truncated)
        with self.lock:
            self.steps += 1
        return message(
            "env.step.reply",
            robot=robot,
            state=state,
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            hazard=hazard,
        )

    def model(self, robot: str, _request: dict[str, Any]) -> dict[str, Any]:
        return unknown(robot) if self.episode(robot) is None else model(robot)

    def render(self, robot: str, request: dict[str, Any]) -> dict[str, Any]:
        episode = self.episode(robot)
        if episode is None:
            return unknown(robot)
        state = request.get("state")
        if state is None:
            state = episode.state
            if state is None:
                return error("not_started", "no current state to draw: send reset first")
        if isinstance(state, bool) or not isinstance(state, int) or not 0 <= state < N_STATES:
            return error("bad_request", f"state {state!r} is out of range 0..{N_STATES - 1}")
        rows = [
            "".join("*" if r * NCOL + c == state else MAP[r][c] for c in range(NCOL))
            for r in range(NROW)
        ]
        text = "\n".join(rows)
        return message("env.render", robot=robot, state=state, text=text, image_png_base64=None)


def unknown(robot: str) -> dict[str, Any]:
    return error("unknown_robot", f"robot {robot!r} has no environment here: send describe first")


Handler = Callable[[str, dict[str, Any]], dict[str, Any]]


class Server:
    """The environment on the bus: queryables first, the liveliness token last."""

    def __init__(self, session: zenoh.Session, study: str, envs: Environments) -> None:
        self.session, self.study, self.envs = session, study, envs
        self.root = f"amps/{study}"
        self.over = threading.Event()
        self.launcher_seen = False
        self.keep: list[Any] = []

    def join(self) -> None:
        handlers: dict[str, tuple[str, Handler]] = {
            "describe": ("env.describe.request", self.envs.describe),
            "reset": ("env.reset.request", self.envs.reset),
            "step": ("env.step.request", self.envs.step),
            "model": ("env.model.request", self.envs.model),
            "render": ("env.render.request", self.envs.render),
        }
        for op, (kind, handler) in handlers.items():
            self.keep.append(
                self.session.declare_queryable(
                    f"{self.root}/sim/*/{op}", self.answerer(kind, handler)
                )
            )
        liveliness = self.session.liveliness()
        self.keep.append(
            liveliness.declare_subscriber(
                f"{self.root}/alive/launcher/launcher", self.launcher, history=True
            )
        )
        self.keep.append(liveliness.declare_token(f"{self.root}/alive/sim/sim"))
        print(f"environment {ENV_ID} joined study {self.study}", file=sys.stderr, flush=True)

    def answerer(self, kind: str, handler: Handler) -> Callable[[zenoh.Query], None]:
        def on_query(query: zenoh.Query) -> None:
            with query:  # the query ends when its reply is sent
                key = str(query.key_expr)
                data = query.payload.to_bytes() if query.payload is not None else b""
                reply = self.answer(kind, handler, key, data)
                query.reply(query.key_expr, json.dumps(reply, separators=(",", ":")).encode())

        return on_query

    @staticmethod
    def answer(kind: str, handler: Handler, key: str, data: bytes) -> dict[str, Any]:
        robot = key.split("/")[-2]
        try:
            request = json.loads(data)
        except (UnicodeDecodeError, ValueError):
            return error("bad_request", f"not a JSON {kind} on {key}")
        if not isinstance(request, dict) or request.get("type", kind) != kind:
            return error("bad_request", f"expected a {kind} on {key}")
        if not str(request.get("protocol", PROTOCOL)).startswith("1."):
            return error("version", f"protocol {request.get('protocol')} is not 1.x")
        if not ID.match(robot) or request.get("robot", robot) != robot:
            return error("bad_request", f"request for robot {request.get('robot')!r} on {key}")
        return handler(robot, request)

    def launcher(self, sample: zenoh.Sample) -> None:
        """The study's launcher comes (PUT) and, when the study is over, goes (DELETE)."""
        if sample.kind == zenoh.SampleKind.PUT:
            self.launcher_seen = True
        elif self.launcher_seen:
            self.over.set()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python examples/outside_env.py",
        description="An outside environment of an Active AMPS study (only zenoh and the "
        "standard library): FrozenLake-v1 4x4 without slipping, for every robot.",
    )
    parser.add_argument(
        "--config",
        type=Path,
        required=True,
        help="the Zenoh configuration `amps run` wrote (RUN/sim-zenoh.json5)",
    )
    parser.add_argument("--study", required=True, help="the study's id")
    parser.add_argument(
        "--limit-s",
        type=float,
        default=6 * 3600.0,
        help="stop after this many seconds whatever happens (default: six hours)",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not ID.match(args.study):
        print(f"error: --study {args.study!r} is not an id (docs/protocol.md)", file=sys.stderr)
        return 2
    try:
        conf = zenoh.Config.from_file(str(args.config))
    except (OSError, zenoh.ZError) as exc:
        print(f"error: cannot read the Zenoh configuration {args.config}: {exc}", file=sys.stderr)
        return 2
    conf.insert_json5("scouting/multicast/enabled", "false")  # never, whatever the file says
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    envs = Environments()
    deadline = time.monotonic() + args.limit_s
    try:
        with zenoh.open(conf) as session:
            server = Server(session, args.study, envs)
            server.join()
            try:
                while not (stop.is_set() or server.over.is_set()):
                    if time.monotonic() > deadline:
                        break
                    server.over.wait(0.2)
            except KeyboardInterrupt:
                pass
            why = "the study is over" if server.over.is_set() else "stopped"
            print(
                f"environment: {why}; {len(envs.robots)} robots, {envs.steps} steps served",
                file=sys.stderr,
                flush=True,
            )
    except zenoh.ZError as exc:
        print(f"error: Zenoh: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
