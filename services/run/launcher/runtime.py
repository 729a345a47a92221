"""The supervisor: one OS process per service, readiness by liveliness tokens,
respawn with backoff, ordered shutdown, per-service logs and a merged console.

Library use (the orchestrator does this)::

    from services.run.launcher import Launcher, manifest_from_dict
    from protocols.session import load_settings

    manifest = manifest_from_dict({"services": {"sim": {"module": "sim_host"}, ...}})
    with Launcher(manifest, load_settings(), log_dir="runs/x/logs", hub="tcp/127.0.0.1:7447") as la:
        la.wait_ready(timeout=60)       # raises LaunchFailed if a required service failed
        node = la.node                  # the launcher's own zenoh session, to talk to them
        ...
    # leaving the block stops everything: reverse start order, SIGINT -> SIGTERM -> SIGKILL

How it works. One supervisor thread owns all state and runs an event loop
over a queue: child exits (a waiter thread per child), liveliness changes
(zenoh callbacks), stop/kill requests and its own timers (ready timeouts,
respawn backoff, shutdown escalation). Children are spawned by that thread
with ``services.run.procs.spawn`` (own process group, ``PR_SET_PDEATHSIG``), and
the thread lives until every child is reaped: PDEATHSIG follows the thread
that forked, and if the launcher dies, even by ``kill -9``, every child gets
SIGKILL. A pump thread per child copies its merged stdout/stderr to
``<log_dir>/<name>.log`` and offers each line to the console through a
bounded queue; when the console is slow, lines are dropped from the console
(and counted) but never from the log, and the child never blocks.

``<log_dir>/pids.json`` holds the launcher's pid and, per service, its state,
current pid and every pid it ever had, rewritten atomically on each change; its
``timeline`` says when (wall epoch s) each service was found failed, exited, was
spawned and was ready.

Readiness. With ``readiness = "token"`` a service is ready when
``<ns>/alive/service/<name>`` appears (``Node.ready()``). Zenoh merges
tokens of one key, so before a respawn the launcher waits for the old
token to vanish (at most ``TOKEN_GONE_WAIT_S``), and a token that is already
there when a service first starts is taken as its readiness, with a warning.

Exit status (:meth:`Launcher.exit_code`): 0 when no required service failed,
1 when one did - exited non-zero (or was never ready within ``ready_timeout``)
with no respawns left, or could not start because a service it waits for
failed. A required service that exits 0 without ``respawn`` has completed; the
launch goes on. The launch ends by itself when no local service is left
running or pending.

Steady launches (``steady=True``, what ``apprentice run`` asks for). Every
required local service is meant to run until the launch stops, so three more
things are failures, each handled like a crash (respawn under ``restart``, or
give up): an exit 0 before :meth:`Launcher.ending` was called; a process the
kernel reports stopped (``/proc/<pid>/stat`` state ``T``, e.g. SIGSTOP), probed
every ``FREEZE_PROBE_S``; and a readiness token that goes away while its process
still runs (zenoh's lease expired: the process is frozen or cut off). The
process is then killed (SIGKILL to its group), not left frozen, and the reason
names what it stopped doing. Each failure is kept in :attr:`Launcher.incidents`
(service, reason, whether a respawn follows), which the orchestrator watches to
abandon and redo the trial in progress.

Why one module. The supervisor is one state machine owned by one thread (its
``_Svc`` records, timers, the stop queue): the event handlers, timers and the
spawn/exit paths read and write the same fields, so splitting them by concern
would spread one invariant over several files. What is not that state machine
lives apart: the manifest (:mod:`.manifest`), process spawning
(:mod:`services.run.procs`) and the CLI (:mod:`.cli`).
"""

from __future__ import annotations

import atexit
import contextlib
import copy
import heapq
import itertools
import json
import logging
import os
import queue
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from enum import StrEnum
from pathlib import Path
from string import Template
from typing import IO, Any, Literal

from protocols.errors import Failure
from protocols.keys import Keys
from protocols.node import Node
from protocols.session import (
    ENV_CONFIG,
    ENV_CONNECT,
    ENV_MODE,
    ENV_NAMESPACE,
    ENV_ZENOH,
    ConfigError,
    Settings,
    role_settings,
    write_settings,
)
from services.run import procs
from services.run.files import OutputError, write_atomic

from .manifest import Manifest, ManifestError, ServiceSpec

log = logging.getLogger("apprentice.launcher")

FREEZE_PROBE_S = 0.25
"""How often a steady launch looks for stopped (frozen) children in /proc."""
TOKEN_GRACE_S = 0.3
"""A steady service whose token went away is killed as frozen this long after, if its process still runs."""
TOKEN_GONE_WAIT_S = 5.0
"""Longest wait, before a respawn, for the previous process's token to vanish."""
REPEAT_SIGNAL_S = 1.0
"""A second SIGINT/SIGTERM this long after the first kills every child at once."""
CONSOLE_QUEUE_LINES = 10_000
_WAKE_S = 0.25
"""Longest untimed wait: a signal caught by one of zenoh's threads runs its Python
handler only once the main thread runs bytecode again."""
LINE_MAX = 65_536
PIDS_FILE = "pids.json"
TIMELINE_MAX = 200
STANDBY_MODULE = "services.run.launcher.standby"
ENV_STANDBY = "APPRENTICE_STANDBY"
"""``1``/``0`` in a steady launcher's environment: every module service gets a warm standby, or none,
whatever its manifest's ``standby`` says."""
LIVENESS_KEYS = ("transport/link/tx/lease", "transport/link/tx/keep_alive")
"""zenoh settings a launch's deploy carries into its children's per-role deploys (:func:`with_liveness`)."""
LAUNCHER_LOG = "launcher.log"


# states of a service
class SvcState(StrEnum):
    """Where a service is in its supervision (a str: pids.json and status() show the value)."""

    WAITING = "waiting"  # for the services it starts after
    STARTING = "starting"  # running, not ready yet
    READY = "ready"
    BACKOFF = "backoff"  # exited, respawn pending
    STOPPING = "stopping"
    COMPLETED = "completed"  # exited 0, no respawn
    FAILED = "failed"
    STOPPED = "stopped"  # ended by the shutdown (or never started because of it)
    REMOTE = "remote"  # another host's; only its token is watched


