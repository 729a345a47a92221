"""MaxEnt IRL: the exact gradient, recovery on small MDPs, the debris targets, bad
demonstrations; ILE and policy divergence."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from protocols import task
from services.nodes.planner import irl, measures, solve
from services.nodes.planner import mdp as M


def chain(gamma: float) -> M.MDP:
    """Four states in a line and a 'done' state 4; actions left / right / stay; features:
    delivered (stay in state 3, which ends the task) and moving (left or right). Like the
    debris task, the finished state is absorbing and staying there has no features.

    (s, left):  0.8 -> max(s-1, 0), 0.2 -> s        for s in 0..3
    (s, right): 0.8 -> min(s+1, 3), 0.2 -> s        for s in 0..3
    (s, stay):  1.0 -> s for s in 0..2;  (3, stay): 1.0 -> 4 (delivered)
    (4, any):   1.0 -> 4
    """
    S, A = 5, 3
    T = np.zeros((S, A, S))
    for s in range(4):
        T[s, 0, max(s - 1, 0)] += 0.8
        T[s, 0, s] += 0.2
        T[s, 1, min(s + 1, 3)] += 0.8
        T[s, 1, s] += 0.2
        T[s, 2, s] = 1.0
    T[3, 2] = 0.0
    T[3, 2, 4] = 1.0
    T[4, :, 4] = 1.0
    phi = np.zeros((S, A, 2))
    phi[3, 2, 0] = 1.0
    phi[:, :2, 1] = 1.0
    return M.from_dense(T, phi, gamma, p0=np.eye(S)[0], true_weights=np.array([1.0, -0.1]))


def rollouts(m: M.MDP, policy: np.ndarray, starts: list[int], rng: np.random.Generator) -> list:
    """Play ``policy`` from each start until the done state 4."""
    Td = m.dense_T()
    out = []
    for s0 in starts:
        s, traj = s0, []
        while s != 4:
            a = int(policy[s])
            traj.append((s, a))
            s = int(rng.choice(m.n_states, p=Td[s, a]))
        out.append(traj)
    return out


@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.9])
@pytest.mark.parametrize("truncated", [[False] * 3, [True] * 3, [False, True, True]])
def test_gradient_matches_finite_differences(gamma: float, truncated: list[bool], rng: np.random.Generator) -> None:
    """Complete demonstrations, prefixes, and both together."""
    S, A, K = 4, 3, 3
    T = rng.dirichlet(np.ones(S), size=(S, A))
    phi = rng.normal(size=(S, A, K))
    m = M.from_dense(T, phi, gamma)
    trajs = [[(int(rng.integers(S)), int(rng.integers(A))) for _ in range(6)] for _ in range(3)]
    demos = irl.empirical_statistics(m, irl.validate_trajectories(m, trajs), truncated)
    obj = irl.Objective(m, demos, l2=0.05, tol=1e-13)
    theta = rng.normal(size=K)
    _, grad = obj(theta)
    h = 1e-5
    fd = np.array([(obj(theta + h * e)[0] - obj(theta - h * e)[0]) / (2 * h) for e in np.eye(K)])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-7)


def test_empirical_counts_are_discounted_per_trajectory() -> None:
    m = chain(0.5)
    # trajectory 0: (2, right), (3, stay) -> moving 1, delivered 0.5; trajectory 1: (0, left) twice -> moving 1.5
    d = irl.empirical_statistics(m, irl.validate_trajectories(m, [[(2, 1), (3, 2)], [(0, 0), (0, 0)]]))
    f, p0 = d.f_emp, d.p0
    np.testing.assert_allclose(f, [0.5 / 2, 2.5 / 2])
    np.testing.assert_allclose(p0, [0.5, 0.0, 0.5, 0.0, 0.0])


def test_a_prefix_enters_by_its_own_likelihood() -> None:
    """By hand on the chain (gamma 0.5): the prefix (2, right), (3, stay) has weights 1, 0.5 and
    the signed start measure nu = e2 - 0.5 T[2, right] + 0.5 (e3 - 0.5 T[3, stay]) =
    (0, 0, 0.9, 0.1, -0.25); its objective is -sum_t gamma^t log pi(a_t | s_t)."""
    m = chain(0.5)
    d = irl.empirical_statistics(m, irl.validate_trajectories(m, [[(2, 1), (3, 2)]]), [True])
    np.testing.assert_allclose(d.nu, [0.0, 0.0, 0.9, 0.1, -0.25])
    np.testing.assert_allclose(d.prefix_w, [1.0, 0.5])
    np.testing.assert_allclose(d.p0, 0.0)
    np.testing.assert_allclose(d.f_emp, [0.5, 1.0])
    np.testing.assert_allclose(d.f_complete, 0.0)
    theta = np.array([1.0, -0.1])
    obj = irl.Objective(m, d, tol=1e-13)
    pi = obj.soft(theta).policy
    assert obj(theta)[0] == pytest.approx(-(np.log(pi[2, 1]) + 0.5 * np.log(pi[3, 2])), rel=1e-9)
    with pytest.raises(ValueError, match="2 flags for 1 trajectories"):
        irl.empirical_statistics(m, irl.validate_trajectories(m, [[(2, 1)]]), [True, False])


def test_recovers_the_expert_policy_on_a_small_mdp(rng: np.random.Generator) -> None:
    m = chain(0.9)
    tr = measures.truth(m)
    assert tr.policy[:4].tolist() == [1, 1, 1, 2]  # go right, deliver
    trajs = rollouts(m, tr.policy, [0, 1, 2, 0], rng)
    res = irl.maxent_irl(m, trajs)
    assert res.converged
    div = measures.policy_divergence(tr, res.greedy_policy)
    assert div.pct == 0.0 and div.strict_pct == 0.0
    assert res.weights[0] > 0 > res.weights[1]
    total, per_state = measures.ile(m, tr, res.greedy_policy)
    assert total == pytest.approx(0.0, abs=1e-9) and per_state.shape == (5,)
    np.testing.assert_allclose(res.soft_policy.sum(axis=1), 1.0)


def test_debris_irl_meets_the_issue_targets(rng: np.random.Generator) -> None:
    """One 12-debris demonstration (targets: <= 0.5 % divergence), and cut to 5 debris (<= 1.7 %)."""
    m = M.debris_mdp()
    tr = measures.truth(m)
    demo = M.expert_episode(tr.policy, rng)
    full = irl.maxent_irl(m, [demo])
    assert full.converged
    div = measures.policy_divergence(tr, full.greedy_policy, measures.visited_states([demo]))
    assert div.pct <= 0.5 and div.visited_pct <= 0.5
    assert div.n_visited < 216
    assert measures.ile(m, tr, full.greedy_policy)[0] < 1.0
    w = full.weights
    assert w[0] > 0 and w[1] > 0 and w[4] < 0  # correct sorting rewarded, actions penalised
    five = M.cut_to_debris(m, demo, 5)
    res5 = irl.maxent_irl(m, [five], truncated=True)
    assert measures.policy_divergence(tr, res5.greedy_policy).pct <= 1.7


def finished_states() -> list[int]:
    """The debris states with the table and the hand empty: nothing is left to gain."""
    return [s for s in range(216) if task.state_of(s)[2] == task.H_NONE and task.state_of(s)[4] == task.IS_EMPTY]


def test_five_debris_prefixes_meet_the_target_where_the_stopped_reading_does_not() -> None:
    """Twenty expert episodes cut to their first 5 of 12 debris. Read as prefixes (with the sign
    prior and the idle preference) the mean divergence meets the 1.7 % target; read as "the
    expert stopped there" every episode diverges in the states where the learner drops a red
    debris at the table to gamble on a green; without the sign prior the prefix reading
    cannot tell a cost of moving from a reward for it and the learner never idles."""
    m = M.debris_mdp()
    free = M.debris_mdp(sign_prior=False)
    tr = measures.truth(m)
    rng = np.random.default_rng(11)
    cuts = [M.cut_to_debris(m, M.expert_episode(tr.policy, rng), 5) for _ in range(20)]
    prefix, stopped, unsigned = [], [], []
    for c in cuts:
        res = irl.maxent_irl(m, [c], truncated=True)
        assert res.converged and res.weights[4] <= 0.0
        prefix.append(measures.policy_divergence(tr, res.greedy_policy).pct)
        stopped.append(measures.policy_divergence(tr, irl.maxent_irl(m, [c]).greedy_policy).pct)
    for c in cuts[:3]:
        res = irl.maxent_irl(free, [c], truncated=True)
        assert res.weights[4] > 0.0  # moving "rewarded": the expert never idled in the prefix
        unsigned.append(res.greedy_policy)
    assert np.mean(prefix) <= 1.7 and np.median(prefix) == 0.0
    assert min(stopped) > 0.0 and np.mean(stopped) > np.mean(prefix)
    done = finished_states()
    for pol in unsigned:  # in the finished states the expert idles; this learner moves
        assert (pol[done] != task.NOOP).all() and not tr.optimal[done, pol[done]].any()


def test_the_greedy_policy_idles_where_moving_gains_nothing() -> None:
    """With no cost of moving, every action ties in the finished states; the idle action wins.
    A prefix drives the learned penalty to its bound 0, so IRL's own greedy policy meets the tie."""
    m = M.debris_mdp()
    demo = M.expert_episode(measures.truth(m).policy, np.random.default_rng(0))
    res = irl.maxent_irl(m, [M.cut_to_debris(m, demo, 5)], truncated=True)
    assert res.weights[4] == 0.0
    best = solve.optimal_solution(m.T, m.reward([10, 10, -10, -10, 0.0]), m.gamma)
    pol = irl._prefer_idle(m, best)
    done = finished_states()
    assert all(solve.optimal_action_mask(best.Q)[s].all() for s in done)
    assert all(pol[s] == task.NOOP for s in done) and best.policy[done[0]] != task.NOOP
    changed = np.flatnonzero(pol != best.policy)  # only to noop, and only where noop is optimal
    assert (pol[changed] == task.NOOP).all() and solve.optimal_action_mask(best.Q)[changed, task.NOOP].all()
    assert res.greedy_policy[done].tolist() == [task.NOOP] * len(done)


