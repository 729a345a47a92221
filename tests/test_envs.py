"""The Gymnasium and PettingZoo environments of the debris task (services.envs)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

pytest.importorskip("gymnasium")
pytest.importorskip("pettingzoo")

from protocols import task
from services import cli
from services.envs import check
from services.envs.debris import DebrisEnv
from services.envs.team import TeamEnv, expert_policy_of

W = np.asarray(task.TRUE_WEIGHTS)


# ---------------------------------------------------------------- API checkers


def test_gymnasium_check_env_passes_without_warnings() -> None:
    ok, err, warned = check._run_check(check.gymnasium_check)
    assert err is None
    assert warned == []
    assert ok


@pytest.mark.parametrize("expert", ["agent", "policy"])
def test_parallel_api_test_passes_without_warnings(expert: str) -> None:
    ok, err, warned = check._run_check(lambda: check.parallel_check(expert))  # type: ignore[arg-type]
    assert err is None
    assert warned == []
    assert ok


def test_agents_and_spaces() -> None:
    both = TeamEnv(expert="agent")
    alone = TeamEnv(expert="policy")
    assert both.possible_agents == ["expert", "learner"]
    assert alone.possible_agents == ["learner"]
    for env in (both, alone):
        for a in env.possible_agents:
            assert env.observation_space(a).n == task.N_JOINT_STATES == 23_328
            assert env.action_space(a).n == task.N_ACTIONS
    env1 = DebrisEnv()
    assert env1.observation_space.n == 216 and env1.action_space.n == 8


# ---------------------------------------------------------------- seeding


def _debris_run(seed: int, n: int = 300) -> list[tuple[int, float, bool, bool]]:
    env = DebrisEnv()
    actions = np.random.default_rng(123).integers(0, 8, n)
    env.reset(seed=seed)
    out = []
    for a in actions:
        s, r, te, tr, _ = env.step(int(a))
        out.append((s, float(r), te, tr))
        if te or tr:
            env.reset()
    return out


def _team_run(seed: int, expert: str, n: int = 300) -> list[tuple[int, float, bool]]:
    env = TeamEnv(expert=expert)  # type: ignore[arg-type]
    rng = np.random.default_rng(7)
    env.reset(seed=seed)
    out = []
    for _ in range(n):
        if not env.agents:
            env.reset()
        obs, rew, _, _, info = env.step({a: int(rng.integers(8)) for a in env.agents})
        out.append((obs["learner"], rew["learner"], info["learner"]["collision"]))
    return out


def test_seeding_reproduces_the_trajectory() -> None:
    assert _debris_run(5) == _debris_run(5)
    assert _debris_run(5) != _debris_run(6)
    for expert in ("agent", "policy"):
        assert _team_run(5, expert) == _team_run(5, expert)
        assert _team_run(5, expert) != _team_run(6, expert)


# ---------------------------------------------------------------- rewards and transitions


def test_red_drop_at_the_red_bin() -> None:
    env = DebrisEnv()
    red_at_red_bin = (3, task.DEFAULT_PARAMS.red_row, task.H_RED, task.ARM_EXTENDED, task.NOT_EMPTY)
    _, info = env.reset(seed=0, options={"state": red_at_red_bin})
    assert info["state"] == red_at_red_bin
    _, r, terminated, truncated, info = env.step(task.DROP)
    # red_in_red (+10) and the action penalty (-0.5) fire
    assert r == pytest.approx(10.0 - 0.5)
    assert info["state"] == (3, task.DEFAULT_PARAMS.red_row, task.H_NONE, task.ARM_EXTENDED, task.NOT_EMPTY)
    assert not terminated and not truncated
    # a noop is free; a red drop at the green bin costs
    env.reset(options={"state": red_at_red_bin})
    assert env.step(task.NOOP)[1] == 0.0
    env.reset(options={"state": (3, task.DEFAULT_PARAMS.green_row, task.H_RED, task.ARM_EXTENDED, 0)})
    assert env.step(task.DROP)[1] == pytest.approx(-10.0 - 0.5)


def test_reward_table_is_weights_dot_features_everywhere() -> None:
    w = (1.0, 2.0, -3.0, -4.0, -0.25)
    env = DebrisEnv(weights=w)
    for s in range(task.N_STATES):
        st = task.state_of(s)
        for a in range(task.N_ACTIONS):
            expected = float(np.dot(w, task.features(st, a)))
            assert env.tables.R[s, a] == pytest.approx(expected)
            env.reset(options={"state": s})
            assert env.step(a)[1] == pytest.approx(expected)


def test_tables_match_the_designer_model() -> None:
    env = DebrisEnv()
    t = env.tables
    for s in range(task.N_STATES):
        for a in range(task.N_ACTIONS):
            row = s * task.N_ACTIONS + a
            n = int(t.n_outcomes[row])
            probs = np.diff(np.concatenate([[0.0], t.cum_probs[row, :n]]))
            got = dict(zip(t.next_states[row, :n].tolist(), probs.tolist(), strict=True))
            want = {task.state_index(ns): p for p, ns in task.transitions(task.state_of(s), a)}
            assert got.keys() == want.keys()
            for k in want:
                assert got[k] == pytest.approx(want[k], abs=1e-12)


def test_sampled_pickup_frequencies() -> None:
    env = DebrisEnv()
    start = (3, 5, task.H_NONE, task.ARM_EXTENDED, task.NOT_EMPTY)
    env.reset(seed=11)
    counts: dict[int, int] = {}
    n = 20_000
    for _ in range(n):
        env.reset(options={"state": start})
        s2 = env.step(task.PICKUP)[0]
        counts[s2] = counts.get(s2, 0) + 1
    for p, ns in task.transitions(start, task.PICKUP):
        f = counts.get(task.state_index(ns), 0) / n
        assert abs(f - p) < 5 * math.sqrt(p * (1 - p) / n) + 1e-3, (ns, f, p)


def test_termination_and_truncation() -> None:
    policy = expert_policy_of(task.DEFAULT_PARAMS, task.TRUE_WEIGHTS)
    env = DebrisEnv(render_mode="ansi")
    s, _ = env.reset(seed=3)
    assert s == task.state_index(task.start_state(3))
    ret, steps = 0.0, 0
    while True:
        s, r, te, tr, info = env.step(int(policy[s]))
        ret, steps = ret + float(r), steps + 1
        if te or tr:
            break
    assert te and not tr
    assert info["state"][2] == task.H_NONE and info["state"][4] == task.IS_EMPTY
    assert ret > 0.0 and steps < 500
    text = env.render()
    assert isinstance(text, str) and "\n" not in text and "table=empty" in text
    idle = DebrisEnv(max_steps=10)
    idle.reset(seed=0)
    for k in range(10):
        _, _, te, tr, _ = idle.step(task.NOOP)
        assert not te and tr == (k == 9)


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="action_penalty"):
        DebrisEnv(weights=(10.0, 10.0, -10.0, -10.0, float("nan")))
    with pytest.raises(ValueError, match="weights"):
        DebrisEnv(weights=(1.0, 2.0))
    with pytest.raises(ValueError, match="learner_weights"):
        TeamEnv(learner_weights="1,2,x,4,5")
    with pytest.raises(ValueError, match=r"expert_weights.*green_in_red"):
        TeamEnv(expert_weights=(1.0, 1.0, 1.0, float("inf"), 1.0))
    with pytest.raises(ValueError, match="p_collision"):
        TeamEnv(p_collision=1.5)
    with pytest.raises(ValueError, match="expert"):
        TeamEnv(expert="robot")  # type: ignore[arg-type]
    env = DebrisEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(8)
    with pytest.raises(RuntimeError, match="reset"):
        DebrisEnv().step(0)


# ---------------------------------------------------------------- the team


S_I_STATE = (3, 5, task.H_NONE, task.ARM_EXTENDED, 2, 5, task.H_NONE, task.ARM_EXTENDED, task.NOT_EMPTY)


def test_collisions_in_s_i_at_p_collision() -> None:
    p = 0.95
    env = TeamEnv(expert="policy", p_collision=p, collision_penalty=-20.0)
    assert task.is_interaction(S_I_STATE)
    env.reset(seed=2024)
    n = 4000
    hits = 0
    for k in range(n):
        a_l = task.action_index(task.INTERACTION_ACTIONS[k % len(task.INTERACTION_ACTIONS)])
        obs, _ = env.reset(options={"state": S_I_STATE})
        j = obs["learner"]
        obs, rew, _, _, info = env.step({"learner": a_l})
        s_l = task.split_joint(S_I_STATE)[1]
        r_l = float(np.dot(W, task.features(s_l, a_l)))
        if info["learner"]["collision"]:
            hits += 1
            assert obs["learner"] == j  # nothing moves
            assert rew["learner"] == pytest.approx(r_l - 20.0)
        else:
            assert rew["learner"] == pytest.approx(r_l)
    # fixed seed: deterministic; 5 sigma is 0.017
    assert abs(hits / n - p) < 0.02


def test_no_collision_for_gotos_or_outside_s_i() -> None:
    env = TeamEnv(expert="agent", p_collision=1.0)
    env.reset(seed=1)
    for a_l in (task.GOTO_PICKUP, task.GOTO_RED, task.GOTO_GREEN):
        env.reset(options={"state": S_I_STATE})
        _, _, _, _, info = env.step({"expert": task.NOOP, "learner": a_l})
        assert not info["learner"]["collision"]
    outside = (3, 6, task.H_NONE, task.ARM_EXTENDED, 2, 5, task.H_NONE, task.ARM_EXTENDED, task.NOT_EMPTY)
    assert not task.is_interaction(outside)
    for a_l in range(task.N_ACTIONS):
        env.reset(options={"state": outside})
        _, _, _, _, info = env.step({"expert": task.NOOP, "learner": a_l})
        assert not info["learner"]["collision"]
    # certain collision: both robots pay the penalty, on top of their own reward
    env.reset(options={"state": S_I_STATE})
    _, rew, _, _, info = env.step({"expert": task.NOOP, "learner": task.NOOP})
    assert info["expert"]["collision"]
    assert rew == {"expert": -20.0, "learner": -20.0}


def test_shared_table_and_termination() -> None:
    params = task.TaskParams(n_debris=1, p_pick=1.0)
    env = TeamEnv(expert="agent", params=params)
    start = (3, 6, task.H_NONE, task.ARM_CLOSED, 2, 5, task.H_NONE, task.ARM_EXTENDED, task.NOT_EMPTY)
    env.reset(seed=0, options={"state": start})
    _, _, te, _, info = env.step({"expert": task.NOOP, "learner": task.PICKUP})
    j = info["expert"]["state"]
    assert j[8] == task.IS_EMPTY and j[6] != task.H_NONE  # the learner's pickup emptied the table for both
    assert not te["learner"]
    _, _, te, _, _ = env.step({"expert": task.NOOP, "learner": task.DROP})
    assert te == {"expert": True, "learner": True}
    assert env.agents == []


def test_policy_mode_plays_the_optimal_expert() -> None:
    env = TeamEnv(expert="policy", render_mode="ansi")
    pol = expert_policy_of(task.DEFAULT_PARAMS, task.TRUE_WEIGHTS)
    assert env.expert_policy is not None and np.array_equal(env.expert_policy, pol)
    obs, _ = env.reset(seed=9)
    assert obs["learner"] == task.joint_index(env.start)
    steps = 0
    while env.agents:
        before = env.decoded()
        _, _, te, tr, info = env.step({"learner": task.NOOP})
        assert info["learner"]["expert_action"] == pol[task.state_index(task.split_joint(before)[0])]
        steps += 1
    assert te["learner"] and not tr["learner"]  # the expert alone finishes the task
    assert "expert[" in str(env.render())


# ---------------------------------------------------------------- the command


def test_env_check_command_json(capsys: pytest.CaptureFixture[str]) -> None:
    """The whole command: the sim env's check_env runs against the stack it launches."""
    rc = cli.main(["env", "check", "--json", "--seconds", "0.2", "--sim-steps", "10"])
    out = capsys.readouterr().out
    assert rc == 0
    fig = json.loads(out)
    for key in ("gymnasium_check_env", "parallel_api_test", "tabular_steps_per_s", "sim_env_check"):
        assert key in fig
    assert fig["gymnasium_check_env"] is True and fig["parallel_api_test"] is True
    assert fig["sim_env_check"] is True, (fig["errors"], fig["warnings"])
    assert fig["sim_env_check_expert"] is True and fig["sim_env_check_alone"] is True
    assert fig["sim_env_steps"] == 10 and fig["sim_env_steps_per_s"] > 0 and fig["sim_env_rtf"] > 0
    assert fig["tabular_steps_per_s"] > 10_000
    assert "gymnasium" in fig["versions"] and "cpus" in fig["machine"]


