"""The study's security: certificates, access rules, and bad actors against a TLS router.

Everything runs on loopback: an in-process router (`amps.router.run_router`) with the router
configuration `amps.hosts.init_security` writes, and in-process client sessions opened through
`Bus` with the per-role configuration files, as the services open them.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from amps import security
from amps.hosts import (
    HostsError,
    HostSpec,
    InsecureStudyError,
    check_security,
    init_security,
    load_study_with_hosts,
    place,
    plan_host,
    write_insecure_configs,
)
from amps.router import router_config, run_router
from schemas.messages import (
    EnvDescribeRequest,
    EnvDescription,
    EnvResetReply,
    EnvResetRequest,
    EnvStepReply,
    EnvStepRequest,
    FeedbackLabel,
    StepEvent,
)
from schemas.study import StudySpec, parse_study
from services.bus import Bus, RequestTimeout, ZenohOptions
from services.sim.service import serve
from tests.endpoints import on_tcp_port
from tests.helpers import WAIT_S, wait_for, wait_sim, wait_subscribed, wait_until

ROOT = Path(__file__).resolve().parent.parent

STUDY = {
    "study": {"id": "sec"},
    "teacher": {},
    "robots": [{"condition": "policy_shaping", "count": 2, "id": "r"}],
}


def _spec() -> StudySpec:
    return parse_study(STUDY)


def _hosts(port: int) -> dict[str, HostSpec]:
    return {
        "lab": HostSpec(address="127.0.0.1", router=True, router_port=port, services=["teacher"]),
        "robot-a": HostSpec(address="127.0.0.1", services=["sim"], robots=["r-0"]),
        "robot-b": HostSpec(address="127.0.0.1", robots=["r-1"]),
    }


# -- certificates -------------------------------------------------------------------------------


def test_host_certificates_chain_to_the_study_ca(tmp_path: Path) -> None:
    ca = security.create_ca(tmp_path / "ca", "sec")
    cert = security.issue_host_certificate(ca, tmp_path / "h", "robot-a", ["10.213.7.2", "ra.lab"])
    security.verify_certificate(ca.certificate, cert.certificate)
    host = x509.load_pem_x509_certificate(cert.certificate.read_bytes())
    assert host.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "robot-a"
    san = host.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["robot-a", "ra.lab"]
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["10.213.7.2"]
    constraints = host.extensions.get_extension_for_class(x509.BasicConstraints)
    assert constraints.critical and not constraints.value.ca
    usage = host.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert set(usage) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
    root = x509.load_pem_x509_certificate(ca.certificate.read_bytes())
    ca_constraints = root.extensions.get_extension_for_class(x509.BasicConstraints)
    assert ca_constraints.critical and ca_constraints.value.ca
    assert ca_constraints.value.path_length == 0
    assert host.issuer == root.subject
    assert (cert.key.stat().st_mode & 0o777) == 0o600
    assert (ca.key.stat().st_mode & 0o777) == 0o600
    other = security.create_ca(tmp_path / "other", "sec")
    with pytest.raises(security.SecurityError):
        security.verify_certificate(other.certificate, cert.certificate)


# -- access rules -------------------------------------------------------------------------------


def _ingress(acl: dict[str, object], user: str) -> list[tuple[set[str], list[str]]]:
    policy = next(p for p in acl["policies"] if p["id"] == user)  # type: ignore[attr-defined]
    rules = {r["id"]: r for r in acl["rules"]}  # type: ignore[attr-defined]
    return [
        (set(rules[r]["messages"]), rules[r]["key_exprs"])
        for r in policy["rules"]
        if "ingress" in rules[r]["flows"]
    ]


def _may(acl: dict[str, object], user: str, message: str) -> set[str]:
    return {k for messages, keys in _ingress(acl, user) if message in messages for k in keys}


def test_acl_confines_each_role() -> None:
    spec = _spec()
    placement = place(spec, _hosts(7447))
    principals = security.study_principals(spec, placement.by_user)
    acl = security.acl_config(spec, principals, bind_hosts=True)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    users = {s["id"]: s for s in acl["subjects"]}
    assert set(users) == {
        "sim.sim",
        "teacher.oracle",
        "recorder.recorder",
        "launcher.launcher",
        "robot.r-0",
        "robot.r-1",
    }
    assert users["robot.r-1"]["cert_common_names"] == ["robot-b"]
    assert "cert_common_names" not in users["recorder.recorder"]  # not placed
    assert _may(acl, "robot.r-0", "put") == {"amps/sec/robot/r-0/**", "amps/sec/errors/r-0"}
    assert _may(acl, "robot.r-0", "query") == {
        "amps/sec/sim/r-0/**",
        "amps/sec/collector/*/receipt/r-0",
    }
    assert _may(acl, "recorder.recorder", "reply") == {"amps/sec/collector/recorder/receipt/**"}
    assert _may(acl, "robot.r-0", "reply") == set()
    assert _may(acl, "robot.r-0", "declare_queryable") == set()
    assert _may(acl, "sim.sim", "reply") == {"amps/sec/sim/**"}
    assert _may(acl, "sim.sim", "put") == {"amps/sec/errors/sim"}
    # only teachers publish under teacher/ (labels, grants)
    for p in principals:
        teacherish = {k for k in _may(acl, p.user, "put") if "/teacher/" in k}
        assert bool(teacherish) == (p.role == "teacher"), p.user
        sim_answers = _may(acl, p.user, "reply") & {"amps/sec/sim/**"}
        assert bool(sim_answers) == (p.role == "sim"), p.user


def test_placement_errors_name_the_problem() -> None:
    spec = _spec()
    hosts = _hosts(7447)
    with pytest.raises(HostsError, match="r-1 is placed on no host"):
        place(spec, {**hosts, "robot-b": HostSpec(address="127.0.0.1")})
    with pytest.raises(HostsError, match="several hosts"):
        place(spec, {**hosts, "x": HostSpec(address="127.0.0.2", robots=["r-*"])})
    with pytest.raises(HostsError, match="router"):
        place(spec, {**hosts, "x": HostSpec(address="127.0.0.2", router=True)})


def test_shipped_multihost_study_plans_per_host(tmp_path: Path) -> None:
    spec, hosts = load_study_with_hosts(ROOT / "deploy" / "studies" / "multihost.toml")
    assert hosts is not None
    write_insecure_configs(spec, hosts, tmp_path)
    plans = {h: plan_host(spec, hosts, h, tmp_path / "hosts" / h, secure=False) for h in hosts}
    assert plans["lab"].router is not None and plans["lab"].collects_results
    assert [s.process_name for s in plans["lab"].services] == ["recorder", "oracle"]
    assert [s.process_name for s in plans["robot-a"].services] == [
        "sim",
        "learner-policy-shaping-0",
    ]
    assert plans["robot-b"].robots == ["policy-shaping-1", "q-learning-0"]
    assert plans["robot-b"].router is None and not plans["robot-b"].collects_results
    assert plans["robot-b"].router_endpoint == "tcp/10.213.7.1:7447"
    flags = plans["robot-b"].services[0].zenoh_flags
    assert flags[:3] == ["--mode", "client", "--config"]
    conf = json.loads(Path(flags[3]).read_text().split("\n", 2)[2])
    assert conf["scouting"]["multicast"]["enabled"] is False
    with pytest.raises(HostsError, match="no host 'nowhere'"):
        plan_host(spec, hosts, "nowhere", tmp_path, secure=False)


def test_multi_host_study_refuses_to_start_without_security(tmp_path: Path) -> None:
    spec, hosts = load_study_with_hosts(ROOT / "deploy" / "studies" / "multihost.toml")
    with pytest.raises(InsecureStudyError, match="--insecure"):
        check_security(spec, hosts, tmp_path, insecure=False)
    decision = check_security(spec, hosts, None, insecure=True)
    assert not decision.secure and decision.warning and "INSECURE" in decision.warning
    assert check_security(spec, None, None, insecure=False).secure is False  # one machine
    (tmp_path / "host.pem").write_text("x")
    assert check_security(spec, hosts, tmp_path, insecure=False).secure


def test_shipped_zenoh_templates_parse() -> None:
    files = sorted((ROOT / "deploy" / "zenoh").glob("*.json5"))
    assert {f.name for f in files} >= {"router.json5", "robot-host.json5", "teacher-host.json5"}
    for path in files:
        conf = zenoh.Config.from_file(str(path))
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False, path


# -- bad actors against a TLS router ------------------------------------------------------------


@dataclass
class Deployment:
    spec: StudySpec
    folders: dict[str, Path]
    endpoint: str

    def config(self, host: str, user: str) -> Path:
        return self.folders[host] / "zenoh" / f"{user}.json5"

    def bus(self, host: str, user: str, role: str, name: str) -> Bus:
        options = ZenohOptions(mode="client", config=self.config(host, user))
        return Bus(options, self.spec.study.id, role, name)

    def variant(self, tmp: Path, host: str, user: str, drop: str) -> Path:
        """A copy of a user's configuration without its password ('usrpwd') or certificate."""
        conf = json.loads(self.config(host, user).read_text().split("\n", 2)[2])
        if drop == "usrpwd":
            del conf["transport"]["auth"]
        else:
            tls = conf["transport"]["link"]["tls"]
            for key in ("connect_certificate", "connect_private_key", "enable_mtls"):
                del tls[key]
        path = tmp / f"{user}-{drop}.json5"
        path.write_text(json.dumps(conf))
        return path


