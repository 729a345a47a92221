"""report.md is true for every run (issue 21): thresholds and labels follow the debris count, no section or
figure for a phase that did not run, sd only over two trials or more, the learned weights beside the
true ones on one scale. The inputs are metrics.json files of real runs (tests/data: `apprentice run
--trials 1 --n-debris 2`, and the same with --phase expert), widened here to more trials where a test
needs them."""

from __future__ import annotations

import contextlib
import copy
import json
import re
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT

from protocols.task import common_scale
from services.run.orchestrator import report

DATA = ROOT / "tests" / "data"


def _load(name: str) -> dict[str, Any]:
    d: dict[str, Any] = json.loads((DATA / name).read_text())
    return d


def _more_trials(m: dict[str, Any], k: int) -> dict[str, Any]:
    """``m`` with every per-trial list repeated ``k`` times (the second copy's times 10 % slower)."""
    out = copy.deepcopy(m)

    def widen(d: dict[str, Any]) -> None:
        for key, v in d.items():
            if isinstance(v, list) and len(v) == m["trials"]:
                d[key] = [copy.deepcopy(v[0]) for _ in range(k)]
                if key == "sim_time_s":
                    d[key] = [v[0] * (1 + 0.1 * i) for i in range(k)]
            elif isinstance(v, dict) and key in ("expert", "team", "irl"):
                widen(v)

    widen(out)
    out["trials"] = k
    return out


@pytest.fixture
def full() -> dict[str, Any]:
    return _load("metrics_run_2debris.json")


@pytest.fixture
def expert_only() -> dict[str, Any]:
    return _load("metrics_expert_2debris.json")


