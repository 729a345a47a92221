"""Which session a consumer takes a key from: the owner's, named by its NodeInfo on its own key.

Zenoh hands a subscriber no sender identity; a message names its session only by the header
``src`` its Node stamps. A consumer that must not be fooled (the orchestrator's sim/events,
sim/world and skills; the planner's trajectories; the observer's run/phase) asks who the owner
is the way sim_host.binding asks who holds a controller token: each Node answers
``<ns>/nodes/<name>`` with a NodeInfo naming its src, and a claim counts only when it arrives on
one of the owner's own names (the key table gives ``nodes/<name>`` to that name's role alone,
so behind the run's router no other credential can answer there).

:class:`Sources` keeps, per owner label (``"sim"``, ``"expert"``, ...), the one src that claims
it. ``accept(label, key, src)`` says whether a message may be used; anything refused is counted
per (key, src) and logged once per key, source and reason (``refused``, ``summary()``). An owner
that two sessions claim is a :class:`SourceConflict` (``resolve`` raises it, naming both). An
owner not resolved yet accepts nothing but is re-resolved at most once a wall second while its
messages arrive, so a late service is never locked out; a message from another session than the
owner's has it re-resolved too (at most once a wall second), so that a restarted service, whose new
session its own NodeInfo keys name, is taken from its first message on.

With ``--insecure`` any src can be copied from a header; this stops a rogue with its own session,
the router stops the rest (docs/threat-model.md).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

from .codec import Header
from .errors import Failure
from .keys import SERVICE_NAMES
from .messages import NodeInfo
from .node import Node

log = logging.getLogger("apprentice.sources")


MAX_KEPT = 1024
"""Distinct (key, src) pairs counted one by one (and logged once each); the rest count as :data:`OTHERS`."""
OTHERS = "(other sources)"


class SourceConflict(Failure, RuntimeError):
    """Two sessions claim one owner on its own NodeInfo keys; the message names both."""


class Sources:
    """Per owner label, the src whose messages a consumer takes (module docstring)."""

    def __init__(
        self,
        node: Node,
        owners: Mapping[str, tuple[str, ...]],
        *,
        query_timeout: float = 1.0,
        retry_s: float = 1.0,
        sync: bool = False,
    ) -> None:
        self.node = node
        self.owners = dict(owners)
        """label -> the service names whose ``nodes/<name>`` may name its session."""
        self.query_timeout = query_timeout
        self.retry_s = retry_s
        self.sync = sync
        """Resolve an unknown owner in the caller's thread before refusing its message (rare inputs, e.g.
        a planner's trajectories: the first must not be lost); else in the background."""
        self._lock = threading.Lock()
        self._src: dict[str, str] = {}
        self._last_try: dict[str, float] = {}
        self.refused: Counter[tuple[str, str]] = Counter()
        """(key, src) -> messages refused: not from the owner's session."""
        self._logged: set[tuple[str, str, str]] = set()
        self._seq: dict[tuple[str, str], int] = {}
        """(key, owner's src) -> the sequence number of the last message taken."""
        self._resolving = False
        report_refusals(node, self.summary)

    def src(self, label: str) -> str | None:
        with self._lock:
            return self._src.get(label)

    def resolve(self, labels: tuple[str, ...] | None = None) -> dict[str, str]:
        """Ask ``nodes/<name>`` of each owner's names; returns label -> src of those found. Raises
        :class:`SourceConflict` when two sessions claim one owner."""
        labels = tuple(self.owners) if labels is None else labels
        keys = self.node.keys
        wanted = {keys.node_info(n): lab for lab in labels for n in self.owners[lab]}
        answers = self.node.query_keyed(sorted(wanted), NodeInfo, timeout=self.query_timeout)
        found: dict[str, set[str]] = {lab: set() for lab in labels}
        for key, info in answers:
            lab = wanted.get(key)
            if lab is not None and info.src and keys.node_info(info.name) == key:
                found[lab].add(info.src)
        out: dict[str, str] = {}
        for lab, srcs in found.items():
            if len(srcs) > 1:
                both = " and ".join(sorted(srcs))
                raise SourceConflict(f"sessions {both} both claim to be {lab!r} on its own NodeInfo keys")
            if srcs:
                out[lab] = srcs.pop()
        now = time.monotonic()
        with self._lock:
            self._src.update(out)
            for lab in labels:
                self._last_try[lab] = now
            # the owner's own messages refused before it was known were not foreign
            for k in [k for k in self.refused if k[1] in out.values()]:
                del self.refused[k]
        return out

    def accept(self, label: str, key: str, src: str, seq: int | None = None) -> bool:
        """Whether a message on ``key`` from ``src`` is the owner ``label``'s; counts and logs it if not.

        A message from another src than the known owner's makes the owner be asked again, in this
        thread, at most once per ``retry_s``: a restarted service (docs/resilience.md) is a new session
        that its own NodeInfo keys name, and its first message must not be lost.

        ``seq``, the header's sequence number: the owner's one publisher of ``key`` numbers its
        messages 0, 1, 2, ... and zenoh delivers them in order, so a message under the owner's src
        whose number is not past the last one taken was written by another session that copied the
        src (what ``--insecure`` cannot stop). It is refused and counted as ``"<src> (copied)"``; a
        copy numbered ahead is taken, and the owner's own next message then shows it."""
        with self._lock:
            owner = self._src.get(label)
            due = time.monotonic() - self._last_try.get(label, 0.0) >= self.retry_s
        if due and ((self.sync and owner is None) or (owner is not None and owner != src)):
            self._retry(label)
        with self._lock:
            owner = self._src.get(label)
            retry = owner is None and time.monotonic() - self._last_try.get(label, 0.0) >= self.retry_s
            copied = False
            if owner == src:
                if seq is None:
                    return True
                last = self._seq.get((key, src))
                if last is None or seq > last:
                    self._seq[(key, src)] = seq
                    return True
                copied, src = True, f"{src} (copied)"
            if retry and not self._resolving:
                self._resolving = True
                self._last_try[label] = time.monotonic()
                threading.Thread(target=self._retry, args=(label,), daemon=True).start()
            if (key, src) not in self.refused and len(self.refused) >= MAX_KEPT:
                src = OTHERS  # a src is header text: a rogue may make one up per message
            self.refused[(key, src)] += 1
            reason = (
                "owner not known yet"
                if owner is None
                else "its sequence went back: another session copied the owner's src"
                if copied
                else "not the owner's session"
            )
            first = (key, src, reason) not in self._logged and src != OTHERS
            if first:
                self._logged.add((key, src, reason))
        if first and owner is not None:
            log.warning(
                "refused %s from %s (%s: %r is session %s); counted, logged once per key, source and reason",
                key,
                src,
                reason,
                label,
                owner,
            )
        return False

    def _retry(self, label: str) -> None:
        try:
            self.resolve((label,))
        except SourceConflict as e:
            log.error("%s", e)
        except Exception as e:  # the session is closing
            log.debug("resolving %s failed: %s", label, e)
        finally:
            with self._lock:
                self._resolving = False

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.refused.values())

    def summary(self) -> dict[str, int]:
        """Refused messages per key (for metrics.json)."""
        out: Counter[str] = Counter()
        with self._lock:
            for (key, _src), n in self.refused.items():
                out[key] += n
        return dict(out)


