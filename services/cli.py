"""``apprentice``: one console script, one module per subcommand.

Each subcommand module defines ``add_arguments(parser)`` and
``run(args) -> int``; modules are imported only when their command runs, so
``apprentice --help`` is fast and a broken optional part cannot break the rest.
Exit codes: 0 ok, 1 failed, 2 bad input (arguments, files, config).
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import re
import sys
from collections.abc import Sequence

from protocols.errors import EXIT_FAILED, EXIT_USAGE, ApprenticeError, exit_status

COMMANDS: dict[str, tuple[str, str]] = {
    "run": (
        "services.run.orchestrator.cli",
        "run the whole pipeline: expert, IRL, sampling, best response, team",
    ),
    "launch": ("services.run.launcher.cli", "launch the services of a manifest as separate processes"),
    "router": ("services.nodes.router", "run a zenoh router in this process"),
    "acl": ("services.tools.acl", "the zenoh ACL, key table and per-role credentials of a secure deployment"),
    "certs": ("services.tools.certs", "TLS certificates of a secure deployment: a CA, the router's, one per role"),
    "record": ("services.nodes.recorder.cli", "record every message under the namespace to MCAP"),
    "replay": ("services.nodes.replay", "republish a recording byte-for-byte with its timing"),
    "info": ("services.tools.mcapinfo", "channels, schemas, counts, rates, duration and truncation of a recording"),
    "topic": ("services.tools.introspect.topic", "the keys of a running system: list, echo, hz (like ros2 topic)"),
    "node": ("services.tools.introspect.node", "the services of a running system that are alive: role, pid, host"),
    "replay-ctl": ("services.tools.replay_ctl", "steer a running replay: pause, resume, seek, rate, step, status"),
    "irl": ("services.nodes.planner.offline", "learn the expert's reward from a recording (MaxEnt IRL)"),
    "export-mdp": ("services.nodes.planner.export", "write the debris MDP and trajectories to .npz"),
    "export": ("services.tools.foxglove.export", "convert a recording: foxglove (JSON channels, top view, logs)"),
    "view": (
        "services.tools.foxglove.view",
        "serve a running system live to Foxglove (WebSocket): top view, every key",
    ),
    "bench": ("services.bench.cli", "benchmarks (NAME: see apprentice bench --help)"),
    "env": ("services.envs.check", "Gymnasium / PettingZoo environments of the task: API checks and speed"),
}


_REST_ROLE = re.compile(r":(?:mod|class|func|meth|attr|data|obj|exc):`~?([^`]+)`")
_REST_LITERAL = re.compile(r"``([^`]+)``")


def plain_text(text: str) -> str:
    """A docstring's reST as a help page shows it: ``:mod:`x``` and ````x```` become x."""
    return _REST_LITERAL.sub(r"\1", _REST_ROLE.sub(r"\1", text))


class _Parser(argparse.ArgumentParser):
    """Every command's parser: one error line and exit 2; help pages without raw reST (descriptions and
    epilogs come from docstrings)."""

    def format_help(self) -> str:
        return plain_text(super().format_help())

    def format_usage(self) -> str:
        return plain_text(super().format_usage())

    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def build_parser(argv: Sequence[str]) -> tuple[_Parser, str | None]:
    parser = _Parser(
        prog="apprentice",
        description=(
            "A learner robot watches an expert sort debris, learns its reward by MaxEnt IRL and the "
            "unseen interactions by Bayes-adaptive counts, and joins it as an ad-hoc teammate."
        ),
        epilog="Run 'apprentice COMMAND --help' for a command's options.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, (module, help_text) in COMMANDS.items():
        if name == "bench":  # every bench by name, from its own table (a light module: no bench is imported)
            from services.bench.cli import BENCHES

            help_text = "benchmarks: " + ", ".join(BENCHES)
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            mod = importlib.import_module(module)
            mod.add_arguments(p)
            bound_numbers(p)
            p.set_defaults(_run=mod.run, _parser=p)
    return parser, chosen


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


def main(argv: Sequence[str] | None = None) -> int:
    try:
        return _main(list(sys.argv[1:] if argv is None else argv))
    except BrokenPipeError:  # also from a help page or from argparse's own output
        return _reader_left()


def _main(argv: list[str]) -> int:
    parser, _ = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return EXIT_USAGE
    for dest, value in vars(args).items():  # what an option's own type let through (a custom type's inf)
        if isinstance(value, float) and not math.isfinite(value):
            args._parser.error(f"argument --{dest.replace('_', '-')}: not a finite number: {value}")
    try:
        rc: int = args._run(args)
        sys.stdout.flush()  # here, so that a closed pipe is met inside main, not at interpreter exit
        return rc
    except BrokenPipeError:
        raise
    except ApprenticeError as e:
        return exit_status(f"apprentice {args.command}", e)
    except KeyboardInterrupt:
        print(f"apprentice {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        if os.environ.get("APPRENTICE_DEBUG"):
            raise
        print(
            f"apprentice {args.command}: failed: {type(e).__name__}: {e} (APPRENTICE_DEBUG=1 for a traceback)",
            file=sys.stderr,
        )
        return EXIT_FAILED


def _reader_left() -> int:
    """stdout's reader closed the pipe (``apprentice info FILE | head``): the reader chose to stop, so
    this is no failure. Exit 0 quietly; stdout goes to /dev/null so the exit's own flush raises nothing."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)
    return 0


Parser = _Parser  # for the commands that make parsers of their own (apprentice bench NAME)


if __name__ == "__main__":
    sys.exit(main())
