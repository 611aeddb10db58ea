"""A study across three hosts on this machine: network namespaces joined by a bridge.

Namespace ``lab`` holds a bridge with 10.213.7.1/24 and runs the router, the oracle and the
results collector; ``robot-a`` (10.213.7.2) runs the sim and one robot, ``robot-b``
(10.213.7.3) two robots. The subnet exists only inside the namespaces (the veth pairs are created
directly inside them), so nothing reaches the machine's own network. TLS with the study's CA,
passwords and access control are on. A probe measures the step and label latencies across the
namespaces; the results are compared in kind with the same study run on one host.

Needs root (CAP_NET_ADMIN) and `ip netns`; skipped otherwise. Everything the test creates —
processes (by pid) and namespaces — is removed in `finally` blocks, also when it fails.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from amps.hosts import HostSpec, init_security, parse_hosts, plan_host
from amps.results import SUMMARY_FIELDS
from schemas.study import StudySpec, parse_study

pytestmark = [pytest.mark.slow, pytest.mark.e2e]

ROOT = Path(__file__).resolve().parent.parent
STUDY_FILE = ROOT / "deploy" / "studies" / "multihost.toml"
EPISODES = 20
SUBNET = "10.213.7"
PYTHON = sys.executable


def _run(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(argv), capture_output=True, text=True, timeout=30, check=False)


def _netns_unavailable() -> str | None:
    if sys.platform != "linux":
        return "network namespaces need Linux"
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "creating network namespaces needs root (CAP_NET_ADMIN)"
    name = f"amps-chk-{os.getpid()}"
    made = _run("ip", "netns", "add", name)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    _run("ip", "netns", "del", name)
    return None


@dataclass
class Net:
    """Three namespaces on one bridge: host name → (namespace, address)."""

    hosts: dict[str, tuple[str, str]] = field(default_factory=dict)

    def ns(self, host: str) -> str:
        return self.hosts[host][0]


@pytest.fixture
def net() -> Iterator[Net]:
    reason = _netns_unavailable()
    if reason:
        pytest.skip(reason)
    tag = f"{os.getpid() % 100000}"
    layout = {"lab": 1, "robot-a": 2, "robot-b": 3}
    result = Net({h: (f"amps-{tag}-{h}", f"{SUBNET}.{i}") for h, i in layout.items()})
    made: list[str] = []
    try:
        for ns, _ in result.hosts.values():
            _check(_run("ip", "netns", "add", ns))
            made.append(ns)
            _check(_run("ip", "-n", ns, "link", "set", "lo", "up"))
        lab = result.ns("lab")
        _check(_run("ip", "-n", lab, "link", "add", "br0", "type", "bridge"))
        _check(_run("ip", "-n", lab, "addr", "add", f"{SUBNET}.1/24", "dev", "br0"))
        _check(_run("ip", "-n", lab, "link", "set", "br0", "up"))
        for host in ("robot-a", "robot-b"):
            ns, address = result.hosts[host]
            port = f"p-{host[-1]}"
            _check(
                _run(
                    "ip", "-n", lab, "link", "add", port, "type", "veth",
                    "peer", "name", "eth0", "netns", ns,
                )
            )  # fmt: skip
            _check(_run("ip", "-n", lab, "link", "set", port, "master", "br0"))
            _check(_run("ip", "-n", lab, "link", "set", port, "up"))
            _check(_run("ip", "-n", ns, "addr", "add", f"{address}/24", "dev", "eth0"))
            _check(_run("ip", "-n", ns, "link", "set", "eth0", "up"))
        yield result
    finally:
        for ns in made:
            _run("ip", "netns", "del", ns)


def _check(done: subprocess.CompletedProcess[str]) -> None:
    assert done.returncode == 0, f"{' '.join(done.args)}: {done.stderr.strip()}"


class Procs:
    """Processes started in namespaces, stopped by pid (SIGTERM, then SIGKILL)."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        logs.mkdir(parents=True, exist_ok=True)
        self.children: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, ns: str, argv: list[str]) -> subprocess.Popen[bytes]:
        log = (self.logs / f"{name}.log").open("wb")
        proc = subprocess.Popen(
            ["ip", "netns", "exec", ns, *argv], stdout=log, stderr=subprocess.STDOUT, cwd=ROOT
        )  # `ip netns exec` execs the program: the pid is the program's
        self.children[name] = proc
        return proc

    def tail(self, name: str, lines: int = 15) -> str:
        path = self.logs / f"{name}.log"
        text = path.read_text(errors="replace").splitlines() if path.exists() else []
        return f"--- {name} ---\n" + "\n".join(text[-lines:])

    def tails(self) -> str:
        return "\n".join(self.tail(name) for name in self.children)

    def stop_all(self) -> None:
        for proc in self.children.values():
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for proc in self.children.values():
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5.0)


