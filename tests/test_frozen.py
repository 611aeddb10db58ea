"""A frozen process (SIGSTOP) is noticed within about a second through Zenoh's lease."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from tests.conftest import BusFactory
from tests.helpers import ROOT

pytestmark = [pytest.mark.zenoh, pytest.mark.e2e]


def test_a_frozen_sim_loses_its_liveliness_within_two_seconds(
    make_bus: BusFactory, endpoint: str
) -> None:
    watcher = make_bus("launcher", "watcher")
    argv = ["services.sim", "--study", "t", "--connect", endpoint, "--lease-ms", "1000"]
    sim = subprocess.Popen([sys.executable, "-m", *argv], cwd=ROOT)
    try:
        deadline = time.monotonic() + 30
        while "sim/sim" not in watcher.alive(timeout=0.3) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert "sim/sim" in watcher.alive(), "the sim never came up"
        os.kill(sim.pid, signal.SIGSTOP)
        frozen_at = time.monotonic()
        while "sim/sim" in watcher.alive(timeout=0.3) and time.monotonic() - frozen_at < 10:
            time.sleep(0.05)
        noticed_after = time.monotonic() - frozen_at
        assert "sim/sim" not in watcher.alive(timeout=0.3)
        assert noticed_after < 2.5, f"noticed only after {noticed_after:.1f} s"
        print(f"frozen sim noticed after {noticed_after:.2f} s")
        os.kill(sim.pid, signal.SIGCONT)
    finally:
        os.kill(sim.pid, signal.SIGCONT)
        sim.terminate()
        try:
            sim.wait(10)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait()
