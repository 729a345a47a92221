"""Strict JSON for figures: NaN and infinities become null, sets sorted lists, numpy scalars numbers."""

from __future__ import annotations

import math
from typing import Any


def finite(x: Any) -> Any:
    """``x`` with every non-finite float replaced by None (recursively), ready for ``allow_nan=False``."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite(v) for v in x]
    if isinstance(x, (set, frozenset)):
        return sorted(x)
    item = getattr(x, "item", None)  # numpy scalars
    if callable(item) and getattr(x, "shape", None) == ():
        return finite(item())
    return x
