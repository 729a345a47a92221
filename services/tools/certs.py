"""``apprentice certs --out DIR``: the certificates of a secure deployment's TLS transport.

::

    apprentice certs --out deploy/secure/certs [--host 192.168.1.10 --host router.lab] [--days 365]

writes, with ``openssl`` (it must be on the PATH)::

    DIR/ca.pem                 the deployment's own certificate authority (every side trusts it)
    DIR/ca-key.pem             its private key: keep it off the hosts, it signs new certificates
    DIR/router/cert.pem        the router's certificate (serverAuth; SAN localhost, 127.0.0.1, --host)
    DIR/router/key.pem
    DIR/<role>/cert.pem        one client certificate per role (clientAuth; CN = the role's name,
    DIR/<role>/key.pem         what the ACL's cert_common_names match under mutual TLS)

ECDSA P-256 keys, private keys mode 600. Mutual TLS: the router asks every
client for a certificate signed by ``ca.pem`` (``enable_mtls``), so a
process needs its role's certificate *and* its usrpwd password. Copy
``ca.pem`` and a role's directory only to the host that runs that role.
``apprentice acl --credentials DIR --certs CERTS`` writes client deploys that
use them. Exit codes: 0 ok, 1 openssl failed, 2 bad input (an existing
directory without ``--force``, a bad ``--host``, no openssl).
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from protocols.errors import Failure
from protocols.keys import ROBOTS, check_chunk, roles
from protocols.service import EXIT_OK, UsageError

ROUTER = "router"
"""The directory (and CN) of the router's own certificate."""
DEFAULT_HOSTS = ("localhost", "127.0.0.1")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="directory to write the certificates to")
    p.add_argument(
        "--host",
        action="append",
        default=[],
        metavar="NAME|IP",
        help="a name or address clients reach the router at (repeatable; localhost and 127.0.0.1 always)",
    )
    p.add_argument("--days", type=int, default=365, help="validity of every certificate in days (default 365)")
    p.add_argument(
        "--robots",
        default=",".join(ROBOTS),
        metavar="A,B",
        help=f"robot names; each robot's controller gets a certificate of its own (default {','.join(ROBOTS)})",
    )
    p.add_argument("--force", action="store_true", help="replace the certificates in an existing DIR")


def _san(hosts: list[str]) -> str:
    out = []
    for h in dict.fromkeys([*DEFAULT_HOSTS, *hosts]):
        try:
            out.append(f"IP:{ipaddress.ip_address(h)}")
        except ValueError:
            if not re.fullmatch(r"(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9-]{1,63})*", h):
                raise UsageError(f"--host {h!r}: expected a host name or an IP address") from None
            out.append(f"DNS:{h}")
    return ",".join(out)


def _openssl(*args: str, cwd: Path) -> None:
    r = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["no message"])[-1]
        raise Failure(f"openssl {args[0]} failed: {last}")


def _key_and_csr(d: Path, cn: str) -> None:
    d.mkdir(parents=True, exist_ok=True, mode=0o700)
    _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", "key.pem", cwd=d)
    os.chmod(d / "key.pem", 0o600)
    _openssl("req", "-new", "-key", "key.pem", "-subj", f"/CN={cn}", "-out", "req.csr", cwd=d)


def _sign(d: Path, ca: Path, ext: str, days: int) -> None:
    (d / "ext.cnf").write_text(ext)
    _openssl(
        "x509", "-req", "-in", "req.csr", "-CA", str(ca / "ca.pem"), "-CAkey", str(ca / "ca-key.pem"),
        "-set_serial", str(int.from_bytes(os.urandom(8), "big")), "-days", str(days), "-sha256",
        "-extfile", "ext.cnf", "-out", "cert.pem", cwd=d,
    )  # fmt: skip
    (d / "req.csr").unlink()
    (d / "ext.cnf").unlink()


def make_certs(out: Path, role_names: list[str], hosts: list[str], days: int = 365) -> list[Path]:
    """Write the CA, the router's certificate and one client certificate per role into ``out``
    (built in a temporary directory beside it, then moved in: a failure leaves no half set)."""
    san = _san(hosts)
    out = out.resolve()  # openssl runs in each certificate's directory
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".certs-", dir=out.parent))
    try:
        _openssl(
            "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
            "-keyout", "ca-key.pem", "-out", "ca.pem", "-days", str(days), "-subj", "/CN=apprentice deployment CA",
            "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign",
            cwd=tmp,
        )  # fmt: skip
        os.chmod(tmp / "ca-key.pem", 0o600)
        leaf = "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
        _key_and_csr(tmp / ROUTER, ROUTER)
        _sign(tmp / ROUTER, tmp, leaf + f"extendedKeyUsage=serverAuth\nsubjectAltName={san}\n", days)
        for role in role_names:
            _key_and_csr(tmp / role, role)
            _sign(tmp / role, tmp, leaf + "extendedKeyUsage=clientAuth\n", days)
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
        os.chmod(out, 0o700)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return sorted(p for p in out.rglob("*.pem"))


def run(args: argparse.Namespace) -> int:
    if shutil.which("openssl") is None:
        raise UsageError("openssl is not on the PATH; install it (e.g. apt-get install openssl)")
    if not 1 <= args.days <= 36500:
        raise UsageError("--days must be in 1..36500")
    names = tuple(n.strip() for n in args.robots.split(",") if n.strip())
    try:
        for n in names:
            check_chunk(n, "robot")
        role_names = list(roles(names))
    except ValueError as e:
        raise UsageError(f"--robots: {e}") from None
    if args.out.exists() and not args.out.is_dir():
        raise UsageError(f"--out {args.out}: exists and is not a directory")
    if args.out.is_dir() and any(args.out.iterdir()) and not args.force:
        raise UsageError(f"--out {args.out}: not empty; give --force to replace its certificates")
    _san(args.host)  # bad --host: exit 2 before anything is written
    written = make_certs(args.out, role_names, args.host, args.days)
    print(
        f"wrote {len(written)} PEM files to {args.out}: ca.pem, the router's and one per role "
        f"({', '.join(role_names)}); router SAN {_san(args.host)}"
    )
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    from services.cli import main as apprentice

    return apprentice(["certs", *(sys.argv[1:] if argv is None else argv)])  # one place maps errors to exits


if __name__ == "__main__":
    sys.exit(main())
