"""Output files of a run, written whole or not at all, and a failure that names the path.

``write_atomic`` writes a temp file beside the target, flushes it to disk and renames it over the
target, so a reader (or a crash, or a full disk) never sees half a ``metrics.json``: the old file or
the new one. Any OSError (ENOSPC, EACCES, EROFS) becomes one :class:`~protocols.errors.Failure` line
naming the path and the reason, instead of a bare ``OSError`` without a path.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

from protocols.errors import Failure


class OutputError(Failure):
    """An output file could not be written (exit 1): the path and the OS's reason."""


def describe(path: Path, e: OSError) -> str:
    return f"{path}: could not write: {e.strerror or e}" + (" (the disk is full)" if e.errno == 28 else "")


@contextlib.contextmanager
def _atomic(path: Path) -> Iterator[Path]:
    """A temp path beside ``path``; renamed over it when the block ends, removed when it fails."""
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.fchmod(fd, 0o644)  # as open() would make it (mkstemp's own 0600 is for secrets, not outputs)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        raise OutputError(describe(path, e)) from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def write_atomic(path: Path, text: str) -> None:
    """``path`` holds ``text`` whole, or keeps what it held (OutputError names it)."""
    try:
        with _atomic(path) as tmp:
            tmp.write_text(text)
    except OSError as e:  # mkstemp itself (a full or read-only directory)
        raise OutputError(describe(path, e)) from None


def save_atomic(path: Path, save: Callable[[Path], None]) -> None:
    """``save(tmp)`` writes the file (a figure's ``savefig``), then it is renamed to ``path``."""
    try:
        with _atomic(path) as tmp:
            save(tmp)
    except OSError as e:
        raise OutputError(describe(path, e)) from None
