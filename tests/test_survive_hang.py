"""The fault hook that makes a controller hang while it stays alive (robots/hang.py, issue 25).

The run-level test (a real expert hung mid-trial, found by the lockstep, its trial redone) is in
tests/test_survive_run.py; here: the hook is off without its variable, blocks the brain's tick for
good after SIGUSR1 with it, and ``bench chaos`` names the same variable and signal.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

from conftest import ROOT

from robots import hang
from services.bench import chaos

SCRIPT = textwrap.dedent(
    """
    import logging, os, signal, sys, threading, time
    from robots import hang

    class Brain:
        def tick(self, *args):
            return "cmd"

    brain = Brain()
    print("installed", hang.install(brain, logging.getLogger("t")), flush=True)
    assert brain.tick() == "cmd"
    os.kill(os.getpid(), hang.SIGNAL)
    time.sleep(0.1)  # the handler runs on the main thread
    out = []
    t = threading.Thread(target=lambda: out.append(brain.tick()), daemon=True)
    t.start()
    t.join(0.5)
    print("hung" if t.is_alive() and not out else f"answered {out}", flush=True)
    """
)


def _run(env_value: str | None) -> subprocess.CompletedProcess[str]:
    env = {"PATH": "/usr/bin:/bin"}
    if env_value is not None:
        env[hang.ENV] = env_value
    return subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)


def test_with_its_variable_the_brain_hangs_after_the_signal() -> None:
    r = _run("1")
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["installed", "True", "hung"], r.stdout + r.stderr


def test_without_its_variable_nothing_is_installed() -> None:
    r = _run(None)  # SIGUSR1 keeps its default action: it ends the process
    assert r.stdout.split() == ["installed", "False"], r.stdout + r.stderr
    assert r.returncode == -hang.SIGNAL, (r.returncode, r.stderr)


def test_bench_chaos_names_the_hooks_variable_and_signal() -> None:
    assert (chaos.HANG_ENV, chaos.HANG_SIGNAL) == (hang.ENV, hang.SIGNAL)
    assert chaos.SIGNALS["hang"] == hang.SIGNAL
