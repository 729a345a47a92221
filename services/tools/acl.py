"""``apprentice acl``: the zenoh ACL, the key table and per-role credentials of a secure deployment.

::

    apprentice acl [--namespace NS ...] [--format json5|toml]   # the access_control section
    apprentice acl --markdown                                    # the key table (docs/interfaces.md)
    apprentice acl --update-doc docs/interfaces.md               # rewrite the table there
    apprentice acl --credentials DIR [--connect EP]              # users.txt + one client deploy per role
    apprentice acl --credentials DIR --certs CERTS               # ... over mutual TLS (apprentice certs)
    apprentice acl --decide USER FLOW MESSAGE KEY                # what the router would do

Everything comes from ``protocols.keys.KEY_TABLE`` (who owns each key, who
may subscribe, who may query) through ``protocols.acl``: default deny, one
usrpwd user name per role, allow rules only. ``apprentice router
--acl-namespace NS`` builds the same section itself. Exit codes: 0 ok (for
``--decide``: allowed), 1 ``--decide``: denied, 2 bad input.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from protocols import acl
from protocols.keys import DEFAULT_NS, ROBOTS, check_chunk, check_namespace, roles
from protocols.service import EXIT_FAILED, EXIT_OK, UsageError
from protocols.session import DEFAULT_HUB

DEFAULT_TLS_HUB = "tls/127.0.0.1:7447"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--namespace", "--ns", action="append", metavar="NS", help=f"key namespace (repeatable; default {DEFAULT_NS})"
    )
    p.add_argument("--format", choices=("json5", "toml"), default="json5", help="output of the ACL (default json5)")
    p.add_argument(
        "--robots",
        default=",".join(ROBOTS),
        metavar="A,B",
        help=f"robot names; each robot's controller is the role of its name (default {','.join(ROBOTS)})",
    )
    what = p.add_mutually_exclusive_group()
    what.add_argument("--markdown", action="store_true", help="print the key table as Markdown")
    what.add_argument("--update-doc", metavar="FILE", help="rewrite the generated key table in FILE (its markers)")
    what.add_argument(
        "--credentials",
        metavar="DIR",
        help="write DIR/users.txt (role:password, random) and DIR/<role>.toml client deploys, mode 600",
    )
    what.add_argument(
        "--decide",
        nargs=4,
        metavar=("USER", "FLOW", "MESSAGE", "KEY"),
        help="say whether the generated ACL lets MESSAGE on KEY pass on FLOW (ingress|egress) for USER",
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"--credentials: the router endpoint of the client deploys (default {DEFAULT_HUB})",
    )
    p.add_argument(
        "--certs",
        metavar="DIR",
        type=Path,
        help="--credentials: the client deploys use mutual TLS with the certificates of DIR (apprentice certs; "
        "default endpoint then tls/127.0.0.1:7447)",
    )
    p.add_argument("--force", action="store_true", help="--credentials: overwrite existing files")


def _robots(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise UsageError("--robots: give at least one robot name")
    try:
        for n in names:
            check_chunk(n, "robot")
        roles(names)
    except ValueError as e:
        raise UsageError(f"--robots: {e}") from None
    return names


def _namespaces(given: list[str] | None) -> tuple[str, ...]:
    out = tuple(given or [DEFAULT_NS])
    for ns in out:
        try:
            check_namespace(ns)
        except ValueError as e:
            raise UsageError(f"--namespace: {e}") from None
    return out


def tls_table(directory: Path, certs: Path, role: str) -> dict[str, Any]:
    """A role's ``[zenoh.transport.link.tls]`` for mutual TLS, paths relative to ``directory``
    (where its deploy goes), so that the two directories can be copied to a host together."""
    files = {
        "root_ca_certificate": certs / "ca.pem",
        "connect_certificate": certs / role / "cert.pem",
        "connect_private_key": certs / role / "key.pem",
    }
    for f in files.values():
        if not f.is_file():
            raise UsageError(f"--certs {certs}: {f} is missing; make them with apprentice certs --out {certs}")
    out: dict[str, Any] = {k: os.path.relpath(v.resolve(), directory.resolve()) for k, v in files.items()}
    out["enable_mtls"] = True
    return out


def write_credentials(
    directory: Path,
    namespace: str,
    connect: list[str],
    robots: tuple[str, ...],
    *,
    force: bool = False,
    certs: Path | None = None,
) -> list[Path]:
    """``users.txt`` for the router and ``<role>.toml`` per role, each readable by its owner only;
    with ``certs``, each deploy also presents its role's client certificate (mutual TLS)."""
    creds = acl.new_credentials(robots)
    files = {directory / "users.txt": acl.users_txt(creds)}
    for role, password in creds.items():
        tls = tls_table(directory, certs, role) if certs is not None else None
        files[directory / f"{role}.toml"] = acl.client_deploy(role, password, namespace, connect, tls)
    existing = [p for p in files if p.exists()]
    if existing and not force:
        raise UsageError(f"{existing[0]} exists; give --force to replace the credentials in {directory}")
    directory.mkdir(parents=True, exist_ok=True, mode=0o700)
    for path, text in files.items():
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(path, 0o600)
    return list(files)


def run(args: argparse.Namespace) -> int:
    robots = _robots(args.robots)
    namespaces = _namespaces(args.namespace)
    if args.markdown:
        sys.stdout.write(acl.render_markdown(robots))
        return EXIT_OK
    if args.update_doc:
        path = Path(args.update_doc)
        try:
            text = path.read_text()
            new = acl.doc_with_table(text, robots)
        except OSError as e:
            raise UsageError(f"{path}: {e.strerror}") from None
        except ValueError as e:
            raise UsageError(f"{path}: {e}") from None
        if new != text:
            path.write_text(new)
        print(f"{path}: key table {'updated' if new != text else 'already up to date'}")
        return EXIT_OK
    if args.credentials:
        if len(namespaces) != 1:
            raise UsageError("--credentials: give one --namespace (the client deploys' namespace)")
        connect = args.connect or [DEFAULT_TLS_HUB if args.certs else DEFAULT_HUB]
        if args.certs is not None and not all(e.startswith("tls/") for e in connect):
            raise UsageError(f"--certs: the router listens on TLS; give --connect tls/HOST:PORT, not {connect}")
        written = write_credentials(
            Path(args.credentials), namespaces[0], connect, robots, force=args.force, certs=args.certs
        )
        print(f"wrote {len(written)} files to {args.credentials}: users.txt for the router, a client deploy per role")
        return EXIT_OK
    section = acl.access_control(namespaces, robots)
    if args.decide:
        user, flow, message, key = args.decide
        try:
            ok = acl.decide(section, user, flow, message, key)
        except ValueError as e:
            raise UsageError(f"--decide: {e}") from None
        print(f"{'allow' if ok else 'deny'}: {user} {flow} {message} {key}")
        return EXIT_OK if ok else EXIT_FAILED
    sys.stdout.write(acl.render_json5(section) if args.format == "json5" else acl.render_toml(section))
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    from services.cli import main as apprentice

    return apprentice(["acl", *(sys.argv[1:] if argv is None else argv)])  # one place maps errors to exits


if __name__ == "__main__":
    sys.exit(main())
