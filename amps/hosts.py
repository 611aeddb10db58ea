"""Studies across hosts: which service runs where, with which Zenoh configuration.

A study file may carry a ``[hosts]`` table, one entry per machine::

    [hosts.lab]
    address = "10.213.7.1"      # where the other hosts reach it; goes in its certificate
    router = true               # the study's Zenoh router runs here
    services = ["teacher"]

    [hosts.robot-a]
    address = "10.213.7.2"
    services = ["sim"]
    robots = ["policy-shaping-0"]

    [hosts.robot-b]
    address = "10.213.7.3"
    robots = ["policy-shaping-*"]   # robot ids, or shell patterns of them

Every service connects to the router as a Zenoh client (so that all of its traffic passes the
router's access control). `amps run STUDY --host NAME` starts the router if NAME has it, then
the services placed on NAME; the router's host also collects the study's results.

Everything here is pure, except `load_study_with_hosts` (reads the file), `init_security` and
`write_insecure_configs` (write the configuration bundles).
"""

from __future__ import annotations

import argparse
import fnmatch
import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from amps import security
from amps.security import Principal
from schemas import roles
from schemas.keys import check_id
from schemas.study import (
    HostSpec,
    ServiceRole,
    StudyFileError,
    StudySpec,
    format_validation_error,
    load_study,
)

log = logging.getLogger(__name__)


class HostsError(ValueError):
    """A ``[hosts]`` table that does not place the study's services; the message says why."""


class InsecureStudyError(RuntimeError):
    """A study across hosts without its security material, and no --insecure."""


def parse_hosts(raw: Any, source: str = "study") -> dict[str, HostSpec]:
    """Validate a ``hosts`` table; StudyFileError names the file and every bad field."""
    if not isinstance(raw, dict) or not raw:
        raise StudyFileError(f"{source}: hosts: give one [hosts.NAME] table per machine")
    hosts: dict[str, HostSpec] = {}
    problems: list[str] = []
    for name, value in raw.items():
        try:
            check_id(name, "host name")
            hosts[name] = HostSpec.model_validate(value)
        except ValidationError as exc:
            problems.extend(
                line.replace("  ", f"  hosts.{name}.", 1)
                for line in format_validation_error(exc, source).splitlines()[1:]
            )
        except ValueError as exc:
            problems.append(f"  hosts.{name}: {exc}")
    if problems:
        raise StudyFileError("\n".join([f"{source}: {len(problems)} problem(s):", *problems]))
    return hosts


def load_study_with_hosts(path: Path) -> tuple[StudySpec, dict[str, HostSpec] | None]:
    """Read a study file and check that its ``hosts`` table places every service."""
    spec = load_study(path)
    if spec.hosts is not None:
        try:
            place(spec, spec.hosts)
        except HostsError as exc:
            raise StudyFileError(f"{path}: hosts: {exc}") from None
    return spec, spec.hosts


# -- placement ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Placement:
    """Where everything of a study runs."""

    router_host: str
    """The host of the study's router (it also collects the results)."""
    by_user: dict[str, str]
    """Each principal's user name (`Principal.user`) → its host."""

    def host_of(self, principal: Principal) -> str:
        return self.by_user[principal.user]


def _one_host(
    hosts: dict[str, HostSpec], role: ServiceRole, required: bool, outside: bool = False
) -> str | None:
    """The host `role` is placed on; with `outside`, an outside program takes the role and
    joins from that host (its security folder holds the program's configuration)."""
    found = [name for name, h in hosts.items() if role in h.services]
    if len(found) > 1:
        raise HostsError(f"the {role} is placed on several hosts ({', '.join(found)}): pick one")
    if required and not found and outside:
        raise HostsError(
            f"no host is given the {role}, which an outside program takes: add {role!r} to the "
            "services of the host it joins from (its configuration is written there)"
        )
    if required and not found:
        raise HostsError(f"no host runs the {role}: add it to one host's services")
    return found[0] if found else None


