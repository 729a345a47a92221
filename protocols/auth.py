"""The orchestrator's authority in band: requests signed with a secret that no command line holds.

``apprentice run`` makes a random secret per run and hands it to the sim in the environment
(``$APPRENTICE_ORCHESTRATOR_SECRET``, readable by the run's own user only; never an argument).
Each ``sim/control`` and ``sim/reset`` request it sends carries ``issued_ns`` (strictly
increasing) and ``auth`` = HMAC-SHA256(secret, the request with ``auth`` empty). The sim serves a
request only when the MAC is right and ``issued_ns`` is later than every request it served: a
header ``src`` can be copied from any message, a MAC cannot be made without the secret, and a
request copied off the wire cannot be replayed once a newer one was served. Behind the run's own
router only the orchestrator role may query these keys at all (docs/threat-model.md).
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from typing import TypeVar

import msgspec

from .messages import ControlRequest, ResetRequest

ENV_SECRET = "APPRENTICE_ORCHESTRATOR_SECRET"

Req = TypeVar("Req", ControlRequest, ResetRequest)


def new_secret() -> str:
    return secrets.token_hex(32)


def mac(secret: str, req: ControlRequest | ResetRequest) -> bytes:
    body = msgspec.msgpack.encode(msgspec.structs.replace(req, auth=b""))
    return hmac.new(secret.encode(), type(req).__name__.encode() + b"\0" + body, hashlib.sha256).digest()


class Signer:
    """The orchestrator's side: stamps and signs each request (thread-safe)."""

    def __init__(self, secret: str) -> None:
        self.secret = secret
        self._last = 0
        self._lock = threading.Lock()

    def sign(self, req: Req) -> Req:
        if not self.secret:
            return req
        with self._lock:
            self._last = max(time.time_ns(), self._last + 1)
            issued = self._last
        req = msgspec.structs.replace(req, issued_ns=issued, auth=b"")
        return msgspec.structs.replace(req, auth=mac(self.secret, req))


class Verifier:
    """The sim's side: whether a request was signed with the secret and is newer than the last served."""

    def __init__(self, secret: str) -> None:
        self.secret = secret
        self._last = 0
        self._lock = threading.Lock()

    def check(self, req: ControlRequest | ResetRequest) -> str:
        """'' when ``req`` may be served; else why not (for the log, never for the requester)."""
        if not self.secret:
            return ""
        if not req.auth or not hmac.compare_digest(req.auth, mac(self.secret, req)):
            return "not signed with the run's secret"
        with self._lock:
            if req.issued_ns <= self._last:
                return "a replay (not newer than the last request served)"
            self._last = req.issued_ns
        return ""
