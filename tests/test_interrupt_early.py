"""Ctrl-C at any moment of a command ends it with exit 130 and a line, never a traceback: also
before a study's services have started (caught once as a test of `amps run --listen` sent
SIGINT while the launcher was still making its plan)."""

from __future__ import annotations

import argparse
import io
from pathlib import Path

import pytest
from rich.console import Console

from amps import cli
from amps.launcher import Launcher, RunResult, print_table
from schemas.study import parse_study


def test_a_study_stopped_before_its_services_start_is_an_interrupted_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    spec = parse_study({"study": {"id": "w"}, "robots": [{"condition": "q_learning"}]})
    launcher = Launcher(spec, None, tmp_path, console=Console(file=io.StringIO()))

    def interrupted(_run_dir: Path) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(launcher, "_local_share", interrupted)
    result = launcher.run()
    assert result.interrupted and result.table == [] and result.run_dir.is_dir()
    out = io.StringIO()
    print_table(Console(file=out, width=120), result)
    assert "no results" in out.getvalue()


def test_any_command_stopped_by_ctrl_c_exits_130_without_a_traceback(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def stopped(_args: argparse.Namespace, _rest: list[str]) -> int:
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_envs", stopped)
    assert cli.main(["envs"]) == 130
    said = capsys.readouterr()
    assert "interrupted" in said.err and "Traceback" not in said.err + said.out


def test_an_empty_result_is_said_in_a_line() -> None:
    out = io.StringIO()
    print_table(Console(file=out, width=120), RunResult(Path("r"), [], [], interrupted=True))
    assert out.getvalue().strip() == "no results: no robot finished an episode"


@pytest.mark.parametrize(
    "stage", ["_collect_from", "_start_services", "_wait_for_services", "_follow"]
)
def test_ctrl_c_at_each_stage_of_a_studys_start_stops_everything_it_started(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, stage: str
) -> None:
    """Ctrl-C before the services start, once they are started, while the launcher waits for
    them, and once the robots run: an interrupted run, every process it started ended, its
    session closed (a session left open could hang the process)."""
    from amps.processes import Child, ProcessGroup
    from services.bus import Bus

    spec = parse_study(
        {"study": {"id": "w", "episodes": 3}, "robots": [{"condition": "q_learning"}]}
    )
    launcher = Launcher(spec, None, tmp_path, console=Console(file=io.StringIO()))
    started: list[Child] = []
    sessions: list[Bus] = []
    start, bus_init, original = ProcessGroup.start, Bus.__init__, getattr(Launcher, stage)

    def start_and_note(self: ProcessGroup, *args: object, **kwargs: object) -> Child:
        child = start(self, *args, **kwargs)  # type: ignore[arg-type]
        started.append(child)
        return child

    def note_session(self: Bus, *args: object, **kwargs: object) -> None:
        bus_init(self, *args, **kwargs)  # type: ignore[arg-type]
        sessions.append(self)

    def interrupted(self: Launcher, *args: object, **kwargs: object) -> None:
        if stage in ("_start_services", "_follow"):  # the processes up, then Ctrl-C
            if stage == "_follow":
                procs = args[0]
                assert isinstance(procs, ProcessGroup) and procs.children
            else:
                original(self, *args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(ProcessGroup, "start", start_and_note)
    monkeypatch.setattr(Bus, "__init__", note_session)
    monkeypatch.setattr(Launcher, stage, interrupted)
    result = launcher.run()
    assert result.interrupted
    assert (stage == "_collect_from") == (not started)
    assert all(child.returncode() is not None for child in started), [c.name for c in started]
    assert sessions and all(bus._closed.is_set() for bus in sessions)
