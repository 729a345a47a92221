"""Which ``apprentice run`` processes of this user are live on this machine, so that a tool started
beside one (``apprentice topic echo``, ``node list``, ``replay``, ``replay-ctl``) joins it without
being told where its router is or which credential it takes.

A default run (its own router, services/run/orchestrator/own_router.py) writes one small JSON record
per run into the user's runtime directory: ``$APPRENTICE_RUNTIME_DIR``, else
``$XDG_RUNTIME_DIR/apprentice/live``, else ``~/.cache/apprentice/live`` (mode 700; each record
mode 600). A record names the run's pid (with its start time, so a reused pid is no match), its
``--out``, its router's endpoint, its namespaces and the path of its operator credential
(``<out>/secure/credentials/operator.toml``). It holds no secret itself: the credential stays where
the run wrote it, readable by its owner only. The run removes its record when it ends; a record
whose process is gone (a run killed with SIGKILL) is stale and removed by the next reader.

Nothing here trusts a file the user does not own alone: a directory or record that another user
could write, or a credential that another user could read, is left out (docs/security.md).
"""

from __future__ import annotations

import json
import os
import stat
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path

ENV_RUNTIME_DIR = "APPRENTICE_RUNTIME_DIR"
"""Where the records are (tests, or a user who wants them elsewhere); default below."""


def runtime_dir() -> Path:
    """The directory of this user's live-run records (made by :func:`register`, not here)."""
    explicit = os.environ.get(ENV_RUNTIME_DIR)
    if explicit:
        return Path(explicit)
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg and Path(xdg).is_dir():
        return Path(xdg) / "apprentice" / "live"
    return Path.home() / ".cache" / "apprentice" / "live"


@dataclass(frozen=True)
class LiveRun:
    """One live run, as its record says."""

    pid: int
    out: str
    """The run's ``--out``, absolute."""
    endpoint: str
    """Where its router listens (``tcp/127.0.0.1:7447``)."""
    namespaces: tuple[str, ...]
    """Its stacks' namespaces; the operator credential's namespace is the first."""
    credential: str
    """The operator credential's path, absolute."""
    record: str = ""
    """The record's own path."""

    def shown(self) -> str:
        """``runs/default (pid 4242, tcp/127.0.0.1:7447)``: the run as a person knows it."""
        return f"{_short(self.out)} (pid {self.pid}, {self.endpoint})"


def _short(path: str) -> str:
    """``path`` relative to the working directory when it lies below it."""
    try:
        return str(Path(path).relative_to(Path.cwd()))
    except ValueError:
        return path


def _start_ticks(pid: int) -> int | None:
    """The process's start time in clock ticks since boot (/proc/PID/stat field 22), or None where
    there is no /proc (then a live pid is taken as the run's)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    try:
        return int(text.rsplit(")", 1)[1].split()[19])  # after the command name, which may hold spaces
    except (IndexError, ValueError):
        return None


def _alive(pid: int, start: int | None) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process has this pid now
        return False
    return start is None or _start_ticks(pid) in (None, start)


def _private(path: Path, st: os.stat_result, *, dir_ok: bool = False) -> bool:
    """Owned by this user and neither writable (a directory, a record) nor readable (a credential) by
    anyone else."""
    kind_ok = stat.S_ISDIR(st.st_mode) if dir_ok else stat.S_ISREG(st.st_mode)
    return kind_ok and st.st_uid == os.getuid() and not st.st_mode & 0o077


def credential_problem(path: Path) -> str | None:
    """Why the credential at ``path`` may not be used, or None: it must be a file of this user's that
    no one else can read (the run writes it so: mode 600)."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return f"{path}: no such file"
    except OSError as e:
        return f"{path}: {e.strerror}"
    if not stat.S_ISREG(st.st_mode):
        return f"{path}: not a file"
    if st.st_uid != os.getuid():
        return f"{path}: owned by another user (uid {st.st_uid})"
    if st.st_mode & 0o077:
        return f"{path}: readable or writable by others (mode {stat.S_IMODE(st.st_mode):03o}; chmod 600 it)"
    return None


@contextmanager
def register(out: Path, endpoint: str, namespaces: Sequence[str], credential: Path) -> Iterator[Path | None]:
    """This process's record as a live run for as long as the block runs; yields the record's path
    (None when it could not be written: the run goes on, the tools then need ``--run``)."""
    d = runtime_dir()
    pid = os.getpid()
    record = d / f"run-{pid}.json"
    body = {
        "pid": pid,
        "start_ticks": _start_ticks(pid),
        "out": str(out.resolve()),
        "endpoint": endpoint,
        "namespaces": list(namespaces),
        "credential": str(credential.resolve()),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    written: Path | None = None
    try:
        d.mkdir(parents=True, exist_ok=True, mode=0o700)
        if _private(d, d.stat(), dir_ok=True):
            tmp = d / f".run-{pid}.json.tmp"
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w") as f:
                json.dump(body, f)
            os.replace(tmp, record)
            written = record
    except OSError:
        written = None
    try:
        yield written
    finally:
        if written is not None:
            with suppress(OSError):
                written.unlink()


def live_runs() -> list[LiveRun]:
    """This user's live runs, by pid; stale records (their process gone) are removed,
    and records or directories that are not this user's alone are ignored."""
    d = runtime_dir()
    try:
        if not _private(d, d.stat(), dir_ok=True):
            return []
        paths = sorted(d.glob("run-*.json"))
    except OSError:
        return []
    out: list[LiveRun] = []
    for p in paths:
        try:
            if not _private(p, p.stat()):
                continue
            raw = json.loads(p.read_text())
            pid, start = int(raw["pid"]), raw.get("start_ticks")
            run = LiveRun(
                pid=pid,
                out=str(raw["out"]),
                endpoint=str(raw["endpoint"]),
                namespaces=tuple(str(n) for n in raw["namespaces"]),
                credential=str(raw["credential"]),
                record=str(p),
            )
        except (OSError, ValueError, KeyError, TypeError):
            continue  # half-written or foreign: not a run to join
        if not _alive(pid, start if isinstance(start, int) else None):
            with suppress(OSError):
                p.unlink()
            continue
        out.append(run)
    return out


def run_of(out: Path) -> LiveRun | None:
    """The live run whose ``--out`` is ``out``, if one is registered."""
    target = str(out.resolve())
    return next((r for r in live_runs() if r.out == target), None)
