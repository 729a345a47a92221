"""``apprentice``: one console script, one module per subcommand.

Each subcommand module defines ``add_arguments(parser)`` and
``run(args) -> int``; modules are imported only when their command runs, so
``apprentice --help`` is fast and a broken optional part cannot break the rest.
Exit codes: 0 ok, 1 failed, 2 bad input (arguments, files, config).
"""

from __future__ import annotations

import importlib
import math
import os
import sys
from collections.abc import Sequence

from protocols.errors import EXIT_FAILED, EXIT_USAGE, ApprenticeError, exit_status
from services.argparsing import Parser as _Parser
from services.argparsing import bound_numbers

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


if __name__ == "__main__":
    sys.exit(main())
