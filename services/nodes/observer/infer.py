"""Action inference from observed discrete states (pure; no I/O).

The observer sees the expert the way a camera would - poses, joints, gripper,
held debris - and never its ``skill`` key. Each observation is discretised to
an MDP state; an :class:`ActionInferrer` turns the stream of discrete states
into (state, action) steps:

* a state must persist for ``debounce`` consecutive observations before it is
  accepted (observation noise near a cell border would otherwise flicker);
* between two accepted states, the variables that changed name the actions:
  arm closed -> extended is ``extend``, extended -> closed ``close``, the hand
  filling is ``pickup`` (the table may become empty with it), the hand
  emptying ``drop``; when several changed at once they are ordered as the arm
  allows (extend before a hand action, close after it);
* a change of row is a goto, but *which* goto is known only in hindsight: a
  run of row moves is labelled by the station row where the run ends (the next
  non-move action happens there), or, if it ends elsewhere, by the station the
  moves head toward, preferring the pickup table when moving up and the bin
  matching the held colour when moving down;
* a robot that stays in the same state, still, for ``noop_after`` sim seconds
  is doing ``noop`` (one step per such period).

Actions whose effect is invisible (a goto that failed and stayed, a pickup
that missed) are not in the trajectory: the camera could not see them either.
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
    NOOP,
    PICKUP,
    State,
    TaskParams,
)


@dataclass(frozen=True, slots=True)
class Step:
    """One inferred step: the state before the action, the action, when."""

    state: State
    action: int
    tick: int
    sim_time: float

    @property
    def action_name(self) -> str:
        return ACTIONS[self.action]


@dataclass
class ActionInferrer:
    """Turns observed discrete states into steps; feed it with :meth:`observe`."""

    params: TaskParams = field(default_factory=TaskParams)
    debounce: int = 3
    noop_after: float = 4.0
    steps: list[Step] = field(default_factory=list)
    _accepted: State | None = None
    _candidate: State | None = None
    _candidate_count: int = 0
    _candidate_tick: int = 0
    _candidate_time: float = 0.0
    _moves: list[tuple[Step, int]] = field(default_factory=list)  # (move, +1 up / -1 down)
    _still_since: float | None = None

    @property
    def current(self) -> State | None:
        """The last accepted state."""
        return self._accepted

    def observe(self, state: State, tick: int, sim_time: float, *, moving: bool = False) -> list[Step]:
        """Feed one observation; returns the steps that became final with it."""
        if state == self._accepted:
            self._candidate = None
            self._candidate_count = 0
            return self._maybe_noop(tick, sim_time, moving)
        if state != self._candidate:
            self._candidate = state
            self._candidate_count = 0
            self._candidate_tick = tick
            self._candidate_time = sim_time
        self._candidate_count += 1
        if self._candidate_count < self.debounce:
            return []
        prev = self._accepted
        self._accepted = state
        self._still_since = None
        self._candidate = None
        self._candidate_count = 0
        if prev is None:  # the first state seen: nothing happened yet
            return []
        return self._transition(prev, state, self._candidate_tick, self._candidate_time)

    def flush(self) -> list[Step]:
        """End of the episode: accept a state still pending its ``debounce`` (no later
        observation can contradict it - typically the final drop, seen a tick or two before
        the phase ends at the sort), label a pending run of moves, and return the steps."""
        out: list[Step] = []
        pending, prev = self._candidate, self._accepted
        if pending is not None and prev is not None:
            self._accepted = pending
            self._candidate = None
            self._candidate_count = 0
            out = self._transition(prev, pending, self._candidate_tick, self._candidate_time)
        return out + self._close_moves(None)

    # ------------------------------------------------------------ internals

    def _maybe_noop(self, tick: int, sim_time: float, moving: bool) -> list[Step]:
        if moving:
            self._still_since = None
            return []
        if self._still_since is None:
            self._still_since = sim_time
            return []
        if sim_time - self._still_since < self.noop_after:
            return []
        self._still_since = sim_time
        assert self._accepted is not None
        out = self._close_moves(self._accepted)
        step = Step(self._accepted, NOOP, tick, sim_time)
        self.steps.append(step)
        return [*out, step]

    def _transition(self, prev: State, new: State, tick: int, sim_time: float) -> list[Step]:
        px, py, _, pa, _ = prev
        nx, ny, nh, _, ne = new
        out: list[Step] = []
        if ny == py:
            return self._non_move(prev, new, tick, sim_time)
        # Row change(s) seen together with other changes: a goto needs the arm
        # closed, so with the arm extended before, the hand action and the
        # close happened at the old row; an extend (and what follows it)
        # happened at the new row.
        s = prev
        if pa == ARM_EXTENDED:
            s = (px, py, nh, ARM_CLOSED, ne)
            out += self._non_move(prev, s, tick, sim_time)
        direction = 1 if ny > py else -1
        y = py
        while y != ny:
            self._moves.append((Step((px, y, s[2], s[3], s[4]), NOOP, tick, sim_time), direction))
            y += direction
        rest: State = (nx, ny, s[2], s[3], s[4])
        if rest != new:
            out += self._non_move(rest, new, tick, sim_time)
        return out

    def _non_move(self, prev: State, new: State, tick: int, sim_time: float) -> list[Step]:
        out = self._close_moves(prev)
        actions: list[tuple[int, State]] = []
        x, y, ph, pa, pe = prev
        _, _, nh, na, ne = new
        hand_action = None
        if ph == H_NONE and nh != H_NONE:
            hand_action = PICKUP
        elif ph != H_NONE and nh == H_NONE:
            hand_action = DROP
        elif ph != nh:
            hand_action = DROP  # swapped colour: a drop and a pickup too fast to see apart
        s = prev
        if pa == ARM_CLOSED and na == ARM_EXTENDED:
            actions.append((EXTEND, s))
            s = (x, y, ph, ARM_EXTENDED, pe)
        if hand_action is not None:
            actions.append((hand_action, s))
            s = (x, y, nh, s[3], ne)
            if ph != H_NONE and nh != H_NONE and ph != nh:
                actions.append((PICKUP, (x, y, H_NONE, s[3], pe)))
        if pa == ARM_EXTENDED and na == ARM_CLOSED:
            actions.append((CLOSE, s))
        for a, st in actions:
            step = Step(st, a, tick, sim_time)
            self.steps.append(step)
            out.append(step)
        return out

    def _close_moves(self, where: State | None) -> list[Step]:
        """Label the pending run of moves, ending at ``where`` (None: episode end)."""
        if not self._moves:
            return []
        moves, self._moves = self._moves, []
        end_row = where[1] if where is not None else None
        label = self._label(moves, end_row)
        out = [Step(m.state, label, m.tick, m.sim_time) for m, _ in moves]
        self.steps.extend(out)
        return out

    def _label(self, moves: list[tuple[Step, int]], end_row: int | None) -> int:
        p = self.params
        first = moves[0][0].state
        up = moves[-1][1] > 0
        if end_row == p.pickup_row:
            return GOTO_PICKUP
        if end_row == p.green_row:
            return GOTO_GREEN
        if end_row == p.red_row:
            return GOTO_RED
        # The run ended between stations: go by direction and the held colour.
        if up:
            return GOTO_PICKUP if p.pickup_row > first[1] else GOTO_GREEN
        hand = first[2]
        if hand == H_RED:
            return GOTO_RED
        if hand == H_GREEN:
            return GOTO_GREEN
        return GOTO_PICKUP if p.pickup_row < first[1] else GOTO_RED
