"""A team of three end to end: an expert and two learners, one process per robot, over real Zenoh.

sim_host runs ``--team expert,learner,learner`` (lanes 3, 2, 1: the expert's and the first
learner's island at X = 1.35, both learners' at 0.45); the expert's controller acts on its own
reward; the observer watches all three (``--target``); each learner acts on the observer's
estimates of its neighbours by its decomposed best response (robots.team_learner), which this test
publishes as the planner role would - computed by :mod:`services.nodes.planner.decompose` from the
expert's weights, so what is tested here is the team's middleware: N robots in one lockstep, each
learner's neighbourhood policy applied on the estimates the lockstep fixes, every debris sorted
correctly and no hard lock. (IRL per expert and the orchestrated phases are the run's.)
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from protocols import task
from protocols.messages import (
    TeamPolicy,
)
from protocols.node import Node
from protocols.session import Settings
from protocols.team import parse_team
from robots.team_learner import TeamLearnerBehaviour, lane_part
from services.nodes.planner import decompose
from services.run import procs
from tests.conftest import child_env, wait_for
from tests.teamutil import TeamWatch, log_tails, reset_team, start_clock

N_DEBRIS = 4


def team_policies(text: str, episode: int) -> list[TeamPolicy]:
    """Every learner's decomposed best response under the expert's true weights."""
    team = parse_team(text)
    resp = decompose.decomposed_best_response(decompose.problem(team, task.TRUE_WEIGHTS))
    out = []
    for i in team.learners:
        table = resp.table(i)
        nbrs = tuple(team.names[k] for k in team.neighbours(i))
        out.append(
            TeamPolicy(
                learner=team.names[i], neighbours=nbrs, parts=resp.problem.loc.n_parts, actions=table.tobytes(),
                episode=episode, fallbacks=resp.fallbacks(i).tobytes(),
            )
        )  # fmt: skip
    return out


def test_a_team_policy_indexes_the_neighbourhood_as_the_decomposition_does() -> None:
    team = parse_team("expert,learner,learner")
    resp = decompose.decomposed_best_response(decompose.problem(team, task.TRUE_WEIGHTS))
    msg = team_policies("expert,learner,learner", 0)[0]  # learner1: between the expert and learner2
    beh = TeamLearnerBehaviour(msg.neighbours, team.lanes)
    beh.set_team_policy(msg)
    rng = np.random.default_rng(3)
    for _ in range(200):
        states = [
            (lane, int(rng.integers(1, 7)), int(rng.integers(0, 3)), int(rng.integers(0, 2)), 0) for lane in (3, 2, 1)
        ]
        g = int(rng.integers(0, 2))
        own = (*states[1][:4], g)
        beh.set_expert((*states[0], *states[2]))
        parts = {r: np.array([lane_part(states[r])]) for r in range(3)}
        want = int(resp.actions(1, parts, np.array([g]))[0])
        assert beh.choose(own) == want  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="neighbours"):
        TeamLearnerBehaviour(("expert",), 3).set_team_policy(msg)


def test_a_learner_acts_without_a_neighbour_that_has_run_out() -> None:
    """In a world of several tables a neighbour can run out of debris before the learner: its own
    ``empty`` is 1, the learner's 0. The learner then acts by its fallback table without that
    neighbour (its pair policy with the other, or its solo policy) - the main table would wait for
    a neighbour that, in the model's one pool, is still coming to pick (the stack's three-robot run
    stalled with two debris left this way). Without fallbacks (an older planner) it keeps the main
    table."""
    team = parse_team("expert,learner,learner")
    resp = decompose.decomposed_best_response(decompose.problem(team, task.TRUE_WEIGHTS))
    P = resp.problem.loc.n_parts
    solo = decompose.solo_policy(resp.problem.loc, resp.problem.weights[1])
    msgs = team_policies("expert,learner,learner", 0)
    rng = np.random.default_rng(5)
    for i, msg in zip(team.learners, msgs, strict=True):
        beh, old = TeamLearnerBehaviour(msg.neighbours, team.lanes), TeamLearnerBehaviour(msg.neighbours, team.lanes)
        beh.set_team_policy(msg)
        old.set_team_policy(TeamPolicy(learner=msg.learner, neighbours=msg.neighbours, parts=P, actions=msg.actions))
        nbrs = team.neighbours(i)
        seen = set()
        for _ in range(300):
            parts = [int(rng.integers(P)) for _ in range(team.n)]
            done = [int(rng.integers(2)) for _ in nbrs]
            states = {r: (team.robots[r].lane, *task.robot_part_of(parts[r])[1:], 0) for r in range(team.n)}
            for k, d in zip(nbrs, done, strict=True):
                states[k] = (*states[k][:4], d)
            beh.set_expert(tuple(v for k in nbrs for v in states[k]))
            old.set_expert(tuple(v for k in nbrs for v in states[k]))
            working = [k for k, d in zip(nbrs, done, strict=True) if not d]
            if len(working) == len(nbrs):
                want = int(resp.actions(i, {r: np.array([parts[r]]) for r in range(team.n)}, np.array([0]))[0])
            elif working:
                want = int(resp.pairs[(i, working[0])].br.policy[(parts[working[0]] * P + parts[i]) * 2])
            else:
                want = int(solo[parts[i] * 2])
            assert beh.choose(states[i]) == want, (i, done, parts)  # type: ignore[arg-type]
            main = int(resp.actions(i, {r: np.array([parts[r]]) for r in range(team.n)}, np.array([0]))[0])
            assert old.choose(states[i]) == main  # type: ignore[arg-type]
            seen.add(tuple(done))
        assert len(seen) == 2 ** len(nbrs)
    bad = TeamPolicy(learner="learner2", neighbours=("learner1",), parts=P, actions=msgs[1].actions, fallbacks=b"\x00")
    with pytest.raises(ValueError, match="fallback"):
        TeamLearnerBehaviour(("learner1",), team.lanes).set_team_policy(bad)


@pytest.mark.integration
def test_an_expert_and_two_learners_sort_every_debris(
    hub: Settings, spawn: Callable[..., subprocess.Popen[bytes]], tmp_path: Path
) -> None:
    text = "expert,learner,learner"
    team = parse_team(text)
    names = team.names
    node = Node("test_team", hub)
    k = node.keys
    watch = TeamWatch(node, names)
    pubs = {n: node.publisher(k.planner_team_policy(n)) for n in names if n != "expert"}
    env = child_env(hub)
    try:
        spawn(procs.python_module("sim_host", "--team", text, "--n-debris", str(N_DEBRIS)), env=env, log="sim.log")
        spawn(procs.python_module("services.nodes.observer", "--target", ",".join(names)), env=env, log="obs.log")
        for r in team.robots:
            argv = ["--robot", r.name, "--role", r.role, "--seed", "1"]
            if r.is_learner:
                argv += ["--watch", ",".join(names[j] for j in team.neighbours(team.index(r.name)))]
            spawn(procs.python_module("robots.controller", *argv), env=env, log=f"{r.name}.log")

        def logs() -> str:
            return log_tails(tmp_path, ("sim.log", "obs.log", *(f"{n}.log" for n in names)))

        assert wait_for(lambda: len(node.alive(k.alive_controller_all, timeout=0.5)) == 3, 120), logs()
        assert wait_for(lambda: len(node.alive(k.alive_observer_all, timeout=0.5)) == 3, 60), logs()
        episode = reset_team(node, team, N_DEBRIS)
        policies = team_policies(text, episode)

        def received() -> bool:
            for p in policies:
                pubs[p.learner].put(p)
            return all("team policy received" in (tmp_path / f"{p.learner}.log").read_text() for p in policies)

        assert wait_for(received, 30, interval=0.5), logs()
        start_clock(node)
        assert wait_for(lambda: watch.all_idle(episode), 240), logs()
        mine = watch.events_of(episode)
        sorted_ = [e for e in mine if e.kind == "sorted"]
        assert len(sorted_) == N_DEBRIS and all(e.correct for e in sorted_), mine
        assert not [e for e in mine if e.kind in ("trial_end", "controller_timeout")], mine
        grasped = {e.robots[0] for e in mine if e.kind == "grasp"}
        assert "learner2" in grasped and len(grasped) >= 2, mine  # learner2's table: only the learners reach it
    finally:
        node.close()


@pytest.mark.integration
def test_apprentice_run_of_a_team_of_three(tmp_path: Path, namespace: str) -> None:
    """``apprentice run --team expert,learner,learner`` on 2 debris: every phase, one process per
    robot under the launcher, the team planner's IRL, counts and decomposed best response."""
    import json

    from tests.conftest import ROOT, free_port

    out = tmp_path / "team3"
    hub = f"tcp/127.0.0.1:{free_port()}"
    argv = [sys.executable, "-m", "services.cli", "run", "--hub", hub, "--namespace", namespace, "--no-progress"]
    argv += ["--team", "expert,learner,learner", "--trials", "1", "--n-debris", "2", "--episodes", "100"]
    argv += ["--out", str(out), "--json", "--no-record"]
    r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads(r.stdout.strip().splitlines()[-1])
    assert m["team_spec"] == "expert,learner,learner"
    assert [(x["name"], x["lane"]) for x in m["robots"]] == [("expert", 3), ("learner1", 2), ("learner2", 1)]
    assert m["expert"]["sorted_correct"] == [2] and m["expert"]["learner_actions"] == [0]
    assert m["team"]["sorted_correct"] == [2] and m["team"]["disasters"] == 0
    assert m["team"]["best_response_s"][0] > 0 and m["irl"]["policy_divergence_pct"][0] is not None
    assert list(m["team"]["return_by_expert"][0]) == ["expert"] and list(m["expert"]["return_by_expert"][0]) == [
        "expert"
    ]
    assert set(m["foreign_commands"]) == {"expert", "learner1", "learner2"} and not any(m["foreign_commands"].values())
    logs = out / "logs"
    assert "team policy received" in (logs / "learner1.log").read_text()
    assert "team policy received" in (logs / "learner2.log").read_text()
    assert "team best response" in (logs / "planner.log").read_text()
