"""What every benchmark prints besides its figures: the machine and the versions."""

from __future__ import annotations

import json
import os
import platform
import sys
from importlib import metadata
from typing import Any

from services.tools.jsonout import finite

PACKAGES = ("eclipse-zenoh", "pybullet", "ompl", "mcap", "msgpack", "numpy", "scipy", "irl-maxent")


def machine() -> dict[str, Any]:
    mem_gib = 0.0
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    mem_gib = int(line.split()[1]) / 1024 / 1024
    except OSError:
        pass
    return {
        "cpus": os.cpu_count(),
        "mem_gib": round(mem_gib, 1),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "processor": platform.machine(),
    }


def versions() -> dict[str, str]:
    out = {}
    for p in PACKAGES:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = "not installed"
    try:
        out["apprentice"] = metadata.version("apprentice")
    except metadata.PackageNotFoundError:
        out["apprentice"] = "dev"
    return out


def emit(figures: dict[str, Any], *, as_json: bool, title: str) -> None:
    """Print figures as one JSON object (with machine and versions) or as a table."""
    if as_json:
        out = finite({**figures, "machine": machine(), "versions": versions()})
        print(json.dumps(out, sort_keys=True, allow_nan=False))
        return
    print(title)
    width = max(len(k) for k in figures) if figures else 0
    for k, v in figures.items():
        if isinstance(v, float):
            v = f"{v:.4g}"
        print(f"  {k:<{width}}  {v}")
