"""Endpoints for tests, without the race of a port found free and then taken by another program
before the test listens on it.

Tests that need no TCP meet on a unix socket in a folder of their own (`unix_endpoint`). Tests
that need TCP (TLS, hosts) take a port held for them (`held_port`, from `services.bus.config`,
which the benchmarks use too): bound with SO_REUSEADDR and
not listening, so that no other program is given it (neither a bind to port 0 nor an outgoing
connection), while a Zenoh listener, which binds with SO_REUSEADDR too, may listen on it (a
study's router restarted mid-test too). Should a listener still fail to bind, `on_tcp_port`
tries it again on another port; `amps_listening` does so for `amps run --listen`.
"""

from __future__ import annotations

import contextlib
import subprocess
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

import zenoh

from services.bus.config import held_port
from tests.helpers import WAIT_S, running_amps, wait_until

ADDRESS = "127.0.0.1"
BIND_TRIES = 3
"""Ports a listener is given in turn before the test fails."""
UNIX_PATH_MAX = 100
"""A unix socket's path must fit in 108 bytes (sun_path); a little less, to be safe."""
BIND_FAILURES = (
    "address already in use",
    "port is in use",
    "cannot listen on",
    "can not create a new tcp listener",
    "can not create a new tls listener",
)
"""How a listener that could not bind its port says so (Zenoh's errors, `amps run`'s)."""

T = TypeVar("T")


class PortTaken(Exception):
    """A listener could not bind its port."""


def bind_failed(text: str) -> bool:
    """Whether `text` (an error, a program's output) says a listener could not bind."""
    lowered = text.lower()
    return any(failure in lowered for failure in BIND_FAILURES)


@contextlib.contextmanager
def unix_endpoint(folder: Path) -> Iterator[str]:
    """A Zenoh unix-socket endpoint in `folder`, or in a short folder of its own (removed at
    the end) when `folder` is too deep for a socket's path."""
    with contextlib.ExitStack() as stack:
        if len(str(folder / "zenoh.sock")) > UNIX_PATH_MAX:
            folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="amps-")))
        yield f"unixsock-stream/{folder / 'zenoh.sock'}"


def on_tcp_port(hold: contextlib.ExitStack, attempt: Callable[[int], T], host: str = ADDRESS) -> T:
    """`attempt(port)` on a port held until `hold` closes; when it raises PortTaken, or a Zenoh
    error saying its listener could not bind, again on another port (BIND_TRIES in all)."""
    for tries_left in reversed(range(BIND_TRIES)):
        port = hold.enter_context(held_port(host))
        try:
            return attempt(port)
        except (PortTaken, zenoh.ZError) as exc:
            if tries_left == 0 or not (isinstance(exc, PortTaken) or bind_failed(str(exc))):
                raise
    raise AssertionError("unreachable")


def amps_listening(
    hold: contextlib.ExitStack, args: Callable[[str], list[str]], ready: Callable[[], object]
) -> tuple[subprocess.Popen[str], str]:
    """`amps args(endpoint)` in the background on a loopback TCP endpoint held for it (killed
    by its pid when `hold` closes), once `ready()`; on another port if it could not listen."""

    def start(port: int) -> tuple[subprocess.Popen[str], str]:
        endpoint = f"tcp/{ADDRESS}:{port}"
        proc = hold.enter_context(running_amps(*args(endpoint)))
        wait_until(lambda: proc.poll() is not None or ready(), f"amps on {endpoint}")
        if proc.poll() is not None and not ready():
            out = proc.communicate(timeout=WAIT_S)[0]
            if bind_failed(out):
                raise PortTaken(out)
            raise AssertionError(f"amps exited ({proc.returncode}) on {endpoint}:\n{out}")
        return proc, endpoint

    return on_tcp_port(hold, start)
