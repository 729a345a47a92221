"""``apprentice bench irl``: our MaxEnt IRL against the PyPI package irl-maxent
(0.1.0) on the exported problem, in the same run.

Both read the same ``apprentice export-mdp`` file (written to a temporary
directory): the 216-state debris MDP and synthetic 12-debris expert
demonstrations (one per trial).

* **ours**: :func:`services.nodes.planner.irl.maxent_irl` on the state-action MDP,
  one demonstration per trial; wall time to convergence and policy divergence.
* **irl-maxent** learns state-only rewards, so it runs on the post-decision MDP:
  states ``x = (s, a)`` (the state and the label of the action just chosen)
  reachable from the start state - 496 of them - with ``phi(x) = phi(s, a)``,
  ``P(x' = (s', a') | x, a') = T(s' | s, a)``, terminal states those whose
  successor is "table and hand empty". Its own functions run the algorithm
  (``feature_expectation_from_trajectories``, ``initial_probabilities_from_trajectories``,
  ``compute_expected_svf`` for plain MaxEnt, ``compute_expected_causal_svf``
  with gamma = 0.99 for the causal variant, its ``Sga`` optimiser with a
  normalised gradient); we only drive its outer loop so that the work can be
  capped. It runs in a child process (``python -m services.bench.irl --worker``)
  that is stopped at the wall budget, because one causal gradient step alone
  takes ~30 s here. Its learned reward is linear in the features, so its
  weights map back to the original problem: the greedy policy of ``theta .
  phi(s, a)`` there gives its policy divergence. irl-maxent 0.1.0 calls
  ``np.float`` (removed in NumPy 1.24); the worker gives its module a NumPy view
  with that alias, nothing else is changed.

``speedup_vs_irl_maxent`` = irl-maxent's wall time / ours on the same
demonstration. When irl-maxent does not converge within its budget (the
default), that is a lower bound (``speedup_is_lower_bound``).
"""

from __future__ import annotations

import argparse
import json
import os
import selectors
import sys
import tempfile
import time
import types
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from protocols import task
from protocols.service import UsageError
from services.bench.common import emit
from services.nodes.planner import export, irl, measures
from services.nodes.planner import mdp as mdp_mod
from services.run import procs


def post_decision(m: mdp_mod.MDP, start: int) -> tuple[list[tuple[int, int]], np.ndarray, np.ndarray, list[int]]:
    """The post-decision MDP reachable from ``start``: states ``xs[i] = (s, a)``, irl-maxent's
    ``P[x, x', a']`` (from, to, action), state features ``F[x, k] = phi[s, a, k]`` and the
    terminal states (successor is done: the table and the hand are empty)."""
    Td = m.dense_T()
    S, A = m.n_states, m.n_actions
    states = m.states if m.states is not None else np.zeros((S, 5), dtype=np.int64)

    def done(s: int) -> bool:
        return bool(states[s][4] == task.IS_EMPTY and states[s][2] == task.H_NONE)

    seen = {(start, a): None for a in range(A)}
    queue = deque(seen)
    while queue:
        s, a = queue.popleft()
        for s2 in np.flatnonzero(Td[s, a]):
            for a2 in range(A):
                if (int(s2), a2) not in seen:
                    seen[(int(s2), a2)] = None
                    queue.append((int(s2), a2))
    xs = sorted(seen)
    idx = {x: i for i, x in enumerate(xs)}
    N = len(xs)
    P = np.zeros((N, N, A))
    for i, (s, a) in enumerate(xs):
        for s2 in np.flatnonzero(Td[s, a]):
            for a2 in range(A):
                P[i, idx[(int(s2), a2)], a2] = Td[s, a, s2]
    F = np.array([m.phi[s, a] for s, a in xs])
    terminal = [i for i, (s, a) in enumerate(xs) if all(done(int(s2)) for s2 in np.flatnonzero(Td[s, a]))]
    return xs, P, F, terminal


