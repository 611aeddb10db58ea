"""The far side of bench_bus: a sim service and a bare echo queryable in one process."""

from __future__ import annotations

import contextlib
import sys
import threading

import zenoh

from services.bus import Bus, ZenohOptions
from services.sim.service import serve

ECHO_KEY = "amps/bench/echo"


def main() -> None:
    endpoint = sys.argv[1]
    with Bus(ZenohOptions(connect=[endpoint]), "bench", "sim", "sim") as bus:
        serve(bus)
        reply = b"x" * 200

        def echo(query: zenoh.Query) -> None:
            query.reply(query.key_expr, reply)

        bus.session.declare_queryable(ECHO_KEY, echo)
        print("ready", flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            threading.Event().wait()


if __name__ == "__main__":
    main()
