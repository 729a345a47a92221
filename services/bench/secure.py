"""The secure deployment's cost: the same expert phases on the embedded default and through
the secure router (``apprentice bench sim --secure-trials N``).

A router is started from the shipped ``deploy/secure/router.toml`` (mutual TLS, usrpwd, the
ACL generated for the namespace) on certificates and credentials generated into a temporary
directory, and ``deploy/secure/run.toml`` makes every service a client of it on its own
role's deploy. Trial by trial, interleaved so that the machine's load falls on both alike,
one expert phase (the observer in the lockstep, as in ``apprentice run``) runs on the embedded
default and the same seed through the router. ``secure_rtf_ratio`` = RTF through the router /
RTF on the embedded default (total sim time over total wall time of the phases);
``secure_results_equal``: the trials' metrics without wall-time fields are equal
(``services.bench.repro.trial_metrics``).
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

from protocols.keys import ROBOTS, roles
from protocols.session import load_settings
from services.run import procs
from services.run.orchestrator.config import RunConfig
from services.run.orchestrator.experiment import run_experiment
from services.tools.acl import write_credentials
from services.tools.certs import make_certs

from .repro import trial_metrics

SECURE = Path(__file__).resolve().parents[2] / "deploy" / "secure"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_secure_deploy(d: Path, ns: str, endpoint: str) -> Path:
    """Certificates, credentials, router.toml and run.toml of the shipped secure deploy in ``d``,
    for namespace ``ns`` and the router at ``endpoint`` (tls/HOST:PORT); returns run.toml."""
    make_certs(d / "certs", list(roles(ROBOTS)), [endpoint.split("/", 1)[1].rsplit(":", 1)[0]])
    write_credentials(d / "credentials", ns, [endpoint], ROBOTS, certs=d / "certs")
    for name, default in (("router.toml", "tls/127.0.0.1:7447"), ("run.toml", "tls/127.0.0.1:7447")):
        text = (SECURE / name).read_text().replace('namespace = "apprentice"', f'namespace = "{ns}"')
        (d / name).write_text(text.replace(default, endpoint))
    return d / "run.toml"


@contextmanager
def secure_router(d: Path, ns: str, timeout: float = 60.0) -> Iterator[Path]:
    """The shipped secure router on a free loopback port, with its deploy in ``d``; yields run.toml."""
    if shutil.which("openssl") is None:
        raise RuntimeError("openssl is not on the PATH (apprentice certs needs it)")
    run_toml = write_secure_deploy(d, ns, f"tls/127.0.0.1:{_free_port()}")
    log = d / "router.log"
    with open(log, "wb") as out:
        argv = procs.python_module("services.nodes.router", "--config", str(d / "router.toml"), "--acl-namespace", ns)
        p = procs.spawn(argv, stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + timeout
        while "listening on" not in log.read_text():
            if p.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the secure router did not start: {log.read_text()[-500:]}")
            time.sleep(0.1)
        yield run_toml
    finally:
        procs.stop(p, sigint_s=3.0, sigterm_s=2.0)


def compare(base: RunConfig, out: Path, trials: int) -> dict[str, Any]:
    """``trials`` expert phases from ``base.seed``, each on the embedded default and through the
    secure router, interleaved (module docstring)."""
    ns = f"{base.settings.namespace}_secure"
    cfg = replace(base, trials=1, phase="expert", observer=True, progress=False, table42_seeds=1)
    rows: list[tuple[dict[str, Any], dict[str, Any]]] = []
    out.mkdir(parents=True, exist_ok=True)
    with secure_router(out / "deploy", ns) as run_toml:
        secure_settings = load_settings(run_toml)
        for t in range(trials):
            seed = base.seed + t
            plain = run_experiment(replace(cfg, seed=seed, out=out / f"embedded{t}"))
            secure = run_experiment(replace(cfg, seed=seed, out=out / f"secure{t}", hub=None, settings=secure_settings))
            rows.append((plain, secure))

    def rtf(which: int) -> float:
        sim = sum(r[which]["expert"]["sim_time_s"][0] for r in rows)
        wall = sum(r[which]["expert"]["wall_s"][0] for r in rows)
        return sim / wall if wall > 0 else 0.0

    equal = [trial_metrics(a, 0) == trial_metrics(b, 0) for a, b in rows]
    return {
        "secure_trials": trials,
        "embedded_rtf": rtf(0),
        "secure_rtf": rtf(1),
        "secure_rtf_ratio": rtf(1) / max(rtf(0), 1e-9),
        "secure_rtf_per_trial": [r[1]["expert"]["rtf"][0] for r in rows],
        "embedded_rtf_per_trial": [r[0]["expert"]["rtf"][0] for r in rows],
        "secure_results_equal": all(equal),
        "secure_results_equal_per_trial": equal,
        "secure": "expert phases with the observer in the lockstep, every service a client of the "
        "shipped secure router (mutual TLS, usrpwd, generated ACL) on its own role's deploy",
    }
