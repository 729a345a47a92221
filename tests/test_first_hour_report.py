"""The report quotes the thesis's numbers with where each is, so a reader needs nothing else (issue 21):
every thesis cell of a 12-debris report has its table, figure or section beside it, the report names the
thesis, and nothing in the report or the repository's pages links outside the repository (``../shared``).
The input is a metrics.json of a real run (tests/data), widened to 12 debris."""

from __future__ import annotations

import copy
import json
import subprocess
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT

from services.run.orchestrator import report

DATA = ROOT / "tests" / "data"


@pytest.fixture
def full() -> dict[str, Any]:
    d: dict[str, Any] = json.loads((DATA / "metrics_run_2debris.json").read_text())
    return d


def _tables(text: str) -> list[tuple[list[str], list[list[str]]]]:
    """Each markdown table of ``text``: its header cells and its rows' cells."""
    out: list[tuple[list[str], list[list[str]]]] = []
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if line.startswith("|") and i + 1 < len(lines) and lines[i + 1].startswith("|---"):
            rows = []
            for body in lines[i + 2 :]:
                if not body.startswith("|"):
                    break
                rows.append([c.strip() for c in body.strip("|").split("|")])
            out.append(([c.strip() for c in line.strip("|").split("|")], rows))
    return out


def test_every_thesis_number_says_where_it_is(full: dict[str, Any], tmp_path: Path) -> None:
    m = copy.deepcopy(full)
    m["n_debris"] = 12
    text = report.render(m, tmp_path).read_text()
    cited = 0
    for head, rows in _tables(text):
        if "thesis" not in head or head[0] == "episodes":
            continue
        assert head[-1] == "where in the thesis", head
        t = head.index("thesis")
        for row in rows:
            if row[t] != "—":  # a thesis number: its source beside it
                assert row[-1] != "—" and row[-1], row
                cited += 1
            else:
                assert row[-1] == "—", row  # no source for a number not shown
    assert cited >= 9  # divergence, ILE, > 10 of 12, disasters, team time and ratio, 12 sorted, 2 RTFs, 32 min
    assert "table 4.1" in text and "fig. 4.7: 'correctly sorted more than 10 debris 86% of the times'" in text
    assert "The thesis column is table 4.2, its Mean column (5 trials)." in text
    sources = text.split("## Sources", 1)[1]
    assert "M. Trivedi, *Inverse Learning of Robot Behavior for Ad-Hoc Teamwork*, M.S. thesis" in sources


def test_a_small_run_cites_only_what_it_shows(full: dict[str, Any], tmp_path: Path) -> None:
    text = report.render(full, tmp_path).read_text()  # 2 debris: the count-bound thesis cells are dashes
    assert "86% of the times" not in text and "table 4.1 (mean" not in text and "32 minutes" not in text
    assert "roughly 0.25" in text  # the RTF does not depend on the debris count


def test_nothing_links_outside_the_repository(full: dict[str, Any], tmp_path: Path) -> None:
    text = report.render(full, tmp_path).read_text()
    assert "../shared" not in text and "reference/thesis" not in text
    tracked = subprocess.run(["git", "grep", "-n", "-e", "../shared", "-e", "reference/thesis.txt", "--", "*.md"],
                             cwd=ROOT, capture_output=True, text=True)  # fmt: skip
    assert tracked.stdout == "", tracked.stdout
