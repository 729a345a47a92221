"""``apprentice bench perception [--seeds N] [--n-debris D] [--figure PNG] [--json]``: what a camera
costs the observer, against its state source, on the same seeds.

Per seed:

1. ``apprentice run --phase expert`` with the observer's state source (the default): its action
   accuracy against the expert's own skill log (metrics.json ``observer_match_pct``), its RTF,
   and the recording (every robot's states, the world, the clock, the skill log, the
   trajectory the observer published);
2. the same run with ``--observer-source camera`` (the default camera): the live camera's
   accuracy and RTF - ``camera_rtf_cost_pct`` is ``100 * (1 - RTF camera / RTF state)``, the RTF
   of the whole stack (camera and perception included) measured in the same benchmark;
3. for every camera setting of the grid (``SETTINGS``: the default, then pixel noise, frame drops,
   latency, jitter, lower resolution, and the issue's noisy setting together), the camera renders
   the frames of run 1's recorded states offline (``python -m sim_host.camera --render-from``:
   the frames the live camera would have sent, as a frame is a function of its tick's states and
   its seeded noise), and the observer's camera path (:class:`CameraTracker`) reads them tick by
   tick. Measured: action accuracy against the skill log (the run's own measure), state
   accuracy (the belief's most probable state against the discretised simulator state, every
   tick), and MaxEnt IRL (the planner's ``learn_reward``) on the perceived trajectory: policy
   divergence over all states and over visited states, beside IRL on run 1's state-source
   trajectory.

IRL learns from the perceived trajectory as the observer publishes it: the steps inferred from
states whose smoothed posterior reached ``--min-confidence``; a tick below it contributes nothing
(the assumption: what the camera was unsure of is missing at random, not a different action).
Beside it, every setting also reads the same frames as the most likely sequence of the whole
episode (Viterbi), and ``--experts N`` measures both on N experts of the family of ``apprentice
bench irl --family`` (:func:`measure_family`): the choice between them is made there
(docs/camera.md, "IRL from perceived demonstrations").
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from protocols import codec, task
from protocols import messages as m
from protocols.camera import CameraSpec, spec_to_json
from protocols.service import UsageError
from protocols.task import Discretiser, state_index, state_of
from services.nodes.observer.belief import Belief, most_likely_sequence
from services.nodes.observer.camera_source import LAG_TICKS, CameraTracker
from services.nodes.observer.perception import Scene
from services.nodes.observer.watch import Watcher

from .common import emit

NOISY = {"drop": 0.1, "latency": 1, "pixel_noise": 5.0}
"""The issue's noisy camera (the learner in view too: it is, from above, in a team phase; it is
parked outside the picture in an expert phase)."""
SETTINGS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("default", {}),
    ("pixel_noise_10", {"pixel_noise": 10.0}),
    ("pixel_noise_25", {"pixel_noise": 25.0}),
    ("drop_30pct", {"drop": 0.3}),
    ("latency_3", {"latency": 3}),
    ("jitter_3cm", {"jitter": 0.03}),
    ("low_res_160x120", {"width": 160, "height": 120}),
    ("low_res_120x90", {"width": 120, "height": 90}),
    ("rate_2.5hz", {"rate": 2.5}),
    ("rate_1.67hz", {"rate": 5.0 / 3.0}),
    ("noisy_rate_2.5hz", {**NOISY, "rate": 2.5}),
    ("noisy", NOISY),
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", type=int, default=2, help="runs, seeds SEED.. (default 2)")
    p.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    p.add_argument("--n-debris", type=int, default=4, help="debris per run (default 4)")
    p.add_argument("--min-confidence", type=float, default=0.6, help="the observer's (default 0.6)")
    p.add_argument("--figure", type=Path, help="write the figure of accuracy and divergence against noise here")
    p.add_argument("--keep", type=Path, help="keep the runs' outputs in this folder")
    p.add_argument("--hub", default="tcp/127.0.0.1:7479", help="endpoint the benchmark's runs meet at")
    p.add_argument(
        "--settings",
        default=",".join(n for n, _ in SETTINGS),
        help=f"camera settings of the grid, comma-separated (default all: {', '.join(n for n, _ in SETTINGS)};"
        " default and noisy are always measured)",
    )
    p.add_argument(
        "--experts",
        type=int,
        default=0,
        help="also measure IRL through the camera on this many experts of the family of"
        " 'apprentice bench irl --family' (one run each, seed --seed; default 0)",
    )
    p.add_argument("--family-seed", type=int, default=0, help="the family's seed (default 0)")


def _run(
    seed: int, n_debris: int, out: Path, hub: str, camera: bool, weights: tuple[float, ...] | None = None
) -> dict[str, Any]:
    argv = [sys.executable, "-m", "services.cli", "run", "--phase", "expert", "--trials", "1", "--seed", str(seed)]
    argv += ["--n-debris", str(n_debris), "--out", str(out), "--json", "--no-progress", "--hub", hub]
    argv += ["--namespace", f"benchcam{os.getpid()}"]
    if camera:
        argv += ["--observer-source", "camera"]
    if weights is not None:
        argv += ["--expert-weights=" + ",".join(repr(float(w)) for w in weights)]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=1800)
    if r.returncode != 0:
        raise UsageError(f"apprentice run (seed {seed}, camera {camera}) failed: {r.stderr.strip()[-400:]}")
    metrics: dict[str, Any] = json.loads(r.stdout.strip().splitlines()[-1])
    return metrics


def tick_profile(out: Path) -> dict[str, float]:
    """The sim's own profile of the run's last episode (ms per tick: physics, publish, the wait for
    all, and for each participant), from its log (sim_host prints it as JSON at the episode's end)."""
    log = out / "logs" / "sim.log"
    text = log.read_text(errors="replace") if log.exists() else ""
    lines = [ln for ln in text.splitlines() if "profile of episode" in ln and "{" in ln]
    if not lines:
        return {}
    prof: dict[str, float] = json.loads(lines[-1][lines[-1].index("{") :])
    return prof


def camera_share_pct(prof: dict[str, float]) -> float:
    """The share of a tick the camera and its observer cost, within one run: the sim's wait beyond
    what the controllers alone made it wait, over the whole tick (NaN without a profile)."""
    if not prof:
        return float("nan")
    tick = sum(prof.get(k, 0.0) for k in ("apply", "physics", "publish", "wait"))
    controllers = max((v for k, v in prof.items() if k.startswith("wait:") and ":observer:" not in k), default=0.0)
    extra = max(0.0, prof.get("wait", 0.0) - controllers)
    return 100.0 * extra / tick if tick > 0 else float("nan")


def _recorded(path: Path) -> list[tuple[str, bytes, Any]]:
    from mcap.reader import make_reader

    from services.nodes.recorder.reader import recording_parts

    rows: list[tuple[str, bytes, Any]] = []
    for part in recording_parts(path):
        with open(part, "rb") as f:
            for _, ch, msg in make_reader(f).iter_messages():
                try:
                    decoded: Any = codec.decode(msg.data, None, key=ch.topic)[1]
                except Exception:
                    continue
                rows.append((ch.topic, msg.data, decoded))
    return rows


def match_pct(inferred: list[str], log: list[str]) -> float:
    """The run's measure (orchestrator's ``observer_match``): step-by-step agreement, noops left out."""
    a = [x for x in inferred if x != "noop"]
    b = [x for x in log if x != "noop"]
    if not b:
        return float("nan")
    return 100.0 * sum(x == y for x, y in zip(a, b, strict=False)) / max(len(a), len(b))


def _irl(traj: list[tuple[int, int]], end: str, weights: tuple[float, ...] | None = None) -> tuple[float, float]:
    """Policy divergence (all, visited states) of MaxEnt IRL on one trajectory, against the expert of
    ``weights`` (default the default expert's); NaN when it is empty (a camera that saw no action
    gives IRL nothing to learn from). The learner does not know the weights: they only score."""
    if not traj:
        return float("nan"), float("nan")
    from services.nodes.planner import mdp as mdp_mod
    from services.nodes.planner import pipeline

    w = task.TRUE_WEIGHTS if weights is None else tuple(weights)
    mdp = mdp_mod.debris_mdp(task.DEFAULT_PARAMS)
    rep = pipeline.learn_reward(mdp, [traj], ends=[end], true_weights=w)
    return rep.divergence_pct, rep.divergence_visited_pct


def family_experts(n: int, seed: int) -> list[tuple[float, ...]]:
    """The weights of ``n`` experts of the family of ``apprentice bench irl --family``
    (:func:`services.bench.irl_family.family`: drawn from ``seed``, each sorts in a rollout)."""
    from .irl_family import family

    experts, _ = family(n, seed)
    return [tuple(round(float(x), 3) for x in e.weights) for e in experts]


def measure_family(args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    """Per expert of the family: one state-source expert run (its seed ``--seed``), rendered offline
    with the default and the noisy camera; IRL on the state source's trajectory and on the camera's
    two readings of the same frames (low-confidence steps dropped; the most likely sequence)."""
    rows_out: list[dict[str, Any]] = []
    for i, w in enumerate(family_experts(args.experts, args.family_seed)):
        out = tmp / f"family_{i}"
        _run(args.seed, args.n_debris, out, args.hub, camera=False, weights=w)
        rows = _recorded(out / "recording.mcap")
        log = [
            x.action for _, _, x in rows if isinstance(x, m.Skill) and x.name == "expert" and x.status == "succeeded"
        ]
        t_state = [x for _, _, x in rows if isinstance(x, m.Trajectory) and x.target == "expert"][-1]
        steps = [(state_index(st.state), task.action_index(st.action)) for st in t_state.steps]
        d, vd = _irl(steps, t_state.end or "window", w)
        row: dict[str, Any] = {"weights": list(w), "actions": len([a for a in log if a != "noop"])}
        row["state"] = {"div_pct": d, "visited_div_pct": vd, "end": t_state.end}
        for name in ("default", "noisy"):
            res = perceive_offline(rows, dict(SETTINGS)[name], args.seed, args.min_confidence, tmp)
            for how, key in (("drop", ""), ("map", "map_")):
                d, vd = _irl(res[f"{key}steps"], res[f"{key}end"] or "window", w)
                row[f"{name}_{how}"] = {
                    "action_accuracy_pct": round(match_pct(res[f"{key}actions"], log), 2),
                    "div_pct": d,
                    "visited_div_pct": vd,
                    "end": res[f"{key}end"],
                }
        rows_out.append(row)
    summary: dict[str, Any] = {"experts": rows_out, "family_seed": args.family_seed}
    for col in ("state", "default_drop", "default_map", "noisy_drop", "noisy_map"):
        summary[f"{col}_mean_div_pct"] = round(_mean([r[col]["div_pct"] for r in rows_out]), 3)
        summary[f"{col}_mean_visited_div_pct"] = round(_mean([r[col]["visited_div_pct"] for r in rows_out]), 3)
        if col != "state":
            excess = [r[col]["div_pct"] - r["state"]["div_pct"] for r in rows_out]
            summary[f"{col}_worst_excess_pct"] = round(max(excess), 3) if excess else float("nan")
            summary[f"{col}_mean_action_accuracy_pct"] = round(
                _mean([r[col]["action_accuracy_pct"] for r in rows_out]), 2
            )
    return summary


def render_offline(
    rows: list[tuple[str, bytes, Any]],
    options: dict[str, Any],
    seed: int,
    tmp: Path,
    timing: dict[str, float] | None = None,
) -> dict[int, m.CameraFrame]:
    """The frames the camera ``options`` would have sent for the recorded episode (``sim_host.camera
    --render-from``), by tick."""
    episode = max(x.episode for _, _, x in rows if isinstance(x, m.Clock))
    keep = [
        p
        for _, p, x in rows
        if isinstance(x, m.RobotState | m.World | m.Clock) and getattr(x, "episode", -1) == episode
    ]
    src, dst = tmp / f"states_{seed}.msgpack", tmp / f"frames_{seed}.msgpack"
    src.write_bytes(msgpack.packb(keep))
    spec = CameraSpec(seed=seed, **options)
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "sim_host.camera",
            "--render-from",
            str(src),
            "--out",
            str(dst),
            "--options",
            spec_to_json(spec),
        ],
        capture_output=True,
        text=True,
        timeout=1800,
    )
    if r.returncode != 0:
        raise UsageError(f"offline camera failed: {r.stderr.strip()[-400:]}")
    frames = {}
    for p in msgpack.unpackb(dst.read_bytes()):
        f = codec.decode(p, m.CameraFrame)[1]
        frames[f.tick] = f
    if timing is not None:
        timing.update(json.loads(r.stdout.strip().splitlines()[-1]))
    return frames


