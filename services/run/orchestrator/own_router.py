"""The default ``apprentice run``: its own router on loopback, credentials made for this run, the ACL.

What the secure deploy proves (deploy/secure/) becomes what a run on one machine does unless it
is told ``--insecure``: before any service starts, the run

1. writes a password per role (``apprentice acl --credentials``: users.txt for the router, a
   client deploy ``<role>.toml`` per role; random, mode 600, in ``<out>/secure/credentials``,
   mode 700) for this run's namespaces only;
2. starts ``apprentice router`` on the run's hub endpoint (loopback; ``--hub``, default
   tcp/127.0.0.1:7447) with usrpwd required and the ACL generated from the key table
   (``--acl-namespace``: default deny, each key's owner alone may put or answer it);
3. runs every service as a client of that router on its own role's credentials, and its own
   session as ``orchestrator`` (``roles``, as deploy/secure/run.toml).

So a process without the run's credentials cannot open a session at all, and one that holds a
role's may do only what the key table gives that role: the learner's cannot put the expert's
command, answer ``nodes/controller_expert`` or query ``sim/control``. The router is ended when
the run ends (every exit path; it is also a child with a parent-death signal).

The operator's credential, ``<out>/secure/credentials/operator.toml``, is the tools' beside a run
(subscribe, list, query; never put). While the router runs, the run is registered as live
(:mod:`protocols.live_runs`: a record in the user's runtime directory, mode 600, naming the router's
endpoint and that credential's path, removed when the run ends), so ``apprentice topic echo KEY``,
``node list``, ``replay`` and ``replay-ctl`` started beside it join it with no options;
``--run <out>`` or ``--config <out>/secure/credentials/operator.toml`` name it explicitly.

Plain TCP, not TLS: every link is on loopback, where only root can read another process's
traffic; what it costs against ``--insecure`` is measured by ``apprentice bench attack``
(``default_vs_insecure_rtf_ratio``). docs/threat-model.md says what each path enforces.
"""

from __future__ import annotations

import os
import socket
import subprocess
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from protocols import live_runs
from protocols.errors import Failure
from protocols.keys import ROBOTS
from protocols.session import Settings, load_settings
from services.run import procs
from services.tools.acl import write_credentials

SECURE_DIR = "secure"
"""Below ``--out``: the run's credentials, router deploy and run deploy."""


class RouterFailed(Failure, RuntimeError):
    """The run's own router did not start (the message says why, with its log's tail)."""


def free_loopback_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _toml_str(v: str) -> str:
    return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'


def write_deploy(d: Path, namespaces: Sequence[str], endpoint: str, robots: tuple[str, ...] = ROBOTS) -> Path:
    """Credentials, ``router.toml`` and ``run.toml`` of a run's own router in ``d`` (replacing any of
    an earlier run in the same ``--out``); returns run.toml."""
    d.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(d, 0o700)
    write_credentials(d / "credentials", namespaces[0], [endpoint], robots, force=True)
    (d / "router.toml").write_text(
        "# The router of one apprentice run (services/run/orchestrator/own_router.py): loopback only,\n"
        "# a password per role required, the ACL generated from the key table (--acl-namespace).\n"
        f'namespace = {_toml_str(namespaces[0])}\n\n[zenoh]\nmode = "router"\n'
        f"listen = [{_toml_str(endpoint)}]\nconnect = []\nmulticast_scouting = false\n\n"
        '[zenoh.transport.auth.usrpwd]\ndictionary_file = "credentials/users.txt"\n'
    )
    (d / "run.toml").write_text(
        "# apprentice run through its own router: every session on its role's credentials.\n"
        f'namespace = {_toml_str(namespaces[0])}\nroles = "credentials"\n\n[zenoh]\nmode = "client"\n'
        f"connect = [{_toml_str(endpoint)}]\nlisten = []\nmulticast_scouting = false\n"
    )
    return d / "run.toml"


@contextmanager
def own_router(
    out: Path,
    namespaces: Sequence[str],
    endpoint: str,
    *,
    robots: tuple[str, ...] = ROBOTS,
    log: Path | None = None,
    timeout: float = 30.0,
) -> Iterator[Settings]:
    """The run's own router on ``endpoint`` guarding ``namespaces`` (module docstring); yields the
    settings the run opens with (``roles``: each service on its own role's credentials)."""
    d = out / SECURE_DIR
    run_toml = write_deploy(d, namespaces, endpoint, robots)
    log = log or (d / "router.log")
    log.parent.mkdir(parents=True, exist_ok=True)
    argv = procs.python_module("services.nodes.router", "--config", str(d / "router.toml"))
    for ns in namespaces:
        argv += ["--acl-namespace", ns]
    if robots != ROBOTS:  # a team's robots (docs/teams.md): their roles' credentials and grants
        argv += ["--acl-robots", ",".join(robots)]
    with open(log, "wb") as f:
        p = procs.spawn(argv, stdout=f, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + timeout
        while "listening on" not in log.read_text(errors="replace"):
            if p.poll() is not None or time.monotonic() > deadline:
                tail = log.read_text(errors="replace").strip().splitlines()[-1:] or ["(no output)"]
                why = "exited" if p.poll() is not None else f"did not start in {timeout:g} s"
                raise RouterFailed(f"the run's own router on {endpoint} {why}: {tail[0]} (log {log})")
            time.sleep(0.05)
        operator = d / "credentials" / "operator.toml"
        with live_runs.register(out, endpoint, namespaces, operator):
            yield load_settings(run_toml)
    finally:
        procs.stop(p, sigint_s=3.0, sigterm_s=2.0)