ROUTER = "router"
"""The service name of the run's router (``apprentice router --name``): its ``refused`` is what its ACL
denied, per ``'<subject> <message> (<flow>) <key>'`` (services.nodes.router)."""
SIM = "sim"
"""The owner label of what the simulator publishes: ``sim/clock``, ``sim/world``, ``sim/events``,
``robots/*/state``."""
SIM_OWNERS: dict[str, tuple[str, ...]] = {SIM: SERVICE_NAMES["sim"]}
"""``Sources`` owners of a consumer of the sim's keys: its session names itself on ``nodes/sim``."""

M = TypeVar("M")


def report_refusals(node: Any, summary: Callable[[], Mapping[str, int]]) -> None:
    """Have ``node``'s NodeInfo report ``summary()`` (refused messages per key) in ``refused``, which the
    run collects at its end (:func:`refused_by_services`) for metrics.json."""
    hooks = getattr(node, "refusals", None)
    if hooks is not None:
        hooks.append(summary)


def from_owner(
    sources: Sources, label: str, callback: Callable[[str, Header, M], None]
) -> Callable[[str, Header, M], None]:
    """``callback`` behind :meth:`Sources.accept`: a message not from ``label``'s session is counted
    (and reported in the node's NodeInfo) and never reaches it, and so is one under the owner's
    src whose sequence number goes back (a copied src, :meth:`Sources.accept`). A controller and the
    observer take the clock, their robot's state and ``sim/world`` this way, only from the sim's session."""

    def checked(key: str, h: Header, msg: M) -> None:
        if sources.accept(label, key, h.src, h.seq):
            callback(key, h, msg)

    return checked


def refused_by_services(node: Any, only: set[str] | None = None, *, timeout: float = 2.0) -> dict[str, dict[str, int]]:
    """What each ready service of ``node``'s namespace (of those named ``only``, when given) reports
    it refused so far (``NodeInfo.refused``: per key, not from the owner's session; the run's router:
    what its ACL denied), by service name; services that refused nothing are left out."""
    out: dict[str, dict[str, int]] = {}
    try:
        names = node.service_names(timeout=timeout) - {node.name}  # its own refusals it counts itself
        if only is not None:
            names &= only
        if not names:
            return out
        infos = node.node_infos(set(names), timeout=timeout)
        missing = sorted(names - {i.name for i in infos})
        if missing:
            log.warning("%s did not say what they refused within %g s", ", ".join(missing), timeout)
        for info in infos:
            refused = {k: n for k, n in info.refused.items() if n}
            if refused:
                out[info.name] = refused
    except Exception as e:  # the session is closing: what was gathered
        log.warning("asking the services what they refused failed: %s", e)
    return out


def router_denials(node: Any, *, timeout: float = 3.0) -> dict[str, int]:
    """What the router of ``node``'s session has denied so far (its NodeInfo's ``refused``), asked on
    ``nodes/router`` until it answers (a session just opened may not reach it at once); {} for a
    peer's session (no router) or a router that does not answer within ``timeout``."""
    if getattr(getattr(node, "settings", None), "mode", "peer") != "client":
        return {}
    try:
        for info in node.node_infos({ROUTER}, timeout=timeout):
            return dict(info.refused)
    except Exception as e:
        log.warning("asking the router what it denied failed: %s", e)
    return {}
