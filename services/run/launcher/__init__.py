"""The launcher: run a manifest's services as supervised OS processes.

``apprentice launch MANIFEST.toml`` (see :mod:`services.run.launcher.cli`) or, as
a library::

    from services.run.launcher import Launcher, load_manifest, manifest_from_dict

    with Launcher(load_manifest("deploy/toys.toml"), settings, log_dir="logs", hub=endpoint) as la:
        la.wait_ready(timeout=60)
        ...

:mod:`.manifest` parses and validates manifests; :mod:`.runtime` supervises.
"""

from .manifest import LOCAL_HOSTS, Manifest, ManifestError, ServiceSpec, load_manifest, manifest_from_dict
from .runtime import (
    PIDS_FILE,
    Incident,
    Launcher,
    LaunchError,
    LaunchFailed,
    ServiceStatus,
    run_until_signalled,
)

__all__ = [
    "LOCAL_HOSTS",
    "PIDS_FILE",
    "Incident",
    "LaunchError",
    "LaunchFailed",
    "Launcher",
    "Manifest",
    "ManifestError",
    "ServiceSpec",
    "ServiceStatus",
    "load_manifest",
    "manifest_from_dict",
    "run_until_signalled",
]
