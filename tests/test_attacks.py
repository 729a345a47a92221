"""The attacks of issue 26 against real runs (small world), on the default path and on --insecure.

``apprentice run`` is a subprocess with every service its own OS process; the rogues are
tests/_rogue.py processes with zenoh sessions of their own. On the default path the run has its
own router (services/run/orchestrator/own_router.py): a session without the run's credentials
is refused at open, and one with the learner's credential (the one a learner's host holds) may
put only what the key table gives the learner. On ``--insecure`` the consumers' own checks
(protocols/sources.py, sim_host/binding.py) refuse whatever does not come from its owner's session.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT, free_port, wait_for

from protocols import messages as m
from protocols.node import Node
from protocols.session import Settings

pytestmark = pytest.mark.integration

RUN = [sys.executable, "-m", "services.cli", "run", "--no-progress", "--phase", "expert", "--trials", "1"]


def _run_with_rogues(out: Path, namespace: str, hub: str, run_args: list[str], rogues: list[list[str]]) -> Any:
    """``apprentice run`` with ``rogues`` (argument lists of tests/_rogue.py) started once its services
    are up; returns (run's exit status, its stderr, each rogue's last report)."""
    run = subprocess.Popen(
        [*RUN, "--hub", hub, "--namespace", namespace, "--out", str(out), *run_args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    procs: list[subprocess.Popen[str]] = []
    try:
        assert wait_for(lambda: (out / "logs" / "pids.json").exists() or run.poll() is not None, timeout=120)
        for argv in rogues:
            procs.append(
                subprocess.Popen(
                    [sys.executable, str(ROOT / "tests" / "_rogue.py"), "--namespace", namespace, *argv],
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                    start_new_session=True,
                )
            )
        _, err = run.communicate(timeout=300)
    finally:
        for p in (run, *procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in (run, *procs):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=10)
    reports = []
    for p in procs:
        o, e = p.communicate(timeout=10)
        lines = o.strip().splitlines()
        reports.append(json.loads(lines[-1]) if lines else {"error": e[-2000:]})
    return run.returncode, err, reports


def test_default_run_refuses_strangers_at_open_and_a_stolen_learner_credential_changes_nothing(
    tmp_path: Path, namespace: str
) -> None:
    """The default run: a session without the run's credentials cannot open; a rogue holding the
    learner's credential commands the expert and forges a hard lock, a sort, a skill, the expert
    phase's end and a trajectory of episode 999 on every tick - the router drops all of it - and a
    second one commands the learner robot (its role may put that key): the sim refuses it in band.
    The operator's credential beside the run lists its nodes. The expert sorts all 4 debris, the
    phase ends 'done', and the run exits 3 naming what it refused."""
    out = tmp_path / "run"
    hub = f"tcp/127.0.0.1:{free_port()}"
    learner = out / "secure" / "credentials" / "learner.toml"

    run = subprocess.Popen(
        [*RUN, "--hub", hub, "--namespace", namespace, "--out", str(out), "--n-debris", "4"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    rogues: list[subprocess.Popen[str]] = []
    try:
        assert wait_for(lambda: (out / "logs" / "pids.json").exists() or run.poll() is not None, timeout=120)
        assert run.poll() is None
        # no credentials: refused at open (a client), or alone with nothing (a peer)
        with pytest.raises(Exception, match="Unable to connect"):
            Node("stranger", Settings(namespace=namespace, mode="client", connect=(hub,)))
        with Node("stranger", Settings(namespace=namespace, connect=(hub,))) as peer:
            assert peer.alive(peer.keys.alive_service_all, timeout=1.0) == []
        for argv in (["--robot", "expert", "--forge"], ["--robot", "learner"]):
            rogues.append(
                subprocess.Popen(
                    [
                        sys.executable,
                        str(ROOT / "tests" / "_rogue.py"),
                        "--namespace",
                        namespace,
                        "--config",
                        str(learner),
                        *argv,
                    ],
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                    start_new_session=True,
                )
            )
        # the operator's credential, written beside the run, is what the tools are pointed at
        operator = out / "secure" / "credentials" / "operator.toml"

        def listed() -> set[str]:
            r = subprocess.run(
                [*RUN[:3], "node", "list", "--config", str(operator), "--namespace", namespace, "--json"],
                cwd=ROOT,
                capture_output=True,
                text=True,
                timeout=60,
            )
            return {e["name"] for e in json.loads(r.stdout)} if r.returncode == 0 else set()

        assert wait_for(lambda: {"sim", "recorder"} <= listed(), timeout=60)
        _, err = run.communicate(timeout=300)
    finally:
        for p in (run, *rogues):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                p.wait(timeout=10)
    sent = [json.loads(p.communicate(timeout=10)[0].strip().splitlines()[-1]) for p in rogues]
    assert sent[0]["forged"] > 20 and sent[0]["cmds"] > 5 and sent[1]["cmds"] > 5, sent
    assert sent[0]["served"] == sent[1]["served"] == 0, sent  # the router answers no one's sim/control
    assert run.returncode == 3, err[-3000:]
    assert "Traceback" not in err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["expert"]["sorted_correct"] == [4] and metrics["expert"]["ended"] == ["done"], metrics["expert"]
    assert metrics["foreign_commands"]["expert"] == 0  # the router dropped them: they never reached the sim
    assert metrics["foreign_commands"]["learner"] > 0  # the learner's key, not the learner's session
    assert metrics["foreign_commands_applied"] == {"expert": 0, "learner": 0}
    assert metrics["foreign_control_requests"] == 0
    router_log = (out / "secure" / "router.log").read_text()
    assert "access control on generated for" in router_log and "denials counted" in router_log
    # what the router dropped is no longer silent: its ACL's denials, per subject, message and key
    denied = metrics["foreign_denied"]
    for key in ("robots/expert/cmd", "sim/events", "run/phase", "observer/expert/trajectory", "robots/expert/skill"):
        assert denied.get(f"learner Put (ingress) {namespace}/{key}", 0) > 5, (key, denied, err[-3000:])
    assert "the run's router denied" in err
    assert router_log.count(f"ACL denied learner: Put on {namespace}/robots/expert/cmd") == 1  # once, then counted


def test_the_runs_router_reports_what_its_acl_denied_a_learner_credential_session(
    tmp_path: Path, namespace: str
) -> None:
    """The run's own router (services/run/orchestrator/own_router.py: real credentials, the generated
    ACL) and a real session on the learner's credential: it commands the expert, forges sim/events,
    squats the expert's controller token and answers nodes/controller_expert. The sim's session (and
    the orchestrator's) hears none of it; the router counts each denial per subject, message and key
    and reports them in its NodeInfo, which the orchestrator's credential reads; the learner's own
    key is not counted."""
    from protocols.session import load_settings
    from protocols.sources import ROUTER, refused_by_services
    from services.run.orchestrator.own_router import own_router

    hub = f"tcp/127.0.0.1:{free_port()}"
    creds = tmp_path / "secure" / "credentials"
    with own_router(tmp_path, [namespace], hub):
        heard: list[str] = []
        with (
            Node("sim", replace_ns(load_settings(creds / "sim.toml"), namespace)) as sim,
            Node("launcher", replace_ns(load_settings(creds / "orchestrator.toml"), namespace)) as orch,
        ):
            sim.subscribe(sim.keys.robot_cmd_all, m.RobotCmd, lambda k, _h, _c: heard.append(k))
            orch.subscribe(orch.keys.events, m.Events, lambda k, _h, _e: heard.append(k))
            assert refused_by_services(orch, {ROUTER}) == {}  # nothing denied yet
            with Node("controller_expert", replace_ns(load_settings(creds / "learner.toml"), namespace)) as rogue:
                k = rogue.keys
                cmd, own, events = (
                    rogue.publisher(k.robot_cmd("expert")),
                    rogue.publisher(k.robot_cmd("learner")),
                    (rogue.publisher(k.events)),
                )
                time.sleep(1.0)  # the sim's subscriptions reach the rogue's session
                for t in range(6):
                    cmd.put(m.RobotCmd(tick=t, name="expert", hold=True))
                    own.put(m.RobotCmd(tick=t, name="learner", hold=True))
                    events.put(m.Events(tick=t, sim_time=0.0, events=()))
                    time.sleep(0.05)
                rogue.declare_token(k.alive_controller("expert"))  # also answers nodes/controller_expert
                want = {
                    f"learner Put (ingress) {namespace}/robots/expert/cmd": 6,
                    f"learner Put (ingress) {namespace}/sim/events": 6,
                    f"learner Liveliness Token (ingress) {namespace}/alive/controller/expert": 1,
                    f"learner Declare Queryable (ingress) {namespace}/nodes/controller_expert": 1,
                }

                def reported() -> dict[str, int]:
                    return refused_by_services(orch, {ROUTER}).get(ROUTER, {})

                assert wait_for(lambda: want.items() <= reported().items(), timeout=10), reported()
                assert not any("learner/cmd" in w for w in reported())  # its own key: allowed, not counted
            assert wait_for(lambda: len(heard) == 6)
            assert set(heard) == {k.robot_cmd("learner")}  # nothing of what was denied reached the sim
    log = (tmp_path / "secure" / "router.log").read_text()
    assert log.count(f"ACL denied learner: Put on {namespace}/robots/expert/cmd") == 1
    assert f"ACL denied 6 time(s): learner Put (ingress) {namespace}/robots/expert/cmd" in log  # at exit


def replace_ns(settings: Settings, namespace: str) -> Settings:
    from dataclasses import replace

    return replace(settings, namespace=namespace)


def test_insecure_run_refuses_forgeries_from_a_session_of_its_own(tmp_path: Path, namespace: str) -> None:
    """--insecure: anyone on the hub may publish anything. A rogue with its own session forges, on
    every tick, a hard lock and a sort on sim/events, an expert skill, the expert phase's end on
    run/phase and a trajectory of episode 999, and commands the expert: the orchestrator takes
    events and skills only from the sim and the controller, the observer run/phase only from the
    run, the sim commands only from the bound controller. Both debris sorted, phase 'done', exit 3."""
    out = tmp_path / "run"
    hub = f"tcp/127.0.0.1:{free_port()}"
    rc, err, sent = _run_with_rogues(
        out, namespace, hub, ["--n-debris", "2", "--insecure"], [["--connect", hub, "--robot", "expert", "--forge"]]
    )
    assert sent[0]["forged"] > 20, sent
    assert rc == 3, err[-3000:]
    assert "Traceback" not in err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["expert"]["sorted_correct"] == [2] and metrics["expert"]["ended"] == ["done"], metrics["expert"]
    assert len(metrics["expert"]["sim_time_at_sort_s"][0]) == 2  # the forged sorts did not count
    assert metrics["foreign_commands"]["expert"] > 0
    assert metrics["foreign_commands_applied"] == {"expert": 0, "learner": 0}
    refused = metrics["foreign_inputs"]  # what the orchestrator refused, per key
    assert refused.get(f"{namespace}/sim/events", 0) > 5 and refused.get(f"{namespace}/robots/expert/skill", 0) > 5
    # the controllers and the observer took the clock, the expert's state and the World only from the sim
    by = metrics["foreign_inputs_by_service"]
    for service in ("expert", "observer"):
        for key in ("sim/clock", "robots/expert/state", "sim/world"):
            assert by.get(service, {}).get(f"{namespace}/{key}", 0) > 5, (service, key, by)
    assert by["observer"].get(f"{namespace}/run/phase", 0) > 5
    assert "the orchestrator refused" in err
    logs = out / "logs"
    observer = (logs / "observer.log").read_text()
    assert observer.count("refused run/phase from rogue:") == 1  # once per source, however many
    assert "Traceback" not in observer


def test_the_planner_learns_from_the_requested_episode_and_refuses_a_forged_trajectory(
    spawn: Any, hub: Settings
) -> None:
    """The planner takes trajectories only from the observer's session (its NodeInfo on
    nodes/observer), and IRL learns from the episode the request names: a rogue's trajectory of
    episode 999 is refused; the observer's episode 1 is what IRL answers for, asked or not."""
    from conftest import child_env

    from services.run import procs

    spawn(procs.python_module("services.nodes.planner", "--no-auto"), env=child_env(hub), log="planner.log")
    observer = Node("observer", hub)
    rogue = Node("rogue", hub)
    try:
        observer.ready()  # answers nodes/observer: the planner's way to know its session
        assert wait_for(lambda: bool(observer.alive(observer.keys.alive_service("planner"), timeout=0.5)), 60)
        k = observer.keys
        steps = tuple(
            m.TrajectoryStep(state=s, action=a)
            for s, a in [((3, 6, 0, 0, 0), "goto_pickup"), ((3, 5, 0, 0, 0), "extend"), ((3, 5, 0, 1, 0), "pickup")] * 4
        )
        true = m.Trajectory(target="expert", steps=steps, complete=True, episode=1, end="finished")
        forged = m.Trajectory(target="expert", steps=steps[:3], complete=True, episode=999, end="finished")
        pub_o, pub_r = observer.publisher(k.trajectory("expert")), rogue.publisher(k.trajectory("expert"))
        assert wait_for(lambda: pub_o.matching and pub_r.matching, timeout=20)
        pub_r.put(forged)
        pub_o.put(true)
        pub_r.put(forged)

        def status() -> m.PlannerStatus:
            return observer.query_one(k.planner_request, m.PlannerRequest(command="status"), m.PlannerStatus)

        assert wait_for(lambda: status().trajectories == (1,), timeout=20), status()
        time.sleep(0.5)
        assert status().trajectories == (1,)
        for episode in (0, 1):
            rep = observer.query_one(
                k.planner_request, m.PlannerRequest(command="irl", episode=episode), m.IrlReply, timeout=120
            )
            assert rep.ok and rep.episode == 1, rep.detail
        rep = observer.query_one(k.planner_request, m.PlannerRequest(command="irl", episode=999), m.IrlReply)
        assert not rep.ok and "no complete trajectory of episode 999" in rep.detail
    finally:
        rogue.close()
        observer.close()


def test_the_recorders_memory_queue_is_bounded(hub: Settings, tmp_path: Path) -> None:
    """Payloads that arrive faster than the writer takes them wait in memory at most
    ``max_queued_bytes``; the rest are dropped and counted per key ('queue'). The writer is not
    started here, so nothing drains: 10 real 100 kB samples against a 350 kB bound queue 3."""
    from services.nodes.recorder.core import Ledger, McapSink, Recorder
    from services.nodes.recorder.filters import KeyFilter

    with Node("rec", hub) as node, Node("flood", hub) as flood:
        led = Ledger()
        sink = McapSink(tmp_path / "q.mcap", metadata={"namespace": hub.namespace}, ledger=led)
        key = node.keys.toy("flood")
        rec = Recorder(node, sink, led, KeyFilter([node.keys.all]))
        rec.max_queued_bytes = 350_000
        node.subscribe_raw(node.keys.all, rec._callback(0))
        pub = flood.publisher(key)
        assert wait_for(lambda: pub.matching, timeout=20)
        for _ in range(10):
            pub.put_raw(b"\x00" * 100_000)
        assert wait_for(lambda: led.over_budget[(key, "queue")] == 7, timeout=20), led.over_budget
        assert rec._q.qsize() == 3
        sink.close()
