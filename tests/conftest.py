"""Shared fixtures: Zenoh sessions on a test's own endpoint (multicast off), always closed."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from services.bus import Bus, ZenohOptions
from services.sim.service import Simulator, serve
from tests.endpoints import held_port, unix_endpoint

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """A test that needs the one-node SLURM cluster (the `cluster` fixture of
    tests/test_slurm.py) is marked `slurm`: outside the default suite, run by `make test-slurm`
    (which CI runs after `make test`)."""
    for item in items:
        if "cluster" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.slurm)


@pytest.fixture
def endpoint(tmp_path: Path) -> Iterator[str]:
    """A Zenoh endpoint of this test's own: a unix socket in its folder."""
    with unix_endpoint(tmp_path) as found:
        yield found


@pytest.fixture
def tcp_port() -> Iterator[int]:
    """A loopback TCP port for this test's listener, that no other program is given meanwhile."""
    with held_port() as port:
        yield port


BusFactory = Callable[..., Bus]


@pytest.fixture
def make_bus(endpoint: str) -> Iterator[BusFactory]:
    """Open Bus sessions on one loopback network: the first listens, later ones connect."""
    opened: list[Bus] = []

    def factory(role: str = "test", name: str = "test", study: str = "t") -> Bus:
        options = ZenohOptions(connect=[endpoint]) if opened else ZenohOptions(listen=[endpoint])
        bus = Bus(options, study, role, name)
        opened.append(bus)
        return bus

    yield factory
    for bus in reversed(opened):
        with contextlib.suppress(Exception):
            bus.close()


@pytest.fixture
def sim_service(make_bus: BusFactory) -> Iterator[tuple[Bus, Simulator]]:
    """A simulator serving on the test network (its environments closed at the end)."""
    bus = make_bus("sim", "sim")
    simulator = serve(bus)
    yield bus, simulator
    simulator.close()
