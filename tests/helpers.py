"""Helpers for tests that run `amps` as a user does, and find the processes it started."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from schemas.keys import SimOp
    from services.bus import Bus

ROOT = Path(__file__).resolve().parents[1]

WAIT_S = 60.0
"""How long a test waits for something that must happen before it fails: generous, for a
loaded machine; every wait returns as soon as its condition holds."""


def wait_for(
    condition: Callable[..., object], timeout: float = WAIT_S, every: float = 0.02
) -> bool:
    """Wait until `condition()` is true, for at most `timeout` seconds (and so many rounds);
    whether it is. The test asserts what it needs after."""
    deadline = time.monotonic() + timeout
    for _ in range(int(timeout / every) + 2):  # bounded in count as well as in time
        if condition():
            return True
        if time.monotonic() > deadline:
            break
        time.sleep(every)
    return bool(condition())


def wait_until(
    condition: Callable[..., object], what: str, timeout: float = WAIT_S, every: float = 0.02
) -> None:
    """Wait until `condition()` is true; AssertionError naming `what` after `timeout` s."""
    if not wait_for(condition, timeout, every):
        raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def matching(entity: Any) -> bool:
    """Whether a Zenoh publisher or querier has something matching its key now (the stubs
    call `matching_status` a bool: it is a MatchingStatus)."""
    return bool(entity.matching_status.matching)


def wait_subscribed(bus: Bus, key: str, timeout: float = WAIT_S) -> None:
    """Wait until `bus`'s session knows a subscriber to `key` (Zenoh's matching status): from
    then on, what it publishes on `key` is routed to it. A subscriber of `bus` itself counts
    too: ask from the session that publishes, with the subscriber on another."""
    publisher = bus.session.declare_publisher(key)
    try:
        wait_until(lambda: matching(publisher), f"a subscriber to {key}", timeout)
    finally:
        publisher.undeclare()


def wait_served(bus: Bus, key: str, timeout: float = WAIT_S) -> None:
    """Wait until `bus`'s session knows a queryable that answers `key` (matching status): from
    then on, its requests on `key` are routed to it (its own queryables count too)."""
    querier = bus.session.declare_querier(key)
    try:
        wait_until(lambda: matching(querier), f"a queryable of {key}", timeout)
    finally:
        querier.undeclare()


SIM_OPS: tuple[SimOp, ...] = ("describe", "reset", "step", "render", "model")
"""What the sim answers, each on `Keys.sim(robot, op)`."""


def wait_sim(bus: Bus, robot: str = "r0", timeout: float = WAIT_S) -> None:
    """Wait until `bus` can reach the sim's queryables of every op for `robot`."""
    for op in SIM_OPS:
        wait_served(bus, bus.keys.sim(robot, op), timeout)