@pytest.fixture(scope="module")
def deployment(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Deployment]:
    tmp = tmp_path_factory.mktemp("security")
    spec = _spec()
    stop = threading.Event()

    def start(port: int) -> Deployment:
        bundle = init_security(spec, _hosts(port), tmp / f"bundle-{port}")
        config = router_config(bundle.hosts["lab"] / "zenoh" / "router.json5")
        failed: list[zenoh.ZError] = []

        def serve_router() -> None:
            try:
                run_router(config, stop)
            except zenoh.ZError as exc:  # its port, say
                failed.append(exc)

        router = threading.Thread(target=serve_router, daemon=True)
        router.start()

        def stop_router() -> None:
            stop.set()
            router.join(timeout=10)

        hold.callback(stop_router)
        launcher = bundle.hosts["lab"] / "zenoh" / "launcher.launcher.json5"

        def up() -> bool:  # once a client gets in, or the router has failed
            if not router.is_alive():
                return True
            with contextlib.suppress(zenoh.ZError):
                _open(launcher).close()
                return True
            return False

        wait_until(up, "the study's router", timeout=WAIT_S)
        if failed:
            raise failed[0]
        assert router.is_alive(), "the router stopped by itself"
        return Deployment(spec, bundle.hosts, f"tls/127.0.0.1:{port}")

    with contextlib.ExitStack() as hold:
        yield on_tcp_port(hold, start)


