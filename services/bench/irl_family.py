"""``apprentice bench irl --family N --seed S``: IRL on a family of experts of other rewards.

The family (documented here and in docs/experts.md):

* each sorting reward ``red_in_red``, ``green_in_green`` uniform in [1, 10], each wrong-bin
  weight ``red_in_green``, ``green_in_red`` uniform in [-10, 0], ``action_penalty`` uniform in
  [-2, -0.05], drawn from ``numpy.random.default_rng(S)``;
* an expert is kept only if it sorts at least one debris in a rollout of its optimal policy
  (under these ranges about two draws in three never find sorting worth the walk); the number
  dropped is reported;
* its demonstrations: its optimal policy (lowest index among tied actions) played under the
  designer model from its start state (:func:`services.nodes.planner.mdp.demonstration`) until it
  finishes or goes idle, 5 and 20 episodes, whole, and 5 episodes cut after their fifth sort
  (a closed observation window: a prefix).

Methods, each measured on the same demonstrations in the same run:

* **ours** - :func:`services.nodes.planner.pipeline.learn_reward`: MaxEnt IRL with the designer's sign
  prior (:data:`services.nodes.planner.mdp.SIGN_PRIOR`), the idle preference, and the committee vote
  (:mod:`services.nodes.planner.posterior`);
* **plain** - the same MaxEnt IRL with none of those: no weight bounds, no idle action, no vote;
* **bc** - behaviour cloning: the demonstrated action (the most frequent) where a state was seen,
  the most common demonstrated action elsewhere;
* **oracle prior** - the vote with a committee drawn from the family's own distribution (another
  seed): the Bayes-optimal learner for this family. It is not a method (the learner does not
  know the family); it measures how much of the divergence no learner can avoid, because the
  demonstrations do not decide those states.

Per vector and in aggregate: tie-aware policy divergence over all 216 states and over visited
states, ILE, wall time of one IRL run (the committees are built once per run and reported
apart). A vector misses when ours is above the target for its configuration; each miss says
where: wrong states the demonstrations visited, and unvisited ones where the committee was split
(the data leave them open) or unanimous (the prior decided).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocols import task
from services.nodes.planner import mdp as mdp_mod
from services.nodes.planner import measures, pipeline, posterior

LOW = (1.0, 1.0, -10.0, -10.0, -2.0)
HIGH = (10.0, 10.0, 0.0, 0.0, -0.05)
CONFIGS = (("20_full", 20, 0), ("5_full", 5, 0), ("5_cut", 5, 5))
TARGETS = {"20_full": 1.0, "5_full": 2.0, "5_cut": 3.0}
CURVE_EPISODES = (1, 2, 5, 10, 20)

Demos = tuple[list[list[tuple[int, int]]], list[str]]


def draw_weights(rng: np.random.Generator) -> np.ndarray:
    out: np.ndarray = rng.uniform(LOW, HIGH)
    return out


@dataclass(frozen=True)
class Expert:
    weights: np.ndarray
    params: task.TaskParams
    mdp: mdp_mod.MDP
    truth: measures.Truth


def family(n: int, seed: int) -> tuple[list[Expert], int]:
    """``n`` experts that sort, and how many draws were dropped for never sorting."""
    rng = np.random.default_rng(seed)
    out: list[Expert] = []
    dropped = 0
    while len(out) < n:
        w = draw_weights(rng)
        params = dataclasses.replace(task.DEFAULT_PARAMS, true_weights=tuple(float(x) for x in w))
        m = mdp_mod.debris_mdp(params)
        tr = measures.truth(m)
        steps, _ = mdp_mod.demonstration(tr.policy, np.random.default_rng(seed), params)
        if not any(mdp_mod.is_sort_step(m, s, a) for s, a in steps):
            dropped += 1
            continue
        out.append(Expert(w, params, m, tr))
    return out, dropped


def demonstrations(e: Expert, episodes: int, cut: int, seed: int) -> Demos:
    rng = np.random.default_rng(seed)
    demos = [mdp_mod.demonstration(e.truth.policy, rng, e.params) for _ in range(episodes)]
    pairs = [mdp_mod.cut_with_end(e.mdp, t, end, cut) for t, end in demos]
    return [t for t, _ in pairs], [end for _, end in pairs]


def behaviour_cloning(n_states: int, n_actions: int, trajectories: Sequence[Sequence[tuple[int, int]]]) -> np.ndarray:
    """The most frequent demonstrated action in each seen state; the most common action elsewhere."""
    counts = np.zeros((n_states, n_actions))
    for t in trajectories:
        for s, a in t:
            counts[s, a] += 1
    common = int(np.argmax(counts.sum(axis=0)))
    out: np.ndarray = np.where(counts.sum(axis=1) > 0, np.argmax(counts, axis=1), common).astype(np.int64)
    return out


Method = Callable[[Expert, list[list[tuple[int, int]]], list[str]], tuple[np.ndarray, float]]


def make_ours(committee: posterior.Committee) -> Method:
    def ours(e: Expert, trajs: list[list[tuple[int, int]]], ends: list[str]) -> tuple[np.ndarray, float]:
        m = dataclasses.replace(e.mdp, true_weights=None)
        rep = pipeline.learn_reward(m, trajs, ends=ends, committee=committee)
        return rep.policy, rep.wall_s

    return ours


def plain(e: Expert, trajs: list[list[tuple[int, int]]], ends: list[str]) -> tuple[np.ndarray, float]:
    m = dataclasses.replace(e.mdp, true_weights=None, weight_bounds=(), idle_action=None)
    rep = pipeline.learn_reward(m, trajs, ends=ends, vote=False)
    return rep.policy, rep.wall_s


def bc(e: Expert, trajs: list[list[tuple[int, int]]], _ends: list[str]) -> tuple[np.ndarray, float]:
    t0 = time.perf_counter()
    pol = behaviour_cloning(e.mdp.n_states, e.mdp.n_actions, trajs)
    return pol, time.perf_counter() - t0


def oracle(committee: posterior.Committee) -> Method:
    def f(e: Expert, trajs: list[list[tuple[int, int]]], _ends: list[str]) -> tuple[np.ndarray, float]:
        t0 = time.perf_counter()
        steps = np.concatenate([np.asarray(t, dtype=np.int64).reshape(-1, 2) for t in trajs])
        v = posterior.vote(committee, steps, [np.full(e.mdp.n_states, task.NOOP)])
        return v.policy, time.perf_counter() - t0

    return f


def score(e: Expert, pol: np.ndarray, trajs: list[list[tuple[int, int]]]) -> dict[str, Any]:
    vis = measures.visited_states(trajs)
    d = measures.policy_divergence(e.truth, pol, vis)
    return {
        "div_pct": d.pct,
        "visited_div_pct": d.visited_pct,
        "ile": measures.ile(e.mdp, e.truth, pol)[0],
        "wrong": d.wrong_states,
        "visited": set(int(s) for s in vis),
    }


def why(
    e: Expert, trajs: list[list[tuple[int, int]]], ends: list[str], s: dict[str, Any], committee: posterior.Committee
) -> str:
    """Where a miss is: wrong visited states; unvisited ones the kept committee was split on (the
    demonstrations leave them open) or unanimous on (the prior decided them)."""
    steps = np.concatenate([np.asarray(t, dtype=np.int64).reshape(-1, 2) for t in trajs])
    v = posterior.vote(committee, steps, [np.full(e.mdp.n_states, task.NOOP)])
    share = committee.optimal[v.kept].mean(axis=0)
    wrong = list(s["wrong"])
    seen = [x for x in wrong if x in s["visited"]]
    split = [x for x in wrong if x not in s["visited"] and share[x].max() < 1.0]
    rest = len(wrong) - len(seen) - len(split)
    return (
        f"{len(wrong)} wrong states: {len(seen)} visited, {len(split)} unvisited where the kept rewards"
        f" disagree, {rest} unvisited where they agree; demonstrations end {'/'.join(sorted(set(ends)))}"
    )


def run_family(
    n: int,
    seed: int,
    *,
    progress: bool = False,
    figure: Path | None = None,
    committee_size: int = posterior.DEFAULT_SIZE,
) -> dict[str, Any]:
    """The family benchmark's figures (module docstring)."""
    from tqdm import tqdm

    t_all = time.perf_counter()
    experts, dropped = family(n, seed)
    m0 = mdp_mod.debris_mdp()
    t0 = time.perf_counter()
    committee = posterior.committee_for(m0, posterior.default_prior(m0, size=committee_size))
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    oracle_prior = posterior.Prior(
        posterior.prior_signs(m0), size=committee_size, seed=seed + 1, kind="box", low=LOW, high=HIGH
    )
    oracle_committee = posterior.build_committee(m0, posterior.draw_prior(oracle_prior))
    oracle_build_s = time.perf_counter() - t0
    methods: dict[str, Method] = {
        "ours": make_ours(committee),
        "plain": plain,
        "bc": bc,
        "oracle": oracle(oracle_committee),
    }
    per_vector: list[dict[str, Any]] = []
    agg: dict[str, dict[str, list[dict[str, Any]]]] = {k: {c: [] for c, _, _ in CONFIGS} for k in methods}
    curve: dict[str, dict[int, list[float]]] = {k: {e: [] for e in CURVE_EPISODES} for k in methods}
    misses: list[dict[str, Any]] = []
    for i, e in enumerate(tqdm(experts, desc="family", unit="expert", disable=not progress)):
        row: dict[str, Any] = {"vector": i, "weights": [round(float(x), 4) for x in e.weights]}
        for cname, episodes, cut in CONFIGS:
            trajs, ends = demonstrations(e, episodes, cut, seed * 1000 + i)
            row[f"ends_{cname}"] = {k: ends.count(k) for k in task.TRAJECTORY_ENDS if k in ends}
            for mname, f in methods.items():
                pol, wall = f(e, trajs, ends)
                sc = score(e, pol, trajs)
                sc["wall_s"] = wall
                agg[mname][cname].append(sc)
                row[f"{mname}_{cname}"] = {
                    "div_pct": round(sc["div_pct"], 3),
                    "visited_div_pct": round(sc["visited_div_pct"], 3),
                    "ile": round(sc["ile"], 3),
                    "wall_s": round(wall, 4),
                }
            s_ours = agg["ours"][cname][-1]
            if s_ours["div_pct"] > TARGETS[cname]:
                misses.append(
                    {
                        "vector": i,
                        "config": cname,
                        "div_pct": round(s_ours["div_pct"], 3),
                        "why": why(e, trajs, ends, s_ours, committee),
                    }
                )
        for n_ep in CURVE_EPISODES:
            trajs, ends = demonstrations(e, n_ep, 0, seed * 1000 + i)
            for mname in methods:
                pol, _ = methods[mname](e, trajs, ends)
                curve[mname][n_ep].append(score(e, pol, trajs)["div_pct"])
        per_vector.append(row)
    out: dict[str, Any] = {"family_n": len(experts), "family_dropped": dropped, "family_seed": seed}
    prefix = {"ours": "family", "plain": "family_plain", "bc": "family_bc", "oracle": "family_oracle"}
    for mname, p in prefix.items():
        for cname, _, _ in CONFIGS:
            rows = agg[mname][cname]
            div = [r["div_pct"] for r in rows]
            out[f"{p}_mean_div_{cname}_pct"] = float(np.mean(div))
            out[f"{p}_worst_div_{cname}_pct"] = float(np.max(div))
            out[f"{p}_mean_visited_div_{cname}_pct"] = float(np.mean([r["visited_div_pct"] for r in rows]))
            out[f"{p}_mean_ile_{cname}"] = float(np.mean([r["ile"] for r in rows]))
    walls = [r["wall_s"] for c in agg["ours"].values() for r in c]
    out["family_wall_s_max"] = float(np.max(walls))
    out["family_wall_s_mean"] = float(np.mean(walls))
    out["family_committee_build_s"] = build_s
    out["family_committee_policies"] = committee.policies
    out["family_committee_size"] = committee_size
    out["family_oracle_committee_build_s"] = oracle_build_s
    out["family_finishing_experts"] = sum(1 for r in per_vector if set(r["ends_20_full"]) == {task.END_FINISHED})
    finish = [i for i, r in enumerate(per_vector) if set(r["ends_20_full"]) == {task.END_FINISHED}]
    if finish:
        out["family_finishing_mean_div_20_full_pct"] = float(
            np.mean([agg["ours"]["20_full"][i]["div_pct"] for i in finish])
        )
        out["family_finishing_worst_div_20_full_pct"] = float(
            np.max([agg["ours"]["20_full"][i]["div_pct"] for i in finish])
        )
    out["family_targets_pct"] = TARGETS
    out["family_misses"] = misses
    out["family_curve"] = {m: {str(k): float(np.mean(v)) for k, v in c.items()} for m, c in curve.items()}
    out["family_vectors"] = per_vector
    out["family_bench_wall_s"] = time.perf_counter() - t_all
    if figure is not None:
        draw_curve(out["family_curve"], figure, len(experts), seed)
        out["family_figure"] = str(figure)
    return out


