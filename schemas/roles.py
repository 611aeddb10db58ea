"""The roles of a study, in one place: what each runs, under which name it is on the bus and
at the router, and what `amps run` calls its process.

The launcher's plans (`amps/launcher.py`), the hosts planner (`amps/hosts.py`), the security
material (`amps/security.py`: one user per role instance), the `amps` command's service commands
(`amps/cli.py`) and the services' own sessions all read it from here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Role = Literal["sim", "teacher", "trainer", "recorder", "robot", "launcher"]
"""What a session does in a study: its user at the router is ``<role>.<name>``."""


@dataclass(frozen=True)
class Program:
    """A service program: `amps COMMAND` or `python -m MODULE`."""

    command: str
    """Its `amps` command, and the name of its process (and log file) in `amps run`."""
    module: str
    """The module `python -m` runs."""
    help: str
    """The `amps` command's one-line help."""


@dataclass(frozen=True)
class RoleInfo:
    """One role of a study."""

    role: Role
    bus_role: str
    """The role it declares its liveliness token under (`Keys.alive(bus_role, name)`)."""
    program: Program | None
    """The program `amps run` starts for it (None: the launcher's own session)."""
    name: str | None = None
    """The name of a role with one instance of its own name; None: the study names it (the
    teacher, the trainer) or each instance (robots)."""
    per_instance: bool = False
    """One process per instance, named after it (``learner-<robot id>``)."""


ROLES: dict[Role, RoleInfo] = {
    info.role: info
    for info in (
        RoleInfo(
            "recorder",
            "recorder",
            Program(
                "recorder",
                "services.recorder",
                "record every message of a study (the recorder service)",
            ),
            name="recorder",
        ),
        RoleInfo(
            "sim",
            "sim",
            Program("sim", "services.sim", "serve environments (the simulator service)"),
            name="sim",
        ),
        RoleInfo(
            "teacher",
            "teacher",
            Program(
                "oracle", "services.oracle", "answer as a scripted teacher (the oracle service)"
            ),
        ),
        RoleInfo(
            "trainer",
            "trainer",
            Program(
                "trainer", "services.trainer", "train the feedback model (the trainer service)"
            ),
        ),
        RoleInfo("launcher", "launcher", None, name="launcher"),
        RoleInfo(
            "robot",
            "learner",
            Program("learner", "services.learner", "run one robot (the learner service)"),
            per_instance=True,
        ),
    )
}
"""Every role, in the order a host starts its services: the recorder first, so that it records
the others from their start (the launcher's session is its own)."""

CONSOLE = Program(
    "console", "services.teacher_console", "teach the robots from a terminal (the teacher console)"
)
"""The teacher role's program when a person teaches: the console, on the launcher's terminal."""

PROGRAMS: tuple[Program, ...] = (
    *(info.program for info in ROLES.values() if info.program is not None),
    CONSOLE,
)
"""Every service program, as the `amps` command lists them."""


def bus_role(role: Role) -> str:
    """The role a session of `role` declares its liveliness token under."""
    return ROLES[role].bus_role


def fixed_name(role: Role) -> str:
    """The one name of a role whose instance has its own name (the sim, the recorder, the
    launcher)."""
    name = ROLES[role].name
    if name is None:
        raise ValueError(f"the study names each {role}")
    return name


def process_name(role: Role, name: str) -> str:
    """What `amps run` calls the process of the `role` session `name` (and its log file)."""
    program = ROLES[role].program
    if program is None:
        raise ValueError(f"no process of its own for the {role}")
    return f"{program.command}-{name}" if ROLES[role].per_instance else program.command


def module(role: Role) -> str:
    """The module `python -m` runs for `role`."""
    program = ROLES[role].program
    if program is None:
        raise ValueError(f"no program for the {role}")
    return program.module


def as_role(text: str) -> Role:
    """`text` as a role; ValueError when it names none."""
    for role in ROLES:
        if role == text:
            return role
    raise ValueError(f"no role {text!r}; the roles are {', '.join(ROLES)}")
