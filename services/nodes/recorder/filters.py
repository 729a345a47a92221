"""Which keys a recording or a replay takes: zenoh key expressions to include and exclude."""

from __future__ import annotations

from collections.abc import Sequence

import zenoh

from protocols.service import UsageError


def parse_exprs(exprs: Sequence[str], option: str) -> list[zenoh.KeyExpr]:
    """Key expressions from the command line; a bad one is a UsageError naming the option."""
    out = []
    for e in exprs:
        try:
            out.append(zenoh.KeyExpr(e))
        except Exception as err:
            raise UsageError(f"{option} {e!r}: not a valid zenoh key expression ({err})") from None
    return out


class KeyFilter:
    """A key passes if it intersects an ``include`` expression (or there are none) and no ``exclude``.

    Results are cached per key: recordings have few distinct keys and the
    recorder asks once per message.
    """

    def __init__(self, include: Sequence[str] = (), exclude: Sequence[str] = ()) -> None:
        self.include = list(include)
        self.exclude = list(exclude)
        self._inc = parse_exprs(include, "--keys")
        self._exc = parse_exprs(exclude, "--exclude")
        self._cache: dict[str, bool] = {}

    def __call__(self, key: str) -> bool:
        ok = self._cache.get(key)
        if ok is None:
            ok = self._decide(key)
            self._cache[key] = ok
        return ok

    def _decide(self, key: str) -> bool:
        try:
            k = zenoh.KeyExpr(key)
        except Exception:
            return False
        if self._inc and not any(e.intersects(k) for e in self._inc):
            return False
        return not any(e.intersects(k) for e in self._exc)

    def first_include(self, key: str) -> int:
        """Index of the first include expression that ``key`` intersects (-1: none).

        The recorder declares one subscriber per include expression; a sample
        that several of them match is kept only by the first, so overlapping
        ``--keys`` never record a message twice.
        """
        k = zenoh.KeyExpr(key)
        for i, e in enumerate(self._inc):
            if e.intersects(k):
                return i
        return -1
