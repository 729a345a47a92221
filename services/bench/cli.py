"""``apprentice bench NAME [--json] ...``: one module per benchmark under services.bench.

A benchmark module defines ``add_arguments(parser)`` and ``run(args) -> int``;
only the chosen one is imported.
"""

from __future__ import annotations

import argparse
import importlib

from protocols.service import EXIT_OK
from services.argparsing import Parser, bound_numbers  # one error line, exit 2; help without raw reST

BENCHES = {
    "wire": ("services.bench.wire", "protocols vs raw zenoh throughput/latency; recorder lossless rate"),
    "sim": ("services.bench.sim", "expert success over seeds; multi-process RTF vs bare PyBullet"),
    "irl": ("services.bench.irl", "our MaxEnt IRL vs PyPI irl-maxent on the exported problem"),
    "bayes": (
        "services.bench.bayes",
        "Bayes-adaptive sampling: L∞ every 100 episodes; episodes/s, 1 vs 2 workers",
    ),
    "repro": ("services.bench.repro", "same seed, same run: two launches (one beside a CPU hog) and a trial alone"),
    "view": ("services.bench.view", "the live Foxglove view's cost: RTF of the same episodes with and without it"),
    "perception": (
        "services.bench.perception",
        "the observer's camera against its state source: accuracy, IRL divergence over noise; RTF cost",
    ),
    "attack": (
        "services.bench.attack",
        "the red team: each attack beside a real run on default, --insecure and the secure deploy",
    ),
    "team": ("services.bench.team", "teams of N robots: sorted, time vs the expert alone, BR cost, RTF vs bare"),
    "failures": (
        "services.bench.failures",
        "kill -9 of each service of a run (and a Ctrl-C): wall s until apprentice run ends, target 2 s",
    ),
    "chaos": (
        "services.bench.chaos",
        "a run whose services (the orchestrator included) are killed or frozen at random equals a clean one",
    ),
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    lines = "\n".join(f"  {k:<6} {v[1]}" for k, v in BENCHES.items())
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = f"benchmarks:\n{lines}\n\nRun 'apprentice bench NAME --help' for a benchmark's options."
    p.add_argument("bench", choices=sorted(BENCHES), metavar="NAME", help="which benchmark")
    p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)


def run(args: argparse.Namespace) -> int:
    module, help_text = BENCHES[args.bench]
    mod = importlib.import_module(module)
    sp = Parser(prog=f"apprentice bench {args.bench}", description=help_text)
    sp.add_argument("--json", action="store_true", help="print one JSON object (figures, machine, versions)")
    mod.add_arguments(sp)
    bound_numbers(sp)  # every float finite, every int in 64 bits, as for every command
    bargs = sp.parse_args(args.rest)
    rc: int | None = mod.run(bargs)
    return rc if rc is not None else EXIT_OK
