"""Exports keep their truth (issue 21): a trajectory file carries what it knows, export-mdp says what it
lacks instead of stamping the default expert, and a recording where trajectories belong is refused by name."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from conftest import ROOT

from protocols import task
from services.nodes.planner import offline
from services.nodes.planner.mdp import debris_mdp

OTHER = (8.0, 2.0, -9.6, -9.8, -0.41)


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args], env=env, cwd=ROOT, capture_output=True, text=True, timeout=120
    )


def _trajectories(tmp_path: Path, *, truth: bool) -> Path:
    """Trajectories of the expert of OTHER weights, as `irl --save-trajectories` writes them."""
    mdp_file = tmp_path / "syn.npz"
    w = "--expert-weights=" + task.format_weights(OTHER)
    assert _cli("export-mdp", "--synthetic", "2", w, "--out", str(mdp_file)).returncode == 0
    with np.load(mdp_file) as z:
        episodes = dict(enumerate(offline.export.read_demonstrations(mdp_file, debris_mdp()).trajectories))
        ends = {i: str(e) for i, e in enumerate(z["traj_end"])}
    src = offline.Source(debris_mdp(), episodes, ends, None, "none")
    path = tmp_path / ("with_truth.npz" if truth else "no_truth.npz")
    offline.save_trajectories(path, src, OTHER if truth else None)
    return path


def test_saved_trajectories_carry_their_ends_and_truth(tmp_path: Path) -> None:
    path = _trajectories(tmp_path, truth=True)
    with np.load(path) as z:
        assert tuple(z["true_weights"]) == OTHER
        assert list(z["traj_end"]) and z["traj_truncated"].dtype == np.bool_
    with np.load(_trajectories(tmp_path, truth=False)) as z:
        assert "true_weights" not in z.files


def test_export_mdp_stamps_the_files_truth_not_the_default(tmp_path: Path) -> None:
    out = tmp_path / "mdp.npz"
    r = _cli("export-mdp", "--trajectories", str(_trajectories(tmp_path, truth=True)), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert f"expert weights {task.format_weights(OTHER)} (from the file)" in r.stdout
    with np.load(out) as z:
        assert tuple(z["true_weights"]) == OTHER
    r = _cli("irl", "--from", str(out))
    assert r.returncode == 0 and f"scored against     {task.format_weights(OTHER)} (from the file)" in r.stdout


def test_export_mdp_says_what_the_file_lacks(tmp_path: Path) -> None:
    src = _trajectories(tmp_path, truth=False)
    out = tmp_path / "mdp.npz"
    r = _cli("export-mdp", "--trajectories", str(src), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert f"no true weights: {src} carries none and --expert-weights was not given" in r.stdout
    with np.load(out) as z:
        assert "true_weights" not in z.files
    r = _cli("irl", "--from", str(out))
    assert r.returncode == 0 and "no truth to score against" in r.stdout and "divergence" not in r.stdout
    # given on the command line, it is stamped and named
    w = "--expert-weights=" + task.format_weights(OTHER)
    r = _cli("export-mdp", "--trajectories", str(src), w, "--out", str(out))
    assert r.returncode == 0 and "(from --expert-weights)" in r.stdout


def test_a_recording_given_as_trajectories_is_refused_by_name(tmp_path: Path) -> None:
    rec = tmp_path / "run.mcap"
    rec.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    r = _cli("export-mdp", "--trajectories", str(rec), "--out", str(tmp_path / "x.npz"))
    assert r.returncode == 2 and "Traceback" not in r.stderr and "pickled" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"--trajectories {rec}: an MCAP recording, not an .npz of trajectories" in lines[0]
    assert f"apprentice irl --from {rec} --save-trajectories T.npz" in lines[0]


def test_export_foxglove_says_when_its_input_is_truncated(tmp_path: Path) -> None:
    from test_replay_info import synthetic

    whole = tmp_path / "whole.mcap"
    synthetic(whole, "ns")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size * 2 // 3])
    r = _cli("export", "foxglove", str(cut), "-o", str(tmp_path / "fg.mcap"), "--no-logs", "--json")
    assert r.returncode == 0, r.stderr
    import json

    res = json.loads(r.stdout)
    assert [t["file"] for t in res["truncated"]] == [str(cut)] and res["truncated"][0]["messages"] <= 40
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"apprentice export: note: {cut} is truncated (")
    r = _cli("export", "foxglove", str(whole), "-o", str(tmp_path / "fg2.mcap"), "--no-logs", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["truncated"] == [] and "truncated" not in r.stderr
