"""The run's errors and exit statuses (one root: :class:`protocols.errors.Failure`)."""

from __future__ import annotations

import signal

from protocols.errors import Failure


class ExperimentError(Failure, RuntimeError):
    """The run cannot go on (a service failed, a query got no answer); the message says which."""


EXIT_FOREIGN = 3
"""``apprentice run``'s status when every trial ran but the sim refused foreign commands or control requests."""
EXIT_INTERRUPTED = 128 + signal.SIGINT
"""``apprentice run``'s status after a Ctrl-C (SIGINT): 128 + the signal's number, as a shell says
(143 after a SIGTERM)."""


class RunAborted(ExperimentError):
    """The run ended before its trials did: a required service failed, or a Ctrl-C.

    ``failed_service`` names the service (None for a Ctrl-C), ``trial`` the trial it cut short
    (None between trials); metrics.json says both (``failed_service``, ``interrupted``)."""

    def __init__(self, message: str, *, failed_service: str | None = None, signum: int = 0) -> None:
        super().__init__(message)
        self.failed_service = failed_service
        self.signalled = bool(signum)
        self.trial: int | None = None
        self.exit_code = 128 + signum if signum else Failure.exit_code
