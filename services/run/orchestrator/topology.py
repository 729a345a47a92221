"""The run's topology: the launch manifest ``deploy/run.toml``, filled in for one run.

The services of ``apprentice run`` are data (which modules, which roles, who
starts after whom), not code: :func:`run_manifest` reads the manifest file,
keeps the services whose ``when`` conditions hold, copies the ``instances``
ones, fills in the run's ``${...}`` variables and returns the dict that
``services.run.launcher.manifest_from_dict`` validates. The launcher's own
variables (``${log_dir}``, ``${name}``, ...) are left for it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from string import Template
from typing import Any

from protocols.auth import ENV_SECRET
from protocols.service import ENV_ORCHESTRATOR
from protocols.session import read_toml, toml_document
from services.run.launcher import ManifestError

DEFAULT_MANIFEST = Path(__file__).resolve().parents[3] / "deploy" / "run.toml"
"""``deploy/run.toml`` of the source tree."""

CONDITIONS = ("record", "observer", "team", "physics", "view", "camera")
INSTANCES = ("workers", "robots")


def read_manifest(path: Path) -> dict[str, Any]:
    """The raw TOML of a run manifest; ManifestError (one line) when it cannot be read."""
    return read_toml(path, "run manifest", ManifestError)


def run_manifest(
    raw: Mapping[str, Any],
    variables: Mapping[str, str],
    conditions: Mapping[str, bool],
    counts: Mapping[str, int],
    *,
    source: str = "<run manifest>",
    members: Mapping[str, Sequence[Mapping[str, str]]] | None = None,
) -> dict[str, Any]:
    """The manifest dict of one run: services whose ``when`` holds (the others dropped from every
    ``after``), ``instances`` copies numbered from 1 with ``${worker}`` = ``w1``, ``w2``, ...,
    or one copy per member (``instances = "robots"``: one controller per robot of the team, each
    named by its member's ``name`` and filled with its variables), ``${...}`` of ``variables``
    filled in ``args``/``command``/``env``/``role`` and empty arguments left out."""
    members = members or {}
    services = raw.get("services")
    if not isinstance(services, Mapping):
        raise ManifestError(f"{source}: services: missing; add at least one [services.NAME] table")
    out: dict[str, Any] = {}
    dropped: set[str] = set()
    copies: dict[str, list[str]] = {}
    for name, body in services.items():
        if not isinstance(body, Mapping):
            raise ManifestError(f"{source}: services.{name}: must be a table")
        body = dict(body)
        when = body.pop("when", [])
        when = [when] if isinstance(when, str) else when
        if not isinstance(when, list) or any(c not in CONDITIONS for c in when):
            raise ManifestError(f"{source}: services.{name}.when: expected a list of {', '.join(CONDITIONS)}")
        inst = body.pop("instances", None)
        if inst is not None and inst not in INSTANCES:
            raise ManifestError(f"{source}: services.{name}.instances: expected one of {', '.join(INSTANCES)}")
        if not all(conditions[c] for c in when):
            dropped.add(name)
            continue
        if inst is not None and inst in members:
            group = list(members[inst])
            copies[name] = [mb["name"] for mb in group]
            for mb in group:
                out[mb["name"]] = _fill(body, {**variables, **mb})
            continue
        n = counts[inst] if inst is not None else 0
        names = [f"{name}{i}" for i in range(1, n + 1)] if inst is not None else [name]
        copies[name] = names
        for i, copy in enumerate(names, 1):
            local = {**variables, "worker": f"w{i}"} if inst is not None else dict(variables)
            out[copy] = _fill(body, local)
    for body in out.values():
        if "after" in body:
            after = [body["after"]] if isinstance(body["after"], str) else list(body["after"])
            body["after"] = [c for a in after if a not in dropped for c in copies.get(a, [a])]
    return {**{k: v for k, v in raw.items() if k != "services"}, "services": out}


def _fill(body: Mapping[str, Any], variables: Mapping[str, str]) -> dict[str, Any]:
    out = dict(body)
    for f in ("args", "command"):
        if isinstance(out.get(f), list):
            filled = [Template(a).safe_substitute(variables) if isinstance(a, str) else a for a in out[f]]
            out[f] = [a for a in filled if a != ""]
    if isinstance(out.get("role"), str):
        out["role"] = Template(out["role"]).safe_substitute(variables)
    if isinstance(out.get("env"), Mapping):
        env = out["env"]
        out["env"] = {k: Template(v).safe_substitute(variables) if isinstance(v, str) else v for k, v in env.items()}
    return out


# ------------------------------------------------------------------ several hosts

ORCHESTRATOR_HOST = "orchestrator"
"""The ``host`` a per-host manifest gives the services of the orchestrator's own host."""


def read_hosts(path: Path) -> dict[str, str]:
    """``{service: host}`` from a hosts file: ``[hosts]`` tables of ``NAME = ["service", ...]``;
    the services it does not name run on the orchestrator's host. ManifestError when it is bad."""
    raw = read_manifest(path)
    hosts = raw.get("hosts")
    if set(raw) != {"hosts"} or not isinstance(hosts, Mapping) or not hosts:
        raise ManifestError(f'{path}: expected one [hosts] table of NAME = ["service", ...]')
    out: dict[str, str] = {}
    for host, services in hosts.items():
        if host in (ORCHESTRATOR_HOST, "localhost", "local") or not isinstance(services, list):
            raise ManifestError(f"{path}: hosts.{host}: expected a host name (not {ORCHESTRATOR_HOST!r}, localhost) "
                                "= a list of service names")  # fmt: skip
        for svc in services:
            if not isinstance(svc, str) or svc in out:
                raise ManifestError(f"{path}: hosts.{host}: {svc!r} is not a service name or is placed twice")
            out[svc] = host
    return out


def place(manifest: dict[str, Any], hosts: Mapping[str, str], *, here: str | None = None) -> dict[str, Any]:
    """``manifest`` with each service's ``host``: from ``hosts`` (service -> host), the others on the
    orchestrator's host. ``here``: the launcher that reads it runs on that host (its services
    ``localhost``, the orchestrator's ``ORCHESTRATOR_HOST``); None: the orchestrator's own."""
    services = manifest["services"]
    unknown = sorted(set(hosts) - set(services))
    if unknown:
        raise ManifestError(f"hosts: {unknown[0]!r} is not a service of this run ({', '.join(services)})")
    out = {}
    for name, body in services.items():
        host = hosts.get(name, ORCHESTRATOR_HOST)
        body = {**body, "host": "localhost" if host == (here or ORCHESTRATOR_HOST) else host}
        if host != ORCHESTRATOR_HOST and "args" in body:
            body["args"] = _without_launcher_src(body["args"])
        if host != ORCHESTRATOR_HOST and "env" in body:  # the orchestrator's src and secret: likewise, by name
            body["env"] = {  # (by name: the run's variables may have filled the values in already)
                k: v
                for k, v in body["env"].items()
                if k not in (ENV_ORCHESTRATOR, ENV_SECRET) and v not in ("${launcher_src}", "${orchestrator_secret}")
            }
        out[name] = body
    return {**manifest, "services": out}


def _without_launcher_src(args: list[str]) -> list[str]:
    """``args`` without an option whose value is ``${launcher_src}`` (sim_host's ``--orchestrator``):
    on another host the launcher that fills it in is not the orchestrator's, so the sim would refuse
    the run's own requests. There the router's ACL is the check: only the orchestrator role may
    query sim/control and sim/reset."""
    out: list[str] = []
    for a in args:
        if a == "${launcher_src}":
            if out and out[-1].startswith("--"):
                out.pop()
            continue
        out.append(a.split("=", 1)[0] if a.endswith("=${launcher_src}") else a)
    return [a for a in out if a != "--orchestrator"]


def manifest_toml(manifest: Mapping[str, Any]) -> str:
    """A manifest dict as TOML (``apprentice launch`` reads it back)."""
    doc = {k: manifest[k] for k in ("defaults",) if manifest.get(k)}
    return toml_document({**doc, "services": manifest["services"]})
