"""Action inference from discrete state streams (pure; no processes)."""

from __future__ import annotations

import numpy as np

from protocols.task import (
    ACTIONS,
    ARM_CLOSED,
    ARM_EXTENDED,
    CLOSE,
    DROP,
    EXTEND,
    GOTO_GREEN,
    GOTO_PICKUP,
    GOTO_RED,
    H_GREEN,
    H_NONE,
    H_RED,
    IS_EMPTY,
    NOOP,
    NOT_EMPTY,
    PICKUP,
    State,
    TaskParams,
)
from services.nodes.observer.infer import ActionInferrer

P = TaskParams()


def scripted_expert(colours: list[int], lane: int = 3) -> list[tuple[State, int]]:
    """The optimal expert's (state, action) sequence for debris of the given colours.

    Deterministic version of the designer model: every action succeeds.
    """
    out: list[tuple[State, int]] = []
    s: State = (lane, P.start_row, H_NONE, ARM_CLOSED, NOT_EMPTY)

    def act(a: int, ns: State) -> None:
        nonlocal s
        out.append((s, a))
        s = ns

    for i, colour in enumerate(colours):
        x, _, _, _, e = s
        while s[1] != P.pickup_row:
            step = 1 if P.pickup_row > s[1] else -1
            act(GOTO_PICKUP, (x, s[1] + step, H_NONE, ARM_CLOSED, e))
        act(EXTEND, (x, s[1], H_NONE, ARM_EXTENDED, e))
        empty = IS_EMPTY if i == len(colours) - 1 else NOT_EMPTY
        act(PICKUP, (x, s[1], colour, ARM_EXTENDED, empty))
        act(CLOSE, (x, s[1], colour, ARM_CLOSED, empty))
        target, goto = (P.red_row, GOTO_RED) if colour == H_RED else (P.green_row, GOTO_GREEN)
        while s[1] != target:
            act(goto, (x, s[1] - 1, colour, ARM_CLOSED, empty))
        act(EXTEND, (x, s[1], colour, ARM_EXTENDED, empty))
        act(DROP, (x, s[1], H_NONE, ARM_EXTENDED, empty))
        act(CLOSE, (x, s[1], H_NONE, ARM_CLOSED, empty))
    return out


def feed(
    inf: ActionInferrer,
    seq: list[tuple[State, int]],
    *,
    frames: int = 5,
    flicker: np.random.Generator | None = None,
    end_still_s: float = 10.0,
) -> None:
    """Observe each state for ``frames`` ticks (0.1 s each), optionally with 1-frame flickers."""
    tick = 0
    states = [s for s, _ in seq]
    last_s, last_a = seq[-1]
    # final state after the last action: replay its effect by hand (close → arm closed)
    final = (last_s[0], last_s[1], last_s[2], ARM_CLOSED, last_s[4]) if last_a == CLOSE else last_s
    flickered = False
    for s in [*states, final]:
        for _ in range(frames):
            obs = s
            flickered = not flickered and flicker is not None and flicker.random() < 0.1
            if flickered:
                # a one-frame misreading of the row (observation noise at a cell border)
                assert flicker is not None
                obs = (s[0], max(1, min(6, s[1] + int(flicker.choice([-1, 1])))), s[2], s[3], s[4])
            inf.observe(obs, tick, tick * 0.1, moving=True)
            tick += 1
    t_end = tick * 0.1 + end_still_s
    while tick * 0.1 < t_end:
        inf.observe(final, tick, tick * 0.1, moving=False)
        tick += 1


def test_every_action_of_a_full_episode_is_inferred() -> None:
    colours = [H_RED, H_GREEN] * 6
    seq = scripted_expert(colours)
    inf = ActionInferrer(P, debounce=3, noop_after=4.0)
    feed(inf, seq)
    got = [(st.state, st.action) for st in inf.steps]
    assert got[: len(seq)] == seq
    # the robot then stands still, done: noops in the terminal state
    tail = got[len(seq) :]
    assert tail and all(a == NOOP for _, a in tail)
    assert tail[0][0][4] == IS_EMPTY and tail[0][0][2] == H_NONE


def test_single_frame_flicker_is_debounced(rng: np.random.Generator) -> None:
    seq = scripted_expert([H_GREEN, H_RED, H_RED])
    inf = ActionInferrer(P, debounce=3, noop_after=4.0)
    feed(inf, seq, frames=8, flicker=rng)
    got = [(st.state, st.action) for st in inf.steps if st.action != NOOP]
    assert got == seq


def test_goto_label_comes_from_where_the_run_ends() -> None:
    # From the red bin (row 1) up to the table passes the green row: still goto_pickup.
    seq = scripted_expert([H_RED, H_GREEN])
    inf = ActionInferrer(P)
    feed(inf, seq)
    ups = [st for st in inf.steps if st.state[1] in (1, 2, 3, 4) and st.state[2] == H_NONE and st.action < 3]
    assert ups and all(st.action == GOTO_PICKUP for st in ups)
    downs = [st for st in inf.steps if st.state[2] == H_RED and st.action < 3]
    assert downs and all(st.action == GOTO_RED for st in downs)


def test_too_fast_changes_are_ordered_as_the_arm_allows() -> None:
    # extend and pickup seen in one accepted change: extend first, then pickup
    inf = ActionInferrer(P, debounce=1)
    a: State = (3, 5, H_NONE, ARM_CLOSED, NOT_EMPTY)
    b: State = (3, 5, H_GREEN, ARM_EXTENDED, NOT_EMPTY)
    c: State = (3, 5, H_NONE, ARM_CLOSED, NOT_EMPTY)
    inf.observe(a, 0, 0.0)
    inf.observe(b, 1, 0.1)
    inf.observe(c, 2, 0.2)
    assert [ACTIONS[st.action] for st in inf.steps] == ["extend", "pickup", "drop", "close"]
    assert inf.steps[1].state == (3, 5, H_NONE, ARM_EXTENDED, NOT_EMPTY)
    assert inf.steps[3].state == (3, 5, H_NONE, ARM_EXTENDED, NOT_EMPTY)


def test_pending_moves_are_labelled_at_episode_end() -> None:
    inf = ActionInferrer(P, debounce=1)
    inf.observe((3, 5, H_RED, ARM_CLOSED, NOT_EMPTY), 0, 0.0)
    inf.observe((3, 4, H_RED, ARM_CLOSED, NOT_EMPTY), 1, 0.1)
    assert inf.steps == []  # which goto is not known yet
    out = inf.flush()
    assert [st.action for st in out] == [GOTO_RED]  # heading down with red in hand


def test_a_state_pending_its_debounce_is_accepted_at_episode_end() -> None:
    """The phase ends at the last sort, often before the post-drop state was seen ``debounce``
    times: the end of the episode accepts it (the final drop is not lost)."""
    inf = ActionInferrer(P, debounce=3)
    at_bin: State = (3, 1, H_RED, ARM_EXTENDED, IS_EMPTY)
    for t in range(3):
        inf.observe(at_bin, t, 0.1 * t)
    dropped: State = (3, 1, H_NONE, ARM_EXTENDED, IS_EMPTY)
    inf.observe(dropped, 3, 0.3)
    inf.observe(dropped, 4, 0.4)
    assert inf.steps == []
    out = inf.flush()
    assert [(st.state, st.action) for st in out] == [(at_bin, DROP)]
    assert inf.current == dropped and inf.flush() == []