def place(spec: StudySpec, hosts: dict[str, HostSpec]) -> Placement:
    """Check that the hosts run the study's services exactly once each, and say where."""
    routers = [name for name, h in hosts.items() if h.router]
    if len(routers) != 1:
        raise HostsError(
            f"exactly one host needs `router = true` (found {len(routers)}: "
            f"{', '.join(routers) or 'none'})"
        )
    router_host = routers[0]
    where: dict[str, str] = {}
    for p in security.study_principals(spec):
        if p.role == "launcher":
            where[p.user] = router_host
        elif p.role == "robot":
            matched = [
                name
                for name, h in hosts.items()
                if any(fnmatch.fnmatchcase(p.name, pattern) for pattern in h.robots)
            ]
            if len(matched) != 1:
                raise HostsError(
                    f"robot {p.name} is placed on "
                    + (f"several hosts ({', '.join(matched)})" if matched else "no host")
                    + ": every robot needs exactly one"
                )
            where[p.user] = matched[0]
        else:
            role: ServiceRole = p.role
            outside = role in outside_roles(spec)
            host = _one_host(hosts, role, required=p.role != "recorder", outside=outside)
            if host is not None:
                where[p.user] = host
    robots = {p.name for p in security.study_principals(spec) if p.role == "robot"}
    for name, h in hosts.items():
        for pattern in h.robots:
            if not any(fnmatch.fnmatchcase(r, pattern) for r in robots):
                raise HostsError(f"hosts.{name}.robots: {pattern!r} names no robot of the study")
        if "trainer" in h.services and not spec.needs_trainer:
            raise HostsError(f"hosts.{name}: the study runs no trainer (no condition uses one)")
        if "teacher" in h.services and spec.teacher is None:
            raise HostsError(f"hosts.{name}: the study has no [teacher]")
    return Placement(router_host, where)


def placed_principals(spec: StudySpec, hosts: dict[str, HostSpec]) -> list[Principal]:
    """The study's principals, each bound to its host (the recorder left out if unplaced)."""
    placement = place(spec, hosts)
    return [p for p in security.study_principals(spec, placement.by_user) if p.host is not None]


def is_multi_host(hosts: dict[str, HostSpec] | None) -> bool:
    """A study that leaves this machine: more than one host, or one that is not loopback."""
    if not hosts:
        return False
    return len(hosts) > 1 or any(not h.loopback for h in hosts.values())


# -- configuration bundles ----------------------------------------------------------------------


def config_name(principal: Principal) -> str:
    """The file name of a principal's Zenoh configuration in its host's folder."""
    return f"{principal.user}.json5"


ROUTER_CONFIG = "router.json5"
CREDENTIALS = "credentials.txt"


def router_endpoint(hosts: dict[str, HostSpec], tls: bool) -> tuple[str, str]:
    """The router's host name and the endpoint every service connects to."""
    name = next(n for n, h in hosts.items() if h.router)
    spec = hosts[name]
    return name, security.endpoint(spec.address, spec.router_port, tls)


@dataclass(frozen=True)
class Bundle:
    """What `init_security` wrote."""

    folder: Path
    """The bundle's root: ``ca/`` (keep it on the issuing machine) and ``hosts/<host>/``."""
    hosts: dict[str, Path]
    """Each host's folder: copy it to the host (see docs/deploy.md)."""
    ca_certificate: Path


def init_security(
    spec: StudySpec,
    hosts: dict[str, HostSpec],
    out: Path,
    install_dir: Path | None = None,
) -> Bundle:
    """Create a study's CA, a certificate per host, a password per principal, the router's
    dictionary and access control, and the Zenoh configuration of every principal, under `out`.

    Each host's folder ``out/hosts/<host>/`` is self-contained. The configuration files name
    certificate paths inside it; where the folder will be copied elsewhere on the host, give
    `install_dir` (e.g. ``/etc/amps/<study>``) and the paths name that place instead.
    """
    principals = placed_principals(spec, hosts)
    out = out.resolve()
    ca = security.create_ca(out / "ca", spec.study.id)
    credentials = security.new_credentials(principals)
    router_host, connect = router_endpoint(hosts, tls=True)
    folders: dict[str, Path] = {}
    for name, host in hosts.items():
        folder = out / "hosts" / name
        there = install_dir.resolve() if install_dir is not None else folder
        cert = security.issue_host_certificate(ca, folder, name, [host.address])
        security.verify_certificate(ca.certificate, cert.certificate)
        (folder / "ca.pem").write_bytes(ca.certificate.read_bytes())
        installed = security.HostCertificate(name, there / "host.pem", there / "host-key.pem")
        ca_there = there / "ca.pem"
        zenoh_dir = folder / "zenoh"
        for p in principals:
            if p.host != name:
                continue
            conf = security.client_config(
                [connect], installed, ca_there, p.user, credentials[p.user]
            )
            security.write_config(zenoh_dir / config_name(p), conf, spec.study.id, p.user)
        _write_specs(spec, principals, name, folder)
        if name == router_host:
            security.write_credentials(folder / CREDENTIALS, credentials)
            conf = security.router_config(
                [security.endpoint(host.address, host.router_port, tls=True)],
                installed,
                ca_there,
                there / CREDENTIALS,
                credentials[security.ROUTER_USER],
                security.acl_config(spec, principals, bind_hosts=True),
            )
            security.write_config(zenoh_dir / ROUTER_CONFIG, conf, spec.study.id, "the router")
        folders[name] = folder
    return Bundle(out, folders, ca.certificate)


