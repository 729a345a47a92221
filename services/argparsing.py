"""The parsers of every ``apprentice`` command: one error line and exit 2, help pages without raw reST,
every float option finite and every int option within 64 bits. ``services.cli`` builds its parsers
with these; a command that makes a parser of its own (``apprentice bench NAME``) uses them too."""

from __future__ import annotations

import argparse
import math
import re
import sys

from protocols.errors import EXIT_USAGE

_REST_ROLE = re.compile(r":(?:mod|class|func|meth|attr|data|obj|exc):`~?([^`]+)`")
_REST_LITERAL = re.compile(r"``([^`]+)``")


def plain_text(text: str) -> str:
    """A docstring's reST as a help page shows it: ``:mod:`x``` and ````x```` become x."""
    return _REST_LITERAL.sub(r"\1", _REST_ROLE.sub(r"\1", text))


class Parser(argparse.ArgumentParser):
    """Every command's parser: one error line and exit 2; help pages without raw reST (descriptions and
    epilogs come from docstrings)."""

    def format_help(self) -> str:
        return plain_text(super().format_help())

    def format_usage(self) -> str:
        return plain_text(super().format_usage())

    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


INT_LIMIT = 2**63 - 1


def _finite_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise ValueError(text)
    return v


def _int64(text: str) -> int:
    v = int(text)
    if not -INT_LIMIT - 1 <= v <= INT_LIMIT:
        raise ValueError(text)
    return v


_finite_float.__name__ = "finite float"  # argparse's message: "invalid finite float value: 'nan'"
_int64.__name__ = "64-bit int"


def bound_numbers(parser: argparse.ArgumentParser) -> None:
    """Every ``float`` option of every command is finite and every ``int`` option fits 64 bits (nan, inf
    and 10**30 are refused by argparse itself: one line naming the option, exit 2); each command checks
    its own tighter ranges. Sub-commands (``topic echo``) are walked too."""
    for action in parser._actions:
        if action.type is float:
            action.type = _finite_float
        elif action.type is int:
            action.type = _int64
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                bound_numbers(sub)
