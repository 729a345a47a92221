"""``apprentice record -o FILE [--keys EXPR ...] [--exclude EXPR ...] [--split-size MB] [--split-duration S]``."""

from __future__ import annotations

import argparse

from . import service


def add_arguments(p: argparse.ArgumentParser) -> None:
    service.add_arguments(p)


def run(args: argparse.Namespace) -> int:
    return service.run_args(args)
