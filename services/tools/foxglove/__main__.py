"""``python -m services.tools.foxglove [--port N] [...]``: the live view as a launchable service."""

from __future__ import annotations

import sys

from protocols.service import run_service

from .view import NAME, build_parser, main

if __name__ == "__main__":
    sys.exit(run_service(NAME, build_parser(), main))
