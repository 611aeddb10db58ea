"""`amps --help`: every command with a one-line help on its name's line, at 80 columns."""

from __future__ import annotations

import argparse
import re

import pytest

from amps.cli import build_parser


def commands(parser: argparse.ArgumentParser) -> dict[str, str | None]:
    [sub] = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    helps = {a.dest: a.help for a in sub._get_subactions()}
    return {name: helps.get(name) for name in sub.choices}


@pytest.mark.parametrize("columns", [80, 120])
def test_every_command_has_one_line_of_help_on_its_line(
    monkeypatch: pytest.MonkeyPatch, columns: int
) -> None:
    monkeypatch.setenv("COLUMNS", str(columns))
    parser = build_parser()
    text = parser.format_help()
    listing = text.split("  COMMAND\n", 1)[1].split("\n\n", 1)[0].splitlines()
    names = commands(parser)
    assert [line.split()[0] for line in listing] == list(names)  # no continuation lines
    for line, (name, help_text) in zip(listing, names.items(), strict=True):
        assert help_text and re.fullmatch(rf"    {name} +{re.escape(help_text)}", line), line
        assert help_text[0].islower() and not help_text.endswith(".")
        assert len(line) <= columns - 2


def test_the_report_and_check_helps_say_what_they_do(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "80")
    names = commands(build_parser())
    assert names["report"] == "write a run's or a sweep's report: HTML, Markdown, figures"
    assert names["check"] == "check a study file as `amps run` does, and list its robots"