COLLECTOR = """
import json, sys, time
from pathlib import Path
from amps.results import Collector, condition_table, episode_rows, summary_rows
from schemas.messages import EpisodeSummary, FeedbackLabel, RobotStatus, TeacherPolicy
from schemas.messages import TeacherPolicyRequest
from services.bus import Bus, ZenohOptions

config, study, teacher, total, out = sys.argv[1:6]
robots = sys.argv[6:]
collector = Collector()
with Bus(ZenohOptions(mode="client", config=Path(config)), study, "launcher", "launcher") as bus:
    k = bus.keys
    bus.subscribe(k.episode("*"), EpisodeSummary, collector.on_episode)
    bus.subscribe(k.label("*", "*"), FeedbackLabel, collector.on_label)
    bus.subscribe(k.robot_status("*"), RobotStatus, collector.on_status)
    Path(out + ".ready").write_text("ready")
    deadline = time.monotonic() + 240
    while collector.episodes_done() < int(total) and time.monotonic() < deadline:
        time.sleep(0.1)
    for robot in robots:
        collector.policies[robot] = bus.request(
            k.teacher_policy(teacher, robot), TeacherPolicyRequest(robot=robot), TeacherPolicy,
            timeout=10.0,
        )
rows = episode_rows(collector)
summary = summary_rows(rows)
json.dump({"episodes": collector.episodes_done(), "labels": collector.labels_given(),
           "summary": summary, "table": condition_table(summary)}, open(out, "w"), default=str)
"""


def _study(tmp: Path) -> tuple[StudySpec, dict[str, HostSpec], dict[str, object]]:
    raw = tomllib.loads(STUDY_FILE.read_text(encoding="utf-8"))
    raw["study"]["episodes"] = EPISODES
    hosts = parse_hosts(raw.pop("hosts"), str(STUDY_FILE))
    return parse_study(raw, str(STUDY_FILE)), hosts, raw