RECORDED_EPISODE = (  # the observer's trajectory of one 12-debris expert episode in PyBullet ("state:action")
    "204:0 192:3 194:5 202:4 200:2 188:2 176:3 178:6 170:4 168:0 180:0 192:3 194:5 202:4 200:2 188:2 "
    "176:3 178:6 170:4 168:0 180:0 192:3 194:5 202:4 200:2 188:2 176:3 178:6 170:4 168:0 180:0 192:3 "
    "194:5 202:4 200:2 188:2 176:3 178:6 170:4 168:0 180:0 192:3 194:5 202:4 200:2 188:2 176:3 178:6 "
    "170:4 168:0 180:0 192:3 194:5 198:4 196:1 184:1 172:1 160:1 148:3 150:6 146:4 144:0 156:0 168:0 "
    "180:0 192:3 194:5 198:4 196:1 184:1 172:1 160:1 148:3 150:6 146:4 144:0 156:0 168:0 180:0 192:3 "
    "194:5 198:4 196:1 184:1 172:1 160:1 148:3 150:6 146:4 144:0 156:0 168:0 180:0 192:3 194:5 198:4 "
    "196:1 184:1 172:1 160:1 148:3 150:6 146:4 144:0 156:0 168:0 180:0 192:3 194:5 198:4 196:1 184:1 "
    "172:1 160:1 148:3 150:6 146:4 144:0 156:0 168:0 180:0 192:3 194:5 198:4 196:1 184:1 172:1 160:1 "
    "148:3 150:6 146:4 144:0 156:0 168:0 180:0 192:3 194:5 203:4 201:2 189:2 177:3 "
)


