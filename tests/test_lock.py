"""The lock and pyproject agree: every requirement that ``make`` installs is pinned in
``requirements.lock``, inside its range, with hashes.

``make`` installs the project's dependencies and the extras named by the Makefile's ``EXTRAS``
from the lock alone (``--no-deps``), so a dependency added to pyproject.toml but not locked would
be missing from a fresh clone's venv, and a range tightened past the lock would be violated by it.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parent.parent
_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)")


def make_extras(makefile: str) -> list[str]:
    """The extras the Makefile installs and locks (its ``EXTRAS :=`` line)."""
    m = re.search(r"^EXTRAS\s*:=\s*(.+)$", makefile, re.M)
    assert m, "Makefile has no EXTRAS := line"
    return m.group(1).split()


def lock_pins(lock: str) -> dict[str, tuple[str, int]]:
    """``{canonical name: (version, number of hashes)}`` of a ``uv pip compile --generate-hashes`` file."""
    pins: dict[str, tuple[str, int]] = {}
    current = ""
    for line in lock.splitlines():
        m = _PIN.match(line)
        if m:
            current = canonicalize_name(m.group(1))
            pins[current] = (m.group(2), 0)
        elif current and line.strip().startswith("--hash=sha256:"):
            version, n = pins[current]
            pins[current] = (version, n + 1)
    return pins


def lock_problems(pyproject: dict, lock: str, extras: list[str]) -> list[str]:
    """Every way the lock disagrees with pyproject's requirements (base and ``extras``)."""
    project = pyproject["project"]
    reqs = list(project["dependencies"])
    optional = project.get("optional-dependencies", {})
    problems = [f"extra {e!r} (Makefile EXTRAS) is not in pyproject.toml" for e in extras if e not in optional]
    for extra in extras:
        reqs += optional.get(extra, [])
    pins = lock_pins(lock)
    for text in reqs:
        req = Requirement(text)
        if req.marker is not None and not req.marker.evaluate({"python_version": "3.11", "sys_platform": "linux"}):
            continue
        name = canonicalize_name(req.name)
        if name not in pins:
            problems.append(f"{req.name}: in pyproject.toml ({text}) but not in requirements.lock; run make lock")
            continue
        version, hashes = pins[name]
        if not req.specifier.contains(version, prereleases=True):
            problems.append(f"{req.name}: the lock pins {version}, outside pyproject's {req.specifier}; run make lock")
        if hashes == 0:
            problems.append(f"{req.name}: pinned without a hash")
    problems += [f"{name}: pinned without a hash" for name, (_, n) in pins.items() if n == 0]
    return sorted(set(problems))


def _inputs() -> tuple[dict, str, list[str]]:
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    lock = (ROOT / "requirements.lock").read_text()
    extras = make_extras((ROOT / "Makefile").read_text())
    return pyproject, lock, extras


def test_lock_agrees_with_pyproject() -> None:
    pyproject, lock, extras = _inputs()
    assert {"dev", "bench", "env", "tools"} <= set(extras)
    assert lock_problems(pyproject, lock, extras) == []


def test_lock_pins_the_whole_tree_with_hashes() -> None:
    _, lock, _ = _inputs()
    pins = lock_pins(lock)
    # the transitive tree, not only the direct requirements: numpy's and matplotlib's own dependencies
    for transitive in ("contourpy", "kiwisolver", "pyparsing", "pluggy", "iniconfig"):
        assert transitive in pins, transitive
    # the build backend and the installer are locked too (make installs without build isolation)
    assert {"setuptools", "wheel", "uv"} <= set(pins)
    assert all(n >= 1 for _, n in pins.values())


def test_a_missing_or_out_of_range_pin_is_found() -> None:
    pyproject, lock, extras = _inputs()
    # drop numpy's block: the check names it
    without = re.sub(r"(?ms)^numpy==.*?(?=^\S)", "", lock)
    assert any(p.startswith("numpy: in pyproject.toml") for p in lock_problems(pyproject, without, extras))
    # a range tightened past the pinned version
    tightened = dict(pyproject, project=dict(pyproject["project"]))
    tightened["project"]["dependencies"] = [
        "pybullet>=99" if d.startswith("pybullet") else d for d in pyproject["project"]["dependencies"]
    ]
    assert any("outside pyproject's >=99" in p for p in lock_problems(tightened, lock, extras))
    # an extra the Makefile installs but pyproject lacks
    assert any("'nosuch'" in p for p in lock_problems(pyproject, lock, [*extras, "nosuch"]))
    # a pin whose hashes were stripped
    stripped = re.sub(r"(?ms)(^msgspec==\S+) \\\n(\s+--hash=\S+( \\)?\n)+", r"\1\n", lock)
    assert "msgspec: pinned without a hash" in lock_problems(pyproject, stripped, extras)