WAITING, STARTING, READY, BACKOFF, STOPPING = (
    SvcState.WAITING,
    SvcState.STARTING,
    SvcState.READY,
    SvcState.BACKOFF,
    SvcState.STOPPING,
)
COMPLETED, FAILED, STOPPED, REMOTE = SvcState.COMPLETED, SvcState.FAILED, SvcState.STOPPED, SvcState.REMOTE
TERMINAL = frozenset({COMPLETED, FAILED, STOPPED, REMOTE})


@dataclass(frozen=True)
class Exited:
    """A child process ended (from its watcher thread)."""

    name: str
    attempt: int
    rc: int


@dataclass(frozen=True)
class TokenChanged:
    """A service's liveliness token appeared or went away (from zenoh's callback)."""

    key: str
    alive: bool


@dataclass(frozen=True)
class StopRequested:
    """:meth:`Launcher.stop`: an orderly shutdown."""


@dataclass(frozen=True)
class KillRequested:
    """:meth:`Launcher.kill`: SIGKILL to every child now."""


@dataclass(frozen=True)
class EndExpected:
    """:meth:`Launcher.ending`: services may exit 0 or drop their tokens from now on."""


@dataclass(frozen=True)
class FailRequested:
    """:meth:`Launcher.fail`: a service found failed by its peers (it stopped answering the lockstep)."""

    name: str
    why: str


Event = Exited | TokenChanged | StopRequested | KillRequested | EndExpected | FailRequested
"""What the supervisor thread's queue carries."""

TimerKind = Literal[
    "ready_timeout", "respawn", "respawn_anyway", "escalate_term", "escalate_kill", "probe", "token_lost"
]


@dataclass(frozen=True)
class Incident:
    """A service that failed (:attr:`Launcher.incidents`): its name, why, whether it is being respawned,
    and when (``time.monotonic()``)."""

    service: str
    reason: str
    respawn: bool
    at: float


class LaunchError(Failure, RuntimeError):
    """The launcher itself could not start (e.g. the hub endpoint is taken)."""


class LaunchFailed(Failure, RuntimeError):
    """A required service failed; :meth:`Launcher.wait_ready` raises it."""


@dataclass(frozen=True)
class ServiceStatus:
    """A snapshot of one service, as :meth:`Launcher.status` and pids.json give it."""

    name: str
    state: SvcState
    required: bool
    ready: bool
    pid: int | None
    pids: tuple[int, ...]
    restarts: int
    last_rc: int | None
    reason: str

    def as_json(self) -> dict[str, Any]:
        return {
            "state": self.state,
            "required": self.required,
            "ready": self.ready,
            "pid": self.pid,
            "pids": list(self.pids),
            "restarts": self.restarts,
            "last_rc": self.last_rc,
            "reason": self.reason,
        }


class _Svc:
    """Mutable supervision state of one service; touched only by the supervisor thread."""

    def __init__(self, spec: ServiceSpec, ns: str) -> None:
        self.spec = spec
        self.ns = ns
        self.token_key = Keys(ns).alive_service(spec.name)
        self.state = WAITING if spec.is_local else REMOTE
        self.proc: subprocess.Popen[bytes] | None = None
        self.attempt = 0
        self.respawns = 0
        self.pids: list[int] = []
        self.ready = False
        self.ready_attempt = 0
        self.token = False
        self.last_rc: int | None = None
        self.reason = ""
        self.order = -1
        self.kill_reason = ""
        self.spawn_on_token_gone = False
        self.standby: subprocess.Popen[bytes] | None = None
        """A warm successor (``standby = true``): imports done, waiting for its arguments."""
        self.log_file: IO[bytes] | None = None
        self.log_lock = threading.Lock()

    def snapshot(self) -> ServiceStatus:
        return ServiceStatus(
            name=self.spec.name,
            state=self.state,
            required=self.spec.required and self.spec.is_local,
            ready=self.ready,
            pid=self.proc.pid if self.proc is not None else None,
            pids=tuple(self.pids),
            restarts=self.respawns,
            last_rc=self.last_rc,
            reason=self.reason,
        )


class _Console:
    """Merged console view: ``name | line``; never blocks a producer."""

    def __init__(self, stream: IO[str] | None, width: int) -> None:
        self.stream = stream
        self.width = width
        self.dropped = 0
        self._q: queue.Queue[str | None] = queue.Queue(maxsize=CONSOLE_QUEUE_LINES)
        self._t: threading.Thread | None = None
        if stream is not None:
            self._t = threading.Thread(target=self._run, name="launcher-console", daemon=True)
            self._t.start()

    def offer(self, name: str, line: str, *, wait: float = 0.0) -> None:
        """Queue one line; when the queue is full, drop it (after ``wait`` seconds) and count it."""
        if self.stream is None:
            return
        try:
            self._q.put(f"{name:<{self.width}} | {line}\n", timeout=wait or None, block=wait > 0)
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        assert self.stream is not None
        while True:
            item = self._q.get()
            if item is None:
                break
            try:
                self.stream.write(item)
                if self._q.empty():
                    self.stream.flush()
            except (OSError, ValueError):  # console gone: keep draining so nobody blocks
                continue

    def close(self, timeout: float = 2.0) -> None:
        if self._t is None:
            return
        try:
            self._q.put(None, timeout=timeout)
        except queue.Full:
            return
        self._t.join(timeout)


def _trim_zenoh_error(e: BaseException) -> str:
    """zenoh's message without the ``at /path/to/file.rs:123.`` tail."""
    return re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(e)).strip()


