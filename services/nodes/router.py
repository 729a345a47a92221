"""``apprentice router [--config FILE] [--listen ENDPOINT ...]``: a zenoh router in this process.

A deployment over several hosts needs one router that every process reaches;
this runs it with the zenoh library already installed, so no other binary
is needed. It runs until SIGINT/SIGTERM.

Where it listens: ``--listen`` if given; else the deploy file's ``listen`` when
that file is a router deploy (``mode = "router"``, e.g. ``deploy/router.toml``);
else the deploy's ``connect`` endpoints - the place its clients and peers
look for the hub (``tcp/127.0.0.1:7447`` in the embedded default). A router
deploy's ``connect`` links it to other routers.

Everything else under ``[zenoh]`` is zenoh's own configuration and goes
through unchanged (``protocols.session``): ``[zenoh.transport.auth.usrpwd]``
(``dictionary_file`` of ``user:password`` lines makes the router refuse any
session without matching credentials; a relative path is relative to the
deploy file) and ``[zenoh.access_control]`` (rules, subjects, policies: see
``deploy/acl-example.toml``).

``--acl-namespace NS`` (repeatable) gives the router the ACL generated
from the key table for those namespaces instead (``protocols.acl``, the
same as ``apprentice acl --namespace NS``): default deny, one usrpwd user
name per role, so the deploy must have a ``dictionary_file`` (``apprentice
acl --credentials DIR`` writes one) and no access_control section of its
own. See ``deploy/secure/``.

Once the router is up it declares the liveliness token
``<ns>/alive/service/<name>`` (``--name``, default ``router``) and prints one
line with its endpoints. Exit codes: 0 after a signal, 1 when the router
could not start (endpoint taken), 2 bad input (arguments, deploy file,
zenoh configuration, a credentials file that is not there).
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from protocols.errors import exit_status
from protocols.service import EXIT_FAILED, EXIT_OK, EXIT_USAGE, StopEvent, setup_logging
from protocols.session import ConfigError, Settings, settings_from_args, zenoh_config_json
from protocols.session import add_arguments as add_session_arguments

PROG = "apprentice router"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p)
    p.add_argument("--name", default="router", help="liveliness token name (default router)")
    p.add_argument(
        "--acl-namespace",
        action="append",
        metavar="NS",
        help="apply the ACL generated from the key table for namespace NS (repeatable; needs usrpwd credentials)",
    )
    p.add_argument(
        "--acl-robots",
        default="",
        metavar="A,B",
        help="--acl-namespace: the robots of the team the ACL is generated for (default today's expert,learner; "
        "a team's names, e.g. expert,learner1,learner2: docs/teams.md)",
    )
    p.add_argument("--log-level", default=None, help="DEBUG, INFO, WARNING (default $APPRENTICE_LOG or INFO)")


def router_settings(s: Settings, *, explicit_listen: bool) -> Settings:
    """The settings a router opens with (see the module docstring for where it listens)."""
    if explicit_listen:
        return replace(s, mode="router")
    if s.mode == "router":
        return s
    return replace(s, mode="router", listen=s.connect, connect=())


def with_generated_acl(s: Settings, namespaces: list[str], robots: tuple[str, ...] = ()) -> Settings:
    """``s`` with the access_control generated for ``namespaces`` and the team's ``robots`` (default
    today's two) (ConfigError when it cannot apply)."""
    from protocols.acl import access_control
    from protocols.keys import ROBOTS, check_chunk, check_namespace, roles

    try:
        for r in robots:
            check_chunk(r, "robot")
        roles(robots or ROBOTS)
    except ValueError as e:
        raise ConfigError(f"--acl-robots: {e}") from None

    for ns in namespaces:
        try:
            check_namespace(ns)
        except ValueError as e:
            raise ConfigError(f"--acl-namespace: {e}") from None
    if _dig(s, "access_control") is not None:
        raise ConfigError(f"{s.source}: has its own access_control section; drop it or --acl-namespace")
    if not isinstance(_dig(s, "transport", "auth", "usrpwd", "dictionary_file"), str):
        raise ConfigError(
            f"{s.source}: --acl-namespace identifies sessions by usrpwd user names; the deploy needs "
            "[zenoh.transport.auth.usrpwd] dictionary_file (apprentice acl --credentials DIR writes one)"
        )
    mtls = _dig(s, "transport", "link", "tls", "enable_mtls") is True
    section = access_control(namespaces, robots or ROBOTS, cert_common_names=mtls)
    return replace(s, passthrough={**s.passthrough, "access_control": section})