def _numpy_with_float_alias() -> types.ModuleType:
    view = types.ModuleType("numpy")
    view.__dict__.update(np.__dict__)
    view.float = float  # type: ignore[attr-defined]
    return view


def worker(path: Path, trial: int, variant: str, max_steps: int, lr: float) -> int:
    """Run irl-maxent on trial ``trial`` of the exported problem, one JSON line per gradient step."""
    import irl_maxent.maxent as X
    import irl_maxent.optimizer as O
    import irl_maxent.trajectory as TJ

    X.np = _numpy_with_float_alias()
    m, trajs, _ = export.load(path)
    demo = trajs[trial]
    xs, P, F, terminal = post_decision(m, int(demo[0][0]))
    idx = {x: i for i, x in enumerate(xs)}
    tj = TJ.Trajectory([(idx[demo[t]], demo[t + 1][1], idx[demo[t + 1]]) for t in range(len(demo) - 1)])
    t0 = time.perf_counter()
    e_features = X.feature_expectation_from_trajectories(F, [tj])
    p_initial = X.initial_probabilities_from_trajectories(len(xs), [tj])
    optim = O.Sga(lr=O.linear_decay(lr0=lr)).normalize_grad()
    theta = O.Constant(0.0)(F.shape[1])
    optim.reset(theta)
    print(json.dumps({"states": len(xs), "terminal": len(terminal)}), flush=True)
    eps = 1e-4
    for step in range(1, max_steps + 1):
        theta_old = theta.copy()
        with np.errstate(all="ignore"):
            if variant == "plain":
                svf = X.compute_expected_svf(P, p_initial, terminal, F @ theta)
            else:
                svf = X.compute_expected_causal_svf(P, p_initial, terminal, F @ theta, m.gamma)
            grad = e_features - F.T @ svf
            optim.step(grad)
        delta = float(np.max(np.abs(theta_old - theta)))
        finite = bool(np.isfinite(theta).all())
        line = {"step": step, "theta": theta.tolist() if finite else None, "delta": delta if finite else None}
        print(json.dumps({**line, "wall_s": time.perf_counter() - t0, "finite": finite}), flush=True)
        if not finite or delta <= eps:
            print(json.dumps({"done": True, "converged": finite}), flush=True)
            return 0
    print(json.dumps({"done": True, "converged": False}), flush=True)
    return 0


