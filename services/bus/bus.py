"""A Zenoh session that speaks the project's messages.

`Bus` publishes, subscribes, answers and sends queries in terms of `schemas` messages. A payload
that fails to decode is logged with its key and reason, counted, reported on the study's errors
key, and dropped: a service never dies of bad input.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any, TypeVar

import zenoh
from pydantic import ValidationError

from schemas import DecodeError, Keys, Message, ProtocolVersionError, decode, decode_any, encode
from schemas.messages import ErrorReply, RejectedPayload
from schemas.version import compatible
from services.bus.config import ZenohOptions, zenoh_config

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)
R = TypeVar("R", bound=Message)

LOG_FIRST_REJECTS = 20
"""Rejected payloads logged one by one; after these, one line per hundred."""
LINK_CHECK_S = 0.1
"""How often a client looks whether it still has its router."""
RESEND_BEFORE_ROUTER_LOSS_S = 2.0
"""A client's republishing after a lost router: the messages published this long before the
loss was seen (they may have died inside the router), and every one published during it."""
RESEND_AFTER_S = (1.0, 4.0, 12.0)
"""When to send them again, after the router is back: by then the other clients have
reconnected and declared their subscriptions again (receivers take each message once). The
last is for a client slow to reconnect on a loaded machine: with resends at 1 and 4 s only, a
recorder missed 9 of the 2,560 labels the robots had around a router restart there."""
MAX_RETAINED = 100_000
"""At most this many messages are kept for resending during a long loss (the oldest go)."""


class RemoteError(RuntimeError):
    """The peer answered a request with an error reply."""

    def __init__(self, reply: ErrorReply, key: str) -> None:
        super().__init__(f"{key}: {reply.code}: {reply.message}")
        self.reply = reply
        self.code = reply.code
        self.key = key


class RequestTimeout(TimeoutError):
    """No peer answered a request in time."""


class Bus:
    """One service's Zenoh session: typed publish/subscribe/query, liveliness, rejects counted."""

    def __init__(
        self,
        options: ZenohOptions | zenoh.Config,
        study: str,
        role: str,
        name: str,
    ) -> None:
        conf = options if isinstance(options, zenoh.Config) else zenoh_config(options)
        self.keys = Keys(study)
        self.role = role
        self.name = name
        self.session = zenoh.open(conf)
        self.rejected: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._publishers: dict[tuple[str, bool], zenoh.Publisher] = {}
        self._entities: list[Any] = []
        self._token = self.session.liveliness().declare_token(self.keys.alive(role, name))
        self._closed = threading.Event()
        self._resend: _Resender | None = None
        if _mode(conf) == "client":
            self._resend = _Resender(self)
            self._resend.start()

    # -- lifecycle --------------------------------------------------------------------------
    def close(self) -> None:
        """Undeclare everything and close the session (publications sent so far are flushed);
        a second call does nothing."""
        if self._closed.is_set():
            return
        self._closed.set()
        if self._resend is not None:
            self._resend.join()
        with contextlib.suppress(zenoh.ZError):
            self._token.undeclare()
        self.session.close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    # -- rejects ----------------------------------------------------------------------------
    def reject(self, key: str, reason: str, message_id: str | None = None) -> None:
        """Count, log and report a payload this service could not use (`message_id`: the id
        of the message refused, where it had one)."""
        with self._lock:
            self.rejected[key] += 1
            total = sum(self.rejected.values())
        if total <= LOG_FIRST_REJECTS or total % 100 == 0:
            log.warning("rejected payload on %s: %s (%d rejected so far)", key, reason, total)
        report = RejectedPayload(
            service=f"{self.role}/{self.name}",
            key=key,
            reason=reason[:500],
            rejected_total=total,
            message_id=message_id,
        )
        try:
            self.publish(self.keys.errors(self.name), report)
        except zenoh.ZError:
            log.debug("could not publish the reject report", exc_info=True)

    # -- publish / subscribe ----------------------------------------------------------------
    def _publisher(self, key: str, must_arrive: bool) -> zenoh.Publisher:
        with self._lock:
            pub = self._publishers.get((key, must_arrive))
            if pub is None:
                congestion = (
                    zenoh.CongestionControl.BLOCK if must_arrive else zenoh.CongestionControl.DROP
                )
                pub = self.session.declare_publisher(
                    key, congestion_control=congestion, reliability=zenoh.Reliability.RELIABLE
                )
                self._publishers[(key, must_arrive)] = pub
            return pub

    def publish(self, key: str, message: Message) -> None:
        """Publish `message` on `key`; BLOCK congestion control when the message must arrive.
        A client keeps what it may have to send again should its router be lost."""
        self.publish_encoded(key, encode(message), type(message))

    def publish_encoded(self, key: str, payload: bytes, kind: type[Message]) -> None:
        """Publish a message of type `kind` already encoded as `payload` (to send it again)."""
        self._publisher(key, kind.must_arrive).put(payload)
        if self._resend is not None and kind.resend_after_reconnect:
            self._resend.retain(key, kind.must_arrive, payload)

    def subscribe(
        self, key: str, cls: type[M], handler: Callable[[M, str], None]
    ) -> zenoh.Subscriber[None]:
        """Call `handler(message, key)` for every valid `cls` published on `key` (on a Zenoh
        thread); invalid payloads are rejected and dropped."""

        def on_sample(sample: zenoh.Sample) -> None:
            where = str(sample.key_expr)
            if sample.kind != zenoh.SampleKind.PUT:
                return
            try:
                message = decode(sample.payload.to_bytes(), cls)
            except DecodeError as exc:
                self.reject(where, str(exc))
                return
            try:
                handler(message, where)
            except Exception:
                log.exception("handler for %s failed on %s", cls.__name__, where)

        sub = self.session.declare_subscriber(key, on_sample)
        self._entities.append(sub)
        return sub

    def subscribe_any(
        self, key: str, handler: Callable[[Message, str], None]
    ) -> zenoh.Subscriber[None]:
        """Like `subscribe`, for messages of any type (decoded by their type tag)."""

        def on_sample(sample: zenoh.Sample) -> None:
            where = str(sample.key_expr)
            if sample.kind != zenoh.SampleKind.PUT:
                return
            try:
                message = decode_any(sample.payload.to_bytes())
            except DecodeError as exc:
                self.reject(where, str(exc))
                return
            try:
                handler(message, where)
            except Exception:
                log.exception("handler failed on %s", where)

        sub = self.session.declare_subscriber(key, on_sample)
        self._entities.append(sub)
        return sub

    def undeclare(self, entity: zenoh.Subscriber[None]) -> None:
        """Stop a subscription made here before the session closes."""
        with contextlib.suppress(zenoh.ZError):
            entity.undeclare()
        with contextlib.suppress(ValueError):
            self._entities.remove(entity)

    # -- queries ----------------------------------------------------------------------------
    def serve(
        self, key: str, cls: type[M], handler: Callable[[M, str], Message]
    ) -> zenoh.Queryable[None]:
        """Answer queries on `key` carrying a `cls` with `handler(request, key)`'s reply.

        A request that does not decode, or a handler that raises, gets an ErrorReply, so the
        asker learns why at once instead of waiting for a timeout.
        """

        def on_query(query: zenoh.Query) -> None:
            # `with`: the query is finished when the reply is sent, even if something (a logged
            # traceback, say) still holds it; the asker waits for that end.
            with query:
                where = str(query.key_expr)
                data = query.payload.to_bytes() if query.payload is not None else b""
                reply = encode(_answer(data, where))
                try:
                    query.reply(reply_key(key, where), reply)
                except zenoh.ZError:
                    log.warning("could not reply on %s", where, exc_info=True)

        def _answer(data: bytes, where: str) -> Message:
            try:
                request = decode(data, cls)
            except ProtocolVersionError as exc:
                self.reject(where, str(exc))
                return ErrorReply(code="version", message=str(exc))
            except DecodeError as exc:
                self.reject(where, str(exc))
                return ErrorReply(code="bad_request", message=str(exc))
            try:
                return handler(request, where)
            except Exception as exc:
                log.exception("handler for %s failed on %s", cls.__name__, where)
                return ErrorReply(code="internal", message=f"{type(exc).__name__}: {exc}")

        queryable = self.session.declare_queryable(key, on_query)
        self._entities.append(queryable)
        return queryable

    def request(self, key: str, message: Message, reply_cls: type[R], timeout: float = 5.0) -> R:
        """Send `message` as a query on `key` and return the first reply, as `reply_cls`.

        Raises RemoteError when the peer replied with an error, RequestTimeout when nobody
        answered within `timeout` seconds, DecodeError when the reply was not understood.
        """
        replies = self.session.get(key, payload=encode(message), timeout=timeout)
        return _first_reply(replies, key, reply_cls)

    def request_all(
        self, key: str, message: Message, reply_cls: type[R], timeout: float = 5.0
    ) -> list[R]:
        """Send `message` as a query to every queryable on `key` (a wildcard) and return each
        reply that is a `reply_cls`; errors and other replies are logged and left out."""
        replies = self.session.get(
            key,
            payload=encode(message),
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout,
        )
        found: list[R] = []
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                found.append(decode(reply.ok.payload.to_bytes(), reply_cls))
            except DecodeError as exc:
                log.info("left out a reply on %s: %s", key, exc)
        return found

    def requester(
        self, key: str, reply_cls: type[R], timeout: float = 5.0
    ) -> Callable[[Message], R]:
        """A function that sends requests to one fixed key (a declared querier: the fast path)."""
        querier = self.session.declare_querier(key, timeout=timeout)
        self._entities.append(querier)

        def send(message: Message) -> R:
            return _first_reply(querier.get(payload=encode(message)), key, reply_cls)

        return send

    # -- liveliness -------------------------------------------------------------------------
    def wait_alive(
        self, needed: set[str], timeout: float, between: Callable[[], None] | None = None
    ) -> set[str]:
        """Wait until every `role/name` in `needed` is up (calling `between` on each round);
        returns those still missing after `timeout` seconds (empty: all up)."""
        deadline = time.monotonic() + timeout
        while True:
            if between is not None:
                between()
            missing = needed - self.alive(timeout=0.5) if needed else set()
            if not missing or time.monotonic() > deadline:
                return missing
            time.sleep(0.1)

    def alive(self, role: str = "*", name: str = "*", timeout: float = 1.0) -> set[str]:
        """The `role/name` of every service of the study that is up now."""
        found = set()
        for reply in self.session.liveliness().get(self.keys.alive(role, name), timeout=timeout):
            if reply.ok is not None:
                parts = str(reply.ok.key_expr).split("/")
                found.add(f"{parts[-2]}/{parts[-1]}")
        return found


