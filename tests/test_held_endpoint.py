"""`services.bus.config.held_tcp_endpoint`, what the benchmarks listen on: the port is no one
else's from before the session listens on it until it does, and the session's after."""

from __future__ import annotations

import socket

import pytest

from services.bus import Bus, ZenohOptions, held_tcp_endpoint
from tests.helpers import wait_until

pytestmark = pytest.mark.zenoh


def port_of(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


def test_a_held_endpoint_is_no_one_elses_before_and_after_the_session_listens() -> None:
    with held_tcp_endpoint() as endpoint:
        with socket.socket() as other, pytest.raises(OSError):
            other.bind(("127.0.0.1", port_of(endpoint)))
        listening = Bus(ZenohOptions(listen=[endpoint]), "t", "test", "a")
    try:  # the hold is gone: the listener has the port
        with socket.socket() as other, pytest.raises(OSError):
            other.bind(("127.0.0.1", port_of(endpoint)))
        connected = Bus(ZenohOptions(connect=[endpoint]), "t", "test", "b")
        try:
            wait_until(lambda: "test/b" in listening.alive(timeout=0.3), "the connected session")
        finally:
            connected.close()
    finally:
        listening.close()
