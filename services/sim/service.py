"""The simulator service: one environment per robot, served over the bus.

Queryables under ``amps/<study>/sim/<robot>/``: describe (creates the robot's environment),
reset, step, render, model. Every failure is answered with an ErrorReply that says what to do;
the service lives on.
"""

from __future__ import annotations

import base64
import logging
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, TypeVar

from schemas import Message, keys
from schemas.messages import (
    EnvDescribeRequest,
    EnvModelRequest,
    EnvRender,
    EnvRenderRequest,
    EnvResetReply,
    EnvResetRequest,
    EnvStepReply,
    EnvStepRequest,
    ErrorReply,
)
from services.bus import Bus
from services.sim.envs import (
    DiscreteTask,
    EpisodeNotStartedError,
    InvalidActionError,
    UnknownEnvironmentError,
    make_task,
)
from services.sim.messages import description_of, model_of

log = logging.getLogger(__name__)

Req = TypeVar("Req", bound=Message)


@dataclass
class Slot:
    """One robot's environment and the lock that serialises its requests."""

    task: DiscreteTask
    env_id: str
    env_kwargs: dict[str, Any]
    lock: threading.Lock = field(default_factory=threading.Lock)


class Simulator:
    """The environments of every robot of a study, and the answers to their requests."""

    def __init__(self) -> None:
        self.slots: dict[str, Slot] = {}
        self._lock = threading.Lock()
        # An OpenGL context belongs to the thread that made it: every image is drawn, and every
        # environment closed, on this one thread, whichever Zenoh thread asked.
        self._gl = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sim-render")

    def close(self) -> None:
        """Close every environment (their renderers on the render thread)."""
        with self._lock:
            slots, self.slots = list(self.slots.values()), {}
        for slot in slots:
            with slot.lock:
                self._gl.submit(slot.task.close).result()
        self._gl.shutdown(wait=True)

    def _slot(self, robot: str) -> Slot | ErrorReply:
        slot = self.slots.get(robot)
        return _unknown_robot(robot) if slot is None else slot

    def describe(self, req: EnvDescribeRequest) -> Message:
        with self._lock:
            slot = self.slots.get(req.robot)
            if slot is not None and (slot.env_id, slot.env_kwargs) != (req.env_id, req.env_kwargs):
                return ErrorReply(
                    code="bad_request",
                    message=f"robot {req.robot!r} already runs {slot.env_id}; "
                    f"a robot id keeps one environment (asked for {req.env_id})",
                )
            if slot is None:
                try:
                    task = make_task(req.env_id, seed=req.seed, **req.env_kwargs)
                except UnknownEnvironmentError as exc:
                    return ErrorReply(code="bad_request", message=str(exc))
                except TypeError as exc:
                    return ErrorReply(
                        code="bad_request", message=f"bad arguments for {req.env_id}: {exc}"
                    )
                slot = Slot(task=task, env_id=req.env_id, env_kwargs=dict(req.env_kwargs))
                self.slots[req.robot] = slot
                log.info("robot %s: created %s", req.robot, req.env_id)
        return description_of(slot.task, req.robot, slot.env_id)

    def reset(self, req: EnvResetRequest) -> Message:
        slot = self._slot(req.robot)
        if isinstance(slot, ErrorReply):
            return slot
        with slot.lock:
            state = slot.task.reset(seed=req.seed)
        return EnvResetReply(robot=req.robot, state=state)

    def step(self, req: EnvStepRequest) -> Message:
        slot = self.slots.get(req.robot)  # the hot path: no helper, no isinstance on a model
        if slot is None:
            return _unknown_robot(req.robot)
        with slot.lock:
            try:
                out = slot.task.step(req.action)
            except InvalidActionError as exc:
                return ErrorReply(code="invalid_action", message=str(exc))
            except EpisodeNotStartedError as exc:
                return ErrorReply(code="not_started", message=str(exc))
        return EnvStepReply(
            robot=req.robot,
            state=out.next_state,
            reward=out.reward,
            terminated=out.terminated,
            truncated=out.truncated,
            hazard=out.hazard,
        )

    def render(self, req: EnvRenderRequest) -> Message:
        slot = self._slot(req.robot)
        if isinstance(slot, ErrorReply):
            return slot
        with slot.lock:
            if req.state is not None and not 0 <= req.state < slot.task.n_states:
                return ErrorReply(
                    code="bad_request",
                    message=f"state {req.state} is out of range 0..{slot.task.n_states - 1}",
                )
            try:
                text = slot.task.render_text(req.state)
                png = self._gl.submit(slot.task.render_png).result() if req.state is None else None
            except EpisodeNotStartedError as exc:
                return ErrorReply(code="not_started", message=str(exc))
            state = req.state if req.state is not None else slot.task.state
        image = base64.b64encode(png).decode() if png is not None else None
        return EnvRender(robot=req.robot, state=state, text=text, image_png_base64=image)

    def model(self, req: EnvModelRequest) -> Message:
        slot = self._slot(req.robot)
        if isinstance(slot, ErrorReply):
            return slot
        return model_of(slot.task, req.robot)


def _unknown_robot(robot: str) -> ErrorReply:
    return ErrorReply(
        code="unknown_robot",
        message=f"robot {robot!r} has no environment here: send describe first",
    )


def _checked(
    handler: Callable[[Req], Message],
) -> Callable[[Req, str], Message]:
    """Answer only when the robot in the key is the robot in the request."""

    def answer(req: Req, key: str) -> Message:
        robot = keys.segment(key, -2)
        if getattr(req, "robot", robot) != robot:
            return ErrorReply(
                code="bad_request",
                message=f"request for robot {getattr(req, 'robot', '?')!r} sent on {key}",
            )
        return handler(req)

    return answer


def serve(bus: Bus, simulator: Simulator | None = None) -> Simulator:
    """Declare the simulator's queryables on `bus`; returns the simulator."""
    sim = simulator or Simulator()
    k = bus.keys
    bus.serve(k.sim_all("describe"), EnvDescribeRequest, _checked(sim.describe))
    bus.serve(k.sim_all("reset"), EnvResetRequest, _checked(sim.reset))
    bus.serve(k.sim_all("step"), EnvStepRequest, _checked(sim.step))
    bus.serve(k.sim_all("render"), EnvRenderRequest, _checked(sim.render))
    bus.serve(k.sim_all("model"), EnvModelRequest, _checked(sim.model))
    return sim
