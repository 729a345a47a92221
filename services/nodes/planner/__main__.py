"""The learner's planner process: IRL, Bayes-adaptive sampling, best response.

``python -m services.nodes.planner [--target expert] [--sampler abstract|physics] [--episodes N] ...``

* Subscribes to the observer's trajectory of ``--target`` (and to nothing
  else: :func:`subscription_keys`). When a trajectory arrives complete, it
  runs MaxEnt IRL and publishes a ``RewardEstimate`` on ``<ns>/planner/reward``.
  The planner never knows the expert's weights (its MDP has none), so it cannot
  score what it learned: the estimate's ILE and divergence fields stay NaN; the
  orchestrator scores after the phase, against the run's weights.
* Takes trajectories only from the observer's session (the one whose NodeInfo answers on
  ``nodes/observer``, protocols.sources); others are refused and counted.
* Serves ``<ns>/planner/request`` (``PlannerRequest``): ``irl`` (on the trajectory of the
  request's ``episode``, or the latest complete one for 0; ``max_debris`` cuts it) replies an ``IrlReply`` (learned
  weights, greedy policy, the visited states, the optimiser's figures);
  ``sample`` (Bayes-adaptive counts with the expert on its IRL-derived policy;
  publishes ``TransitionCounts`` on ``<ns>/planner/counts``), ``best_response``
  (publishes ``BestResponse`` on ``<ns>/planner/policy``) and ``status`` reply each with a
  message type of its own (``SampleReply``, ``BestResponseReply``, ``PlannerStatus``); a
  command that fails answers its own type with ``ok`` false and ``detail`` saying why.

The algorithms are the pure functions of :mod:`services.nodes.planner.pipeline`;
this module only wires them to Zenoh.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocols import messages as m
from protocols.codec import Header
from protocols.keys import Keys
from protocols.node import Node
from protocols.service import EXIT_OK, EXIT_USAGE, run_service, service_parser
from protocols.sources import Sources
from protocols.task import FEATURES, N_FEATURES, TaskParams, action_index, state_index
from protocols.team import TeamError, parse_team

from . import bayes, measures, pipeline, posterior
from .best_response import InteractionConfig
from .irl import TrajectoryError
from .mdp import MDP, cut_to_debris, debris_mdp
from .pipeline import default_tie
from .team_planner import TeamPlanner

PlannerReply = m.IrlReply | m.PlannerStatus | m.SampleReply | m.BestResponseReply


def why(e: Exception) -> str:
    """A failure as a reply's ``detail``: the exception's type and text, within the field's bound."""
    text = f"{type(e).__name__}: {e}"
    return text if len(text) <= 4096 else text[:4093] + "..."


def subscription_keys(keys: Keys, target: str) -> list[str]:
    """Every key the planner subscribes to: the observer's trajectory of ``target``, nothing else."""
    return [keys.trajectory(target)]


@dataclass
class PlannerState:
    """What the planner has learned so far (guarded by ``lock``)."""

    trajectories: dict[int, list[tuple[int, int]]] = field(default_factory=dict)
    ends: dict[int, str] = field(default_factory=dict)
    """How each trajectory ended, as the observer said ('' from an observer that did not say)."""
    latest_episode: int = -1
    reward: pipeline.RewardReport | None = None
    reward_episode: int = -1
    sampling: bayes.SamplingResult | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)


