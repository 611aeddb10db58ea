"""Shared fixtures: loopback Zenoh sessions (multicast off) that are always closed."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator

import pytest

from services.bus import Bus, ZenohOptions, free_tcp_endpoint
from services.sim.service import Simulator, serve

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture
def endpoint() -> str:
    """A free loopback TCP endpoint."""
    return free_tcp_endpoint()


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
