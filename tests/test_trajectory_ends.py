"""How a demonstration ended is observed, not guessed: the observer's three end reasons
(finished, idle, window) on recorded episodes, offline as live, and IRL on each.

Episodes are the designer model's demonstrations (``services.nodes.planner.mdp.demonstration``)
played as the simulator would publish them: one ``World`` and one ``RobotState`` per 0.1 s
tick, each MDP state held for a few ticks while the robot moves, then the robot standing still.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import msgpack
import numpy as np
import pytest
from test_codec import assert_decoder_agrees

from protocols import messages as m
from protocols import task
from protocols.codec import decode, decode_header, encode
from protocols.errors import ProtocolError
from protocols.keys import Keys
from protocols.task import (
    ARM_CLOSED,
    ARM_EXTENDED,
    DROP,
    END_FINISHED,
    END_IDLE,
    END_WINDOW,
    H_NONE,
    IS_EMPTY,
    NOOP,
    NOT_EMPTY,
    Grid,
    State,
)
from services.nodes.observer.__main__ import build_parser
from services.nodes.observer.__main__ import main as observer_main
from services.nodes.observer.watch import Episode, Watcher, trajectory_message
from services.nodes.planner import mdp as M
from services.nodes.planner import measures, pipeline
from services.nodes.planner.recording import trajectories_from_recording
from services.nodes.recorder.core import Ledger, McapSink

GRID = Grid()
DT = 0.1
LIFT = {ARM_CLOSED: 0.0, ARM_EXTENDED: 0.6}
FINISHING = (10.0, 10.0, -10.0, -10.0, -0.5)  # DESIGN.md's expert: sorts all 12
IDLING = (5.0, 5.0, -5.0, -5.0, -0.5)  # sorts one debris, then working no longer pays: noop for good


Frame = m.World | m.RobotState


def demo_of(weights: Sequence[float], seed: int = 0) -> tuple[list[tuple[int, int]], str]:
    mdp = M.debris_mdp()
    return M.demonstration(measures.truth(mdp, np.asarray(weights, dtype=float)).policy, np.random.default_rng(seed))


def visited(demo: Sequence[tuple[int, int]]) -> list[State]:
    """The states a camera sees: each state of the demonstration (failed actions change nothing,
    so they repeat the state) and the state its last action led to."""
    states = [task.state_of(s) for s, _ in demo]
    x, y, hand, arm, empty = states[-1]
    last = demo[-1][1]
    if last == DROP:
        states.append((x, y, H_NONE, arm, empty))
    elif last == task.CLOSE:
        states.append((x, y, hand, ARM_CLOSED, empty))
    return [s for i, s in enumerate(states) if i == 0 or s != states[i - 1]]


def visible(demo: Sequence[tuple[int, int]]) -> list[tuple[int, int]]:
    """The demonstration's steps the camera can see: those that changed the state, and noops;
    gotos as :func:`seen` names them."""
    out = []
    for i, (s, a) in enumerate(demo):
        nxt = demo[i + 1][0] if i + 1 < len(demo) else None
        if a == NOOP or nxt is None or nxt != s:
            out.append((s, a))
    return seen(out)


def seen(steps: Sequence[tuple[int, int]]) -> list[tuple[int, int]]:
    """Steps with every goto as goto_pickup: between the table and the bins the gotos do the
    same, and the value iteration's tie-break may name another than the observer does."""
    return [(s, task.GOTO_PICKUP if a in (task.GOTO_PICKUP, task.GOTO_RED, task.GOTO_GREEN) else a) for s, a in steps]


