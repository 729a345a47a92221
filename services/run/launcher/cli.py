"""``apprentice launch MANIFEST.toml [--log-dir DIR] [--hub ENDPOINT|none] [--skip-remote]`` + zenoh options.

Starts every local service of the manifest as its own process and supervises
it until SIGINT/SIGTERM (a second signal kills everything at once) or until
no service is left running. In the embedded default the launcher is the hub:
its session listens on the deploy's connect endpoint (``tcp/127.0.0.1:7447``)
and every child connects there. With a router elsewhere (a client-mode
deploy, or ``--hub none``) the launcher and its children connect as the
deploy says; a deploy with ``roles = DIR`` gives each service with a manifest
``role`` that role's deploy (``DIR/<role>.toml``: its own credentials and
certificate) and the launcher's own session ``DIR/orchestrator.toml``.
Either way a child gets one resolved deploy file,
``<log-dir>/config/<service>.toml`` (mode 600; ``--config`` for a module
service, $APPRENTICE_DEPLOY for any): the session the launcher resolved from
its deploy file and its own options (``--mode``, ``--cfg``).

Output: ``<log-dir>/<service>.log`` per service, ``launcher.log``,
``pids.json`` (the launcher's and every child's pids), and a merged console
view with each line prefixed by the service name.

Exit codes: 0 clean shutdown, 1 a required service failed (or the hub could
not be opened), 2 bad input (arguments, manifest, deploy file).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from protocols.errors import exit_status
from protocols.service import EXIT_USAGE, setup_logging
from protocols.session import ConfigError, Settings, settings_from_args
from protocols.session import add_arguments as add_session_arguments

from .manifest import ManifestError, load_manifest
from .runtime import Launcher, LaunchError, run_until_signalled


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("manifest", metavar="MANIFEST.toml", help="launch manifest (see deploy/toys.toml)")
    p.add_argument(
        "--log-dir",
        metavar="DIR",
        help="per-service logs, launcher.log and pids.json (default runs/launch/<manifest>-<time>)",
    )
    p.add_argument(
        "--hub",
        metavar="ENDPOINT",
        help="endpoint the launcher listens on and its children connect to; 'none': connect as the "
        "deploy says (default: in peer mode the deploy's first connect endpoint, else none)",
    )
    p.add_argument(
        "--skip-remote",
        action="store_true",
        help="skip services whose host is not local (their readiness tokens still count for 'after')",
    )
    p.add_argument("--quiet", "-q", action="store_true", help="no merged console view (log files only)")
    p.add_argument(
        "--role",
        default="orchestrator",
        help="with a deploy of roles = DIR: the role of the launcher's own session (DIR/ROLE.toml); a host's "
        "launcher beside apprentice run's needs only to watch tokens: operator",
    )
    add_session_arguments(p)


def hub_for(settings: Settings, choice: str | None) -> str | None:
    """The hub endpoint: ``--hub`` as given, else the first connect endpoint in peer mode."""
    if choice is not None:
        return None if choice.lower() == "none" else choice
    if settings.mode == "peer" and settings.connect:
        return settings.connect[0]
    return None


def default_log_dir(manifest: str) -> Path:
    return Path("runs") / "launch" / f"{Path(manifest).stem}-{time.strftime('%Y%m%d-%H%M%S')}"


def run(args: argparse.Namespace) -> int:
    prog = "apprentice launch"
    try:
        manifest = load_manifest(args.manifest)
        settings = settings_from_args(args)
        hub = hub_for(settings, args.hub)
        if hub is not None and settings.mode == "client":
            raise ConfigError(
                f"--hub {hub}: {settings.source} is a client deploy (it reaches a router); use --hub none"
            )
        log_dir = Path(args.log_dir) if args.log_dir else default_log_dir(args.manifest)
        launcher = Launcher(
            manifest,
            settings,
            log_dir=log_dir,
            hub=hub,
            console=None if args.quiet else sys.stdout,
            skip_remote=args.skip_remote,
            role=args.role,
        )
    except (ManifestError, ConfigError, ValueError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    try:
        log_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"{prog}: error: --log-dir {log_dir}: {e.strerror}", file=sys.stderr)
        return EXIT_USAGE
    try:
        launcher.start()
    except LaunchError as e:
        return exit_status(prog, e)
    return run_until_signalled(launcher)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.run.launcher", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    args = p.parse_args(argv)
    setup_logging("launcher", "WARNING")
    return run(args)
