"""Edge inputs at the door (issues 21 and 26): every bad option is refused before any service starts,
with exit 2 and one line that names the option and its range; a reader that closes the pipe ends a
command quietly; gymnasium finds the task's ids with nothing imported first."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, free_port

from protocols.task import MAX_DEBRIS, SEED_MAX
from services import cli

APPRENTICE = [sys.executable, "-m", "services.cli"]


def _cli(*args: str, cwd: Path = ROOT, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "APPRENTICE_CONNECT": "tcp/127.0.0.1:1"}  # nothing there
    return subprocess.run([*APPRENTICE, *args], env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout)


def _refused(r: subprocess.CompletedProcess[str], *needles: str) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    errors = [line for line in r.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1, r.stderr
    for n in needles:
        assert n in errors[0], errors[0]
    return errors[0]


RUN_CASES = [
    (["--n-debris", str(MAX_DEBRIS + 1)], ["--n-debris", f"1..{MAX_DEBRIS}"]),  # the sim's own limit, at the door
    (["--n-debris", "0"], ["--n-debris", f"1..{MAX_DEBRIS}"]),
    (["--expert-weights=1e308,10,-10,-10,-0.5"], ["--expert-weights", "red_in_red", "1e+06"]),
    (["--expert-weights=nan,10,-10,-10,-0.5"], ["--expert-weights", "finite"]),
    (["--wall-limit", "nan"], ["--wall-limit", "finite"]),
    (["--wall-limit", "-1"], ["--wall-limit", "> 0", "86400"]),
    (["--wall-limit", "1e308"], ["--wall-limit", "86400"]),
    (["--expert-limit", "0"], ["--expert-limit", "> 0"]),
    (["--team-limit", "inf"], ["--team-limit", "finite"]),
    (["--seed", "-5"], ["--seed", "0.."]),
    (["--seed", "1180591620717411303424"], ["--seed"]),  # beyond 64 bits: argparse's own line
    (["--seed", str(SEED_MAX), "--trials", "2"], ["--seed", f"0..{SEED_MAX - 1}"]),
    (["--trials", "0"], ["--trials", "1..100000"]),
    (["--episodes", "99"], ["--episodes", "100.."]),
    (["--workers", "0"], ["--workers", "1..64"]),
    (["--physics-dt", "0.07"], ["--control-dt/--physics-dt", "whole multiple"]),
    (["--control-dt", "0"], ["--control-dt", "> 0"]),
    (["--idle-end", "5"], ["--idle-end", "observer's idle time"]),
    (["--stacks", "9"], ["--stacks", "1..8"]),
    (["--view", "--view-port", "65535", "--stacks", "2"], ["--view-port", "65536"]),
    (["--out", "/proc/apprentice-run"], ["--out", "/proc"]),
]


@pytest.mark.parametrize("argv, needles", RUN_CASES, ids=[" ".join(a) for a, _ in RUN_CASES])
def test_run_refuses_bad_options_before_anything_starts(
    argv: list[str], needles: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """In this process (the command's own main): a refused run returns before it launches anything."""
    out = tmp_path / "out"
    try:
        rc = cli.main(["run", "--no-progress", *(["--out", str(out)] if "--out" not in argv else []), *argv])
    except SystemExit as e:  # argparse's own refusal (a type's): exit 2 as well
        rc = int(e.code or 0)
    err = capsys.readouterr().err
    _refused(subprocess.CompletedProcess([], rc, "", err), *needles)
    assert not (out / "logs").exists()  # no service was started: the launcher writes logs/ first


def test_a_refused_run_is_refused_in_a_fresh_process_too(tmp_path: Path) -> None:
    t0 = time.monotonic()
    _refused(_cli("run", "--out", str(tmp_path / "o"), "--n-debris", "13"), "--n-debris", f"1..{MAX_DEBRIS}")
    assert not (tmp_path / "o" / "logs").exists()
    assert time.monotonic() - t0 < 60  # generous: a refused run takes an import, not a launch


def test_run_refuses_an_out_it_cannot_write(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    _refused(_cli("run", "--out", str(blocker / "sub")), "--out", str(blocker / "sub"), "not writable")
    _refused(_cli("run", "--out", str(blocker)), "--out", "not a directory")


def test_every_command_refuses_non_finite_numbers() -> None:
    _refused(_cli("record", "-o", "x.mcap", "--split-duration", "inf"), "--split-duration")
    _refused(_cli("replay", "x.mcap", "--rate", "nan"), "--rate")
    _refused(_cli("bench", "wire", "--seconds", "nan"), "--seconds", "finite")
    _refused(_cli("bench", "sim", "--seeds", str(2**70)), "--seeds", "64-bit")


def test_launch_refuses_a_timeout_beyond_a_week(tmp_path: Path) -> None:
    manifest = tmp_path / "m.toml"
    manifest.write_text('[services.toyA]\nmodule = "services.nodes.toy"\nready_timeout = 1e308\n')
    _refused(_cli("launch", str(manifest)), str(manifest), "services.toyA.ready_timeout", "604800")


def test_a_closed_pipe_ends_a_command_quietly() -> None:
    """``apprentice --help | head``: the reader has gone before the command writes (the read end is
    closed at once), so every write meets EPIPE; exit 0 and nothing on stderr."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for argv in (["--help"], ["bench", "--help"], ["run", "--help"]):
        p = subprocess.Popen([*APPRENTICE, *argv], env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        assert p.stdout is not None and p.stderr is not None
        p.stdout.close()
        err = p.stderr.read().decode()
        assert p.wait(timeout=60) == 0, err
        assert err == "", err


def _help(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 0
    return capsys.readouterr().out


def test_help_pages_have_no_raw_rest_and_list_every_bench(capsys: pytest.CaptureFixture[str]) -> None:
    from services.bench.cli import BENCHES

    top = _help(["--help"], capsys)
    assert all(name in top for name in BENCHES), top
    pages = [[c, "--help"] for c in cli.COMMANDS] + [["topic", s, "--help"] for s in ("list", "echo", "hz")]
    pages += [["bench", b, "--help"] for b in BENCHES]
    for argv in pages:
        text = _help(argv, capsys)
        assert text and "``" not in text and ":mod:" not in text and ":class:" not in text, (argv, text)
    assert "--count" not in _help(["topic", "hz", "--help"], capsys)  # hz has no --count


def test_gymnasium_finds_the_ids_with_nothing_imported_first(tmp_path: Path) -> None:
    """In the venv ``make`` built (it writes the .pth), from a directory that is not the checkout."""
    pytest.importorskip("gymnasium")
    code = (
        'import gymnasium as g; e = g.make("apprentice/Debris-v0"); o, _ = e.reset(seed=0); '
        "print(type(e.unwrapped).__name__, o)"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("DebrisEnv "), r.stdout
    assert "apprentice/SimDebris-v0" in subprocess.run(
        [sys.executable, "-c", "import gymnasium as g; print(list(g.registry))"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    ).stdout


def test_a_failed_launch_names_the_service_its_log_and_its_reason(tmp_path: Path) -> None:
    """A run's first failure names the path it concerns: the service's log and the line it ended with."""
    manifest = tmp_path / "m.toml"
    manifest.write_text(
        "[services.crasher]\n"
        'command = ["python3", "-c", "import sys; print(\'crasher: error: --thing must be in 0..12\', '
        'file=sys.stderr); sys.exit(2)"]\n'
        'readiness = "none"\n'
    )
    log_dir = tmp_path / "logs"
    r = _cli("launch", str(manifest), "--log-dir", str(log_dir), "--hub", f"tcp/127.0.0.1:{free_port()}", "-q")
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert (
        f"required service crasher failed: exit code 2 (see {log_dir / 'crasher.log'}: "
        "crasher: error: --thing must be in 0..12)" in r.stderr.strip().splitlines()[-1]
    )
