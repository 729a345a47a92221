"""The error tree, and the one place that turns an error into a command's exit status.

Every error apprentice raises on purpose derives from :class:`ApprenticeError`. Below it,
:class:`UsageError` is bad input - an argument, a file, a config, a payload - that the user can
fix (exit 2), and :class:`Failure` is something that went wrong at run time (exit 1). Each
command and each service reports an error through :func:`exit_status`: one line, no traceback,
the error's own exit code.

Every decoding failure on the wire - random bytes, a wrong type, a missing field, an oversized
array, an unknown schema or version - raises :class:`ProtocolError`, which names the key it
arrived on, the message type and the field.
"""

from __future__ import annotations

import re
import sys
import typing

import msgspec

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2


class ApprenticeError(Exception):
    """The root of every error apprentice raises on purpose; ``exit_code`` is a command's status."""

    exit_code = EXIT_FAILED


class UsageError(ApprenticeError):
    """Bad input from the user (argument, file, config): one line, exit code 2."""

    exit_code = EXIT_USAGE


class Failure(ApprenticeError):
    """Something failed while running (a query unanswered, a service gone): exit code 1."""

    exit_code = EXIT_FAILED


def exit_status(prog: str, e: BaseException) -> int:
    """Print ``e`` as one line for ``prog`` and return the exit status it stands for.

    An :class:`ApprenticeError` says ``error`` (usage) or ``failed`` (failure) and its own text;
    anything else is a bug or an unexpected failure and also names its type.
    """
    if isinstance(e, UsageError):
        print(f"{prog}: error: {e}", file=sys.stderr)
    elif isinstance(e, ApprenticeError):
        print(f"{prog}: failed: {e}", file=sys.stderr)
    else:
        print(f"{prog}: failed: {type(e).__name__}: {e}", file=sys.stderr)
    return e.exit_code if isinstance(e, ApprenticeError) else EXIT_FAILED


class ProtocolError(UsageError, ValueError):
    """A payload that does not decode to a valid message.

    ``key`` is the Zenoh key it arrived on ("" when unknown), ``schema`` the
    message type it claimed or was expected to be, ``field`` the offending
    field ("" for the whole payload) and ``reason`` what is wrong with it.
    """

    def __init__(self, reason: str, *, key: str = "", schema: str = "", field: str = "") -> None:
        self.key = key
        self.schema = schema
        self.field = field
        self.reason = reason
        super().__init__(self._format())

    def _format(self) -> str:
        where = self.key or "<no key>"
        what = self.schema or "<unknown type>"
        if self.field:
            what = f"{what}.{self.field}"
        return f"{where}: {what}: {self.reason}"

    def with_key(self, key: str) -> ProtocolError:
        """The same error, attributed to ``key``."""
        return ProtocolError(self.reason, key=key, schema=self.schema, field=self.field)

    @property
    def category(self) -> str:
        """A short, stable label for counting: schema.field: first words of the reason."""
        head = self.reason.split(":", 1)[0]
        return f"{self.schema or '?'}.{self.field or '*'}: {head}"


def field_error(e: msgspec.ValidationError, cls: type) -> tuple[str, str]:
    """msgspec's error decoding ``cls`` as (path, reason): the path dotted from the top
    (``zenoh.mode``, ``args[1]``; "" for the whole value), the reason in lower case, with the
    choices named where a Literal refused a value and "unknown field" for a field ``cls`` lacks.
    Config files (deploys, manifests) report their bad field with it."""
    text = str(e)
    unknown = re.match(r"Object contains unknown field `(.+)`( - at `\$(.*)`)?", text)
    if unknown:
        return f"{(unknown.group(3) or '').lstrip('.')}.{unknown.group(1)}".lstrip("."), "unknown field"
    reason, _, path = text.partition(" - at `$")
    path = path.rstrip("`").lstrip(".")
    hints = typing.get_type_hints(cls) if not path.startswith("[") else {}
    choices = typing.get_args(hints.get(path.split("[")[0].split(".")[0]))
    if reason.startswith("Invalid enum value") and choices and "." not in path:
        reason = f"expected one of {', '.join(map(repr, choices))}, got {reason.removeprefix('Invalid enum value ')}"
    return path, reason[:1].lower() + reason[1:]
