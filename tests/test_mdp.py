"""The planner's MDP arrays and dynamic programming on hand-checkable MDPs, the
debris MDP against protocols.task, and `apprentice export-mdp`."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from protocols import task
from services import cli
from services.nodes.planner import export, measures, solve
from services.nodes.planner import mdp as M


def two_state(gamma: float) -> M.MDP:
    """Two states, two actions, one feature (= the reward with theta = [1]).

    state 0: a0 stays in 0 with reward 1; a1 moves to 1 with reward 0
    state 1: a0 stays in 1 with reward 2; a1 stays in 1 with reward 0
    V*(1) = 2 / (1 - g); V*(0) = max(1 / (1 - g), 2 g / (1 - g)): a1 wins for g > 1/2.
    """
    T = np.zeros((2, 2, 2))
    T[0, 0, 0] = 1.0  # (0, a0) -> 0
    T[0, 1, 1] = 1.0  # (0, a1) -> 1
    T[1, 0, 1] = 1.0  # (1, a0) -> 1
    T[1, 1, 1] = 1.0  # (1, a1) -> 1
    phi = np.array([[[1.0], [0.0]], [[2.0], [0.0]]])
    return M.from_dense(T, phi, gamma, p0=np.array([1.0, 0.0]))


def three_state_stochastic(gamma: float) -> M.MDP:
    """Three states, two actions; rows:

    (0, a0): 0.5 -> 0, 0.5 -> 1     (0, a1): 1.0 -> 2
    (1, a0): 1.0 -> 2               (1, a1): 0.2 -> 0, 0.8 -> 1
    (2, a0): 1.0 -> 2               (2, a1): 1.0 -> 0
    """
    T = np.zeros((3, 2, 3))
    T[0, 0, [0, 1]] = [0.5, 0.5]
    T[0, 1, 2] = 1.0
    T[1, 0, 2] = 1.0
    T[1, 1, [0, 1]] = [0.2, 0.8]
    T[2, 0, 2] = 1.0
    T[2, 1, 0] = 1.0
    phi = np.zeros((3, 2, 2))
    phi[0, 0, 0] = 1.0
    phi[1, 1, 1] = 1.0
    phi[2, :, 0] = -0.5
    return M.from_dense(T, phi, gamma, p0=np.array([0.6, 0.4, 0.0]))


# ---------------------------------------------------------------- value iteration


@pytest.mark.parametrize("gamma", [0.0, 0.3, 0.5, 0.9, 0.99])
def test_value_iteration_two_state_closed_form(gamma: float) -> None:
    m = two_state(gamma)
    R = m.reward([1.0])
    vi = solve.value_iteration(m.T, R, gamma, tol=1e-10)
    v1 = 2.0 / (1.0 - gamma)
    v0 = max(1.0 / (1.0 - gamma), gamma * v1)
    assert vi.converged
    np.testing.assert_allclose(vi.V, [v0, v1], atol=1e-9)
    exact = solve.optimal_solution(m.T, R, gamma)
    np.testing.assert_allclose(exact.V, [v0, v1], rtol=1e-12)
    mask = solve.optimal_action_mask(exact.Q)
    if gamma == 0.5:  # staying and moving tie exactly: both are optimal in state 0
        assert mask[0].tolist() == [True, True]
    else:
        assert mask[0].tolist() == ([False, True] if gamma > 0.5 else [True, False])
    assert mask[1].tolist() == [True, False]


def test_gamma_zero_is_one_sweep_of_immediate_reward() -> None:
    m = three_state_stochastic(0.0)
    R = m.reward([1.0, 3.0])
    vi = solve.value_iteration(m.T, R, 0.0)
    assert vi.iterations == 1
    np.testing.assert_array_equal(vi.V, R.max(axis=1))
    np.testing.assert_array_equal(solve.policy_evaluation(m.T, R, 0.0, vi.policy), R.max(axis=1))


def test_gamma_one_uses_the_finite_horizon() -> None:
    m = two_state(1.0)
    R = m.reward([1.0])
    for H in (1, 2, 5, 40):
        vi = solve.value_iteration(m.T, R, 1.0, horizon=H)
        # V_H(1) = 2H; V_H(0) = max(H, 2(H - 1)) (stay H times, or move then collect H - 1 times)
        np.testing.assert_allclose(vi.V, [max(H, 2 * (H - 1)), 2 * H])
        assert vi.iterations == H and not vi.converged
        V = solve.policy_evaluation(m.T, R, 1.0, np.array([1, 0]), horizon=H)
        np.testing.assert_allclose(V, [2 * (H - 1), 2 * H])


def test_gamma_one_stops_when_a_proper_mdp_converges() -> None:
    """An absorbing zero-reward terminal: undiscounted values exist and VI stops on its own."""
    T = np.zeros((2, 1, 2))
    T[0, 0, [0, 1]] = [0.5, 0.5]  # (0, a0): stay or terminate
    T[1, 0, 1] = 1.0  # terminal
    phi = np.array([[[1.0]], [[0.0]]])
    m = M.from_dense(T, phi, 1.0)
    vi = solve.value_iteration(m.T, m.reward([1.0]), 1.0, tol=1e-12, horizon=10_000)
    assert vi.converged and vi.iterations < 100
    np.testing.assert_allclose(vi.V, [2.0, 0.0], atol=1e-10)  # expected steps before termination


@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.9, 0.999])
def test_policy_evaluation_is_exact(gamma: float) -> None:
    m = three_state_stochastic(gamma)
    R = m.reward([1.0, 2.0])
    pol = np.array([0, 1, 1])
    V = solve.policy_evaluation(m.T, R, gamma, pol)
    P = m.dense_T()[np.arange(3), pol]
    r = R[np.arange(3), pol]
    np.testing.assert_allclose(V, np.linalg.solve(np.eye(3) - gamma * P, r), rtol=1e-10)
    # Bellman consistency, and the stochastic form of the same policy agrees
    np.testing.assert_allclose(V, r + gamma * P @ V, atol=1e-9)
    np.testing.assert_allclose(solve.policy_evaluation(m.T, R, gamma, np.eye(2)[pol]), V, rtol=1e-10)


def test_policy_iteration_matches_value_iteration(rng: np.random.Generator) -> None:
    S, A = 4, 3
    T = rng.dirichlet(np.ones(S), size=(S, A))
    phi = rng.normal(size=(S, A, 2))
    m = M.from_dense(T, phi, 0.95)
    R = m.reward([1.0, -0.5])
    vi = solve.value_iteration(m.T, R, 0.95, tol=1e-11)
    pi = solve.policy_iteration(m.T, R, 0.95)
    assert pi.converged
    np.testing.assert_allclose(pi.V, vi.V, atol=1e-9)
    assert (pi.policy == vi.policy).all()


def test_bad_shapes_are_named() -> None:
    m = two_state(0.9)
    with pytest.raises(ValueError, match="R must be"):
        solve.value_iteration(m.T, np.zeros(2), 0.9)
    with pytest.raises(ValueError, match="gamma"):
        solve.value_iteration(m.T, np.zeros((2, 2)), 1.5)
    with pytest.raises(ValueError, match="sums to"):
        M.from_dense(np.zeros((2, 2, 2)), np.zeros((2, 2, 1)), 0.9)


# ---------------------------------------------------------------- soft values and occupancy


def test_soft_values_closed_form_and_stable() -> None:
    """One state, two self-loops: V = logsumexp(r) / (1 - g), pi = softmax(r) - also at r ~ 1e3."""
    T = np.ones((1, 2, 1))
    for r in ([0.3, -1.2], [1000.0, 999.0]):
        phi = np.array([[[r[0]], [r[1]]]])
        m = M.from_dense(T, phi, 0.9)
        for method in ("sweep", "newton"):
            res = solve.soft_value_iteration(m.T, m.reward([1.0]), 0.9, method=method, tol=1e-10)
            lse = max(r) + np.log(np.exp(np.array(r) - max(r)).sum())
            np.testing.assert_allclose(res.V, [lse / 0.1], rtol=1e-9)
            np.testing.assert_allclose(res.policy[0], np.exp(np.array(r) - lse), rtol=1e-9)
            assert np.isfinite(res.Q).all()


def test_soft_newton_agrees_with_sweeps_on_the_debris_mdp() -> None:
    m = M.debris_mdp()
    R = m.reward(m.true_weights)
    a = solve.soft_value_iteration(m.T, R, m.gamma, method="newton", tol=1e-10)
    b = solve.soft_value_iteration(m.T, R, m.gamma, method="sweep", tol=1e-10)
    assert a.converged and b.converged and a.iterations < 30 < b.iterations
    np.testing.assert_allclose(a.V, b.V, atol=1e-7)
    np.testing.assert_allclose(a.policy.sum(axis=1), 1.0)


@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.9, 0.99])
def test_occupancy_sums_to_effective_horizon(gamma: float) -> None:
    m = three_state_stochastic(gamma)
    pi = np.array([[0.3, 0.7], [0.5, 0.5], [0.9, 0.1]])
    D = solve.state_action_occupancy(m.T, pi, m.p0, gamma)
    assert D.sum() == pytest.approx(1.0 / (1.0 - gamma), rel=1e-10)
    assert (D >= 0).all()
    d_sweep = solve.state_occupancy(m.T, pi, m.p0, gamma, method="sweep")
    np.testing.assert_allclose(D.sum(axis=1), d_sweep, rtol=1e-8)
    # forward-pass fixed point: d = p0 + g P^T d
    P = np.einsum("sa,sat->st", pi, m.dense_T())
    np.testing.assert_allclose(D.sum(axis=1), m.p0 + gamma * P.T @ D.sum(axis=1), atol=1e-10)


def test_occupancy_two_state_closed_form() -> None:
    """Start in 0, move to 1 and stay: d(0) = 1, d(1) = g / (1 - g)."""
    g = 0.8
    m = two_state(g)
    d = solve.state_occupancy(m.T, np.array([1, 0]), m.p0, g)
    np.testing.assert_allclose(d, [1.0, g / (1 - g)])
    d1 = solve.state_occupancy(m.T, np.array([1, 0]), m.p0, 1.0, horizon=7)
    np.testing.assert_allclose(d1, [1.0, 6.0])  # gamma = 1: visit counts over the horizon


# ---------------------------------------------------------------- the debris MDP


def test_debris_mdp_is_the_designer_model(rng: np.random.Generator) -> None:
    m = M.debris_mdp()
    assert (m.n_states, m.n_actions, m.n_features) == (216, 8, 5)
    Td = m.dense_T()
    for s in rng.choice(216, size=40, replace=False):
        for a in range(8):
            expect = np.zeros(216)
            for p, ns in task.transitions(task.state_of(int(s)), a):
                expect[task.state_index(ns)] += p
            np.testing.assert_allclose(Td[s, a], expect)
            assert tuple(m.phi[s, a]) == task.features(task.state_of(int(s)), a)
    assert m.p0[task.state_index(task.start_state(3))] == 1.0
    np.testing.assert_array_equal(m.states[17], task.state_of(17))
    assert M.debris_mdp(start="uniform").p0 == pytest.approx(np.full(216, 1 / 216))


def _never_moves(m: M.MDP, weights: list[float]) -> bool:
    tr = measures.truth(m, weights)
    d = solve.state_occupancy(m.T, tr.policy, m.p0, m.gamma)
    s0 = int(np.argmax(m.p0))
    return bool(tr.policy[s0] == task.NOOP and d[s0] == pytest.approx(1 / (1 - m.gamma)) and tr.V[s0] == 0.0)


def test_design_check_action_penalty_minus_one() -> None:
    """DESIGN.md: with -1 per action a red cycle costs more than it earns and the optimal
    expert never moves. Measured: true for red debris (p_red = 1); with the default 50/50
    colours the cheaper green cycles keep moving worth 0.03 (vs 17 at -0.5) and the
    break-even penalty is -1.0031, so the expert stops moving from -1.004 on."""
    reds = M.debris_mdp(task.TaskParams(p_red=1.0))
    assert _never_moves(reds, [10, 10, -10, -10, -1.0])
    assert not _never_moves(reds, [10, 10, -10, -10, -0.5])
    m = M.debris_mdp()
    assert not _never_moves(m, [10, 10, -10, -10, -0.5])
    assert _never_moves(m, [10, 10, -10, -10, -1.004])
    v_minus_one = measures.truth(m, [10, 10, -10, -10, -1.0]).V[int(np.argmax(m.p0))]
    assert 0.0 < v_minus_one < 0.05


def test_expert_episode_sorts_exactly_n_debris(rng: np.random.Generator) -> None:
    m = M.debris_mdp()
    tr = measures.truth(m)
    ep = M.expert_episode(tr.policy, rng)
    sorts = [(s, a) for s, a in ep if M.is_sort_step(m, s, a)]
    assert len(sorts) == 12
    assert all(m.phi[s, a, 0] or m.phi[s, a, 1] for s, a in sorts)  # the optimal expert sorts correctly
    Td = m.dense_T()
    picks = 0
    for (s, a), (s1, _) in itertools.pairwise(ep):
        # every step is possible under the designer model, up to the deck-driven colour / empty bits
        st, nx = task.state_of(s), task.state_of(s1)
        if a == task.PICKUP and st[2] == task.H_NONE and nx[2] != task.H_NONE:
            picks += 1
        else:
            assert Td[s, a, s1] > 0.0
    assert picks == 12
    cut = M.cut_to_debris(m, ep, 5)
    assert sum(M.is_sort_step(m, s, a) for s, a in cut) == 5 and M.is_sort_step(m, *cut[-1])


def test_pack_unpack_round_trip_and_errors() -> None:
    trajs = [[(1, 2), (3, 4)], [(5, 6)]]
    z = M.pack_trajectories(trajs)
    assert z["traj_offsets"].tolist() == [0, 2, 3]
    assert M.unpack_trajectories(z["traj_states"], z["traj_actions"], z["traj_offsets"]) == trajs
    with pytest.raises(ValueError, match="traj_offsets"):
        M.unpack_trajectories(z["traj_states"], z["traj_actions"], np.array([0, 2, 9]))
    with pytest.raises(ValueError, match="differ in length"):
        M.unpack_trajectories(z["traj_states"], z["traj_actions"][:2], z["traj_offsets"])


# ---------------------------------------------------------------- apprentice export-mdp


def test_export_mdp_writes_the_documented_file(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "mdp.npz"
    assert cli.main(["export-mdp", "--out", str(out), "--synthetic", "3", "--seed", "4"]) == 0
    assert "3 trajectories" in capsys.readouterr().out
    with np.load(out) as z:
        assert z["T"].shape == (216, 8, 216) and z["T"].dtype == np.float32
        np.testing.assert_allclose(z["T"].sum(axis=2), 1.0, atol=1e-6)
        assert z["phi"].shape == (216, 8, 5) and z["states"].shape == (216, 5)
        assert list(z["feature_names"]) == list(task.FEATURES)
        assert list(z["action_names"]) == list(task.ACTIONS)
        assert float(z["gamma"]) == 0.99 and z["true_weights"].tolist() == list(task.TRUE_WEIGHTS)
        assert z["traj_offsets"].size == 4
    m, trajs, truncated = export.load(out)
    assert len(trajs) == 3 and truncated == [False] * 3
    assert trajs == export.synthetic_trajectories(M.debris_mdp(), 3, 4)
    assert (m.T != M.debris_mdp().T).nnz == 0
    assert m.weight_bounds == M.SIGN_PRIOR and m.idle_action == task.NOOP


def test_export_mdp_marks_the_trajectories_a_cut_shortened(tmp_path) -> None:
    out = tmp_path / "mdp5.npz"
    assert cli.main(["export-mdp", "--out", str(out), "--synthetic", "2", "--max-debris", "5"]) == 0
    _, trajs, truncated = export.load(out)
    assert truncated == [True, True]
    full = export.synthetic_trajectories(M.debris_mdp(), 2, 0)
    assert all(t == f[: len(t)] and len(t) < len(f) for t, f in zip(trajs, full, strict=True))
    out12 = tmp_path / "mdp12.npz"  # a cut at the full count shortens nothing
    assert cli.main(["export-mdp", "--out", str(out12), "--synthetic", "2", "--max-debris", "12"]) == 0
    assert export.load(out12)[2] == [False, False]
    again = tmp_path / "again.npz"  # an exported problem read back as input keeps its flags
    assert cli.main(["export-mdp", "--out", str(again), "--trajectories", str(out)]) == 0
    assert export.load(again)[1:] == (trajs, [True, True])


def test_export_mdp_reads_trajectories(tmp_path) -> None:
    src = tmp_path / "demos.npz"
    trajs = [[(task.state_index((3, 6, 0, 0, 0)), task.GOTO_PICKUP), (task.state_index((3, 5, 0, 0, 0)), 3)]]
    np.savez(src, **M.pack_trajectories(trajs))
    out = tmp_path / "mdp.npz"
    assert cli.main(["export-mdp", "--out", str(out), "--trajectories", str(src)]) == 0
    assert export.load(out)[1] == trajs


def _error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    try:
        rc = cli.main(argv)
    except SystemExit as e:  # argparse's own errors: usage line + one error line
        rc = int(e.code or 0)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert "Traceback" not in err
    return err


def test_export_mdp_bad_input_is_one_line_exit_2(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "x.npz")
    err = _error(capsys, ["export-mdp", "--out", out, "--trajectories", str(tmp_path / "missing.npz")])
    assert "missing.npz" in err and "no such file" in err and len(err.splitlines()) == 1
    junk = tmp_path / "junk.npz"
    junk.write_text("not a zip")
    assert "not a readable .npz" in _error(capsys, ["export-mdp", "--out", out, "--trajectories", str(junk)])
    partial = tmp_path / "partial.npz"
    np.savez(partial, traj_states=np.array([1]))
    assert "traj_actions" in _error(capsys, ["export-mdp", "--out", out, "--trajectories", str(partial)])
    bad = tmp_path / "bad.npz"
    np.savez(bad, **M.pack_trajectories([[(0, 0)], [(1, 1), (2, 9)]]))
    err = _error(capsys, ["export-mdp", "--out", out, "--trajectories", str(bad)])
    assert "trajectory 1 step 1" in err and "unknown action 9" in err
    flags = tmp_path / "flags.npz"
    np.savez(flags, **M.pack_trajectories([[(0, 0)], [(1, 1)]]), traj_truncated=np.array([1, 0]))
    err = _error(capsys, ["export-mdp", "--out", out, "--trajectories", str(flags)])
    assert "flags.npz: traj_truncated must be 2 booleans, got int64" in err
    assert "--synthetic 0" in _error(capsys, ["export-mdp", "--out", out, "--synthetic", "0"])
    assert "does not exist" in _error(capsys, ["export-mdp", "--out", str(tmp_path / "no" / "x.npz")])
    assert "not allowed with" in _error(
        capsys, ["export-mdp", "--out", out, "--synthetic", "2", "--trajectories", str(bad)]
    )


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"weight_bounds": ((None, 0.0),)}, "weight_bounds must have 2"),
        ({"weight_bounds": ((None, None), (1.0, -1.0))}, r"weight_bounds\[1\] = \(1.0, -1.0\): low is above high"),
        ({"idle_action": 3}, "idle_action 3 is not an action 0..1"),
        ({"idle_action": 0}, "idle_action 0 has non-zero features"),
    ],
)
def test_irl_prior_knowledge_is_validated(kw: dict, message: str) -> None:
    T = np.zeros((2, 2, 2))
    T[:, :, 0] = 1.0
    phi = np.zeros((2, 2, 2))
    phi[:, 0, 0] = 1.0
    assert M.from_dense(T, phi, 0.9, idle_action=1, weight_bounds=((None, 0.0), (-1.0, None))).idle_action == 1
    with pytest.raises(ValueError, match=message):
        M.from_dense(T, phi, 0.9, **kw)
