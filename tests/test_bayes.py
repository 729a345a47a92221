"""Bayes-adaptive Dirichlet counts: the update and L∞ by hand, tying, the abstract
sampler's episodes, active sampling, and `apprentice bench bayes`."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from protocols import task
from services import cli
from services.nodes.planner import bayes as B
from services.nodes.planner import joint, measures
from services.nodes.planner import mdp as M

SPACE = B.InteractionSpace()


@pytest.fixture(scope="module")
def expert_policy() -> np.ndarray:
    return measures.truth(M.debris_mdp()).policy


def si_state(he: int = 0, ae: int = 1, hl: int = 0, al: int = 1, empty: int = 0) -> tuple[int, ...]:
    """An S_I state with the expert in lane 3, the learner in lane 2, both at row 5."""
    return (3, 5, he, ae, 2, 5, hl, al, empty)


def test_interaction_space_cells() -> None:
    assert SPACE.n_states == 72 and SPACE.n_actions == 5 and SPACE.n_cells == 360
    s = si_state(1, 0, 2, 1, 1)
    c = SPACE.cell(s, task.PICKUP)
    assert c is not None and SPACE.cell_state(c) == s and SPACE.cell_action(c) == task.PICKUP
    assert SPACE.cell(s, task.GOTO_RED) is None  # gotos are not interaction actions
    assert SPACE.cell((3, 4, 0, 0, 2, 5, 0, 0, 0), task.NOOP) is None  # the expert is not at the table
    assert SPACE.cell((1, 5, 0, 0, 2, 5, 0, 0, 0), task.NOOP) is None  # other lanes are not cells


def test_dirichlet_update_and_linf_by_hand() -> None:
    """Prior (1, 1); one cell sees 3 collisions and 1 miss -> mean (1+3)/(2+4) = 2/3; the other
    359 cells stay at the prior mean 1/2. True P(collision) = 0.95:
    L∞ = max(|2/3 - 0.95|, |1/2 - 0.95|) = 0.45 untied; pooled over all cells: 2/3 everywhere."""
    s = si_state()
    steps = [B.Step(s, task.PICKUP, task.EXTEND, s, True)] * 3 + [
        B.Step(s, task.PICKUP, task.EXTEND, si_state(al=1), False)
    ]
    c = SPACE.cell(s, task.EXTEND)
    assert c is not None
    untied = B.DirichletCounts(SPACE)
    assert untied.update_many(steps) == 4
    assert untied.counts[c].tolist() == [3.0, 1.0] and untied.counts.sum() == 4
    assert untied.collision_mean()[c] == pytest.approx(2 / 3)
    assert untied.collision_mean()[(c + 1) % 360] == pytest.approx(0.5)
    assert B.linf(untied, 0.95) == pytest.approx(0.45)
    # Beta(4, 2) variance = 4*2 / (6^2 * 7)
    assert untied.variance()[c] == pytest.approx(8 / 252)
    tied = B.DirichletCounts(SPACE, tie="all")
    tied.update_many(steps)
    np.testing.assert_allclose(tied.collision_mean(), 2 / 3)
    assert B.linf(tied, 0.95) == pytest.approx(0.95 - 2 / 3)
    by_action = B.DirichletCounts(SPACE, tie="action", prior=(2.0, 1.0))
    by_action.update_many(steps)
    mean = by_action.collision_mean().reshape(72, 5)
    k = SPACE.actions.index(task.EXTEND)
    np.testing.assert_allclose(mean[:, k], 5 / 7)  # (2+3) / (3+4) for every state, extend
    np.testing.assert_allclose(np.delete(mean, k, axis=1), 2 / 3)  # prior mean elsewhere
    # a step outside S_I x A_I is ignored
    assert not untied.update(B.Step((3, 4, 0, 0, 2, 5, 0, 0, 0), task.GOTO_PICKUP, task.NOOP, s, False))
    with pytest.raises(ValueError, match="prior"):
        B.DirichletCounts(SPACE, prior=(0.0, 1.0))
    with pytest.raises(ValueError, match="tie"):
        B.DirichletCounts(SPACE, tie="lanes")  # type: ignore[arg-type]


def test_tie_groups(expert_policy: np.ndarray) -> None:
    assert np.unique(B.tie_groups(SPACE, "none")).size == 360
    assert np.unique(B.tie_groups(SPACE, "action")).size == 5
    assert np.unique(B.tie_groups(SPACE, "all")).size == 1
    g = B.tie_groups(SPACE, "expert_action", expert_policy)
    a_e = SPACE.expert_actions(expert_policy)
    k = np.arange(360) % 5
    for grp in np.unique(g):  # one group = one (expert action, learner action) pair
        members = g == grp
        assert np.unique(a_e[members]).size == 1 and np.unique(k[members]).size == 1
    with pytest.raises(ValueError, match="expert's policy"):
        B.tie_groups(SPACE, "expert_action")


def test_abstract_sampler_episodes(expert_policy: np.ndarray, rng: np.random.Generator) -> None:
    start = si_state()
    always = B.AbstractSampler(p_collision=1.0)
    steps = always.sample_episode(start, expert_policy, [task.NOOP, task.NOOP, task.NOOP], rng)
    assert len(steps) == 1 and steps[0].collision and steps[0].next_state == start
    e_idx = task.state_index(task.split_joint(start)[0])
    assert steps[0].expert_action == expert_policy[e_idx]
    never = B.AbstractSampler(p_collision=0.0)
    lengths = []
    for _ in range(200):
        s0 = task.joint_of(int(SPACE.states[rng.integers(72)]))
        acts = rng.choice(list(SPACE.actions), size=3).tolist()
        ep = never.sample_episode(s0, expert_policy, acts, rng)
        lengths.append(len(ep))
        assert 1 <= len(ep) <= 3 and not any(st.collision for st in ep)
        assert ep[0].state == s0
        for a, b in itertools.pairwise(ep):
            assert a.next_state == b.state and task.is_interaction(b.state)
        for st in ep:  # each step is a factorised designer transition
            succ = {ns for p, ns in joint.factorised_successors(st.state, st.expert_action, st.learner_action)}
            assert st.next_state in succ
        if len(ep) < 3:
            assert not task.is_interaction(ep[-1].next_state)  # the expert walked away
    assert 3 in lengths and min(lengths) < 3
    # a goto never collides, even with p = 1
    ep = always.sample_episode(start, expert_policy, [task.GOTO_RED], rng)
    assert not ep[0].collision
    with pytest.raises(ValueError, match="not in S_I"):
        always.sample_episode((3, 4, 0, 0, 2, 5, 0, 0, 0), expert_policy, [task.NOOP], rng)


def test_sampling_converges_and_tying_matters(expert_policy: np.ndarray) -> None:
    sam = B.AbstractSampler()
    runs = {
        tie: B.run_sampling(
            SPACE, sam, expert_policy, np.random.default_rng(1), true_collision=0.95, config=B.SamplingConfig(tie=tie)
        )
        for tie in ("none", "action", "all")
    }
    r = runs["all"]
    assert r.episodes == list(range(100, 1001, 100))
    assert 1000 <= r.transitions <= 1200  # ~95% of episodes end at their first step
    # pooled: ~1000 Bernoulli(0.95) draws -> sd 0.007; untied: ~3 draws per cell
    assert r.linf[-1] < 0.03 < runs["action"].linf[0]
    assert runs["none"].linf[-1] > 0.2
    assert runs["action"].linf[-1] < runs["action"].linf[0]
    assert r.counts.counts.sum() == r.transitions


def test_active_sampling_spreads_counts(expert_policy: np.ndarray) -> None:
    """Untied, the largest posterior variance is the least-visited cell: active sampling keeps the
    first steps of episodes spread over all 360 cells, random sampling does not."""
    sam = B.AbstractSampler()
    act = B.run_sampling(
        SPACE,
        sam,
        expert_policy,
        np.random.default_rng(2),
        true_collision=0.95,
        config=B.SamplingConfig(active=True, episodes=720),
    )
    rnd = B.run_sampling(
        SPACE, sam, expert_policy, np.random.default_rng(2), true_collision=0.95, config=B.SamplingConfig(episodes=720)
    )
    assert act.counts.counts.sum(axis=1).min() >= 2  # every cell visited at least twice
    assert rnd.counts.counts.sum(axis=1).min() == 0
    # no cell is left at the prior, so the mean per-cell error is smaller (L∞ itself stays
    # large untied: a cell with 2 draws can be off by 0.7 - see the tying options)
    err = {k: np.abs(r.counts.collision_mean() - 0.95).mean() for k, r in (("act", act), ("rnd", rnd))}
    assert err["act"] < err["rnd"]


def test_choose_active_breaks_ties_with_the_rng() -> None:
    counts = B.DirichletCounts(SPACE)
    picks = {B.choose_active(counts, np.random.default_rng(seed)) for seed in range(20)}
    assert len(picks) > 10  # all cells tie at the prior
    assert B.choose_active(counts, np.random.default_rng(5)) == B.choose_active(counts, np.random.default_rng(5))
    s = si_state()
    c = SPACE.cell(s, task.NOOP)
    assert c is not None
    for cell in range(360):  # every cell but c has seen 10 outcomes: c has the largest variance
        if cell != c:
            counts.counts[cell] = (9.0, 1.0)
    assert B.choose_active(counts, np.random.default_rng(0)) == c


def test_linf_next_state_never_exceeds_linf(expert_policy: np.ndarray) -> None:
    factor = B.no_collision_factor(SPACE, expert_policy)
    assert factor.min() >= 0.0 and factor.max() == pytest.approx(1.0)
    # noop against an expert that noops (table empty, hand empty): the collision changes nothing
    s = si_state(0, 0, 0, 0, 1)
    assert expert_policy[task.state_index(task.split_joint(s)[0])] == task.NOOP
    c = SPACE.cell(s, task.NOOP)
    assert c is not None and factor[c] == 0.0
    r = B.run_sampling(
        SPACE, B.AbstractSampler(), expert_policy, np.random.default_rng(3), true_collision=0.95, factor=factor
    )
    assert all(a <= b + 1e-12 for a, b in zip(r.linf_next_state, r.linf, strict=True))


def test_collision_table_covers_the_joint_space(expert_policy: np.ndarray) -> None:
    counts = B.DirichletCounts(SPACE)
    s = si_state(2, 1, 0, 0, 0)
    counts.update(B.Step(s, task.PICKUP, task.EXTEND, s, True))
    tab = B.collision_table(counts)
    assert tab.shape == (task.N_JOINT_STATES, task.N_ACTIONS)
    mask = joint.interaction_mask()
    assert mask.sum() == 648 and (tab[~mask] == 0).all()
    # a learner goto is collision-free with its arm closed; with it extended it is a noop over the table
    arm_ext = np.array([task.joint_of(int(j))[7] == task.ARM_EXTENDED for j in range(task.N_JOINT_STATES)])
    assert (tab[~arm_ext, task.GOTO_PICKUP] == 0).all()
    ext = mask & arm_ext
    assert ext.any() and (tab[ext, task.GOTO_RED] == tab[ext, task.NOOP]).all()
    assert tab[ext, task.NOOP] == pytest.approx(0.5)
    assert tab[task.joint_index(s), task.EXTEND] == pytest.approx(2 / 3)
    # the same configuration in other lanes shares the cell
    assert tab[task.joint_index((1, 5, 2, 1, 3, 5, 0, 0, 0)), task.EXTEND] == pytest.approx(2 / 3)
    assert tab[task.joint_index((1, 5, 2, 1, 3, 5, 0, 0, 0)), task.NOOP] == pytest.approx(0.5)


def test_bench_bayes_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["bench", "bayes", "--json", "--seeds", "2", "--episodes", "200"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["episodes"] == [100, 200]
    assert len(out["linf_mean"]) == 2 and len(out["linf_active_mean"]) == 2
    assert set(out["ties"]) == set(B.TIES)
    assert out["abstract_episodes_per_s"] > 0
    assert "machine" in out and "versions" in out