class Planner:
    """Wires :mod:`services.nodes.planner.pipeline` to the planner's keys."""

    def __init__(self, node: Node, args: argparse.Namespace) -> None:
        self.node = node
        self.args = args
        self.params = TaskParams()
        # the designer's model without any true weights: the expert's reward is what it learns
        self.mdp: MDP = dataclasses.replace(debris_mdp(self.params, lane=self.params.expert_lane), true_weights=None)
        self.state = PlannerState()
        self.work = threading.Lock()  # one planning step at a time
        k = node.keys
        self.pub_reward = node.publisher(k.planner_reward)
        self.pub_counts = node.publisher(k.planner_counts)
        self.pub_policy = node.publisher(k.planner_policy)
        self._sampler: bayes.Sampler | None = None
        self.sources = Sources(node, {"observer": ("observer",)}, sync=True)

    @property
    def subscriptions(self) -> list[str]:
        return subscription_keys(self.node.keys, self.args.target)

    def start(self) -> None:
        k = self.node.keys
        (key,) = self.subscriptions
        self.node.subscribe(key, m.Trajectory, self.on_trajectory)
        self.node.queryable(k.planner_request, m.PlannerRequest, self.on_request)
        # the IRL committee depends on the MDP only: build it now, not in the first trial's IRL
        threading.Thread(target=posterior.committee_for, args=(self.mdp,), name="committee", daemon=True).start()

    # ------------------------------------------------------------ inputs

    def on_trajectory(self, key: str, h: Header, t: m.Trajectory) -> None:
        if not t.complete or not self.sources.accept("observer", key, h.src):
            return
        try:
            steps = [(state_index(st.state), action_index(st.action)) for st in t.steps]
        except ValueError as e:
            self.node.log.warning("trajectory of episode %d refused: %s", t.episode, e)
            return
        with self.state.lock:
            self.state.trajectories[t.episode] = steps
            self.state.ends[t.episode] = t.end
            self.state.latest_episode = max(self.state.latest_episode, t.episode)
        if self.args.auto:
            threading.Thread(target=self._auto_irl, args=(t.episode,), daemon=True).start()

    def _auto_irl(self, episode: int) -> None:
        try:
            self.irl(episode, 0)
        except TrajectoryError as e:
            self.node.log.warning("IRL on episode %d failed: %s", episode, e)

    def on_request(self, _key: str, req: m.PlannerRequest | None) -> PlannerReply:
        """Each command answers with its own reply type; a failure is that type with ``ok`` false."""
        assert req is not None
        if req.command == "irl":
            return self.irl_reply(req.max_debris, req.episode)
        if req.command == "status":
            with self.state.lock:
                return m.PlannerStatus(
                    ok=True,
                    trajectories=tuple(sorted(self.state.trajectories)),
                    learned_episode=self.state.reward_episode,
                    has_counts=self.state.sampling is not None,
                )
        if req.command == "sample":
            try:
                res = self.sample(req.seed)
            except (TrajectoryError, RuntimeError, ValueError) as e:
                return m.SampleReply(ok=False, detail=why(e))
            return m.SampleReply(
                ok=True,
                episodes=tuple(int(e) for e in res.episodes),
                linf=tuple(float(x) for x in res.linf),
                transitions=int(res.transitions),
                wall_s=float(res.wall_s),
            )
        try:
            br = self.best_response(req.episode)
        except (TrajectoryError, RuntimeError, ValueError) as e:
            return m.BestResponseReply(ok=False, detail=why(e))
        return m.BestResponseReply(
            ok=True,
            iterations=int(br.iterations),
            build_s=float(br.build_s),
            solve_s=float(br.solve_s),
            converged=bool(br.converged),
        )

    def irl_reply(self, max_debris: int, episode: int = 0) -> m.IrlReply:
        """IRL on ``episode``'s complete trajectory (0: the latest), as the ``irl`` request's reply (unscored)."""
        with self.state.lock:
            ep = episode or self.state.latest_episode
            have = ep in self.state.trajectories
        if ep < 0:
            return m.IrlReply(ok=False, detail="no complete trajectory yet", max_debris=max_debris)
        if not have:
            return m.IrlReply(
                ok=False, detail=f"no complete trajectory of episode {ep}", episode=ep, max_debris=max_debris
            )
        try:
            rep, visited = self.irl(ep, max_debris)
        except (TrajectoryError, RuntimeError, ValueError) as e:
            return m.IrlReply(ok=False, detail=why(e), episode=ep, max_debris=max_debris)
        return m.IrlReply(
            ok=True,
            episode=ep,
            max_debris=max_debris,
            weights=tuple(float(w) for w in rep.weights),
            features=FEATURES[:N_FEATURES],
            policy=bytes(rep.policy.astype(np.uint8)),
            visited=tuple(int(s) for s in visited),
            iterations=rep.iterations,
            converged=bool(rep.converged),
            wall_s=rep.wall_s,
            n_steps=rep.n_steps,
            n_truncated=rep.n_truncated,
        )

    # ------------------------------------------------------------ steps

    def irl(self, episode: int, max_debris: int) -> tuple[pipeline.RewardReport, np.ndarray]:
        """The learned reward of ``episode``'s trajectory (cut to ``max_debris`` sorts if > 0) and
        the sorted states of the trajectory it learned from; kept (and published) when not cut."""
        with self.state.lock:
            traj = self.state.trajectories.get(episode)
            end = self.state.ends.get(episode, "")
        if traj is None:
            raise RuntimeError(f"no complete trajectory for episode {episode}")
        with self.work:
            rep = pipeline.learn_reward(
                self.mdp,
                [traj],
                ends=[end] if end else None,  # None: guessed, for an observer that did not say
                max_debris=max_debris,
            )
        visited = measures.visited_states([cut_to_debris(self.mdp, traj, max_debris)])
        if max_debris == 0:
            with self.state.lock:
                self.state.reward = rep
                self.state.reward_episode = episode
            self.pub_reward.put(
                m.RewardEstimate(  # ILE and divergence stay NaN: the planner has nothing to score against
                    weights=tuple(float(w) for w in rep.weights),
                    features=FEATURES[:N_FEATURES],
                    iterations=rep.iterations,
                    n_steps=rep.n_steps,
                    wall_s=rep.wall_s,
                    policy=bytes(rep.policy.astype(np.uint8)),
                    episode=episode,
                )
            )
            self.node.log.info(
                "IRL on episode %d: weights %s from %d steps (%d iterations, %.3f s)",
                episode,
                np.round(rep.weights, 3).tolist(),
                rep.n_steps,
                rep.iterations,
                rep.wall_s,
            )
        return rep, visited

    def _reward(self) -> pipeline.RewardReport:
        with self.state.lock:
            rep = self.state.reward
        if rep is None:
            raise RuntimeError("no reward estimate yet: run 'irl' first")
        return rep

    def sampler(self) -> bayes.Sampler:
        if self._sampler is None:
            if self.args.sampler == "physics":
                from .sandbox_client import PhysicsSampler

                self._sampler = PhysicsSampler(self.node, wait_workers=self.args.worker_timeout)
            else:
                self._sampler = bayes.AbstractSampler(self.params, p_collision=self.args.p_collision)
        return self._sampler

    def true_collision(self) -> np.ndarray | float:
        s = self.sampler()
        if isinstance(s, bayes.AbstractSampler):
            return s.true_collision(bayes.InteractionSpace(self.params))
        return float("nan")  # the physics model's truth is estimated by the benchmark, not per trial

    def sample(self, seed: int) -> bayes.SamplingResult:
        rep = self._reward()
        with self.work:
            res = pipeline.learn_interactions(
                self.sampler(),
                rep.policy,
                seed=seed,
                true_collision=self.true_collision(),
                params=self.params,
                config=bayes.SamplingConfig(
                    episodes=self.args.episodes,
                    depth=self.args.depth,
                    tie=self.args.tie,
                    active=self.args.active,
                    batch=8 if self.args.sampler == "physics" else 1,
                ),
            )
        with self.state.lock:
            self.state.sampling = res
        self.pub_counts.put(
            m.TransitionCounts(
                sampler=self.args.sampler,
                episodes=tuple(res.episodes),
                linf=tuple(float(x) for x in res.linf),
                collision_mean=tuple(float(x) for x in res.counts.collision_mean()),
                wall_s=res.wall_s,
            )
        )
        return res

    def best_response(self, episode: int = 0) -> Any:
        rep = self._reward()
        with self.state.lock:
            sampling = self.state.sampling
        if sampling is None:
            raise RuntimeError("no transition counts yet: run 'sample' first")
        cfg = InteractionConfig(pickup_penalty=self.args.pickup_penalty, collision_penalty=self.args.collision_penalty)
        with self.work:
            br = pipeline.respond(self.mdp, rep.policy, rep.weights, sampling.counts, config=cfg, params=self.params)
        self.pub_policy.put(
            m.BestResponse(
                actions=bytes(br.policy.astype(np.uint8)),
                iterations=br.iterations,
                wall_s=br.build_s + br.solve_s,
                episode=episode,
            )
        )
        self.node.log.info("best response: %d iterations, %.2f s", br.iterations, br.build_s + br.solve_s)
        return br


