"""The `amps` command."""

from __future__ import annotations

import argparse
import importlib
import logging
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeAlias

from rich.console import Console
from rich.markup import escape

from amps.progress import PIPED_PROGRESS_S, stderr_console, stdout_console
from amps.text import count
from schemas.roles import PROGRAMS
from schemas.study import StudyFileError, load_study
from services.bus.service import stop_on_signals

Handler = Callable[[argparse.Namespace, list[str]], int]
if TYPE_CHECKING:
    Commands: TypeAlias = argparse._SubParsersAction[argparse.ArgumentParser]
ENGINES = ("processes", "inprocess")
"""How a study runs: its services as separate processes over Zenoh, or its cores in one."""


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, not {value}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be more than 0, not {text}")
    return value


_TCP_ENDPOINT = re.compile(r"^tcp/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9][A-Za-z0-9.-]*):([0-9]{1,5})$")


def listen_endpoint(text: str) -> str:
    """`amps run --listen`'s endpoint, checked: `tcp/HOST:PORT` with an address (IPv4, IPv6 in
    brackets, or a name) and a port of 1-65535; an error that says what to give otherwise."""
    example = "give tcp/HOST:PORT, e.g. tcp/127.0.0.1:7450"
    if "/" not in text:
        raise argparse.ArgumentTypeError(f"{text!r} is not a Zenoh endpoint: {example}")
    protocol = text.split("/", 1)[0]
    if protocol != "tcp":
        raise argparse.ArgumentTypeError(
            f"{text!r}: a study on one machine listens on plain tcp, not {protocol!r} ({example}; "
            "TLS across machines: docs/deploy.md)"
        )
    found = _TCP_ENDPOINT.match(text)
    if found is None:
        raise argparse.ArgumentTypeError(f"{text!r} is not a TCP endpoint: {example}")
    host, port = found.group(1), int(found.group(2))
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(
            f"{text!r}: port {port} is not one of 1-65535 (leave out --listen for a free one)"
        )
    if host.strip("[]") in ("0.0.0.0", "::"):
        raise argparse.ArgumentTypeError(
            f"{text!r}: give the address to listen on (127.0.0.1, or one of this machine's), not "
            "every interface"
        )
    return text