def frames(
    states: Sequence[State],
    n_debris: int,
    *,
    episode: int = 1,
    per_state: int = 5,
    still_s: float = 0.0,
    t0: float = 0.0,
) -> Iterator[Frame]:
    """What the simulator publishes while the expert goes through ``states``: a World and a
    RobotState per tick, ``per_state`` ticks per state (moving), then ``still_s`` standing still.

    Debris get their ids in the order they are picked (colour: the hand's), the rest stay on
    the table; a state's table is empty once ``n_debris`` were picked."""
    picked: list[str] = []
    tick = round(t0 / DT)
    held = False
    plan: list[tuple[State, bool]] = [(s, True) for s in states for _ in range(per_state)]
    plan += [(states[-1], False)] * round(still_s / DT)
    for s, moving in plan:
        x, y, hand, arm, empty = s
        if hand != H_NONE and not held:
            picked.append(task.HAND[hand])
        held = hand != H_NONE
        debris = []
        for i in range(n_debris):
            if i < len(picked):
                where = "held" if held and i == len(picked) - 1 else f"{picked[i]}_bin"
                colour = picked[i]
            else:
                where, colour = "table", "red"
            debris.append(m.DebrisInfo(id=i, colour=colour, x=0.0, y=0.0, z=0.0, where=where))
        assert (sum(d.where == "table" for d in debris) == 0) == (empty == IS_EMPTY), (s, len(picked))
        cx, cy = GRID.center(x, y)
        t = tick * DT
        yield m.World(tick=tick, sim_time=t, debris=tuple(debris), episode=episode)
        yield m.RobotState(
            tick=tick,
            sim_time=t,
            name="expert",
            x=cx,
            y=cy,
            yaw=0.0,
            v=0.2 if moving else 0.0,
            joints=(0.0, LIFT[arm], 0.0, 0.0),
            held=len(picked) - 1 if held else -1,
            episode=episode,
        )
        tick += 1


def watch(watcher: Watcher, stream: Sequence[Frame]) -> list[tuple[int, bool]]:
    """Feed a stream; returns (tick, new steps?) of each observation that ended the episode."""
    ended = []
    for f in stream:
        if isinstance(f, m.World):
            watcher.on_world(f)
        else:
            obs = watcher.on_state(f)
            if obs is not None and obs.became_complete:
                ended.append((f.tick, bool(obs.new_steps)))
    return ended


def pairs(ep: Episode) -> list[tuple[int, int]]:
    return [(task.state_index(st.state), st.action) for st in ep.steps]


def sorts(ep: Episode) -> int:
    return sum(
        st.action == DROP and st.state[1] in (task.DEFAULT_PARAMS.red_row, task.DEFAULT_PARAMS.green_row)
        for st in ep.steps
    )


# ---------------------------------------------------------------- the observer's three end reasons


def test_an_episode_that_empties_the_table_ends_finished() -> None:
    demo, end = demo_of(FINISHING)
    assert end == END_FINISHED
    w = Watcher("expert")
    ended = watch(w, list(frames(visited(demo), 12, still_s=10.0)))
    ep = w.episodes[1]
    assert ep.end == END_FINISHED and ep.complete and len(ended) == 1
    non_noop = [p for p in seen(pairs(ep)) if p[1] != NOOP]
    assert non_noop == visible(demo)  # the camera inferred every visible step
    assert pairs(ep)[-1][1] == NOOP and sorts(ep) == 12
    msg = trajectory_message("expert", ep)
    assert msg.complete and msg.end == END_FINISHED


def test_an_expert_standing_still_with_debris_left_ends_idle_with_its_noops() -> None:
    demo, end = demo_of(IDLING)
    assert end == END_IDLE and demo[-1][1] == NOOP
    last = task.state_of(demo[-1][0])
    assert last[2] == H_NONE and last[4] == NOT_EMPTY  # one debris sorted, eleven left
    w = Watcher("expert", noop_after=4.0, idle_after=20.0)
    stream = list(frames(visited(demo), 12, still_s=40.0))
    ended = watch(w, stream)
    ep = w.episodes[1]
    assert ep.end == END_IDLE and len(ended) == 1
    t_end = ended[0][0] * DT
    t_still = max(f.sim_time for f in stream if isinstance(f, m.RobotState) and f.v > 0)
    assert 20.0 <= t_end - t_still < 20.0 + 4.0 + 2 * DT  # at idle_after, once a noop was seen
    got = seen(pairs(ep))
    noops = [p for p in got if p[1] == NOOP]
    assert got[: len(visible(demo)) - 1] == visible(demo)[:-1]
    assert len(noops) >= 4 and all(s == demo[-1][0] for s, _ in noops)  # it stood still where it idled
    assert got[-1] == demo[-1]
    # once ended, the trajectory no longer grows (the robot is still watched)
    n = len(ep.steps)
    watch(w, list(frames([last], 12, still_s=30.0, t0=stream[-1].sim_time + DT)))
    assert len(ep.steps) == n and ep.end == END_IDLE
    assert trajectory_message("expert", ep).end == END_IDLE


def test_the_phase_ending_first_closes_the_window() -> None:
    demo, _ = demo_of(FINISHING)
    states = visited(demo)
    w = Watcher("expert")
    watch(w, list(frames(states[:40], 12)))  # still at work: moving, debris left
    ep = w.finish()
    assert ep is not None and ep.end == END_WINDOW and ep.complete
    assert sorts(ep) >= 1 and task.state_of(pairs(ep)[-1][0])[4] == NOT_EMPTY
    assert w.finish() is ep and ep.end == END_WINDOW  # an ended episode keeps its end


