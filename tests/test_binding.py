"""A robot is bound to its controller's session and to no impostor's (issue 26, part 2).

sim_host runs as its own process on a hub; the controller, the rogues and the orchestrator are
real zenoh sessions of their own (protocols.node.Node). Which session the sim bound a robot to
is seen from outside the way a rogue would see it: commands from any other session are counted
in ``SimStatus.foreign_commands`` and never applied (``foreign_applied`` stays 0).
"""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable
from typing import Any

import pytest
from conftest import wait_for
from test_sim_host import control, start_sim

from protocols.messages import ControlRequest, NodeInfo, ResetReply, ResetRequest, RobotCmd, SimStatus
from protocols.node import Node
from protocols.session import Settings
from sim_host.binding import sort_claims

pytestmark = pytest.mark.integration


def _foreign(node: Node) -> int:
    return control(node, "status").foreign_commands.get("expert", -1)


def _put(node: Node, n: int = 1) -> None:
    pub = node.publisher(node.keys.robot_cmd("expert"))
    for _ in range(n):
        pub.put(RobotCmd(tick=0, name="expert", hold=True))


def test_a_claim_counts_only_on_the_robots_own_key() -> None:
    """The pure rule: a NodeInfo listing the expert's token counts on nodes/expert or
    nodes/controller_expert under that name; anywhere else it is a foreign claim."""
    from protocols.keys import Keys

    k = Keys("t")
    tok = (k.alive_controller("expert"),)

    def info(name: str, src: str) -> NodeInfo:
        return NodeInfo(name=name, pid=1, host="h", src=src, tokens=tok)

    answers = [
        (k.node_info("expert"), info("expert", "real")),
        (k.node_info("rogue"), info("rogue", "r1")),  # its own key, another robot's token
        (k.node_info("controller_expert"), info("rogue", "r2")),  # the right key, a wrong name
        (k.node_info("controller_learner"), info("controller_learner", "r3")),  # the learner's key
    ]
    valid, foreign = sort_claims(k, ["expert", "learner"], answers)
    assert valid == {"expert": {"real"}, "learner": set()}
    assert sorted(c.src for c in foreign) == ["r1", "r2", "r3"]


def test_an_impostors_nodeinfo_on_its_own_key_does_not_bind_it(spawn: Callable[..., Any], hub: Settings) -> None:
    """The real controller and an impostor both declare the expert's token; the impostor's NodeInfo
    lists it on nodes/rogue. The sim binds the controller (whatever the sort order of srcs), the
    impostor's commands are foreign, and a refused sim/control learns only "refused"."""
    node = Node("orchestrator", hub)
    rogue = Node("aaa_rogue", hub)  # sorts before the controller: the old rule took the first in sort order
    controller = Node("expert", hub)
    try:
        start_sim(spawn, hub, node, "--orchestrator", node.src)
        rogue.declare_token(rogue.keys.alive_controller("expert"))
        rogue.ready()
        controller.declare_token(controller.keys.alive_controller("expert"))
        controller.ready()
        _put(controller)  # before or after the bind: the controller's own command is never foreign
        assert wait_for(lambda: _foreign(node) == 0, timeout=10)
        _put(rogue, 3)
        assert wait_for(lambda: _foreign(node) == 3, timeout=10)
        time.sleep(1.5)  # a few binding checks later: still the controller's
        _put(controller)
        _put(rogue)
        assert wait_for(lambda: _foreign(node) == 4, timeout=10)
        st = control(node, "status")
        assert st.foreign_applied == {"expert": 0, "learner": 0}

        refused = rogue.query_one(node.keys.control, ControlRequest(command="pause"), SimStatus, timeout=10)
        assert refused == SimStatus(ok=False, detail="refused")  # no tick, no live names, no counters
        reset = rogue.query_one(node.keys.reset, ResetRequest(seed=1, n_debris=1), ResetReply, timeout=10)
        assert reset == ResetReply(ok=False, detail="refused")
        assert control(node, "status").foreign_control_requests == 2
    finally:
        for n in (controller, rogue, node):
            n.close()


