"""One host's plan: the router where it runs, and every configuration file it needs named when
the host's folder lacks it."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from amps.hosts import HostsError, plan_host, write_insecure_configs
from schemas.study import HostSpec, parse_study

HOSTS = {
    "lab": HostSpec(address="127.0.0.1", router=True, services=["teacher", "recorder"]),
    "bench": HostSpec(address="127.0.0.2", router_command="zenohd", services=["sim"], robots=["*"]),
}
SPEC = parse_study({"study": {"id": "h"}, "robots": [{"condition": "policy_shaping"}]})


def test_the_router_runs_on_its_host_as_its_command_says(tmp_path: Path) -> None:
    write_insecure_configs(SPEC, HOSTS, tmp_path)
    lab = plan_host(SPEC, HOSTS, "lab", tmp_path / "hosts" / "lab", secure=False)
    assert lab.router is not None and lab.router.command is not None
    assert lab.router.command[:3] == [sys.executable, "-m", "amps.router"]
    assert lab.router.endpoint == "tcp/127.0.0.1:7447" and lab.collects_results
    bench = plan_host(SPEC, HOSTS, "bench", tmp_path / "hosts" / "bench", secure=False)
    assert bench.router is None and not bench.collects_results
    assert bench.robots == ["policy-shaping-0"]


@pytest.mark.parametrize("secure", [False, True])
def test_missing_configuration_files_are_named(tmp_path: Path, secure: bool) -> None:
    with pytest.raises(HostsError) as caught:
        plan_host(SPEC, HOSTS, "lab", tmp_path, secure=secure)
    text = str(caught.value)
    assert text.startswith("host lab: configuration files missing: ")
    names = ("teacher.oracle.json5", "recorder.recorder.json5", "launcher.launcher.json5")
    for name in (*names, "router.json5"):
        assert str(tmp_path / "zenoh" / name) in text
    assert ("amps security init" in text) == secure


def test_the_bundle_holds_each_placed_services_spec_file(tmp_path: Path) -> None:
    from amps.hosts import init_security
    from schemas.study import RobotRun, SimRun, TeacherRun

    spec = SPEC.model_copy(update={"hosts": HOSTS})
    bundle = init_security(spec, HOSTS, tmp_path)
    lab, bench = bundle.hosts["lab"], bundle.hosts["bench"]
    teacher = TeacherRun.model_validate_json((lab / "specs" / "oracle.json").read_text())
    assert teacher == spec.teacher_run()
    assert SimRun.model_validate_json((bench / "specs" / "sim.json").read_text()) == SimRun(
        study="h"
    )
    robot = RobotRun.model_validate_json((bench / "robots" / "policy-shaping-0.json").read_text())
    assert robot == spec.robot_runs()[0]
    assert not (lab / "specs" / "recorder.json").exists()  # its store is the host's to choose


def test_every_systemd_unit_reads_a_spec_file_the_bundle_writes(tmp_path: Path) -> None:
    """deploy/systemd's units start each service from its part of the study: each file a unit
    names under $AMPS_CONF is one `amps security init` writes into the host's folder."""
    import re

    from amps.hosts import init_security

    hosts = {
        "lab": HostSpec(
            address="127.0.0.1", router=True, services=["sim", "teacher", "trainer", "recorder"]
        ),
        "bench": HostSpec(address="127.0.0.2", robots=["*"]),
    }
    spec = parse_study(
        {"study": {"id": "h"}, "robots": [{"condition": "active_amps"}], "hosts": hosts}
    )
    bundle = init_security(spec, hosts, tmp_path)
    units = sorted((Path(__file__).parents[1] / "deploy" / "systemd").glob("*.service"))
    named = {
        unit.name: re.findall(r'--spec "\$AMPS_CONF/([^"]+)"', unit.read_text()) for unit in units
    }
    for unit in ("amps-sim.service", "amps-oracle.service", "amps-trainer.service"):
        [path] = named[unit]
        assert (bundle.hosts["lab"] / path).is_file(), (unit, path)
    [robot] = named["amps-learner@.service"]
    assert (bundle.hosts["bench"] / robot.replace("%i", "active-amps-0")).is_file()


def test_robots_across_hosts_wait_for_an_outside_teacher_however_long(tmp_path: Path) -> None:
    spec = parse_study(
        {
            "study": {"id": "h"},
            "teacher": {"kind": "external", "name": "tablet"},
            "robots": [{"condition": "policy_shaping"}],
        }
    )
    write_insecure_configs(spec, HOSTS, tmp_path)
    bench = plan_host(spec, HOSTS, "bench", tmp_path / "hosts" / "bench", secure=False)
    assert bench.joins == ["teacher/tablet"]
    assert "teacher/tablet" not in bench.wait_for and "sim/sim" in bench.wait_for
    own = plan_host(SPEC, HOSTS, "bench", tmp_path / "hosts" / "bench", secure=False)
    assert own.joins == [] and "teacher/oracle" in own.wait_for


def test_a_robot_waits_for_an_outside_program_until_it_joins() -> None:
    from services.learner.service import wait_for_joins

    class Bus:
        name = "r0"

        def __init__(self) -> None:
            self.rounds: list[set[str]] = []

        def wait_alive(self, needed: set[str], timeout: float) -> set[str]:
            self.rounds.append(set(needed))
            return set() if len(self.rounds) == 3 else set(needed)

    bus = Bus()
    wait_for_joins(bus, {"teacher/tablet"}, notice_s=0.0)  # type: ignore[arg-type]
    assert bus.rounds == [{"teacher/tablet"}] * 3
    wait_for_joins(bus, set())  # type: ignore[arg-type]
    assert len(bus.rounds) == 3
