"""sim_host.bare --replay: command scripts stepped into the world, and scripts it must refuse."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT

from protocols.codec import encode
from protocols.messages import ResetRequest, RobotCmd, RobotStart
from sim_host.bare import ScriptError, read_script, replay

RESET = ResetRequest(
    seed=3,
    n_debris=4,
    robots=(RobotStart(name="expert", lane=3, row=6, active=True), RobotStart(name="learner", lane=2, row=6)),
)


def write(path: Path, payloads: list[bytes]) -> Path:
    with open(path, "wb") as f:
        for p in payloads:
            f.write(len(p).to_bytes(4, "big") + p)
    return path


def drive(ticks: range, v: float) -> list[bytes]:
    return [encode(RobotCmd(tick=k, name="expert", v=v)) for k in ticks]


def test_replay_steps_each_episode_through_its_last_commanded_tick(tmp_path: Path) -> None:
    # episode 1 drives 10 ticks; episode 2 has commands for ticks 0-1 and 8-9 only (the gap is stepped, held)
    script = write(tmp_path / "s.bin", [encode(RESET), *drive(range(10), 0.3), encode(RESET), *drive(range(2), 0.3)])
    with open(script, "ab") as f:
        for p in drive(range(8, 10), 0.3):
            f.write(len(p).to_bytes(4, "big") + p)
    eps = read_script(script)
    assert [len(e.cmds) for e in eps] == [10, 4]
    fig = replay(script, control_dt=0.2)
    assert [e["ticks"] for e in fig["episodes"]] == [10, 10]  # type: ignore[index]
    assert fig["sim_s"] == pytest.approx(2 * 10 * 0.2)
    assert fig["replay_physics_rtf"] > 0  # type: ignore[operator]


@pytest.mark.parametrize(
    ("records", "needle"),
    [
        ([], "no episode"),
        (["cmd"], "record 1 is a RobotCmd before any ResetRequest"),
        (["reset", "garbage"], "record 2"),
        (["reset", "cut"], "record 2 is cut short"),
        (["reset", "world"], "record 2"),
    ],
)
def test_bad_scripts_get_one_clear_error_and_exit_2(tmp_path: Path, records: list[str], needle: str) -> None:
    from protocols.messages import Clock

    path = tmp_path / "bad.bin"
    with open(path, "wb") as f:
        for r in records:
            if r == "cut":
                p = encode(RobotCmd(tick=0, name="expert"))
                f.write(len(p).to_bytes(4, "big") + p[:-3])
                continue
            p = {
                "reset": encode(RESET),
                "cmd": encode(RobotCmd(tick=0, name="expert")),
                "garbage": b"\xc1\xc1 not msgpack",
                "world": encode(Clock(tick=0, sim_time=0.0, dt=0.2)),  # a message, but not one a script holds
            }[r]
            f.write(len(p).to_bytes(4, "big") + p)
    with pytest.raises(ScriptError, match=needle):
        read_script(path)
    r2 = subprocess.run(
        [sys.executable, "-m", "sim_host.bare", "--replay", str(path), "--json"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r2.returncode == 2
    err = [ln for ln in r2.stderr.splitlines() if "build time" not in ln]
    assert len(err) == 1 and str(path) in err[0] and needle in err[0], r2.stderr
    assert "Traceback" not in r2.stderr


def test_a_command_for_a_robot_the_world_lacks_is_refused(tmp_path: Path) -> None:
    script = write(tmp_path / "s.bin", [encode(RESET), encode(RobotCmd(tick=0, name="ghost"))])
    with pytest.raises(ScriptError, match="episode 1 commands ghost, not one of --robots expert,learner"):
        replay(script)


def test_missing_script_file(tmp_path: Path) -> None:
    with pytest.raises(ScriptError, match=r"nope\.bin"):
        read_script(tmp_path / "nope.bin")
