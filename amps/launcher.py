"""`amps run STUDY.toml`: a whole study on one machine, each service its own process.

The launcher opens a Zenoh peer listening on a free loopback port (or where `--listen` says),
and says where; the sim, the oracle and one learner per robot connect to it (multicast scouting
off). With an outside teacher (`[teacher] kind = "external"`) it starts everything but the
teacher, writes the teacher's Zenoh configuration into the run folder and waits for the teacher's
liveliness token before any robot starts; with an outside environment (`[sim] kind = "external"`)
it does the same for the simulator. (Across hosts, `--host` on the host that [hosts] places an
outside teacher or environment on copies its own configuration from the study's security bundle
into the run folder, and the robots wait for it to join.) It shows a progress bar, and at the
end (or on Ctrl-C, or when a service dies) stops every process it started, by pid, and writes
the results into a fresh run folder.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import errno
import io
import json
import logging
import queue
import shutil
import socket
import sqlite3
import sys
import termios
import time
from collections.abc import Callable
from dataclasses import dataclass
from ipaddress import ip_address
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, NamedTuple

import zenoh
from rich.box import HEAVY_HEAD
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from amps.processes import Child, ProcessGroup, ServiceDied
from amps.progress import PipedLines, progress_bar
from amps.results import (
    EPISODE_FIELDS,
    LABEL_FIELDS,
    SUMMARY_FIELDS,
    Collector,
    condition_table,
    episode_rows,
    label_rows,
    plot_learning_curves,
    plot_normalised_curves,
    summary_rows,
    write_csv,
    write_fleet,
)
from amps.security import client_config, copy_config, study_principals, write_config
from amps.text import count, fitting_tables
from schemas import DecodeError, decode, roles
from schemas.messages import (
    EpisodeSummary,
    FeedbackLabel,
    FleetLog,
    FleetLogRequest,
    Message,
    ReceiptRequest,
    RobotStatus,
    TakenLabels,
    TeacherPolicy,
    TeacherPolicyRequest,
)
from schemas.roles import Role
from schemas.study import RobotRun, StudyFileError, StudySpec, load_study

if TYPE_CHECKING:
    from amps.hosts import HostPlan
from services.bus import Bus, RemoteError, RequestTimeout, ZenohOptions, free_tcp_endpoint
from services.bus.config import CLIENT_CONNECT_TIMEOUT_MS, CLIENT_RETRY
from services.oracle.fleet import FleetRecord
from services.recorder.store import STORE_NAME, Store, StoreError

log = logging.getLogger(__name__)

Engine = Literal["processes", "inprocess"]
"""How a study runs: its services as separate processes over Zenoh, or its cores in this one."""

STARTUP_TIMEOUT_S = 30.0
"""How long the launcher tries to reach a study's router across hosts."""
STARTUP_LIMIT_S = 600.0
"""How long the services get to come up while their processes are alive (a slow machine is
waited for, a dead process is named at once)."""
STARTUP_NOTICE_S = 10.0
"""After this long, say which services are still starting."""
DRAIN_TIMEOUT_S = 5.0
"""How long to wait for a finished robot's last messages."""
LEASE_MS = 5000
"""The services' Zenoh lease on one machine: a frozen (SIGSTOPped) service is noticed, and its
liveliness token withdrawn, within about five seconds. (At one second, a loaded machine's
stalls closed live links, and what was queued on them was lost.)"""
FREE_PORT_TRIES = 3
"""Free loopback ports tried in turn: one found free can be taken before the study listens."""
ROUTER_START_S = 30.0
"""How long the study's router gets to open its endpoint before the services connect."""
MAX_RESTARTS = 3
"""How often a service killed by a signal is started again (a learner resumes from its
checkpoint, the recorder appends to its store, the sim and the teacher start afresh)."""


RECORDER_STOP_TIMEOUT_S = 15.0
"""How long the recorder gets to drain and close its store once everything else has stopped."""


def _stop_recorder_last(procs: ProcessGroup, bus: Bus | None = None) -> None:
    """Stop every service, then the recorder (it drains on SIGTERM: it keeps the last
    messages), then close the launcher's `bus`, and the study's router last of all."""
    recorder = procs.children.pop(RECORDER, None)
    router = procs.children.pop("router", None)
    try:
        procs.stop_all()
    finally:
        if recorder is not None:
            procs.children[RECORDER] = recorder
            procs.stop(RECORDER, timeout=RECORDER_STOP_TIMEOUT_S)
        if bus is not None:
            bus.close()
        if router is not None:
            procs.children["router"] = router
            procs.stop("router")


SPECS_DIR = "specs"
"""The run folder's folder of the services' spec files, one per process (as logs/ has)."""
CONSOLE = roles.CONSOLE.command
"""The teacher console's process name."""
RECORDER = roles.process_name("recorder", roles.fixed_name("recorder"))
"""The recorder's process name (it is stopped last)."""
LAUNCHER = (roles.bus_role("launcher"), roles.fixed_name("launcher"))
"""The launcher's own session: its role and name on the bus."""
TEACHER_CONFIG = "teacher-zenoh.json5"
"""The Zenoh configuration an outside teacher joins the study with, in the run folder."""
TEACHER_NOTICE_S = 60.0
"""While waiting for an outside teacher (or environment), say so again this often."""
SIM_CONFIG = "sim-zenoh.json5"
"""The Zenoh configuration an outside environment joins the study with, in the run folder."""


def _wait_listening(endpoint: str, router: Child) -> None:
    """Wait until `endpoint` (proto/host:port) accepts TCP connections, at most ROUTER_START_S;
    StudyFailed if the router exits first or the time runs out."""
    address, _, port = endpoint.split("/", 1)[-1].rpartition(":")
    deadline = time.monotonic() + ROUTER_START_S
    while True:
        if router.returncode() is not None:
            raise StudyFailed(f"the study's router exited ({router.returncode()}); see its log")
        try:
            with socket.create_connection((address.strip("[]"), int(port)), timeout=1.0):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise StudyFailed(
                    f"the study's router did not open {endpoint} within {ROUTER_START_S:.0f} s"
                ) from None
            time.sleep(0.05)


class PlannedService(NamedTuple):
    """One service of the study that this machine starts."""

    process: str
    """Its process's name (and its log file's)."""
    role: Role
    name: str
    """Its name on the bus."""
    flags: list[str]
    """Its Zenoh flags."""