def test_a_recorded_episode_is_learned_to_convergence() -> None:
    """On this recorded episode L-BFGS-B with scipy's default relative-reduction stop (ftol
    2.2e-9) ends early at a reward-to-penalty ratio that drops a red debris at the table
    (1.39 % divergence); the objective is flat along the weights' scale, so IRL stops on the
    projected gradient instead. (With only the penalty's sign bound: the sort signs of
    SIGN_PRIOR happen to keep the early stop clear of that ratio on this episode.) Where the
    relative-reduction stop fires depends on the machine's floating point (with the default ftol
    of 1e-13 this episode stopped at a gradient of 19.7 on an AMD EPYC), so the fit restarts from
    where it stopped while that lowers the objective: checked here with no restart, and with them."""
    penalty_only = tuple((None, 0.0) if f == "action_penalty" else (None, None) for f in task.FEATURES)
    m = dataclasses.replace(M.debris_mdp(), weight_bounds=penalty_only)
    tr = measures.truth(m)
    demo = [(int(s), int(a)) for s, a in (p.split(":") for p in RECORDED_EPISODE.split())]
    early = irl.maxent_irl(m, [demo], fit=irl.FitConfig(ftol=2.2e-9, max_restarts=0))
    assert measures.policy_divergence(tr, early.greedy_policy).pct > 0.0
    res = irl.maxent_irl(m, [demo])
    assert res.converged and res.grad_norm < 1e-3
    once = irl.maxent_irl(m, [demo], fit=irl.FitConfig(ftol=2.2e-9))  # scipy's default stop, restarted
    assert once.grad_norm < 1e-3 and measures.policy_divergence(tr, once.greedy_policy).pct == 0.0
    assert measures.policy_divergence(tr, res.greedy_policy).pct == 0.0
    assert res.nll < early.nll