def _write_specs(spec: StudySpec, principals: list[Principal], host: str, folder: Path) -> None:
    """What services started outside `amps run` (systemd units) need: each robot's RobotRun as
    ``robots/<id>.json``, and the sim's, the oracle's and the trainer's part of the study as
    ``specs/<process>.json`` (their `--spec FILE`, as
    `amps run` writes it into the run folder; the recorder's names its store, which is the
    host's to choose)."""
    here = [p for p in principals if p.host == host]
    for p in here:
        if p.role == "sim" and spec.sim.kind == "external":
            continue  # an outside program serves the environments: nothing of ours to start
        if p.role == "robot":
            path = folder / "robots" / f"{p.name}.json"
        elif p.role in ("sim", "teacher", "trainer"):
            path = folder / "specs" / f"{roles.process_name(p.role, p.name)}.json"
        else:
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        run = spec.service_run(p.role, p.name)
        path.write_text(run.model_dump_json(indent=2), encoding="utf-8")


def write_insecure_configs(spec: StudySpec, hosts: dict[str, HostSpec], out: Path) -> Path:
    """Plain TCP configurations (no TLS, no passwords, no access control) for every principal,
    under ``out/hosts/<host>/zenoh/``: what `--insecure` runs with."""
    principals = placed_principals(spec, hosts)
    router_host, connect = router_endpoint(hosts, tls=False)
    for name, host in hosts.items():
        zenoh_dir = out / "hosts" / name / "zenoh"
        for p in principals:
            if p.host == name:
                conf = security.client_config([connect])
                security.write_config(zenoh_dir / config_name(p), conf, spec.study.id, p.user)
        if name == router_host:
            listen = [security.endpoint(host.address, host.router_port, tls=False)]
            conf = security.router_config(listen)
            security.write_config(zenoh_dir / ROUTER_CONFIG, conf, spec.study.id, "the router")
    return out


# -- one host's share of the study --------------------------------------------------------------


@dataclass(frozen=True)
class ServicePlan:
    """One service to start on this host."""

    principal: Principal
    """Who it is (role and name)."""
    module: str
    """The Python module to run (`python -m MODULE`)."""
    config: Path
    """Its Zenoh configuration file."""

    @property
    def process_name(self) -> str:
        """The name `amps run` gives its process (and its log file)."""
        return roles.process_name(self.principal.role, self.principal.name)

    @property
    def zenoh_flags(self) -> list[str]:
        """The Zenoh flags to start it with: a client of the study's router."""
        return ["--mode", "client", "--config", str(self.config)]


@dataclass(frozen=True)
class RouterPlan:
    """The study's router, when this host has it."""

    config: Path
    command: list[str] | None
    """How to start it; None when it runs outside `amps run` (router_command = "external")."""
    endpoint: str


