"""Wording shared by the `amps` command's output, tables and plots."""

from __future__ import annotations


def count(n: int, noun: str) -> str:
    """'1 robot', '2 robots', '0 robots': a number and its noun, in the singular for one."""
    return f"{n} {noun}{'' if n == 1 else 's'}"