def reply_key(served: str, asked: str) -> str:
    """The key a queryable on `served` replies on to a query on `asked`: where the asker named a
    chunk with a wildcard that the queryable names (a robot asking every collector,
    `collector/*/receipt/ROBOT`, of the recorder's `collector/recorder/receipt/*`), the
    queryable's own chunk. Replying on the query's wildcard key instead is refused by a router
    with access control, which lets a service reply only on its own keys (`amps.security`), so
    no collector's receipt ever reached a robot through one. Keys of other shapes (`**`, other
    lengths) are replied on as asked."""
    if "*" not in asked:  # the common case (a sim step): a key of the asker's own
        return asked
    ours, theirs = served.split("/"), asked.split("/")
    if len(ours) != len(theirs) or "**" in ours or "**" in theirs:
        return asked
    return "/".join(
        mine if "*" in their and "*" not in mine else their
        for mine, their in zip(ours, theirs, strict=True)
    )


def _first_reply(replies: Any, key: str, reply_cls: type[R]) -> R:
    for reply in replies:
        if reply.ok is None:
            detail = reply.err.payload.to_bytes().decode(errors="replace") if reply.err else ""
            if detail == "Timeout":  # Zenoh's own word: a queryable that did not answer in time
                raise RequestTimeout(f"no answer in time on {key}: is its service running?")
            raise RemoteError(ErrorReply(code="internal", message=detail), key)
        data = reply.ok.payload.to_bytes()
        try:  # the expected reply first: one model to validate, not the union of all
            expected = reply_cls.__pydantic_validator__.validate_json(data)
        except ValidationError:
            pass
        else:
            # (`is` on the class: isinstance on a pydantic model runs Python code)
            if reply_cls is not ErrorReply and compatible(expected.protocol):
                return expected
        message = decode_any(data)
        if isinstance(message, ErrorReply):
            raise RemoteError(message, key)
        if not isinstance(message, reply_cls):
            raise DecodeError(f"{key}: expected {reply_cls.__name__}, got {type(message).__name__}")
        return message
    raise RequestTimeout(f"no answer on {key}: is the service that answers it running?")


