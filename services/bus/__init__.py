"""Zenoh plumbing shared by every service: flags, configuration, and a typed session wrapper.

This is a library, not a service: it imports `schemas` and Zenoh, and no service.
"""

from services.bus.bus import Bus, RemoteError, RequestTimeout
from services.bus.config import (
    DEFAULT_ENDPOINT,
    ZenohOptions,
    add_spec_arguments,
    add_zenoh_arguments,
    free_tcp_endpoint,
    held_port,
    held_tcp_endpoint,
    hold_port,
    zenoh_config,
)

__all__ = [
    "DEFAULT_ENDPOINT",
    "Bus",
    "RemoteError",
    "RequestTimeout",
    "ZenohOptions",
    "add_spec_arguments",
    "add_zenoh_arguments",
    "free_tcp_endpoint",
    "held_port",
    "held_tcp_endpoint",
    "hold_port",
    "zenoh_config",
]
