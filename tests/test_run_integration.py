"""The whole pipeline as separate processes: `apprentice run` on 2 debris.

Real Zenoh sessions on loopback, real PyBullet, OMPL and MCAP; every service
its own OS process under the launcher, the orchestrator a process of its own.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, free_port
from test_expert_weights import OTHER, OTHER_ARG, assert_recording_never_carries

from protocols.codec import decode, decode_header
from protocols.keys import Keys
from protocols.messages import Skill, Trajectory
from services.bench.sim import command_script
from services.nodes.recorder.core import McapSink
from services.nodes.recorder.reader import iter_messages, metadata

pytestmark = pytest.mark.integration

APPRENTICE = [sys.executable, "-m", "services.cli"]


def run_cli(
    args: list[str], tmp_path: Path, namespace: str, timeout: float = 240.0
) -> subprocess.CompletedProcess[str]:
    hub = f"tcp/127.0.0.1:{free_port()}"
    return subprocess.run(
        [*APPRENTICE, "run", "--hub", hub, "--namespace", namespace, "--no-progress", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_expert_phase_observer_matches_skill_log_and_irl_learns_from_the_recording(
    tmp_path: Path, namespace: str
) -> None:
    out = tmp_path / "run"
    argv = ["--phase", "expert", "--trials", "1", "--n-debris", "2", "--out", str(out), "--json"]
    r = run_cli([*argv, f"--expert-weights={OTHER_ARG}"], tmp_path, namespace)  # another expert, same policy
    assert r.returncode == 0, r.stderr[-3000:]
    metrics = json.loads(r.stdout.strip().splitlines()[-1])
    assert metrics["expert_weights"] == list(OTHER)
    assert metrics["expert"]["sorted_correct"] == [2]
    assert len(metrics["expert"]["sim_time_at_sort_s"][0]) == 2
    assert metrics["expert"]["rtf"][0] > 1.0
    assert "team" not in metrics
    assert (out / "metrics.json").exists() and (out / "report.md").exists()

    # The observer never read the expert's skill key; the recorder did. Compare them.
    keys = Keys(namespace)
    skills: list[str] = []
    inferred: list[str] = []
    end = ""
    for msg in iter_messages(out / "recording.mcap"):
        if msg.key == keys.robot_skill("expert"):
            s = decode(msg.data, Skill)[1]
            if s.status == "succeeded":
                skills.append(s.action)
        elif msg.key == keys.trajectory("expert"):
            t = decode(msg.data, Trajectory)[1]
            if t.complete:
                inferred = [st.action for st in t.steps]
                end = t.end
    assert skills, "the expert's skill log was not recorded"
    inferred = [a for a in inferred if a != "noop"]
    matches = sum(a == b for a, b in zip(inferred, skills, strict=False))
    assert len(inferred) == len(skills), (inferred, skills)
    assert matches / len(skills) >= 0.99, list(zip(inferred, skills, strict=False))
    # the phase ends at the last sort; the final drop is still in both (the clock settles)
    assert skills[-1] == inferred[-1] == "drop"
    assert metrics["observer_match_pct"] == [100.0]
    assert end == "finished"  # every debris sorted: not a window the phase's end closed

    # The physics is a function of the commands alone: the expert's recorded commands, stepped
    # by sim_host.bare in one process without Zenoh, sort the same debris at the same sim times.
    script = tmp_path / "commands.bin"
    assert command_script(out / "recording.mcap", namespace, 2, [0], script) == 1
    rep = subprocess.run(
        [sys.executable, "-m", "sim_host.bare", "--replay", str(script), "--control-dt", "0.2", "--json"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert rep.returncode == 0, rep.stderr
    ep = json.loads(rep.stdout.strip().splitlines()[-1])["episodes"][0]
    assert ep["sorted_order"] == metrics["expert"]["sorted_order"][0]
    assert ep["sim_time_at_sort_s"] == pytest.approx(metrics["expert"]["sim_time_at_sort_s"][0], abs=1e-9)

    # offline IRL from that recording
    irl = subprocess.run(
        [*APPRENTICE, "irl", "--from", str(out / "recording.mcap"), "--namespace", namespace, "--json"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert irl.returncode == 0, irl.stderr
    res = json.loads(irl.stdout)
    assert res["steps"] >= len(skills)
    assert res["truncated_trajectories"] == 0  # the recording's episode ended finished, offline too
    assert len(res["weights"]) == 5
    # two debris (one red, one green) are little to learn from, but the red one is plain:
    # red into the red bin is learned as good, and better than red into the green bin
    assert res["weights"][0] > 0 and res["weights"][0] > res["weights"][2]
    assert res["policy_divergence_pct"] is not None and res["ile"] is not None
    # scored against the expert's weights the recording carries (the recorder's apprentice.run metadata)
    assert res["truth"] == "recording" and res["true_weights"] == list(OTHER)
    meta = metadata(out / "recording.mcap", "apprentice.run")
    assert meta is not None and json.loads(meta["expert_weights"]) == list(OTHER) and meta["seed"] == "0"
    # the same messages without that record: nothing to score against, unless given
    bare = tmp_path / "bare.mcap"
    sink = McapSink(bare, metadata={})
    for msg in iter_messages(out / "recording.mcap"):
        sink.write(msg.key, msg.data, msg.log_time, decode_header(msg.data))
    sink.close()
    for extra, truth in (([], "none"), (["--true-weights", "10,10,-10,-10,-0.5"], "argument")):
        again = subprocess.run(
            [*APPRENTICE, "irl", "--from", str(bare), "--namespace", namespace, "--json", *extra],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert again.returncode == 0, again.stderr
        got = json.loads(again.stdout)
        assert got["truth"] == truth and got["weights"] == pytest.approx(res["weights"])
        assert (got["ile"] is None) == (truth == "none") and (got["policy_divergence_pct"] is None) == (truth == "none")


def test_team_episode_sorts_with_the_unaware_expert(tmp_path: Path, namespace: str) -> None:
    out = tmp_path / "team"
    argv = ["--trials", "1", "--n-debris", "2", "--out", str(out), "--episodes", "200", "--json"]
    r = run_cli([*argv, f"--expert-weights={OTHER_ARG}"], tmp_path, namespace)
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads(r.stdout.strip().splitlines()[-1])
    assert m["expert_weights"] == list(OTHER)
    for section, fields in {
        "expert": ("sorted_correct", "sim_time_s", "sim_time_at_sort_s", "rtf"),
        "irl": ("policy_divergence_pct", "policy_divergence_5_debris_pct", "ile", "ile_per_state", "wall_s"),
        "bayes_adaptive": ("sampler", "episodes", "linf_mean", "linf_active_mean"),
        "team": ("sorted_correct", "sim_time_s", "sim_time_at_sort_s", "collisions", "disasters", "rtf"),
    }.items():
        for f in fields:
            assert f in m[section], f"metrics.json lacks {section}.{f}"
    assert m["trials"] == 1 and m["expert"]["sorted_correct"] == [2]
    # both debris sorted correctly, unless a hard lock ended the team phase
    assert m["team"]["sorted_correct"][0] == 2 or m["team"]["disasters"] == 1
    assert m["bayes_adaptive"]["episodes"][-1] == 200
    assert m["irl"]["policy_divergence_pct"][0] is not None
    # the planner learned blind; the orchestrator scored its answer against the run's weights
    for f in ("policy_divergence_visited_pct", "strict_divergence_pct", "ile", "ile_5_debris", "weights", "n_steps"):
        assert m["irl"][f][0] is not None, f
    # no message of the run (every key was recorded) carried the expert's weights
    assert assert_recording_never_carries(out / "recording.mcap", OTHER) > 1000
    assert (out / "fig_team_histogram.png").stat().st_size > 1000
    # The expert ran unchanged and unaware: nothing of the learner, observer or planner reaches it.
    subs = subprocess.run(
        [
            sys.executable,
            "-m",
            "robots.controller",
            "--robot",
            "expert",
            "--role",
            "expert",
            "--namespace",
            namespace,
            "--print-subscriptions",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert subs.returncode == 0, subs.stderr
    keys = Keys(namespace)
    listed = json.loads(subs.stdout.strip().splitlines()[-1])
    flat = json.dumps(listed)
    assert keys.clock in flat and keys.robot_state("expert") in flat
    for forbidden in (
        f"{namespace}/robots/learner",
        f"{namespace}/observer",
        f"{namespace}/planner",
        f"{namespace}/run",
    ):
        assert forbidden not in flat, f"the expert subscribes to {forbidden}: {listed}"


def test_run_refuses_bad_arguments(tmp_path: Path, namespace: str) -> None:
    for args, what in (
        (["--trials", "0"], "--trials"),
        (["--n-debris", "99"], "--n-debris"),
        (["--episodes", "10"], "--episodes"),
        (["--sampler", "magic"], "--sampler"),
    ):
        r = run_cli(args, tmp_path, namespace, timeout=60)
        assert r.returncode == 2, (args, r.stderr)
        assert what in r.stderr
        assert "Traceback" not in r.stderr


def test_bench_sim_refuses_bad_arguments() -> None:
    for args, what in ((["--seeds", "0"], "--seeds"), (["--replay-seeds", "0"], "--replay-seeds")):
        r = subprocess.run([*APPRENTICE, "bench", "sim", *args], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (args, r.stderr)
        assert what in r.stderr and "Traceback" not in r.stderr