def perceive_offline(
    rows: list[tuple[str, bytes, Any]], options: dict[str, Any], seed: int, min_confidence: float, tmp: Path
) -> dict[str, Any]:
    """Render the recorded episode with the camera ``options`` and read it with the observer's camera path.

    Two trajectories of the same frames: the observer's (the fixed-lag smoothed state of each tick,
    steps only from states whose posterior reached ``min_confidence``: low-confidence ticks dropped)
    and the most likely sequence of the whole episode (Viterbi, every tick the robot was seen)."""
    episode = max(x.episode for _, _, x in rows if isinstance(x, m.Clock))
    timing: dict[str, float] = {}
    frames = render_offline(rows, options, seed, tmp, timing)
    states = {
        x.tick: x for _, _, x in rows if isinstance(x, m.RobotState) and x.name == "expert" and x.episode == episode
    }
    worlds = sorted((x for _, _, x in rows if isinstance(x, m.World) and x.episode == episode), key=lambda w: w.tick)
    tr = CameraTracker(Watcher("expert"), Scene(), Belief(), min_confidence=min_confidence, record=True)
    disc = Discretiser()
    truth: dict[int, tuple[int, ...]] = {}
    live_right = 0
    wi = 0
    clocks = sorted(
        {x.tick: x for _, _, x in rows if isinstance(x, m.Clock) and x.episode == episode}.values(),
        key=lambda c: c.tick,
    )
    every = next(iter(frames.values())).every if frames else 1
    perceive_s = 0.0
    for c in clocks:
        frame = frames.get(c.tick) if c.tick % every == 0 else None
        t0 = time.perf_counter()
        tr.tick(episode, c.tick, c.sim_time, frame)
        perceive_s += time.perf_counter() - t0
        s = states.get(c.tick)
        while wi + 1 < len(worlds) and worlds[wi + 1].tick <= c.tick:
            wi += 1
        if s is None or not worlds:
            continue
        w = worlds[wi]
        held = next((d.colour for d in w.debris if d.id == s.held), None) if s.held >= 0 else None
        truth[c.tick] = disc.discretise(s.x, s.y, s.joints, held, not any(d.where == "table" for d in w.debris))
        live_right += tr.belief.estimate()[0] == truth[c.tick]
    recorded = list(tr.recorded)
    ep = tr.finish()
    assert ep is not None
    smoothed = tr.smoothed.get(episode, {})
    seq = most_likely_sequence(tr.belief, np.array([lik for _, lik in recorded]).reshape(-1, task.N_STATES))
    mw = Watcher("expert")
    mw.on_table, mw.world_episode = 0, episode
    mep = mw.episode(episode)
    map_right = 0
    for (pend, _), i in zip(recorded, seq, strict=True):
        st = state_of(int(i))
        map_right += truth.get(pend.tick) == st
        mw.on_discrete(mep, st if pend.seen else None, pend.moving, pend.tick, pend.sim_time)
    mw.finish()
    n = max(1, len(truth))
    return {
        "actions": [st.action_name for st in ep.steps],
        "steps": [(state_index(st.state), st.action) for st in ep.steps],
        "end": ep.end,
        "map_actions": [st.action_name for st in mep.steps],
        "map_steps": [(state_index(st.state), st.action) for st in mep.steps],
        "map_end": mep.end,
        "state_accuracy_pct": 100.0 * sum(state_of(smoothed[t]) == v for t, v in truth.items() if t in smoothed) / n,
        "live_state_accuracy_pct": 100.0 * live_right / n,
        "map_state_accuracy_pct": 100.0 * map_right / n,
        "frames": tr.frames,
        "dropped": tr.dropped,
        "frame_ms": timing.get("frame_ms", float("nan")),
        "perceive_ms": 1000.0 * perceive_s / max(1, tr.frames),
        "camera_ms_per_sim_s": (timing.get("frame_ms", float("nan")) * tr.frames + 1000.0 * perceive_s)
        / max(1e-9, clocks[-1].sim_time - clocks[0].sim_time if len(clocks) > 1 else 1.0),
    }


