"""Shared set-ups of the team tests (and of the ACL tests they copied).

* :class:`TeamWatch`, :func:`reset_team`, :func:`start_clock`, :func:`log_tails`: a team's episode
  over real Zenoh - every robot's skills and the sim's events collected, the team reset at its
  lanes' start rows, the lockstep started, the processes' logs for a failed assertion
  (tests/test_team_world.py, tests/test_team_run.py);
* :func:`acl_router`, :func:`role_clients`, :class:`Inbox`: a router on generated credentials and
  an ACL (the router's own for a namespace, or a team's section in its TOML), client sessions per
  role, raw samples of a subscription (tests/test_acl.py, tests/test_team_acl.py).
"""

from __future__ import annotations

import subprocess
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import zenoh

from protocols import acl
from protocols.codec import Header
from protocols.messages import ControlRequest, Events, ResetReply, ResetRequest, RobotStart, SimStatus, Skill
from protocols.node import Node
from protocols.session import load_settings
from protocols.team import TeamSpec
from services.run import procs
from services.tools import acl as acl_cli
from tests.conftest import ROOT, free_port, wait_for

ENV = {"PYTHONPATH": str(ROOT)}

# ------------------------------------------------------------------ a team's episode


class TeamWatch:
    """Every robot's :class:`Skill` messages and the sim's events (``(episode, event)``), as they come."""

    def __init__(self, node: Node, names: Sequence[str]) -> None:
        self.lock = threading.Lock()
        self.skills: dict[str, list[Skill]] = {n: [] for n in names}
        self.events: list[tuple[int, Any]] = []
        k = node.keys
        for n in names:
            node.subscribe(k.robot_skill(n), Skill, self._on_skill)
        node.subscribe(k.events, Events, self._on_events)

    def _on_skill(self, _k: str, _h: Header, m: Skill) -> None:
        with self.lock:
            self.skills[m.name].append(m)

    def _on_events(self, _k: str, _h: Header, m: Events) -> None:
        with self.lock:
            self.events.extend((m.episode, e) for e in m.events)

    def all_idle(self, episode: int) -> bool:
        """Every robot has reported ``idle`` in ``episode`` (it has nothing left to do)."""
        with self.lock:
            return all(any(s.status == "idle" and s.episode == episode for s in ss) for ss in self.skills.values())

    def all_took_part(self, episode: int) -> bool:
        """Every robot's skills ran (one succeeded) in ``episode``."""
        with self.lock:
            return all(any(s.status == "succeeded" and s.episode == episode for s in ss) for ss in self.skills.values())

    def events_of(self, episode: int) -> list[Any]:
        with self.lock:
            return [e for ep, e in self.events if ep == episode]


def reset_team(node: Node, team: TeamSpec, n_debris: int, seed: int = 3) -> int:
    """Reset the world with every robot of ``team`` in its lane at row 6; returns the episode."""
    starts = tuple(RobotStart(name=r.name, lane=r.lane, row=6) for r in team.robots)
    reply = node.query_one(
        node.keys.reset, ResetRequest(seed=seed, n_debris=n_debris, robots=starts), ResetReply, timeout=30
    )
    assert reply.ok, reply.detail
    return reply.episode


def start_clock(node: Node) -> None:
    assert node.query_one(node.keys.control, ControlRequest(command="start"), SimStatus, timeout=10).ok


def log_tails(tmp_path: Path, files: Sequence[str], chars: int = 1500) -> str:
    """The last ``chars`` of each process log, headed by its name (for an assertion's message)."""
    return "\n".join(f"--- {f}\n" + (tmp_path / f).read_text()[-chars:] for f in files)


# ------------------------------------------------------------------ a router with an ACL


@contextmanager
def acl_router(d: Path, ns: str, *, team: Sequence[str] | None = None) -> Iterator[Path]:
    """A router on ``apprentice acl --credentials`` of ``ns`` in ``d``; yields the credentials dir.

    ``team`` None: the router generates its ACL itself (``--acl-namespace``, today's two robots),
    and says so in its log. A team: the section ``apprentice acl --robots`` generates for it is
    written into the router's TOML (the credentials for its roles too)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args = ["--credentials", str(d / "creds"), "--namespace", ns, "--connect", endpoint]
    if team is not None:
        args += ["--robots", ",".join(team)]
    assert acl_cli.main(args) == 0
    toml = (
        f'namespace = "{ns}"\n[zenoh]\nmode = "router"\nlisten = ["{endpoint}"]\nconnect = []\n'
        '[zenoh.transport.auth.usrpwd]\ndictionary_file = "creds/users.txt"\n'
    )
    if team is not None:
        toml += acl.render_toml(acl.access_control((ns,), tuple(team)))
    (d / "router.toml").write_text(toml)
    log = d / "router.log"
    argv = procs.python_module("services.nodes.router", "--config", str(d / "router.toml"))
    if team is None:
        argv += ["--acl-namespace", ns]
    with open(log, "wb") as out:
        p = procs.spawn(argv, env=ENV, stdout=out, stderr=subprocess.STDOUT)
    try:
        assert wait_for(lambda: "listening on" in log.read_text() or p.poll() is not None, 60), log.read_text()
        assert p.poll() is None, log.read_text()
        if team is None:
            assert f"access control on generated for {ns}" in log.read_text()
        yield d / "creds"
    finally:
        procs.stop(p, sigint_s=3.0, sigterm_s=2.0)


@contextmanager
def role_clients(creds: Path) -> Iterator[Any]:
    """``open(role)``: a session of that role (its generated client deploy); all closed at the end."""
    opened: list[Node] = []

    def _open(role: str) -> Node:
        node = Node(f"{role}-{len(opened)}", load_settings(creds / f"{role}.toml"))
        opened.append(node)
        return node

    try:
        yield _open
    finally:
        for node in reversed(opened):
            node.close()


class Inbox:
    """Raw samples of one subscription: ``got`` (key, kind, payload)."""

    def __init__(self, node: Node, expr: str) -> None:
        self.got: list[tuple[str, str, bytes]] = []
        self._lock = threading.Lock()
        node.subscribe_raw(expr, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        with self._lock:
            kind = "PUT" if s.kind == zenoh.SampleKind.PUT else "DELETE"
            self.got.append((str(s.key_expr), kind, s.payload.to_bytes()))

    def payloads(self) -> list[bytes]:
        with self._lock:
            return [p for _, _, p in self.got]

    def keyed(self) -> list[tuple[str, bytes]]:
        """(key, payload) of every sample."""
        with self._lock:
            return [(k, p) for k, _, p in self.got]