@dataclass(frozen=True)
class HostPlan:
    """What `amps run STUDY --host NAME` does on host NAME."""

    host: str
    secure: bool
    router_endpoint: str
    """Where every service of the study connects."""
    router: RouterPlan | None
    """The router, if it runs on this host."""
    services: list[ServicePlan] = field(default_factory=list)
    """The services placed on this host, in the registry's order (recorder, sim, teacher,
    trainer, then robots)."""
    launcher_config: Path | None = None
    """On the router's host: the configuration the launcher's own session (which collects the
    results) opens with."""
    wait_for: list[str] = field(default_factory=list)
    """The study's services (``role/name`` of their liveliness tokens, wherever they run) this
    host's robots wait for before their first episode: the sim, the teacher, the trainer, the
    recorder and the results collector (each at most a couple of minutes)."""
    joins: list[str] = field(default_factory=list)
    """Outside programs (``role/name``: an outside teacher, an outside environment) this host's
    robots wait for, however long they take to join."""

    @property
    def collects_results(self) -> bool:
        return self.launcher_config is not None

    @property
    def robots(self) -> list[str]:
        return [s.principal.name for s in self.services if s.principal.role == "robot"]


def outside_roles(spec: StudySpec) -> set[ServiceRole]:
    """The roles of the study that outside programs take, which `amps run` does not start: the
    teacher with `[teacher] kind = "external"`, the sim with `[sim] kind = "external"` (each
    still placed on a host: the one whose security folder holds its configuration)."""
    found: set[ServiceRole] = set()
    if spec.teacher is not None and spec.teacher.kind == "external":
        found.add("teacher")
    if spec.sim.kind == "external":
        found.add("sim")
    return found


def plan_host(
    spec: StudySpec,
    hosts: dict[str, HostSpec],
    host: str,
    folder: Path,
    secure: bool,
) -> HostPlan:
    """Host `host`'s share of the study. `folder` is the host's configuration folder: its
    installed security bundle (``<bundle>/hosts/<host>``, or where it was copied), or, with
    --insecure, the folder `write_insecure_configs` wrote (``<out>/hosts/<host>``)."""
    if host not in hosts:
        raise HostsError(
            f"no host {host!r} in the study; its hosts are: {', '.join(sorted(hosts))}"
        )
    placement = place(spec, hosts)
    zenoh_dir = folder / "zenoh"
    router_host, connect = router_endpoint(hosts, tls=secure)
    principals = security.study_principals(spec, placement.by_user)
    mine = [p for p in principals if p.host == host]
    services = [  # in the registry's order, as study_principals lists them
        ServicePlan(p, roles.module(p.role), zenoh_dir / config_name(p))
        for p in mine
        if p.role != "launcher"
    ]
    launcher = next((p for p in mine if p.role == "launcher"), None)
    router = None
    if host == router_host:
        router = _router_plan(hosts[host], zenoh_dir / ROUTER_CONFIG, connect)
    tokens = {  # every placed service's liveliness token, wherever it runs
        p: f"{roles.bus_role(p.role)}/{p.name}"
        for p in principals
        if p.role != "robot" and p.host is not None
    }
    joins = [token for p, token in tokens.items() if p.role in outside_roles(spec)]
    wait_for = [token for token in tokens.values() if token not in joins]
    launcher_config = zenoh_dir / config_name(launcher) if launcher else None
    plan = HostPlan(host, secure, connect, router, services, launcher_config, wait_for, joins)
    _check_configs(plan)
    return plan


def _router_plan(spec: HostSpec, config: Path, endpoint: str) -> RouterPlan:
    """The study's router on its host, started as its `router_command` says."""
    command: list[str] | None = {
        "amps": [sys.executable, "-m", "amps.router", "--config", str(config)],
        "zenohd": ["zenohd", "--config", str(config)],
        "external": None,
    }[spec.router_command]
    return RouterPlan(config, command, endpoint)


def _check_configs(plan: HostPlan) -> None:
    """HostsError naming every configuration file the plan needs and the folder lacks."""
    missing = [
        str(path)
        for path in [
            *(s.config for s in plan.services),
            *([plan.launcher_config] if plan.launcher_config else []),
            *([plan.router.config] if plan.router else []),
        ]
        if not path.is_file()
    ]
    if missing:
        raise HostsError(
            f"host {plan.host}: configuration files missing: {', '.join(missing)}"
            + (
                f" (create them with `amps security init STUDY` and copy hosts/{plan.host}/ here)"
                if plan.secure
                else ""
            )
        )


# -- secure by default --------------------------------------------------------------------------

