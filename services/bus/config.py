"""The same Zenoh flags for every service, turned into a safe `zenoh.Config`.

Safe means: multicast scouting is always off, and the session listens only where it is told,
by default on an ephemeral port of 127.0.0.1. A configuration file may add to that (TLS, access
control, a router's endpoints), but cannot turn multicast scouting back on.

Zenoh's shared memory is off too. On by default, it copies every message over 3 KB (a receipt,
a feature table, predictions) into a 16 MiB pool of the sender's, which each process that
receives from it maps: in the 32-robot soak the router and the recorder each came to map one
pool per robot, over 500 MiB of RSS apiece (docs/deploy.md, section 9), for messages a socket
carries in microseconds.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import socket
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import zenoh

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where a service connects when neither --connect nor --listen is given."""

LOOPBACK_LISTEN = "tcp/127.0.0.1:0"
"""What a peer listens on by default: an ephemeral loopback port (other peers reach it there)."""

Mode = Literal["peer", "client", "router"]


@dataclass
class ZenohOptions:
    """The Zenoh flags every service takes."""

    mode: Mode = "peer"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    config: Path | None = None
    lease_ms: int | None = None

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ZenohOptions:
        return cls(
            mode=args.mode,
            connect=list(args.connect or []),
            listen=list(args.listen or []),
            config=args.config,
            lease_ms=getattr(args, "lease_ms", None),
        )


def add_spec_arguments(parser: argparse.ArgumentParser, what: str) -> argparse._ArgumentGroup:
    """A service's ``--spec FILE``: its part of the study (`what`, e.g. "the simulator's
    SimRun") as `amps run` writes it; returns the group for the settings flags it stands for."""
    parser.add_argument(
        "--spec",
        type=Path,
        metavar="FILE",
        help=f"{what} as a JSON file (what `amps run` writes), instead of the settings below",
    )
    return parser.add_argument_group("settings (without --spec)")


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add --mode, --connect, --listen and --config, the flags of every service."""
    group = parser.add_argument_group("Zenoh")
    group.add_argument(
        "--mode",
        choices=["peer", "client", "router"],
        default="peer",
        help="Zenoh session mode (default: peer)",
    )
    group.add_argument(
        "-e",
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to connect to, repeatable (default: {DEFAULT_ENDPOINT} "
        "when no --listen is given)",
    )
    group.add_argument(
        "-l",
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to listen on, repeatable (default: {LOOPBACK_LISTEN} for peers)",
    )
    group.add_argument(
        "--lease-ms",
        type=int,
        metavar="MS",
        help="Zenoh link lease: peers notice a frozen process (and its liveliness token goes) "
        "after about this long (Zenoh's default is 10000)",
    )
    group.add_argument(
        "-c",
        "--config",
        type=Path,
        metavar="FILE",
        help="Zenoh JSON5 configuration file (multicast scouting stays off)",
    )


def _set(conf: zenoh.Config, key: str, value: object) -> None:
    conf.insert_json5(key, json.dumps(value))


CLIENT_CONNECT_TIMEOUT_MS = 30_000
"""How long a client waits for its router when it starts."""
CLIENT_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
"""How often a client tries its router again (Zenoh's default backs off to 4 s)."""


def zenoh_config(options: ZenohOptions) -> zenoh.Config:
    """A Zenoh configuration from the flags, with multicast scouting off and explicit endpoints.

    A configuration file keeps the endpoints it names; where it names none (Zenoh's default is
    every interface), the session listens on loopback only.
    """
    if options.config is not None:
        if not options.config.is_file():
            raise FileNotFoundError(f"Zenoh configuration file not found: {options.config}")
        conf = zenoh.Config.from_file(str(options.config))
    else:
        conf = zenoh.Config()
    _set(conf, "mode", options.mode)
    _set(conf, "scouting/multicast/enabled", False)
    _set(conf, "transport/shared_memory/enabled", False)
    if options.connect:
        _set(conf, "connect/endpoints", options.connect)
    elif options.config is None:
        _set(conf, "connect/endpoints", [] if options.listen else [DEFAULT_ENDPOINT])
    if options.listen:
        _set(conf, "listen/endpoints", options.listen)
    elif options.config is None or not isinstance(
        json.loads(conf.get_json("listen/endpoints")), list
    ):
        _set(conf, "listen/endpoints", _default_listen(options.mode))
    if options.lease_ms is not None:
        _set(conf, "transport/link/tx/lease", options.lease_ms)
    if json.loads(conf.get_json("mode")) == "client":
        # Zenoh's client gives up at once when its router is not up yet; ours waits for it, and
        # comes back within about a second of a restarted router.
        if json.loads(conf.get_json("connect/timeout_ms")) is None:
            _set(conf, "connect/timeout_ms", CLIENT_CONNECT_TIMEOUT_MS)
        if json.loads(conf.get_json("connect/retry")) is None:
            _set(conf, "connect/retry", CLIENT_RETRY)
    return conf


def _default_listen(mode: Mode) -> list[str]:
    if mode == "client":
        return []
    if mode == "router":
        return [DEFAULT_ENDPOINT]
    return [LOOPBACK_LISTEN]


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """A Zenoh TCP endpoint on a port of `host` that is free right now (another program may
    take it before it is listened on: where the caller can, `held_tcp_endpoint`)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        port = sock.getsockname()[1]
    return f"tcp/{host}:{port}"


def hold_port(host: str = "127.0.0.1") -> socket.socket:
    """A socket holding a TCP port of `host` (an IPv4 address) until it is closed: bound with
    SO_REUSEADDR and not listening, so that no other program is given the port (neither a
    bind to port 0 nor an outgoing connection), while a listener that binds with SO_REUSEADDR
    too (Zenoh's, a router's) may listen on it."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, 0))
    except OSError:
        sock.close()
        raise
    return sock


@contextlib.contextmanager
def held_port(host: str = "127.0.0.1") -> Iterator[int]:
    """A TCP port of `host` that no other program is given while the block runs
    (`hold_port`)."""
    with hold_port(host) as sock:
        yield int(sock.getsockname()[1])


@contextlib.contextmanager
def held_tcp_endpoint(host: str = "127.0.0.1") -> Iterator[str]:
    """A Zenoh TCP endpoint on a port of `host` held while the block runs: open the session
    that listens on it inside the block (once it listens, the port is its own)."""
    with held_port(host) as port:
        yield f"tcp/{host}:{port}"
