"""Which session commands which robot: a robot is bound to its controller's session, and to no other.

Zenoh hands a subscriber no sender identity, and a liveliness token says only its key; a session
is named by the ``src`` its Node stamps into every header. So the sim asks who declared a
controller token: each Node answers ``<ns>/nodes/<name>`` with a :class:`NodeInfo` that lists its
tokens. The rules (docs/threat-model.md):

* A claim counts only when it arrives on the claimed robot's own key, ``nodes/<robot>`` or
  ``nodes/controller_<robot>``, and names that key's name: the key table gives those keys to the
  robot's role alone (protocols.keys.service_names), so behind the run's router no other
  credential can answer there. A NodeInfo that lists a robot's token on any other key is a
  *foreign claim*: counted, logged once per source and key, never believed.
* One claimant (one src) binds the robot. No claimant leaves it unbound: its commands are
  refused (there is no first-commander fallback), and the check goes on.
* Two claimants (two srcs) are a *conflict*: the run cannot know which is the controller, so it
  never picks one; ``on_conflict(robot, srcs)`` is called once (sim_host ends the run naming both).
* The check runs whenever a token arrives (a controller's, or any ready service's) and then on a
  poll, every ``poll_unbound`` wall s while a live robot is unbound and every ``poll_bound`` s
  once all are: zenoh delivers a liveliness PUT only for the first declaration of a key, so a
  real controller that starts after a squatter declared its token triggers no PUT of its own;
  the poll finds it, so a late controller is never locked out.

Commands of the eventual controller that arrived before the bind (refused: it was not bound yet)
are not foreign: :meth:`Binder.bind_credit` says how many to take off the foreign count.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from protocols.keys import Keys
from protocols.messages import NodeInfo
from protocols.node import Node

log = logging.getLogger("apprentice.sim_host.binding")


def claim_names(robot: str) -> tuple[str, ...]:
    """The service names whose ``nodes/<name>`` key may claim ``robot``'s controller token."""
    return (robot, f"controller_{robot}")


@dataclass(frozen=True, slots=True)
class Claim:
    """A NodeInfo that lists a robot's controller token, and the key it arrived on."""

    robot: str
    src: str
    key: str
    name: str


def sort_claims(
    keys: Keys, robots: Iterable[str], answers: Iterable[tuple[str, NodeInfo]]
) -> tuple[dict[str, set[str]], list[Claim]]:
    """Per robot, the srcs of its valid claims; and the foreign claims (a pure function of the
    answers: (reply key, NodeInfo) pairs)."""
    valid: dict[str, set[str]] = {r: set() for r in robots}
    foreign: list[Claim] = []
    for key, info in answers:
        for robot in valid:
            if keys.alive_controller(robot) not in info.tokens:
                continue
            claim = Claim(robot, info.src, key, info.name)
            own = {keys.node_info(n) for n in claim_names(robot)}
            if key in own and keys.node_info(info.name) == key and info.src:
                valid[robot].add(info.src)
            else:
                foreign.append(claim)
    return valid, foreign


