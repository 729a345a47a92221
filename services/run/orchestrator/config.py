"""What ``apprentice run`` was asked to do (:class:`RunConfig`), per stack, and the reset a trial starts with."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

from protocols import messages as m
from protocols.auth import new_secret
from protocols.session import Settings
from protocols.task import TRUE_WEIGHTS, TaskParams
from protocols.team import DEFAULT as DEFAULT_TEAM
from protocols.team import TeamSpec
from services.nodes.planner.bayes import Tie

EXPERT, LEARNER = "expert", "learner"


def reset_request(
    p: TaskParams,
    seed: int,
    n_debris: int,
    *,
    learner_active: bool,
    team: TeamSpec | None = None,
    first_episode: int = 0,
) -> m.ResetRequest:
    """The sim/reset a trial starts with: every robot at its lane's start row, the learners parked
    unless active (the experts always work). Today's team: the expert, then the learner. ``first_episode``:
    the least episode number the sim may give it (a restarted sim, or a resumed run's, continues the
    run's numbering)."""
    if team is None or team == DEFAULT_TEAM:
        robots: tuple[m.RobotStart, ...] = (
            m.RobotStart(name=EXPERT, lane=p.expert_lane, row=p.start_row, active=True),
            m.RobotStart(name=LEARNER, lane=p.learner_lane, row=p.start_row, active=learner_active),
        )
    else:
        robots = tuple(
            m.RobotStart(name=r.name, lane=r.lane, row=p.start_row, active=r.is_expert or learner_active)
            for r in team.robots
        )
    return m.ResetRequest(seed=seed, n_debris=n_debris, robots=robots, first_episode=first_episode)


@dataclass(frozen=True)
class RunConfig:
    """What ``apprentice run`` was asked to do."""

    out: Path
    trials: int = 3
    seed: int = 0
    phase: Literal["all", "expert"] = "all"
    sampler: Literal["abstract", "physics"] = "abstract"
    n_debris: int = 12
    episodes: int = 1000
    tie: Tie = "action"
    active: bool = False
    workers: int = 2
    record: bool = True
    view: bool = False
    """Run the live Foxglove view (``apprentice run --view``) as a service of the run."""
    view_port: int = 8765
    realtime: bool = False
    """Pace the simulation to the wall clock (``apprentice run --realtime``: the sim's ``--realtime``)."""
    expert_limit_s: float = 1200.0
    team_limit_s: float = 900.0
    wall_limit_s: float = 600.0
    settle_s: float = 1.0
    """Sim seconds the clock runs on after the last sort, so that the skill in hand ends (a drop
    reports success 0.3 s after the release) and the skill log and the observer both see it;
    the phase's sim time is still that of the last sort."""
    table42_seeds: int = 5
    hub: str | None = "tcp/127.0.0.1:7447"
    """Where the run's sessions meet (the launcher listens there); None: no hub, every session
    connects as ``settings`` say (a router, e.g. deploy/secure/run.toml)."""
    settings: Settings = field(default_factory=Settings)
    manifest: Path | None = None
    """The run's launch manifest (None: ``deploy/run.toml``)."""
    hosts: dict[str, str] = field(default_factory=dict)
    """Service -> the host that runs it (its own ``apprentice launch``); the rest run here."""
    remote_stacks: bool = False
    """Farm the trials to the stacks that join under ``<ns>/stacks/`` (:mod:`.remote`), launch none."""
    progress: bool = True
    control_dt: float = 0.2
    physics_dt: float = 1.0 / 240.0
    stacks: int = 1
    observer: bool = True
    recording: str = "recording.mcap"
    logs: str = "logs"
    phase_bars: bool = True
    expert_weights: tuple[float, ...] = TRUE_WEIGHTS
    """The expert's reward weights over protocols.task.FEATURES (only the expert and the evaluation know them);
    in a team, the first expert's, and every expert's unless ``expert_weights_by`` names its own."""
    expert_weights_by: tuple[tuple[str, tuple[float, ...]], ...] = ()
    """A team's experts with weights of their own (``--expert-weights`` once per expert, or ``NAME=W``):
    ``(name, weights)`` pairs; :meth:`weights_of` gives any expert's."""
    orchestrator_secret: str = field(default_factory=new_secret, repr=False, compare=False)
    """Signs this run's sim/control and sim/reset requests (protocols.auth); the sim gets it in its
    environment, never on a command line."""
    idle_end_s: float = 30.0
    """A phase ends ``idle`` when no robot has moved and no debris has changed for this many sim s: the
    sim's ``idle_end`` stop rule, so at a tick the world's state fixes (sim_host/idle.py). Must exceed
    the observer's ``--idle-after`` (20 s), so that the observer ends the expert's trajectory ``idle``
    (a whole demonstration) before the phase's end would close it as a window."""

    observer_source: Literal["state", "camera"] = "state"
    """What the observer sees: the simulator's state keys, or a rendered camera's frames (docs/camera.md)."""
    camera: str = ""
    """With ``observer_source`` camera: the camera's options as JSON (protocols.camera.spec_to_json)."""
    team_spec: TeamSpec = DEFAULT_TEAM
    """The robots of the run, their roles and lanes (``apprentice run --team``; today's expert + learner)."""
    resume: bool = False
    """Continue the run in ``out`` (``apprentice run --resume``): its finished trials are read back, the
    rest run (:mod:`.survive`)."""
    restarts: int | None = None
    """Each service's restart limit (``--restarts``); None: the manifest's (``respawn_max_retries``)."""

    @property
    def team(self) -> bool:
        """The run has a team phase: ``--phase all`` with a learner in the team (a team of experts
        alone has none: its one phase is the experts' working together, the baseline)."""
        return self.phase == "all" and bool(self.team_spec.learners)

    @property
    def is_default_team(self) -> bool:
        return self.team_spec == DEFAULT_TEAM

    def weights_of(self, expert: str) -> tuple[float, ...]:
        """Expert ``expert``'s reward weights (its own, else the run's ``expert_weights``)."""
        return dict(self.expert_weights_by).get(expert, self.expert_weights)

    @property
    def uniform_weights(self) -> bool:
        """Every expert has the run's ``expert_weights`` (today's case: one set for all)."""
        return all(w == self.expert_weights for _, w in self.expert_weights_by)


def stack_config(cfg: RunConfig, k: int) -> RunConfig:
    """Stack ``k`` of a run with ``cfg.stacks`` stacks: its own hub port, namespace, recording, logs."""
    if cfg.stacks == 1:
        return cfg
    hub = None
    if cfg.hub is not None:
        host, _, port = cfg.hub.rpartition(":")
        hub = f"{host}:{int(port) + k}"
    return replace(
        cfg,
        hub=hub,
        settings=replace(cfg.settings, namespace=f"{cfg.settings.namespace}/s{k}"),
        recording=f"recording_s{k}.mcap",
        logs=f"logs/s{k}",
        view_port=cfg.view_port + k,  # each stack's live view on a port of its own
        phase_bars=False,
    )