def check_files(s: Settings) -> None:
    """Refuse (ConfigError) a usrpwd dictionary_file or a TLS certificate or key that is not a
    readable file (zenoh would say only that the configuration is invalid)."""
    wanted = [("auth", "usrpwd", "dictionary_file")]
    wanted += [("link", "tls", k) for k in ("root_ca_certificate", "listen_certificate", "listen_private_key")]
    for where_path in wanted:
        path = _dig(s, "transport", *where_path)
        if not isinstance(path, str):
            continue
        where = f"{s.source}: zenoh.transport.{'.'.join(where_path)} {path!r}"
        try:
            Path(path).read_bytes()
        except FileNotFoundError:
            raise ConfigError(f"{where}: no such file") from None
        except OSError as e:
            raise ConfigError(f"{where}: {e.strerror}") from None
    tls = [e for e in s.listen if e.startswith("tls/")]
    if tls and not isinstance(_dig(s, "transport", "link", "tls", "listen_certificate"), str):
        raise ConfigError(
            f"{s.source}: listens on {tls[0]} without [zenoh.transport.link.tls] listen_certificate and "
            "listen_private_key (apprentice certs --out DIR makes them)"
        )


def _dig(s: Settings, *path: str) -> Any:
    """A value of the merged zenoh configuration tree, or None."""
    node: Any = json.loads(zenoh_config_json(s))
    for p in path:
        if not isinstance(node, dict) or p not in node:
            return None
        node = node[p]
    return node


def _trim(e: BaseException) -> str:
    return re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(e)).strip()


def run(args: argparse.Namespace) -> int:
    log = setup_logging(args.name, args.log_level)
    try:
        settings = router_settings(settings_from_args(args), explicit_listen=bool(args.listen))
        if args.acl_namespace:
            robots = tuple(r.strip() for r in args.acl_robots.split(",") if r.strip())
            settings = with_generated_acl(settings, args.acl_namespace, robots)
        if not settings.listen:
            raise ConfigError(f"{settings.source}: nothing to listen on; give --listen ENDPOINT")
        check_files(settings)
    except ConfigError as e:
        return exit_status(PROG, e)

    import zenoh

    from protocols.node import Node

    try:
        zenoh.Config.from_json5(zenoh_config_json(settings))
    except Exception as e:
        print(f"{PROG}: error: {settings.source}: invalid zenoh configuration: {_trim(e)}", file=sys.stderr)
        return EXIT_USAGE
    stop = StopEvent()  # wakes every 0.25 s: a signal caught by a zenoh thread still stops it

    def on_signal(signum: int, _frame: object) -> None:
        log.info("received %s, stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        node = Node(args.name, settings, logger=log)
    except Exception as e:
        print(f"{PROG}: error: cannot start the router on {', '.join(settings.listen)}: {_trim(e)}", file=sys.stderr)
        return EXIT_FAILED
    try:
        node.ready()
        auth = "credentials required" if _dig(settings, "transport", "auth", "usrpwd", "dictionary_file") else "no auth"
        if _dig(settings, "transport", "link", "tls", "enable_mtls") is True:
            auth += ", mutual TLS"
        acl_on = _dig(settings, "access_control", "enabled") is True
        generated = f" generated for {', '.join(args.acl_namespace)}" if args.acl_namespace else ""
        log.info(
            "router %s listening on %s (%s%s), namespace %s",
            node.session.info.zid(),
            ", ".join(settings.listen),
            auth,
            f", access control on{generated}" if acl_on else "",
            settings.namespace,
        )
        stop.wait()
        return EXIT_OK
    finally:
        node.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.nodes.router", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