def test_divergence_counts_ties_as_agreement() -> None:
    """A learned action that ties with the expert's argmax is not a divergence; the strict
    figure counts it."""
    m = M.debris_mdp()
    tr = measures.truth(m)
    tied = np.flatnonzero(tr.optimal.sum(axis=1) > 1)
    assert tied.size > 0.2 * 216  # DESIGN: many states have tied optimal actions
    other = tr.policy.copy()
    for s in tied:
        other[s] = next(a for a in np.flatnonzero(tr.optimal[s]) if a != tr.policy[s])
    d = measures.policy_divergence(tr, other)
    assert d.pct == 0.0 and d.strict_pct == pytest.approx(100 * tied.size / 216)
    assert measures.ile(m, tr, other)[0] == pytest.approx(0.0, abs=1e-6)
    s0 = int(np.argmax(m.p0))
    noop = tr.policy.copy()
    noop[s0] = task.NOOP  # never leaving the start loses the whole task's value there
    d = measures.policy_divergence(tr, noop, visited=[s0])
    assert d.pct == pytest.approx(100 / 216) and d.visited_pct == 100.0
    total, per_state = measures.ile(m, tr, noop)
    assert per_state[s0] == pytest.approx(tr.V[s0]) and total >= per_state[s0]


@pytest.mark.parametrize(
    ("trajs", "message"),
    [
        ([[(0, 1)], [(1, 2), (5, 8)]], "trajectory 1 step 1: unknown action 8"),
        ([[(0, 1), (3, "fly")]], "trajectory 0 step 1: unknown action 'fly'"),
        ([[(216, 0)]], "trajectory 0 step 0: state 216 is out of range 0..215"),
        ([[(0, 0)], [(-1, 0)]], "trajectory 1 step 0: state -1 is out of range"),
        ([[(0, 0)], []], "trajectory 1: is empty"),
        ([], "no trajectories"),
        ([[(0, 0), (1.5, 0)]], "trajectory 0 step 1: state 1.5 is not an integer"),
    ],
)
def test_bad_trajectories_get_a_clear_error(trajs: list, message: str) -> None:
    m = M.debris_mdp()
    with pytest.raises(irl.TrajectoryError, match=message.replace("(", r"\(").replace(".", r"\.")) as e:
        irl.maxent_irl(m, trajs)
    assert isinstance(e.value, ValueError)


