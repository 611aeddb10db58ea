"""Zenoh plumbing: safe configuration, typed request/reply, and bad input survived."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest

from schemas.messages import EnvResetRequest, EnvStepRequest, ErrorReply, FeedbackLabel
from services.bus import RemoteError, RequestTimeout, ZenohOptions, zenoh_config
from tests.conftest import BusFactory
from tests.helpers import WAIT_S, wait_for, wait_served, wait_subscribed

pytestmark = pytest.mark.zenoh


def endpoints(options: ZenohOptions) -> tuple[object, object, object]:
    conf = zenoh_config(options)
    return (
        json.loads(conf.get_json("scouting/multicast/enabled")),
        json.loads(conf.get_json("listen/endpoints")),
        json.loads(conf.get_json("connect/endpoints")),
    )


def test_default_options_are_loopback_only_with_multicast_off() -> None:
    multicast, listen, connect = endpoints(ZenohOptions())
    assert multicast is False
    assert listen == ["tcp/127.0.0.1:0"]
    assert connect == ["tcp/127.0.0.1:7447"]


def test_listen_only_connects_nowhere() -> None:
    multicast, listen, connect = endpoints(ZenohOptions(listen=["tcp/127.0.0.1:7999"]))
    assert (multicast, listen, connect) == (False, ["tcp/127.0.0.1:7999"], [])


def test_a_config_file_cannot_turn_multicast_on(tmp_path: Path) -> None:
    path = tmp_path / "z.json5"
    path.write_text("{ scouting: { multicast: { enabled: true } } }")
    multicast, listen, _ = endpoints(ZenohOptions(config=path))
    assert multicast is False
    assert listen == ["tcp/127.0.0.1:0"], "a file naming no endpoints must not listen everywhere"


def test_missing_config_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="not found"):
        zenoh_config(ZenohOptions(config=tmp_path / "missing.json5"))


def test_request_reply_and_errors(make_bus: BusFactory) -> None:
    server, client = make_bus("sim", "s"), make_bus("learner", "c")

    def handle(req: EnvStepRequest, key: str) -> ErrorReply:
        if req.action < 0:
            raise ValueError("negative")
        return ErrorReply(code="invalid_action", message=f"{key}: {req.action}")

    server.serve("amps/t/sim/*/step", EnvStepRequest, handle)
    wait_served(client, "amps/t/sim/r0/step")
    with pytest.raises(RemoteError) as info:
        client.request("amps/t/sim/r0/step", EnvStepRequest(robot="r0", action=4), ErrorReply)
    assert info.value.code == "invalid_action"
    with pytest.raises(RemoteError, match="internal"):
        client.request("amps/t/sim/r0/step", EnvStepRequest(robot="r0", action=-1), ErrorReply)
    with pytest.raises(RemoteError, match="bad_request"):
        client.request("amps/t/sim/r0/step", EnvResetRequest(robot="r0"), ErrorReply)
    with pytest.raises(RequestTimeout, match="no answer"):
        client.request("amps/t/nobody", EnvResetRequest(robot="r0"), ErrorReply, timeout=0.3)


def test_garbage_is_counted_and_dropped(make_bus: BusFactory) -> None:
    listener, sender = make_bus("teacher", "l"), make_bus("robot", "s")
    got: list[FeedbackLabel] = []
    listener.subscribe("amps/t/teacher/*/label/*", FeedbackLabel, lambda m, _k: got.append(m))
    key = "amps/t/teacher/x/label/r0"
    wait_subscribed(sender, key)
    for payload in [b"", b"junk", b"{}", b'{"protocol":"9.0"}', b"[]"]:
        sender.session.put(key, payload)
    good = FeedbackLabel(robot="r0", teacher="x", state=0, action=0, label=1)
    sender.publish(key, good)
    wait_for(lambda: got and listener.rejected_total >= 5)
    assert got == [good]
    assert listener.rejected[key] == 5


def test_liveliness_shows_who_is_up(make_bus: BusFactory) -> None:
    watcher = make_bus("launcher", "w")
    other = make_bus("sim", "sim")
    assert not watcher.wait_alive({"launcher/w", "sim/sim"}, WAIT_S)
    other.close()
    wait_for(lambda: "sim/sim" not in watcher.alive(timeout=0.5), every=0.05)
    assert "sim/sim" not in watcher.alive()


def test_handler_errors_do_not_kill_the_subscriber(make_bus: BusFactory) -> None:
    listener, sender = make_bus("a", "a"), make_bus("b", "b")
    seen = threading.Event()
    calls = []

    def handler(msg: FeedbackLabel, _key: str) -> None:
        calls.append(msg)
        if len(calls) == 1:
            raise RuntimeError("boom")
        seen.set()

    listener.subscribe("amps/t/x", FeedbackLabel, handler)
    wait_subscribed(sender, "amps/t/x")
    for _ in range(2):
        sender.publish(
            "amps/t/x", FeedbackLabel(robot="r", teacher="t", state=0, action=0, label=1)
        )
    assert seen.wait(WAIT_S)
