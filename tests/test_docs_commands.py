"""The documentation's commands work as written (issue 21): every fenced block marked ```` ```sh runnable ````
in README.md and docs/*.md is run, as it stands, and must exit 0.

Each block runs in bash (``-e -o pipefail``: a failing line fails the block) from the root of a fresh
copy of the checkout's tracked files, with the checkout's ``.venv/bin`` first on PATH (``apprentice``
works as written, and so does ``.venv/bin/apprentice``). Whatever a block writes - ``runs/...`` - lands
in that copy, never in the checkout. A block must be quick (a small world, well under a minute); the
timeout is generous for a loaded machine. The marker is the whole contract: a block without it is
shown, never run.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest
from conftest import ROOT

MARKER = re.compile(r"^```sh runnable\s*$")
FENCE = re.compile(r"^```\s*$")
BLOCK_TIMEOUT_S = 600.0


@dataclass(frozen=True)
class Block:
    path: Path
    line: int
    """1-based line of the opening fence."""
    code: str

    @property
    def name(self) -> str:
        return f"{self.path.relative_to(ROOT) if self.path.is_relative_to(ROOT) else self.path.name}:{self.line}"


def blocks(path: Path) -> list[Block]:
    """The runnable blocks of a markdown file, in order; an unclosed block is an error (it would
    swallow the rest of the page)."""
    out: list[Block] = []
    lines = path.read_text().splitlines()
    i = 0
    while i < len(lines):
        if MARKER.match(lines[i]):
            start = i
            i += 1
            body: list[str] = []
            while i < len(lines) and not FENCE.match(lines[i]):
                body.append(lines[i])
                i += 1
            if i == len(lines):
                raise ValueError(f"{path}:{start + 1}: a runnable block that is never closed")
            out.append(Block(path, start + 1, "\n".join(body) + "\n"))
        i += 1
    return out


def pages(root: Path = ROOT) -> list[Path]:
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def copy_of_checkout(dest: Path) -> Path:
    """The tracked files of the checkout (as they are now, edits included) under ``dest``, and
    ``.venv`` linked: a block's outputs go there, and nothing tracked can change."""
    files = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        check=True,
    ).stdout.split(b"\0")
    for name in filter(None, files):
        src = ROOT / os.fsdecode(name)
        if src.is_file():
            target = dest / os.fsdecode(name)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, target)
    (dest / ".venv").symlink_to(ROOT / ".venv")
    return dest


def run_block(block: Block, root: Path) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("APPRENTICE_", "PYTEST_"))}
    env["PATH"] = str(ROOT / ".venv" / "bin") + os.pathsep + env.get("PATH", "")
    return subprocess.run(
        ["bash", "-e", "-o", "pipefail", "-c", block.code],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=BLOCK_TIMEOUT_S,
    )


def check_block(block: Block, root: Path) -> None:
    r = run_block(block, root)
    assert r.returncode == 0, (
        f"{block.name}: exit {r.returncode}\n--- block\n{block.code}--- stdout (end)\n{r.stdout[-2000:]}"
        f"--- stderr (end)\n{r.stderr[-3000:]}"
    )


ALL = [b for page in pages() if page.exists() for b in blocks(page)]


@pytest.fixture(scope="module")
def checkout_copy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not (ROOT / ".venv" / "bin" / "apprentice").exists():
        pytest.skip("no .venv in the checkout: the blocks assume `make` has set it up")
    return copy_of_checkout(tmp_path_factory.mktemp("checkout"))


@pytest.mark.parametrize("block", ALL, ids=[b.name for b in ALL])
def test_a_runnable_block_runs_as_written(block: Block, checkout_copy: Path) -> None:
    check_block(block, checkout_copy)


def test_there_are_runnable_blocks_and_the_first_hour_has_some() -> None:
    assert ALL, "no ```sh runnable block in README.md or docs/*.md"
    assert any(b.path.name == "first-hour.md" for b in ALL)


def test_a_failing_block_fails_the_test(tmp_path: Path) -> None:
    """The harness itself: a block whose first line fails (the last succeeds) is a failure, so is a
    failing pipe; an unmarked block is not run; an unclosed one is refused."""
    page = tmp_path / "page.md"
    page.write_text(
        "text\n\n```sh\nexit 9  # shown, not run\n```\n\n"
        "```sh runnable\necho fine\n```\n\n"
        "```sh runnable\nfalse\necho the last line succeeds\n```\n\n"
        "```sh runnable\napprentice no-such-command | cat\n```\n"
    )
    found = blocks(page)
    assert [b.line for b in found] == [7, 11, 16]
    check_block(found[0], tmp_path)
    for bad in found[1:]:
        with pytest.raises(AssertionError, match=rf"page.md:{bad.line}: exit [12]"):
            check_block(bad, tmp_path)
    unclosed = tmp_path / "unclosed.md"
    unclosed.write_text("```sh runnable\necho never closed\n")
    with pytest.raises(ValueError, match="never closed"):
        blocks(unclosed)


def test_blocks_write_into_the_copy_not_the_checkout(checkout_copy: Path) -> None:
    block = Block(ROOT / "x.md", 1, "mkdir -p runs/docs-test && echo x > runs/docs-test/probe\n")
    check_block(block, checkout_copy)
    assert (checkout_copy / "runs" / "docs-test" / "probe").exists()
    assert not (ROOT / "runs" / "docs-test").exists()