def test_action_names_are_accepted() -> None:
    m = M.debris_mdp()
    s = task.state_index((3, 6, 0, 0, 0))
    arr = irl.validate_trajectories(m, [[(s, "goto_pickup"), (s, "noop")]])
    assert arr[0].tolist() == [[s, task.GOTO_PICKUP], [s, task.NOOP]]


def test_soft_policy_is_near_greedy_after_learning() -> None:
    """The learned MaxEnt policy puts most mass on the greedy action along the demonstration."""
    m = M.debris_mdp()
    tr = measures.truth(m)
    demo = M.expert_episode(tr.policy, np.random.default_rng(3))
    res = irl.maxent_irl(m, [demo])
    on_path = np.array([res.soft_policy[s, a] for s, a in demo])
    assert np.median(on_path) > 0.9
    assert solve.greedy_policy(res.Q).tolist() == res.greedy_policy.tolist()


# ---------------------------------------------------------------- apprentice bench irl


def test_post_decision_mdp_for_state_only_learners() -> None:
    from services.bench import irl as bench_irl

    m = M.debris_mdp()
    s0 = int(np.argmax(m.p0))
    xs, P, F, terminal = bench_irl.post_decision(m, s0)
    assert len(xs) == 496 and P.shape == (496, 496, 8) and F.shape == (496, 5)
    np.testing.assert_allclose(P.sum(axis=1), 1.0)  # every (x, a') has a full successor distribution
    for i in range(0, 496, 37):
        s, a = xs[i]
        np.testing.assert_array_equal(F[i], m.phi[s, a])
        for j in np.flatnonzero(P[i, :, 2]):  # choosing label 2 lands in (s', 2)
            assert xs[j][1] == 2 and P[i, j, 2] == pytest.approx(m.dense_T()[s, a, xs[j][0]])
    for i in terminal:  # everything after a terminal state is "table and hand empty"
        s, a = xs[i]
        for s2 in np.flatnonzero(m.dense_T()[s, a]):
            assert m.states[s2][4] == task.IS_EMPTY and m.states[s2][2] == task.H_NONE


def test_bench_irl_json_with_a_tiny_budget(capsys: pytest.CaptureFixture[str]) -> None:
    """With a 3 s budget irl-maxent's causal variant cannot finish one gradient step (it is
    stopped, not waited for); its plain variant overflows to NaN on its first step."""
    import json

    from services import cli

    assert cli.main(["bench", "irl", "--json", "--trials", "1", "--irl-maxent-budget", "3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["divergence_pct"] <= 0.5 and out["converged"]
    assert out["irl_maxent_plain_finite"] is False
    assert out["irl_maxent_converged"] is False and out["speedup_is_lower_bound"] is True
    assert out["irl_maxent_wall_s"] <= 3.0 + 5.0  # the budget is enforced on the child
    assert out["speedup_vs_irl_maxent"] == pytest.approx(out["irl_maxent_wall_s"] / out["wall_s"])
    for key in ("irl_maxent_divergence_pct", "machine", "versions"):
        assert key in out


def test_learn_reward_reads_every_unfinished_trajectory_as_a_prefix() -> None:
    """Cut after 5 sorts, or an episode stopped with debris on the table: a prefix. Ending with
    the table empty (the last debris sorted or still in hand): complete."""
    from services.nodes.planner import pipeline

    m = M.debris_mdp()
    demo = M.expert_episode(measures.truth(m).policy, np.random.default_rng(2))
    assert M.end_of(m, demo) == M.end_of(m, demo[:-1]) == "finished"  # last drop unseen
    assert M.end_of(m, demo[:60]) == "window"
    assert pipeline.learn_reward(m, [demo]).n_truncated == 0
    assert pipeline.learn_reward(m, [demo], max_debris=5).n_truncated == 1
    assert pipeline.learn_reward(m, [demo, demo[:60]]).n_truncated == 1
    assert pipeline.learn_reward(m, [demo], max_debris=5, truncation="stopped").n_truncated == 0
    with pytest.raises(ValueError, match="truncation='maybe'"):
        pipeline.learn_reward(m, [demo], truncation="maybe")  # type: ignore[arg-type]