def _open(path: Path) -> zenoh.Session:
    """A session opened with `path`; a refused one fails after 2 s rather than the 30 s a
    client otherwise waits for its router."""
    conf = zenoh_config_of(path)
    conf.insert_json5("connect/timeout_ms", "2000")
    return zenoh.open(conf)


def zenoh_config_of(path: Path) -> zenoh.Config:
    from services.bus.config import zenoh_config

    return zenoh_config(ZenohOptions(mode="client", config=path))


@contextlib.contextmanager
def _buses(*buses: Bus) -> Iterator[None]:
    try:
        yield
    finally:
        for bus in buses:
            with contextlib.suppress(Exception):
                bus.close()


def test_session_without_credentials_is_refused(deployment: Deployment, tmp_path: Path) -> None:
    for drop in ("usrpwd", "certificate"):
        path = deployment.variant(tmp_path, "robot-a", "robot.r-0", drop)
        with pytest.raises(zenoh.ZError):
            _open(path).close()
    plain = tmp_path / "plain.json5"  # no TLS at all: the router speaks only TLS
    tcp = deployment.endpoint.replace("tls/", "tcp/")
    plain.write_text(json.dumps(security.client_config([tcp])))
    with pytest.raises(zenoh.ZError):
        _open(plain).close()


def _collect(bus: Bus, key: str) -> list[FeedbackLabel]:
    got: list[FeedbackLabel] = []
    bus.subscribe(key, FeedbackLabel, lambda m, _k: got.append(m))
    return got


def _through(sender: Bus, receiver: Bus) -> None:
    """Wait until everything `sender` sent so far has passed the router to `receiver`, or been
    refused there: a marker `sender` may send (on its errors key), sent after it, arrives at
    `receiver` (one link each way, each in order)."""
    key = sender.keys.errors(sender.name)
    seen = threading.Event()
    marker = receiver.session.declare_subscriber(key, lambda _sample: seen.set())
    try:
        wait_subscribed(sender, key)
        sender.session.put(key, b"marker")
        assert seen.wait(WAIT_S), f"{sender.name}'s marker did not reach {receiver.name}"
    finally:
        marker.undeclare()


def test_only_teachers_publish_labels(deployment: Deployment) -> None:
    d = deployment
    r0 = d.bus("robot-a", "robot.r-0", "learner", "r-0")
    r1 = d.bus("robot-b", "robot.r-1", "learner", "r-1")
    teacher = d.bus("lab", "teacher.oracle", "teacher", "oracle")
    with _buses(r0, r1, teacher):
        got = _collect(r0, r0.keys.label("*", "r-0"))
        key = r0.keys.label("oracle", "r-0")
        for sender in (r1, teacher):  # r1 too: its label is sent, and refused by the router
            wait_subscribed(sender, key)
        fake = FeedbackLabel(robot="r-0", teacher="oracle", state=0, action=0, label=1)
        r1.publish(key, fake.model_copy(update={"label_id": "from-robot"}))
        teacher.publish(key, fake.model_copy(update={"label_id": "from-teacher"}))
        _through(r1, r0)
        wait_for(lambda: got)
        assert [m.label_id for m in got] == ["from-teacher"]