@dataclass
class Share:
    """What this machine runs of a study, and how it follows the rest."""

    plan: list[PlannedService]
    """The services it starts."""
    robots: list[RobotRun]
    """The robots whose episodes it follows: all of them where the results are collected."""
    bus: Bus | None
    """The launcher's own session; None on a host that does not collect the results."""
    console_flags: list[str] | None
    """The Zenoh flags of a person's console, where the teacher is on this machine."""
    collects_results: bool
    """Whether this machine collects and writes the results."""
    one_machine: bool
    """The whole study runs here: the robots start once the launcher has seen every service
    up (across hosts they wait for them themselves), and the study is over when they end."""


class StudyFailed(RuntimeError):
    """The study could not run to its end; the message says why."""


class TeacherQuit(Exception):
    """The teacher closed the console before the study's end."""


_TERMINAL_RESET = "\x1b[?1049l\x1b[?25h\x1b[?1000l\x1b[?1002l\x1b[?1003l\x1b[?1006l\x1b[?2004l"
"""Leave the alternate screen, show the cursor, stop mouse reports and bracketed paste."""


def terminal_state() -> list[Any] | None:
    """This terminal's settings, to put back after a screen program (None when not a tty)."""
    try:
        return termios.tcgetattr(sys.stdin.fileno())
    except (termios.error, OSError, ValueError):
        return None


def restore_terminal(saved: list[Any] | None) -> None:
    """Put the terminal back as it was, also after a screen program was killed (kill -9
    leaves it in raw mode on the alternate screen)."""
    if saved is None:
        return
    with contextlib.suppress(termios.error, OSError, ValueError):
        termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, saved)
        sys.stdout.write(_TERMINAL_RESET)
        sys.stdout.flush()


@dataclass
class RunResult:
    run_dir: Path
    summary: list[dict[str, object]]
    table: list[dict[str, object]]
    interrupted: bool = False
    collected: bool = True
    """False on a host of a study across hosts that does not collect the results."""


def new_run_dir(base: Path, study_id: str) -> Path:
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    run_dir = base / study_id / stamp
    n = 1
    while run_dir.exists():
        n += 1
        run_dir = base / study_id / f"{stamp}-{n}"
    run_dir.mkdir(parents=True)
    return run_dir


class TokenWatch:
    """Notices when a liveliness token comes, goes, and comes back: an outside party (a teacher
    or an environment the study did not start) joining (across hosts, where the robots wait for
    it themselves), leaving mid-study, which the robots otherwise only see as answers that do
    not come, and joining again."""

    def __init__(
        self,
        bus: Bus,
        token: str,
        what: str,
        meanwhile: str = "the robots go on without its answers until it joins again",
    ) -> None:
        self._what = what
        self._meanwhile = meanwhile
        self._left = False
        """Whether the token went since the watch began (it comes back, then)."""
        self._changes: queue.SimpleQueue[bool] = queue.SimpleQueue()
        self._subscriber = bus.session.liveliness().declare_subscriber(token, self._on_change)

    def _on_change(self, sample: zenoh.Sample) -> None:
        self._changes.put(sample.kind == zenoh.SampleKind.PUT)

    def notices(self) -> list[str]:
        """What changed since the last call, one line each."""
        said = []
        while not self._changes.empty():
            if self._changes.get():
                said.append(f"{self._what} is back" if self._left else f"{self._what} joined")
            else:
                self._left = True
                said.append(f"{self._what} left the study: {self._meanwhile}")
        return said

    def __enter__(self) -> TokenWatch:
        return self

    def __exit__(self, *_: object) -> None:
        self._subscriber.undeclare()


def _python(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]


def _open_client(options: ZenohOptions, study: str, procs: ProcessGroup) -> Bus:
    """The launcher's session through the study's router, retried while the router comes up."""
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while True:
        procs.check()
        try:
            return Bus(options, study, *LAUNCHER)
        except zenoh.ZError as exc:
            if time.monotonic() > deadline:
                raise StudyFailed(f"cannot reach the study's router: {exc}") from None
            time.sleep(0.5)


