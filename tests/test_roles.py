"""One role registry (schemas/roles.py): the launcher's plan, the hosts planner, the security
material and the `amps` command all take each role's program, process name and bus role from
it, and no other module states them."""

from __future__ import annotations

import re
from pathlib import Path
from typing import get_args

import pytest

from amps import cli, security
from amps.hosts import plan_host, write_insecure_configs
from amps.launcher import Launcher
from schemas import roles
from schemas.study import HostSpec, ServiceRole, StudySpec, parse_study

ROOT = Path(__file__).resolve().parents[1]


def study(hosts: dict[str, HostSpec] | None = None) -> StudySpec:
    raw = {
        "study": {"id": "r"},
        "teacher": {"name": "tutor"},
        "trainer": {"name": "fitter"},
        "robots": [{"condition": "active_amps", "count": 2}, {"condition": "q_learning"}],
    }
    spec = parse_study(raw)
    return spec if hosts is None else spec.model_copy(update={"hosts": hosts})


def test_security_principals_are_the_registrys_roles_with_its_names() -> None:
    assert tuple(roles.ROLES) == security.ROLES
    principals = security.study_principals(study())
    assert [p.role for p in principals] == sorted(
        (p.role for p in principals), key=list(roles.ROLES).index
    )
    for p in principals:
        fixed = roles.ROLES[p.role].name
        assert fixed is None or p.name == fixed
    assert {p.user for p in principals} >= {"teacher.tutor", "trainer.fitter", "sim.sim"}
    # a host runs every role with a program but the robots' (placed one by one)
    with_program = {r for r, info in roles.ROLES.items() if info.program and r != "robot"}
    assert set(get_args(ServiceRole)) == with_program


def test_the_launchers_plan_comes_from_the_registry(tmp_path: Path) -> None:
    spec = study()
    launcher = Launcher(spec, None, tmp_path)
    plan = launcher.local_plan("tcp/127.0.0.1:7450")
    principals = [p for p in security.study_principals(spec) if p.role != "launcher"]
    assert sorted((s.role, s.name) for s in plan) == sorted((p.role, p.name) for p in principals)
    for service in plan:
        assert service.process == roles.process_name(service.role, service.name)
        argv = launcher.service_argv(service.role, service.name, tmp_path)
        assert argv[argv.index("-m") + 1] == roles.module(service.role)
    assert [s.process for s in plan if s.role == "robot"] == [
        "learner-active-amps-0",
        "learner-active-amps-1",
        "learner-q-learning-0",
    ]


def test_the_hosts_plan_comes_from_the_registry(tmp_path: Path) -> None:
    hosts = {
        "lab": HostSpec(address="127.0.0.1", router=True, services=["teacher", "recorder"]),
        "bench": HostSpec(address="127.0.0.2", services=["sim", "trainer"], robots=["*"]),
    }
    spec = study(hosts)
    write_insecure_configs(spec, hosts, tmp_path)
    for host in hosts:
        plan = plan_host(spec, hosts, host, tmp_path / "hosts" / host, secure=False)
        for service in plan.services:
            p = service.principal
            assert service.module == roles.module(p.role)
            assert service.process_name == roles.process_name(p.role, p.name)
        order = [list(roles.ROLES).index(s.principal.role) for s in plan.services]
        assert order == sorted(order)
        assert sorted(plan.wait_for) == sorted(
            f"{roles.bus_role(p.role)}/{p.name}"
            for p in security.study_principals(spec)
            if p.role != "robot"
        )


def test_the_amps_service_commands_are_the_registrys_programs() -> None:
    parser = cli.build_parser()
    commands = parser._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    for program in roles.PROGRAMS:
        assert program.command in commands
    assert [p.command for p in roles.PROGRAMS] == [
        "recorder",
        "sim",
        "oracle",
        "trainer",
        "learner",
        "console",
    ]


@pytest.mark.parametrize("program", roles.PROGRAMS, ids=lambda p: p.command)
def test_no_other_module_names_a_services_program(program: roles.Program) -> None:
    """The map from roles to programs, process names and bus roles is stated once."""
    pattern = re.compile(rf"[\"']{re.escape(program.module)}[\"']|f?[\"']learner-")
    for folder in ("amps", "schemas"):
        for path in (ROOT / folder).glob("*.py"):
            if path.name != "roles.py":
                assert not pattern.search(path.read_text(encoding="utf-8")), path


def test_a_role_name_is_checked() -> None:
    assert roles.as_role("robot") == "robot"
    with pytest.raises(ValueError, match="no role 'learner'"):
        roles.as_role("learner")
    with pytest.raises(ValueError, match="names each robot"):
        roles.fixed_name("robot")