def amps(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """Run `amps ARGS` from the project's folder and capture what it prints."""
    return subprocess.run(
        [sys.executable, "-m", "amps.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def cmdline(pid: int) -> bytes:
    """A process's command line, its arguments separated by NUL ('' once it is gone)."""
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes()
    except OSError:
        return b""


def processes_with(marker: str) -> list[int]:
    """Pids of processes whose command line mentions `marker` (a test's unique study id)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        if marker.encode() in cmdline(int(entry.name)):
            pids.append(int(entry.name))
    return pids


def own_study_id(prefix: str) -> Iterator[str]:
    """A fresh study id for one test (for a fixture to `yield from`); when the test ends, every
    process still carrying it, and so started by this test, is killed by its pid."""
    sid = f"{prefix}-{uuid.uuid4().hex[:8]}"
    yield sid
    for pid in processes_with(sid):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


@contextlib.contextmanager
def running_example(script: Path, args: list[str], out: Path) -> Iterator[subprocess.Popen[bytes]]:
    """An example program of examples/ run with `args` in `out`'s folder (nothing of the
    project on its path: zenoh and the standard library only), its output in `out`; killed by
    its pid if it still runs when the block ends, also when the test fails."""
    with out.open("wb") as log:
        proc = subprocess.Popen(
            [sys.executable, str(script), *args],
            cwd=out.parent,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        try:
            yield proc
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


@contextlib.contextmanager
def ctrl_c_reaches_children() -> Iterator[None]:
    """Children started in the block take Ctrl-C (SIGINT) even when the tests run in the
    background of a shell, which starts them with SIGINT ignored: a child would inherit that."""
    ignored = signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    if ignored:
        signal.signal(signal.SIGINT, signal.SIG_DFL)
    try:
        yield
    finally:
        if ignored:
            signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextlib.contextmanager
def running_amps(*args: str, env: dict[str, str] | None = None) -> Iterator[subprocess.Popen[str]]:
    """`amps ARGS` started in the background (stdout and stderr together, as text; `env` its
    environment when given); killed, by its pid, if it is still running when the block ends —
    also when the test fails. Ctrl-C reaches it (`ctrl_c_reaches_children`)."""
    with ctrl_c_reaches_children():
        proc = subprocess.Popen(
            [sys.executable, "-m", "amps.cli", *args],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
        )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


class Teacher:
    """`amps ARGS` on a terminal of its own (a pty), with a person at it who approves whatever
    the console shows, thirty times a second; what it draws is kept in `screen`."""

    def __init__(self, *args: str, env: dict[str, str] | None = None) -> None:
        import fcntl
        import pty
        import struct
        import termios
        import threading

        self.master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
        console = {"AMPS_CONSOLE_AUTO_NEXT": "true", "AMPS_CONSOLE_DISTRACTOR": "false"}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "amps.cli", *args],
            cwd=ROOT,
            stdin=slave,
            stdout=slave,
            stderr=slave,
            env={**os.environ, **console, **(env or {})},
            start_new_session=True,
        )
        os.close(slave)
        self.screen = bytearray()
        self._done = threading.Event()
        self._threads = [
            threading.Thread(target=f, daemon=True) for f in (self._read, self._approve)
        ]
        for t in self._threads:
            t.start()

    def _read(self) -> None:
        while True:
            try:
                chunk = os.read(self.master, 65536)
            except OSError:
                return
            if not chunk:
                return
            self.screen.extend(chunk)

    def _approve(self) -> None:
        while not self._done.wait(1 / 30):
            with contextlib.suppress(OSError):
                os.write(self.master, b"a")

    def text(self, last: int = 3000) -> str:
        return bytes(self.screen[-last:]).decode(errors="replace")

    def close(self) -> None:
        """Stop pressing keys; kill `amps` by its pid if it still runs; close the terminal."""
        self._done.set()
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        with contextlib.suppress(OSError):
            os.close(self.master)


@contextlib.contextmanager
def teaching(*args: str) -> Iterator[Teacher]:
    """A Teacher at `amps ARGS`, always closed when the block ends (also when a test fails)."""
    teacher = Teacher(*args)
    try:
        yield teacher
    finally:
        teacher.close()


BASE_STUDY = """
[study]
id = "base"
episodes = {episodes}

[env]
id = "amps/CautiousGrid-v0"

[teacher]
policy = "cautious"

[[robots]]
condition = "q_learning"
"""


def write_sweep(tmp_path: Path, body: str, episodes: int = 4) -> Path:
    """A sweep file `body` next to a base study of the cautious grid (`base.toml`, Q-learning)."""
    (tmp_path / "base.toml").write_text(BASE_STUDY.format(episodes=episodes), encoding="utf-8")
    path = tmp_path / "sweep.toml"
    path.write_text(body, encoding="utf-8")
    return path


def amps_unchecked(folder: Path) -> list[str]:
    """The command line of an `amps` that skips the environment check `amps sweep` makes of
    every point before any starts (written to `folder`): a point with an environment the sim
    cannot serve then fails as it runs, in its own `amps run`, as a point can fail."""
    script = folder / "amps_unchecked.py"
    script.write_text(
        "import sys\n\nimport amps.sweep\nfrom amps.cli import main\n\n"
        'if __name__ == "__main__":\n'
        "    amps.sweep.check_environments = lambda sweep: None\n"
        "    sys.exit(main(sys.argv[1:]))\n",
        encoding="utf-8",
    )
    return [sys.executable, str(script)]
