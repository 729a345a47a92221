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

**Denials are counted** (``--count-denials``, on whenever the router applies an ACL): zenoh drops
what its ACL denies without a word to anyone; it logs each decision only at trace level, under
the target ``zenoh::net::routing::interceptor::access_control`` (``Using cached result: <zid> is
unauthorized to Put (ingress) on <key>``, and, once per session and key, the session's subject:
``<zid> on Interface(lo)+Username(learner)+...``). The router turns that target's trace on
(``RUST_LOG``; the rest of zenoh's log stays off, as without it), reads its own log through a pipe, and counts each
**ingress** denial per ``'<subject> <message> (ingress) <key>'`` (the subject: the usrpwd user
name, or the certificate's common name). It logs the first of each once (WARNING, "ACL denied"),
the counts at exit, and reports them in its NodeInfo's ``refused`` on ``<ns>/nodes/<name>``,
which ``apprentice run`` asks at the end of a run (metrics.json's ``foreign_denied``; exit 3).
Egress denials are not counted: the router drops, say, a liveliness declaration toward every
session that may not see it, in every run. Nothing else of the trace is kept.

Once the router is up it declares the liveliness token
``<ns>/alive/service/<name>`` (``--name``, default ``router``) and prints one
line with its endpoints. Exit codes: 0 after a signal, 1 when the router
could not start (endpoint taken), 2 bad input (arguments, deploy file,
zenoh configuration, a credentials file that is not there).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import signal
import sys
import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from protocols.errors import exit_status
from protocols.service import EXIT_FAILED, EXIT_OK, EXIT_USAGE, StopEvent, setup_logging
from protocols.session import ConfigError, Settings, settings_from_args, zenoh_config_json
from protocols.session import add_arguments as add_session_arguments
from protocols.sources import MAX_KEPT, report_refusals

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
    p.add_argument(
        "--count-denials",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="count what the ACL denies, per subject, message and key, from zenoh's trace of it (default: on "
        "when the router applies an ACL)",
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


ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
"""The tracing target of zenoh's ACL decisions (zenoh 1.x: each one at trace level)."""
_TARGET = ACL_TARGET.encode()
_EVENT = re.compile(
    rb"Using cached result: (\w+) is unauthorized to (.+?) \((ingress|egress)\) on (\S+)"
    rb"|(\w+) on (\S+) is unauthorized to "
)
"""A denial of one message, or (in the listing zenoh logs once per session and key) who a session is."""
_NAMED = re.compile(r"(?:Username|CertCommonName)\(([^)]*)\)")


class DenialCounter:
    """What the router's ACL denied, read from zenoh's trace of its decisions (module docstring).

    :meth:`feed` takes raw log bytes; lines that are not the ACL's go on to ``forward`` (the router's
    own log). :attr:`denied` counts ingress denials per (subject, message, key)."""

    def __init__(self, log: logging.Logger, forward: Callable[[bytes], object] = lambda _b: None) -> None:
        self.log = log
        self.forward = forward
        self.denied: Counter[tuple[str, str, str]] = Counter()
        self.subjects: dict[str, str] = {}
        """zid -> the subject's name (usrpwd user, or certificate common name; else the zid)."""
        self._lock = threading.Lock()
        self._rest = b""

    def feed(self, data: bytes) -> None:
        data = self._rest + data
        cut = data.rfind(b"\n") + 1
        self._rest = data[cut:][-65536:]
        if not cut:
            return
        block = data[:cut]
        acl = block.count(_TARGET)
        if acl == 0:  # nothing of the ACL's
            self.forward(block)
            return
        if acl != block.count(b"\n"):  # other lines among the ACL's: those go on
            self.forward(b"".join(ln for ln in block.splitlines(keepends=True) if _TARGET not in ln))
        if b"unauthorized" not in block:  # the common case: every line an allowed message's
            return
        for e in _EVENT.finditer(block):  # in order: a session's subject is listed before its denials
            if e.group(1) is None:
                named = dict.fromkeys(_NAMED.findall(e.group(6).decode(errors="replace")))  # TLS: CN and user
                with self._lock:
                    self.subjects[e.group(5).decode()] = ",".join(named) or e.group(5).decode()
            elif e.group(3) == b"ingress":
                self._denied(*(e.group(i).decode(errors="replace") for i in (1, 2, 4)))

    def _denied(self, zid: str, what: str, key: str) -> None:
        with self._lock:
            who = self.subjects.get(zid, zid)
            k = (who, what, key)
            if k not in self.denied and len(self.denied) >= MAX_KEPT:  # a session may try any key: bounded
                k = (who, what, "(other keys)")
            self.denied[k] += 1
            first = self.denied[k] == 1
        if first:
            self.log.warning(
                "ACL denied %s: %s on %s (session %s); counted, logged once per subject, message and key",
                who,
                what,
                key,
                zid,
            )

    def summary(self) -> dict[str, int]:
        """Denials per ``'<subject> <message> (ingress) <key>'`` (a NodeInfo's ``refused``)."""
        with self._lock:
            return {f"{who} {what} (ingress) {key}": n for (who, what, key), n in self.denied.items()}


def count_denials(log: logging.Logger) -> DenialCounter:
    """Turn zenoh's trace of ACL decisions on for this process and count its denials: zenoh's log
    (stdout, fd 1) goes through a pipe that a thread reads; what is not the ACL's is written on to
    the original stdout. Call before the router's session opens."""
    import zenoh

    r, w = os.pipe()
    out = os.dup(1)
    os.dup2(w, 1)
    os.close(w)

    def forward(b: bytes) -> None:
        os.write(out, b)

    counter = DenialCounter(log, forward)

    def pump() -> None:
        while True:
            try:
                data = os.read(r, 1 << 16)
            except OSError:
                return
            if not data:
                return
            counter.feed(data)

    threading.Thread(target=pump, name="acl-denials", daemon=True).start()
    os.environ["RUST_LOG"] = f"off,{ACL_TARGET}=trace"
    zenoh.try_init_log_from_env()
    return counter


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
    acl_on = _dig(settings, "access_control", "enabled") is True
    counter = count_denials(log) if (acl_on if args.count_denials is None else args.count_denials) else None
    try:
        node = Node(args.name, settings, logger=log)
    except Exception as e:
        print(f"{PROG}: error: cannot start the router on {', '.join(settings.listen)}: {_trim(e)}", file=sys.stderr)
        return EXIT_FAILED
    if counter is not None:
        report_refusals(node, counter.summary)
    try:
        node.ready()
        auth = "credentials required" if _dig(settings, "transport", "auth", "usrpwd", "dictionary_file") else "no auth"
        if _dig(settings, "transport", "link", "tls", "enable_mtls") is True:
            auth += ", mutual TLS"
        generated = f" generated for {', '.join(args.acl_namespace)}" if args.acl_namespace else ""
        log.info(
            "router %s listening on %s (%s%s), namespace %s",
            node.session.info.zid(),
            ", ".join(settings.listen),
            auth,
            f", access control on{generated}" + (", denials counted" if counter else "") if acl_on else "",
            settings.namespace,
        )
        stop.wait()
        return EXIT_OK
    finally:
        if counter is not None:
            for what, n in sorted(counter.summary().items()):
                log.warning("ACL denied %d time(s): %s", n, what)
        node.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.nodes.router", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
