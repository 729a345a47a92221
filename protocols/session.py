"""Zenoh session settings from a deploy TOML, plus command-line overrides.

A deploy file looks like this (``deploy/local.toml`` is the embedded default)::

    namespace = "apprentice"

    [zenoh]
    mode = "peer"                        # peer | client | router
    connect = ["tcp/127.0.0.1:7447"]
    listen = ["tcp/127.0.0.1:0"]
    multicast_scouting = false

    # optional: a directory of per-role client deploys (<role>.toml, `apprentice acl
    # --credentials DIR`); a launcher then runs each service as its manifest role
    # with that role's file (relative to this file)
    roles = "credentials"

    # Any other table under [zenoh] is one of zenoh's own configuration
    # sections and is passed through unchanged, e.g.
    [zenoh.transport.auth.usrpwd]
    user = "robot"
    password = "secret"
    [zenoh.access_control]
    enabled = true
    ...

:func:`zenoh_config_json` turns settings into zenoh's JSON configuration
tree; opening the session (``zenoh.Config.from_json5``) is done by
:mod:`protocols.node`.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import msgspec
from msgspec import Meta

from . import live_runs
from .errors import Failure, UsageError, field_error
from .keys import DEFAULT_NS, check_namespace

MODES = ("peer", "client", "router")
_S = TypeVar("_S", bound=msgspec.Struct)
DEFAULT_HUB = "tcp/127.0.0.1:7447"
ENV_CONFIG = "APPRENTICE_DEPLOY"
"""Environment variable naming a deploy TOML (the launcher sets it for its children)."""
ENV_CONNECT = "APPRENTICE_CONNECT"
ENV_NAMESPACE = "APPRENTICE_NS"
ENV_MODE = "APPRENTICE_MODE"
"""Session mode the launcher resolved (its ``--mode`` included) for its children."""
ENV_ZENOH = "APPRENTICE_ZENOH"
"""JSON object of zenoh sections (``--cfg`` entries and the deploy file's own) the launcher
resolved for its children; it may hold credentials, as the deploy file does."""


class ConfigError(UsageError, ValueError):
    """A deploy file or an override that cannot be used; the message says which and where."""


@dataclass(frozen=True)
class Settings:
    """Everything needed to open a session and build keys."""

    namespace: str = DEFAULT_NS
    mode: str = "peer"
    connect: tuple[str, ...] = (DEFAULT_HUB,)
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    multicast_scouting: bool = False
    passthrough: dict[str, Any] = field(default_factory=dict)
    source: str = "<embedded default>"
    roles: str | None = None
    """Directory of per-role deploys (``<role>.toml``); None: every process uses these settings."""
    joined: str | None = None
    """A tool's session beside a live run it found (:func:`settings_from_args`): which run, in words;
    the tool says it in one line when its session opens."""

    def with_overrides(
        self,
        *,
        connect: list[str] | None = None,
        listen: list[str] | None = None,
        mode: str | None = None,
        namespace: str | None = None,
        cfg: list[str] | None = None,
    ) -> Settings:
        s = self
        if mode is not None:
            if mode not in MODES:
                raise ConfigError(f"--mode {mode!r}: expected one of {', '.join(MODES)}")
            s = replace(s, mode=mode)
        if connect:
            s = replace(s, connect=tuple(connect))
        if listen:
            s = replace(s, listen=tuple(listen))
        if namespace is not None:
            try:
                check_namespace(namespace)
            except ValueError as e:
                raise ConfigError(f"--namespace: {e}") from None
            s = replace(s, namespace=namespace)
        if cfg:
            extra = dict(s.passthrough)
            for item in cfg:
                if ":" not in item:
                    raise ConfigError(f"--cfg {item!r}: expected KEY:VALUE with VALUE in JSON5")
                k, v = item.split(":", 1)
                try:
                    extra[k.strip()] = json.loads(v)
                except json.JSONDecodeError:
                    extra[k.strip()] = v
            s = replace(s, passthrough=extra)
        return s


def load_settings(path: str | os.PathLike[str] | None = None) -> Settings:
    """Settings from ``path``, else from $APPRENTICE_DEPLOY, else the embedded default.

    $APPRENTICE_CONNECT (comma separated), $APPRENTICE_NS, $APPRENTICE_MODE and
    $APPRENTICE_ZENOH (a JSON object of zenoh sections, merged over the file's)
    override the file, so that a launcher can hand its children the session it
    resolved from its own file and command line. A bad value names the variable.
    """
    s = Settings()
    if path is None:
        path = os.environ.get(ENV_CONFIG) or None
    if path is not None:
        s = _from_file(Path(path))
    env_connect = os.environ.get(ENV_CONNECT)
    if env_connect:
        s = replace(s, connect=tuple(e for e in env_connect.split(",") if e))
    env_ns = os.environ.get(ENV_NAMESPACE)
    if env_ns:
        s = _env_override(s, ENV_NAMESPACE, namespace=env_ns)
    env_mode = os.environ.get(ENV_MODE)
    if env_mode:
        s = _env_override(s, ENV_MODE, mode=env_mode)
    env_zenoh = os.environ.get(ENV_ZENOH)
    if env_zenoh:
        try:
            extra = json.loads(env_zenoh)
        except json.JSONDecodeError as e:
            raise ConfigError(f"${ENV_ZENOH}: not valid JSON ({e})") from None
        if not isinstance(extra, dict):
            raise ConfigError(f"${ENV_ZENOH}: expected a JSON object of zenoh sections")
        s = replace(s, passthrough={**s.passthrough, **extra})
    return s


def _env_override(s: Settings, var: str, *, namespace: str | None = None, mode: str | None = None) -> Settings:
    try:
        return s.with_overrides(namespace=namespace, mode=mode)
    except ConfigError as e:
        raise ConfigError(f"${var}: {str(e).split(': ', 1)[-1]}") from None


def child_environment(s: Settings) -> dict[str, str]:
    """The variables with which a child process's :func:`load_settings` gives back ``s``
    (connect endpoints, namespace, mode, zenoh sections; the deploy file when there is one)."""
    env = {
        ENV_CONNECT: ",".join(s.connect),
        ENV_NAMESPACE: s.namespace,
        ENV_MODE: s.mode,
        ENV_ZENOH: json.dumps(s.passthrough),
    }
    if Path(s.source).is_file():
        env[ENV_CONFIG] = str(Path(s.source).resolve())
    return env


def read_toml(path: Path, what: str, error: type[UsageError]) -> dict[str, Any]:
    """The TOML document at ``path``, or ``error`` in one line saying why not (``what`` names the
    kind of file: "deploy file", "manifest", ...). Every config file is read through here."""
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{path}: {what} not found") from None
    except IsADirectoryError:
        raise error(f"{path}: is a directory, not a {what}") from None
    except OSError as e:
        raise error(f"{path}: cannot read {what} ({e.strerror})") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not a text file") from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{path}: not valid TOML ({e})") from None


def _from_file(path: Path) -> Settings:
    raw = read_toml(path, "deploy file", ConfigError)
    if isinstance(raw.get("zenoh"), dict) and isinstance(raw["zenoh"].get("transport"), dict):
        _anchor_paths(raw["zenoh"]["transport"], path.resolve().parent)
    return settings_from_dict(raw, source=str(path))


_PATH_SUFFIXES = ("_file", "_certificate", "_private_key")


def _anchor_paths(table: dict[str, Any], base: Path) -> None:
    """File options under [zenoh.transport] (``dictionary_file``, TLS certificates and keys)
    given as relative paths are relative to the deploy file, not to the working directory."""
    for k, v in table.items():
        if isinstance(v, dict):
            _anchor_paths(v, base)
        elif isinstance(v, str) and v and k.endswith(_PATH_SUFFIXES) and not Path(v).expanduser().is_absolute():
            table[k] = str(base / v)


class _ZenohTable(msgspec.Struct, frozen=True):
    """The ``[zenoh]`` keys this code reads; any other key passes through to zenoh as it is."""

    mode: Literal["peer", "client", "router"] = "peer"
    connect: list[str] = msgspec.field(default_factory=lambda: [DEFAULT_HUB])
    listen: list[str] = msgspec.field(default_factory=lambda: ["tcp/127.0.0.1:0"])
    multicast_scouting: bool = False


class _DeployFile(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """A deploy file's top level, decoded and checked by msgspec in one pass."""

    namespace: str = DEFAULT_NS
    roles: Annotated[str, Meta(min_length=1)] | None = None
    zenoh: dict[str, Any] = {}


def _decode(raw: Any, cls: type[_S], source: str, prefix: str = "") -> _S:
    """``raw`` as ``cls``; a ConfigError names the file and the field (``zenoh.mode``)."""
    try:
        return msgspec.convert(raw, cls, strict=True)
    except msgspec.ValidationError as e:
        path, reason = field_error(e, cls)
        if reason == "unknown field" and not prefix:
            raise ConfigError(f"{source}: unknown top-level key {path!r}; expected namespace, roles, [zenoh]") from None
        where = ".".join(p for p in (prefix, path) if p) or "the file"
        raise ConfigError(f"{source}: {where}: {reason}") from None


def settings_from_dict(raw: dict[str, Any], *, source: str = "<dict>") -> Settings:
    """A deploy file's settings: ``namespace``, ``roles`` and ``[zenoh]`` (its mode, endpoints and
    scouting are checked here; the rest goes to zenoh, which checks it when the session opens)."""
    top = _decode(raw, _DeployFile, source)
    z = _decode(top.zenoh, _ZenohTable, source, prefix="zenoh")
    roles = top.roles
    if roles is not None and not Path(roles).expanduser().is_absolute() and Path(source).is_file():
        roles = str(Path(source).resolve().parent / roles)
    try:
        check_namespace(top.namespace)
    except ValueError as e:
        raise ConfigError(f"{source}: namespace: {e}") from None
    known = {f.name for f in msgspec.structs.fields(_ZenohTable)}
    return Settings(
        namespace=top.namespace,
        mode=z.mode,
        connect=tuple(z.connect),
        listen=tuple(z.listen),
        multicast_scouting=z.multicast_scouting,
        passthrough={k: v for k, v in top.zenoh.items() if k not in known},
        source=source,
        roles=roles,
    )


def role_settings(s: Settings, role: str, *, namespace: str | None = None) -> Settings:
    """The settings a process of ``role`` opens with: ``<s.roles>/<role>.toml`` under ``s``'s
    namespace (or ``namespace``), or ``s`` itself when ``s`` names no roles directory."""
    if s.roles is None:
        return s if namespace is None else replace(s, namespace=namespace)
    path = Path(s.roles) / f"{role}.toml"
    if not path.is_file():
        raise ConfigError(
            f"{s.source}: roles: no deploy for role {role!r} ({path}); make them with "
            f"apprentice acl --credentials {s.roles}"
        )
    return replace(_from_file(path), namespace=namespace or s.namespace)


def _toml_key(k: object) -> str:
    return str(k) if re.fullmatch(r"[A-Za-z0-9_-]+", str(k)) else json.dumps(str(k))


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float | str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise ConfigError(f"cannot write {type(v).__name__} {v!r} as TOML")


def _tables_of(v: Any) -> bool:
    return isinstance(v, list | tuple) and bool(v) and all(isinstance(x, Mapping) for x in v)


def toml_document(doc: Mapping[str, Any], *, comment: str = "") -> str:
    """``doc`` as a TOML document (the stdlib reads TOML but cannot write it): scalars and lists
    inline, a mapping as a ``[table]``, a list of mappings as ``[[tables]]``. Deploy files, manifests
    and the generated ACL are written with it; ``tomllib`` reads each back as ``doc``."""
    key, value, tables_of = _toml_key, _toml_value, _tables_of
    lines = [f"# {comment}"] if comment else []

    def table(name: str, node: Mapping[str, Any], header: str) -> None:
        scalars = [(k, v) for k, v in node.items() if not isinstance(v, Mapping) and not tables_of(v)]
        if header and (scalars or not node):
            lines.extend(["", header])
        lines.extend(f"{key(k)} = {value(v)}" for k, v in scalars)
        for k, v in node.items():
            sub = f"{name}.{key(k)}" if name else key(k)
            if isinstance(v, Mapping):
                table(sub, v, f"[{sub}]")
            elif tables_of(v):
                for entry in v:
                    table(sub, entry, f"[[{sub}]]")

    table("", doc, "")
    return "\n".join(lines).lstrip("\n") + "\n"


def settings_toml(s: Settings) -> str:
    """A deploy TOML that :func:`load_settings` reads back as ``s`` (the zenoh sections as one
    merged tree, file paths as they are - absolute once read from a file)."""
    zenoh: dict[str, Any] = {
        "mode": s.mode,
        "connect": list(s.connect),
        "listen": list(s.listen),
        "multicast_scouting": s.multicast_scouting,
    }
    for k, v in s.passthrough.items():
        _merge(zenoh, k.split("/"), v)
    doc: dict[str, Any] = {"namespace": s.namespace}
    if s.roles is not None:
        doc["roles"] = s.roles
    return toml_document({**doc, "zenoh": zenoh}, comment=f"resolved from {s.source}")


def write_settings(s: Settings, path: str | os.PathLike[str]) -> Path:
    """Write :func:`settings_toml` to ``path``, readable by its owner only (it may hold credentials)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(settings_toml(s))
    return p


def zenoh_config_json(s: Settings) -> str:
    """zenoh's JSON configuration for these settings (passthrough sections merged last)."""
    tree: dict[str, Any] = {
        "mode": s.mode,
        "connect": {"endpoints": list(s.connect)},
        "listen": {"endpoints": list(s.listen)},
        "scouting": {"multicast": {"enabled": s.multicast_scouting}},
    }
    for k, v in s.passthrough.items():
        _merge(tree, k.split("/"), v)
    return json.dumps(tree)


def _merge(tree: dict[str, Any], path: list[str], value: Any) -> None:
    node = tree
    for p in path[:-1]:
        nxt = node.get(p)
        if not isinstance(nxt, dict):
            nxt = {}
            node[p] = nxt
        node = nxt
    last = path[-1]
    if isinstance(value, dict) and isinstance(node.get(last), dict):
        for k, v in value.items():
            _merge(node[last], [k], v)
    else:
        node[last] = value


def add_arguments(parser: argparse.ArgumentParser, *, tool: bool = False, role: str = "operator") -> None:
    """The zenoh-examples style options every process takes; a standalone ``tool`` (topic, node list, the
    live view) also takes ``--run DIR`` and finds a live run by itself (:func:`tool_settings`), joining it
    as ``role`` (the view as ``viewer``, the others as ``operator``)."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--config", metavar="FILE", help="deploy TOML (default: $APPRENTICE_DEPLOY or the embedded default)")
    g.add_argument("--mode", choices=MODES, help="zenoh session mode (default: the deploy TOML's)")
    g.add_argument(
        "--connect",
        "-e",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to connect to (repeatable; default: the deploy's)",
    )
    g.add_argument(
        "--listen",
        "-l",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on (repeatable; default: the deploy's)",
    )
    g.add_argument("--namespace", "--ns", metavar="NS", help=f"key namespace (default {DEFAULT_NS})")
    g.add_argument(
        "--cfg",
        action="append",
        metavar="KEY:VALUE",
        help="raw zenoh config entry, VALUE in JSON5 (repeatable; none by default)",
    )
    if tool:
        g.add_argument(
            "--run",
            metavar="DIR",
            help=f"join the 'apprentice run' whose --out is DIR, with its {role} credential "
            f"(DIR/secure/credentials/{role}.toml). Default: with no --config, --connect, $APPRENTICE_DEPLOY "
            "or $APPRENTICE_CONNECT, the one live run of this user on this machine, if there is one",
        )
        parser.set_defaults(run_role=role)


def settings_from_args(args: argparse.Namespace) -> Settings:
    """The session of a process's options; a tool's (its parser has ``--run``) is :func:`tool_settings`."""
    s = tool_settings(args) if hasattr(args, "run") else load_settings(getattr(args, "config", None))
    return s.with_overrides(
        connect=getattr(args, "connect", None),
        listen=getattr(args, "listen", None),
        mode=getattr(args, "mode", None),
        namespace=getattr(args, "namespace", None),
        cfg=getattr(args, "cfg", None),
    )


RUN_CREDENTIALS = Path("secure") / "credentials"
"""Below a run's ``--out``: its credentials, ``<role>.toml`` (services/run/orchestrator/own_router.py)."""
RUN_CREDENTIAL = RUN_CREDENTIALS / "operator.toml"
"""The one the tools beside a run take (the live view takes ``viewer.toml``)."""


def tool_settings(args: argparse.Namespace) -> Settings:
    """A standalone tool's settings before its overrides: ``--run DIR``'s operator credential; else
    ``--config``, ``$APPRENTICE_DEPLOY``, or ``--connect``/``$APPRENTICE_CONNECT`` when one is given;
    else the one live run of this user (:mod:`protocols.live_runs`), joined with its operator
    credential; else the embedded default. With several live runs it does not guess: a ConfigError
    lists them and says how to pick one."""
    config = getattr(args, "config", None)
    role = getattr(args, "run_role", "operator")
    if args.run is not None:
        if config:
            raise ConfigError(f"--run and --config: give one of them (--run DIR takes DIR's {role} credential)")
        return _run_credential(Path(args.run), role)
    if config or os.environ.get(ENV_CONFIG) or getattr(args, "connect", None) or os.environ.get(ENV_CONNECT):
        return load_settings(config)
    runs = live_runs.live_runs()
    if not runs:
        return load_settings(None)
    if len(runs) > 1:
        raise ConfigError(
            f"{len(runs)} runs are live here: {'; '.join(r.shown() for r in runs)}. Pick one: --run DIR "
            f"(its --out), or export {ENV_CONFIG}=DIR/{RUN_CREDENTIAL}"
        )
    return _joined(runs[0], role)


def _joined(run: live_runs.LiveRun, role: str) -> Settings:
    path = Path(run.credential).with_name(f"{role}.toml")  # the record names the operator's; a role's is beside it
    why = live_runs.credential_problem(path)
    if why is not None:
        raise ConfigError(f"the live run in {run.shown()}: its {role} credential cannot be used: {why}")
    s = load_settings(path)
    others = f"; its other stacks: --namespace {' or '.join(run.namespaces[1:])}" if len(run.namespaces) > 1 else ""
    return replace(
        s,
        joined=f"joined the run in {run.shown()}, namespace {s.namespace}, with its {role} credential{others}",
    )


def _run_credential(out: Path, role: str) -> Settings:
    path = out / RUN_CREDENTIALS / f"{role}.toml"
    if not path.is_file():
        raise ConfigError(
            f"--run {out}: no run's credential at {path} (a run with its own router writes it; "
            "beside an --insecure run the tools need no --run)"
        )
    why = live_runs.credential_problem(path)
    if why is not None:
        raise ConfigError(f"--run {out}: {why}")
    live = live_runs.run_of(out)
    if live is not None:
        return _joined(live, role)
    s = load_settings(path)
    return replace(s, joined=f"using the {role} credential of {out} (no live run of this user is registered there)")


class NoHub(Failure):
    """A one-shot tool's session would reach nobody: no hub listens where the deploy connects (exit 1)."""


HUB_HELP = (
    "start one in another terminal ('apprentice router'), or run this beside 'apprentice run' or "
    "'apprentice launch', whose launcher listens there"
)


def missing_hub(settings: Settings, timeout: float = 1.0) -> str | None:
    """Why the session would meet nobody, or None: its ``connect`` endpoints are all TCP and none accepts
    a connection now. zenoh itself says nothing then (a peer that cannot connect keeps retrying in
    silence). A session that listens on one of them itself (it is the hub), or connects over another
    protocol, is left to zenoh."""
    if settings.mode == "router" or not settings.connect:
        return None
    tcp = [e for e in settings.connect if e.startswith("tcp/")]
    if len(tcp) != len(settings.connect) or set(tcp) & set(settings.listen):
        return None
    for endpoint in tcp:
        host, _, port = endpoint.removeprefix("tcp/").split("#", 1)[0].rpartition(":")
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
                return None
        except (OSError, ValueError):
            continue
    return f"no zenoh hub at {', '.join(tcp)} (nothing listens there): {HUB_HELP}"


def require_hub(settings: Settings, timeout: float = 1.0) -> None:
    """:class:`NoHub` (exit 1, one line) when :func:`missing_hub` says why: for a tool that asks once
    (replay, node list, replay-ctl) and has no use for a session that meets nobody."""
    why = missing_hub(settings, timeout)
    if why is not None:
        raise NoHub(why)