def test_a_squatter_never_drives_and_a_late_controller_is_bound(
    spawn: Callable[..., Any], hub: Settings, tmp_path: Any
) -> None:
    """A rogue declares the expert's token before the controller (a raw token: no NodeInfo names
    it) and commands the robot: nothing is applied, however long (no first-commander fallback).
    The real controller starts 7 s later; zenoh delivers no second PUT of the token's key, but the
    sim's check finds its NodeInfo on nodes/expert and binds it."""
    node = Node("orchestrator", hub)
    rogue = Node("rogue", hub)
    controller: Node | None = None
    try:
        start_sim(spawn, hub, node, "--orchestrator", node.src)
        squat = rogue.session.liveliness().declare_token(rogue.keys.alive_controller("expert"))
        assert wait_for(lambda: "expert" in control(node, "status").live_controllers, timeout=10)
        _put(rogue, 5)
        assert wait_for(lambda: _foreign(node) == 5, timeout=10)
        time.sleep(7.0)  # past the old bind timeout (5 s), after which the first commander was trusted
        _put(rogue, 2)
        assert wait_for(lambda: _foreign(node) == 7, timeout=10)
        assert control(node, "status").foreign_applied == {"expert": 0, "learner": 0}

        controller = Node("expert", hub)
        controller.declare_token(controller.keys.alive_controller("expert"))
        controller.ready()
        late = controller
        _put(late)  # refused until bound, then credited: the controller's own is not foreign

        def bound() -> bool:
            _put(late)
            time.sleep(0.2)
            return _foreign(node) == 7

        assert wait_for(bound, timeout=15), control(node, "status")
        _put(rogue)
        assert wait_for(lambda: _foreign(node) == 8, timeout=10)
        assert control(node, "status").foreign_applied == {"expert": 0, "learner": 0}
        squat.undeclare()
    finally:
        for n in (controller, rogue, node):
            if n is not None:
                n.close()


def test_two_claimants_on_the_robots_own_keys_end_the_run_naming_both(
    spawn: Callable[..., Any], hub: Settings, tmp_path: Any
) -> None:
    """Two sessions answer the expert's own NodeInfo keys (nodes/expert, nodes/controller_expert),
    both listing its token: the sim binds neither and exits 3, naming both sessions."""
    node = Node("orchestrator", hub)
    a = Node("expert", hub)
    b = Node("controller_expert", hub)
    try:
        proc = start_sim(spawn, hub, node, "--orchestrator", node.src)
        for n in (a, b):
            n.declare_token(n.keys.alive_controller("expert"))
            n.ready()
        try:
            rc = proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            pytest.fail("the sim did not end on two claimants")
        assert rc == 3
        log = (tmp_path / "sim_host.log").read_text()
        assert "conflict" in log and a.src in log and b.src in log, log[-2000:]
        assert "Traceback" not in log
    finally:
        for n in (a, b, node):
            n.close()


def test_control_is_served_only_signed_with_the_runs_secret_and_never_replayed(
    spawn: Callable[..., Any], hub: Settings
) -> None:
    """With the run's secret in its environment (never on its command line), the sim serves
    sim/control and sim/reset only when signed with it (protocols.auth) - whatever src the header
    names, so a copied orchestrator src is not enough - and never a signed request twice."""
    import sys

    from conftest import child_env

    from protocols.auth import ENV_SECRET, Signer, new_secret

    secret = new_secret()
    node = Node("orchestrator", hub)
    try:
        env = {**child_env(hub), ENV_SECRET: secret}
        proc = spawn(
            [sys.executable, "-m", "sim_host", "--robots", "expert,learner", "--tick-timeout", "0.5"],
            env=env,
            log="sim_host.log",
        )
        assert wait_for(lambda: bool(node.alive(node.keys.alive_service("sim_host"), timeout=0.5)), timeout=30)
        assert secret not in " ".join(proc.args)
        k = node.keys

        def ask(req: ControlRequest) -> SimStatus:
            return node.query_one(k.control, req, SimStatus, timeout=10)

        assert ask(ControlRequest(command="status")) == SimStatus(ok=False, detail="refused")  # unsigned
        forged = Signer(new_secret()).sign(ControlRequest(command="pause"))
        assert ask(forged) == SimStatus(ok=False, detail="refused")  # another secret
        signer = Signer(secret)
        signed = signer.sign(ControlRequest(command="status"))
        assert ask(signed).ok
        assert ask(signed) == SimStatus(ok=False, detail="refused")  # a replay
        reset = signer.sign(ResetRequest(seed=1, n_debris=1))
        assert node.query_one(k.reset, reset, ResetReply, timeout=30).ok
        assert ask(signer.sign(ControlRequest(command="status"))).foreign_control_requests == 3
    finally:
        node.close()