def run_worker(path: Path, trial: int, variant: str, budget_s: float, max_steps: int, lr: float) -> dict[str, Any]:
    """Start the worker, read its steps until it finishes or ``budget_s`` passes, stop it."""
    argv = procs.python_module(
        "services.bench.irl",
        "--worker",
        str(path),
        "--trial",
        str(trial),
        "--variant",
        variant,
        "--max-steps",
        str(max_steps),
        "--lr",
        str(lr),
    )
    env = {"PYTHONPATH": str(Path(__file__).resolve().parents[2]) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = procs.spawn(argv, env=env, stdout=-1, stderr=-1)
    t0 = time.perf_counter()
    steps: list[dict[str, Any]] = []
    info: dict[str, Any] = {}
    done: dict[str, Any] = {}
    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    sel = selectors.DefaultSelector()
    sel.register(fd, selectors.EVENT_READ)
    buf = b""
    try:
        while not done:
            left = budget_s - (time.perf_counter() - t0)
            if left <= 0 or not sel.select(timeout=left):
                break
            chunk = os.read(fd, 1 << 16)  # raw reads: a buffered readline could hide lines from select
            if not chunk:
                break
            buf += chunk
            *lines, buf = buf.split(b"\n")
            for line in lines:
                msg = json.loads(line)
                if "step" in msg:
                    steps.append(msg)
                elif "done" in msg:
                    done = msg
                else:
                    info = msg
    finally:
        sel.close()
        rc = procs.stop(proc, sigint_s=1.0, sigterm_s=1.0)
    stderr = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
    if not steps and not done and rc not in (0, -2, -9, -15, 130):
        raise RuntimeError(f"irl-maxent worker failed (exit {rc}): {stderr.strip().splitlines()[-1:]}")
    last = steps[-1] if steps else {}
    return {
        "variant": variant,
        "steps": len(steps),
        "converged": bool(done.get("converged", False)),
        "finished": bool(done),
        "wall_s": float(last.get("wall_s", time.perf_counter() - t0)) if done else time.perf_counter() - t0,
        "theta": last.get("theta"),
        "finite": bool(last.get("finite", False)),
        "states": info.get("states"),
        "terminal_states": info.get("terminal"),
        "step_wall_s": [s["wall_s"] for s in steps],
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--family",
        type=int,
        default=0,
        metavar="N",
        help="instead of the irl-maxent comparison: IRL on N experts of other rewards drawn from the documented"
        " family (services/bench/irl_family.py), against behaviour cloning and plain MaxEnt (0: off)",
    )
    p.add_argument(
        "--figure",
        type=Path,
        default=Path("runs/bench/irl_family.png"),
        metavar="PNG",
        help="with --family: where to draw divergence against the number of demonstrations",
    )
    p.add_argument(
        "--committee-size",
        type=int,
        default=4000,
        metavar="K",
        help="with --family: reward directions in the committee (services/nodes/planner/posterior.py)",
    )
    p.add_argument("--no-progress", dest="progress", action="store_false", help="with --family: no progress bar")
    p.add_argument("--trials", type=int, default=3, help="synthetic 12-debris demonstrations for ours (default 3)")
    p.add_argument("--seed", type=int, default=0, help="seed of the demonstrations and of the --family draws (0)")
    p.add_argument(
        "--irl-maxent-budget",
        type=float,
        default=90.0,
        metavar="S",
        help="wall seconds for irl-maxent's causal variant on trial 0 (default 90)",
    )
    p.add_argument("--irl-maxent-steps", type=int, default=200, metavar="N", help="its gradient-step cap (200)")
    p.add_argument("--irl-maxent-lr", type=float, default=1.0, help="its Sga learning rate (normalised grad)")
    p.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--trial", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--variant", choices=("plain", "causal"), default="causal", help=argparse.SUPPRESS)
    p.add_argument("--max-steps", type=int, default=200, help=argparse.SUPPRESS)
    p.add_argument("--lr", type=float, default=1.0, help=argparse.SUPPRESS)


def divergence_of(
    m: mdp_mod.MDP, tr: measures.Truth, theta: list[float] | None, visited: np.ndarray
) -> dict[str, float]:
    if theta is None:
        return {"pct": float("nan"), "visited_pct": float("nan"), "ile": float("nan")}
    from services.nodes.planner import solve

    best = solve.optimal_solution(m.T, m.reward(theta), m.gamma)
    d = measures.policy_divergence(tr, best.policy, visited)
    return {"pct": d.pct, "visited_pct": d.visited_pct, "ile": measures.ile(m, tr, best.policy)[0]}


