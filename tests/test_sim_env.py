"""SimDebrisEnv (services.envs.sim_env) against the real stack: sim_host, the controllers and the
observer as separate processes over Zenoh on loopback, PyBullet physics - nothing mocked."""

from __future__ import annotations

import gc
import os
import signal
import time
import warnings
from typing import Any

import numpy as np
import pytest

pytest.importorskip("gymnasium")

import gymnasium as gym
from gymnasium.utils.env_checker import check_env

from protocols import messages as m
from protocols import task
from protocols.node import Node
from protocols.session import Settings
from services.envs.sim_env import ENV_ID, FORK_NOTE, SimDebrisEnv, SimEnvError
from services.run.launcher import ManifestError

A = task.A


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _wait_gone(pids: list[int], timeout: float = 30.0) -> list[int]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.1)
    return [p for p in pids if _alive(p)]


def _children() -> list[int]:
    """Processes whose parent is this one (from /proc)."""
    me, out = os.getpid(), []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = open(f"/proc/{d}/stat").read()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == me:
                out.append(int(d))
    return out


def _joint(info: dict[str, Any]) -> int:
    e, s = info["expert_state"], info["state"]
    return task.joint_index((*e[:4], *s[:4], s[4]))


def test_check_env_and_an_episode_beside_the_expert(tmp_path: Any) -> None:
    """check_env passes without a warning; the observation is the joint state the learner acts on
    and follows its actions (goto_pickup: row 6 -> 5); extending at the pickup row beside the
    expert's arm is the thesis's disaster, a hard lock that the physics decides and the episode
    ends on; the same seed and actions give the same episode, step for step."""
    env = SimDebrisEnv(log_dir=str(tmp_path / "logs"), render_mode="ansi")
    try:
        assert env.observation_space.n == task.N_JOINT_STATES and env.action_space.n == task.N_ACTIONS
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env, skip_render_check=True)  # one stack: the render checks would launch more
        assert [str(w.message) for w in caught] == []

        runs = []
        for _ in range(2):
            obs, info = env.reset(seed=3)
            assert info["world_seed"] == 3
            assert info["state"] == task.start_state(2) and info["expert_state"][:2] == (3, 6)
            assert obs == _joint(info)
            run: list[Any] = [(obs, info)]
            obs1, r1, te1, tr1, info1 = env.step(A["goto_pickup"])
            assert (info1["action"], info1["status"]) == ("goto_pickup", "succeeded")
            assert info1["state"][:2] == (2, 5) and info1["tick"] > info["tick"]  # one row toward the table
            assert obs1 == _joint(info1) and r1 == -0.5 and not (te1 or tr1)
            run.append((obs1, r1, te1, tr1, info1))
            text = env.render()
            assert text is not None and "learner x=2 y=5" in text and "last=goto_pickup (succeeded)" in text
            obs2, r2, te2, tr2, info2 = env.step(A["extend"])
            assert info2["hard_lock"] and te2 and not tr2  # both arms over the shared table
            assert info2["state"][:4] == (2, 5, task.H_NONE, task.ARM_EXTENDED)
            run.append((obs2, r2, te2, tr2, info2))
            _, _, te3, _, info3 = env.step(A["goto_green"])  # nothing moves a locked robot
            assert te3 and info3["status"] == "failed" and info3["state"] == info2["state"]
            assert info3["tick"] == info2["tick"] + 1
            runs.append(run)
        assert runs[0] == runs[1]
        obs_next, info_next = env.reset()  # the next world, as apprentice run's next trial
        assert info_next["world_seed"] == 4 and obs_next == _joint(info_next)
    finally:
        env.close()


def _step(env: SimDebrisEnv, name: str) -> tuple[int, float, bool, dict[str, Any]]:
    o, r, te, tr, inf = env.step(A[name])
    assert o == task.state_index(inf["state"]) and not tr
    return int(o), float(r), te, inf


