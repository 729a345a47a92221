"""A warm successor of a service: ``python -m services.run.launcher.standby MODULE``.

Most of what a respawned service costs is its start-up, and most of that is Python imports (PyBullet,
OMPL, SciPy: ``import robots.controller`` alone takes 0.8 s of CPU, 2 s of wall time on a loaded
machine). A steady launch (runtime.py) starts this process for a service with ``standby = true``
once the service is ready: it imports what ``python -m MODULE`` would (MODULE, or a package's
``MODULE.__main__``, whose ``main`` stays behind its ``__name__`` guard) and waits on stdin. It has
the service's environment, deploy file, process group and priority already, and no zenoh session.

When the service fails, the launcher writes the service's arguments (a JSON list, one line) to it:
it then runs ``MODULE`` as ``__main__`` with them, as ``python -m MODULE ARGS`` would, and from then
on it *is* the service (the launcher supervises its pid). End of input without a line: it exits 0.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
import runpy
import sys


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m services.run.launcher.standby MODULE", file=sys.stderr)
        return 2
    module = args[0]
    spec = importlib.util.find_spec(module)
    if spec is None:
        print(f"standby: no module {module!r}", file=sys.stderr)
        return 2
    importlib.import_module(f"{module}.__main__" if spec.submodule_search_locations is not None else module)
    line = sys.stdin.buffer.readline()
    if not line.strip():
        return 0
    service_args = json.loads(line)
    devnull = os.open(os.devnull, os.O_RDONLY)  # as a service started with stdin = DEVNULL
    os.dup2(devnull, 0)
    os.close(devnull)
    sys.argv = [module, *(str(a) for a in service_args)]
    runpy.run_module(module, run_name="__main__", alter_sys=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