def _mean(xs: list[float]) -> float:
    ok = [x for x in xs if math.isfinite(x)]
    return statistics.fmean(ok) if ok else float("nan")


def run(args: argparse.Namespace) -> int:
    if args.seeds < 1 or args.n_debris < 1:
        raise UsageError("--seeds and --n-debris must be >= 1")
    if args.experts < 0:
        raise UsageError("--experts must be >= 0")
    known = dict(SETTINGS)
    wanted = {"default", "noisy", *(x.strip() for x in args.settings.split(",") if x.strip())}
    bad = sorted(wanted - set(known))
    if bad:
        raise UsageError(f"--settings: unknown setting(s) {', '.join(bad)} (known: {', '.join(known)})")
    grid = [(n, o) for n, o in SETTINGS if n in wanted]
    tmp_ctx = tempfile.TemporaryDirectory(prefix="benchcam")
    tmp = args.keep or Path(tmp_ctx.name)
    tmp.mkdir(parents=True, exist_ok=True)
    per: dict[str, dict[str, list[float]]] = {name: {} for name, _ in grid}
    state_acc, state_div, state_vdiv, rtf_state, rtf_cam, live_cam = [], [], [], [], [], []
    share: list[float] = []
    loads: list[float] = []
    for seed in range(args.seed, args.seed + args.seeds):
        ms = _run(seed, args.n_debris, tmp / f"state_{seed}", args.hub, camera=False)
        mc = _run(seed, args.n_debris, tmp / f"camera_{seed}", args.hub, camera=True)
        state_acc.append(float(ms["observer_match_pct"][0]))
        live_cam.append(float(mc["observer_match_pct"][0]))
        rtf_state.append(float(ms["expert"]["rtf"][0]))
        rtf_cam.append(float(mc["expert"]["rtf"][0]))
        share.append(camera_share_pct(tick_profile(tmp / f"camera_{seed}")))
        loads.append(os.getloadavg()[0])
        rows = _recorded(tmp / f"state_{seed}" / "recording.mcap")
        log = [
            x.action for _, _, x in rows if isinstance(x, m.Skill) and x.name == "expert" and x.status == "succeeded"
        ]
        trajs = [x for _, _, x in rows if isinstance(x, m.Trajectory) and x.target == "expert"]
        t_state = trajs[-1]
        d, vd = _irl(
            [(state_index(s.state), task.action_index(s.action)) for s in t_state.steps], t_state.end or "window"
        )
        state_div.append(d)
        state_vdiv.append(vd)
        for name, options in grid:
            res = perceive_offline(rows, options, seed, args.min_confidence, tmp)
            d, vd = _irl(res["steps"], res["end"] or "window")
            md, mvd = _irl(res["map_steps"], res["map_end"] or "window")
            for k, v in (
                ("action_accuracy_pct", match_pct(res["actions"], log)),
                ("map_action_accuracy_pct", match_pct(res["map_actions"], log)),
                ("state_accuracy_pct", res["state_accuracy_pct"]),
                ("live_state_accuracy_pct", res["live_state_accuracy_pct"]),
                ("map_state_accuracy_pct", res["map_state_accuracy_pct"]),
                ("div_pct", d),
                ("visited_div_pct", vd),
                ("map_div_pct", md),
                ("map_visited_div_pct", mvd),
                ("frame_ms", res["frame_ms"]),
                ("perceive_ms", res["perceive_ms"]),
                ("camera_ms_per_sim_s", res["camera_ms_per_sim_s"]),
            ):
                per[name].setdefault(k, []).append(v)
    table = {name: {k: round(_mean(v), 2) for k, v in vals.items()} for name, vals in per.items()}
    figures: dict[str, Any] = {
        "seeds": args.seeds,
        "n_debris": args.n_debris,
        "camera": CameraSpec().options(),
        "noisy_setting": NOISY,
        "learner_in_view": False,
        "state_source_action_accuracy_pct": round(_mean(state_acc), 2),
        "state_source_div_pct": round(_mean(state_div), 2),
        "state_source_visited_div_pct": round(_mean(state_vdiv), 2),
        "camera_live_action_accuracy_pct": round(_mean(live_cam), 2),
        "camera_action_accuracy_pct": table["default"]["action_accuracy_pct"],
        "camera_noisy_action_accuracy_pct": table["noisy"]["action_accuracy_pct"],
        "camera_state_accuracy_pct": table["default"]["state_accuracy_pct"],
        "camera_div_pct": table["default"]["div_pct"],
        "camera_noisy_div_pct": table["noisy"]["div_pct"],
        "rtf_state_source": round(_mean(rtf_state), 3),
        "rtf_camera": round(_mean(rtf_cam), 3),
        "camera_rtf_cost_pct": round(100.0 * (1.0 - _mean(rtf_cam) / _mean(rtf_state)), 1),
        "camera_share_of_tick_pct": round(_mean(share), 1),
        "load_average": round(_mean(loads), 1),
        "settings": table,
        "lag_ticks": LAG_TICKS,
    }
    if args.experts > 0:
        fam = measure_family(args, tmp)
        figures["family"] = fam
        figures["default_expert_camera_div_pct"] = figures["camera_div_pct"]
        figures["default_expert_camera_noisy_div_pct"] = figures["camera_noisy_div_pct"]
        figures["default_expert_state_source_div_pct"] = figures["state_source_div_pct"]
        figures["div_over"] = f"{args.experts} experts of the family (seed {args.family_seed})"
        figures["camera_div_pct"] = fam["default_drop_mean_div_pct"]
        figures["camera_noisy_div_pct"] = fam["noisy_drop_mean_div_pct"]
        figures["state_source_div_pct"] = fam["state_mean_div_pct"]
    else:
        figures["div_over"] = "the default expert"
    if args.figure is not None:
        _figure(table, figures, args.figure)
        figures["figure"] = str(args.figure)
    emit(figures, as_json=args.json, title="perception: the camera against the state source, same seeds")
    tmp_ctx.cleanup()
    return 0