def _run(args: argparse.Namespace, _rest: list[str]) -> int:
    from amps.launcher import StudyFailed, print_table, run_study_file

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    stop_on_signals()  # SIGTERM stops a study like Ctrl-C: everything ended, partial results kept
    out = stdout_console()
    try:
        result = run_study_file(
            args.study,
            args.runs,
            verbose=args.verbose,
            host=args.host,
            security=args.security,
            insecure=args.insecure,
            engine=args.engine,
            progress=not args.no_progress,
            listen=args.listen,
        )
    except StudyFileError as exc:
        out.print(f"[red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
        return 2
    except StudyFailed as exc:
        out.print(f"[red]study failed:[/] {escape(str(exc))}", highlight=False)
        return 1
    print_table(out, result)
    if result.interrupted:
        out.print(f"[yellow]interrupted: partial results in {result.run_dir}[/]")
        return 130
    return 0


def _sweep(args: argparse.Namespace, _rest: list[str]) -> int:
    from amps.sweep import (
        SweepFileError,
        check_environments,
        default_out,
        default_parallel,
        describe,
        load_sweep,
        report,
        run_sweep,
    )

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    stop_on_signals()  # SIGTERM stops a study like Ctrl-C: everything ended, partial results kept
    out = stdout_console()
    try:
        sweep = load_sweep(args.sweep)
        check_environments(sweep)  # before any point starts, as `amps run` does of a study
    except SweepFileError as exc:
        out.print(f"[red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
        return 2
    folder = args.out or default_out(sweep)
    if args.dry_run:
        describe(out, sweep, folder)
        return 0
    if args.backend == "local":
        given = [f for f in SLURM_FLAGS if getattr(args, f.lstrip("-").replace("-", "_"))]
        if given:
            out.print(f"[red]error:[/] {given[0]} is for --backend slurm", highlight=False)
            return 2
        parallel = args.parallel or default_parallel(args.engine)
        out.print(
            f"sweep {sweep.meta.id}: {count(len(sweep.points), 'point')}, {parallel} at a time "
            f"({args.engine} engine), in {folder}",
            highlight=False,
        )
        result = run_sweep(
            sweep,
            folder,
            parallel,
            stderr_console(),
            engine=args.engine,
            progress=not args.no_progress,
        )
        return report(out, sweep, result)
    return _sweep_on_slurm(args, out, sweep, folder)


SLURM_FLAGS = (
    "--partition",
    "--time-min",
    "--mem-gb",
    "--cpus-per-task",
    "--array-parallelism",
    "--points-per-task",
    "--on-interrupt",
)
"""The flags of `amps sweep --backend slurm` (each, but --on-interrupt, a `[sweep.slurm]` field)."""


def _sweep_on_slurm(args: argparse.Namespace, out: Console, sweep: Any, folder: Path) -> int:
    from amps.slurm import SlurmError, SlurmOptions, missing
    from amps.sweep import report, run_sweep

    if args.parallel:
        out.print(
            "[red]error:[/] --parallel is for --backend local; with slurm, --array-parallelism",
            highlight=False,
        )
        return 2
    lacking = missing()
    if lacking:
        out.print(f"[red]error:[/] {escape(lacking)}", highlight=False, soft_wrap=True)
        return 2
    flags = {
        "partition": args.partition,
        "time_min": args.time_min,
        "mem_gb": args.mem_gb,
        "cpus_per_task": args.cpus_per_task,
        "array_parallelism": args.array_parallelism,
        "points_per_task": args.points_per_task,
    }
    settings = sweep.meta.slurm.model_copy(update={k: v for k, v in flags.items() if v is not None})
    options = SlurmOptions(settings, on_interrupt=args.on_interrupt or "ask")
    out.print(
        f"sweep {sweep.meta.id}: {count(len(sweep.points), 'point')} as a SLURM job array "
        f"({args.engine} engine), in {folder}",
        highlight=False,
    )
    try:
        result = run_sweep(
            sweep,
            folder,
            1,
            stderr_console(),
            engine=args.engine,
            slurm=options,
            progress=not args.no_progress,
        )
    except SlurmError as exc:
        out.print(f"[red]error:[/] {escape(str(exc))}", highlight=False)
        return 1
    return report(out, sweep, result)


def _fronts(args: argparse.Namespace, _rest: list[str]) -> int:
    from amps.sweep import plot_fronts, read_summaries

    try:
        points = read_summaries(args.summaries)
    except OSError as exc:
        print(f"error: cannot read {exc.filename}: {exc.strerror}", file=sys.stderr)
        return 2
    if not plot_fronts(points, args.out, args.title):
        print("error: no sweep point with both a mean AUC and mean labels", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0


def _check(args: argparse.Namespace, _rest: list[str]) -> int:
    from amps.launcher import check_environments

    out = stdout_console()
    try:
        spec = load_study(args.study)
        check_environments(spec, str(args.study))
    except StudyFileError as exc:
        out.print(f"[red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
        return 2
    runs = spec.robot_runs()
    out.print(f"{args.study}: valid; {count(len(runs), 'robot')}:")
    for run in runs:
        episodes = count(run.episodes, "episode")
        late = run.start_after_actions
        start = f"; starts once each teammate took {count(late, 'action')}" if late else ""
        out.print(f"  {run.robot:<24} {run.condition:<16} {run.env.id} ({episodes}{start})")
    teacher = spec.teacher
    if teacher is not None and teacher.answer_actions is not None:
        shared = sum(run.teacher is not None for run in runs)
        out.print(
            f"teacher {teacher.name}: one teacher for {count(shared, 'robot')}, each answer "
            f"taking {count(teacher.answer_actions, 'action')} of the fleet's time; its queue "
            f"served by {teacher.allocation}, an item expiring after "
            f"{count(teacher.expire_actions, 'action')}",
            highlight=False,
        )
    return 0


def _envs(_args: argparse.Namespace, _rest: list[str]) -> int:
    from services.sim.envs import list_environments, make_task

    for env_id in list_environments():
        task = make_task(env_id)
        names = task.action_names
        shown = ", ".join(names if len(names) <= 8 else [*names[:5], "…"])
        states = f"{task.n_states:>5} state{'' if task.n_states == 1 else 's'}"
        actions = f"{task.n_actions:>3} action{'' if task.n_actions == 1 else 's'}"
        print(f"{env_id:<24} {states:<13} {actions:<11} ({shown})")
    return 0


def _conditions(_args: argparse.Namespace, _rest: list[str]) -> int:
    from services.learner.conditions import REGISTRY, describe

    for name, cls in sorted(REGISTRY.items()):
        traits = [t for t in ("uses_teacher", "uses_model", "scheduled") if getattr(cls, t)]
        print(f"{name:<24} {', '.join(traits) or '-'}")
        print(f"    {describe(name)}")
    return 0


def _protocol(args: argparse.Namespace, _rest: list[str]) -> int:
    from schemas.reference import protocol_json_schema_text, protocol_markdown

    text = protocol_json_schema_text() if args.json_schema else protocol_markdown()
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.write_text(text, encoding="utf-8")
        print(f"wrote {args.out}")
    return 0


def _no_progress_flag(parser: argparse.ArgumentParser, unit: str) -> None:
    parser.add_argument(
        "--no-progress",
        action="store_true",
        help=f"show no progress: neither the live bar of {unit} done (on a terminal) nor the "
        f"line of progress every {PIPED_PROGRESS_S:.0f} s (when the output is not a terminal: "
        "piped, to a file, CI); errors, warnings and the results are still printed",
    )


class CommandsFormatter(argparse.HelpFormatter):
    """argparse's help, with every command's one-line help on its name's line: Python before
    3.13 leaves the commands' own indentation out of the room it keeps for their names, so the
    longest names (`recommend`, `conditions`) went on a line of their own."""

    def add_argument(self, action: argparse.Action) -> None:
        super().add_argument(action)
        if isinstance(action, argparse._SubParsersAction) and action.help is not argparse.SUPPRESS:
            names = [len(self._format_action_invocation(a)) for a in action._get_subactions()]
            indent = self._current_indent + self._indent_increment
            self._action_max_length = max(self._action_max_length, max(names, default=0) + indent)


def build_parser() -> argparse.ArgumentParser:
    """The `amps` command: each group of its commands added by its own function below."""
    parser = argparse.ArgumentParser(
        prog="amps",
        formatter_class=CommandsFormatter,
        description="Active Attention-Modified Policy Shaping: robots that learn from a busy "
        "teacher. Run a study, or start one of its services.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_run(sub)
    _add_sweep(sub)
    _add_sweep_readers(sub)
    _add_reference_commands(sub)
    _add_deployment_commands(sub)
    _add_record_commands(sub)
    _add_service_commands(sub)
    return parser


def _add_run(sub: Commands) -> None:
    """`amps run`: a study on this machine, or one host's share of it."""
    p = sub.add_parser("run", help="run a study file, then write and print its results")
    p.description = (
        "Run a study file: its services (the simulator, the teacher, a learner per robot, "
        "the recorder, and the trainer when a condition uses the feedback model) as separate "
        "processes over a loopback Zenoh endpoint (it says which; --listen chooses it), "
        "or with --engine inprocess their cores in this one process. Shows progress, then "
        "writes the results (CSV files, learning-curve PNGs and the study's store) into a new "
        'run folder and prints them. With an outside teacher ([teacher] kind = "external") '
        "it starts everything but the teacher, writes the teacher's Zenoh configuration into "
        "the run folder (teacher-zenoh.json5) and waits for the teacher to join."
    )
    p.add_argument("study", type=Path, help="study file (TOML), e.g. deploy/studies/demo.toml")
    p.add_argument(
        "--runs", type=Path, default=Path("runs"), help="where run folders go (default: runs/)"
    )
    p.add_argument("-v", "--verbose", action="store_true", help="services log debug messages")
    p.add_argument(
        "--engine",
        choices=ENGINES,
        default="processes",
        help="processes: every service its own process over Zenoh (default); inprocess: the "
        "same cores in this one process, no bus (oracle studies; same numbers, much faster)",
    )
    p.add_argument(
        "--listen",
        type=listen_endpoint,
        metavar="ENDPOINT",
        help="the Zenoh endpoint the study listens on, e.g. tcp/127.0.0.1:7450 (default: a free "
        "loopback port); where an outside teacher connects",
    )
    p.add_argument("--host", metavar="NAME", help="run this host's share of a study across hosts")
    p.add_argument(
        "--security",
        type=Path,
        metavar="FOLDER",
        help="this host's folder of `amps security init` (default: security/STUDY/hosts/HOST)",
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        help="across hosts without TLS, passwords or access control (loudly)",
    )
    _no_progress_flag(p, "episodes")
    p.set_defaults(handler=_run)


def _add_sweep(sub: Commands) -> None:
    """`amps sweep`: a grid of studies, here or on a SLURM cluster."""
    p = sub.add_parser("sweep", help="run a grid of studies in parallel, then tabulate them")
    p.description = (
        "Run a sweep file: one study per condition × parameter combination × seed block, each "
        "by `amps run` in a subprocess, several at a time. Finished points are kept and not "
        "run again. Writes results.csv (one row per robot run), sweep_summary.csv, sweep.png "
        "and fronts.png into the output folder. The file format is in docs/measures.md."
    )
    p.add_argument("sweep", type=Path, help="sweep file (TOML), e.g. deploy/sweeps/smoke.toml")
    p.add_argument(
        "--parallel",
        type=_positive_int,
        metavar="N",
        help="points run at the same time (default: the number of cores in process; with "
        "--engine processes, one per 4 cores, as each point starts several processes)",
    )
    p.add_argument("--out", type=Path, help="output folder (default: runs/sweeps/<sweep id>/)")
    p.add_argument(
        "--engine",
        choices=ENGINES,
        default="inprocess",
        help="how each point's study runs: inprocess (default: one process per point, no bus; "
        "the same numbers as processes, many times faster) or processes (each service its "
        "own process over Zenoh, as `amps run` does by default)",
    )
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="validate the sweep file and list its points (and which have finished); run nothing",
    )
    _no_progress_flag(p, "episodes and points")
    p.add_argument(
        "--backend",
        choices=("local", "slurm"),
        default="local",
        help="where the points run: local (default: on this machine, --parallel at a time) or "
        "slurm (one SLURM job array, a task per point, through submitit; run it on a login "
        "node, with the output folder on the cluster's shared filesystem; docs/cluster.md)",
    )
    slurm = p.add_argument_group(
        "slurm backend", "each flag wins over the sweep file's [sweep.slurm] field of its name"
    )
    slurm.add_argument(
        "--partition",
        metavar="NAME",
        help="partition to queue the array in (default: the cluster's default partition)",
    )
    slurm.add_argument(
        "--time-min",
        type=_positive_int,
        metavar="MIN",
        help="time limit of each array task (all its points), in minutes (default 60)",
    )
    slurm.add_argument(
        "--mem-gb",
        type=_positive_float,
        metavar="GB",
        help="memory of each task, in GB (default 4)",
    )
    slurm.add_argument(
        "--cpus-per-task",
        type=_positive_int,
        metavar="N",
        help="CPUs of each task (default: 1 in process, 4 with --engine processes)",
    )
    slurm.add_argument(
        "--array-parallelism",
        type=_positive_int,
        metavar="N",
        help="at most N of the array's tasks run at the same time (default 64)",
    )
    slurm.add_argument(
        "--points-per-task",
        type=_positive_int,
        metavar="N",
        help="points each task runs, one after the other (default 1; --time-min is the task's)",
    )
    slurm.add_argument(
        "--on-interrupt",
        choices=("ask", "cancel", "keep"),
        help="what Ctrl-C (or SIGTERM) does to the array's unfinished tasks: ask (default: ask "
        "on a terminal, else keep), cancel them (scancel), or keep them running; either way, "
        "running the same command again picks up where it stopped",
    )
    p.set_defaults(handler=_sweep)


def _add_sweep_readers(sub: Commands) -> None:
    """`amps fronts` and `amps recommend`: read sweeps' results."""
    p = sub.add_parser("fronts", help="draw the AUC-against-labels fronts of one or more sweeps")
    p.description = (
        "Draw each base study's AUC against labels, one dot per sweep point (mean ± std over "
        "its seeds), with each condition's Pareto front, from the sweep_summary.csv of one or "
        "more sweeps (or their folders) over the same base studies."
    )
    p.add_argument("summaries", type=Path, nargs="+", help="sweep_summary.csv files or folders")
    p.add_argument("--out", type=Path, default=Path("fronts.png"), help="PNG (fronts.png)")
    p.add_argument("--title", default="AUC against labels", help="the figure's title")
    p.set_defaults(handler=_fronts)

    from amps.recommend import add_recommend_arguments, recommend_main

    p = sub.add_parser("recommend", help="pick the sweep point that fits a labels or AUC budget")
    add_recommend_arguments(p)
    p.set_defaults(handler=lambda a, _r: recommend_main(a))


def _add_reference_commands(sub: Commands) -> None:
    """What a study can hold: `amps check`, `envs`, `conditions`, `protocol`."""
    p = sub.add_parser("check", help="check a study file as `amps run` does, and list its robots")
    p.description = (
        "Check a study file with the checks `amps run` makes before it starts anything (every "
        "field, and each environment made with its arguments), then list the robots it "
        "would run. Exit code 2, with the file and field in one line, if it would not run."
    )
    p.add_argument("study", type=Path, help="study file (TOML)")
    p.set_defaults(handler=_check)

    p = sub.add_parser("envs", help="list the environments the simulator serves")
    p.description = "List the environments the simulator serves, with their sizes."
    p.set_defaults(handler=_envs)

    p = sub.add_parser("conditions", help="list the learning conditions a study can run")
    p.description = (
        "List the learning conditions (services/learner/conditions.py), with their traits: "
        "uses_teacher (queries and attention), uses_model (the feedback model), scheduled (the "
        "teacher's present/away schedule applies)."
    )
    p.set_defaults(handler=_conditions)

    p = sub.add_parser("protocol", help="print the protocol reference (Markdown or JSON Schema)")
    p.description = (
        "Print the wire protocol reference, generated from the message models: Markdown "
        "(docs/protocol.md), or with --json-schema one JSON Schema of every message "
        "(docs/protocol.schema.json)."
    )
    p.add_argument(
        "--json-schema",
        action="store_true",
        help="print one JSON Schema (draft 2020-12) of every message instead of the Markdown",
    )
    p.add_argument("--out", type=Path, help="write it to this file instead of stdout")
    p.set_defaults(handler=_protocol)


def _add_deployment_commands(sub: Commands) -> None:
    """Across machines: `amps router`, `probe`, `security init`."""
    from amps.hosts import add_security_arguments, security_main
    from amps.router import add_probe_arguments, add_router_arguments, probe_main, router_main

    p = sub.add_parser("router", help="run a study's Zenoh router (TLS, access control)")
    p.description = "Run a Zenoh session in router mode, the hub of a study across hosts."
    add_router_arguments(p)
    p.set_defaults(handler=lambda a, _r: router_main(a))

    p = sub.add_parser("probe", help="measure step and label latency through the router")
    p.description = "Measure the step round trip and label latency through a study's router."
    add_probe_arguments(p)
    p.set_defaults(handler=lambda a, _r: probe_main(a))

    p = sub.add_parser(
        "security", help="make a study's CA, certificates, passwords and access rules"
    )
    p.description = "Create a study's security bundle for a deployment across hosts."
    security_sub = p.add_subparsers(dest="security_command", required=True, metavar="COMMAND")
    p = security_sub.add_parser("init", help="create the bundle from the study's [hosts]")
    add_security_arguments(p)
    p.set_defaults(handler=lambda a, _r: security_main(a))


def _add_record_commands(sub: Commands) -> None:
    """A recorded study: `amps report`, `replay`."""
    from amps.report import add_report_arguments, report_main

    p = sub.add_parser("report", help="write a run's or a sweep's report: HTML, Markdown, figures")
    add_report_arguments(p)
    p.set_defaults(handler=lambda a, _r: report_main(a))

    from amps.replay import add_replay_arguments, replay_main

    p = sub.add_parser("replay", help="re-publish a recorded study on the bus")
    add_replay_arguments(p)
    p.set_defaults(handler=lambda a, _r: replay_main(a))


def _add_service_commands(sub: Commands) -> None:
    """Each service's own command line, as `amps COMMAND` (main hands it the rest)."""
    for program in PROGRAMS:  # each runs its service's own command line (main below)
        p = sub.add_parser(program.command, help=program.help, add_help=False)
        p.set_defaults(service=program.command)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    modules = {program.command: program.module for program in PROGRAMS}
    if argv and argv[0] in modules:
        cli = importlib.import_module(f"{modules[argv[0]]}.cli")
        result: int = cli.main(argv[1:], prog=f"amps {argv[0]}")
        return result
    args = parser.parse_args(argv)
    handler: Handler = args.handler
    try:
        return handler(args, [])
    except KeyboardInterrupt:  # a command stopped before it could say what it had done
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
