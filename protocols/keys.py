"""Key expressions of DESIGN.md's key table, built in one place.

Every service builds its keys from a :class:`Keys` for its namespace; no
service writes a key as a string literal.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

DEFAULT_NS = "apprentice"
_CHUNK = re.compile(r"^[A-Za-z0-9_\-.]+$")


def check_chunk(value: str, what: str) -> str:
    """A single key chunk: letters, digits, ``_ - .``; no wildcards or slashes."""
    if not value or not _CHUNK.match(value):
        raise ValueError(f"{what} {value!r} is not a valid key chunk (letters, digits, '_', '-', '.')")
    return value


def check_namespace(ns: str) -> str:
    """A namespace is one or more chunks joined by '/'."""
    if not ns:
        raise ValueError("namespace must not be empty")
    for part in ns.split("/"):
        check_chunk(part, "namespace part")
    return ns


@dataclass(frozen=True, slots=True)
class Keys:
    """Key builders under namespace ``ns`` (default ``apprentice``)."""

    ns: str = DEFAULT_NS

    def __post_init__(self) -> None:
        check_namespace(self.ns)

    # ---- everything
    @property
    def all(self) -> str:
        return f"{self.ns}/**"

    # ---- sim_host
    @property
    def clock(self) -> str:
        return f"{self.ns}/sim/clock"

    @property
    def world(self) -> str:
        return f"{self.ns}/sim/world"

    @property
    def events(self) -> str:
        return f"{self.ns}/sim/events"

    @property
    def info(self) -> str:
        """Queryable: static map, grid and robot descriptions (URDF)."""
        return f"{self.ns}/sim/info"

    @property
    def reset(self) -> str:
        """Queryable: reset the world with a seed."""
        return f"{self.ns}/sim/reset"

    @property
    def control(self) -> str:
        """Queryable: start / pause / stop the lockstep clock."""
        return f"{self.ns}/sim/control"

    def sandbox(self, worker: str) -> str:
        """Queryable of one sandbox worker (episodes in PyBullet)."""
        return f"{self.ns}/sim/sandbox/{check_chunk(worker, 'worker')}"

    @property
    def sandbox_all(self) -> str:
        return f"{self.ns}/sim/sandbox/*"

    # ---- robots
    def robot_state(self, name: str) -> str:
        return f"{self.ns}/robots/{check_chunk(name, 'robot')}/state"

    def robot_cmd(self, name: str) -> str:
        return f"{self.ns}/robots/{check_chunk(name, 'robot')}/cmd"

    def robot_skill(self, name: str) -> str:
        return f"{self.ns}/robots/{check_chunk(name, 'robot')}/skill"

    @property
    def robot_cmd_all(self) -> str:
        return f"{self.ns}/robots/*/cmd"

    @property
    def robot_state_all(self) -> str:
        return f"{self.ns}/robots/*/state"

    # ---- observer
    def mdp_state(self, target: str) -> str:
        return f"{self.ns}/observer/{check_chunk(target, 'target')}/mdp_state"

    def trajectory(self, target: str) -> str:
        return f"{self.ns}/observer/{check_chunk(target, 'target')}/trajectory"

    # ---- planner
    @property
    def planner_reward(self) -> str:
        return f"{self.ns}/planner/reward"

    @property
    def planner_counts(self) -> str:
        return f"{self.ns}/planner/counts"

    @property
    def planner_policy(self) -> str:
        return f"{self.ns}/planner/policy"

    @property
    def planner_request(self) -> str:
        """Queryable: run IRL / sampling / best response on request."""
        return f"{self.ns}/planner/request"

    @property
    def planner_all(self) -> str:
        return f"{self.ns}/planner/**"

    # ---- orchestrator
    @property
    def run_phase(self) -> str:
        return f"{self.ns}/run/phase"

    @property
    def run_result(self) -> str:
        return f"{self.ns}/run/result"

    @property
    def run_all(self) -> str:
        return f"{self.ns}/run/**"

    # ---- liveliness tokens
    def alive_service(self, name: str) -> str:
        """Declared by every service once it is ready (launcher readiness)."""
        return f"{self.ns}/alive/service/{check_chunk(name, 'service')}"

    @property
    def alive_service_all(self) -> str:
        return f"{self.ns}/alive/service/*"

    def alive_controller(self, robot: str) -> str:
        """Declared by a robot controller that takes part in lockstep."""
        return f"{self.ns}/alive/controller/{check_chunk(robot, 'robot')}"

    @property
    def alive_controller_all(self) -> str:
        return f"{self.ns}/alive/controller/*"

    def alive_sandbox(self, worker: str) -> str:
        return f"{self.ns}/alive/sandbox/{check_chunk(worker, 'worker')}"

    @property
    def alive_sandbox_all(self) -> str:
        return f"{self.ns}/alive/sandbox/*"

    # ---- test / benchmark traffic
    def toy(self, name: str) -> str:
        return f"{self.ns}/toy/{check_chunk(name, 'toy')}"

    def bench(self, name: str) -> str:
        return f"{self.ns}/bench/{check_chunk(name, 'bench')}"

    # ---- parsing
    def robot_of(self, key: str) -> str | None:
        """The robot name in ``<ns>/robots/<name>/...``, else None."""
        prefix = f"{self.ns}/robots/"
        if not key.startswith(prefix):
            return None
        rest = key[len(prefix) :]
        return rest.split("/", 1)[0] or None

    def last_chunk(self, key: str) -> str:
        return key.rsplit("/", 1)[-1]
