"""Sim step round trip over Zenoh next to a bare Zenoh query between the same two processes.

    .venv/bin/python -m bench.bench_bus [--n 3000]

Three round trips, interleaved in blocks of 100 so that the machine's load hits them alike:

- bare: a Zenoh query with a 200-byte payload each way (about a step request's and reply's size);
- protocol: an EnvStepRequest and its EnvStepReply through the project's whole messaging path
  (encode, Bus.serve's decode and version check, the reply's validation and encoding, the
  requester's decode), with no environment behind it: our overhead over bare Zenoh;
- sim step: the same through the real simulator service stepping CliffWalking (Gymnasium).

Target: the protocol's p50 at most 1.5x the bare p50. The sim step adds the environment's own
step, which is reported beside it.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import numpy as np

from bench import percentile
from bench._server import ECHO_KEY, NULL_STEP_KEY
from schemas.messages import (
    EnvDescribeRequest,
    EnvDescription,
    EnvResetReply,
    EnvResetRequest,
    EnvStepReply,
    EnvStepRequest,
)
from services.bus import Bus, ZenohOptions, held_tcp_endpoint


def percentiles(samples: list[float]) -> tuple[float, float]:
    """p50 and p99 in µs of samples in seconds."""
    us = [s * 1e6 for s in samples]
    return percentile(us, 50), percentile(us, 99)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=3000, help="round trips of each kind")
    args = parser.parse_args()
    with held_tcp_endpoint() as endpoint:  # held until this session listens on it
        bus = Bus(ZenohOptions(listen=[endpoint]), "bench", "learner", "r0")
    server = subprocess.Popen(
        [sys.executable, "-m", "bench._server", endpoint], stdout=subprocess.PIPE, text=True
    )
    try:
        assert server.stdout is not None and server.stdout.readline().strip() == "ready"
        time.sleep(0.5)
        keys = bus.keys
        bus.request(
            keys.sim("r0", "describe"),
            EnvDescribeRequest(robot="r0", env_id="CliffWalking-v1", seed=0),
            EnvDescription,
            timeout=10,
        )
        reset = bus.requester(keys.sim("r0", "reset"), EnvResetReply)
        step = bus.requester(keys.sim("r0", "step"), EnvStepReply)
        null_step = bus.requester(NULL_STEP_KEY.format(robot="r0"), EnvStepReply)
        echo = bus.session.declare_querier(ECHO_KEY, timeout=5.0)
        payload = b"y" * 200
        rng = np.random.default_rng(0)
        reset(EnvResetRequest(robot="r0"))
        bare: list[float] = []
        protocol: list[float] = []
        ours: list[float] = []
        for block in range(3 * args.n // 100):
            for _ in range(100):
                request = EnvStepRequest(robot="r0", action=int(rng.integers(4)))
                if block % 3 == 0:
                    t0 = time.perf_counter()
                    for reply in echo.get(payload=payload):
                        reply.ok.payload.to_bytes()  # type: ignore[union-attr]
                    bare.append(time.perf_counter() - t0)
                elif block % 3 == 1:
                    t0 = time.perf_counter()
                    null_step(request)
                    protocol.append(time.perf_counter() - t0)
                else:
                    t0 = time.perf_counter()
                    out = step(request)
                    ours.append(time.perf_counter() - t0)
                    if out.terminated or out.truncated:
                        reset(EnvResetRequest(robot="r0"))
        b50, b99 = percentiles(bare)
        p50, p99 = percentiles(protocol)
        o50, o99 = percentiles(ours)
        n = len(bare)
        print(f"bare Zenoh query round trip     p50 {b50:7.1f} µs  p99 {b99:7.1f} µs  (n={n})")
        print(f"protocol round trip (no env)    p50 {p50:7.1f} µs  p99 {p99:7.1f} µs  (n={n})")
        print(f"sim step round trip (Cliff)     p50 {o50:7.1f} µs  p99 {o99:7.1f} µs  (n={n})")
        ratio = p50 / b50
        verdict = "meets" if ratio <= 1.5 else "misses"
        print(f"our overhead (p50 protocol / p50 bare): {ratio:.2f}x — {verdict} the 1.5x target")
        sim_ratio = o50 / b50
        verdict = "meets" if sim_ratio <= 1.5 else "misses"
        print(
            f"sim step (p50 sim step / p50 bare): {sim_ratio:.2f}x — {verdict} the 1.5x target "
            "(the environment's own step included)"
        )
    finally:
        server.terminate()
        server.wait(timeout=10)
        bus.close()


if __name__ == "__main__":
    main()
