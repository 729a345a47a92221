"""Guard.accept: a trial whose phase result names a missed lockstep tick is not kept (issue 25).

A participant that hangs in a phase's last ticks is reported in the sim's events of the tick after,
and the phase can be over before any ``Guard.check`` sees them; the finished trial's phase results
have them (``stalled``). ``accept`` fails that service and raises TrialAbandoned, so the trial is
redone (the run-level test: tests/test_survive_run.py, ``last_ticks``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import pytest

from services.run.launcher.runtime import Incident
from services.run.orchestrator.survive import Guard, TrialAbandoned


class FakeLauncher:
    def __init__(self) -> None:
        self.manifest = SimpleNamespace(names=("sim", "expert", "learner", "observer"))
        self.incidents: list[Incident] = []
        self.failed: list[tuple[str, str]] = []

    def fail(self, name: str, why: str) -> None:  # the real one kills it; its exit is the incident
        self.failed.append((name, why))
        self.incidents.append(Incident(name, why, True, time.monotonic()))


@dataclass
class Phase:
    episode: int
    stalled: list[str] = field(default_factory=list)


@dataclass
class Record:
    expert: Phase
    team: Phase | None = None


def test_a_trial_without_missed_ticks_is_kept() -> None:
    la = FakeLauncher()
    rec = Record(Phase(1), Phase(2))
    assert Guard(la).accept(rec) is rec  # type: ignore[arg-type]
    assert la.failed == []


@pytest.mark.parametrize("where", ["expert", "team"])
def test_a_missed_tick_in_a_phase_result_fails_the_service_and_abandons_the_trial(where: str) -> None:
    la = FakeLauncher()
    g = Guard(la)  # type: ignore[arg-type]
    stall = ["expert: no cmd for tick 333"]
    rec = Record(Phase(1, stall if where == "expert" else []), Phase(2, stall if where == "team" else []))
    with pytest.raises(TrialAbandoned) as e:
        g.accept(rec, wait_s=2.0)
    assert e.value.service == "expert" and "stopped answering the lockstep" in e.value.reason
    assert [n for n, _ in la.failed] == ["expert"]


def test_a_stall_the_phase_already_failed_still_abandons_the_trial() -> None:
    """check() saw the stall during the phase and failed the service, but the phase ended before the
    incident: the trial must not be kept all the same."""
    la = FakeLauncher()
    g = Guard(la)  # type: ignore[arg-type]
    stall = ["observer: observer:expert: no estimate for tick 40"]
    g.check(stall, 3)
    assert [n for n, _ in la.failed] == ["observer"]
    g.seen = len(la.incidents)  # as if the incident had been taken already
    late: Any = Record(Phase(3, stall))
    with pytest.raises(TrialAbandoned) as e:
        g.accept(late, wait_s=0.3)
    assert e.value.service == "observer"
    assert len(la.failed) == 1  # not failed twice


def test_an_abandoned_attempts_late_stalls_and_unknown_names_are_ignored() -> None:
    la = FakeLauncher()
    g = Guard(la)  # type: ignore[arg-type]
    g.settle(5)  # episodes up to 5 were an abandoned attempt's
    assert g.accept(Record(Phase(5, ["expert: no cmd for tick 9"]))) is not None  # type: ignore[arg-type]
    assert g.accept(Record(Phase(6, ["camera9: no cmd for tick 9"]))) is not None  # type: ignore[arg-type]
    assert la.failed == []
