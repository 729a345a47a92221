"""Launch manifests: parsing and validation, with no I/O beyond reading the file.

A manifest is a TOML file (or a dict, for the orchestrator) of services::

    [defaults]                      # optional: any service field but module/command/args/after
    respawn_delay = 0.5

    [services.nodes.recorder]
    module = "services.nodes.recorder"    # runs `python -m services.nodes.recorder ARGS --name recorder`
    args = ["-o", "${log_dir}/toys.mcap"]
    required = true                 # its failure fails the launch (exit code 1)

    [services.toyA]
    module = "services.nodes.toy"
    args = ["--rate", "50", "--count", "100"]
    after = ["recorder"]            # start once the recorder is ready
    respawn = true
    respawn_delay = 0.5             # doubles after each respawn, capped at respawn_delay_max
    respawn_max_retries = 3         # -1: unlimited

    [services.tool]
    command = ["/usr/bin/env", "true"]   # any argv instead of a module
    readiness = "none"              # ready once started (default "token")

Service fields (defaults in :class:`ServiceSpec`): ``module`` or ``command``,
``args``, ``env``, ``namespace``, ``host``, ``required``, ``restart``
(``"never"``: an exit is final - a required service that exits non-zero fails
the launch; ``"on-failure"``: respawned after a non-zero exit or a signal, for
a service that can resume, final after exit 0; ``"always"``: respawned after
any exit, the same as ``respawn = true``), ``respawn``,
``respawn_delay``, ``respawn_delay_max``, ``respawn_max_retries``,
``readiness`` (``"token"``: the service declares the liveliness token
``<ns>/alive/service/<name>``, see ``protocols.node.Node.ready``; ``"none"``),
``ready_timeout``, ``after``, ``name_arg`` (append ``--name NAME`` to the
argv; default true for a module, false for a command), ``stop_sigint_timeout``
and ``stop_sigterm_timeout`` (seconds before escalating to SIGTERM, then
SIGKILL, at shutdown), ``nice`` (0..19: the process's scheduling priority is
lowered by that much from its start, every thread of it included - for a
service that should yield the CPU, such as a recorder beside a lockstep run),
``role`` (the key-table role it runs as, e.g. ``"sim"``: with a deploy that
names a ``roles`` directory, the service gets that role's deploy - its own
credentials - see ``protocols.session.role_settings``), ``standby`` (a steady
launch keeps a warm successor of a ``module`` service, imports done, that a
respawn runs in: services/run/launcher/standby.py).

``args``, ``command`` and ``env`` values may use ``${log_dir}``, ``${name}``,
``${namespace}``, ``${manifest_dir}`` and ``${launcher_src}`` (the header src of
the launcher's own session: the one a run's orchestrator talks through, which
sim_host's ``--orchestrator`` serves alone); the launcher fills them in.

Every error is one :class:`ManifestError` whose message says the file, the
service and the field, e.g. ``deploy/x.toml: services.toyA.respawn_delay:
expected a number >= 0, got 'soon'``.
"""

from __future__ import annotations

import shlex
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec
from msgspec import Meta

from protocols.errors import field_error
from protocols.keys import check_chunk, check_namespace
from protocols.service import UsageError
from protocols.session import read_toml

LOCAL_HOSTS = frozenset({"localhost", "local", "127.0.0.1", "::1"})
"""``host`` values that this launcher starts; any other host is remote."""


class ManifestError(UsageError):
    """A manifest that cannot be used; the message names the file, service and field."""


