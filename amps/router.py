"""The study's Zenoh router, and a probe that measures round trips through it.

`amps router --config router.json5` opens a Zenoh session in router mode (the same
configuration file zenohd takes: `zenohd --config router.json5`), and keeps it until SIGTERM or
Ctrl-C. Multicast scouting stays off whatever the file says, and without a file the router
listens on loopback only.

`amps probe --config robot.<id>.json5 --robot ID` signs in as a robot and measures the sim's
step round trip and the teacher's label latency across the deployment (run it before a study,
or after: it resets the robot's simulator slot).

Both run as ``python -m amps.router [probe] ...`` too.
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import zenoh

from schemas.messages import (
    EnvDescribeRequest,
    EnvDescription,
    EnvResetReply,
    EnvResetRequest,
    EnvStepReply,
    EnvStepRequest,
    FeedbackLabel,
    FeedbackQuery,
)
from services.bus import Bus, ZenohOptions
from services.bus.config import DEFAULT_ENDPOINT, zenoh_config
from services.bus.service import setup_logging, stop_on_signals

log = logging.getLogger("amps.router")


# -- the router ---------------------------------------------------------------------------------


def router_config(config: Path | None, listen: list[str] | None = None) -> zenoh.Config:
    """A router-mode configuration: from `config` (a router.json5 of `amps security init`, or
    one's own), with `listen` endpoints replacing its own if given. Multicast scouting is off."""
    if config is None and not listen:
        listen = [DEFAULT_ENDPOINT]
    return zenoh_config(ZenohOptions(mode="router", listen=list(listen or []), config=config))


def run_router(config: zenoh.Config, stop: threading.Event | None = None) -> None:
    """Run a Zenoh router session until `stop` is set, or SIGTERM / Ctrl-C arrives."""
    session = zenoh.open(config)
    try:
        log.info("router %s listening on %s", session.zid(), config.get_json("listen/endpoints"))
        (stop or threading.Event()).wait()
    except KeyboardInterrupt:
        log.info("router stopping")
    finally:
        session.close()


def add_router_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of `amps router`."""
    parser.description = (
        "Run the study's Zenoh router: a Zenoh session in router mode that every service of a "
        "study across hosts connects to. Takes the router configuration `amps security init` "
        "writes (TLS, passwords, access control), the same file zenohd takes. Stops on "
        "SIGTERM or Ctrl-C. Multicast scouting is always off."
    )
    parser.add_argument(
        "-c",
        "--config",
        type=Path,
        metavar="FILE",
        help="router configuration (JSON5), e.g. hosts/<host>/zenoh/router.json5",
    )
    parser.add_argument(
        "-l",
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to listen on, repeatable (default: the file's, else {DEFAULT_ENDPOINT})",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")


def router_main(args: argparse.Namespace) -> int:
    """`amps router`: run until stopped."""
    setup_logging(args.verbose)
    try:
        config = router_config(args.config, args.listen)
    except (FileNotFoundError, zenoh.ZError) as exc:
        log.error("cannot configure the router: %s", exc)
        return 2
    stop_on_signals()
    try:
        run_router(config)
    except zenoh.ZError as exc:
        log.error("the router could not start: %s", exc)
        return 1
    return 0


# -- the probe ----------------------------------------------------------------------------------


@dataclass
class Latency:
    """Round trips in milliseconds."""

    count: int
    median_ms: float
    p90_ms: float
    max_ms: float
    lost: int = 0

    @classmethod
    def of(cls, seconds: list[float], lost: int = 0) -> Latency:
        if not seconds:
            return cls(0, float("nan"), float("nan"), float("nan"), lost)
        ms = sorted(s * 1e3 for s in seconds)
        p90 = ms[min(len(ms) - 1, int(0.9 * len(ms)))]
        return cls(len(ms), statistics.median(ms), p90, ms[-1], lost)


@dataclass
class ProbeResult:
    step: Latency
    """Step request → the sim's reply, from the robot's session."""
    label: Latency | None
    """Feedback query published → the teacher's label received (None: no teacher probed)."""


def probe(
    bus: Bus,
    robot: str,
    env_id: str = "amps/CautiousGrid-v0",
    steps: int = 200,
    labels: int = 50,
    teacher: bool = True,
    timeout: float = 5.0,
) -> ProbeResult:
    """Measure, as robot `robot`, the sim's step round trip and the teacher's label latency.

    Every loop is bounded: `steps` requests and `labels` queries, each waiting `timeout` at
    most. A label that does not come in time counts as lost.
    """
    keys = bus.keys
    bus.request(
        keys.sim(robot, "describe"),
        EnvDescribeRequest(robot=robot, env_id=env_id, seed=0),
        EnvDescription,
        timeout=timeout,
    )
    reset = bus.requester(keys.sim(robot, "reset"), EnvResetReply, timeout=timeout)
    step = bus.requester(keys.sim(robot, "step"), EnvStepReply, timeout=timeout)
    state = reset(EnvResetRequest(robot=robot, seed=0)).state
    times: list[float] = []
    for i in range(steps):
        started = time.perf_counter()
        reply = step(EnvStepRequest(robot=robot, action=i % 2))
        times.append(time.perf_counter() - started)
        state = reply.state
        if reply.terminated or reply.truncated:
            state = reset(EnvResetRequest(robot=robot)).state
    step_latency = Latency.of(times)
    if not teacher:
        return ProbeResult(step_latency, None)

    arrived: dict[str, float] = {}
    cond = threading.Condition()

    def on_label(label: FeedbackLabel, _key: str) -> None:
        with cond:
            if label.query_id is not None:
                arrived[label.query_id] = time.perf_counter()
            cond.notify_all()

    bus.subscribe(keys.label("*", robot), FeedbackLabel, on_label)
    time.sleep(0.3)  # let the subscription reach the router
    label_times: list[float] = []
    lost = 0
    for i in range(labels):
        query = FeedbackQuery(robot=robot, episode=0, step=i, total_steps=i, state=state, action=0)
        started = time.perf_counter()
        bus.publish(keys.query(robot), query)
        with cond:
            got = cond.wait_for(_arrived(arrived, query.query_id), timeout=timeout)
        if got:
            label_times.append(arrived[query.query_id] - started)
        else:
            lost += 1
    return ProbeResult(step_latency, Latency.of(label_times, lost))


def _arrived(arrived: dict[str, float], query_id: str) -> Callable[[], bool]:
    return lambda: query_id in arrived


def add_probe_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of `amps probe`."""
    parser.description = (
        "Measure a deployment's latencies as a robot: the sim's step round trip and the "
        "teacher's label latency, through the study's router. Run it on a robot host with that "
        "robot's configuration, while the sim and the teacher run and the robot does not."
    )
    parser.add_argument("--study", required=True, help="study id")
    parser.add_argument("--robot", required=True, help="the robot to probe as")
    parser.add_argument(
        "-c", "--config", type=Path, required=True, metavar="FILE", help="the robot's config"
    )
    parser.add_argument("--env", default="amps/CautiousGrid-v0", help="environment id")
    parser.add_argument("--steps", type=int, default=200, help="step round trips (default 200)")
    parser.add_argument("--labels", type=int, default=50, help="labels asked for (default 50)")
    parser.add_argument("--no-teacher", action="store_true", help="measure steps only")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def probe_main(args: argparse.Namespace) -> int:
    """`amps probe`: print the measured latencies."""
    setup_logging(False)
    options = ZenohOptions(mode="client", config=args.config)
    with Bus(options, args.study, "probe", args.robot) as bus:
        result = probe(
            bus,
            args.robot,
            args.env,
            steps=max(1, min(args.steps, 100_000)),
            labels=max(0, min(args.labels, 10_000)),
            teacher=not args.no_teacher,
        )
    if args.json:
        print(json.dumps(asdict(result)))
        return 0
    for what, lat in (("step round trip", result.step), ("label latency", result.label)):
        if lat is not None:
            print(
                f"{what:<16} n={lat.count:<5} median {lat.median_ms:7.2f} ms  "
                f"p90 {lat.p90_ms:7.2f} ms  max {lat.max_ms:7.2f} ms  lost {lat.lost}"
            )
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "probe":
        parser = argparse.ArgumentParser(prog="python -m amps.router probe")
        add_probe_arguments(parser)
        return probe_main(parser.parse_args(argv[1:]))
    parser = argparse.ArgumentParser(prog="python -m amps.router")
    add_router_arguments(parser)
    return router_main(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
