"""Every command's --help says what its defaults do (issue 13.6)."""

from __future__ import annotations

import re

import pytest

from services import cli

BOOLEAN_OR_EMPTY_DEFAULT = re.compile(r"\(default: (True|False|None)\)")


@pytest.mark.parametrize("command", sorted(cli.COMMANDS))
def test_help_never_shows_a_default_that_reads_backwards(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    """``--no-record`` used to show '(default: True)', which reads as the opposite of what it does."""
    with pytest.raises(SystemExit) as e:
        cli.main([command, "--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert not BOOLEAN_OR_EMPTY_DEFAULT.search(text), BOOLEAN_OR_EMPTY_DEFAULT.search(text)


def test_run_help_names_the_defaults_that_matter(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        cli.main(["run", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--no-record do not write recording.mcap" in text
    assert "(default: 3)" in text and "default 1/240" in text and "(default: 10.0,10.0,-10.0,-10.0,-0.5)" in text