@dataclass(frozen=True)
class ServiceSpec:
    """One service of a manifest: what to run and how to supervise it."""

    name: str
    module: str | None = None
    command: tuple[str, ...] = ()
    args: tuple[str, ...] = ()
    env: Mapping[str, str] = field(default_factory=dict)
    namespace: str | None = None
    """Key namespace of this service (``None``: the launcher's)."""
    host: str = "localhost"
    required: bool = True
    respawn: bool = False
    """Respawn after any exit (``restart = "always"``)."""
    restart: str = "never"
    """``never``, ``on-failure`` or ``always`` (module docstring); ``respawn`` true is ``always``."""
    respawn_delay: float = 1.0
    """Seconds before the first respawn; doubled after each one."""
    respawn_delay_max: float = 30.0
    respawn_max_retries: int = 3
    """Respawns allowed over the launch (-1: unlimited)."""
    readiness: str = "token"
    ready_timeout: float = 30.0
    """Seconds from start until the readiness token must be there."""
    after: tuple[str, ...] = ()
    name_arg: bool | None = None
    """Append ``--name NAME`` (None: only for ``module`` services)."""
    stop_sigint_timeout: float = 5.0
    stop_sigterm_timeout: float = 3.0
    nice: int = 0
    """Lower the process's scheduling priority by this much (0..19), from its start."""
    role: str | None = None
    """The key-table role (``protocols.keys.roles``) whose deploy it gets when the launcher's
    settings name a ``roles`` directory; None: the launcher's own settings."""
    standby: bool = False
    """A steady launch keeps a warm successor of this ``module`` service: started once the service is
    ready, it does its imports and waits; a respawn then runs in it and skips them (runtime.py)."""

    @property
    def is_local(self) -> bool:
        return self.host in LOCAL_HOSTS

    @property
    def passes_name(self) -> bool:
        return self.module is not None if self.name_arg is None else self.name_arg

    def argv(self, python: str) -> list[str]:
        """The argv to run, before ``${...}`` substitution (``python``: the interpreter)."""
        base = [python, "-m", self.module] if self.module is not None else list(self.command)
        argv = [*base, *self.args]
        if self.passes_name and "--name" not in self.args:
            argv += ["--name", self.name]
        return argv

    def respawns_after(self, failed: bool) -> bool:
        """Whether an exit (``failed``: non-zero or a signal) is followed by a respawn."""
        return self.respawn or self.restart == "always" or (failed and self.restart == "on-failure")

    def respawn_wait(self, respawns_done: int) -> float:
        """Seconds to wait before respawn number ``respawns_done + 1`` (doubling, capped)."""
        return min(self.respawn_delay * (2.0**respawns_done), max(self.respawn_delay_max, self.respawn_delay))


@dataclass(frozen=True)
class Manifest:
    """Services in manifest order (start order, subject to ``after``)."""

    services: tuple[ServiceSpec, ...]
    source: str = "<dict>"
    """Where it came from: the file path or ``<dict>``."""
    base_dir: Path = field(default_factory=Path.cwd)
    """``${manifest_dir}``: the manifest file's directory."""

    def __post_init__(self) -> None:
        names = [s.name for s in self.services]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ManifestError(f"{self.source}: services: duplicate name(s) {dup}")

    def get(self, name: str) -> ServiceSpec:
        for s in self.services:
            if s.name == name:
                return s
        raise KeyError(name)

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.services]

    def local(self) -> list[ServiceSpec]:
        return [s for s in self.services if s.is_local]

    def remote(self) -> list[ServiceSpec]:
        return [s for s in self.services if not s.is_local]

    def with_service(self, spec: ServiceSpec) -> Manifest:
        """A copy with ``spec`` replacing the service of the same name (or appended)."""
        out = [spec if s.name == spec.name else s for s in self.services]
        if spec.name not in self.names:
            out.append(spec)
        return replace(self, services=tuple(out))


# ------------------------------------------------------------------ parsing

_SPEC_FIELDS = {f.name for f in fields(ServiceSpec)} - {"name"}
_NOT_DEFAULTS = {"module", "command", "args", "after"}


def load_manifest(path: str | Path) -> Manifest:
    """Read and validate a manifest file; raises :class:`ManifestError`."""
    p = Path(path)
    raw = read_toml(p, "manifest", ManifestError)
    return manifest_from_dict(raw, source=str(p), base_dir=p.resolve().parent)