class Launcher:
    """Runs one study: start, watch, stop, write."""

    def __init__(
        self,
        spec: StudySpec,
        study_file: Path | None,
        runs_dir: Path,
        console: Console | None = None,
        verbose: bool = False,
        progress: bool = True,
        listen: str | None = None,
    ) -> None:
        self.spec = spec
        self.study_file = study_file
        self.runs_dir = runs_dir
        self.console = console or Console(stderr=True)
        self.verbose = verbose
        self.progress = progress
        """Show progress (amps/progress.py): a live bar on a terminal, else a line now and then."""
        self.listen = listen
        """The endpoint the study listens on, on one machine (`--listen`); None: a free
        loopback port."""
        self.collector = Collector()
        self.fleet_records: list[FleetRecord] = []
        """What a teacher of limited time did (its log, asked for at the end): fleet.csv."""

    def service_argv(self, role_name: str, name: str, run_dir: Path) -> list[str]:
        """The command line of one service of the study, less its Zenoh flags: its part of the
        study written as JSON into the run folder's specs/ (`--spec FILE`)."""
        role = roles.as_role(role_name)
        path = run_dir / SPECS_DIR / f"{roles.process_name(role, name)}.json"
        path.parent.mkdir(exist_ok=True)
        text = self.spec.service_run(role, name, run_dir / STORE_NAME).model_dump_json(indent=2)
        path.write_text(text + "\n", encoding="utf-8")
        argv = _python(roles.module(role), "--spec", str(path))
        if role == "robot":
            argv += ["--checkpoints", str(run_dir / "checkpoints")]
        return argv + (["-v"] if self.verbose and role == "robot" else [])

    def local_plan(self, endpoint: str) -> list[PlannedService]:
        """Everything on this machine, in the registry's order (the recorder first): every
        session of the study (`study_principals`) but the launcher's own and those of an
        outside environment or teacher (or a person: the console)."""
        spec, flags = self.spec, ["--connect", endpoint, "--lease-ms", str(LEASE_MS)]
        outside: set[Role] = {"launcher"}
        if spec.sim.kind != "builtin":
            outside.add("sim")
        if spec.teacher is not None and spec.teacher.kind != "oracle":
            outside.add("teacher")
        here = [p for p in study_principals(spec) if p.role not in outside]
        # the robots start once an outside environment has joined; told of it, they wait for
        # it however long if it leaves mid-study
        sim = f"{roles.bus_role('sim')}/{roles.fixed_name('sim')}"
        joins = ["--wait-for-join", sim] if "sim" in outside else []
        return [
            PlannedService(
                roles.process_name(p.role, p.name),
                p.role,
                p.name,
                [*flags, *(joins if p.role == "robot" else [])],
            )
            for p in here
        ]

    def prepare_run_dir(self) -> Path:
        run_dir = new_run_dir(self.runs_dir, self.spec.study.id)
        if self.study_file is not None:
            shutil.copy(self.study_file, run_dir / "study.toml")
        (run_dir / "study.json").write_text(self.spec.model_dump_json(indent=2), encoding="utf-8")
        return run_dir

    def run(self, host: HostPlan | None = None) -> RunResult:
        """Run the whole study here, or with `host`, this host's share of a study across hosts."""
        run_dir = self.prepare_run_dir()
        procs = ProcessGroup(run_dir / "logs")
        share: Share | None = None
        interrupted = False
        try:  # Ctrl-C from the first moment on: the study stopped, what it had kept
            share = self._local_share(run_dir) if host is None else self._host_share(host, run_dir)
            if host is not None:
                share.bus = self._join_router(host, procs)
            if share.bus is not None:
                self._collect_from(share.bus)
            self._start_services(procs, share, run_dir)
            for service in share.plan:
                if service.role == "robot":
                    argv = self.service_argv(service.role, service.name, run_dir)
                    procs.start(service.process, [*argv, *service.flags])
            self._follow(procs, share, run_dir)
        except KeyboardInterrupt:
            interrupted = True
            self.console.print("[yellow]interrupted: stopping the study's processes[/]")
            if share is not None:
                with contextlib.suppress(KeyboardInterrupt):  # a second Ctrl-C: write at once
                    self._keep_what_ran(procs, share)
        except ServiceDied as exc:
            _stop_recorder_last(procs, share.bus if share else None)
            self._write(run_dir, partial=True)
            raise StudyFailed(str(exc)) from None
        finally:
            _stop_recorder_last(procs, share.bus if share else None)
        if share is None:  # stopped before any service started: nothing to write
            return RunResult(run_dir, [], [], interrupted)
        if not share.collects_results:
            return RunResult(run_dir, [], [], interrupted, collected=False)
        self.console.print("writing the results…")
        summary, table = self._write(run_dir, partial=interrupted)
        write_fleet(run_dir, self.fleet_records, summary)  # a teacher's limited time
        return RunResult(run_dir, summary, table, interrupted)

    def _local_share(self, run_dir: Path) -> Share:
        """The whole study on this machine: the launcher's session listens (on `--listen`, or
        on a free loopback port, another one if it is taken meanwhile), and every service
        connects to it; an outside environment or teacher is told where to join."""
        spec = self.spec
        endpoint = self.listen or free_tcp_endpoint()
        for attempt in range(FREE_PORT_TRIES):
            try:
                options = ZenohOptions(listen=[endpoint], lease_ms=LEASE_MS)
                bus = Bus(options, spec.study.id, *LAUNCHER)
                break
            except zenoh.ZError as exc:
                if self.listen or attempt + 1 == FREE_PORT_TRIES:
                    raise StudyFailed(f"cannot listen on {endpoint}: {exc}") from None
                endpoint = free_tcp_endpoint()  # taken since it was free: another one
        try:  # stopped before the share is made (Ctrl-C), the session is closed here
            self.console.print(f"study {spec.study.id} listens on {endpoint}", soft_wrap=True)
            if spec.sim.kind == "external":
                self._invite_sim(write_sim_config(run_dir, spec, endpoint))
            if spec.teacher is not None and spec.teacher.kind == "external":
                self._invite_teacher(write_teacher_config(run_dir, spec, endpoint))
            return Share(
                self.local_plan(endpoint),
                spec.robot_runs(),
                bus,
                console_flags=["--connect", endpoint],
                collects_results=True,
                one_machine=True,
            )
        except BaseException:
            bus.close()
            raise

    def _host_share(self, host: HostPlan, run_dir: Path) -> Share:
        """This host's share of a study across hosts: the services placed here, each a client
        of the study's router (its robots waiting for the study's other services); the
        results are followed on the router's host (its session opens once the router is up)."""
        spec = self.spec
        waits = [flag for service in host.wait_for for flag in ("--wait-for", service)]
        waits += [flag for program in host.joins for flag in ("--wait-for-join", program)]
        plan = [
            PlannedService(
                s.process_name,
                s.principal.role,
                s.principal.name,
                [*s.zenoh_flags, *(waits if s.principal.role == "robot" else [])],
            )
            for s in host.services
        ]
        local = set(host.robots)
        robots = [r for r in spec.robot_runs() if host.collects_results or r.robot in local]
        where = "listens" if host.router is not None else "is"
        self.console.print(
            f"study {spec.study.id}: the study's router {where} at {host.router_endpoint}",
            soft_wrap=True,
        )
        teacher_flags = next((s.flags for s in plan if s.role == "teacher"), None)
        from amps.hosts import outside_roles

        outside = outside_roles(spec)
        for service in host.services:  # an outside program's own configuration (its password)
            if service.principal.role == "sim" and "sim" in outside:
                self._invite_sim(copy_sim_config(service.config, run_dir, spec))
            if service.principal.role == "teacher" and "teacher" in outside:
                self._invite_teacher(copy_teacher_config(service.config, run_dir, spec))
        return Share(
            plan,
            robots,
            None,
            console_flags=teacher_flags,
            collects_results=host.collects_results,
            one_machine=False,
        )

    def _join_router(self, host: HostPlan, procs: ProcessGroup) -> Bus | None:
        """Start the study's router if it runs here (and wait until it listens); on the host
        that collects the results, the launcher's session through it."""
        if host.router is not None and host.router.command:
            router = procs.start("router", host.router.command)
            _wait_listening(host.router.endpoint, router)
        if not host.collects_results:
            return None
        options = ZenohOptions(mode="client", config=host.launcher_config)
        return _open_client(options, self.spec.study.id, procs)

    def _collect_from(self, bus: Bus) -> None:
        """Take every robot's episodes, labels and status, and answer their receipts."""
        keys = bus.keys
        bus.subscribe(keys.episode("*"), EpisodeSummary, self.collector.on_episode)
        bus.subscribe(keys.label("*", "*"), FeedbackLabel, self.collector.on_label)
        bus.subscribe(keys.robot_status("*"), RobotStatus, self.collector.on_status)
        bus.subscribe(keys.taken_labels("*"), TakenLabels, self.collector.on_taken)
        bus.serve(keys.receipt(bus.name, "*"), ReceiptRequest, self.collector.receipt)

    def _start_services(self, procs: ProcessGroup, share: Share, run_dir: Path) -> None:
        """Start every service of the plan but the robots and a teacher that is not a process
        of ours (a person's console starts later, an outside teacher joins by itself); on one
        machine, wait for them to be up, and for an outside environment or teacher to join."""
        teacher = self.spec.teacher
        own_teacher = teacher is None or teacher.kind == "oracle"
        own_sim = self.spec.sim.kind == "builtin"
        needed = set()
        for service in share.plan:
            if service.role == "robot" or (service.role == "teacher" and not own_teacher):
                continue
            if service.role == "sim" and not own_sim:  # an outside environment joins by itself
                continue
            argv = self.service_argv(service.role, service.name, run_dir)
            procs.start(service.process, [*argv, *service.flags])
            needed.add(f"{roles.bus_role(service.role)}/{service.name}")
        if share.bus is None or not share.one_machine:
            return
        self._wait_for_services(share.bus, procs, needed)
        if self.spec.sim.kind == "external":
            sim = roles.fixed_name("sim")
            self._wait_for_outside(share.bus, procs, "sim", sim, "the environment")
        if teacher is not None and teacher.kind == "external":
            self._wait_for_teacher(share.bus, procs)

    def _follow(self, procs: ProcessGroup, share: Share, run_dir: Path) -> None:
        """Follow the study to its end: with a person teaching here, behind the console on this
        terminal; on a host with services but no robots, until the study is over; otherwise
        with progress (of the whole study where the results are collected, else of this
        host's own robots). Then ask the oracle for its teacher policies."""
        teacher, bus = self.spec.teacher, share.bus
        names = [r.robot for r in share.robots]
        total = sum(r.episodes for r in share.robots)
        learners = {s.process for s in share.plan if s.role == "robot"}
        if teacher is not None and teacher.kind == "human" and share.console_flags is not None:
            # across hosts, the study's end is known where the results are collected
            done = None if share.one_machine else self._study_over(total, bus)
            flags = share.console_flags
            if not self._teach(procs, names, total, flags, run_dir, learners, done):
                self.console.print("[yellow]the teacher quit the console before the end[/]")
                raise KeyboardInterrupt
        elif not learners and bus is None and not procs.children:
            self.console.print(
                "nothing of the study runs on this host but outside programs, which join by "
                "themselves with the configuration written here: this host's part is done"
            )
        elif not learners:
            with contextlib.ExitStack() as watching:
                notices = None if bus is None else self._watch_outside(bus, watching)
                self._serve_until_stopped(procs, self._study_over(total, bus), notices)
            if bus is not None:
                self._fetch_policies(bus, names)
                self._fetch_fleet(bus)
        else:
            # without the results here, there is no progress to show but this host's own
            quiet = Console(file=io.StringIO()) if bus is None else None
            collecting = bus is not None
            external = teacher is not None and teacher.kind == "external"
            with contextlib.ExitStack() as watching:
                notices = None
                if bus is not None:
                    notices = self._watch_outside(bus, watching)
                self._watch(
                    procs,
                    names,
                    total,
                    console=quiet,
                    learners=learners,
                    collecting=collecting,
                    notices=notices,
                )
            if bus is not None and not external:  # (one that serves a policy: the store)
                self._fetch_policies(bus, names)
                self._fetch_fleet(bus)

    def _watch_outside(
        self, bus: Bus, watching: contextlib.ExitStack
    ) -> Callable[[], list[str]] | None:
        """Where the results are collected: watch the tokens of the study's outside programs
        (an outside teacher, an outside environment), to say when one leaves and is back;
        what says so (None: there is none)."""
        teacher, watches = self.spec.teacher, []
        if teacher is not None and teacher.kind == "external":
            token = bus.keys.alive(roles.bus_role("teacher"), teacher.name)
            what = f"the outside teacher {teacher.name}"
            watches.append(watching.enter_context(TokenWatch(bus, token, what)))
        if self.spec.sim.kind == "external":
            token = bus.keys.alive(roles.bus_role("sim"), roles.fixed_name("sim"))
            meanwhile = (
                "each robot waits for an environment to join again, however long it takes, "
                "then ends the episode it was in and goes on"
            )
            what = "the outside environment"
            watches.append(watching.enter_context(TokenWatch(bus, token, what, meanwhile)))
        if not watches:
            return None
        return lambda: [notice for watch in watches for notice in watch.notices()]

    def _wait_for_services(self, bus: Bus, procs: ProcessGroup, needed: set[str]) -> None:
        """Wait for every service in `needed` to be up while its process lives: one that dies
        fails the study at once (ServiceDied, with its log); on a slow machine the wait goes
        on, saying after STARTUP_NOTICE_S what it waits for, up to STARTUP_LIMIT_S."""
        started = time.monotonic()
        missing = bus.wait_alive(needed, STARTUP_NOTICE_S, between=procs.check)
        if not missing:
            return
        self.console.print(
            f"[yellow]waiting for {', '.join(sorted(missing))} to come up "
            f"(their processes are running; the machine may be busy)…[/]"
        )
        left = STARTUP_LIMIT_S - (time.monotonic() - started)
        missing = bus.wait_alive(missing, left, between=procs.check)
        if missing:
            raise StudyFailed(
                f"services running but not up after {STARTUP_LIMIT_S:.0f} s: "
                + ", ".join(sorted(missing))
                + f" (their logs are in {procs.log_dir})"
            )
        self.console.print(f"services up after {time.monotonic() - started:.0f} s")

    def _invite_teacher(self, config: Path) -> None:
        """Say where an outside teacher's Zenoh configuration is, and how to join."""
        assert self.spec.teacher is not None
        study, name = self.spec.study.id, self.spec.teacher.name
        self.console.print(
            f"an outside teacher named {name} may join study {study} now, with the Zenoh "
            f"configuration {config} (what it must do: docs/protocol.md, 'An outside "
            f"teacher'); for one: python examples/outside_teacher.py --config {config} "
            f"--study {study} --name {name}",
            soft_wrap=True,
            highlight=False,
        )

    def _wait_for_teacher(self, bus: Bus, procs: ProcessGroup) -> None:
        """Wait, for as long as it takes (Ctrl-C stops the study), for an outside teacher's
        liveliness token; a service that dies meanwhile fails the study at once."""
        assert self.spec.teacher is not None
        name = self.spec.teacher.name
        self._wait_for_outside(bus, procs, "teacher", name, f"the teacher {name}")

    def _wait_for_outside(
        self, bus: Bus, procs: ProcessGroup, role: Role, name: str, what: str
    ) -> None:
        """Wait, for as long as it takes (Ctrl-C stops the study), for the liveliness token
        `role/name` of an outside program, `what` it is to people; a service that dies
        meanwhile fails the study at once."""
        started = time.monotonic()
        self.console.print(f"waiting for {what} to join (Ctrl-C to stop)…")
        token = f"{roles.bus_role(role)}/{name}"
        while bus.wait_alive({token}, TEACHER_NOTICE_S, between=procs.check):
            waited = time.monotonic() - started
            self.console.print(
                f"[yellow]still waiting for {what} ({waited:.0f} s): its liveliness "
                f"token is {bus.keys.alive(roles.bus_role(role), name)}[/]"
            )
        self.console.print(f"{what} joined after {time.monotonic() - started:.0f} s")

    def _invite_sim(self, config: Path) -> None:
        """Say where an outside environment's Zenoh configuration is, and how to join."""
        study = self.spec.study.id
        self.console.print(
            f"an outside environment may join study {study} now, with the Zenoh configuration "
            f"{config} (what it must do: docs/protocol.md, 'An outside environment'); for "
            f"one: python examples/outside_env.py --config {config} --study {study}",
            soft_wrap=True,
            highlight=False,
        )

    def run_inprocess(self) -> RunResult:
        """Run the whole study in this process (amps/inprocess.py): the same cores, no bus."""
        from amps.inprocess import Engine, StoreWriter

        spec = self.spec
        if spec.teacher is not None and spec.teacher.kind != "oracle":
            raise StudyFailed(
                "--engine inprocess runs oracle studies only: a person or an outside program "
                "teaches over the bus (use --engine processes)"
            )
        if spec.sim.kind != "builtin":
            raise StudyFailed(
                "--engine inprocess runs the built-in simulator only: an outside environment "
                '([sim] kind = "external") serves the robots over the bus (use --engine processes)'
            )
        run_dir = self.prepare_run_dir()
        store = StoreWriter(run_dir / STORE_NAME, spec.study.id)

        def record(key: str, message: Message) -> None:
            store(key, message)
            if isinstance(message, FeedbackLabel):
                self.collector.on_label(message, key)

        engine = Engine(spec, record)
        runs = spec.robot_runs()
        total = sum(r.episodes for r in runs)
        interrupted = False
        progress = progress_bar(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("episodes · {task.fields[labels]} labels"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=self.console,
            show=self.progress,
        )
        lines = PipedLines(self.console, self.progress)

        def on_episode(summary: EpisodeSummary) -> None:
            self.collector.on_episode(summary, "")
            progress.update(task_id, advance=1, labels=self.collector.labels_given())
            lines.say(self._progress_line(total))

        try:
            with progress:
                task_id = progress.add_task(f"{spec.study.id} (in process)", total=total, labels=0)
                lines.say(self._progress_line(total))
                for run in runs:
                    team = engine.teams.get(run.robot)  # a team runs its robots together
                    who = run.robot if team is None else f"{count(len(team.robots), 'robot')}"
                    progress.update(task_id, description=f"{spec.study.id}: {who}")
                    engine.run_robot(run, on_episode)
        except KeyboardInterrupt:
            interrupted = True
            self.console.print("[yellow]interrupted: writing what has finished[/]")
        except (TypeError, ValueError, RuntimeError, OSError) as exc:
            store.close()
            self.collector.policies.update(engine.policies)
            self._write(run_dir, partial=True)
            raise StudyFailed(f"robot {run.robot}: {exc} (partial results in {run_dir})") from None
        finally:
            store.close()
        self.collector.policies.update(engine.policies)
        self.console.print("writing the results…")
        summary, table = self._write(run_dir, partial=interrupted)
        write_fleet(run_dir, engine.fleet_records(), summary)  # a teacher's limited time
        return RunResult(run_dir, summary, table, interrupted)

    def _serve_until_stopped(
        self,
        procs: ProcessGroup,
        over: Callable[[], bool],
        notices: Callable[[], list[str]] | None = None,
    ) -> None:
        """A host with services but no robots: keep them up until the study is `over` (known
        where the results are collected), or Ctrl-C / SIGTERM; say what `notices` say (an
        outside program that left the study, and is back)."""
        self.console.print("[bold]serving this host's share of the study; Ctrl-C to stop[/]")
        while not over():
            for child in procs.restart_killed(set(procs.children), MAX_RESTARTS):
                self.console.print(f"[yellow]{child.name} was killed: restarted it[/]")
            for notice in notices() if notices is not None else ():
                self.console.print(f"[yellow]{notice}[/]")
            procs.check()
            time.sleep(0.2)
        self._warn_missing(sum(r.episodes for r in self.spec.robot_runs()))

    def _warn_missing(self, total: int) -> None:
        missing = total - self.collector.episodes_done()
        if missing > 0:
            log.warning("%d episode summaries did not arrive", missing)

    def _study_over(self, total: int, bus: Bus | None) -> Callable[[], bool]:
        """Where the results are collected: the study is over when every robot's episodes are
        in, or when robots were seen and none has been up for DRAIN_TIMEOUT_S (what did not
        arrive is then reported missing). Never known on a host without the results."""
        gone_since: list[float] = []

        def over() -> bool:
            if bus is None:
                return False
            if self.collector.episodes_done() >= total:
                return True
            robots = roles.bus_role("robot")
            if not self.collector.episodes_done() or bus.alive(robots, timeout=0.2):
                gone_since.clear()
                return False
            gone_since[:] = gone_since or [time.monotonic()]
            return time.monotonic() - gone_since[0] > DRAIN_TIMEOUT_S

        return over

    def _teach(
        self,
        procs: ProcessGroup,
        robots: list[str],
        total: int,
        zenoh_flags: list[str],
        run_dir: Path,
        learners: set[str],
        done: Callable[[], bool] | None = None,
    ) -> bool:
        """A person teaches: the console on this terminal (its own process, started again if
        it is killed) while the study runs behind it, until the learners are done (or `done`
        says the study is over). Returns False when the teacher quit the console before."""
        assert self.spec.teacher is not None
        argv = _python(
            roles.CONSOLE.module,
            "--study",
            self.spec.study.id,
            "--name",
            self.spec.teacher.name,
            "--log",
            str(run_dir / "logs" / "console.log"),
            *zenoh_flags,
        )
        progress_log = (run_dir / "logs" / "progress.log").open("w", encoding="utf-8")
        watcher_console = Console(file=progress_log, width=100)
        saved = terminal_state()
        try:
            procs.start(CONSOLE, argv, terminal=True)
            self._watch(
                procs,
                robots,
                total,
                console=watcher_console,
                learners=learners,
                teacher_console=CONSOLE,
                done=done,
            )
        except TeacherQuit:
            return False
        finally:
            if CONSOLE in procs.children:
                procs.stop(CONSOLE)
            restore_terminal(saved)
            progress_log.close()
        return True

    def _watch(
        self,
        procs: ProcessGroup,
        robots: list[str],
        total: int,
        console: Console | None = None,
        learners: set[str] | None = None,
        teacher_console: str | None = None,
        done: Callable[[], bool] | None = None,
        collecting: bool = True,
        notices: Callable[[], list[str]] | None = None,
    ) -> None:
        if learners is None:
            learners = {roles.process_name("robot", r) for r in robots}
        columns = (
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("episodes · {task.fields[labels]} labels{task.fields[behind]}"),
            TimeElapsedColumn(),
        )
        runs = {r.robot: r.episodes for r in self.spec.robot_runs() if r.robot in set(robots)}
        console = console or self.console
        lines = PipedLines(console, self.progress)
        with progress_bar(*columns, console=console, show=self.progress) as bar:
            task = bar.add_task(self.spec.study.id, total=total, labels=0, behind="")
            while True:
                for child in procs.restart_killed(learners, MAX_RESTARTS):
                    bar.console.print(
                        f"[yellow]{child.name} was killed: restarted it from its checkpoint "
                        f"({child.restarts} of {MAX_RESTARTS} restarts)[/]"
                    )
                services = set(procs.children) - learners
                for child in procs.restart_killed(services, MAX_RESTARTS):
                    bar.console.print(
                        f"[yellow]{child.name} was killed: restarted it "
                        f"({child.restarts} of {MAX_RESTARTS} restarts)[/]"
                    )
                if teacher_console and procs.children[teacher_console].returncode() == 0:
                    raise TeacherQuit
                for notice in notices() if notices is not None else ():
                    bar.console.print(f"[yellow]{notice}[/]")
                procs.check(allowed_to_finish=learners)
                episodes = self.collector.episodes_done()
                behind = self._slowest(runs)
                labels = self.collector.labels_given()
                bar.update(task, completed=episodes, labels=labels, behind=behind)
                lines.say(self._progress_line(total, behind))
                if done is not None:
                    finished = done()
                else:
                    finished = all(procs.children[name].returncode() == 0 for name in learners)
                if finished:
                    break
                time.sleep(0.1)
            if not collecting:
                return
            deadline = time.monotonic() + DRAIN_TIMEOUT_S
            while self.collector.episodes_done() < total and time.monotonic() < deadline:
                time.sleep(0.05)
            bar.update(task, completed=self.collector.episodes_done())
        self._warn_missing(total)

    def _progress_line(self, total: int, behind: str = "") -> str:
        """'STUDY: 12/40 episodes, 30 labels': the plain line of progress (amps/progress.py)."""
        episodes, labels = self.collector.episodes_done(), self.collector.labels_given()
        return (
            f"{self.spec.study.id}: {episodes}/{total} episodes, {count(labels, 'label')}{behind}"
        )

    def _slowest(self, runs: dict[str, int]) -> str:
        """' · slowest: ROBOT n/N' for the robot with the smallest share of its episodes done
        (of those not yet done), or '' when one robot or none is left behind."""
        if len(runs) < 2:
            return ""
        shares = {
            robot: (len(self.collector.episodes.get(robot, {})), n) for robot, n in runs.items()
        }
        left = {robot: d for robot, d in shares.items() if d[0] < d[1]}
        if not left:
            return ""
        robot = min(left, key=lambda r: (left[r][0] / left[r][1], r))
        done, n = left[robot]
        return f" · slowest: {robot} {done}/{n}"

    def _fetch_policies(
        self, bus: Bus, robots: list[str], timeout: float = 10.0, stop_if_silent: bool = False
    ) -> bool:
        """Each robot's teacher policy from the oracle; with `stop_if_silent`, False at the
        first request that times out (the oracle is gone: the others are not asked)."""
        if self.spec.teacher is None:
            return True
        for robot in robots:
            key = bus.keys.teacher_policy(self.spec.teacher.name, robot)
            try:
                self.collector.policies[robot] = bus.request(
                    key, TeacherPolicyRequest(robot=robot), TeacherPolicy, timeout=timeout
                )
            except (RemoteError, RequestTimeout) as exc:
                log.warning("no teacher policy for %s: %s", robot, exc)
                if stop_if_silent and isinstance(exc, RequestTimeout):
                    return False
        return True

    def _keep_what_ran(self, procs: ProcessGroup, share: Share) -> None:
        """Ctrl-C over processes: ask the oracle for what only it holds (each robot's teacher
        policy, by which its AUC is measured; a teacher of limited time's log, once the robots
        have stopped) before the other services stop, as the in-process engine keeps them."""
        bus, teacher = share.bus, self.spec.teacher
        if bus is None or not share.collects_results or teacher is None:
            return
        if teacher.kind != "oracle":
            return
        self.console.print(
            "[yellow]asking the oracle for what it holds, then stopping the robots (Ctrl-C "
            "again to skip)[/]"
        )
        # the policies while the sim still has each robot's environment, the log once the
        # robots have stopped (their last clocks in it)
        missing = [r.robot for r in share.robots if r.robot not in self.collector.policies]
        answering = self._fetch_policies(bus, missing, timeout=3.0, stop_if_silent=True)
        robots = {s.process for s in share.plan if s.role == "robot"}
        procs.stop_all(names=robots & set(procs.children))
        if answering:
            self._fetch_fleet(bus, timeout=7.0)

    def _fetch_fleet(self, bus: Bus, timeout: float = 10.0) -> None:
        """A teacher of limited time: what it did (its queue's log), for fleet.csv."""
        teacher = self.spec.teacher
        if teacher is None or teacher.answer_actions is None:
            return
        try:
            log_msg = bus.request(
                bus.keys.fleet_log(teacher.name), FleetLogRequest(), FleetLog, timeout=timeout
            )
        except (RemoteError, RequestTimeout) as exc:
            self.console.print(f"[yellow]no log from the teacher {teacher.name}: {exc}[/]")
            return
        self.fleet_records = [FleetRecord.from_message(log_msg)]

    def _policies_from_store(self, run_dir: Path) -> None:
        """Teacher policies the recorder stored (it asks for each robot's as the robot is done)
        for robots the launcher has none for: an interrupted study keeps its finished robots'
        measures."""
        for row in _store_rows(run_dir, "SELECT robot, payload FROM teacher_policies"):
            if row["robot"] not in self.collector.policies:
                try:
                    self.collector.policies[row["robot"]] = decode(
                        str(row["payload"]).encode(), TeacherPolicy
                    )
                except DecodeError:
                    continue

    def _episodes_from_store(self, run_dir: Path) -> None:
        """Episode summaries the recorder stored that the launcher has not heard (still queued
        on the bus when an interrupted study stopped): the partial results keep them."""
        sql = "SELECT payload FROM messages WHERE seq IN (SELECT seq FROM episodes)"
        for row in _store_rows(run_dir, sql):
            try:
                summary = decode(str(row["payload"]).encode(), EpisodeSummary)
            except DecodeError:
                continue
            self.collector.episodes[summary.robot].setdefault(summary.episode, summary)

    def _write(
        self, run_dir: Path, partial: bool
    ) -> tuple[list[dict[str, object]], list[dict[str, object]]]:
        self._policies_from_store(run_dir)
        if partial:
            self._episodes_from_store(run_dir)
        rows = episode_rows(self.collector)
        write_csv(run_dir / "episodes.csv", EPISODE_FIELDS, rows)
        write_csv(run_dir / "labels.csv", LABEL_FIELDS, label_rows(self.collector))
        summary = summary_rows(rows)
        write_csv(run_dir / "summary.csv", SUMMARY_FIELDS, summary)
        reference = None
        if self.collector.policies:
            reference = next(iter(self.collector.policies.values())).expected_return
        if rows:
            title = f"{self.spec.study.id}: {self.spec.env.id}" + (" (partial)" if partial else "")
            plot_learning_curves(rows, run_dir / "learning_curve.png", title, reference)
            plot_normalised_curves(rows, run_dir / "normalised_return.png", title)
        return summary, condition_table(summary)


def _store_rows(run_dir: Path, sql: str) -> list[Any]:
    """The rows of `sql` in the run folder's store; none (with a warning) if it cannot be read."""
    path = run_dir / STORE_NAME
    if not path.exists():
        return []
    try:
        with Store.open_readonly(path, check=False) as store:
            return list(store.rows(sql))
    except (StoreError, sqlite3.Error) as exc:
        log.warning("could not read the store %s: %s", path, exc)
        return []


def print_table(console: Console, result: RunResult) -> None:
    """The results per condition, a legend and the files written. On a terminal too narrow
    for all the columns, the table is printed in parts, each with the condition's column:
    every cell whole (piped, the console is PIPED_WIDTH wide and it is one table)."""
    if not result.collected:
        console.print(
            "this host's share of the study is done; the results are collected and written on "
            f"the router's host (this host's logs: {result.run_dir / 'logs'})",
            soft_wrap=True,
        )
        return
    if not result.table:
        console.print("no results: no robot finished an episode")
        return
    headers = ["condition", "final ret.", "AUC", "to path", "agr.", "acting path"]
    headers += ["acting agr.", "labels", "hazards"]
    rows = []
    for row in result.table:
        agreement, acting = row["final_agreement"], row.get("final_acting_agreement")
        rows.append(
            [
                f"{row['condition']} ({row['robots']})",
                f"{row['final_return']:.1f}",
                "n/a" if row["auc"] is None else f"{row['auc']:.2f} ± {row['auc_std']:.2f}",
                str(row["episodes_to_teacher_path"]),
                "n/a" if agreement is None else f"{agreement:.0%}",
                str(row.get("acting_to_path", "n/a")),
                "n/a" if acting is None else f"{acting:.0%}",
                f"{row['labels']:.0f}",
                f"{row['hazards']:.1f}",
            ]
        )
    # too wide for the terminal: in parts, one under the other, each with the condition
    title, continued = "Results per condition (robots)", "Results per condition (continued)"
    for part in fitting_tables(console, title, headers, rows, continued, HEAVY_HEAD, True):
        console.print(part)
    console.print(
        "final ret.: mean return of the last 10% of episodes; AUC: mean normalised return "
        "(0 = random policy, 1 = the teacher's); to path: median episode from which the greedy "
        "policy keeps to the teacher's path (robots that got there); agr.: share of states "
        "where the greedy action is one the teacher approves; acting: the same for the rule "
        "the robot acts by on its own (AMPS and Active AMPS keep to approved actions); labels "
        "and hazards: mean per robot.",
        style="dim",
    )
    console.print(f"results in {result.run_dir}:", soft_wrap=True)
    for name in (
        "episodes.csv",
        "summary.csv",
        "labels.csv",
        "learning_curve.png",
        "normalised_return.png",
        "fleet.csv",
        "requests.csv",
        STORE_NAME,
    ):
        path = result.run_dir / name
        if path.exists():
            console.print(f"  {name:<20} {path}", soft_wrap=True)


OPEN_LISTEN_WARNING = (
    "--listen names an address other machines may reach, and a study on one machine runs "
    "WITHOUT TLS, passwords or access control: anyone who can reach it can read every message "
    "and publish labels. Across machines, place the services with [hosts] (docs/deploy.md)."
)


def _endpoint_address(endpoint: str) -> tuple[str, int]:
    """The host and port of a `tcp/HOST:PORT` endpoint (IPv6 hosts in brackets)."""
    address = endpoint.split("/", 1)[1]
    host, port = address.rsplit(":", 1)
    return host.strip("[]"), int(port)


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether a `tcp/HOST:PORT` endpoint is on this machine's loopback only."""
    host = _endpoint_address(endpoint)[0]
    if host == "localhost":
        return True
    try:
        return ip_address(host).is_loopback
    except ValueError:
        return False


def check_can_listen(endpoint: str) -> None:
    """StudyFailed, saying why, when this machine cannot listen on `endpoint` now (its port is
    in use, its address is not one of this machine's): before anything of the study starts."""
    host, port = _endpoint_address(endpoint)
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        with socket.socket(family, socket.SOCK_STREAM) as sock:
            # as a listener does: a port left in TIME_WAIT is free, one listened on is not
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((host, port))
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            why = "its port is in use (another study or program listens there): pick another"
            raise StudyFailed(f"cannot listen on {endpoint}: {why}") from None
        reason = exc.strerror or str(exc)
        raise StudyFailed(f"cannot listen on {endpoint}: {reason}") from None


def _patient(conf: dict[str, Any]) -> dict[str, Any]:
    """A client configuration that waits for its router and reconnects as the study's own
    services do (Zenoh's client gives up at once when its router is not up yet)."""
    connect = conf.setdefault("connect", {})
    connect.setdefault("timeout_ms", CLIENT_CONNECT_TIMEOUT_MS)
    connect.setdefault("retry", dict(CLIENT_RETRY))
    return conf


def write_teacher_config(run_dir: Path, spec: StudySpec, endpoint: str) -> Path:
    """An outside teacher's Zenoh configuration, in the run folder: a client of the study's
    endpoint (listening nowhere, multicast and gossip scouting off)."""
    conf = _patient(client_config([endpoint]))
    assert spec.teacher is not None
    what = f"an outside teacher ({spec.teacher.name}) joining at {endpoint}"
    return write_config(run_dir / TEACHER_CONFIG, conf, spec.study.id, what, by="amps run")


def write_sim_config(run_dir: Path, spec: StudySpec, endpoint: str) -> Path:
    """An outside environment's Zenoh configuration, in the run folder: a client of the
    study's endpoint (listening nowhere, multicast and gossip scouting off)."""
    conf = _patient(client_config([endpoint]))
    what = f"an outside environment (the simulator) joining at {endpoint}"
    return write_config(run_dir / SIM_CONFIG, conf, spec.study.id, what, by="amps run")


def _copy_outside_config(source: Path, path: Path, spec: StudySpec, what: str) -> Path:
    """An outside program's own configuration from the study's security bundle (TLS, its user
    and password: owner-only) at `path`, made to wait for the router as `write_teacher_config`'s
    does; a file not as `amps security` writes it is copied as is."""
    text = source.read_text(encoding="utf-8")
    try:
        conf = json.loads("\n".join(x for x in text.splitlines() if not x.startswith("//")))
    except ValueError:
        return copy_config(source, path)
    what = f"{what}, from {source}"
    return write_config(path, _patient(conf), spec.study.id, what, by="amps run --host")


def copy_teacher_config(source: Path, run_dir: Path, spec: StudySpec) -> Path:
    """The outside teacher's own configuration from the study's security bundle, in the run
    folder (`_copy_outside_config`)."""
    assert spec.teacher is not None
    what = f"the outside teacher {spec.teacher.name}"
    return _copy_outside_config(source, run_dir / TEACHER_CONFIG, spec, what)


def copy_sim_config(source: Path, run_dir: Path, spec: StudySpec) -> Path:
    """The outside environment's own configuration from the study's security bundle (the
    user ``sim.sim``, and TLS with its host's certificate where the study has it), in the run
    folder as `write_sim_config` names it (`_copy_outside_config`)."""
    what = "an outside environment (the simulator)"
    return _copy_outside_config(source, run_dir / SIM_CONFIG, spec, what)


def check_environments(
    spec: StudySpec, source: str, arguments: bool = True, checked: set[str] | None = None
) -> None:
    """Fail before anything starts, with a one-line StudyFileError naming the field, when an
    environment the study's robots run is not one the sim can serve: the sim's own check
    (`check_environment`: a registered id, Discrete spaces, a true model, and with `arguments`
    the environment's kwargs accepted by its constructor). `amps check`, `amps run` and
    `amps sweep` (each point) call it with `arguments`; without, kwargs the constructor refuses
    are left for the sim to name when a robot asks for its task, and the rest is checked with
    the environment's defaults. `checked` holds the environments already checked (a sweep's
    points share one set, so each environment is made once)."""
    if spec.sim.kind == "external":  # an outside environment serves what it serves
        return
    try:
        from services.sim.envs.tasks import (
            EnvironmentArgumentsError,
            TaskError,
            check_environment,
        )
    except ImportError:  # the sim extra is not installed here: the sim's host will say
        return
    checked = set() if checked is None else checked
    for i, group in enumerate(spec.robots):
        env, where = (group.env, f"robots.{i}.env") if group.env else (spec.env, "env")
        key = env.model_dump_json()
        if key in checked:
            continue
        checked.add(key)
        try:
            try:
                check_environment(env.id, env.kwargs)
            except EnvironmentArgumentsError as exc:
                if arguments:
                    raise StudyFileError(f"{source}: {where}.kwargs: {exc}") from None
                check_environment(env.id)
        except TaskError as exc:
            raise StudyFileError(f"{source}: {where}.id: {exc}") from None


def run_study_file(
    path: Path,
    runs_dir: Path,
    verbose: bool = False,
    host: str | None = None,
    security: Path | None = None,
    insecure: bool = False,
    engine: Engine = "processes",
    progress: bool = True,
    listen: str | None = None,
) -> RunResult:
    """Run a study file: all of it on this machine (as separate processes over Zenoh, or in
    this process), or with `host`, that host's share; `progress` off shows none. `listen`:
    the endpoint the study listens on, on one machine (default: a free loopback port)."""
    if listen is not None and host is not None:
        raise StudyFailed(
            "--listen is for a study on one machine: across hosts the study's router listens "
            "where its [hosts] entry says (address, router_port)"
        )
    if listen is not None and engine == "inprocess":
        raise StudyFailed("--listen is for --engine processes: in process nothing listens")
    if host is None:
        spec = load_study(path)
        check_environments(spec, str(path))  # before any robot starts, as `amps check` does
        if listen is not None:
            check_can_listen(listen)
        launcher = Launcher(spec, path, runs_dir, verbose=verbose, progress=progress, listen=listen)
        if listen is not None and not is_loopback_endpoint(listen):
            launcher.console.print(f"[bold red]{escape(OPEN_LISTEN_WARNING)}[/]", highlight=False)
        return launcher.run_inprocess() if engine == "inprocess" else launcher.run()
    if engine == "inprocess":
        raise StudyFailed("--engine inprocess runs a study on one machine: leave out --host")
    from amps.hosts import (
        HostsError,
        InsecureStudyError,
        check_security,
        default_security_dir,
        load_study_with_hosts,
        plan_host,
        write_insecure_configs,
    )

    spec, hosts = load_study_with_hosts(path)
    if hosts is None:
        raise StudyFailed(f"{path}: --host needs a [hosts] table placing the study's services")
    folder = security or default_security_dir(spec.study.id) / "hosts" / host
    launcher = Launcher(spec, path, runs_dir, verbose=verbose, progress=progress)
    try:
        decision = check_security(spec, hosts, folder, insecure)
        if decision.warning:
            launcher.console.print(f"[bold red]{escape(decision.warning)}[/]", highlight=False)
        if not decision.secure:
            configs = runs_dir / spec.study.id / "zenoh-insecure"
            folder = write_insecure_configs(spec, hosts, configs) / "hosts" / host
        plan = plan_host(spec, hosts, host, folder, decision.secure)
    except (InsecureStudyError, HostsError) as exc:
        raise StudyFailed(str(exc)) from None
    return launcher.run(plan)
