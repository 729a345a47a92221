"""``python -m services.nodes.recorder -o FILE [...]``: the recorder as a launchable service."""

from __future__ import annotations

import sys

from protocols.service import run_service

from .service import NAME, build_parser, main

if __name__ == "__main__":
    sys.exit(run_service(NAME, build_parser(), main))
