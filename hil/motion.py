"""The joint move to the path's start: before the calibration, and after a recovery.

One move, rest to rest in joint space: a hold of ``SETTLE_S`` where the arm is (what knocked it
settles), a quintic in time whose peak joint speed is at most ``MOVE_RAD_S``, and ``SETTLE_S``
of hold at the goal. An arm already within ``AT_START_RAD`` of the goal on every joint is not
moved. Every cycle is logged as :attr:`Phase.TO_START`. Design notes:
docs/session-move-to-start.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hil.cycle import ControlCycle, master_dt
from hil.cycle_record import Phase
from hil.interrupt import Interrupt
from hil.supervisor import SafetyStop

#: Peak joint speed of the move (rad/s).
MOVE_RAD_S = 0.25
#: Hold before and after the move (s).
SETTLE_S = 0.5
#: The shortest move (s): a small one is not a jerk.
MIN_MOVE_S = 1.0
#: An arm within this of the goal on every joint (rad) is there: no move.
AT_START_RAD = 2e-3
#: Peak speed of the quintic 10s³ − 15s⁴ + 6s⁵ over its mean speed.
QUINTIC_PEAK = 1.875



def bound(settle_s: float = SETTLE_S) -> str:
    """What the move is, before the arm's position is known (the confirmation, the session's
    output), with holds of ``settle_s`` (s) before and after it."""
    holds = f", {settle_s:g} s hold before and after" if settle_s > 0 else ""
    return (f"a joint move at most {MOVE_RAD_S:g} rad/s per joint (quintic in time, at least "
            f"{MIN_MOVE_S:g} s{holds}); none if every joint is within "
            f"{AT_START_RAD * 1e3:g} mrad")


#: The session's move (:func:`bound` with its holds).
BOUND = bound()


@dataclass(frozen=True)
class JointMove:
    """Rest to rest from ``q0`` to ``q1`` (rad, ``(n,)``) in ``duration`` (s)."""

    q0: np.ndarray
    q1: np.ndarray
    duration: float

    @classmethod
    def between(cls, q0: np.ndarray, q1: np.ndarray) -> JointMove:
        """The move whose largest joint reaches ``MOVE_RAD_S`` at its peak (or lasts
        ``MIN_MOVE_S``)."""
        delta = float(np.abs(q1 - q0).max())
        return cls(q0, q1, max(MIN_MOVE_S, QUINTIC_PEAK * delta / MOVE_RAD_S))

    @property
    def peak_rad_s(self) -> float:
        """The largest joint speed of the move (rad/s)."""
        return QUINTIC_PEAK * float(np.abs(self.q1 - self.q0).max()) / self.duration

    def at(self, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, q̇, q̈), each ``(n,)`` (rad, rad/s, rad/s²), at the fraction ``s`` of the
        move (clamped to [0, 1])."""
        s = min(1.0, max(0.0, s))
        delta, duration = self.q1 - self.q0, self.duration
        shape = s**3 * (10 - 15 * s + 6 * s * s)
        rate = 30 * s * s * (1 - s) ** 2 / duration
        accel = 60 * s * (1 - 3 * s + 2 * s * s) / duration**2
        return self.q0 + shape * delta, rate * delta, accel * delta

    def describe(self, names: tuple[str, ...], settle_s: float = SETTLE_S) -> str:
        """The move in words: its largest joint, peak speed and duration (and the holds of
        ``settle_s`` before and after it)."""
        delta = np.abs(self.q1 - self.q0)
        j = int(np.argmax(delta))
        holds = f" with {settle_s:g} s hold before and after" if settle_s > 0 else ""
        return (f"{math.degrees(delta[j]):.2f}° on {names[j]} at most, peak "
                f"{self.peak_rad_s:.3f} rad/s, {self.duration:.2f} s{holds}")


def at_goal(q: np.ndarray, q_goal: np.ndarray) -> bool:
    """Every joint of ``q`` within ``AT_START_RAD`` of ``q_goal`` (rad)."""
    return bool(np.abs(q_goal - q).max() <= AT_START_RAD)


def move_to_start(cycle: ControlCycle, q_goal: np.ndarray, say: Callable[[str], None],
                  interrupt: Interrupt | None = None, *,
                  goal: str = "the path's start", settle_s: float = SETTLE_S) -> JointMove | None:
    """Move the arm of ``cycle`` from where it is to ``q_goal`` (rad, ``(n,)``, the path's
    start, or the place ``goal`` names in the lines said), or say that it is there already
    (None). ``settle_s``: the holds before and after the move (s); 0 for a caller that waits
    for rest itself. A Ctrl-C (``interrupt``) during the move is a stop: SafetyStop, and the
    caller quick-stops."""
    master = cycle.master
    q0 = np.asarray(master.positions())
    names = tuple(a.name for a in master.axes)
    if at_goal(q0, q_goal):
        worst = float(np.abs(q_goal - q0).max())
        say(f"move to {goal}: none, the arm is there (every joint within "
            f"{AT_START_RAD * 1e3:g} mrad; at most {worst * 1e3:.3f} mrad)")
        return None
    move = JointMove.between(q0, q_goal)
    say(f"move to {goal}: {move.describe(names, settle_s)}")
    dt = master_dt(master)
    n, settle = round(move.duration / dt), round(settle_s / dt)
    for k in range(-settle, n + settle):
        if interrupt is not None and interrupt.count:
            raise SafetyStop(f"interrupted during the move to {goal}: quick stop")
        q_ref, qd_r, qdd_r = move.at((k + 1) / n)
        m = cycle.measure()
        command = cycle.send(m, q_ref, qd_r, qdd_r, None)
        if cycle.recorder is not None:
            cycle.record(m, Phase.TO_START, q_ref=q_ref, command=command, e_q=q_ref - m.q,
                         x_r=np.asarray(cycle.model.fk(q_ref)[0]), x=m.x)
    return move
