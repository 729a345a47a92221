"""``apprentice export-mdp --out FILE.npz``: the debris MDP and demonstrations, so
that other IRL libraries can be run on exactly our problem.

Usage::

    apprentice export-mdp --out mdp.npz                          # 1 synthetic trajectory, seed 0
    apprentice export-mdp --out mdp.npz --synthetic 20 --seed 7  # 20 synthetic expert episodes
    apprentice export-mdp --out mdp.npz --trajectories demos.npz # demonstrations from a file
    apprentice export-mdp --out mdp.npz --max-debris 5           # each cut to its first 5 sorts
    apprentice export-mdp --out mdp.npz --synthetic 20 --expert-weights 8,12,-4,-9,-0.25  # another expert

The ``.npz`` (numpy ``savez_compressed``) holds, with S = 216 states, A = 8
actions, K = 5 features:

==================  ===================  ==============================================
key                 shape, dtype         meaning
==================  ===================  ==============================================
``T``               (S, A, S) float32    ``T[s, a, s']`` designer transition model
``T_data``,         CSR parts (float64,  the same as CSR of shape (S*A, S), row
``T_indices``,      int64)               ``s*A + a`` (exact float64 probabilities)
``T_indptr``
``phi``             (S, A, K) float64    ``phi[s, a, k]`` binary features
``p0``              (S,) float64         start distribution (the expert's start state)
``gamma``           () float64           discount
``true_weights``    (K,) float64         the expert's reward weights (``--expert-weights``,
                                         default DESIGN.md's)
``feature_names``   (K,) str             ``protocols.task.FEATURES``
``action_names``    (A,) str             ``protocols.task.ACTIONS``
``state_variables`` (5,) str             ``x, y, hand, arm, empty``
``states``          (S, 5) int64         ``states[s]`` = (x 1..3, y 1..6, hand 0..2
                                         none/red/green, arm 0..1 closed/extended,
                                         empty 0..1 no/yes)
``traj_states``     (N,) int64           all demonstrations' state indices, concatenated
``traj_actions``    (N,) int64           their action indices
``traj_offsets``    (n+1,) int64         trajectory i = ``[offsets[i], offsets[i+1])``
``traj_truncated``  (n,) bool            trajectory i is a prefix of a longer episode
                                         (it ends with debris on the table, e.g. after a
                                         ``--max-debris`` cut): model it as one, not as
                                         the expert stopping (services.nodes.planner.irl);
                                         = ``traj_end == "window"``
``traj_end``        (n,) str             how trajectory i ended: ``finished``, ``window``
                                         (its observation window closed: a prefix) or
                                         ``idle`` (protocols.task.TRAJECTORY_ENDS)
``weight_low``,     (K,) float64         sign prior on the weights (-inf / +inf: free);
``weight_high``                          the default bounds ``action_penalty <= 0``
``idle_action``     () int64             the action a learner indifferent to moving
                                         takes (noop), -1 for none
``params_json``     () str               the TaskParams used, as JSON
==================  ===================  ==============================================

``--trajectories FILE`` reads an ``.npz`` with the same three ``traj_*`` arrays
(the ragged layout above; the offline tool writes it from recordings) and, if
present, ``traj_end`` and ``traj_truncated`` (so an exported problem can be read back as
input; without ``traj_end`` a trajectory flagged truncated ended ``window``, the others'
ends are guessed by :func:`services.nodes.planner.mdp.end_of`). Synthetic demonstrations are the
optimal expert of the true weights played under the designer model from its start state
until the table (exactly ``n_debris`` debris) and its hand are empty, or until it goes
idle with debris left (an expert whose weights make sorting not worth it;
:func:`services.nodes.planner.mdp.demonstration`), seeded. ``apprentice irl --from FILE.npz``
learns from such a file and scores against its ``true_weights``.
Bad arguments or files give one error line and exit code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocols import task
from protocols.service import EXIT_OK, UsageError

from . import irl, measures
from . import mdp as mdp_mod

TRAJ_KEYS = ("traj_states", "traj_actions", "traj_offsets")
PROBLEM_KEYS = (
    "T_data",
    "T_indices",
    "T_indptr",
    "phi",
    "p0",
    "gamma",
    "action_names",
    "feature_names",
    "states",
    "weight_low",
    "weight_high",
    "idle_action",
)
"""What :func:`load` needs besides the trajectories: a file with all of them holds the whole problem."""


@dataclass(frozen=True)
class Demonstrations:
    """Trajectories read from an ``.npz``, which are truncated (``traj_truncated``; default none),
    how each ended (``traj_end``; default: ``window`` where truncated, else guessed by
    :func:`services.nodes.planner.mdp.end_of`) and the file's ``true_weights`` (None without)."""

    trajectories: list[list[tuple[int, int]]]
    truncated: list[bool]
    ends: list[str]
    true_weights: tuple[float, ...] | None = None


