"""A soak run: 16 robots, 1,000,000 steps in all, through one router on TLS and on plain TCP.

    .venv/bin/python -m bench.bench_soak                    # the full soak (tens of minutes)
    .venv/bin/python -m bench.bench_soak --steps 20000      # a quick smoke check

What runs, each its own process on 127.0.0.1 (nothing listens elsewhere, multicast scouting off):

- the project's router (``python -m amps.router --config FILE``) listening on a TLS endpoint
  (the soak's own CA and a host certificate from `amps.security`, mutual TLS) and on a plain TCP
  endpoint; passwords and access-control rules (`amps.security.acl_config`) apply to both, so
  the one difference between them is TLS;
- the sim, the oracle (cautious teacher) and the recorder, all over one transport
  (``--services-over``, TLS by default), and the bench's own collector session next to them;
- ``--robots`` learners started with the launcher's own command lines (`Launcher.service_argv`,
  checkpoints included unless ``--no-checkpoints``), a quarter Q-learning, the rest policy
  shaping (a label per step); every other robot over TLS, the rest over TCP, so that each half
  runs the same mix (6 + 2 robots each of 16).
  Their checkpoint folder is on tmpfs (/dev/shm) unless ``--checkpoint-dir`` says otherwise: a
  checkpoint (a robot's recent label ids, its Q-table and model) is rewritten and fsync'd after
  every one of the soak's ~100,000 episodes, gigabytes in all; on tmpfs its CPU cost stays in
  the soak, the disk's does not;
- a probe process with two robot sessions, one over TLS and one over TCP, on robot slots of
  their own: every ``--probe-every`` seconds it times sim steps and teacher labels on both,
  interleaved one by one, so that both transports see the same load.

The robots get enough episodes that their total is at least ``--steps`` (every episode takes a
step at least); the soak stops once the episode summaries received add up to ``--steps``, or
after ``--max-minutes``.

What it prints:

1. Memory: each process's VmRSS (/proc/PID/status) when the summaries first add up to
   ``--warmup`` of the steps (5 %), every robot has finished an episode and 20 s have gone
   (the start-up's own allocations are not growth), and at the end,
   before anything is stopped; growth over 10 % is flagged. Also the peak (VmHWM) and the RSS at
   every tenth of the run, to tell a plateau from a steady climb.
2. Messages lost, per robot up to its last checkpoint (the episodes and steps it says it had
   done): episode summaries sent against those the collector and the recorder got; queries
   sent against those stored; labels (one per query) against those the robots applied and the
   recorder stored; step events against those stored. Step events are telemetry published with
   congestion control DROP (the others BLOCK): a lost one is allowed by design, so they are
   counted on their own line.
3. Round trips over TLS against plain TCP, from the probe, after the warm-up point: step (the
   sim's reply) and label (query → oracle → label), p50/p90/p99 and the TLS/TCP ratio; and the
   robots' own time per step from their episode summaries, by transport and condition.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import signal
import socket
import sqlite3
import statistics
import sys
import tempfile
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import zenoh
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from amps import security
from amps.launcher import Launcher
from amps.processes import Child, ProcessGroup, ServiceDied
from amps.security import Principal
from bench import percentile
from schemas.messages import (
    EnvDescribeRequest,
    EnvDescription,
    EnvResetReply,
    EnvResetRequest,
    EnvStepReply,
    EnvStepRequest,
    EpisodeSummary,
    FeedbackLabel,
    FeedbackQuery,
)
from schemas.study import RobotRun, StudySpec
from services.bus import Bus, RemoteError, RequestTimeout, ZenohOptions, hold_port
from services.bus.service import stop_on_signals
from services.learner.checkpoint import CheckpointStore
from services.recorder.store import STORE_NAME

Transport = Literal["tls", "tcp"]
TRANSPORTS: tuple[Transport, Transport] = ("tls", "tcp")

STUDY = "soak"
HOST = "soak-host"
"""The one host of the soak: its certificate serves the router and every TLS client."""
ADDRESS = "127.0.0.1"
GROWTH_TARGET = 0.10
"""Memory growth from the warm-up point to the end above which a process is flagged."""
WARMUP_MIN_S = 20.0
"""The warm-up point is never earlier than this after the start."""
SHORT_RUN_S = 300.0
"""A run this short after its warm-up point gives no verdict on memory growth."""
STARTUP_TIMEOUT_S = 60.0
DRAIN_S = 3.0
"""After the robots have stopped: time for their last messages to reach the collector and the
recorder before the recorder is stopped."""
LABEL_TIMEOUT_S = 5.0
"""A probe label that takes longer counts as lost (the learners' own label_timeout_s)."""
PROBE_ROBOTS: dict[Transport, str] = {"tls": "probe-tls", "tcp": "probe-tcp"}
MILESTONES = 10
"""RSS is sampled at every tenth of the steps."""
ROOT = Path(__file__).resolve().parent.parent


# -- security material and Zenoh configurations -------------------------------------------------


@dataclass
class Configs:
    """The soak's Zenoh configuration files."""

    router: Path
    endpoints: dict[Transport, str]
    held: list[socket.socket]
    """The router's ports, held for it until the soak ends (`held_port`)."""
    clients: dict[tuple[str, Transport], Path] = field(default_factory=dict)
    """(user, transport) → a client configuration over that transport."""

    def of(self, user: str, transport: Transport) -> Path:
        return self.clients[(user, transport)]


def held_port(held: list[socket.socket]) -> int:
    """A port no other program is given while its socket is in `held` (`hold_port`: the
    router, which binds with SO_REUSEADDR too, listens on it)."""
    sock = hold_port(ADDRESS)
    held.append(sock)
    return int(sock.getsockname()[1])


def write_configs(folder: Path, spec: StudySpec) -> Configs:
    """A CA and host certificate, a password per principal, access control, the router's
    configuration (TLS and TCP endpoints) and every principal's client configuration for both
    transports."""
    ca = security.create_ca(folder / "ca", STUDY)
    host = security.issue_host_certificate(ca, folder / "host", HOST, [ADDRESS])
    security.verify_certificate(ca.certificate, host.certificate)
    principals = security.study_principals(spec)
    principals += [Principal("robot", name) for name in PROBE_ROBOTS.values()]
    credentials = security.new_credentials(principals)
    dictionary = folder / "credentials.txt"
    security.write_credentials(dictionary, credentials)
    held: list[socket.socket] = []
    endpoints: dict[Transport, str] = {
        t: security.endpoint(ADDRESS, held_port(held), tls=t == "tls") for t in TRANSPORTS
    }
    conf = security.router_config(
        [endpoints["tls"], endpoints["tcp"]],
        host,
        ca.certificate,
        dictionary,
        credentials[security.ROUTER_USER],
        # Users are not bound to the host certificate's name: plain TCP sessions carry none.
        security.acl_config(spec, principals, bind_hosts=False),
    )
    conf["transport"]["link"]["protocols"] = ["tls", "tcp"]
    router = security.write_config(folder / "zenoh" / "router.json5", conf, STUDY, "the router")
    configs = Configs(router, endpoints, held)
    for p in principals:
        for t in TRANSPORTS:
            client = security.client_config(
                [endpoints[t]],
                host if t == "tls" else None,
                ca.certificate if t == "tls" else None,
                p.user,
                credentials[p.user],
            )
            path = folder / "zenoh" / t / f"{p.user}.json5"
            configs.clients[(p.user, t)] = security.write_config(path, client, STUDY, p.user)
    return configs


def zenoh_flags(config: Path) -> list[str]:
    """The flags `amps run --host` gives a service: a client of the study's router."""
    return ["--mode", "client", "--config", str(config)]


# -- the study ----------------------------------------------------------------------------------


def soak_spec(robots: int, q_learning: int, episodes: int) -> StudySpec:
    groups: list[dict[str, Any]] = []
    if robots - q_learning > 0:
        groups.append({"condition": "policy_shaping", "count": robots - q_learning})
    if q_learning > 0:
        groups.append({"condition": "q_learning", "count": q_learning})
    return StudySpec.model_validate(
        {
            "study": {"id": STUDY, "episodes": episodes},
            "env": {"id": "amps/CautiousGrid-v0"},
            "teacher": {"kind": "oracle", "policy": "cautious"},
            "robots": groups,
        }
    )


def robot_transports(runs: list[RobotRun]) -> dict[str, Transport]:
    """Every other robot, in the study's order, over TLS, the others over TCP: each condition
    is split evenly when its count is even (both halves differ by one robot at most)."""
    return {run.robot: TRANSPORTS[i % 2] for i, run in enumerate(runs)}


# -- what arrives -------------------------------------------------------------------------------


@dataclass(slots=True)
class Episode:
    steps: int
    total_steps: int
    queries: int
    labels: int
    wall_time_s: float
    after_warmup: bool


class Collector:
    """The bench's own session, like the launcher's: every episode summary, labels counted."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.episodes: dict[str, dict[int, Episode]] = defaultdict(dict)
        self.duplicates = 0
        self.steps = 0
        self.labels: dict[str, int] = defaultdict(int)
        self.warm = False

    def on_episode(self, msg: EpisodeSummary, _key: str) -> None:
        with self.lock:
            mine = self.episodes[msg.robot]
            if msg.episode in mine:
                self.duplicates += 1
                return
            mine[msg.episode] = Episode(
                msg.steps,
                msg.total_steps,
                msg.queries,
                msg.labels_positive + msg.labels_negative,
                msg.wall_time_s,
                self.warm,
            )
            self.steps += msg.steps

    def on_label(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            robot = str(sample.key_expr).rsplit("/", 1)[-1]
            with self.lock:
                self.labels[robot] += 1

    def totals(self) -> tuple[int, int, int]:
        """Steps, episodes and labels so far."""
        with self.lock:
            episodes = sum(len(e) for e in self.episodes.values())
            return self.steps, episodes, sum(self.labels.values())


# -- memory -------------------------------------------------------------------------------------


def memory_kib(pid: int) -> tuple[int, int] | None:
    """(VmRSS, VmHWM) of a process in KiB, None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/status").read_text(encoding="ascii")
    except OSError:
        return None
    values = {}
    for line in text.splitlines():
        name, _, rest = line.partition(":")
        if name in ("VmRSS", "VmHWM"):
            values[name] = int(rest.split()[0])
    if "VmRSS" not in values:
        return None
    return values["VmRSS"], values.get("VmHWM", values["VmRSS"])


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time a process has used (/proc/PID/stat), None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text(encoding="ascii")
    except OSError:
        return None
    fields = text.rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass
class Watched:
    """A process whose memory the soak follows."""

    name: str
    pid: int
    transport: str
    service: bool = True
    """False for the bench's own processes (the probe, the collector)."""
    start: int | None = None
    end: int | None = None
    peak: int | None = None
    series: list[int | None] = field(default_factory=list)
    cpu: list[float | None] = field(default_factory=lambda: [None, None])
    """CPU seconds used by the warm-up point and by the end."""

    def sample(self, cpu_at: int | None = None) -> int | None:
        """VmRSS now (KiB); with `cpu_at` (0: warm-up, 1: end), note the CPU time too."""
        if cpu_at is not None:
            self.cpu[cpu_at] = cpu_seconds(self.pid)
        got = memory_kib(self.pid)
        if got is None:
            return None
        self.peak = got[1]
        return got[0]


# -- the probe (a process of its own) -----------------------------------------------------------


def probe_worker(setup_path: Path) -> int:
    """Time step and label round trips over both transports until SIGTERM; one JSON line per
    sample: {"t": unix time, "transport", "kind": "step" | "label", "ms": float | null}."""
    setup = json.loads(setup_path.read_text(encoding="utf-8"))
    stop_on_signals()
    buses: dict[str, Bus] = {}
    with Path(setup["out"]).open("a", encoding="utf-8") as out:
        try:
            probes = {}
            for t in TRANSPORTS:
                options = ZenohOptions(mode="client", config=Path(setup["configs"][t]))
                buses[t] = Bus(options, STUDY, "learner", PROBE_ROBOTS[t])
                probes[t] = _Probe(buses[t], PROBE_ROBOTS[t])
            time.sleep(0.5)  # let the label subscriptions reach the router
            order = list(TRANSPORTS)
            while True:
                started = time.monotonic()
                lines: list[dict[str, Any]] = []
                for kind, n in (("step", setup["steps"]), ("label", setup["labels"])):
                    for _ in range(n):
                        for t in order:  # one by one, so both see the same moment's load
                            line: dict[str, Any] = {"t": time.time(), "transport": t}
                            line["kind"], probe = kind, probes[t]
                            line["ms"] = probe.step() if kind == "step" else probe.label()
                            lines.append(line)
                out.write("".join(json.dumps(line) + "\n" for line in lines))
                out.flush()
                order.reverse()
                time.sleep(max(0.0, setup["every"] - (time.monotonic() - started)))
        except KeyboardInterrupt:
            return 0
        finally:
            for bus in buses.values():
                with contextlib.suppress(zenoh.ZError):
                    bus.close()


class _Probe:
    """One robot slot, probed: sim steps and teacher labels, each timed."""

    def __init__(self, bus: Bus, robot: str) -> None:
        self.bus, self.robot = bus, robot
        keys = bus.keys
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while True:
            try:
                bus.request(
                    keys.sim(robot, "describe"),
                    EnvDescribeRequest(robot=robot, env_id="amps/CautiousGrid-v0", seed=0),
                    EnvDescription,
                )
                break
            except RequestTimeout:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.reset = bus.requester(keys.sim(robot, "reset"), EnvResetReply)
        self.step_env = bus.requester(keys.sim(robot, "step"), EnvStepReply)
        self.state = self.reset(EnvResetRequest(robot=robot, seed=0)).state
        self.n = 0
        self.arrived: dict[str, float] = {}
        self.cond = threading.Condition()
        bus.subscribe(keys.label("*", robot), FeedbackLabel, self._on_label)

    def _on_label(self, label: FeedbackLabel, _key: str) -> None:
        now = time.perf_counter()
        with self.cond:
            if label.query_id is not None:
                self.arrived[label.query_id] = now
            self.cond.notify_all()

    def step(self) -> float | None:
        self.n += 1
        started = time.perf_counter()
        try:
            reply = self.step_env(EnvStepRequest(robot=self.robot, action=self.n % 2))
        except (RequestTimeout, RemoteError):
            return None
        ms = (time.perf_counter() - started) * 1e3
        self.state = reply.state
        if reply.terminated or reply.truncated:
            self.state = self.reset(EnvResetRequest(robot=self.robot)).state
        return ms

    def label(self) -> float | None:
        self.n += 1
        query = FeedbackQuery(
            robot=self.robot,
            episode=0,
            step=self.n,
            total_steps=self.n,
            state=self.state,
            action=0,
            condition="policy_shaping",
        )
        qid = query.query_id
        started = time.perf_counter()
        self.bus.publish(self.bus.keys.query(self.robot), query)
        with self.cond:
            got = self.cond.wait_for(lambda: qid in self.arrived, timeout=LABEL_TIMEOUT_S)
            arrived = self.arrived.pop(qid, None)
        if not got or arrived is None:
            return None
        return (arrived - started) * 1e3


# -- running the soak ---------------------------------------------------------------------------


@dataclass
class Soak:
    """Everything the run produced, for the report."""

    args: argparse.Namespace
    spec: StudySpec
    transports: dict[str, Transport]
    folder: Path
    wall_s: float = 0.0
    warm_at: float | None = None
    """Unix time the warm-up point was reached."""
    warm_steps: int = 0
    stopped_at: float | None = None
    stop_reason: str = ""
    watched: dict[str, Watched] = field(default_factory=dict)
    collector: Collector = field(default_factory=Collector)
    checkpoints: dict[str, tuple[int, int]] = field(default_factory=dict)
    """robot → (episodes done, clock) from its last checkpoint."""
    checkpoint_dir: Path | None = None
    checkpoint_bytes: dict[str, int] = field(default_factory=dict)
    """robot → size of its checkpoint file at the end."""
    load: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    """The machine's load averages at the warm-up point and at the end."""


def wait_listening(port: int, child: Child, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while True:
        if child.returncode() is not None:
            raise ServiceDied(child, child.returncode() or 0)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            sock.settimeout(0.5)
            if sock.connect_ex((ADDRESS, port)) == 0:
                return
        if time.monotonic() > deadline:
            raise SystemExit(f"the router does not listen on port {port}")
        time.sleep(0.1)


def wait_alive(bus: Bus, procs: ProcessGroup, needed: set[str], timeout: float) -> None:
    """The bus's own wait for liveliness tokens, checking the processes between looks."""
    if missing := bus.wait_alive(needed, timeout, between=procs.check):
        raise SystemExit(f"not up after {timeout:.0f} s: {', '.join(sorted(missing))}")


def terminate(procs: ProcessGroup, names: list[str], timeout: float) -> None:
    """SIGTERM these children at once (by pid), wait for them, SIGKILL what does not exit."""
    children = [procs.children[n] for n in names if n in procs.children]
    for child in children:
        if child.returncode() is None:
            with contextlib.suppress(ProcessLookupError):
                child.process.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for child in children:
        with contextlib.suppress(Exception):
            child.process.wait(timeout=max(0.1, deadline - time.monotonic()))
    for child in children:
        procs.stop(child.name, timeout=5.0)  # SIGKILL if still running; closes its log


def run_soak(
    args: argparse.Namespace, folder: Path, checkpoint_dir: Path | None, console: Console
) -> Soak:
    episodes = math.ceil(args.steps / args.robots)
    spec = soak_spec(args.robots, args.q_learning, episodes)
    runs = spec.robot_runs()
    transports = robot_transports(runs)
    soak = Soak(args, spec, transports, folder, checkpoint_dir=checkpoint_dir)
    services: Transport = args.services_over
    console.print(
        f"[bold]soak[/]: {args.robots} robots ({args.robots - args.q_learning} policy_shaping, "
        f"{args.q_learning} q_learning), {args.steps:,} steps in all (each robot may run up to "
        f"{episodes:,} episodes), in {folder}"
    )
    console.print(
        "learners' checkpoints: "
        + (str(checkpoint_dir) if checkpoint_dir is not None else "none (--no-checkpoints)")
    )
    configs = write_configs(folder / "security", spec)
    console.print(
        f"router: {configs.endpoints['tls']} (TLS, mutual, the soak's CA) and "
        f"{configs.endpoints['tcp']} (plain TCP); passwords and access control on both"
    )
    console.print(
        f"sim, oracle, recorder and the bench's collector over [bold]{services.upper()}[/]; "
        + "; ".join(
            f"{t.upper()} robots: " + ", ".join(r for r, rt in transports.items() if rt == t)
            for t in TRANSPORTS
        ),
        soft_wrap=True,
    )
    launcher = Launcher(spec, None, folder)
    # The probe runs this module, which is not installed: its children find it from the root.
    procs = ProcessGroup(folder / "logs", env={"PYTHONPATH": str(ROOT)})
    bus: Bus | None = None
    t0 = time.monotonic()
    try:
        router = procs.start(
            "router", [sys.executable, "-m", "amps.router", "--config", str(configs.router)]
        )
        for t in TRANSPORTS:
            wait_listening(int(configs.endpoints[t].rsplit(":", 1)[1]), router, STARTUP_TIMEOUT_S)
        bus = Bus(
            ZenohOptions(mode="client", config=configs.of("launcher.launcher", services)),
            STUDY,
            "launcher",
            "launcher",
        )
        collector = soak.collector
        bus.subscribe(bus.keys.episode("*"), EpisodeSummary, collector.on_episode)
        labels_sub = bus.session.declare_subscriber(bus.keys.label("*", "*"), collector.on_label)
        assert spec.teacher is not None
        plan = [
            ("recorder", "recorder", "recorder.recorder"),
            ("sim", "sim", "sim.sim"),
            ("oracle", "teacher", f"teacher.{spec.teacher.name}"),
        ]
        for process, role, user in plan:
            argv = launcher.service_argv(role, user.split(".", 1)[1], folder)
            procs.start(process, [*argv, *zenoh_flags(configs.of(user, services))])
        wait_alive(
            bus, procs, {"recorder/recorder", "sim/sim", "teacher/oracle"}, STARTUP_TIMEOUT_S
        )
        learners = []
        for run in runs:
            argv = launcher.service_argv("robot", run.robot, folder)
            at = argv.index("--checkpoints")
            if soak.checkpoint_dir is None:
                del argv[at : at + 2]
            else:
                argv[at + 1] = str(soak.checkpoint_dir)
            config = configs.of(f"robot.{run.robot}", transports[run.robot])
            procs.start(f"learner-{run.robot}", [*argv, *zenoh_flags(config)])
            learners.append(f"learner-{run.robot}")
        probe_setup = folder / "probe.json"
        probe_setup.write_text(
            json.dumps(
                {
                    "out": str(folder / "probe.jsonl"),
                    "configs": {
                        t: str(configs.of(f"robot.{PROBE_ROBOTS[t]}", t)) for t in TRANSPORTS
                    },
                    "every": args.probe_every,
                    "steps": args.probe_steps,
                    "labels": args.probe_labels,
                }
            ),
            encoding="utf-8",
        )
        procs.start(
            "probe", [sys.executable, "-m", "bench.bench_soak", "--probe-worker", str(probe_setup)]
        )
        for name, child in procs.children.items():
            where = {"router": "both", "probe": "both"}.get(name, services)
            if name.startswith("learner-"):
                where = transports[name.removeprefix("learner-")]
            soak.watched[name] = Watched(name, child.pid, where, service=name != "probe")
        soak.watched["bench (collector)"] = Watched(
            "bench (collector)", os.getpid(), services, service=False
        )
        soak.stop_reason = watch(soak, procs, set(learners), console)
        soak.stopped_at = time.time()
        for w in soak.watched.values():
            w.end = w.sample(cpu_at=1)
        soak.load["end"] = os.getloadavg()
        console.print("stopping: the probe and the robots, then the sim and the oracle, then the")
        console.print("recorder (it drains), then the router")
        terminate(procs, ["probe", *learners], timeout=30.0)
        time.sleep(DRAIN_S)
        terminate(procs, ["oracle", "sim"], timeout=10.0)
        terminate(procs, ["recorder"], timeout=60.0)
        labels_sub.undeclare()
        bus.close()
        bus = None
        terminate(procs, ["router"], timeout=10.0)
    finally:
        if bus is not None:
            with contextlib.suppress(Exception):
                bus.close()
        procs.stop_all(timeout=10.0)
        for sock in configs.held:
            sock.close()
        soak.wall_s = time.monotonic() - t0
    if soak.checkpoint_dir is not None:
        for run in runs:
            store = CheckpointStore(soak.checkpoint_dir, run.robot)
            try:
                ckpt = store.load(run.model_dump_json(exclude={"episodes"}))
            finally:
                store.close()
            if ckpt is not None:
                soak.checkpoints[run.robot] = (ckpt.episodes_done, ckpt.clock)
                soak.checkpoint_bytes[run.robot] = store.path.stat().st_size
    return soak


def watch(soak: Soak, procs: ProcessGroup, learners: set[str], console: Console) -> str:
    """Follow the run until the steps are done (or time is up); sample memory on the way."""
    args, collector = soak.args, soak.collector
    target = args.steps
    warm_target = max(1, int(args.warmup * target))
    deadline = time.monotonic() + args.max_minutes * 60
    milestone = 1
    started = time.monotonic()
    columns = (
        TextColumn("[bold]steps"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("· {task.fields[episodes]:,} episodes · {task.fields[labels]:,} labels"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=console) as bar:
        task = bar.add_task("soak", total=target, episodes=0, labels=0)
        while True:
            procs.check(allowed_to_finish=learners)
            steps, episodes, labels = collector.totals()
            bar.update(task, completed=min(steps, target), episodes=episodes, labels=labels)
            # warm: the share of the steps done, every robot through an episode, WARMUP_MIN_S
            # gone (the start-up's own allocations are not growth)
            warm = (
                steps >= warm_target
                and len(collector.episodes) >= len(learners)
                and time.monotonic() - started >= WARMUP_MIN_S
            )
            if soak.warm_at is None and warm:
                soak.warm_at, soak.warm_steps = time.time(), steps
                with collector.lock:
                    collector.warm = True
                for w in soak.watched.values():
                    w.start = w.sample(cpu_at=0)
                soak.load["warm-up"] = os.getloadavg()
                bar.console.print(
                    f"warm-up point: {steps:,} steps ({args.warmup:.0%} of {target:,}) after "
                    f"{time.monotonic() - started:.0f} s: memory sampled"
                )
            while milestone <= MILESTONES and steps >= milestone * target / MILESTONES:
                for w in soak.watched.values():
                    w.series.append(w.sample())
                elapsed = time.monotonic() - started
                oracle = soak.watched["oracle"].series[-1]
                bar.console.print(
                    f"{milestone * 100 // MILESTONES:3d}%: {steps:,} steps, {episodes:,} "
                    f"episodes, {labels:,} labels in {elapsed:.0f} s ({steps / elapsed:,.0f} "
                    f"steps/s); oracle RSS {_mib(oracle)} MiB"
                )
                milestone += 1
            if steps >= target:
                return f"{steps:,} steps reached"
            if all(procs.children[n].returncode() == 0 for n in learners):
                return "every robot ran all its episodes"
            if time.monotonic() > deadline:
                return f"--max-minutes {args.max_minutes:g} passed at {steps:,} steps"
            time.sleep(0.25)


# -- the report ---------------------------------------------------------------------------------


def _mib(kib: int | None) -> str:
    return "—" if kib is None else f"{kib / 1024:,.1f}"


def memory_table(soak: Soak) -> Table:
    table = Table(
        title="Memory (VmRSS, MiB): at the warm-up point and at the end, before stopping",
        title_justify="left",
    )
    for column in ("process", "over", "pid", "warm-up", "end", "growth", "peak (HWM)"):
        table.add_column(column, justify="left" if column in ("process", "over") else "right")
    table.add_column(f"≤ {GROWTH_TARGET:.0%}?")
    table.add_column("CPU, warm-up → end", justify="right")
    span = (soak.stopped_at or 0.0) - (soak.warm_at or 0.0)
    for w in soak.watched.values():
        growth = None
        if w.start and w.end:
            growth = w.end / w.start - 1
        flag = "—" if growth is None else ("ok" if growth <= GROWTH_TARGET else "[red]OVER[/]")
        cpu = "—"
        if w.cpu[0] is not None and w.cpu[1] is not None and span > 0:
            used = w.cpu[1] - w.cpu[0]
            cpu = f"{used:,.0f} s ({used / span:.0%} of a core)"
        table.add_row(
            w.name,
            w.transport,
            str(w.pid),
            _mib(w.start),
            _mib(w.end),
            "—" if growth is None else f"{growth:+.1%}",
            _mib(w.peak),
            flag,
            cpu,
        )
    return table


def series_table(soak: Soak) -> Table:
    table = Table(title="VmRSS (MiB) at every tenth of the steps", title_justify="left")
    table.add_column("process")
    n = max((len(w.series) for w in soak.watched.values()), default=0)
    for i in range(n):
        table.add_column(f"{(i + 1) * 100 // MILESTONES}%", justify="right")
    groups: dict[str, list[Watched]] = defaultdict(list)
    for w in soak.watched.values():
        if w.name.startswith("learner-"):
            condition = "policy_shaping" if "policy-shaping" in w.name else "q_learning"
            groups[f"learners, {condition} (mean)"].append(w)
        else:
            groups[w.name].append(w)
    for name, members in groups.items():
        cells = []
        for i in range(n):
            values = [
                v for v in (m.series[i] for m in members if i < len(m.series)) if v is not None
            ]
            cells.append(_mib(int(statistics.fmean(values))) if values else "—")
        table.add_row(name, *cells)
    return table


@dataclass
class Loss:
    what: str
    sent: dict[Transport, int] = field(default_factory=lambda: {"tls": 0, "tcp": 0})
    arrived: dict[Transport, int] = field(default_factory=lambda: {"tls": 0, "tcp": 0})


def losses(soak: Soak) -> tuple[list[Loss], list[str]]:
    """Sent against arrived, per robot up to its last checkpoint (or its last summary)."""
    notes: list[str] = []
    collector = soak.collector
    rows = {
        k: Loss(v)
        for k, v in (
            ("ep-col", "episode summaries → collector"),
            ("ep-rec", "episode summaries → recorder"),
            ("q-rec", "feedback queries → recorder"),
            ("l-rob", "labels → robots (applied)"),
            ("l-rec", "labels → recorder"),
            ("s-rec", "step events → recorder (DROP)"),
        )
    }
    store_path = soak.folder / STORE_NAME
    con = sqlite3.connect(f"file:{store_path}?mode=ro", uri=True)
    try:
        for run in soak.spec.robot_runs():
            robot, t = run.robot, soak.transports[run.robot]
            got = collector.episodes.get(robot, {})
            if run.robot in soak.checkpoints:
                done, clock = soak.checkpoints[robot]
            else:
                stored_max = con.execute(
                    "SELECT max(json_extract(payload, '$.episode')) FROM messages "
                    "WHERE type = 'robot.episode' AND robot = ?",
                    (robot,),
                ).fetchone()[0]
                done = 1 + max(max(got, default=-1), -1 if stored_max is None else stored_max)
                last = got.get(done - 1)
                clock = last.total_steps if last else 0
            window = [got[e] for e in range(done) if e in got]
            rows["ep-col"].sent[t] += done
            rows["ep-col"].arrived[t] += len(window)
            stored_eps = con.execute(
                "SELECT count(DISTINCT json_extract(payload, '$.episode')) FROM messages "
                "WHERE type = 'robot.episode' AND robot = ? "
                "AND json_extract(payload, '$.episode') < ?",
                (robot, done),
            ).fetchone()[0]
            rows["ep-rec"].sent[t] += done
            rows["ep-rec"].arrived[t] += stored_eps
            if len(window) < done:
                notes.append(
                    f"{robot}: {done - len(window)} summaries missing at the collector; its "
                    "queries and labels are counted from those that came"
                )
            queries = sum(e.queries for e in window)
            applied = sum(e.labels for e in window)
            stored_q = con.execute(
                "SELECT count(*) FROM messages WHERE type = 'feedback.query' AND robot = ? "
                "AND json_extract(payload, '$.total_steps') < ?",
                (robot, clock),
            ).fetchone()[0]
            stored_l = con.execute(
                "SELECT count(*) FROM messages l JOIN messages q "
                "ON q.type = 'feedback.query' AND q.msg_id = json_extract(l.payload, '$.query_id') "
                "WHERE l.type = 'feedback.label' AND l.robot = ? "
                "AND json_extract(q.payload, '$.total_steps') < ?",
                (robot, clock),
            ).fetchone()[0]
            rows["q-rec"].sent[t] += queries
            rows["q-rec"].arrived[t] += stored_q
            rows["l-rob"].sent[t] += queries
            rows["l-rob"].arrived[t] += applied
            rows["l-rec"].sent[t] += queries
            rows["l-rec"].arrived[t] += stored_l
            stored_s = con.execute(
                "SELECT count(*) FROM messages WHERE type = 'robot.step' AND robot = ? "
                "AND json_extract(payload, '$.total_steps') <= ?",
                (robot, clock),
            ).fetchone()[0]
            rows["s-rec"].sent[t] += clock
            rows["s-rec"].arrived[t] += stored_s
        all_labels = con.execute(
            "SELECT count(*) FROM messages WHERE type = 'feedback.label'"
        ).fetchone()[0]
    finally:
        con.close()
    heard = sum(collector.labels.values())
    notes.append(
        f"labels of the whole run (the probe's included, none windowed): the collector heard "
        f"{heard:,}, the recorder stored {all_labels:,} ({all_labels - heard:+,})"
    )
    if collector.duplicates:
        notes.append(f"{collector.duplicates} episode summaries arrived twice at the collector")
    return list(rows.values()), notes


def loss_table(rows: list[Loss], windowed_by: str) -> Table:
    table = Table(title=f"Messages lost (each robot up to {windowed_by})", title_justify="left")
    table.add_column("message → where")
    for column in ("sent", "arrived", "lost", "lost, TLS robots", "lost, TCP robots"):
        table.add_column(column, justify="right")
    for row in rows:
        sent, arrived = sum(row.sent.values()), sum(row.arrived.values())
        lost = sent - arrived
        style = "" if lost == 0 else ("yellow" if "DROP" in row.what else "red")
        per = [row.sent[t] - row.arrived[t] for t in TRANSPORTS]
        table.add_row(
            row.what,
            f"{sent:,}",
            f"{arrived:,}",
            f"[{style}]{lost:,}[/]" if style else f"{lost:,}",
            *(f"{p:,}" for p in per),
        )
    return table


def read_probe(soak: Soak) -> list[dict[str, Any]]:
    path = soak.folder / "probe.jsonl"
    if not path.exists():
        return []
    samples = []
    for line in path.read_text(encoding="utf-8").splitlines():
        with contextlib.suppress(ValueError):
            samples.append(json.loads(line))
    return samples


def rtt_table(soak: Soak) -> tuple[Table, list[str]]:
    samples = read_probe(soak)
    since = soak.warm_at if soak.warm_at is not None else 0.0
    until = soak.stopped_at if soak.stopped_at is not None else float("inf")
    kept = [s for s in samples if since <= s["t"] <= until]
    table = Table(
        title="Round trips from the probe (ms), after the warm-up point, while the soak ran",
        title_justify="left",
    )
    for column in ("round trip", "over", "n", "lost", "p50", "p90", "p99", "max"):
        table.add_column(column, justify="left" if column in ("round trip", "over") else "right")
    notes = []
    for kind, what in (("step", "step (robot → router → sim)"), ("label", "label (→ oracle)")):
        stats: dict[Transport, list[float]] = {}
        for t in TRANSPORTS:
            mine = [s for s in kept if s["kind"] == kind and s["transport"] == t]
            ms = sorted(s["ms"] for s in mine if s["ms"] is not None)
            stats[t] = [percentile(ms, p) for p in (50, 90, 99)] + [ms[-1] if ms else math.nan]
            table.add_row(
                what,
                t.upper(),
                f"{len(ms):,}",
                str(len(mine) - len(ms)),
                *(f"{v:.2f}" for v in stats[t]),
            )
            if mine:
                span = mine[-1]["t"] - mine[0]["t"]
                first = sorted(
                    s["ms"]
                    for s in mine
                    if s["ms"] is not None and s["t"] < mine[0]["t"] + span / 5
                )
                last = sorted(
                    s["ms"]
                    for s in mine
                    if s["ms"] is not None and s["t"] > mine[-1]["t"] - span / 5
                )
                notes.append(
                    f"{kind} over {t.upper()}: p50 {percentile(first, 50):.2f} ms in the first "
                    f"fifth of the measured time, {percentile(last, 50):.2f} ms in the last"
                )
        ratio = [a / b if b else math.nan for a, b in zip(stats["tls"], stats["tcp"], strict=True)]
        table.add_row(what, "TLS/TCP", "", "", *(f"×{r:.2f}" for r in ratio), style="bold")
    return table, notes


def robot_pace_table(soak: Soak) -> Table:
    table = Table(
        title="The robots' own pace after the warm-up point, from their episode summaries",
        title_justify="left",
    )
    for column in (
        "condition",
        "over",
        "robots",
        "steps",
        "ms per step in episodes",
        "ms per step, wall clock",
        "steps/s per robot",
    ):
        table.add_column(column, justify="left" if column in ("condition", "over") else "right")
    span = (soak.stopped_at or 0.0) - (soak.warm_at or 0.0)
    groups: dict[tuple[str, Transport], list[Episode]] = defaultdict(list)
    robots: dict[tuple[str, Transport], set[str]] = defaultdict(set)
    for run in soak.spec.robot_runs():
        key: tuple[str, Transport] = (run.condition, soak.transports[run.robot])
        robots[key].add(run.robot)
        groups[key].extend(
            e for e in soak.collector.episodes.get(run.robot, {}).values() if e.after_warmup
        )
    for key in sorted(groups):
        eps = groups[key]
        steps = sum(e.steps for e in eps)
        wall = sum(e.wall_time_s for e in eps)
        clock = span * len(robots[key])
        table.add_row(
            key[0],
            key[1].upper(),
            str(len(robots[key])),
            f"{steps:,}",
            f"{wall / steps * 1e3:.2f}" if steps else "—",
            f"{clock / steps * 1e3:.2f}" if steps else "—",
            f"{steps / clock:,.0f}" if clock > 0 else "—",
        )
    return table


def report(soak: Soak, console: Console) -> None:
    args = soak.args
    steps, episodes, labels = soak.collector.totals()
    console.print()
    console.print(
        f"[bold]soak done[/]: {soak.stop_reason}; {steps:,} steps, {episodes:,} episodes, "
        f"{labels:,} labels heard by the collector; wall time {soak.wall_s:,.0f} s "
        f"({soak.wall_s / 60:.1f} min) from the router's start to the last process stopped"
    )
    if soak.warm_at is not None and soak.stopped_at is not None:
        span = soak.stopped_at - soak.warm_at
        console.print(
            f"after the warm-up point ({soak.warm_steps:,} steps): {span:,.0f} s, "
            f"{(steps - soak.warm_steps) / span:,.0f} steps/s"
        )
    store = soak.folder / STORE_NAME
    size = sum(p.stat().st_size for p in store.parent.glob(store.name + "*"))
    console.print(f"recorder's store: {size / 2**20:,.0f} MiB")
    per_robot = {
        run.robot: sum(
            e.steps for e in soak.collector.episodes.get(run.robot, {}).values() if e.after_warmup
        )
        for run in soak.spec.robot_runs()
    }
    if per_robot and statistics.fmean(per_robot.values()) > 0:
        slowest = min(per_robot, key=lambda r: per_robot[r])
        share = per_robot[slowest] / statistics.fmean(per_robot.values())
        console.print(
            f"slowest robot after the warm-up point: {slowest}, {per_robot[slowest]:,} steps, "
            f"{share:.2f}x the mean robot's"
        )
    with contextlib.suppress(sqlite3.Error):
        con = sqlite3.connect(f"file:{store}?mode=ro", uri=True)
        longest = con.execute(
            "SELECT max(l.sent_at - q.sent_at) FROM labels l JOIN queries q "
            "ON q.query_id = l.query_id WHERE l.label IS NOT NULL"
        ).fetchone()[0]
        con.close()
        if longest is not None:
            console.print(f"longest wait of any query for its label (store): {longest:.3f} s")
    by_condition: dict[str, list[str]] = defaultdict(list)
    for run in soak.spec.robot_runs():
        if run.robot in soak.checkpoint_bytes:
            by_condition[run.condition].append(run.robot)
    for condition, robots in by_condition.items():
        ckpt_size = statistics.fmean(soak.checkpoint_bytes[r] for r in robots)
        rewrites = statistics.fmean(soak.checkpoints[r][0] for r in robots)
        console.print(
            f"{condition} robots' checkpoints at the end: {ckpt_size / 2**20:,.2f} MiB each, "
            f"rewritten after every one of their {rewrites:,.0f} episodes (mean): at most "
            f"{ckpt_size * rewrites * len(robots) / 2**20:,.0f} MiB written for the "
            f"{len(robots)} of them"
        )
    for when, load in soak.load.items():
        console.print(
            f"load average at the {when}: {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} "
            f"(1 / 5 / 15 min) on {os.cpu_count()} CPUs"
        )
    console.print(memory_table(soak))
    console.print(series_table(soak))
    over = [
        w.name
        for w in soak.watched.values()
        if w.service and w.start and w.end and w.end / w.start - 1 > GROWTH_TARGET
    ]
    console.print(
        f"growth target ≤ {GROWTH_TARGET:.0%} (services; the probe and the collector are the "
        "bench's own): "
        + (f"[red]{len(over)} over[/]: {', '.join(over)}" if over else "[green]all within[/]"),
        soft_wrap=True,
    )
    if soak.warm_at is not None and time.time() - soak.warm_at < SHORT_RUN_S:
        console.print(
            f"[yellow]a short run ({time.time() - soak.warm_at:.0f} s after the warm-up point): "
            "growth this early is the start-up's, not a verdict; the full soak measures it[/]",
            soft_wrap=True,
        )
    windowed_by = (
        "the summaries it sent (its last one received; no checkpoints)"
        if args.no_checkpoints
        else "its last checkpoint"
    )
    rows, notes = losses(soak)
    console.print(loss_table(rows, windowed_by))
    for note in notes:
        console.print(f"  {note}", soft_wrap=True)
    blocking = sum(sum(r.sent.values()) - sum(r.arrived.values()) for r in rows[:-1])
    console.print(
        "messages that must arrive (BLOCK), lost: "
        + ("[green]0[/]" if blocking == 0 else f"[red]{blocking:,}[/]")
        + "; step events are telemetry (DROP): a loss there is allowed by design"
    )
    if args.no_checkpoints:
        console.print(
            "  without checkpoints a robot's last summary, if lost, cannot be told from one "
            "never sent",
            style="dim",
        )
    table, drift = rtt_table(soak)
    console.print(table)
    for note in drift:
        console.print(f"  {note}")
    console.print(robot_pace_table(soak))
    console.print(
        "in episodes: the summaries' wall_time_s (acting, the step and the label round trips); "
        "wall clock: the time from the warm-up point to the stop per step, which also counts "
        "what a robot does between episodes (its checkpoint, the reset)",
        style="dim",
    )
    console.print(
        f"TLS robots and the TLS probe reach the router over TLS; the sim, the oracle and the "
        f"recorder connect over {args.services_over.upper()}, so each round trip's far leg is "
        f"{args.services_over.upper()} for both: the ratio is the cost of TLS on the robot's leg.",
        style="dim",
    )


# -- command line -------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m bench.bench_soak",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
        epilog="See the module docstring (bench/bench_soak.py) for what each number means.",
    )
    parser.add_argument("--steps", type=int, default=1_000_000, help="steps in all (1,000,000)")
    parser.add_argument("--robots", type=int, default=16, help="robots (16)")
    parser.add_argument(
        "--q-learning", type=int, help="of which Q-learning, no teacher (default: a quarter)"
    )
    parser.add_argument(
        "--services-over",
        choices=TRANSPORTS,
        default="tls",
        help="transport of the sim, the oracle, the recorder and the collector (tls)",
    )
    parser.add_argument(
        "--warmup",
        type=float,
        default=0.05,
        help="share of the steps after which memory is first sampled and round trips count (0.05)",
    )
    parser.add_argument(
        "--max-minutes", type=float, default=240.0, help="stop after this long anyway (240)"
    )
    parser.add_argument(
        "--probe-every", type=float, default=5.0, help="seconds between probe rounds (5)"
    )
    parser.add_argument(
        "--probe-steps", type=int, default=25, help="step round trips per transport a round (25)"
    )
    parser.add_argument(
        "--probe-labels", type=int, default=10, help="labels per transport a round (10)"
    )
    parser.add_argument(
        "--no-checkpoints",
        action="store_true",
        help="run the learners without --checkpoints (amps run always gives them)",
    )
    parser.add_argument(
        "--checkpoint-dir",
        type=Path,
        metavar="DIR",
        help="the learners' checkpoint folder (default: a new one on /dev/shm, removed at the "
        "end; else in the run's folder)",
    )
    parser.add_argument(
        "--keep",
        type=Path,
        metavar="DIR",
        help="keep the run's folder (logs, store, certificates) here; default: a temporary "
        "folder, removed at the end",
    )
    parser.add_argument("--probe-worker", type=Path, help=argparse.SUPPRESS)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.probe_worker is not None:
        return probe_worker(args.probe_worker)
    if args.q_learning is None:
        args.q_learning = args.robots // 4
    if args.robots < 2 or not 0 <= args.q_learning < args.robots or args.steps < args.robots:
        parser.error("give --robots ≥ 2, 0 ≤ --q-learning < --robots and --steps ≥ --robots")
    if not 0 < args.warmup < 1:
        parser.error("--warmup is a share of the steps, between 0 and 1")
    # Wide enough for the tables when the output goes to a file.
    console = Console(highlight=False, width=None if sys.stdout.isatty() else 160)
    stop_on_signals()  # SIGTERM stops the soak's processes like Ctrl-C
    if args.keep is not None:
        if args.keep.exists() and any(args.keep.iterdir()):
            parser.error(f"--keep {args.keep}: give a folder that is new or empty")
        args.keep.mkdir(parents=True, exist_ok=True)
        folder = args.keep.resolve()
    else:
        folder = Path(tempfile.mkdtemp(prefix="amps-soak-"))
    checkpoint_dir, own_checkpoints = checkpoint_folder(args, folder, parser)
    try:
        soak = run_soak(args, folder, checkpoint_dir, console)
        report(soak, console)
    except ServiceDied as exc:
        console.print(f"[red]a service died: {exc}[/]", soft_wrap=True)
        return 1
    except KeyboardInterrupt:
        console.print("[yellow]interrupted: every process the soak started is stopped[/]")
        return 130
    finally:
        if args.keep is None:
            shutil.rmtree(folder, ignore_errors=True)
        if own_checkpoints and checkpoint_dir is not None:
            shutil.rmtree(checkpoint_dir, ignore_errors=True)
    return 0


def checkpoint_folder(
    args: argparse.Namespace, folder: Path, parser: argparse.ArgumentParser
) -> tuple[Path | None, bool]:
    """Where the learners keep their checkpoints, and whether the soak removes it at the end."""
    if args.no_checkpoints:
        return None, False
    if args.checkpoint_dir is not None:
        path: Path = args.checkpoint_dir
        if path.exists() and any(path.iterdir()):
            parser.error(f"--checkpoint-dir {path}: give a folder that is new or empty")
        path.mkdir(parents=True, exist_ok=True)
        return path.resolve(), False
    shm = Path("/dev/shm")
    if shm.is_dir() and os.access(shm, os.W_OK):
        return Path(tempfile.mkdtemp(prefix="amps-soak-checkpoints-", dir=shm)), True
    return folder / "checkpoints", False


if __name__ == "__main__":
    sys.exit(main())
