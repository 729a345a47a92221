"""Service log lines (the launcher's ``logs/NAME.log``) with a time each, for ``foxglove.Log``.

A service logs ``HH:MM:SS name[pid] LEVEL text`` (:func:`protocols.service.setup_logging`, local
time, no date); other lines (the launcher's own, a library's banner, a table a service prints at
exit) carry the time of the line before them. The date comes from the recording: a line's time
of day is placed on the day of ``start_ns`` (the recording's first message), one day later when
it falls more than twelve hours before it (a run across midnight).
"""

from __future__ import annotations

import datetime as dt
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

LINE = re.compile(r"^(\d\d):(\d\d):(\d\d) (\S+?)\[(\d+)\] (DEBUG|INFO|WARNING|ERROR|CRITICAL) (.*)$")


@dataclass(frozen=True, slots=True)
class LogLine:
    stamp_ns: int
    level: str
    name: str
    text: str


def _day_start(start_ns: int) -> dt.datetime:
    local = dt.datetime.fromtimestamp(start_ns / 1e9).astimezone()
    return local.replace(hour=0, minute=0, second=0, microsecond=0)


def read_log(path: Path, start_ns: int) -> Iterator[LogLine]:
    """The lines of one service's log file, each with a time (ns since the epoch)."""
    day = _day_start(start_ns)
    service = path.stem
    stamp = start_ns
    with open(path, encoding="utf-8", errors="replace") as f:
        for raw in f:
            line = raw.rstrip("\n")
            if not line.strip():
                continue
            mt = LINE.match(line)
            if mt is None:
                yield LogLine(stamp, "INFO", service, line)
                continue
            h, mi, s = int(mt[1]), int(mt[2]), int(mt[3])
            t = day + dt.timedelta(hours=h, minutes=mi, seconds=s)
            ns = int(t.timestamp() * 1e9)
            if ns < start_ns - 12 * 3600 * 10**9:
                ns += 24 * 3600 * 10**9
            stamp = ns
            yield LogLine(ns, mt[6], mt[4], mt[7])


def read_logs(folder: Path, start_ns: int) -> list[LogLine]:
    """Every ``*.log`` file of ``folder``, merged by time (a file's own order kept)."""
    lines: list[LogLine] = []
    for p in sorted(folder.glob("*.log")):
        lines.extend(read_log(p, start_ns))
    lines.sort(key=lambda ln: ln.stamp_ns)  # stable
    return lines