def _rows(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| measure")]


def test_labels_and_thresholds_follow_the_debris_count(full: dict[str, Any], tmp_path: Path) -> None:
    text = report.render(full, tmp_path).read_text()
    assert full["n_debris"] == 2
    assert "12 debris" not in text.replace("is for 12 debris", "")  # only the note naming the thesis's count
    assert "> 10" not in text.replace("> 10 of 12", "") and "≥ 11" not in text
    assert "| trials with ≥ 1 of 2 sorted correctly (%) | — | 100 |" in text
    assert "| trials with all 2 sorted correctly (%) | — | 100 |" in text
    assert "| policy divergence, 2 debris (%) | — |" in text
    assert "first 5 debris" not in text  # with 2 debris these rows would repeat the whole-trajectory ones
    # every row has a value of ours: no row that is all dashes
    for row in _rows(text):
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert any(c not in ("—", "") for c in cells[1:]), row


def test_a_twelve_debris_run_keeps_the_thesis_column(full: dict[str, Any], tmp_path: Path) -> None:
    m = copy.deepcopy(full)
    m["n_debris"] = 12
    m["team"]["sorted_correct"] = [11]
    text = report.render(m, tmp_path).read_text()
    assert "| trials with ≥ 11 of 12 sorted correctly (%) | 86 (> 10 of 12) | 100 |" in text
    assert "| trials with all 12 sorted correctly (%) | — | 0 |" in text
    assert "| policy divergence, 12 debris (%) | 1.71 |" in text


def test_an_expert_only_run_has_no_section_of_the_phases_that_did_not_run(
    expert_only: dict[str, Any], tmp_path: Path
) -> None:
    (tmp_path / "fig_linf.png").write_bytes(b"stale")  # of an earlier run into the same --out
    text = report.render(expert_only, tmp_path).read_text()
    assert "`?`" not in text and "sampler" not in text
    for gone in ("Table 4.1", "Table 4.2", "Figure 4.7", "team", "IRL figures below"):
        assert gone not in text, gone
    assert not (tmp_path / "fig_linf.png").exists() and not (tmp_path / "fig_team_histogram.png").exists()
    assert (tmp_path / "fig_sim_time_vs_sorted.png").stat().st_size > 1000
    for row in _rows(text):
        assert any(c.strip() not in ("—", "") for c in row.strip("|").split("|")[2:]), row


def test_sd_only_over_two_trials_or_more(full: dict[str, Any], tmp_path: Path) -> None:
    one = report.render(full, tmp_path / "one").read_text()
    assert "±" not in one.split("## Figures 4.4")[1] and "1 trials" not in one
    assert "over 1 trial it sorted all) | — | 66.0 |" in one
    three = report.render(_more_trials(full, 3), tmp_path / "three").read_text()
    assert "mean ± sd over 3 trials it sorted all) | — | 72.6 ± 5.4 |" in three  # 66, 72.6, 79.2


def test_learned_weights_beside_the_true_ones_on_one_scale(full: dict[str, Any], tmp_path: Path) -> None:
    text = report.render(full, tmp_path).read_text()
    learned = common_scale(full["irl"]["weights"][0])
    assert max(abs(x) for x in learned) == 1.0
    row = next(line for line in text.splitlines() if line.startswith("| red_in_green |"))
    assert row == f"| red_in_green | -10.00 | -1.000 | {learned[2]:.3f} | {full['irl']['weights'][0][2]:.1f} |"
    assert common_scale([0.0, 0.0]) == [0.0, 0.0] and common_scale([2.0, -4.0]) == [0.5, -1.0]


def test_figures_have_integer_ticks_and_a_visible_random_line(full: dict[str, Any], tmp_path: Path) -> None:
    import matplotlib.pyplot as plt

    shown: list[Any] = []
    real_save = report._save

    def keep(fig: Any, path: Path) -> Path:
        fig.canvas.draw()
        shown.append((path.name, fig))
        return real_save(fig, path)

    report._save = keep  # type: ignore[assignment]
    try:
        report.render(full, tmp_path)
    finally:
        report._save = real_save  # type: ignore[assignment]
    figs = dict(shown)
    hist = figs["fig_team_histogram.png"].axes[0]
    assert all(float(t).is_integer() for t in hist.get_yticks())  # a count of trials
    sort_ax = figs["fig_sim_time_vs_sorted.png"].axes[0]
    assert all(float(t).is_integer() for t in sort_ax.get_xticks())
    assert "1 trials" not in sort_ax.get_title()
    linf = figs["fig_linf.png"].axes[0]
    lines = {ln.get_label(): ln for ln in linf.get_lines()}
    random = next(v for k, v in lines.items() if k.startswith("ours, random"))
    active = next(v for k, v in lines.items() if k.startswith("ours, active"))
    assert random.get_linewidth() > active.get_linewidth() and active.get_linestyle() == "--"
    assert random.get_zorder() < active.get_zorder()  # random under, wider: both visible where equal
    plt.close("all")


def test_report_and_metrics_files_are_written_whole(full: dict[str, Any], tmp_path: Path) -> None:
    from services.run.files import OutputError, write_atomic

    target = tmp_path / "metrics.json"
    write_atomic(target, "old")
    write_atomic(target, json.dumps(full))
    assert json.loads(target.read_text()) == full
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]  # no temp file left beside it
    with pytest.raises(OutputError, match=re.escape(str(tmp_path / "nodir" / "x.json")) + ": could not write"):
        write_atomic(tmp_path / "nodir" / "x.json", "x")


@pytest.fixture
def full_disk(tmp_path: Path) -> Any:
    """A 64 KiB tmpfs, filled up (needs root and mount; skipped elsewhere, saying why)."""
    import os
    import subprocess

    mnt = tmp_path / "small"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("a full disk is a tmpfs of 64 KiB: mounting it needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        (mnt / "metrics.json").write_text('{"old": 1}')
        with contextlib.suppress(OSError), open(mnt / "filler", "wb", buffering=0) as f:
            while True:
                f.write(b"x" * 4096)
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_a_full_disk_is_one_line_naming_the_path_and_the_old_file_stays(
    full: dict[str, Any], full_disk: Path
) -> None:
    from services.run.files import OutputError, write_atomic

    target = full_disk / "metrics.json"
    with pytest.raises(OutputError) as e:
        write_atomic(target, json.dumps(full, indent=1) * 20)
    assert str(e.value) == f"{target}: could not write: No space left on device (the disk is full)"
    assert json.loads(target.read_text()) == {"old": 1}  # not left at 0 bytes
    assert sorted(p.name for p in full_disk.iterdir()) == ["filler", "metrics.json"]
    with pytest.raises(OutputError, match=re.escape(str(full_disk / "fig_sim_time_vs_sorted.png")) + ": could not"):
        report.render(full, full_disk)  # the first file it could not write, by name
