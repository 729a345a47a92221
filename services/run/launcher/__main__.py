"""``python -m services.run.launcher MANIFEST.toml ...``: the same as ``apprentice launch``."""

from __future__ import annotations

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
