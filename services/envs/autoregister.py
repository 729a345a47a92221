"""Registers the task's Gymnasium ids the moment ``gymnasium`` is imported, with nothing else imported first.

Gymnasium 1.x has no plugin system any more (0.x read the ``gymnasium.envs`` entry-point group; 1.0
removed it), so an installed package cannot add ids to ``gymnasium.make`` by metadata alone. What
still works with nothing imported first is a path configuration file: ``make`` writes
``apprentice-gymnasium.pth`` into the venv's site-packages with one line that calls :func:`install`
here. That puts a finder in front of ``sys.meta_path`` which waits for ``import gymnasium``, lets it
load, then registers the ids below by their entry-point strings (so neither this package's
environments nor PyBullet are imported until an environment is made). The cost at interpreter start
is this module (no third-party import); when gymnasium is not installed nothing happens.

Without the ``.pth`` (another installer), ``gymnasium.make("services.envs.debris:apprentice/Debris-v0")``
is Gymnasium's own way: it imports the module, which registers the id.
"""

from __future__ import annotations

import importlib.machinery
import sys

TYPE_CHECKING = False  # neither typing nor importlib.abc at interpreter start (~20 ms together)
if TYPE_CHECKING:
    from collections.abc import Sequence
    from importlib.abc import Loader
    from types import ModuleType

ENV_IDS: dict[str, str] = {
    "apprentice/Debris-v0": "services.envs.debris:DebrisEnv",
    "apprentice/SimDebris-v0": "services.envs.sim_env:SimDebrisEnv",
}

PTH_NAME = "apprentice-gymnasium.pth"
PTH_LINE = (
    'import sys; exec("try:\\n import services.envs.autoregister as m; m.install()\\nexcept Exception:\\n pass")\n'
)


def register_all(gym: ModuleType) -> None:
    """Register every id that is not registered yet (idempotent; the modules' own guards agree)."""
    for env_id, entry_point in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point)


class _Loader:
    def __init__(self, inner: Loader) -> None:
        self._inner = inner

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType | None:
        return self._inner.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        self._inner.exec_module(module)
        register_all(module)


class _Finder:
    def find_spec(
        self, fullname: str, path: Sequence[str] | None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        if fullname != "gymnasium":
            return None
        sys.meta_path.remove(self)  # once: the next finders find the real package
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is not None and spec.loader is not None:
            spec.loader = _Loader(spec.loader)  # type: ignore[assignment]  # a Loader by protocol, not by base class
        return spec


def install() -> None:
    """Register now if gymnasium is already imported, else when it is."""
    gym = sys.modules.get("gymnasium")
    if gym is not None:
        register_all(gym)
    elif not any(isinstance(f, _Finder) for f in sys.meta_path):
        sys.meta_path.insert(0, _Finder())


def write_pth(site_packages: str) -> str:
    """Write the ``.pth`` into ``site_packages`` (``make`` calls this after the editable install)."""
    from pathlib import Path

    path = Path(site_packages) / PTH_NAME
    path.write_text(PTH_LINE)
    return str(path)


if __name__ == "__main__":
    import sysconfig

    print(write_pth(sysconfig.get_paths()["purelib"]))