def test_robot_cannot_publish_another_robots_step(deployment: Deployment) -> None:
    d = deployment
    r0 = d.bus("robot-a", "robot.r-0", "learner", "r-0")
    r1 = d.bus("robot-b", "robot.r-1", "learner", "r-1")
    watcher = d.bus("lab", "launcher.launcher", "launcher", "launcher")
    with _buses(r0, r1, watcher):
        got: list[str] = []
        watcher.subscribe(watcher.keys.step_event("*"), StepEvent, lambda _m, k: got.append(k))
        for sender in (r0, r1):
            wait_subscribed(sender, sender.keys.step_event("r-0"))
        event = StepEvent(
            robot="r-0", episode=0, step=0, total_steps=0, state=0, action=0, reward=0.0,
            next_state=1, terminated=False, truncated=False,
        )  # fmt: skip
        r1.publish(r1.keys.step_event("r-0"), event)
        r0.publish(r0.keys.step_event("r-0"), event)
        _through(r1, watcher)
        wait_for(lambda: got)
        assert got == ["amps/sec/robot/r-0/step"]


def test_only_the_sim_answers_steps(deployment: Deployment) -> None:
    d = deployment
    r0 = d.bus("robot-a", "robot.r-0", "learner", "r-0")
    r1 = d.bus("robot-b", "robot.r-1", "learner", "r-1")
    with _buses(r0, r1):
        rogue = EnvStepReply(robot="r-0", state=7, reward=99.0, terminated=True, truncated=False)
        r1.serve(r1.keys.sim("r-0", "step"), EnvStepRequest, lambda _m, _k: rogue)
        _through(r1, r0)  # the router has had (and refused) r1's queryable
        with pytest.raises(RequestTimeout):
            r0.request(r0.keys.sim("r-0", "step"), EnvStepRequest(robot="r-0", action=0),
                       EnvStepReply, timeout=1.0)  # fmt: skip
        # the real sim, over the same TLS router: a robot session works end to end
        sim_bus = d.bus("robot-a", "sim.sim", "sim", "sim")
        with _buses(sim_bus):
            simulator = serve(sim_bus)
            try:
                wait_sim(r0, "r-0")
                described = r0.request(
                    r0.keys.sim("r-0", "describe"),
                    EnvDescribeRequest(robot="r-0", env_id="amps/CautiousGrid-v0", seed=0),
                    EnvDescription,
                )
                assert described.n_actions > 0
                r0.request(r0.keys.sim("r-0", "reset"), EnvResetRequest(robot="r-0"), EnvResetReply)
                reply = r0.request(
                    r0.keys.sim("r-0", "step"), EnvStepRequest(robot="r-0", action=0), EnvStepReply
                )
                assert reply.reward != 99.0
                # and a robot cannot drive another robot's slot
                with pytest.raises(RequestTimeout):
                    r1.request(r1.keys.sim("r-0", "describe"),
                               EnvDescribeRequest(robot="r-0", env_id="amps/CautiousGrid-v0"),
                               EnvDescription, timeout=1.0)  # fmt: skip
            finally:
                simulator.close()


def test_user_bound_to_its_host_certificate(deployment: Deployment, tmp_path: Path) -> None:
    """The teacher's password used from a robot host's certificate gets it nowhere."""
    d = deployment
    conf = json.loads(d.config("lab", "teacher.oracle").read_text().split("\n", 2)[2])
    robot_conf = json.loads(d.config("robot-a", "robot.r-0").read_text().split("\n", 2)[2])
    conf["transport"]["link"] = robot_conf["transport"]["link"]
    path = tmp_path / "teacher-on-robot.json5"
    path.write_text(json.dumps(conf))
    r0 = d.bus("robot-a", "robot.r-0", "learner", "r-0")
    impostor = Bus(ZenohOptions(mode="client", config=path), "sec", "teacher", "oracle")
    teacher = d.bus("lab", "teacher.oracle", "teacher", "oracle")  # the real one, on its host
    with _buses(r0, impostor, teacher):
        got = _collect(r0, r0.keys.label("*", "r-0"))
        key = r0.keys.label("oracle", "r-0")
        wait_subscribed(teacher, key)
        fake = FeedbackLabel(robot="r-0", teacher="oracle", state=0, action=0, label=1)
        impostor.publish(key, fake)
        # The real teacher's label, sent after, arrives (r0 hears labels); a grace for the
        # impostor's, which nothing the impostor may send can follow: that may only pass.
        teacher.publish(key, fake.model_copy(update={"label_id": "real"}))
        wait_for(lambda: got)
        time.sleep(0.5)
        assert [m.label_id for m in got] == ["real"]
