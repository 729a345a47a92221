"""The ACL of a team of four (two experts, two learners), generated from the key table, on a real router.

``protocols.keys`` expands an entry naming a robot kind (``expert``, ``learner``) to every robot of
that kind in the team. Here a router applies the section ``apprentice acl --robots ... --format
toml`` prints for ``expert,learner,learner2,expert2``, with credentials from ``apprentice acl
--credentials``, and one client session per role proves that each learner's puts on every other
robot's command are dropped and that no expert receives anything of any other robot - the other
expert included - while the data the learners may have gets through.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from conftest import wait_for

from protocols import acl
from protocols.keys import Keys, key_grants, observed, robot_kind, robots_of_kind
from protocols.node import Node
from tests.teamutil import Inbox, acl_router, role_clients

TEAM = ("expert", "learner", "learner2", "expert2")
EXPERTS = ("expert", "expert2")
LEARNERS = ("learner", "learner2")


def test_robot_kinds_by_name() -> None:
    assert [robot_kind(n) for n in ("expert", "expert2", "learner_3", "learner-4", "learnerx", "bob")] == [
        "expert",
        "expert",
        "learner",
        "learner",
        None,
        None,
    ]
    assert robots_of_kind(TEAM, "expert") == EXPERTS and observed(TEAM) == EXPERTS


def test_the_team_grants_in_python() -> None:
    """What the generated section decides, before any router: the expert's whole list of reads."""
    section = acl.access_control(("lab",), TEAM)
    k = Keys("lab")
    for e in EXPERTS:
        reads = {g.key for g in key_grants(("lab",), TEAM) if g.role == e and g.op == "subscribe"}
        assert reads == {k.clock, k.world, k.robot_state(e)}, (e, reads)
    for learner in LEARNERS:
        for other in TEAM:
            if other != learner:
                assert not acl.decide(section, learner, "ingress", "put", k.robot_cmd(other))
        assert acl.decide(section, learner, "ingress", "put", k.robot_cmd(learner))
        for e in EXPERTS:  # each learner reads the observer's estimate of every expert
            assert acl.decide(section, learner, "ingress", "declare_subscriber", k.mdp_state(e))
    for a, b in ((LEARNERS[0], LEARNERS[1]), (LEARNERS[1], LEARNERS[0])):  # learners act on each other's estimates
        assert acl.decide(section, a, "ingress", "declare_subscriber", k.mdp_state(b))
        assert acl.decide(section, a, "ingress", "declare_subscriber", k.planner_team_policy(a))
        assert not acl.decide(section, a, "ingress", "declare_subscriber", k.planner_team_policy(b))
        assert not acl.decide(section, a, "ingress", "put", k.planner_team_policy(a))
    for e in EXPERTS:  # the observer watches every expert, the planner reads every expert's trajectory
        assert acl.decide(section, "observer", "ingress", "put", k.mdp_state(e))
        assert acl.decide(section, "planner", "ingress", "declare_subscriber", k.trajectory(e))
    # a team of experts alone (the baseline) grants nothing to a learner
    alone = key_grants(("lab",), ("expert", "expert2"))
    assert not [g for g in alone if robot_kind(g.role) == "learner"]


@pytest.fixture(scope="module")
def team_router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    """A router whose TOML holds the team's generated ACL; yields (namespace, credentials dir)
    (tests/teamutil.py's :func:`acl_router`, shared with tests/test_acl.py)."""
    ns = f"team{os.getpid()}"
    with acl_router(tmp_path_factory.mktemp("team"), ns, team=TEAM) as creds:
        yield ns, creds


@pytest.fixture
def client(team_router: tuple[str, Path]) -> Iterator[Callable[[str], Node]]:
    with role_clients(team_router[1]) as open_role:
        yield open_role


def test_each_learner_commands_its_own_robot_only(team_router: tuple[str, Path], client: Callable[[str], Node]) -> None:
    ns, _ = team_router
    k = Keys(ns)
    sim = client("sim")
    cmds = Inbox(sim, k.robot_cmd_all)

    def forge(learner: str) -> None:
        node = client(learner)
        forged_keys = [k.robot_cmd(o) for o in TEAM if o != learner]
        forged_keys += [k.robot_cmd_all, f"{ns}/**", f"{ns}/robots/**"]
        forged = [node.session.declare_publisher(key) for key in forged_keys]
        own = node.session.declare_publisher(k.robot_cmd(learner))
        assert wait_for(lambda: own.matching_status.matching and all(p.matching_status.matching for p in forged))
        for key, pub in zip(forged_keys, forged, strict=True):
            pub.put(f"forged {key} by {learner}".encode())
        own.put(f"own {learner}".encode())  # same session and link, sent last
        assert wait_for(lambda: f"own {learner}".encode() in cmds.payloads(), 10), cmds.got

    for learner in LEARNERS:
        forge(learner)
    time.sleep(0.3)
    assert cmds.keyed() == [(k.robot_cmd(n), f"own {n}".encode()) for n in LEARNERS]


def test_no_expert_receives_anything_of_the_others(
    team_router: tuple[str, Path], client: Callable[[str], Node]
) -> None:
    ns, _ = team_router
    k = Keys(ns)
    sim, observer, planner = client("sim"), client("observer"), client("planner")
    experts = {e: client(e) for e in EXPERTS}
    learners = {n: client(n) for n in LEARNERS}
    prying = {
        e: [Inbox(node, expr) for expr in (f"{ns}/**", f"{ns}/robots/**", k.robot_state_all, f"{ns}/observer/**")]
        + [Inbox(node, k.robot_state(o)) for o in TEAM if o != e]
        for e, node in experts.items()
    }
    own = {e: Inbox(node, k.robot_state(e)) for e, node in experts.items()}
    # the learners' own reads prove the data went through the router
    learner_reads = {
        n: [Inbox(node, k.mdp_state(e)) for e in EXPERTS]
        + [Inbox(node, k.robot_state(n)), Inbox(node, k.planner_policy)]
        for n, node in learners.items()
    }
    pubs = [(sim.session.declare_publisher(k.robot_state(r)), f"state {r}".encode()) for r in TEAM]
    pubs += [(observer.session.declare_publisher(k.mdp_state(e)), f"mdp {e}".encode()) for e in EXPERTS]
    pubs += [(planner.session.declare_publisher(k.planner_policy), b"policy")]
    assert wait_for(lambda: all(p.matching_status.matching for p, _ in pubs))
    for p, payload in pubs:
        p.put(payload)
    for n, node in learners.items():
        node.session.put(k.robot_cmd(n), f"cmd {n}".encode())
    assert wait_for(lambda: all(box.payloads() for boxes in learner_reads.values() for box in boxes), 10)
    assert wait_for(lambda: all(box.payloads() for box in own.values()), 10)
    time.sleep(0.3)
    for n in LEARNERS:
        want = [[f"mdp {e}".encode()] for e in EXPERTS] + [[f"state {n}".encode()], [b"policy"]]
        assert [box.payloads() for box in learner_reads[n]] == want
    for e in EXPERTS:
        # zenoh matches locally: a sample the session may receive reaches each of its matching subscribers
        got = {key for box in (*prying[e], own[e]) for key, _ in box.keyed()}
        assert got == {k.robot_state(e)}, (e, got)
        assert own[e].payloads() == [f"state {e}".encode()]
