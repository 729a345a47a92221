"""Child processes that cannot outlive their parent.

Every child is started with ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` so that it
dies when the process that started it dies for any reason, ``kill -9``
included, and in a process group of its own so that signals can be sent to
it and whatever it started. A child whose parent died in the moment between
fork and ``prctl`` exits before it execs (:data:`ORPHANED_EXIT`).
"""

from __future__ import annotations

import ctypes
import functools
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from typing import IO, Any

PR_SET_PDEATHSIG = 1
_libc: Any = None


ORPHANED_EXIT = 125
"""Exit code of a child whose parent died between fork and ``prctl`` (it never runs)."""


def _set_pdeathsig(parent_pid: int, nice: int = 0) -> None:  # runs in the child between fork and exec
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL("libc.so.6", use_errno=True)
    _libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    # The parent may have died after fork and before prctl: then no signal will ever come
    # (the child was already re-parented), so the child must not go on to exec.
    if os.getppid() != parent_pid:
        os._exit(ORPHANED_EXIT)
    os.setpgrp()
    if nice:
        os.nice(nice)  # before exec: every thread the program starts inherits it


def spawn(
    argv: Sequence[str],
    *,
    env: Mapping[str, str] | None = None,
    stdin: IO[Any] | int | None = None,
    stdout: IO[Any] | int | None = None,
    stderr: IO[Any] | int | None = None,
    cwd: str | None = None,
    nice: int = 0,
) -> subprocess.Popen[bytes]:
    """Start ``argv`` as a child that dies with this process (its scheduling priority lowered by
    ``nice``, 0..19)."""
    full_env = dict(os.environ)
    if env:
        full_env.update(env)
    full_env.setdefault("PYTHONUNBUFFERED", "1")
    return subprocess.Popen(
        list(argv),
        env=full_env,
        stdin=stdin,
        stdout=stdout,
        stderr=stderr,
        cwd=cwd,
        preexec_fn=functools.partial(_set_pdeathsig, os.getpid(), nice),
        close_fds=True,
    )


def python_module(module: str, *args: str) -> list[str]:
    """argv that runs ``python -m module args...`` with this interpreter."""
    return [sys.executable, "-m", module, *args]


def stop(proc: subprocess.Popen[bytes], *, sigint_s: float = 3.0, sigterm_s: float = 2.0) -> int:
    """SIGINT, then SIGTERM, then SIGKILL after timeouts; returns the exit code."""
    if proc.poll() is not None:
        return proc.returncode
    for sig, wait_s in ((signal.SIGINT, sigint_s), (signal.SIGTERM, sigterm_s)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            return proc.wait(timeout=wait_s)
        except subprocess.TimeoutExpired:
            continue
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    return proc.wait()


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # a zombie still answers kill(0); look at its state
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def wait_dead(pids: Sequence[int], timeout: float = 5.0) -> list[int]:
    """Pids still alive after ``timeout``."""
    deadline = time.monotonic() + timeout
    alive = list(pids)
    while alive and time.monotonic() < deadline:
        alive = [p for p in alive if pid_alive(p)]
        if alive:
            time.sleep(0.05)
    return alive