def test_alone_sorts_a_debris_and_the_processes_end_when_collected(tmp_path: Any) -> None:
    """The learner alone (expert parked), Discrete(216): the designer's sort - goto_pickup,
    extend, pickup, close, gotos to the bin of the colour it holds, extend, drop - done by the
    real skills; every observation follows its action, the drop at the right bin earns
    weights . features = 10 - 0.5, and with the one debris gone the episode terminates. Then the
    env is dropped without close(): garbage collection ends every process."""
    env = SimDebrisEnv(expert=False, n_debris=1, log_dir=str(tmp_path / "logs"))
    assert env.observation_space.n == task.N_STATES
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    obs, info = env.reset(seed=1)
    assert obs == task.state_index(info["state"]) and info["state"] == task.start_state(2)
    assert "expert_state" not in info
    with pytest.raises(ValueError, match="action 8"):
        env.step(8)

    _, r, _, info = _step(env, "goto_pickup")
    assert info["state"][1] == 5 and r == -0.5
    _, _, _, info = _step(env, "extend")
    assert info["state"][3] == task.ARM_EXTENDED
    for _ in range(3):  # a grasp may slip; the table holds its debris until one holds
        _, _, _, info = _step(env, "pickup")
        if info["state"][2] != task.H_NONE:
            break
    hand = info["state"][2]
    assert hand in (task.H_RED, task.H_GREEN) and info["state"][4] == task.IS_EMPTY  # its own view: table empty
    _, _, _, info = _step(env, "close")
    assert info["state"][3] == task.ARM_CLOSED
    p = task.DEFAULT_PARAMS
    goto, row = ("goto_red", p.red_row) if hand == task.H_RED else ("goto_green", p.green_row)
    while info["state"][1] != row:
        before = info["state"][1]
        _, _, _, info = _step(env, goto)
        assert info["state"][1] == before - 1  # one row toward the bin, as the MDP says
    _step(env, "extend")
    _, r, terminated, info = _step(env, "drop")
    assert (info["status"], r, terminated) == ("succeeded", 9.5, True)
    assert info["state"][2] == task.H_NONE

    intruder = Node("intruder", Settings(namespace=env.node.keys.ns, connect=(env.hub,), listen=("tcp/127.0.0.1:0",)))
    try:  # on the env's hub, only the env's session resets the sim
        # a session that has just opened reaches the sim once gossip brings its route: ask until it answers
        deadline, reps = time.monotonic() + 10.0, []
        while not reps and time.monotonic() < deadline:
            reps = intruder.query(intruder.keys.reset, m.ResetRequest(seed=0), m.ResetReply, timeout=2.0)
        assert [(r.ok, r.detail) for r in reps] == [(False, "refused")]  # and nothing else
    finally:
        intruder.close()

    pids = list(env.pids.values())
    assert len(pids) == 2 and all(_alive(p) for p in pids)  # sim_host and the learner's controller
    del env
    gc.collect()
    assert _wait_gone(pids) == []


def test_bad_arguments_name_the_argument_and_launch_nothing() -> None:
    cases: list[tuple[dict[str, Any], str]] = [
        ({"n_debris": 0}, "n_debris"),
        ({"max_steps": 0}, "max_steps"),
        ({"step_timeout": float("nan")}, "step_timeout"),
        ({"physics_dt": 0.5}, "physics_dt"),
        ({"expert": "yes"}, "expert"),
        ({"expert_weights": "1,2"}, "expert_weights"),
        ({"weights": "1,2,3"}, "weights"),
        ({"render_mode": "human"}, "render_mode"),
        ({"bogus": 1}, "bogus"),
    ]
    for kw, name in cases:
        t0 = time.monotonic()
        with pytest.raises(ValueError, match=name):
            SimDebrisEnv(**kw)
        assert time.monotonic() - t0 < 1.0, kw  # refused before any process started
    with pytest.raises(ManifestError, match=r"nowhere\.toml: run manifest not found"):
        SimDebrisEnv(manifest="/nowhere.toml")


def test_a_dead_controller_is_an_error_naming_it_and_close_ends_the_rest(tmp_path: Any) -> None:
    """The learner's controller killed mid-episode: the next step raises SimEnvError naming the
    failed service and the logs, not a hang; close() ends every other process, twice is fine, and
    a closed env refuses to reset."""
    made = gym.make(ENV_ID, expert=False, n_debris=1, step_timeout=30.0, log_dir=str(tmp_path / "logs"))
    env = made.unwrapped
    assert isinstance(env, SimDebrisEnv) and env.config.n_debris == 1  # the registration passes options on
    try:
        made.reset(seed=2)
        pids = env.pids
        os.kill(pids["learner"], signal.SIGKILL)
        t0 = time.monotonic()
        with pytest.raises(SimEnvError, match=r"a service failed: .*learner.*\(logs in"):
            made.step(A["goto_pickup"])
        assert time.monotonic() - t0 < 20.0
    finally:
        made.close()
    assert _wait_gone(list(pids.values())) == []
    made.close()
    with pytest.raises(RuntimeError, match="closed"):
        env.reset(seed=0)


def test_a_start_that_fails_leaves_no_process(tmp_path: Any) -> None:
    """Not ready in time: SimEnvError says so and where the logs are, and every process it had
    started has ended by then."""
    before = set(_children())
    with pytest.raises(SimEnvError, match=r"did not start: .*logs in"):
        SimDebrisEnv(expert=False, start_timeout=0.2, log_dir=str(tmp_path / "logs"))
    assert (tmp_path / "logs" / "sim.log").exists()  # sim_host had been started
    assert set(_children()) - before == set()