class Launcher:
    """Run a manifest's local services as supervised child processes.

    ``settings``: the zenoh settings of the deployment (``protocols.session``).
    ``hub``: an endpoint the launcher's own session listens on and every child
    connects to (its resolved deploy file says so) - the embedded default; ``None``: the
    launcher and its children connect as ``settings`` say (a router elsewhere).
    Set :attr:`steady` before :meth:`start` for a steady launch (module docstring).
    ``log_dir``: where ``<name>.log``, ``launcher.log`` and ``pids.json`` go
    (default: a new temporary directory). ``console``: the merged view
    (``None``: log files only). ``skip_remote``: services whose ``host`` is not
    local are skipped (their tokens still count for ``after``) instead of
    refused with :class:`ManifestError`. ``role``: the key-table role of the
    launcher's own session when ``settings`` name a ``roles`` directory (its
    deploy is ``<roles>/<role>.toml``; each child gets its manifest role's).
    """

    def __init__(
        self,
        manifest: Manifest,
        settings: Settings,
        *,
        log_dir: str | os.PathLike[str] | None = None,
        hub: str | None = None,
        console: IO[str] | None = None,
        skip_remote: bool = False,
        python: str = sys.executable,
        role: str = "orchestrator",
    ) -> None:
        remote = manifest.remote()
        if remote and not skip_remote:
            s = remote[0]
            raise ManifestError(
                f"{manifest.source}: services.{s.name}.host: {s.host!r} is not this machine; this "
                'launcher starts only host = "localhost" services (run a launcher on that host, '
                "or pass --skip-remote to skip them and only wait for their readiness tokens)"
            )
        self.manifest = manifest
        self.settings = settings
        self.hub = hub
        self.python = python
        self.role = role
        self.log_dir = Path(log_dir) if log_dir is not None else Path(tempfile.mkdtemp(prefix="apprentice-launch-"))
        self._svcs = {s.name: _Svc(s, s.namespace or settings.namespace) for s in manifest.services}
        self._by_token = {v.token_key: v for v in self._svcs.values()}
        width = max([len("launcher"), *(len(n) for n in self._svcs)])
        self._console_stream = console
        self._console: _Console | None = None
        self._width = width
        self._q: queue.Queue[Event] = queue.Queue()
        self._timers: list[tuple[float, int, TimerKind, str, int]] = []
        self._seq = itertools.count()
        self._order = itertools.count()
        self._stopping = False
        self._stop_queue: list[_Svc] = []
        self._failure = ""
        self._failed_service = ""
        self._cond = threading.Condition()
        self._statuses: dict[str, ServiceStatus] = {n: v.snapshot() for n, v in self._svcs.items()}
        self._thread: threading.Thread | None = None
        self._finished = threading.Event()
        self._node: Node | None = None
        self._launcher_log: IO[str] | None = None
        self._pumps: list[threading.Thread] = []
        self._dirty = True
        self._crashed = ""
        self._ended = False
        self.steady = False
        """Every required service runs until the launch stops (module docstring); set before :meth:`start`."""
        self._ending = False
        self._incidents: list[Incident] = []
        self._timeline: list[dict[str, Any]] = []
        """What happened to each service and when (wall epoch s): pids.json's ``timeline``."""

    # ------------------------------------------------------------ public API

    @property
    def node(self) -> Node:
        """The launcher's own zenoh session (open between :meth:`start` and the end)."""
        if self._node is None:
            raise RuntimeError("launcher not started")
        return self._node

    @property
    def child_settings(self) -> Settings:
        """Settings with which another process of this deployment reaches the children."""
        if self.hub is not None:
            return replace(self.settings, connect=(self.hub,), listen=("tcp/127.0.0.1:0",))
        return self.settings

    def settings_for(self, spec: ServiceSpec) -> Settings:
        """The session a child opens: :attr:`child_settings` in the service's namespace - or, when
        the deploy names a ``roles`` directory and the service a ``role``, that role's deploy
        (its own credentials and certificates)."""
        ns = spec.namespace or self.settings.namespace
        if self.settings.roles is not None:
            if spec.role is None:  # it would open the launcher's deploy, which holds no one's credentials
                raise ConfigError(
                    f"{self.manifest.source}: services.{spec.name}: no role, and {self.settings.source} gives "
                    f'every session by role (roles = ...); add role = "..." to the service'
                )
            return with_liveness(role_settings(self.settings, spec.role, namespace=ns), self.settings)
        return replace(self.child_settings, namespace=ns, roles=None)

    def child_config(self, spec: ServiceSpec) -> Path:
        """Write the child's resolved deploy file (``<log_dir>/config/<name>.toml``, mode 600: it
        may hold credentials) and return its path: one file says the whole session, so a child
        needs no environment relay and a run's configs can be read afterwards."""
        return write_settings(self.settings_for(spec), self.log_dir / "config" / f"{spec.name}.toml")

    def child_env(self, spec: ServiceSpec, config: Path | None = None) -> dict[str, str]:
        """Environment a child gets on top of the launcher's: ``$APPRENTICE_DEPLOY`` naming its
        resolved deploy file (:meth:`child_config`), the session overrides of the launcher's own
        environment emptied (the file says it all); then the manifest's ``env``."""
        env = {ENV_CONNECT: "", ENV_NAMESPACE: "", ENV_MODE: "", ENV_ZENOH: ""}
        env[ENV_CONFIG] = str(config if config is not None else self.child_config(spec))
        for k, v in spec.env.items():
            env[k] = self._subst(v, spec)
        return env

    def start(self) -> Launcher:
        """Open the session, start the supervisor; returns at once (services start in the background).

        Raises :class:`LaunchError` when the session cannot be opened.
        """
        if self._thread is not None:
            raise RuntimeError("launcher already started")
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._launcher_log = open(self.log_dir / LAUNCHER_LOG, "a", buffering=1)
        self._console = _Console(self._console_stream, self._width)
        node_settings = self.settings
        if self.settings.roles:
            node_settings = with_liveness(role_settings(self.settings, self.role), self.settings)
        if self.hub is not None:
            node_settings = replace(self.settings, listen=(self.hub,), connect=())
        try:
            self._node = Node("launcher", node_settings, logger=log)
        except Exception as e:
            where = f"listening on hub {self.hub}" if self.hub else f"connecting to {', '.join(self.settings.connect)}"
            msg = f"cannot open the launcher's zenoh session {where}: {_trim_zenoh_error(e)}"
            if self.hub:
                msg += " (is another launcher or router already there? choose another with --hub ENDPOINT)"
            if self._launcher_log is not None:  # the caller reports it; keep a copy in the log
                self._launcher_log.write(f"{time.strftime('%H:%M:%S')} launcher[{os.getpid()}] ERROR {msg}\n")
            self._close_outputs()
            raise LaunchError(msg) from None
        for ns in sorted({v.ns for v in self._svcs.values()}):
            self._node.watch_liveliness(Keys(ns).alive_service_all, self._on_token)
        self._say(
            logging.INFO,
            f"launching {len(self.manifest.local())} service(s) of {self.manifest.source}; "
            f"hub {self.hub or 'none'}; logs in {self.log_dir}",
        )
        for s in self.manifest.remote():
            self._say(logging.INFO, f"{s.name}: host {s.host!r} is remote, not started here")
        self._write_pids()
        self._thread = threading.Thread(target=self._run, name="launcher-supervisor", daemon=True)
        self._thread.start()
        atexit.register(self._atexit)
        return self

    def ending(self) -> None:
        """The launch is ending: from now on a service that exits 0 or drops its token is not a failure
        (a steady launch's sim told to shut down, say)."""
        self._q.put(EndExpected())

    def fail(self, name: str, why: str) -> None:
        """``name`` has failed though it runs (its peers say so, e.g. it stopped answering the lockstep):
        kill it and handle its exit as a failure because of ``why`` (respawn or give up)."""
        self._q.put(FailRequested(name, why))

    @property
    def incidents(self) -> tuple[Incident, ...]:
        """Every failure of a local service so far, oldest first (respawned or not)."""
        with self._cond:
            return tuple(self._incidents)

    def request_stop(self) -> None:
        """Begin the ordered shutdown (any thread, signal handlers included); returns at once."""
        self._q.put(StopRequested())

    def kill(self) -> None:
        """SIGKILL every child now (a second Ctrl-C); the supervisor then finishes."""
        self._q.put(KillRequested())

    def stop(self, timeout: float | None = None) -> int:
        """Ordered shutdown; waits for it and returns :meth:`exit_code`."""
        if self._thread is None:
            return self.exit_code()
        self.request_stop()
        self.wait(timeout)
        return self.exit_code()

    def wait(self, timeout: float | None = None) -> int | None:
        """Wait until the launch has ended; its exit code, or None on timeout."""
        if self._thread is None:
            raise RuntimeError("launcher not started")
        deadline = None if timeout is None else time.monotonic() + timeout
        # short waits, so that a signal handler of the caller's main thread runs (see run_until_signalled)
        while not self._finished.wait(_WAKE_S if deadline is None else min(_WAKE_S, deadline - time.monotonic())):
            if deadline is not None and time.monotonic() >= deadline:
                return None
        self._thread.join(timeout=5.0)
        return self.exit_code()

    def wait_ready(self, timeout: float | None = None, names: Iterable[str] | None = None) -> None:
        """Block until the services are ready (default: every local one that has not failed optionally).

        A service that already completed counts as ready. Raises
        :class:`LaunchFailed` when a required (or a named) service failed or the
        launch ended, :class:`TimeoutError` after ``timeout`` seconds.
        """
        wanted = list(names) if names is not None else [s.name for s in self.manifest.services if s.is_local]
        for n in wanted:
            if n not in self._svcs:
                raise KeyError(f"no service {n!r} in {self.manifest.source}")
        explicit = names is not None
        deadline = None if timeout is None else time.monotonic() + timeout

        def check() -> bool:
            if self._failure:
                raise LaunchFailed(self._failure)
            for n in wanted:
                st = self._statuses[n]
                if st.ready or st.state == COMPLETED:
                    continue
                if st.state == FAILED and not explicit and not st.required:
                    continue
                if st.state in (FAILED, STOPPED):
                    raise LaunchFailed(f"service {n} {st.state}: {st.reason or 'never ready'}")
                if self._finished.is_set():
                    raise LaunchFailed(f"launch ended before {n} was ready")
                return False
            return True

        with self._cond:
            while not check():
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    pending = [n for n in wanted if not self._statuses[n].ready]
                    raise TimeoutError(f"not ready after {timeout:g} s: {', '.join(pending)}")
                self._cond.wait(_WAKE_S if left is None else min(left, _WAKE_S))

    def status(self) -> dict[str, ServiceStatus]:
        """A snapshot of every service, in manifest order."""
        with self._cond:
            return dict(self._statuses)

    def exit_code(self) -> int:
        """0 if no required service failed, else 1."""
        return 1 if (self._failure or self._crashed) else 0

    @property
    def failure(self) -> str:
        """Why the launch failed ("" if it did not)."""
        return self._failure or self._crashed

    @property
    def failed_service(self) -> str:
        """The required service whose failure ended the launch ("" if none did)."""
        return self._failed_service

    def __enter__(self) -> Launcher:
        if self._thread is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------ callbacks (other threads)

    def _on_token(self, key: str, alive: bool) -> None:
        self._q.put(TokenChanged(key, alive))

    def _atexit(self) -> None:
        if self._thread is not None and not self._finished.is_set():
            self.stop(timeout=30.0)

    # ------------------------------------------------------------ supervisor thread

    def _run(self) -> None:
        try:
            self._schedule()
            if self.steady:
                self._timer(FREEZE_PROBE_S, "probe", "", 0)
            while not self._done():
                self._flush_status()
                ev = self._next_event()
                if ev is not None:
                    self._handle(ev)
                self._fire_timers()
                if not self._stopping:
                    self._schedule()
        except Exception as e:  # a bug here must not leave children behind
            self._crashed = f"supervisor error: {type(e).__name__}: {e}"
            log.exception("launcher supervisor failed")
            self._say(logging.ERROR, self._crashed)
        finally:
            self._kill_everything()
            self._finish()

    def _next_event(self) -> Event | None:
        timeout = None
        if self._timers:
            timeout = max(0.0, self._timers[0][0] - time.monotonic())
        try:
            return self._q.get(timeout=timeout)
        except queue.Empty:
            return None

    def _done(self) -> bool:
        running = any(v.proc is not None for v in self._svcs.values())
        if self._stopping:
            return not running
        pending = any(v.state not in TERMINAL for v in self._svcs.values())
        return not running and not pending

    def _handle(self, ev: Event) -> None:
        if isinstance(ev, Exited):
            self._on_exit(ev.name, ev.attempt, ev.rc)
        elif isinstance(ev, TokenChanged):
            self._on_token_change(ev.key, ev.alive)
        elif isinstance(ev, StopRequested):
            self._begin_shutdown("stop requested")
        elif isinstance(ev, EndExpected):
            self._ending = True
            for v in self._svcs.values():  # no respawn is coming
                self._drop_standby(v)
        elif isinstance(ev, FailRequested):
            svc = self._svcs.get(ev.name)
            if svc is not None and svc.proc is not None and not svc.kill_reason and not self._stopping:
                self._kill_frozen(svc, ev.why)
        else:
            self._say(logging.WARNING, "killing every service now (SIGKILL)")
            self._begin_shutdown("kill requested")
            for v in self._svcs.values():
                if v.proc is not None:
                    self._signal(v, signal.SIGKILL)

    def _timer(self, delay: float, kind: TimerKind, name: str, attempt: int) -> None:
        heapq.heappush(self._timers, (time.monotonic() + delay, next(self._seq), kind, name, attempt))

    def _fire_timers(self) -> None:
        now = time.monotonic()
        while self._timers and self._timers[0][0] <= now:
            _, _, kind, name, attempt = heapq.heappop(self._timers)
            if kind == "probe":
                self._probe_frozen()
                continue
            svc = self._svcs[name]
            if kind == "ready_timeout":
                self._ready_timeout(svc, attempt)
            elif kind == "token_lost":
                self._token_lost(svc, attempt)
            elif kind in ("respawn", "respawn_anyway"):
                self._respawn_due(svc, attempt, anyway=kind == "respawn_anyway")
            else:
                self._escalate(svc, attempt, signal.SIGTERM if kind == "escalate_term" else signal.SIGKILL)

    def _ready_timeout(self, svc: _Svc, attempt: int) -> None:
        """The readiness deadline of ``attempt``: a service still starting without its token is stopped."""
        fresh = svc.attempt == attempt and svc.ready_attempt != attempt
        if fresh and svc.proc is not None and svc.state == STARTING and not self._stopping:
            why = f"not ready within {svc.spec.ready_timeout:g} s (no token {svc.token_key})"
            self._say(logging.ERROR, f"{svc.spec.name}: {why}; stopping it")
            svc.kill_reason = why
            self._terminate(svc)

    def _probe_frozen(self) -> None:
        """A steady launch's periodic look at its children: a stopped one (SIGSTOP) is frozen."""
        if self._stopping:
            return
        self._timer(FREEZE_PROBE_S, "probe", "", 0)
        if self._ending:
            return
        for svc in self._svcs.values():
            if svc.proc is not None and svc.state in (STARTING, READY) and not svc.kill_reason:
                if _stopped(svc.proc.pid):
                    self._kill_frozen(svc, "frozen: its process is stopped (SIGSTOP?) and answers nothing")

    def _token_lost(self, svc: _Svc, attempt: int) -> None:
        """``TOKEN_GRACE_S`` after a steady service's token went away: if its process still runs without
        it, it is frozen or cut off (zenoh's lease expired)."""
        if svc.attempt != attempt or svc.proc is None or svc.token or svc.kill_reason:
            return
        if self._stopping or self._ending:
            return
        self._kill_frozen(
            svc,
            f"its readiness token {svc.token_key} went away while its process runs "
            "(no zenoh traffic within the lease: frozen or cut off)",
        )

    def _kill_frozen(self, svc: _Svc, why: str) -> None:
        """SIGKILL a frozen (or cut-off) service; its exit is then handled as a failure because of ``why``."""
        svc.kill_reason = why
        self._note(svc, "found", why)
        self._say(logging.ERROR, f"{svc.spec.name}: {why}; killing pid {svc.proc.pid if svc.proc else '?'}")
        self._signal(svc, signal.SIGKILL)

    def _respawn_due(self, svc: _Svc, attempt: int, *, anyway: bool) -> None:
        """A backoff ended: respawn, once the old token is gone (or ``anyway`` after a wait for it)."""
        if svc.attempt != attempt or svc.state != BACKOFF or self._stopping:
            return
        name = svc.spec.name
        if anyway:
            if svc.spawn_on_token_gone:
                self._say(logging.WARNING, f"{name}: old token {svc.token_key} still there; respawning anyway")
                svc.spawn_on_token_gone = False
                self._spawn(svc)
        elif svc.token and svc.spec.readiness == "token":
            svc.spawn_on_token_gone = True
            self._timer(TOKEN_GONE_WAIT_S, "respawn_anyway", name, attempt)
        else:
            self._spawn(svc)

    def _escalate(self, svc: _Svc, attempt: int, sig: signal.Signals) -> None:
        """A child still running after SIGINT gets SIGTERM, and after that SIGKILL."""
        if svc.attempt != attempt or svc.proc is None:
            return
        wait_s = svc.spec.stop_sigint_timeout if sig == signal.SIGTERM else svc.spec.stop_sigterm_timeout
        self._say(
            logging.WARNING,
            f"{svc.spec.name}: still running {wait_s:g} s after "
            f"{'SIGINT' if sig == signal.SIGTERM else 'SIGTERM'}; sending {sig.name}",
        )
        self._signal(svc, sig)
        if sig == signal.SIGTERM:
            self._timer(svc.spec.stop_sigterm_timeout, "escalate_kill", svc.spec.name, attempt)

    # ---- starting

    def _schedule(self) -> None:
        for svc in self._svcs.values():
            if svc.state != WAITING:
                continue
            blocked = False
            for dep_name in svc.spec.after:
                dep = self._svcs[dep_name]
                if dep.ready or dep.state == COMPLETED:
                    continue
                if dep.state in (FAILED, STOPPED):
                    self._give_up(svc, f"service {dep_name} it starts after {dep.state}")
                blocked = True
                break
            if not blocked:
                self._spawn(svc)

    def _subst(self, text: str, spec: ServiceSpec) -> str:
        return Template(text).safe_substitute(
            log_dir=str(self.log_dir),
            name=spec.name,
            namespace=spec.namespace or self.settings.namespace,
            manifest_dir=str(self.manifest.base_dir),
            launcher_src=self._node.src if self._node is not None else "",
        )

    def _spawn(self, svc: _Svc) -> None:
        spec = svc.spec
        svc.attempt += 1
        svc.kill_reason = ""
        svc.spawn_on_token_gone = False
        argv = [self._subst(a, spec) for a in spec.argv(self.python)]
        try:
            config = self.child_config(spec)
        except (OSError, ValueError) as e:  # ConfigError: a role without a deploy
            self._say(logging.ERROR, f"{spec.name}: cannot write its deploy file: {e}")
            svc.kill_reason = f"no deploy file ({e})"
            self._after_exit(svc, None)
            return
        if spec.module is not None and "--config" not in argv:
            argv += ["--config", str(config)]
        if svc.log_file is None:
            svc.log_file = open(self.log_dir / f"{spec.name}.log", "ab")
        what = "starting" if svc.attempt == 1 else f"respawning (respawn {svc.respawns})"
        warm = self._take_standby(svc, argv)
        if warm is not None:
            what += ", in its warm standby"
        try:
            proc = warm or procs.spawn(
                argv,
                env=self.child_env(spec, config),
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                nice=spec.nice,
            )
        except OSError as e:
            self._say(logging.ERROR, f"{spec.name}: cannot start {argv[0]!r}: {e.strerror or e}")
            self._write_log(svc, f"[launcher] cannot start {argv}: {e}\n".encode())
            svc.kill_reason = f"cannot start {argv[0]!r} ({e.strerror or e})"
            self._after_exit(svc, None)
            return
        svc.proc = proc
        svc.pids.append(proc.pid)
        svc.ready = False
        svc.state = STARTING
        self._note(svc, "spawned", str(proc.pid))
        if svc.order < 0:
            svc.order = next(self._order)
        self._dirty = True
        self._say(logging.INFO, f"{spec.name}: {what}, pid {proc.pid}: {' '.join(argv)}")
        self._write_log(svc, f"[launcher] {what}, pid {proc.pid}: {argv}\n".encode())
        attempt = svc.attempt
        waiter = threading.Thread(
            target=self._waiter, args=(spec.name, proc, attempt), name=f"wait-{spec.name}", daemon=True
        )
        if warm is None:  # a standby's output has been pumped into the log since it started
            self._start_pump(svc, proc)
        waiter.start()
        if spec.readiness == "none":
            self._mark_ready(svc)
        elif svc.token:
            self._say(
                logging.WARNING,
                f"{spec.name}: token {svc.token_key} was already there before the start "
                "(another process with this name?); taking it as ready",
            )
            self._mark_ready(svc)
        else:
            self._timer(spec.ready_timeout, "ready_timeout", spec.name, attempt)

    def _mark_ready(self, svc: _Svc) -> None:
        svc.ready = True
        svc.ready_attempt = svc.attempt
        svc.state = READY
        self._dirty = True
        self._note(svc, "ready", str(svc.proc.pid if svc.proc is not None else ""))
        self._say(logging.INFO, f"{svc.spec.name}: ready")
        self._prepare_standby(svc)
        if all(v.ready or v.state == COMPLETED for v in self._svcs.values() if v.spec.is_local):
            self._say(logging.INFO, "all services ready")

    # ---- tokens

    def _on_token_change(self, key: str, alive: bool) -> None:
        svc = self._by_token.get(key)
        if svc is None:
            return
        svc.token = alive
        self._dirty = True
        if svc.state == REMOTE:
            svc.ready = alive
            self._say(logging.INFO, f"{svc.spec.name} (remote): {'ready' if alive else 'gone'}")
            return
        if svc.spec.readiness != "token":
            return
        if alive:
            if svc.proc is not None and svc.state == STARTING:
                self._mark_ready(svc)
        else:
            if svc.proc is not None and svc.state == READY:
                svc.ready = False
                svc.state = STARTING
                self._say(logging.INFO, f"{svc.spec.name}: readiness token gone")
                if self.steady and not self._ending and not self._stopping and not svc.kill_reason:
                    # a process that died drops its token as it goes: its exit, a moment later, says why
                    self._timer(TOKEN_GRACE_S, "token_lost", svc.spec.name, svc.attempt)
            if svc.spawn_on_token_gone and svc.state == BACKOFF and not self._stopping:
                self._spawn(svc)

    # ---- exits

    def _on_exit(self, name: str, attempt: int, rc: int) -> None:
        svc = self._svcs[name]
        if svc.attempt != attempt or svc.proc is None:
            return
        svc.proc = None
        svc.last_rc = rc
        svc.ready = False
        self._dirty = True
        self._note(svc, "exited", _describe_rc(rc))
        self._write_log(svc, f"[launcher] pid {svc.pids[-1]} exited: {_describe_rc(rc)}\n".encode())
        if self._stopping:
            svc.state = STOPPED
            self._say(logging.INFO, f"{name}: stopped ({_describe_rc(rc)})")
            if self._stop_queue and self._stop_queue[0] is svc:
                self._stop_queue.pop(0)
            self._stop_next()
            return
        self._after_exit(svc, rc)

    def _after_exit(self, svc: _Svc, rc: int | None) -> None:
        spec = svc.spec
        if svc.kill_reason:
            failed, why = True, svc.kill_reason
        elif rc == 0 and self.steady and spec.required and not self._ending:
            failed, why = True, "exited 0 mid-run (a service of this launch runs until it stops)"
        elif rc == 0:
            failed, why = False, "exited 0"
        else:
            failed, why = True, _describe_rc(rc)
        if spec.respawns_after(failed):  # restart = "always" (respawn), or "on-failure" after a failure
            if spec.respawn_max_retries < 0 or svc.respawns < spec.respawn_max_retries:
                delay = spec.respawn_wait(svc.respawns)
                svc.respawns += 1
                svc.state = BACKOFF
                svc.reason = why
                self._dirty = True
                self._say(logging.WARNING, f"{spec.name}: {why}; respawn {svc.respawns} in {delay:g} s")
                self._timer(delay, "respawn", spec.name, svc.attempt)
                self._incident(svc, why, respawn=True)
                return
            self._give_up(svc, f"{why}; no respawns left after {svc.respawns} (its restart limit)")
            self._incident(svc, why, respawn=False)  # after the failure it ends the launch with
            return
        if failed:
            self._give_up(svc, why)
            self._incident(svc, why, respawn=False)
        else:
            svc.state = COMPLETED
            svc.reason = why
            self._dirty = True
            self._say(logging.INFO, f"{spec.name}: completed (exit code 0)")

    def _incident(self, svc: _Svc, why: str, *, respawn: bool) -> None:
        """Keep a failure in :attr:`incidents`, with the statuses it changed published first (so that a
        caller that sees it and then waits for readiness waits for the respawn)."""
        self._flush_status()
        with self._cond:
            self._incidents.append(Incident(svc.spec.name, why, respawn, time.monotonic()))
            self._cond.notify_all()

    def _note(self, svc: _Svc, what: str, detail: str) -> None:
        """One entry of pids.json's ``timeline`` (the last :data:`TIMELINE_MAX`): ``bench chaos`` tells
        from it where a failure's seconds went (found, exited, spawned, ready)."""
        self._timeline.append({"t": time.time(), "service": svc.spec.name, "what": what, "detail": detail})
        del self._timeline[:-TIMELINE_MAX]
        self._dirty = True

    def _give_up(self, svc: _Svc, why: str) -> None:
        svc.state = FAILED
        svc.reason = why
        self._dirty = True
        if svc.spec.required:
            self._say(logging.ERROR, f"{svc.spec.name}: failed: {why}; it is required, stopping the launch")
            if not self._failure:
                self._failed_service = svc.spec.name
                self._failure = f"required service {svc.spec.name} failed: {why}" + self._log_says(svc.spec.name)
            self._begin_shutdown(self._failure)
        else:
            self._say(logging.WARNING, f"{svc.spec.name}: failed: {why} (optional; the launch goes on)")

    def _log_says(self, name: str) -> str:
        """`` (see PATH: LAST LINE)``: where the service's own reason is (a service's error is one line,
        its last), so that the run's one failure line names the path it concerns."""
        path = self.log_dir / f"{name}.log"
        try:
            with open(path, "rb") as f:
                f.seek(max(0, f.seek(0, os.SEEK_END) - 4096))
                text = f.read().decode(errors="replace")
            lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("[launcher]")]
        except OSError:
            return ""
        return f" (see {path}: {lines[-1][:300]})" if lines else f" (see {path})"

    # ---- stopping

    def _begin_shutdown(self, why: str) -> None:
        if self._stopping:
            return
        self._stopping = True
        for v in self._svcs.values():
            self._drop_standby(v)
        self._timers = [t for t in self._timers if t[2].startswith("escalate")]
        heapq.heapify(self._timers)
        for svc in self._svcs.values():
            if svc.proc is None and svc.state in (WAITING, BACKOFF):
                if svc.state == BACKOFF:
                    self._say(logging.INFO, f"{svc.spec.name}: pending respawn cancelled")
                svc.state = STOPPED
                self._dirty = True
        running = [v for v in self._svcs.values() if v.proc is not None]
        running.sort(key=lambda v: v.order, reverse=True)
        self._stop_queue = running
        names = ", ".join(v.spec.name for v in running) or "nothing running"
        self._say(logging.INFO, f"shutting down ({why}): {names}")
        self._stop_next()

    def _stop_next(self) -> None:
        while self._stop_queue:
            svc = self._stop_queue[0]
            if svc.proc is None:
                self._stop_queue.pop(0)
                continue
            if svc.state != STOPPING:
                self._terminate(svc)
            return

    def _terminate(self, svc: _Svc) -> None:
        """SIGINT now; SIGTERM after stop_sigint_timeout; SIGKILL after stop_sigterm_timeout more."""
        if svc.proc is None:
            return
        svc.state = STOPPING
        self._dirty = True
        self._signal(svc, signal.SIGINT)
        self._timer(svc.spec.stop_sigint_timeout, "escalate_term", svc.spec.name, svc.attempt)

    def _signal(self, svc: _Svc, sig: signal.Signals) -> None:
        if svc.proc is None:
            return
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(svc.proc.pid, sig)

    def _kill_everything(self) -> None:
        """Last resort on the way out: SIGKILL and reap whatever still runs."""
        for svc in self._svcs.values():
            self._drop_standby(svc)
            p = svc.proc
            if p is not None and p.poll() is None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(p.pid, signal.SIGKILL)
                with contextlib.suppress(Exception):
                    p.wait(timeout=5.0)
            svc.proc = None

    def _finish(self) -> None:
        for v in self._svcs.values():
            self._drop_standby(v)
        for t in self._pumps:
            t.join(timeout=1.0)
        for svc in self._svcs.values():
            if svc.state not in TERMINAL:
                svc.state = STOPPED
        self._dirty = True
        self._ended = True
        code = self.exit_code()
        if self._console is not None and self._console.dropped:
            n = self._console.dropped
            self._say(logging.WARNING, f"{n} console line(s) dropped (console too slow); see the logs", wait=2.0)
        self._say(
            logging.INFO if code == 0 else logging.ERROR,
            f"launch ended, exit code {code}" + (f": {self.failure}" if self.failure else ""),
            wait=2.0,
        )
        self._flush_status()
        if self._node is not None:
            self._node.close()
        for svc in self._svcs.values():
            if svc.log_file is not None:
                with svc.log_lock:
                    svc.log_file.close()
                svc.log_file = None
        self._close_outputs()
        with contextlib.suppress(Exception):
            atexit.unregister(self._atexit)
        with self._cond:
            self._finished.set()
            self._cond.notify_all()

    def _close_outputs(self) -> None:
        if self._console is not None:
            self._console.close()
        if self._launcher_log is not None:
            self._launcher_log.close()
            self._launcher_log = None

    # ---- child-side threads

    def _start_pump(self, svc: _Svc, proc: subprocess.Popen[bytes]) -> None:
        pump = threading.Thread(target=self._pump, args=(svc, proc), name=f"pump-{svc.spec.name}", daemon=True)
        pump.start()
        self._pumps = [t for t in self._pumps if t.is_alive()] + [pump]

    # ---- warm standbys (services/run/launcher/standby.py)

    def _prepare_standby(self, svc: _Svc) -> None:
        """Start ``svc``'s warm successor, if it has ``standby = true`` and respawns left, in a steady
        launch that is not ending: the service's environment, deploy file and priority, its imports
        done, waiting for its arguments. Best effort: without one a respawn starts cold."""
        spec = svc.spec
        wanted = {"1": True, "0": False}.get(os.environ.get(ENV_STANDBY, ""), spec.standby)
        if not self.steady or not wanted or spec.module is None or svc.standby is not None:
            return
        if self._stopping or self._ending or not spec.respawns_after(True):
            return
        if 0 <= spec.respawn_max_retries <= svc.respawns:
            return
        config = self.log_dir / "config" / f"{spec.name}.toml"
        try:
            proc = procs.spawn(
                procs.python_module(STANDBY_MODULE, spec.module),
                env=self.child_env(spec, config),
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                nice=spec.nice,
            )
        except OSError as e:
            self._say(logging.WARNING, f"{spec.name}: no warm standby ({e.strerror or e})")
            return
        svc.standby = proc
        self._start_pump(svc, proc)
        self._note(svc, "standby", str(proc.pid))
        self._dirty = True

    def _take_standby(self, svc: _Svc, argv: list[str]) -> subprocess.Popen[bytes] | None:
        """``svc``'s warm standby, told to run the service with ``argv``'s arguments; None if it has none
        (or it died, or would not take them: it is then killed)."""
        sb, svc.standby = svc.standby, None
        if sb is None:
            return None
        if sb.poll() is None and sb.stdin is not None and argv[1:2] == ["-m"]:
            try:
                sb.stdin.write((json.dumps(argv[3:]) + "\n").encode())
                sb.stdin.close()
                return sb
            except (OSError, ValueError):
                pass
        self._kill_standby(sb)
        return None

    def _drop_standby(self, svc: _Svc) -> None:
        sb, svc.standby = svc.standby, None
        if sb is not None:
            self._kill_standby(sb)

    def _kill_standby(self, sb: subprocess.Popen[bytes]) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(sb.pid, signal.SIGKILL)
        with contextlib.suppress(Exception):
            sb.wait(timeout=5.0)

    def _pump(self, svc: _Svc, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stdout is not None
        name = svc.spec.name
        with proc.stdout:
            while True:
                try:
                    line = proc.stdout.readline(LINE_MAX)
                except (OSError, ValueError):
                    break
                if not line:
                    break
                self._write_log(svc, line)
                if self._console is not None:
                    self._console.offer(name, line.rstrip(b"\r\n").decode("utf-8", "replace"))

    def _waiter(self, name: str, proc: subprocess.Popen[bytes], attempt: int) -> None:
        rc = proc.wait()
        # whatever the service left in its process group goes with it
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
        self._q.put(Exited(name, attempt, rc))

    def _write_log(self, svc: _Svc, data: bytes) -> None:
        with svc.log_lock:
            f = svc.log_file
            if f is None:
                return
            with contextlib.suppress(OSError, ValueError):
                f.write(data)
                f.flush()

    # ---- reporting

    def _say(self, level: int, msg: str, *, wait: float = 0.0) -> None:
        if self._console_stream is None:
            log.log(level, msg)
        stamp = time.strftime("%H:%M:%S")
        lvl = logging.getLevelName(level)
        if self._launcher_log is not None:
            with contextlib.suppress(OSError, ValueError):
                self._launcher_log.write(f"{stamp} launcher[{os.getpid()}] {lvl} {msg}\n")
        if self._console is not None:
            self._console.offer("launcher", msg if level <= logging.INFO else f"{lvl}: {msg}", wait=wait)

    def _flush_status(self) -> None:
        if not self._dirty:
            return
        self._dirty = False
        with self._cond:
            self._statuses = {n: v.snapshot() for n, v in self._svcs.items()}
            self._cond.notify_all()
        self._write_pids()

    def _write_pids(self) -> None:
        doc = {
            "launcher_pid": os.getpid(),
            "manifest": self.manifest.source,
            "hub": self.hub,
            "stopping": self._stopping,
            "finished": self._ended,
            "failure": self.failure,
            "services": {n: v.snapshot().as_json() for n, v in self._svcs.items()},
            "all_pids": sorted(
                {p for v in self._svcs.values() for p in v.pids}
                | {v.standby.pid for v in self._svcs.values() if v.standby is not None}
            ),
            "timeline": self._timeline,
        }
        with contextlib.suppress(OutputError):  # best effort: the launch goes on; the old file stays whole
            write_atomic(self.log_dir / PIDS_FILE, json.dumps(doc, indent=1))


def zenoh_setting(passthrough: dict[str, Any], key: str) -> Any:
    """The value of zenoh setting ``key`` (``a/b/c``) in a deploy's passthrough sections, written
    either way: flat (``--cfg a/b/c:V``, ``{"a/b/c": V}``) or as tables (``[zenoh.a.b] c = V``);
    None when it is not set. The flat form is merged last (protocols.session), so it wins."""
    if key in passthrough:
        return passthrough[key]
    parts = key.split("/")
    for i in range(len(parts) - 1, 0, -1):  # "a/b": {"c": V}, then "a": {"b": {"c": V}}
        node: Any = passthrough.get("/".join(parts[:i]))
        for p in parts[i:]:
            node = node.get(p) if isinstance(node, dict) else None
        if node is not None:
            return node
    return None


def with_liveness(role: Settings, launch: Settings) -> Settings:
    """A per-role deploy (``role``) with the launch deploy's (``launch``) zenoh liveness settings,
    :data:`LIVENESS_KEYS`, where the role's file sets none of its own: a role's file says who a
    session is (credentials, certificates), the launch how fast a frozen or cut-off session is
    dropped (``apprentice run``'s lease: services/run/orchestrator/survive.py). A copy: the
    sections' tables are not shared with ``role`` (protocols.session merges flat keys into them)."""
    extra = copy.deepcopy(role.passthrough)
    for k in LIVENESS_KEYS:
        v = zenoh_setting(launch.passthrough, k)
        if v is not None and zenoh_setting(role.passthrough, k) is None:
            extra[k] = v
    return replace(role, passthrough=extra)


def _stopped(pid: int) -> bool:
    """Whether the kernel reports ``pid`` stopped (state ``T``: SIGSTOP; ``t``: traced)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read()
    except OSError:
        return False
    state = stat[stat.rfind(b")") + 2 : stat.rfind(b")") + 3]
    return state in (b"T", b"t")


def _describe_rc(rc: int | None) -> str:
    if rc is None:
        return "did not start"
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exit code {rc}"


def run_until_signalled(launcher: Launcher, on_signal: Callable[[int], None] | None = None) -> int:
    """Start ``launcher`` and wait for its end in the main thread; SIGINT/SIGTERM stop it.

    A second signal at least ``REPEAT_SIGNAL_S`` after the first kills every
    child at once (a signal sent to a whole process group, e.g. by
    ``timeout``, may arrive twice at once: that counts as one). Returns the
    exit code. Must be called from the main thread.
    """
    first: float | None = None

    def handler(signum: int, _frame: object) -> None:
        nonlocal first
        if on_signal is not None:
            on_signal(signum)
        now = time.monotonic()
        if first is None:
            first = now
            launcher.request_stop()
        elif now - first >= REPEAT_SIGNAL_S:
            launcher.kill()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        if launcher._thread is None:
            launcher.start()
        code = launcher.wait()
        assert code is not None
        return code
    finally:
        for s, h in old.items():
            signal.signal(s, h)