INSECURE_WARNING = (
    "INSECURE: study {study} spans hosts ({hosts}) and runs WITHOUT TLS, passwords or access "
    "control (--insecure). Anyone who can reach {endpoint} can read every message, publish "
    "labels and answer robots' steps. Use this only on a network you trust entirely."
)


@dataclass(frozen=True)
class SecurityDecision:
    secure: bool
    """Run with the study's TLS, passwords and access control."""
    warning: str | None = None
    """Print this loudly (red, to stderr and the log) before starting anything."""


def check_security(
    spec: StudySpec,
    hosts: dict[str, HostSpec] | None,
    host_folder: Path | None,
    insecure: bool,
) -> SecurityDecision:
    """Secure by default: a study spanning hosts needs its security bundle (`host_folder`, the
    host's folder of `amps security init`), unless told `insecure`, which it says loudly.
    A study on this machine alone (no hosts, or loopback only) needs neither."""
    if not is_multi_host(hosts):
        return SecurityDecision(secure=False)
    assert hosts is not None
    names = ", ".join(sorted(hosts))
    if insecure:
        _, connect = router_endpoint(hosts, tls=False)
        warning = INSECURE_WARNING.format(study=spec.study.id, hosts=names, endpoint=connect)
        log.warning(warning)
        return SecurityDecision(secure=False, warning=warning)
    if host_folder is None or not (host_folder / "host.pem").is_file():
        where = host_folder if host_folder is not None else "(no folder given)"
        raise InsecureStudyError(
            f"study {spec.study.id} spans hosts ({names}) and this host's security material is "
            f"missing at {where}. Create it with `amps security init STUDY` (a CA, a "
            "certificate per host, passwords and access rules), copy each host's folder to it, "
            "and give --security FOLDER; or run with --insecure on a network you trust."
        )
    return SecurityDecision(secure=True)


# -- `amps security init` -----------------------------------------------------------------------


def default_security_dir(study_id: str) -> Path:
    """Where `amps security init` writes a study's bundle unless told: ``security/<study>``."""
    return Path("security") / study_id


def add_security_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of `amps security init`."""
    parser.description = (
        "Create a study's security bundle from its [hosts] table: a certificate authority, a "
        "certificate per host, a password per service, the router's access-control rules, and "
        "the Zenoh configuration of every service on every host. Copy hosts/<host>/ to each "
        "host; keep ca/ (the CA's key) on this machine."
    )
    parser.add_argument("study", type=Path, help="study file (TOML) with a [hosts] table")
    parser.add_argument(
        "--out", type=Path, help="where to write it (default: security/<study id>/)"
    )
    parser.add_argument(
        "--install-dir",
        type=Path,
        help="where each host's folder will live on that host (e.g. /etc/amps/<study>); the "
        "configurations name paths there (default: the folder written)",
    )
    parser.add_argument(
        "--force", action="store_true", help="replace an existing bundle (new CA, new passwords)"
    )


def security_main(args: argparse.Namespace) -> int:
    """`amps security init`: write the bundle and say what to copy where."""
    try:
        spec, hosts = load_study_with_hosts(args.study)
    except StudyFileError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not hosts:
        print(f"error: {args.study} has no [hosts] table: nothing to secure", file=sys.stderr)
        return 2
    out: Path = args.out or default_security_dir(spec.study.id)
    if (out / "ca").exists() and not args.force:
        print(
            f"error: {out} already holds a bundle; give --force to replace it (every host then "
            "needs its new folder)",
            file=sys.stderr,
        )
        return 1
    try:
        bundle = init_security(spec, hosts, out, args.install_dir)
    except (security.SecurityError, HostsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"study {spec.study.id}: security bundle in {bundle.folder}")
    print(f"  CA certificate {bundle.ca_certificate} (its key stays in {bundle.folder / 'ca'})")
    for name, folder in bundle.hosts.items():
        print(f"  host {name:<16} copy {folder}/ to {args.install_dir or folder} on {name}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m amps.hosts init STUDY ...``: `amps security init` without the `amps` entry."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "init":
        argv = argv[1:]
    parser = argparse.ArgumentParser(prog="python -m amps.hosts init")
    add_security_arguments(parser)
    return security_main(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