def test_the_phase_ending_right_after_the_last_sort_is_finished_not_window() -> None:
    """The orchestrator ends the expert phase ~1 sim s after the last sort: the noop that would
    say "done" was not seen, but table and hand are empty - finished."""
    demo, _ = demo_of(FINISHING)
    w = Watcher("expert")
    watch(w, list(frames(visited(demo), 12, still_s=1.0)))
    ep = w.current
    assert ep is not None and not ep.complete
    w.finish()
    assert ep.end == END_FINISHED and sorts(ep) == 12 and NOOP not in [a for _, a in pairs(ep)]


def test_max_sorts_closes_the_window_after_the_nth_sort() -> None:
    demo, _ = demo_of(FINISHING)
    w = Watcher("expert", max_sorts=2)
    ended = watch(w, list(frames(visited(demo), 12, still_s=10.0)))
    ep = w.episodes[1]
    assert ep.end == END_WINDOW and ended and ended[0][1]  # the observation that saw the sort ended it
    assert sorts(ep) == 2 and ep.steps[-1].action == DROP
    assert seen(pairs(ep)) == visible(demo)[: len(pairs(ep))]
    w.finish()
    assert ep.end == END_WINDOW and sorts(ep) == 2


def test_max_sorts_at_the_last_debris_is_finished() -> None:
    demo, _ = demo_of(FINISHING)
    w = Watcher("expert", max_sorts=12)
    watch(w, list(frames(visited(demo), 12, still_s=10.0)))
    ep = w.episodes[1]
    assert ep.end == END_FINISHED and sorts(ep) == 12 and ep.steps[-1].action == DROP


def test_idle_after_must_be_longer_than_noop_after() -> None:
    with pytest.raises(ValueError, match="idle_after"):
        Watcher("expert", noop_after=4.0, idle_after=4.0)
    with pytest.raises(ValueError, match="max_sorts"):
        Watcher("expert", max_sorts=-1)
    p = build_parser()
    assert "--idle-after" in p.format_help() and "--max-sorts" in p.format_help()
    for argv in (["--idle-after", "3"], ["--noop-after", "30"], ["--max-sorts", "-1"]):
        assert observer_main(p.parse_args(argv), None, None) == 2  # type: ignore[arg-type]  # before any I/O


# ---------------------------------------------------------------- the wire and the recording


def test_trajectory_end_on_the_wire_and_from_old_recordings() -> None:
    t = m.Trajectory(target="expert", steps=(), complete=True, episode=3, end=END_IDLE)
    assert decode(encode(t), m.Trajectory)[1] == t
    # a trajectory recorded before the end was observed: no "end" field, same schema version
    header = {"_schema": "apprentice.Trajectory", "_v": 1, "_seq": 0, "_stamp": 0, "_src": "observer"}
    old = msgpack.packb({**header, "target": "expert", "steps": [], "complete": True, "episode": 2})
    assert_decoder_agrees(old, m.Trajectory)
    got = decode(old, m.Trajectory)[1]
    assert got.complete and got.end == "" and got.episode == 2
    with pytest.raises(ProtocolError) as e:
        decode(encode(m.Trajectory(target="e", steps=(), end="stopped")), m.Trajectory)
    assert e.value.field == "end"


def write_recording(path: Path, ns: str, episodes: Sequence[tuple[int, list[Frame], bool]]) -> None:
    """One recording of expert phases: (episode, frames, whether the phase's 'done' follows them)."""
    keys = Keys(ns)
    led = Ledger()
    sink = McapSink(path, metadata={"namespace": ns}, ledger=led)
    t_ns = 1_700_000_000_000_000_000
    seq = 0

    def put(key: str, msg: object) -> None:
        nonlocal t_ns, seq
        payload = encode(msg, seq=seq, stamp_ns=t_ns, src="t")
        h = decode_header(payload)
        led.observe(key, h.src, h.seq)
        sink.write(key, payload, t_ns, h)
        t_ns += 1000
        seq += 1

    for episode, stream, done in episodes:
        put(keys.run_phase, m.RunPhase(trial=0, phase="expert", status="started", episode=episode))
        for f in stream:
            put(keys.world if isinstance(f, m.World) else keys.robot_state("expert"), f)
        if done:
            put(keys.run_phase, m.RunPhase(trial=0, phase="expert", status="done", episode=episode))
    sink.close()


