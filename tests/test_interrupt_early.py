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