def synthetic_demonstrations(
    m: mdp_mod.MDP,
    n: int,
    seed: int,
    params: task.TaskParams = task.DEFAULT_PARAMS,
    *,
    max_debris: int = 0,
) -> tuple[list[list[tuple[int, int]]], list[str]]:
    """``n`` demonstrations of the expert whose weights are ``m.true_weights`` (one seeded generator
    for all; :func:`services.nodes.planner.mdp.demonstration`), each cut to ``max_debris`` sorts (0: all),
    and how each ended (``protocols.task.TRAJECTORY_ENDS``)."""
    policy = measures.truth(m).policy
    rng = np.random.default_rng(seed)
    demos = [mdp_mod.demonstration(policy, rng, params) for _ in range(n)]
    return cut_all(m, [d for d, _ in demos], max_debris, [e for _, e in demos])


def synthetic_trajectories(
    m: mdp_mod.MDP,
    n: int,
    seed: int,
    params: task.TaskParams = task.DEFAULT_PARAMS,
    *,
    max_debris: int = 0,
) -> list[list[tuple[int, int]]]:
    """The trajectories of :func:`synthetic_demonstrations`."""
    return synthetic_demonstrations(m, n, seed, params, max_debris=max_debris)[0]


def cut_all(
    m: mdp_mod.MDP,
    trajectories: Sequence[Sequence[tuple[int, int]]],
    max_debris: int,
    ends: Sequence[str] | None = None,
) -> tuple[list[list[tuple[int, int]]], list[str]]:
    """Each trajectory cut to its first ``max_debris`` sorts (0: all), and how it now ends
    (:func:`services.nodes.planner.mdp.cut_with_end`; ``ends`` default: :func:`services.nodes.planner.mdp.end_of`)."""
    given = [mdp_mod.end_of(m, t) for t in trajectories] if ends is None else list(ends)
    pairs = [mdp_mod.cut_with_end(m, t, e, max_debris) for t, e in zip(trajectories, given, strict=True)]
    return [t for t, _ in pairs], [e for _, e in pairs]