def _mode(conf: zenoh.Config) -> str:
    try:
        return str(json.loads(conf.get_json("mode")))
    except (ValueError, zenoh.ZError):
        return "peer"


class _Resender(threading.Thread):
    """A client's watch on its router. Zenoh reconnects a client to a restarted router by
    itself, but drops what is published while there is none: when the router is back, the
    messages that may have been lost (`RESEND_BEFORE_ROUTER_LOSS_S`) are published again."""

    def __init__(self, bus: Bus) -> None:
        super().__init__(name=f"bus-link-{bus.name}", daemon=True)
        self.bus = bus
        self._lock = threading.Lock()
        self._retained: deque[tuple[float, str, bool, bytes]] = deque(maxlen=MAX_RETAINED)
        self._lost_at: float | None = None

    def retain(self, key: str, must_arrive: bool, payload: bytes) -> None:
        now = time.monotonic()
        with self._lock:
            self._retained.append((now, key, must_arrive, payload))
            if self._lost_at is None:
                while self._retained and self._retained[0][0] < now - RESEND_BEFORE_ROUTER_LOSS_S:
                    self._retained.popleft()

    def _routers(self) -> set[str]:
        try:
            return {str(z) for z in self.bus.session.info.routers_zid()}
        except zenoh.ZError:
            return set()

    def run(self) -> None:
        routers = self._routers()
        while not self.bus._closed.wait(LINK_CHECK_S):
            now = self._routers()
            if routers and not now:
                with self._lock:
                    self._lost_at = time.monotonic()
                log.warning("%s/%s lost its router: waiting for it", self.bus.role, self.bus.name)
            elif now and now != routers and self._lost_at is not None:
                with self._lock:
                    since = self._lost_at - RESEND_BEFORE_ROUTER_LOSS_S
                    again = [r for r in self._retained if r[0] >= since]
                    self._lost_at = None
                log.warning(
                    "%s/%s has its router again: sending %d messages again",
                    self.bus.role,
                    self.bus.name,
                    len(again),
                )
                for delay in RESEND_AFTER_S:
                    timer = threading.Timer(delay, self._send, args=(again,))
                    timer.daemon = True
                    timer.start()
            routers = now

    def _send(self, records: list[tuple[float, str, bool, bytes]]) -> None:
        if self.bus._closed.is_set():
            return
        for _, key, must_arrive, payload in records:
            try:
                self.bus._publisher(key, must_arrive).put(payload)
            except zenoh.ZError:
                log.debug("could not send %s again", key, exc_info=True)
                return