def draw_curve(curve: dict[str, dict[str, float]], path: Path, n: int, seed: int) -> None:
    """Mean divergence against the number of whole demonstrations, per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {
        "ours": "ours (MaxEnt + sign prior + committee vote)",
        "plain": "plain MaxEnt",
        "bc": "behaviour cloning",
        "oracle": "vote with the family as prior (a floor, not a method)",
    }
    fig, ax = plt.subplots(figsize=(7.0, 4.4), dpi=100)
    for mname, pts in curve.items():
        xs = [int(k) for k in pts]
        style = ":" if mname == "oracle" else "-"
        ax.plot(xs, [pts[k] for k in pts], marker="o", linestyle=style, label=labels.get(mname, mname))
    ax.axhline(1.71, color="grey", linestyle="--", linewidth=1, label="thesis, default expert (1.71 %)")
    ax.set_xscale("log")
    ax.set_xticks(list(CURVE_EPISODES))
    ax.set_xticklabels([str(x) for x in CURVE_EPISODES])
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_xlabel("whole demonstrations (episodes)")
    ax.set_ylabel("policy divergence, % of 216 states (mean)")
    ax.set_title(f"IRL on {n} experts of other rewards (family seed {seed})")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="center right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def print_family(out: dict[str, Any]) -> None:
    """The family figures as tables (``--json`` prints them whole)."""
    print(
        f"IRL on a family of {out['family_n']} experts (seed {out['family_seed']}; {out['family_dropped']} draws"
        f" dropped: they never sort); committee of {out['family_committee_size']} directions built in"
        f" {out['family_committee_build_s']:.1f} s ({out['family_committee_policies']} distinct policies)"
    )
    print("  tie-aware policy divergence, % of 216 states: mean (worst) [visited states, mean]")
    print(
        f"  {'demonstrations':<16}{'ours':>22}{'plain MaxEnt':>22}{'behaviour cloning':>22}{'oracle prior':>22}  target"
    )
    for cname, _, _ in CONFIGS:
        cells = []
        for p in ("family", "family_plain", "family_bc", "family_oracle"):
            cells.append(
                f"{out[f'{p}_mean_div_{cname}_pct']:.2f} ({out[f'{p}_worst_div_{cname}_pct']:.1f})"
                f" [{out[f'{p}_mean_visited_div_{cname}_pct']:.2f}]"
            )
        print(f"  {cname.replace('_', ' '):<16}" + "".join(f"{c:>22}" for c in cells) + f"  <= {TARGETS[cname]:g}")
    print(f"  IRL wall time per run: mean {out['family_wall_s_mean']:.3f} s, max {out['family_wall_s_max']:.3f} s")
    if "family_finishing_mean_div_20_full_pct" in out:
        print(
            f"  experts that finish every episode ({out['family_finishing_experts']}): 20 full mean"
            f" {out['family_finishing_mean_div_20_full_pct']:.2f} %,"
            f" worst {out['family_finishing_worst_div_20_full_pct']:.2f} %"
        )
    print("  per vector (ours, % of states: 20 full / 5 full / 5 cut):")
    for r in out["family_vectors"]:
        w = ", ".join(f"{x:g}" for x in r["weights"])
        divs = " / ".join(f"{r[f'ours_{c}']['div_pct']:.2f}" for c, _, _ in CONFIGS)
        print(f"    {r['vector']:>3}  ({w})  {divs}   ends {r['ends_20_full']}")
    if out["family_misses"]:
        print("  misses:")
        for miss in out["family_misses"]:
            print(f"    vector {miss['vector']} {miss['config']}: {miss['div_pct']:.2f} % - {miss['why']}")
    if "family_figure" in out:
        print(f"  figure: {out['family_figure']}")