def _wait_file(path: Path, procs: Procs, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        dead = [
            name
            for name, p in procs.children.items()
            if p.poll() is not None
            and (p.returncode != 0 or not name.startswith(("probe", "learner", "collector")))
        ]
        assert not dead, f"died: {dead}\n{procs.tails()}"
        assert time.monotonic() < deadline, f"{path.name} not written\n{procs.tails()}"
        time.sleep(0.1)


def _probe(procs: Procs, ns: str, spec: StudySpec, robot: str, config: Path) -> dict[str, object]:
    argv = [PYTHON, "-m", "amps.router", "probe", "--study", spec.study.id, "--robot", robot]
    argv += ["--config", str(config), "--steps", "300", "--labels", "100", "--json"]
    deadline = time.monotonic() + 60.0
    while True:  # the sim and the oracle may still be coming up: retry, bounded
        proc = procs.start(f"probe-{robot}", ns, argv)
        proc.wait(timeout=90)
        text = (procs.logs / f"probe-{robot}.log").read_text(errors="replace")
        lines = [line for line in text.splitlines() if line.startswith("{")]
        if proc.returncode == 0 and lines:
            result: dict[str, object] = json.loads(lines[-1])
            return result
        assert time.monotonic() < deadline, procs.tails()
        time.sleep(1.0)


def _single_host(tmp: Path, raw: dict[str, object]) -> list[dict[str, str]]:
    """The same study on one host, by `amps run` (no hosts table: loopback)."""
    study = tmp / "single.toml"
    lines = [
        f'[study]\nid = "single"\nepisodes = {EPISODES}\n',
        '[env]\nid = "amps/CautiousGrid-v0"\n',
    ]
    lines.append('[teacher]\nkind = "oracle"\npolicy = "cautious"\n')
    for group in raw["robots"]:  # type: ignore[attr-defined]
        lines.append(f'[[robots]]\ncondition = "{group["condition"]}"\ncount = {group["count"]}\n')
    study.write_text("\n".join(lines), encoding="utf-8")
    runs = tmp / "runs"
    done = subprocess.run(
        [PYTHON, "-m", "amps.cli", "run", str(study), "--runs", str(runs)],
        capture_output=True, text=True, timeout=240, cwd=ROOT, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    summary = next(runs.glob("single/*/summary.csv"))
    with summary.open(encoding="utf-8") as f:
        return list(csv.DictReader(f))


def test_study_across_three_namespaces(net: Net, tmp_path: Path) -> None:
    spec, hosts, raw = _study(tmp_path)
    assert {h: s.address for h, s in hosts.items()} == {h: a for h, (_, a) in net.hosts.items()}
    bundle = init_security(spec, hosts, tmp_path / "security")
    plans = {h: plan_host(spec, hosts, h, bundle.hosts[h], secure=True) for h in hosts}
    procs = Procs(tmp_path / "logs")
    robots = [r.robot for r in spec.robot_runs()]
    runs = {r.robot: r for r in spec.robot_runs()}
    try:
        lab = plans["lab"]
        assert lab.router is not None and lab.router.command is not None
        assert lab.router_endpoint == f"tls/{SUBNET}.1:7447"
        procs.start("router", net.ns("lab"), lab.router.command)
        for host, plan in plans.items():
            for service in plan.services:
                p = service.principal
                if p.role == "sim":
                    argv = ["--study", spec.study.id]
                elif p.role == "teacher":
                    assert spec.teacher is not None
                    argv = ["--study", spec.study.id, "--spec", spec.teacher.model_dump_json()]
                else:
                    continue  # robots start after the probe
                procs.start(
                    service.process_name,
                    net.ns(host),
                    [PYTHON, "-m", service.module, *argv, *service.zenoh_flags],
                )
        # latencies across the namespaces, as each robot host sees them
        latencies = {}
        for host, robot in (("robot-a", "policy-shaping-0"), ("robot-b", "policy-shaping-1")):
            config = next(s.config for s in plans[host].services if s.principal.name == robot)
            latencies[host] = _probe(procs, net.ns(host), spec, robot, config)
        (tmp_path / "latencies.json").write_text(json.dumps(latencies, indent=2))
        print("\nlatencies across namespaces (ms):")
        for host, result in latencies.items():
            for what in ("step", "label"):
                lat = result[what]
                assert isinstance(lat, dict)
                print(
                    f"  {host} {what:<5} n={lat['count']} median {lat['median_ms']:.2f} "
                    f"p90 {lat['p90_ms']:.2f} max {lat['max_ms']:.2f} lost {lat['lost']}"
                )
                assert lat["count"] > 0 and lat["lost"] == 0

        # the results collector on the router's host, then the robots
        assert lab.launcher_config is not None and spec.teacher is not None
        collector = tmp_path / "collector.py"
        collector.write_text(COLLECTOR, encoding="utf-8")
        out = tmp_path / "results.json"
        total = sum(r.episodes for r in spec.robot_runs())
        procs.start(
            "collector",
            net.ns("lab"),
            [PYTHON, str(collector), str(lab.launcher_config), spec.study.id,
             spec.teacher.name, str(total), str(out), *robots],
        )  # fmt: skip
        _wait_file(Path(str(out) + ".ready"), procs, 30.0)
        specs = tmp_path / "robots"
        specs.mkdir()
        for host, plan in plans.items():
            for service in plan.services:
                if service.principal.role != "robot":
                    continue
                path = specs / f"{service.principal.name}.json"
                path.write_text(runs[service.principal.name].model_dump_json(), encoding="utf-8")
                procs.start(
                    service.process_name,
                    net.ns(host),
                    [PYTHON, "-m", service.module, "--spec", str(path), *service.zenoh_flags],
                )
        _wait_file(out, procs, 240.0)
        for name in (f"learner-{r}" for r in robots):
            assert procs.children[name].wait(timeout=30) == 0, procs.tails()
        result = json.loads(out.read_text())
    finally:
        procs.stop_all()

    assert result["episodes"] == total, procs.tails()
    summary = {row["robot"]: row for row in result["summary"]}
    assert set(summary) == set(robots)
    for robot, row in summary.items():
        assert int(row["episodes"]) == EPISODES
        if runs[robot].condition == "q_learning":
            assert float(row["labels"]) == 0
        else:
            assert float(row["labels"]) > 0
    # equal in kind to the same study on one host: same fields, same robots, same shape
    single = _single_host(tmp_path, raw)
    assert {r["robot"] for r in single} == set(robots)
    assert set(single[0]) == set(SUMMARY_FIELDS) <= set(result["summary"][0])
    single_labels = {r["robot"]: float(r["labels"]) > 0 for r in single}
    assert single_labels == {r: float(summary[r]["labels"]) > 0 for r in robots}
    assert {row["condition"] for row in result["table"]} == {"policy_shaping", "q_learning"}