class Binder:
    """The robot -> controller src table and the thread that keeps it (module docstring)."""

    def __init__(
        self,
        node: Node,
        robots: tuple[str, ...],
        *,
        on_conflict: Callable[[str, tuple[str, ...]], None],
        on_bound: Callable[[str, str], None] | None = None,
        poll_unbound: float = 0.25,
        poll_bound: float = 5.0,
        query_timeout: float = 1.0,
    ) -> None:
        self.node = node
        self.keys = node.keys
        self.robots = robots
        self.on_conflict = on_conflict
        self.on_bound = on_bound
        self.poll_unbound = poll_unbound
        self.poll_bound = poll_bound
        self.query_timeout = query_timeout
        self._lock = threading.Lock()
        self._owner: dict[str, str] = {}
        self._live: set[str] = set()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.foreign_claims: Counter[str] = Counter()
        """Per robot, NodeInfo answers that listed its token on a key not its own (module docstring)."""
        self._claims_seen: set[tuple[str, str]] = set()
        self.conflicts: dict[str, tuple[str, ...]] = {}
        self._refused_before: Counter[tuple[str, str]] = Counter()
        """(robot, src) -> commands refused while the robot was not bound to src."""

    # ---- the table

    def owner(self, robot: str) -> str | None:
        with self._lock:
            return self._owner.get(robot)

    def refused(self, robot: str, src: str) -> None:
        """A command of ``robot`` from ``src`` was refused (it may yet be the controller's)."""
        with self._lock:
            self._refused_before[(robot, src)] += 1

    def bind_credit(self, robot: str) -> int:
        """Commands its bound controller sent before the bind (refused, counted as foreign): not foreign
        after all. Returned once per bind."""
        with self._lock:
            src = self._owner.get(robot)
            return self._refused_before.pop((robot, src), 0) if src else 0

    def token(self, robot: str, alive: bool) -> None:
        """``alive/controller/<robot>`` appeared or went; either way the binding is checked again."""
        with self._lock:
            if alive:
                self._live.add(robot)
            else:
                self._live.discard(robot)
                self._owner.pop(robot, None)
        self.trigger()

    def trigger(self) -> None:
        """Check now (a token arrived)."""
        self._wake.set()

    # ---- the thread

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="binder", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                unbound = any(r not in self._owner and r not in self.conflicts for r in self._live)
            self._wake.wait(self.poll_unbound if unbound else self.poll_bound)
            self._wake.clear()
            if self._stop.wait(0.05):  # at most ~20 checks a wall s, however often a token or command wakes it
                return
            with self._lock:
                live = set(self._live)
            if not live:
                continue
            try:
                self.check(live)
            except Exception as e:  # the session is closing, or a query failed: next round
                log.debug("binding check failed: %s", e)

    def answers(self) -> list[tuple[str, NodeInfo]]:
        """(reply key, NodeInfo) of every ``nodes/*`` queryable and of each ready service's own key."""
        t = self.query_timeout
        # behind a router with the generated ACL the wildcard query reaches no one: each ready
        # service by its own key too, and each robot's own claim keys
        names = set(self.node.service_names(timeout=t))
        for r in self.robots:
            names.update(claim_names(r))
        keys = [self.keys.node_info_all]
        for name in sorted(names):
            try:
                keys.append(self.keys.node_info(name))
            except ValueError:
                continue
        out = self.node.query_keyed(keys, NodeInfo, timeout=t)
        return list({(k, i.src): (k, i) for k, i in out}.values())

    def check(self, live: set[str]) -> None:
        """Ask who claims each live robot's token and bind, leave unbound, or call a conflict."""
        valid, foreign = sort_claims(self.keys, [r for r in self.robots if r in live], self.answers())
        for c in foreign:
            with self._lock:
                first = (c.src, c.key) not in self._claims_seen
                if first:
                    self._claims_seen.add((c.src, c.key))
                    self.foreign_claims[c.robot] += 1
            if first:
                log.warning(
                    "foreign claim: session %s lists %s in its NodeInfo on %s (name %r), not on the robot's own "
                    "key: not believed; counted, logged once per source and key",
                    c.src,
                    self.keys.alive_controller(c.robot),
                    c.key,
                    c.name,
                )
        for robot, srcs in valid.items():
            if robot in self.conflicts:
                continue
            if len(srcs) > 1:
                both = tuple(sorted(srcs))
                with self._lock:
                    self.conflicts[robot] = both
                    self._owner.pop(robot, None)
                log.error(
                    "conflict: %d sessions claim the controller of %s on its own key (%s); neither is bound",
                    len(both),
                    robot,
                    ", ".join(both),
                )
                self.on_conflict(robot, both)
                continue
            if not srcs:
                continue
            (src,) = srcs
            with self._lock:
                if robot not in self._live:
                    continue
                before = self._owner.get(robot)
                self._owner[robot] = src
            if before != src:
                if self.on_bound is not None:
                    self.on_bound(robot, src)
                log.info(
                    "controller of %s: session %s (its NodeInfo on %s names the token)",
                    robot,
                    src,
                    " or ".join(self.keys.node_info(n) for n in claim_names(robot)),
                )

    def wait_bound(self, robot: str, timeout: float) -> bool:
        """Until ``robot`` is bound (tests)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.owner(robot):
                return True
            time.sleep(0.05)
        return False