def test_a_recording_gives_each_episode_its_end(tmp_path: Path) -> None:
    finishing, _ = demo_of(FINISHING)
    idling, _ = demo_of(IDLING)
    rec = tmp_path / "run.mcap"
    write_recording(
        rec,
        "ns",
        [
            (
                1,
                list(frames(visited(finishing), 12, episode=1, still_s=1.0)),
                True,
            ),  # phase ends 1 s after the last sort
            (2, list(frames(visited(idling), 12, episode=2, still_s=40.0)), True),
            (3, list(frames(visited(finishing)[:50], 12, episode=3)), True),  # phase ends mid-way
            (4, list(frames(visited(finishing)[:30], 12, episode=4)), False),  # the recording ends mid-way
        ],
    )
    got = trajectories_from_recording(rec, namespace="ns")
    assert got.ends == {1: END_FINISHED, 2: END_IDLE, 3: END_WINDOW, 4: END_WINDOW}
    assert sorted(got.episodes) == [1, 2, 3, 4]
    assert got.episodes[2][-1] == idling[-1] and got.episodes[2][-1][1] == NOOP
    cut = trajectories_from_recording(rec, namespace="ns", max_sorts=2)
    assert cut.ends == {1: END_WINDOW, 2: END_IDLE, 3: END_WINDOW, 4: END_WINDOW}
    mdp = M.debris_mdp()
    assert [sum(M.is_sort_step(mdp, s, a) for s, a in t) for t in cut.episodes.values()] == [2, 1, 2, 2]


# ---------------------------------------------------------------- IRL on each end reason


def test_only_window_ends_enter_irl_as_prefixes() -> None:
    mdp = M.debris_mdp()
    finished, e1 = demo_of(FINISHING)
    idle, e2 = demo_of(IDLING)
    assert (e1, e2) == (END_FINISHED, END_IDLE)
    window = finished[:60]
    trajs = [finished, idle, window]
    rep = pipeline.learn_reward(mdp, trajs, ends=[END_FINISHED, END_IDLE, END_WINDOW])
    assert rep.n_truncated == 1
    assert pipeline.learn_reward(mdp, [finished, idle], ends=[END_FINISHED, END_IDLE]).n_truncated == 0
    # a max_debris cut that shortens a trajectory closes its window; the idle one sorted only one
    assert pipeline.learn_reward(mdp, trajs, ends=[END_FINISHED, END_IDLE, END_WINDOW], max_debris=2).n_truncated == 2


def test_an_expert_that_went_idle_is_learned_as_idle_not_as_cut_short() -> None:
    """The bug this fixes: an expert that stops after one delivery, read as a prefix (its
    window closed while it went on), is learned by MaxEnt as one that would have kept working
    (``vote=False``: the fit alone; the committee's vote, on by default, follows the
    demonstrated action at every visited state, so there both readings idle where it idled)."""
    mdp = M.debris_mdp()
    w = np.asarray(IDLING, dtype=float)
    demo, end = demo_of(IDLING)
    assert end == END_IDLE
    where = demo[-1][0]  # the state of its last noop
    idle = pipeline.learn_reward(mdp, [demo], ends=[END_IDLE], true_weights=w, vote=False)
    prefix = pipeline.learn_reward(mdp, [demo], ends=[END_WINDOW], true_weights=w, vote=False)
    assert idle.n_truncated == 0 and prefix.n_truncated == 1
    assert int(idle.policy[where]) == NOOP
    assert int(prefix.policy[where]) != NOOP
    assert prefix.ile > 1000.0 and idle.ile < prefix.ile / 4
    voted = pipeline.learn_reward(mdp, [demo], ends=[END_IDLE], true_weights=w)
    assert int(voted.policy[where]) == NOOP and voted.ile <= idle.ile


def test_the_observed_idle_end_reaches_irl() -> None:
    """Camera to IRL: the observer's trajectory of the idling expert (several noops where it
    stood) with the end it observed gives a policy that idles there."""
    mdp = M.debris_mdp()
    demo, _ = demo_of(IDLING)
    w = Watcher("expert")
    watch(w, list(frames(visited(demo), 12, still_s=30.0)))
    ep = w.episodes[1]
    rep = pipeline.learn_reward(mdp, [pairs(ep)], ends=[ep.end])
    assert ep.end == END_IDLE and rep.n_truncated == 0
    assert int(rep.policy[demo[-1][0]]) == NOOP
