"""``apprentice bench repro --observer-source camera``: same seed, same run with the camera on.

One trial of a small world, the noisy camera (pixel noise, dropped frames, a tick of latency),
three launches (the second beside a CPU hog): the recorded frames, the observer's per-tick
estimates with their posteriors and its trajectory must be identical, so must every other key.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, free_port

pytestmark = pytest.mark.integration


@pytest.mark.expensive
@pytest.mark.timeout(1600)
def test_same_seed_same_run_with_the_noisy_camera(tmp_path: Path, namespace: str) -> None:
    argv = [sys.executable, "-m", "services.cli", "bench", "repro", "--json", "--trials", "1", "--n-debris", "2"]
    argv += ["--episodes", "100", "--hog-limit", "600", "--no-progress", "--observer-source", "camera"]
    argv += ["--camera-pixel-noise", "5", "--camera-drop", "0.1", "--camera-latency", "1"]
    argv += ["--hub", f"tcp/127.0.0.1:{free_port()}", "--namespace", namespace, "--out", str(tmp_path / "repro")]
    r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=1500)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["observer_source"] == "camera"
    for c in out["comparisons"]:
        assert c["identical"], c["first_difference"]
        assert c["keys_compared"] >= 13  # the camera's frames too
    assert out["identical"] is True


def test_a_bad_camera_option_of_bench_repro_is_one_line_and_exit_2() -> None:
    argv = [sys.executable, "-m", "services.cli", "bench", "repro", "--observer-source", "camera"]
    r = subprocess.run([*argv, "--camera-width", "0"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--camera-width 0" in lines[0] and "Traceback" not in r.stderr, r.stderr
