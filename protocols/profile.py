"""The tick profile's record: the parts of a lockstep tick and the line sim_host logs per episode
(``profile of episode N (active A,B): {json}``), which ``apprentice bench sim --profile`` reads back
from a run's ``logs/sim.log``. Here, not in sim_host, because the writer (sim_host/profile.py) and the
reader (services/bench/profile.py) are in rooms that may share only protocols."""

from __future__ import annotations

import json
import re
from pathlib import Path

PARTS = ("publish", "wait", "apply", "physics")
CPU_PARTS = ("publish_cpu", "physics_cpu")

_LINE = re.compile(r"profile of episode (\d+) \(active ([^)]*)\): (\{.*\})\s*$")


def log_line(episode: int, active: list[str], ms: dict[str, float]) -> str:
    """The line sim_host logs for the ending ``episode``: its ``active`` robots and ms per tick by part."""
    return f"profile of episode {episode} (active {','.join(active)}): {json.dumps(ms, sort_keys=True)}"


def read_log(path: Path) -> list[tuple[int, tuple[str, ...], dict[str, float]]]:
    """(episode, active robots, ms per tick) of every profile line of a sim_host log, in order."""
    out = []
    for line in path.read_text(errors="replace").splitlines():
        mt = _LINE.search(line)
        if mt:
            out.append((int(mt.group(1)), tuple(a for a in mt.group(2).split(",") if a), json.loads(mt.group(3))))
    return out
