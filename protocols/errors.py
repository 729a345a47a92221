"""The one error type of the wire.

Every decoding failure - random bytes, a wrong type, a missing field, an
oversized array, an unknown schema or version - raises :class:`ProtocolError`,
which names the key it arrived on, the message type and the field.
"""

from __future__ import annotations


class ProtocolError(ValueError):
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