def test_env_check_no_sim(capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(["env", "check", "--json", "--seconds", "0.2", "--no-sim"])
    fig = json.loads(capsys.readouterr().out)
    assert rc == 0 and fig["ok"] is True
    assert fig["sim_env_check"] is None and "--no-sim" in fig["sim_env_note"]  # skipped, not failed
    assert cli.main(["env", "check", "--sim-steps", "0"]) == 2
    assert "--sim-steps" in capsys.readouterr().err


# ---------------------------------------------------------------- a team of any size


@pytest.mark.parametrize(
    ("team", "expert"), [("expert,learner,learner", "policy"), ("learner,expert,learner", "agent")]
)
def test_team_spec_env_passes_the_parallel_api_test(team: str, expert: str) -> None:
    from pettingzoo.test import parallel_api_test

    from services.envs.team import TeamSpecEnv

    env = TeamSpecEnv(team, expert=expert)  # type: ignore[arg-type]
    ok, err, warned = check._run_check(lambda: parallel_api_test(env, num_cycles=300))
    assert err is None and warned == [] and ok


def test_team_spec_env_plays_the_decomposed_best_response() -> None:
    """The learners of a team of four play their decomposition tables on their observations (the
    neighbourhood index): the team sorts every debris, never collides, and finishes sooner than
    the expert alone in the same env."""
    from protocols.team import parse_team
    from services.envs.team import TeamSpecEnv
    from services.nodes.planner import decompose as D

    team = parse_team("expert,learner,learner,learner")
    resp = D.decomposed_best_response(D.problem(team, W))
    tables = {team.names[i]: resp.table(i) for i in team.learners}
    env = TeamSpecEnv(team, render_mode="ansi")
    assert env.possible_agents == ["learner1", "learner2", "learner3"]
    assert env.observation_space("learner1").n == 36**3 * 2 and env.observation_space("learner3").n == 36**2 * 2
    obs, _ = env.reset(seed=4)
    steps = collisions = 0
    while env.agents:
        obs, _, term, trunc, info = env.step({a: int(tables[a][o]) for a, o in obs.items()})
        steps += 1
        first = next(iter(info.values()))
        collisions += len(first["collisions"])
    assert any(term.values()) and not any(trunc.values()) and collisions == 0
    assert env.state()[-1] == task.IS_EMPTY and isinstance(env.render(), str)
    alone = TeamSpecEnv("expert", expert="agent")
    alone_obs, _ = alone.reset(seed=4)
    pol = D.solo_policy(D.local_model(), W)
    n_alone = 0
    while alone.agents:
        alone_obs, *_ = alone.step({"expert": int(pol[alone_obs["expert"]])})
        n_alone += 1
    assert steps < 0.6 * n_alone


def test_team_spec_env_bad_input() -> None:
    from protocols.team import TeamError
    from services.envs.team import TeamSpecEnv

    with pytest.raises(TeamError, match="unknown role"):
        TeamSpecEnv("expert,boss")
    env = TeamSpecEnv("expert,learner")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="no action for agent"):
        env.step({})