def problem_arrays(
    m: mdp_mod.MDP,
    trajectories: Sequence[Sequence[tuple[int, int]]],
    params: task.TaskParams = task.DEFAULT_PARAMS,
    truncated: Sequence[bool] | None = None,
    ends: Sequence[str] | None = None,
) -> dict[str, np.ndarray]:
    """Everything :func:`write` stores, as arrays (module docstring). ``ends`` (how each trajectory
    ended) is stored as ``traj_end`` and gives ``traj_truncated`` (= ended ``window``); without
    it, ``truncated`` (default: none) and no ``traj_end``."""
    T = m.T.tocsr()
    extra: dict[str, np.ndarray] = {}
    if ends is not None:
        if len(ends) != len(trajectories):
            raise ValueError(f"ends has {len(ends)} entries for {len(trajectories)} trajectories")
        windows = [mdp_mod.is_prefix(e) for e in ends]
        if truncated is not None and list(truncated) != windows:
            raise ValueError("truncated disagrees with ends (a trajectory is truncated when it ended 'window')")
        truncated = windows
        extra["traj_end"] = np.array(list(ends), dtype=str)
    flags = [False] * len(trajectories) if truncated is None else list(truncated)
    if len(flags) != len(trajectories):
        raise ValueError(f"truncated has {len(flags)} flags for {len(trajectories)} trajectories")
    bounds = m.weight_bounds or ((None, None),) * m.n_features
    return {
        "T": m.dense_T().astype(np.float32),
        "T_data": T.data.astype(np.float64),
        "T_indices": T.indices.astype(np.int64),
        "T_indptr": T.indptr.astype(np.int64),
        "phi": m.phi.astype(np.float64),
        "p0": m.p0.astype(np.float64),
        "gamma": np.float64(m.gamma),
        "true_weights": np.asarray(m.true_weights, dtype=np.float64),
        "feature_names": np.array(m.feature_names, dtype=str),
        "action_names": np.array(m.action_names, dtype=str),
        "state_variables": np.array(("x", "y", "hand", "arm", "empty"), dtype=str),
        "states": np.asarray(m.states, dtype=np.int64),
        **mdp_mod.pack_trajectories(trajectories),
        "traj_truncated": np.array(flags, dtype=bool),
        **extra,
        "weight_low": np.array([-np.inf if lo is None else lo for lo, _ in bounds], dtype=np.float64),
        "weight_high": np.array([np.inf if hi is None else hi for _, hi in bounds], dtype=np.float64),
        "idle_action": np.int64(-1 if m.idle_action is None else m.idle_action),
        "params_json": np.array(json.dumps(dataclasses.asdict(params), sort_keys=True)),
    }


def write(path: Path, arrays: dict[str, np.ndarray]) -> None:
    try:
        with path.open("wb") as f:
            np.savez_compressed(f, **arrays)  # type: ignore[arg-type]
    except OSError as e:
        raise UsageError(f"--out {path}: cannot write ({e.strerror or e})") from None


def read_trajectories(path: Path, m: mdp_mod.MDP) -> tuple[list[list[tuple[int, int]]], list[bool]]:
    """The ragged trajectories of an ``.npz``, validated against ``m``, and which are truncated
    (its optional ``traj_truncated``; default none); UsageError naming the file. How each ended:
    :func:`read_demonstrations`."""
    d = read_demonstrations(path, m)
    return d.trajectories, d.truncated


def read_demonstrations(path: Path, m: mdp_mod.MDP, *, what: str = "--trajectories") -> Demonstrations:
    """:func:`read_trajectories` with how each trajectory ended and the file's true weights; errors
    are one UsageError naming ``what`` and the file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return _demonstrations(z, f"{what} {path}", m)
    except FileNotFoundError:
        raise UsageError(f"{what} {path}: no such file") from None
    except IsADirectoryError:
        raise UsageError(f"{what} {path}: is a directory") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise UsageError(f"{what} {path}: not a readable .npz ({e})") from None


def _demonstrations(z: Any, where: str, m: mdp_mod.MDP) -> Demonstrations:
    """The trajectories of an open ``.npz`` ``z``, validated against ``m`` (UsageError naming ``where``)."""
    missing = [k for k in TRAJ_KEYS if k not in z.files]
    if missing:
        raise UsageError(f"{where}: missing array(s) {', '.join(missing)}")
    try:
        trajs = mdp_mod.unpack_trajectories(*(z[k] for k in TRAJ_KEYS))
        irl.validate_trajectories(m, trajs)
    except ValueError as e:
        raise UsageError(f"{where}: {e}") from None
    n = len(trajs)
    cut: list[bool] | None = None
    if "traj_truncated" in z.files:
        flags = z["traj_truncated"]
        if flags.shape != (n,) or flags.dtype != np.bool_:
            raise UsageError(f"{where}: traj_truncated must be {n} booleans, got {flags.dtype} {flags.shape}")
        cut = [bool(x) for x in flags]
    if "traj_end" in z.files:
        raw = z["traj_end"]
        if raw.shape != (n,) or raw.dtype.kind != "U":
            raise UsageError(f"{where}: traj_end must be {n} strings, got {raw.dtype} {raw.shape}")
        ends = [str(x) for x in raw]
        bad = sorted({e for e in ends if e not in task.TRAJECTORY_ENDS})
        if bad:
            raise UsageError(f"{where}: traj_end holds {bad}; expected {list(task.TRAJECTORY_ENDS)}")
        windows = [mdp_mod.is_prefix(e) for e in ends]
        if cut is not None and cut != windows:
            raise UsageError(f"{where}: traj_truncated disagrees with traj_end (truncated = ended 'window')")
        cut = windows
    else:
        flags_or_none = cut if cut is not None else [False] * n
        ends = [task.END_WINDOW if c else mdp_mod.end_of(m, t) for c, t in zip(flags_or_none, trajs, strict=True)]
    true_weights = None
    if "true_weights" in z.files:
        try:
            true_weights = task.parse_weights(z["true_weights"].tolist(), what=f"{where}: true_weights")
        except (ValueError, TypeError) as e:
            raise UsageError(str(e)) from None
    return Demonstrations(trajs, [False] * n if cut is None else cut, ends, true_weights)


def has_problem(path: Path) -> bool:
    """Whether an ``.npz`` holds the whole problem (:data:`PROBLEM_KEYS`), not only trajectories;
    False for a file numpy cannot open (the reader then says why)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return all(k in z.files for k in PROBLEM_KEYS)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError):
        return False


