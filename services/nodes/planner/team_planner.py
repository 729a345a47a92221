"""The planner of a team (``python -m services.nodes.planner --team ROLES``): IRL per expert, the
pairs' interaction counts, the decomposed best response, published per learner.

Per expert of the team it keeps today's :class:`~services.nodes.planner.__main__.Planner` state
(the observer's trajectories of that expert, its IRL), fed from ``observer/<expert>/trajectory``.
An expert's states are taken lane-locally: no action changes a lane and the single-robot model is
the same in every lane, so a trajectory is learned from on the 216-state model with its lane set
to the model's expert lane (a team's world may have more lanes than three).

Requests (``planner/request``), as today's planner answers them:

* ``irl``: IRL on one expert's latest complete trajectory - ``PlannerRequest.target`` names it
  (default the first expert);
* ``status``: ``trajectories`` lists the episodes for which *every* expert's trajectory is here;
* ``sample``: the team's pair counts (:func:`services.nodes.planner.team_bayes.learn_team`, the
  abstract pair sampler) from the experts' learned weights;
* ``best_response``: :func:`services.nodes.planner.decompose.decomposed_best_response` on the
  learned weights and the counts, each learner's table published as a ``TeamPolicy`` on
  ``planner/policy/<learner>``; the reply's ``iterations`` are the iterated best response's rounds.

The algorithms are pure functions of :mod:`.decompose` and :mod:`.team_bayes`; this module wires them.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import threading
from collections.abc import Callable
from typing import Any

import msgspec
import numpy as np

from protocols import messages as m
from protocols.codec import Header
from protocols.node import Node
from protocols.task import TaskParams
from protocols.team import TeamSpec

from . import decompose, team_bayes
from .best_response import InteractionConfig
from .irl import TrajectoryError

Reply = m.IrlReply | m.PlannerStatus | m.SampleReply | m.BestResponseReply


def lane_local(t: m.Trajectory, lane: int) -> m.Trajectory:
    """``t`` with every state's lane set to ``lane`` (the model's expert lane)."""
    steps = tuple(msgspec.structs.replace(st, state=(lane, *tuple(st.state)[1:])) for st in t.steps)
    return msgspec.structs.replace(t, steps=steps)


class TeamPlanner:
    """Today's planner state per expert, and the team's counts and best response (module docstring)."""

    def __init__(
        self,
        node: Node,
        args: argparse.Namespace,
        team: TeamSpec,
        planner: Callable[[Node, argparse.Namespace], Any],
        why: Callable[[Exception], str],
    ) -> None:
        """``planner`` makes today's planner of one expert (the process module's ``Planner``, handed in so
        that this module does not import the process's), ``why`` a failure's reply detail."""
        self.node = node
        self.why = why
        self.args = args
        self.team = team
        self.params = TaskParams()
        self.experts = {
            team.names[i]: planner(node, argparse.Namespace(**{**vars(args), "target": team.names[i]}))
            for i in team.experts
        }
        k = node.keys
        self.pub_team = {team.names[i]: node.publisher(k.planner_team_policy(team.names[i])) for i in team.learners}
        self.lock = threading.Lock()
        self.work = threading.Lock()
        self.counts: team_bayes.TeamCounts | None = None
        self.problem: decompose.TeamProblem | None = None

    @property
    def subscriptions(self) -> list[str]:
        return [self.node.keys.trajectory(name) for name in self.experts]

    def start(self) -> None:
        k = self.node.keys
        for name in self.experts:
            self.node.subscribe(k.trajectory(name), m.Trajectory, functools.partial(self.on_trajectory, name))
        self.node.queryable(k.planner_request, m.PlannerRequest, self.on_request)

    def on_trajectory(self, name: str, key: str, h: Header, t: m.Trajectory) -> None:
        self.experts[name].on_trajectory(key, h, lane_local(t, self.params.expert_lane))

    # ------------------------------------------------------------ requests

    def on_request(self, _key: str, req: m.PlannerRequest | None) -> Reply:
        assert req is not None
        if req.command == "irl":
            target = req.target or next(iter(self.experts))
            if target not in self.experts:
                return m.IrlReply(ok=False, detail=f"{target!r} is not an expert of team {self.team.text()!r}")
            irl: m.IrlReply = self.experts[target].irl_reply(req.max_debris, req.episode)
            return irl
        if req.command == "status":
            eps = [set(p.state.trajectories) for p in self.experts.values()]
            common = set.intersection(*eps) if eps else set()
            learned = min(p.state.reward_episode for p in self.experts.values())
            return m.PlannerStatus(
                ok=True, trajectories=tuple(sorted(common)), learned_episode=learned, has_counts=self.counts is not None
            )
        try:
            if req.command == "sample":
                return self.sample(req.seed)
            return self.best_response(req.episode)
        except (TrajectoryError, RuntimeError, ValueError) as e:
            cls: Any = m.SampleReply if req.command == "sample" else m.BestResponseReply
            reply: Reply = cls(ok=False, detail=self.why(e))
            return reply

    def _problem(self) -> decompose.TeamProblem:
        weights = {}
        for i in self.team.experts:
            weights[i] = np.asarray(self.experts[self.team.names[i]]._reward().weights, dtype=float)
        cfg = InteractionConfig(pickup_penalty=self.args.pickup_penalty, collision_penalty=self.args.collision_penalty)
        return decompose.problem(self.team, weights, config=cfg, p_collision=self.args.p_collision)

    def sample(self, seed: int) -> m.SampleReply:
        prob = self._problem()
        with self.work:
            counts, res = team_bayes.learn_team(prob, seed=seed, episodes=self.args.episodes)
        with self.lock:
            self.counts, self.problem = counts, prob
        linf = max(res.linf.values()) if res.linf else float("nan")
        return m.SampleReply(
            ok=True,
            episodes=(self.args.episodes,),
            linf=(linf,),
            transitions=int(sum(res.transitions.values())),
            wall_s=float(res.wall_s),
        )

    def best_response(self, episode: int) -> m.BestResponseReply:
        with self.lock:
            counts, prob = self.counts, self.problem
        if counts is None or prob is None:
            raise RuntimeError("no transition counts yet: run 'sample' first")
        with self.work:
            resp = decompose.decomposed_best_response(dataclasses.replace(prob, counts=counts))
        for i in self.team.learners:
            name = self.team.names[i]
            self.pub_team[name].put(
                m.TeamPolicy(
                    learner=name,
                    neighbours=tuple(self.team.names[k] for k in self.team.neighbours(i)),
                    parts=prob.loc.n_parts,
                    actions=resp.table(i).tobytes(),
                    episode=episode,
                    wall_s=resp.per_learner_s,
                    fallbacks=resp.fallbacks(i).tobytes(),
                )
            )
        self.node.log.info(
            "team best response: %d rounds, %.2f s build, %.2f s solve, %d pair solves",
            resp.rounds,
            resp.build_s,
            resp.solve_s,
            resp.pair_solves,
        )
        return m.BestResponseReply(
            ok=True,
            iterations=resp.rounds,
            build_s=float(resp.build_s),
            solve_s=float(resp.solve_s),
            converged=bool(resp.converged),
        )
