"""The far side of bench_bus: a sim service and a bare echo queryable in one process."""

from __future__ import annotations

import contextlib
import sys
import threading

import zenoh

from schemas.messages import EnvStepReply, EnvStepRequest
from services.bus import Bus, ZenohOptions
from services.sim.service import serve

ECHO_KEY = "amps/bench/echo"
NULL_STEP_KEY = "amps/bench/null/{robot}/step"
"""Our protocol path (codec, validation, Bus.serve) with no environment behind it."""


def main() -> None:
    endpoint = sys.argv[1]
    with Bus(ZenohOptions(connect=[endpoint]), "bench", "sim", "sim") as bus:
        serve(bus)
        reply = b"x" * 200

        def echo(query: zenoh.Query) -> None:
            query.reply(query.key_expr, reply)

        bus.session.declare_queryable(ECHO_KEY, echo)

        def null_step(request: EnvStepRequest, _key: str) -> EnvStepReply:
            return EnvStepReply(
                robot=request.robot, state=36, reward=-1.0, terminated=False, truncated=False
            )

        bus.serve(NULL_STEP_KEY.format(robot="*"), EnvStepRequest, null_step)
        print("ready", flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            threading.Event().wait()


if __name__ == "__main__":
    main()
