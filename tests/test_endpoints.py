"""The tests' own endpoints (tests/endpoints.py): a held port is no one else's and Zenoh listens
on it; a port taken anyway is replaced (also for `amps run --listen`); sessions meet on a unix
socket, even from a deep folder."""

from __future__ import annotations

import contextlib
import signal
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from amps.launcher import TEACHER_CONFIG
from services.bus import Bus, ZenohOptions
from tests import endpoints
from tests.endpoints import BIND_TRIES, amps_listening, held_port, on_tcp_port, unix_endpoint
from tests.helpers import WAIT_S, own_study_id, processes_with, wait_until

pytestmark = pytest.mark.zenoh


@contextlib.contextmanager
def buses(endpoint: str) -> Iterator[tuple[Bus, Bus]]:
    """A session listening on `endpoint` and one connected to it, both closed at the end."""
    with contextlib.ExitStack() as stack:
        listening = Bus(ZenohOptions(listen=[endpoint]), "t", "test", "a")
        stack.callback(listening.close)
        connected = Bus(ZenohOptions(connect=[endpoint]), "t", "test", "b")
        stack.callback(connected.close)
        yield listening, connected


def meet(endpoint: str) -> None:
    with buses(endpoint) as (listening, _connected):
        wait_until(lambda: "test/b" in listening.alive(timeout=0.3), "the connected session")


def test_a_held_port_is_no_one_elses_and_zenoh_listens_on_it() -> None:
    with held_port() as port:
        with socket.socket() as other, pytest.raises(OSError):
            other.bind(("127.0.0.1", port))
        meet(f"tcp/127.0.0.1:{port}")


def test_a_port_taken_anyway_is_replaced(monkeypatch: pytest.MonkeyPatch) -> None:
    tried: list[int] = []

    def listen(port: int) -> int:
        tried.append(port)
        meet(f"tcp/127.0.0.1:{port}")
        return port

    with first_port_taken(monkeypatch) as taken, contextlib.ExitStack() as hold:
        port = on_tcp_port(hold, listen)
    assert tried[0] == taken and port == tried[-1] != taken and len(tried) == 2


@contextlib.contextmanager
def first_port_taken(monkeypatch: pytest.MonkeyPatch) -> Iterator[int]:
    """The first port `held_port` gives is one another program listens on; the next are held."""
    with socket.socket() as other:
        other.bind(("127.0.0.1", 0))
        other.listen()
        taken = int(other.getsockname()[1])
        real = endpoints.held_port
        given = iter([taken])

        @contextlib.contextmanager
        def first_taken(host: str = "127.0.0.1") -> Iterator[int]:
            port = next(given, None)
            if port is not None:
                yield port
            else:
                with real(host) as port:
                    yield port

        monkeypatch.setattr(endpoints, "held_port", first_taken)
        yield taken


@pytest.fixture
def study_id() -> Iterator[str]:
    yield from own_study_id("endpoints")


@pytest.mark.e2e
def test_amps_run_listen_moves_off_a_taken_port(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, study_id: str
) -> None:
    """`amps run --listen` on a port in use fails before anything starts: another port."""
    study = tmp_path / "study.toml"
    study.write_text(
        f'[study]\nid = "{study_id}"\nepisodes = 1\n[teacher]\nkind = "external"\n'
        'name = "outside"\n[[robots]]\ncondition = "policy_shaping"\n',
        encoding="utf-8",
    )
    runs = tmp_path / "runs"
    args = ["run", str(study), "--runs", str(runs), "--no-progress", "--listen"]

    def waiting_for_the_teacher() -> list[Path]:
        return list(runs.glob(f"{study_id}/*/{TEACHER_CONFIG}"))

    with first_port_taken(monkeypatch) as taken, contextlib.ExitStack() as hold:
        proc, endpoint = amps_listening(hold, lambda at: [*args, at], waiting_for_the_teacher)
        assert endpoint != f"tcp/127.0.0.1:{taken}"
        # Ctrl-C once the study's services run (the sim and the recorder: it waits for the
        # teacher); one in the launcher's first moments is the next session's to test
        wait_until(lambda: len(processes_with(study_id)) >= 2, "the study's services")
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=WAIT_S)
    assert proc.returncode == 130, out
    assert f"listens on {endpoint}" in out
    # a service started as the signal came may still be on its way out
    wait_until(lambda: not processes_with(study_id), "no process of the study left")


def test_a_listener_that_never_binds_fails_after_the_tries() -> None:
    tried: list[int] = []

    def refused(port: int) -> None:
        tried.append(port)
        raise endpoints.PortTaken(f"port {port}")

    with contextlib.ExitStack() as hold, pytest.raises(endpoints.PortTaken):
        on_tcp_port(hold, refused)
    assert len(set(tried)) == BIND_TRIES


def test_sessions_meet_on_a_unix_socket_even_from_a_deep_folder(tmp_path: Path) -> None:
    deep = tmp_path / ("d" * 60) / ("e" * 60)
    deep.mkdir(parents=True)
    for folder in (tmp_path, deep):
        with unix_endpoint(folder) as endpoint:
            assert endpoint.startswith("unixsock-stream/")
            assert len(endpoint.split("/", 1)[1]) <= endpoints.UNIX_PATH_MAX
            meet(endpoint)