def run(args: argparse.Namespace) -> int:
    if args.family < 0:
        raise UsageError(f"--family {args.family}: must be >= 0")
    if args.committee_size < 1:
        raise UsageError(f"--committee-size {args.committee_size}: must be >= 1")
    if args.family:
        from services.bench import irl_family

        fam = irl_family.run_family(
            args.family,
            args.seed,
            progress=args.progress and not args.json,
            figure=args.figure,
            committee_size=args.committee_size,
        )
        if args.json:
            emit(fam, as_json=True, title="")
        else:
            irl_family.print_family(fam)
        return 0
    if args.trials < 1:
        raise UsageError(f"--trials {args.trials}: need at least 1")
    if args.irl_maxent_budget <= 0 or args.irl_maxent_steps < 1:
        raise UsageError("--irl-maxent-budget and --irl-maxent-steps must be positive")
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="apprentice-bench-irl-") as tmp:
        path = Path(tmp) / "problem.npz"
        m0 = mdp_mod.debris_mdp()
        export.write(path, export.problem_arrays(m0, export.synthetic_trajectories(m0, args.trials, args.seed)))
        m, trajs, _ = export.load(path)
        tr = measures.truth(m)
        ours = []
        for t in trajs:
            res = irl.maxent_irl(m, [t])
            d = measures.policy_divergence(tr, res.greedy_policy, measures.visited_states([t]))
            ours.append(
                {
                    "wall_s": res.wall_s,
                    "divergence_pct": d.pct,
                    "visited_pct": d.visited_pct,
                    "ile": measures.ile(m, tr, res.greedy_policy)[0],
                    "iterations": res.iterations,
                    "evaluations": res.evaluations,
                    "converged": res.converged,
                    "weights": res.weights.tolist(),
                }
            )
        five = []
        for t in trajs:
            cut, end = mdp_mod.cut_with_end(m, t, mdp_mod.end_of(m, t), 5)
            res5 = irl.maxent_irl(m, [cut], truncated=mdp_mod.is_prefix(end))
            five.append(
                (
                    measures.policy_divergence(tr, res5.greedy_policy).pct,
                    measures.ile(m, tr, res5.greedy_policy)[0],
                    res5.wall_s,
                )
            )
        plain = run_worker(path, 0, "plain", min(30.0, args.irl_maxent_budget), 5, args.irl_maxent_lr)
        causal = run_worker(path, 0, "causal", args.irl_maxent_budget, args.irl_maxent_steps, args.irl_maxent_lr)
    visited = measures.visited_states([trajs[0]])
    dc = divergence_of(m, tr, causal["theta"], visited)
    first = ours[0]
    per_step_ours = first["wall_s"] / max(1, first["evaluations"])
    per_step_theirs = float(np.mean(np.diff([0.0, *causal["step_wall_s"]]))) if causal["step_wall_s"] else float("nan")
    figures: dict[str, Any] = {
        "trials": args.trials,
        "divergence_pct": first["divergence_pct"],
        "wall_s": first["wall_s"],
        "ile": first["ile"],
        "converged": first["converged"],
        "iterations": first["iterations"],
        "divergence_pct_mean": float(np.mean([o["divergence_pct"] for o in ours])),
        "wall_s_mean": float(np.mean([o["wall_s"] for o in ours])),
        "ile_mean": float(np.mean([o["ile"] for o in ours])),
        "divergence_5_debris_pct_mean": float(np.mean([f[0] for f in five])),
        "ile_5_debris_mean": float(np.mean([f[1] for f in five])),
        "wall_s_5_debris_mean": float(np.mean([f[2] for f in five])),
        "weights": first["weights"],
        "irl_maxent_divergence_pct": dc["pct"],
        "irl_maxent_visited_pct": dc["visited_pct"],
        "irl_maxent_ile": dc["ile"],
        "irl_maxent_wall_s": causal["wall_s"],
        "irl_maxent_steps": causal["steps"],
        "irl_maxent_converged": causal["converged"],
        "irl_maxent_weights": causal["theta"],
        "irl_maxent_states": causal["states"],
        "irl_maxent_terminal_states": causal["terminal_states"],
        "irl_maxent_s_per_gradient_step": per_step_theirs,
        "irl_maxent_plain_finite": plain["finite"],
        "irl_maxent_plain_steps": plain["steps"],
        "speedup_vs_irl_maxent": causal["wall_s"] / first["wall_s"],
        "speedup_is_lower_bound": not causal["converged"],
        "s_per_gradient_evaluation": per_step_ours,
        "per_gradient_speedup": per_step_theirs / per_step_ours,
        "bench_wall_s": time.perf_counter() - t_all,
    }
    emit(figures, as_json=args.json, title="MaxEnt IRL: ours vs irl-maxent 0.1.0 (same exported problem, trial 0)")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(prog="python -m services.bench.irl")
    add_arguments(ap)
    a = ap.parse_args()
    if a.worker is None:
        ap.error("--worker FILE is required when run as a module (use 'apprentice bench irl')")
    sys.exit(worker(a.worker, a.trial, a.variant, a.max_steps, a.lr))
