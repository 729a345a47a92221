"""``apprentice env check [--json]``: the environments against their libraries' API checkers.

* ``gymnasium_check_env``: :func:`gymnasium.utils.env_checker.check_env` on
  :class:`services.envs.debris.DebrisEnv` (made through its registration, so the render modes are
  checked too);
* ``parallel_api_test``: :func:`pettingzoo.test.parallel_api_test` on
  :class:`services.envs.team.TeamEnv`, with ``expert="agent"`` and ``expert="policy"``;
* ``tabular_steps_per_s``: DebrisEnv steps per second over ``--seconds`` of uniformly random
  actions, resets included;
* ``sim_env_check``: :func:`gymnasium.utils.env_checker.check_env` on
  :class:`services.envs.sim_env.SimDebrisEnv` with the expert and alone (2 debris; each also as
  ``sim_env_check_expert`` / ``sim_env_check_alone``), against the real processes it launches
  (render checks skipped: each would launch another stack); then, with the expert,
  ``sim_env_steps_per_s`` and ``sim_env_rtf`` (simulated s per wall s while stepping) over
  ``--sim-steps`` uniformly random actions, reset at every episode's end, and ``sim_env_start_s``
  (launch until ready) and ``sim_env_check_s``. ``--no-sim`` skips it (``sim_env_check`` null,
  printed 'skipped',
  ``sim_env_note`` says so; ``ok`` then does not depend on it).

A check passes when it raises nothing and warns nothing (the checkers report most departures from
the API as warnings; they are listed under ``warnings``). Exit 0 when every check passes, 1 otherwise.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib.util
import io
import json
import sys
import time
import warnings
from collections.abc import Callable
from importlib import metadata
from typing import TYPE_CHECKING, Any

import numpy as np

from protocols.service import EXIT_FAILED, EXIT_OK, UsageError

if TYPE_CHECKING:
    from .team import ExpertMode

SIM_ENV_NOTE = "skipped (--no-sim)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("what", choices=["check"], help="check: the API checkers and a speed test")
    p.add_argument("--json", action="store_true", help="print one JSON object (figures, machine, versions)")
    p.add_argument("--seconds", type=float, default=1.0, help="duration of the speed test (default 1 s)")
    p.add_argument(
        "--no-sim",
        action="store_true",
        help="skip sim_env_check, which launches sim_host, the controllers and the observer (5-15 s on 2 cores); "
        "default: run it",
    )
    p.add_argument(
        "--sim-steps",
        type=int,
        default=30,
        help="random actions of the sim env's speed test, after its check (default 30)",
    )


def _run_check(fn: Callable[[], None]) -> tuple[bool, str | None, list[str]]:
    """``(passed, error, warnings)`` of one checker: its stdout swallowed, its warnings recorded."""
    err: str | None = None
    with warnings.catch_warnings(record=True) as caught, contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("always")
        try:
            fn()
        except Exception as e:
            err = f"{type(e).__name__}: {e}"
    msgs = [str(w.message) for w in caught]
    return err is None and not msgs, err, msgs


def gymnasium_check() -> None:
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    from .debris import ENV_ID

    env = gym.make(ENV_ID, disable_env_checker=True).unwrapped
    try:
        check_env(env)
    finally:
        env.close()


def parallel_check(expert: ExpertMode) -> None:
    from pettingzoo.test import parallel_api_test

    from .team import TeamEnv

    env = TeamEnv(expert=expert)
    try:
        parallel_api_test(env, num_cycles=1000)
    finally:
        env.close()


def sim_check(steps: int = 30, *, expert: bool = True, n_debris: int = 2, seed: int = 0) -> dict[str, float]:
    """check_env on a SimDebrisEnv (with the expert or alone), then ``steps`` uniformly random
    actions (module docstring); raises what check_env raises. Its figures: start_s, check_s,
    steps_per_s, rtf, steps, episodes."""
    from gymnasium.utils.env_checker import check_env

    from .sim_env import SimDebrisEnv

    t0 = time.perf_counter()
    env = SimDebrisEnv(expert=expert, n_debris=n_debris)
    try:
        t1 = time.perf_counter()
        check_env(env, skip_render_check=True)
        t2 = time.perf_counter()
        rng = np.random.default_rng(seed)
        actions = rng.integers(0, 8, steps).tolist()
        episodes, sim_s, wall = 0, 0.0, 0.0
        _, info = env.reset(seed=seed) if actions else (0, {})
        for a in actions:
            t = time.perf_counter()
            _, _, terminated, truncated, nxt = env.step(a)
            wall += time.perf_counter() - t
            sim_s += nxt["sim_time"] - info["sim_time"]
            info = nxt
            if terminated or truncated:
                episodes += 1
                _, info = env.reset()
    finally:
        env.close()
    return {
        "start_s": t1 - t0,
        "check_s": t2 - t1,
        "steps_per_s": steps / wall if wall > 0 else 0.0,
        "rtf": sim_s / wall if wall > 0 else 0.0,
        "steps": float(steps),
        "episodes": float(episodes),
    }


def _sim_into(figures: dict[str, float], steps: int, expert: bool) -> None:
    """:func:`sim_check`, its speed figures into ``figures`` when it measured any."""
    got = sim_check(steps, expert=expert)
    if steps:
        figures.update(got)


def speed(seconds: float = 1.0, *, seed: int = 0, chunk: int = 20_000) -> dict[str, float]:
    """DebrisEnv under uniformly random actions for about ``seconds``: steps/s (resets included;
    the actions are drawn beforehand, outside the timing), steps and episodes."""
    from .debris import DebrisEnv

    env = DebrisEnv()
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    step, reset = env.step, env.reset
    steps = episodes = 0
    elapsed = 0.0
    while elapsed < seconds:
        actions = rng.integers(0, 8, chunk).tolist()
        t0 = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = step(a)
            if terminated or truncated:
                reset()
                episodes += 1
        elapsed += time.perf_counter() - t0
        steps += chunk
    return {"steps_per_s": steps / elapsed, "steps": float(steps), "episodes": float(episodes), "seconds": elapsed}


def check(seconds: float = 1.0, *, sim: bool = True, sim_steps: int = 30) -> dict[str, Any]:
    """Every figure of ``apprentice env check`` (module docstring); ``sim=False`` skips the sim env."""
    gym_ok, gym_err, gym_warn = _run_check(gymnasium_check)
    par: dict[str, tuple[bool, str | None, list[str]]] = {}
    modes: tuple[ExpertMode, ...] = ("agent", "policy")
    for mode in modes:
        par[mode] = _run_check(functools.partial(parallel_check, mode))
    sp = speed(seconds)
    errors = {"gymnasium_check_env": gym_err} if gym_err else {}
    errors.update({f"parallel_api_test[expert={m}]": r[1] for m, r in par.items() if r[1]})
    warned = {"gymnasium_check_env": gym_warn} if gym_warn else {}
    warned.update({f"parallel_api_test[expert={m}]": r[2] for m, r in par.items() if r[2]})
    par_ok = all(r[0] for r in par.values())
    sim_figures: dict[str, Any] = {"sim_env_check": None, "sim_env_note": SIM_ENV_NOTE}  # null: not run
    if sim:
        got: dict[str, float] = {}
        sim_figures = {"sim_env_note": "check_env against the launched stack, with the expert and alone, 2 debris"}
        for sim_mode, steps in (("expert", sim_steps), ("alone", 0)):
            sim_ok, sim_err, sim_warn = _run_check(functools.partial(_sim_into, got, steps, sim_mode == "expert"))
            sim_figures[f"sim_env_check_{sim_mode}"] = sim_ok
            if sim_err:
                errors[f"sim_env_check[{sim_mode}]"] = sim_err
            if sim_warn:
                warned[f"sim_env_check[{sim_mode}]"] = sim_warn
        sim_figures["sim_env_check"] = sim_figures["sim_env_check_expert"] and sim_figures["sim_env_check_alone"]
        sim_figures.update({f"sim_env_{k}": round(v, 3) for k, v in got.items()})
    return {
        "gymnasium_check_env": gym_ok,
        "parallel_api_test": par_ok,
        "parallel_api_test_agent": par["agent"][0],
        "parallel_api_test_policy": par["policy"][0],
        "tabular_steps_per_s": round(sp["steps_per_s"], 1),
        "tabular_steps": int(sp["steps"]),
        "tabular_episodes": int(sp["episodes"]),
        **sim_figures,
        "ok": gym_ok and par_ok and (sim_figures["sim_env_check"] or not sim),
        "errors": errors,
        "warnings": warned,
    }


def _versions() -> dict[str, str]:
    from services.bench.common import versions

    out = versions()
    for p in ("gymnasium", "pettingzoo"):
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = "not installed"
    return out


def run(args: argparse.Namespace) -> int:
    missing = [m for m in ("gymnasium", "pettingzoo") if importlib.util.find_spec(m) is None]
    if missing:
        print(
            f"apprentice env check: failed: {', '.join(missing)} not installed "
            "(make installs them; in the checkout: pip install -e '.[env]')",
            file=sys.stderr,
        )
        return EXIT_FAILED
    if not args.seconds > 0:
        raise UsageError(f"--seconds {args.seconds}: must be > 0")
    if not args.sim_steps >= 1:
        raise UsageError(f"--sim-steps {args.sim_steps}: must be >= 1")
    figures = check(args.seconds, sim=not args.no_sim, sim_steps=args.sim_steps)
    if args.json:
        from services.bench.common import machine
        from services.tools.jsonout import finite

        out = finite({**figures, "machine": machine(), "versions": _versions()})
        print(json.dumps(out, sort_keys=True, allow_nan=False))
    else:
        print("apprentice env check")
        shown = {k: v for k, v in figures.items() if k not in ("errors", "warnings")}
        width = max(len(k) for k in shown)
        for k, v in shown.items():
            print(f"  {k:<{width}}  {'skipped' if v is None else v}")  # a check not run is not a failed one
        for name, msg in figures["errors"].items():
            print(f"  error   {name}: {msg}")
        for name, msgs in figures["warnings"].items():
            for m in msgs:
                print(f"  warning {name}: {m}")
    return EXIT_OK if figures["ok"] else EXIT_FAILED
