"""The console's Zenoh side: what it listens to, what it publishes, and whether the bus is there.

The bridge imports no Textual. It hands everything that arrives to a `Sink`, whose methods run on
Zenoh's (or the bridge's) threads; the app's sink turns each call into a `post_message`.

Publications that cannot go out while the bus is unreachable wait in an outbox and go out, in
order, on reconnection. Labels and distractor answers published shortly before a loss are sent
again then: each carries its own id, so the learner and the recorder count it once.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Protocol

import zenoh

from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    DistractorAnswer,
    EnvRender,
    EnvRenderRequest,
    EpisodeSummary,
    FeedbackLabel,
    FeedbackQuery,
    Message,
    RobotStatus,
    TeacherStatus,
)
from services.bus import Bus, RemoteError, RequestTimeout

log = logging.getLogger(__name__)

RESEND_LABELS_BEFORE_LOSS_S = 10.0
"""The console's own resend: the teacher's labels and distractor answers published this long
before a loss of the bus are sent again after it (the bus's RESEND_BEFORE_ROUTER_LOSS_S is
its client-side republishing of every message after a lost router)."""


class Sink(Protocol):
    """Where the bridge delivers; every method may be called from any thread."""

    def bus_message(self, message: Message) -> None: ...

    def bus_connection(self, connected: bool) -> None: ...

    def render_arrived(self, token: int, render: EnvRender | None, error: str) -> None: ...


class Publisher(Protocol):
    """What the app needs to send (the bridge, or a fake in tests)."""

    @property
    def connected(self) -> bool: ...

    def publish(self, message: Message) -> bool: ...

    def request_render(self, robot: str, state: int | None, token: int) -> None: ...


class Bridge:
    """Subscriptions, publications and a connection watch for one teacher's console."""

    def __init__(
        self,
        bus: Bus,
        teacher: str,
        sink: Sink,
        render_timeout_s: float = 2.0,
        check_period_s: float = 0.5,
    ) -> None:
        self.bus = bus
        self.teacher = teacher
        self.sink = sink
        self.render_timeout_s = render_timeout_s
        self.check_period_s = check_period_s
        self._connected = False
        self._lock = threading.Lock()
        self._outbox: deque[Message] = deque()
        self._recent: deque[tuple[float, Message]] = deque()
        self._stop = threading.Event()
        self._renders = ThreadPoolExecutor(max_workers=2, thread_name_prefix="console-render")
        self._watch: threading.Thread | None = None
        self.published = 0

    # -- lifecycle --------------------------------------------------------------------------
    def start(self) -> None:
        k = self.bus.keys
        deliver = self.sink.bus_message
        self.bus.subscribe(k.attention_request("*"), AttentionRequest, lambda m, _: deliver(m))
        self.bus.subscribe(k.attention_release("*"), AttentionRelease, lambda m, _: deliver(m))
        self.bus.subscribe(k.query("*"), FeedbackQuery, lambda m, _: deliver(m))
        self.bus.subscribe(k.episode("*"), EpisodeSummary, lambda m, _: deliver(m))
        self.bus.subscribe(k.robot_status("*"), RobotStatus, lambda m, _: deliver(m))
        self.bus.subscribe(k.grant("*", "*"), AttentionGrant, lambda m, _: deliver(m))
        self._check()
        self._watch = threading.Thread(target=self._watch_bus, name="console-bus", daemon=True)
        self._watch.start()

    def close(self) -> None:
        self._stop.set()
        if self._watch is not None:
            self._watch.join(timeout=2.0)
        self._renders.shutdown(wait=False, cancel_futures=True)

    # -- connection -------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._connected

    def _reachable(self) -> bool:
        info = self.bus.session.info
        try:
            return bool(list(info.peers_zid()) or list(info.routers_zid()))
        except zenoh.ZError:
            return False

    def _check(self) -> None:
        now_connected = self._reachable()
        if now_connected == self._connected:
            return
        self._connected = now_connected
        if now_connected:
            self._flush(resend_recent=True)
        log.info("bus %s", "reachable" if now_connected else "lost")
        self.sink.bus_connection(now_connected)

    def _watch_bus(self) -> None:
        while not self._stop.wait(self.check_period_s):
            try:
                self._check()
            except Exception:
                log.exception("bus check failed")

    # -- publishing -------------------------------------------------------------------------
    def key_for(self, message: Message) -> str:
        k = self.bus.keys
        if isinstance(message, FeedbackLabel):
            return k.label(self.teacher, message.robot)
        if isinstance(message, AttentionGrant):
            return k.grant(self.teacher, message.robot)
        if isinstance(message, AttentionRelease):
            return k.attention_release(message.robot)
        if isinstance(message, TeacherStatus):
            return k.teacher_status(self.teacher)
        if isinstance(message, DistractorAnswer):
            return k.teacher(self.teacher, "distractor")
        raise TypeError(f"the console does not publish {type(message).__name__}")

    def publish(self, message: Message) -> bool:
        """Publish now if the bus is there (True), else keep it for the reconnection (False).
        A status is not kept: a fresh one goes out on reconnection."""
        with self._lock:
            if self._connected and not self._outbox and self._put(message):
                return True
            if not isinstance(message, TeacherStatus):
                self._outbox.append(message)
            return False

    def _put(self, message: Message) -> bool:
        try:
            self.bus.publish(self.key_for(message), message)
        except zenoh.ZError as exc:
            log.warning("could not publish %s: %s", type(message).__name__, exc)
            return False
        self.published += 1
        if isinstance(message, FeedbackLabel | DistractorAnswer):
            now = time.monotonic()
            self._recent.append((now, message))
            while self._recent and self._recent[0][0] < now - RESEND_LABELS_BEFORE_LOSS_S:
                self._recent.popleft()
        return True

    def _flush(self, resend_recent: bool) -> None:
        with self._lock:
            if resend_recent:
                again = [m for _, m in self._recent]
                self._recent.clear()
                self._outbox.extendleft(reversed(again))
            while self._outbox:
                if not self._put(self._outbox[0]):
                    return
                self._outbox.popleft()

    @property
    def unsent(self) -> int:
        return len(self._outbox)

    # -- pictures ---------------------------------------------------------------------------
    def request_render(self, robot: str, state: int | None, token: int) -> None:
        """Ask the sim to draw a robot's state; the answer reaches the sink's render_arrived."""
        with contextlib.suppress(RuntimeError):  # shut down
            self._renders.submit(self._render, robot, state, token)

    def _render(self, robot: str, state: int | None, token: int) -> None:
        key = self.bus.keys.sim(robot, "render")
        try:
            render = self.bus.request(
                key, EnvRenderRequest(robot=robot, state=state), EnvRender, self.render_timeout_s
            )
        except (RemoteError, RequestTimeout, ValueError, zenoh.ZError) as exc:
            self.sink.render_arrived(token, None, str(exc))
            return
        self.sink.render_arrived(token, render, "")