def load(path: str | Path) -> tuple[mdp_mod.MDP, list[list[tuple[int, int]]], list[bool]]:
    """Read an exported problem back: the MDP (from the CSR parts, with its weight bounds and
    idle action), the trajectories and which of them are truncated."""
    m, d = load_demonstrations(path)
    return m, d.trajectories, d.truncated


def load_demonstrations(path: str | Path, *, what: str = "") -> tuple[mdp_mod.MDP, Demonstrations]:
    """:func:`load` with how each trajectory ended (``traj_end``, see :class:`Demonstrations`) and
    the file's true weights; one UsageError naming ``what`` and the file when it cannot."""
    import scipy.sparse as sp

    where = f"{what} {path}".strip()
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in PROBLEM_KEYS if k not in z.files]
            if missing:
                raise UsageError(f"{where}: not a whole problem, missing array(s) {', '.join(missing)}")
            S, A, _ = z["phi"].shape
            T = sp.csr_matrix((z["T_data"], z["T_indices"], z["T_indptr"]), shape=(S * A, S))
            bounds = tuple(
                (None if np.isinf(lo) else float(lo), None if np.isinf(hi) else float(hi))
                for lo, hi in zip(z["weight_low"], z["weight_high"], strict=True)
            )
            idle = int(z["idle_action"])
            m = mdp_mod.MDP(
                T=T,
                phi=z["phi"],
                p0=z["p0"],
                gamma=float(z["gamma"]),
                action_names=tuple(str(x) for x in z["action_names"]),
                feature_names=tuple(str(x) for x in z["feature_names"]),
                true_weights=z["true_weights"] if "true_weights" in z.files else None,
                states=z["states"],
                weight_bounds=() if all(b == (None, None) for b in bounds) else bounds,
                idle_action=None if idle < 0 else idle,
            )
            return m, _demonstrations(z, where, m)
    except FileNotFoundError:
        raise UsageError(f"{where}: no such file") from None
    except IsADirectoryError:
        raise UsageError(f"{where}: is a directory") from None
    except (OSError, ValueError, TypeError, zipfile.BadZipFile, EOFError) as e:
        raise UsageError(f"{where}: not a readable problem ({e})") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, type=Path, help="output .npz file")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--trajectories", type=Path, metavar="FILE", help=".npz with traj_states/actions/offsets")
    src.add_argument("--synthetic", type=int, metavar="N", help="N synthetic expert episodes (default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic episodes (default 0)")
    p.add_argument("--max-debris", type=int, default=0, metavar="K", help="cut each trajectory to K sorts (0: all)")
    p.add_argument("--uniform-start", action="store_true", help="uniform p0 instead of the expert's start state")
    p.add_argument(
        "--expert-weights",
        default=None,
        metavar="RR,GG,RG,GR,AP",
        help="the expert's reward weights over " + ",".join(task.FEATURES) + ": the synthetic episodes are "
        "its, and the output's true_weights. Default: with --synthetic DESIGN.md's "
        + task.format_weights(task.TRUE_WEIGHTS)
        + "; with --trajectories the file's own true_weights, else none (the output then has no true_weights, "
        "and 'apprentice irl --from' prints its weights unscored). Write --expert-weights=W when the first "
        "is negative",
    )