def build_parser() -> argparse.ArgumentParser:
    p = service_parser("planner", "The learner's planner: IRL, Bayes-adaptive sampling, best response.")
    p.add_argument("--target", default="expert", help="whose trajectory to learn from (default expert)")
    p.add_argument(
        "--sampler",
        choices=("abstract", "physics"),
        default="abstract",
        help="abstract: the thesis's true model; physics: sim_host sandbox workers",
    )
    p.add_argument("--episodes", type=int, default=1000, help="sampled episodes per 'sample' (default 1000)")
    p.add_argument("--depth", type=int, default=3, help="look-ahead d of an episode (default 3)")
    p.add_argument(
        "--tie",
        choices=bayes.TIES,
        default=None,
        help="which cells share a Dirichlet (services/nodes/planner/bayes.py); default: 'all' for the abstract sampler "
        "(its true model has one collision probability), 'expert_action' for physics",
    )
    p.add_argument("--active", action="store_true", help="active sampling (largest posterior variance first)")
    p.add_argument("--p-collision", type=float, default=0.95, help="the abstract sampler's collision probability")
    p.add_argument(
        "--pickup-penalty",
        type=float,
        default=InteractionConfig().pickup_penalty,
        help="designer reward of a learner pickup in S_I",
    )
    p.add_argument(
        "--collision-penalty",
        type=float,
        default=InteractionConfig().collision_penalty,
        help="designer reward of a collision, weighted by its learned probability",
    )
    p.add_argument("--no-auto", dest="auto", action="store_false", help="run IRL only on request")
    p.add_argument(
        "--team",
        default="",
        metavar="ROLES",
        help="plan for a team (roles in lane order, protocols.team): IRL per expert, the pairs' counts, the "
        "decomposed best response per learner (services/nodes/planner/team_planner.py); default: today's pair",
    )
    p.add_argument("--worker-timeout", type=float, default=30.0, help="wait this long for sandbox workers (s)")
    return p


def main(args: argparse.Namespace, node: Node, stop: threading.Event) -> int:
    if args.episodes < 1 or args.depth < 1:
        print("planner: error: --episodes and --depth must be >= 1", file=sys.stderr)
        return EXIT_USAGE
    if not 0.0 <= args.p_collision <= 1.0:
        print("planner: error: --p-collision must be a probability", file=sys.stderr)
        return EXIT_USAGE
    if args.tie is None:
        args.tie = default_tie(args.sampler)
    planner: Planner | TeamPlanner
    if args.team:
        try:
            team = parse_team(args.team)
        except TeamError as e:
            print(f"planner: error: --team: {e}", file=sys.stderr)
            return EXIT_USAGE
        if args.sampler != "abstract":
            print("planner: error: --team: a team's pairs are sampled in the abstract model only", file=sys.stderr)
            return EXIT_USAGE
        planner = TeamPlanner(node, args, team, Planner, why)
    else:
        planner = Planner(node, args)
    planner.start()
    node.ready()
    stop.wait()
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(run_service("planner", build_parser(), main))
