"""``apprentice bench repro`` in short (issue 15): a small world, two trials, the abstract sampler.

Two launches of the same trials, the second beside a CPU hog, and the last trial again alone
must give the same metrics (wall times aside) and the same recorded payloads on every key.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, free_port

from services.run import procs

pytestmark = pytest.mark.integration


def test_same_seed_same_run_beside_a_hog_and_alone(tmp_path: Path, namespace: str) -> None:
    argv = [
        sys.executable,
        "-m",
        "services.cli",
        "bench",
        "repro",
        "--json",
        "--trials",
        "2",
        "--n-debris",
        "2",
        "--episodes",
        "100",
        "--hog-limit",
        "120",
        "--no-progress",
        "--hub",
        f"tcp/127.0.0.1:{free_port()}",
        "--namespace",
        namespace,
        "--out",
        str(tmp_path / "repro"),
    ]
    r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    comparisons = {c["name"]: c for c in out["comparisons"]}
    assert set(comparisons) == {"first_vs_second", "alone_vs_first"}
    for c in comparisons.values():
        assert c["identical"], c["first_difference"]
        assert c["first_difference"] is None
        assert c["keys_compared"] >= 12  # clock, world, events, states, cmds, skills, mdp_state, ...
    assert out["identical"] is True
    assert comparisons["alone_vs_first"]["trials"] == [1] and out["second"]["hogs"] == 1
    # the hog ended with the launch it ran beside
    assert out["second"]["hog_pids"] and procs.wait_dead(out["second"]["hog_pids"], timeout=5.0) == []