def _defaults(raw: Mapping[str, Any], source: str) -> Mapping[str, Any]:
    """The ``[defaults]`` table: any service field but what names the program and its order."""
    defaults = raw.get("defaults", {})
    if not isinstance(defaults, Mapping):
        raise ManifestError(f"{source}: defaults: must be a table")
    bad_defaults = set(defaults) - (_SPEC_FIELDS - _NOT_DEFAULTS)
    if bad_defaults:
        raise ManifestError(
            f"{source}: defaults.{sorted(bad_defaults)[0]}: not allowed in [defaults] "
            f"(allowed: {', '.join(sorted(_SPEC_FIELDS - _NOT_DEFAULTS))})"
        )
    return defaults


def manifest_from_dict(raw: Mapping[str, Any], *, source: str = "<dict>", base_dir: Path | None = None) -> Manifest:
    """Validate a manifest given as a dict (the TOML layout); raises :class:`ManifestError`.

    ``{"services": {"sim": {"module": "sim_host", "args": [...]}, ...}, "defaults": {...}}``
    """
    if not isinstance(raw, Mapping):
        raise ManifestError(f"{source}: a manifest must be a table")
    unknown = set(raw) - {"services", "defaults"}
    if unknown:
        raise ManifestError(
            f"{source}: unknown top-level key(s) {sorted(unknown)}; expected [services.NAME], [defaults]"
        )
    defaults = _defaults(raw, source)
    services = raw.get("services")
    if services is None:
        raise ManifestError(f"{source}: services: missing; add at least one [services.NAME] table")
    if not isinstance(services, Mapping):
        raise ManifestError(f"{source}: services: must be a table of [services.NAME] tables")
    if not services:
        raise ManifestError(f"{source}: services: empty; add at least one [services.NAME] table")
    specs = []
    for name, body in services.items():
        where = f"{source}: services.{name}"
        try:
            check_chunk(str(name), "service name")
        except ValueError as e:
            raise ManifestError(f"{where}: {e}") from None
        if not isinstance(body, Mapping):
            raise ManifestError(f"{where}: must be a table")
        merged: dict[str, Any] = {k: v for k, v in defaults.items()}
        for k, v in body.items():
            if k == "env" and isinstance(v, Mapping) and isinstance(merged.get("env"), Mapping):
                merged["env"] = {**merged["env"], **v}
            else:
                merged[k] = v
        specs.append(_service(str(name), merged, where))
    m = Manifest(services=tuple(specs), source=source, base_dir=base_dir or Path.cwd())
    _check_after(m)
    return m


MAX_SECONDS = 7 * 86400.0
"""Every duration of a manifest is at most a week: a finite float is not enough (a wait of 1e308 s
overflows the platform's time_t inside threading), and no service is waited for longer."""
_Seconds = Annotated[float, Meta(ge=0.0, le=MAX_SECONDS)]
_Scalar = str | int | float