def run(args: argparse.Namespace) -> int:
    if args.synthetic is not None and args.synthetic < 1:
        raise UsageError(f"--synthetic {args.synthetic}: need at least 1 episode")
    if args.seed < 0:
        raise UsageError(f"--seed {args.seed}: must be >= 0")
    if args.max_debris < 0:
        raise UsageError(f"--max-debris {args.max_debris}: must be >= 0")
    out: Path = args.out
    if out.is_dir():
        raise UsageError(f"--out {out}: is a directory")
    if not out.parent.exists():
        raise UsageError(f"--out {out}: directory {out.parent} does not exist")
    given_weights: tuple[float, ...] | None = None
    if args.expert_weights is not None:
        try:
            given_weights = task.parse_weights(args.expert_weights, what="--expert-weights")
        except ValueError as e:
            raise UsageError(str(e)) from None
    if args.trajectories is not None:
        refuse_recording(args.trajectories)
        # the MDP does not depend on the weights: built with any, checked, then stamped with what is known
        d = read_demonstrations(args.trajectories, mdp_mod.debris_mdp(start="robot"))  # validates states and actions
        weights, truth_from = (given_weights, "--expert-weights") if given_weights else (d.true_weights, "the file")
        source = str(args.trajectories)
    else:
        weights, truth_from = given_weights or task.TRUE_WEIGHTS, "--expert-weights" if given_weights else "default"
        d = None
        source = ""
    params = dataclasses.replace(task.DEFAULT_PARAMS, true_weights=weights or task.TRUE_WEIGHTS)
    m = mdp_mod.debris_mdp(params, start="uniform" if args.uniform_start else "robot")
    if d is not None:
        trajs, given = d.trajectories, d.ends
    else:
        n = 1 if args.synthetic is None else args.synthetic
        trajs, given = synthetic_demonstrations(m, n, args.seed, params)
        source = f"{n} synthetic (seed {args.seed})"
    trajs, ends = cut_all(m, trajs, args.max_debris, given)
    arrays = problem_arrays(m, trajs, params, ends=ends)
    if weights is None:  # the file knew no truth and none was given: write none rather than a default's
        del arrays["true_weights"]
        unknown = {**dataclasses.asdict(params), "true_weights": None}
        arrays["params_json"] = np.array(json.dumps(unknown, sort_keys=True))
    write(out, arrays)
    steps = sum(len(t) for t in trajs)
    counts = ", ".join(f"{ends.count(e)} {e}" for e in task.TRAJECTORY_ENDS if e in ends)
    truth = (
        f"expert weights {task.format_weights(weights)} (from {truth_from})"
        if weights is not None
        else f"no true weights: {source} carries none and --expert-weights was not given, so the output has no "
        "true_weights ('apprentice irl --from' prints the learned weights unscored)"
    )
    print(
        f"wrote {out}: {m.n_states} states, {m.n_actions} actions, {m.n_features} features, "
        f"{len(trajs)} trajectories ({steps} steps; ended: {counts}) from {source}, {truth}"
    )
    return EXIT_OK


MCAP_MAGIC = b"\x89MCAP"


def refuse_recording(path: Path) -> None:
    """A recording where trajectories are expected is refused by name, with the command that turns it
    into trajectories (numpy's own answer would be 'pickled data')."""
    try:
        with path.open("rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError:
        return  # read_demonstrations names what is wrong with the path
    if head == MCAP_MAGIC:
        raise UsageError(
            f"--trajectories {path}: an MCAP recording, not an .npz of trajectories; make them with "
            f"'apprentice irl --from {path} --save-trajectories T.npz' (the file then carries the recording's "
            "expert weights and how each trajectory ended), then give T.npz"
        )