def _figure(table: dict[str, dict[str, float]], figures: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(table)
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.4), dpi=110)
    x = range(len(names))
    axes[0].bar(x, [table[n]["action_accuracy_pct"] for n in names], color="#3060c0", label="actions")
    axes[0].plot(x, [table[n]["state_accuracy_pct"] for n in names], "o", color="#c05030", label="states (every tick)")
    axes[0].axhline(figures["state_source_action_accuracy_pct"], color="k", ls="--", lw=0.8, label="state source")
    axes[0].set_ylabel("accuracy vs the skill log / the sim's state (%)")
    axes[0].set_ylim(0, 105)
    axes[1].bar(x, [table[n]["div_pct"] for n in names], color="#3060c0", label="all states")
    axes[1].plot(x, [table[n]["visited_div_pct"] for n in names], "o", color="#c05030", label="visited states")
    axes[1].axhline(figures["state_source_div_pct"], color="k", ls="--", lw=0.8, label="state source (all)")
    axes[1].set_ylabel("IRL policy divergence (%)")
    for ax in axes[:2]:
        ax.set_xticks(list(x), names, rotation=35, ha="right", fontsize=8)
        ax.legend(fontsize=8)
    ax = axes[2]  # the accuracy-against-cost curve: the default is chosen from it
    for n in names:
        cost, acc = table[n].get("camera_ms_per_sim_s", float("nan")), table[n]["action_accuracy_pct"]
        ax.plot([cost], [acc], "o", color="#c05030" if n == "default" else "#3060c0")
        ax.annotate(n, (cost, acc), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel("camera + perception, CPU ms per sim second (offline, this machine)")
    ax.set_ylabel("actions vs the skill log (%)")
    ax.set_ylim(0, 105)
    ax.grid(True, alpha=0.3)
    fig.suptitle(
        f"camera against noise ({figures['seeds']} seed(s), {figures['n_debris']} debris; "
        f"RTF cost {figures['camera_rtf_cost_pct']:g} %)",
        fontsize=10,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