class _Fields(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """A ``[services.NAME]`` table as TOML gives it: msgspec checks every type, range and choice
    in one pass (the defaults are :class:`ServiceSpec`'s: only the fields given are used)."""

    module: str | None = None
    command: str | list[_Scalar] | None = None
    args: list[_Scalar] = []
    env: dict[str, Any] = {}
    namespace: str | None = None
    host: Annotated[str, Meta(min_length=1)] = "localhost"
    required: bool = True
    respawn: bool = False
    restart: Literal["never", "on-failure", "always"] = "never"
    respawn_delay: _Seconds = 1.0
    respawn_delay_max: _Seconds = 30.0
    respawn_max_retries: Annotated[int, Meta(ge=-1)] = 3
    readiness: Literal["token", "none"] = "token"
    ready_timeout: Annotated[float, Meta(gt=0.0, le=MAX_SECONDS)] = 30.0
    after: str | list[str] = []
    name_arg: bool | None = None
    stop_sigint_timeout: _Seconds = 5.0
    stop_sigterm_timeout: _Seconds = 3.0
    nice: Annotated[int, Meta(ge=0, le=19)] = 0
    role: str | None = None
    standby: bool = False


def _decode_fields(d: Mapping[str, Any], where: str) -> _Fields:
    """``d`` as :class:`_Fields`; a ManifestError names the field (``services.NAME.FIELD[i]``)."""
    try:
        return msgspec.convert(d, _Fields, strict=True)
    except msgspec.ValidationError as e:
        path, reason = field_error(e, _Fields)
        if reason == "unknown field":
            reason = f"unknown field (known: {', '.join(sorted(_SPEC_FIELDS))})"
        raise ManifestError(
            f"{where}.{path}: {reason}" if not path.startswith("[") else f"{where}{path}: {reason}"
        ) from None


def _service(name: str, d: Mapping[str, Any], where: str) -> ServiceSpec:
    f = _decode_fields(d, where)
    kw: dict[str, Any] = {"name": name, **{k: getattr(f, k) for k in d if k not in ("command", "args", "env", "after")}}
    kw.update(_program(f, where))
    if "args" in d:
        kw["args"] = tuple(str(x) for x in f.args)
    if "env" in d:
        kw["env"] = _env(f.env, where)
    try:
        if f.namespace is not None:
            check_namespace(f.namespace)
    except ValueError as e:
        raise ManifestError(f"{where}.namespace: {e}") from None
    try:
        if f.role is not None:
            check_chunk(f.role, "role")
    except ValueError as e:
        raise ManifestError(f"{where}.role: {e}") from None
    if "restart" in d and f.respawn and f.restart != "always":
        raise ManifestError(f'{where}.restart: {f.restart!r} contradicts respawn = true (which is restart = "always")')
    if "after" in d:
        kw["after"] = (f.after,) if isinstance(f.after, str) else tuple(f.after)
    return ServiceSpec(**kw)


def _program(f: _Fields, where: str) -> dict[str, Any]:
    """What to run: a dotted ``module``, or a ``command`` (a list, or a string split like a shell)."""
    if f.module is None and f.command is None:
        raise ManifestError(f'{where}: needs module = "pkg.mod" or command = ["prog", ...]')
    if f.module is not None and f.command is not None:
        raise ManifestError(f"{where}: give module or command, not both")
    if f.module is not None:
        if not all(p.isidentifier() for p in f.module.split(".")):
            raise ManifestError(f"{where}.module: expected a dotted module name, got {f.module!r}")
        return {"module": f.module}
    words: list[_Scalar] | list[str] = f.command if isinstance(f.command, list) else []
    if isinstance(f.command, str):
        try:
            words = shlex.split(f.command)
        except ValueError as e:
            raise ManifestError(f"{where}.command: {e}") from None
    if not words:
        raise ManifestError(f"{where}.command: must not be empty")
    return {"command": tuple(str(x) for x in words)}


def _env(env: Mapping[str, Any], where: str) -> dict[str, str]:
    out = {}
    for k, v in env.items():
        if not isinstance(v, str | int | float) or isinstance(v, bool):
            raise ManifestError(f"{where}.env.{k}: expected a string or number, got {type(v).__name__}")
        out[str(k)] = str(v)
    return out


def _check_after(m: Manifest) -> None:
    names = set(m.names)
    for s in m.services:
        for dep in s.after:
            if dep not in names:
                raise ManifestError(f"{m.source}: services.{s.name}.after: unknown service {dep!r}")
            if dep == s.name:
                raise ManifestError(f"{m.source}: services.{s.name}.after: a service cannot wait for itself")
    # cycles: depth-first search over `after`
    state: dict[str, int] = {}
    deps = {s.name: s.after for s in m.services}

    def visit(n: str, path: list[str]) -> None:
        state[n] = 1
        for d in deps[n]:
            if state.get(d) == 1:
                cycle = [*path[path.index(d) :], d] if d in path else [n, d]
                raise ManifestError(f"{m.source}: services.{n}.after: cycle {' -> '.join(cycle)}")
            if d not in state:
                visit(d, [*path, d])
        state[n] = 2

    for s in m.services:
        if s.name not in state:
            visit(s.name, [s.name])