def test_the_agent_role_subscribes_to_its_actions_and_alone_to_nothing_of_the_expert() -> None:
    from protocols.keys import Keys
    from protocols.service import UsageError
    from robots.controller import build_parser, check_args, subscription_keys

    k = Keys("t")
    agent = subscription_keys(k, "learner", "agent")
    assert k.robot_action("learner") in agent and k.mdp_state("expert") in agent
    alone = subscription_keys(k, "learner", "agent", alone=True)
    assert k.robot_action("learner") in alone and not [key for key in alone if "expert" in key]
    assert not [key for key in subscription_keys(k, "expert", "expert") if "action" in key or "learner" in key]
    args = build_parser().parse_args(["--robot", "learner", "--role", "learner", "--alone"])
    with pytest.raises(UsageError, match="--alone"):
        check_args(args)


def test_two_launches_give_the_same_episode(tmp_path: Any) -> None:
    """Reproducible across processes, not only within one stack: two envs launched one after the
    other, the same seed and the same random actions (locks, failed preconditions and all) give
    the same observations, rewards, ends and infos - though the second caller stops to think for
    longer than any of the stack's default timeouts (2 s) in the middle: the world waits."""
    runs = []
    for k in range(2):
        env = SimDebrisEnv(n_debris=3, log_dir=str(tmp_path / f"logs{k}"))
        try:
            actions = np.random.default_rng(5).integers(0, 8, 20)
            run: list[Any] = [env.reset(seed=7)]
            for i, a in enumerate(actions):
                if k == 1 and i == 3:
                    time.sleep(2.5)
                run.append(env.step(int(a)))
                if run[-1][2] or run[-1][3]:
                    run.append(env.reset())
        finally:
            env.close()
        runs.append(run)
    assert runs[0] == runs[1]
    assert len({r[4]["tick"] for r in runs[0] if len(r) == 5}) > 10  # the actions did run


def _construct(q: Any) -> None:
    try:
        SimDebrisEnv(expert=False, n_debris=1).close()
        q.put("constructed")
    except SimEnvError as e:
        q.put(str(e))


def test_vector_envs_in_spawned_workers_and_a_fork_says_why_not(tmp_path: Any) -> None:
    """gymnasium's AsyncVectorEnv with spawned workers: one stack per worker, the same seed the
    same observations. Zenoh does not survive fork, so a worker forked from a process that had an
    env says so at once (and how to start it instead) rather than waiting 120 s for its services."""
    import multiprocessing

    SimDebrisEnv(expert=False, n_debris=1, log_dir=str(tmp_path / "parent")).close()
    ctx = multiprocessing.get_context("fork")
    q = ctx.Queue()
    child = ctx.Process(target=_construct, args=(q,))
    child.start()
    child.join(30.0)
    assert child.exitcode == 0
    assert "does not survive fork" in q.get(timeout=5.0) and "spawn" in FORK_NOTE

    vec = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="async", vector_kwargs={"context": "spawn"}, expert=False)
    try:
        obs, _ = vec.reset(seed=[4, 4])
        assert obs.tolist() == [task.state_index(task.start_state(2))] * 2
        obs, rew, _, _, _ = vec.step(np.array([A["goto_pickup"], A["extend"]]))
        assert [task.state_of(int(o))[1] for o in obs] == [5, 6] and rew.tolist() == [-0.5, -0.5]
    finally:
        vec.close()


def test_a_hub_port_taken_in_between_is_replaced(monkeypatch: pytest.MonkeyPatch, tmp_path: Any) -> None:
    """The hub's port is free when chosen, but another process may take it before the launcher
    listens there: the env then starts on another one."""
    import socket

    from services.envs import sim_env

    taken = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    endpoints = iter([f"tcp/127.0.0.1:{taken.getsockname()[1]}"])
    real = sim_env.free_endpoint
    monkeypatch.setattr(sim_env, "free_endpoint", lambda: next(endpoints, None) or real())
    try:
        env = SimDebrisEnv(expert=False, n_debris=1, log_dir=str(tmp_path / "logs"))
        try:
            assert env.hub != f"tcp/127.0.0.1:{taken.getsockname()[1]}"
            assert "cannot open the launcher's zenoh session" in (tmp_path / "logs" / "launcher.log").read_text()
            obs, _ = env.reset(seed=0)
            assert obs == task.state_index(task.start_state(2))
        finally:
            env.close()
    finally:
        taken.close()
