"""Stopping the robot, and going on after a stop: quick stop to rest, recommission, move back.

A recovery resets and recommissions every node: it is refused (:class:`RecoveryRefused`) unless
the quick stop was confirmed, every drive having taken it and every joint at rest; a node that
is not confirmed at rest is never reset. Every cycle of it is logged: the quick stop as
:attr:`Phase.QUICK_STOP`, the enabling as :attr:`Phase.ENABLING`, the move back to the path's
start (``hil/motion.py``) as :attr:`Phase.TO_START`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivers.canopen.drive_proxy import ProxyStatus
from drivers.errors import HilError
from hil.cycle import ControlCycle, master_dt
from hil.interrupt import Interrupt
from hil.motion import move_to_start
from hil.supervisor import SafetyStop

#: A joint slower than this (rad/s) is at rest (the end of a quick stop).
REST_RAD_S = 2e-3
#: How long a quick stop may take to come to rest (s).
QUICK_STOP_S = 2.0


class RecoveryRefused(SafetyStop):
    """A stop the session does not recover from: its quick stop (done) was not confirmed, so
    no node is reset. ``stopped_s``: when the supervisor stopped the robot (s)."""

    def __init__(self, cause: str, why: str, stopped_s: float) -> None:
        super().__init__(f"{cause}; not recovered: the quick stop was not confirmed ({why}), "
                         "and a node not confirmed at rest is never reset")
        self.stopped_s = stopped_s


@dataclass(frozen=True)
class Recovery:
    """A stop the session recovered from: its cause, when the supervisor stopped the robot,
    when it was confirmed at rest, and when the next trial started (s)."""

    cause: str
    stopped_s: float
    halted_s: float
    resumed_s: float


@dataclass
class Recoveries:
    """Quick stops and recoveries on ``cycle``, at most ``attempts`` recoveries in a session;
    ``enabling(report)`` runs in every cycle of the re-enabling (the session's hold)."""

    cycle: ControlCycle
    attempts: int
    enabling: Callable[..., None]
    say: Callable[[str], None]
    done: list[Recovery] = field(default_factory=list)
    tried: int = 0

    def quick_stop(self) -> bool:
        """Quick stop of all axes, then a bounded wait (``QUICK_STOP_S``) for the robot to come
        to rest: True when every drive has taken the quick stop and every joint is slower than
        ``REST_RAD_S``. Every cycle of it is logged, from the one in which the stop was
        found."""
        return self._halt() is None

    def _halt(self) -> str | None:
        """:meth:`quick_stop`; None when confirmed, else why not (also said)."""
        cycle, master, say = self.cycle, self.cycle.master, self.say
        try:
            for proxy in master.proxies:
                proxy.quick_stop()
            if cycle.current is not None:  # the stop was found in this cycle: finish it
                cycle.stopping(cycle.current)
                cycle.finish()
            for _ in range(round(QUICK_STOP_S / master_dt(master))):
                cycle.stopping(master.collect())
                cycle.finish()
                taken = all(p.status != ProxyStatus.IN_PROGRESS for p in master.proxies)
                # an axis that sends no TPDO (a dead node) cannot be waited for: it is not
                # confirmed (below)
                fresh = master.exchange.fresh if master.exchange is not None else []
                speeds = [abs(v) for v, ok in zip(master.velocities(), fresh, strict=True) if ok]
                if taken and max(speeds, default=0.0) < REST_RAD_S:
                    break
            else:
                why = f"the robot was still moving after {QUICK_STOP_S:g} s"
                say(f"  quick stop: {why}")
                return why
        except HilError as exc:
            say(f"  quick stop: {exc}")
            return str(exc)
        silent = [i for i, p in enumerate(master.proxies) if p.status != ProxyStatus.DONE]
        if silent:  # a drive that sends no TPDOs: asked over SDO, if it answers
            silent = self._rest_over_sdo(silent)
        if silent:
            why = f"not confirmed by {', '.join(master.axes[i].name for i in silent)}"
            say(f"  quick stop: {why}")
            return why
        return None

    def _rest_over_sdo(self, axes: list[int]) -> list[int]:
        """The axes among ``axes`` whose drive does not confirm rest over SDO within
        ``QUICK_STOP_S`` (one that left NMT OPERATIONAL answers SDO; a dead or STOPPED one
        does not): the cycles go on meanwhile, logged as the quick stop."""
        cycle, master = self.cycle, self.cycle.master
        for _ in range(round(QUICK_STOP_S / master_dt(master))):
            answers = {i: master.rest_over_sdo(i) for i in axes}
            if None in answers.values():
                return [i for i, ok in answers.items() if not ok]
            axes = [i for i, ok in answers.items() if not ok]
            if not axes:
                return []
            cycle.stopping(master.collect())
            cycle.finish()
        return axes

    def recover_or_raise(self, exc: SafetyStop, interrupt: Interrupt, trials_left: bool,
                         start: Callable[[], np.ndarray]) -> None:
        """Recover from ``exc`` (again if a recovery is itself stopped) while attempts are left
        and a trial is left to go on with; else raise the last cause. ``start()``: the joint
        angles (rad) to move back to. Raises :class:`RecoveryRefused` (its quick stop done)
        when the quick stop is not confirmed."""
        cause = exc
        while True:
            if interrupt.count or self.tried >= self.attempts or not trials_left:
                raise cause
            self.tried += 1
            try:
                self._recover(str(cause), start(), interrupt)
                return
            except RecoveryRefused as refused:
                self.say(f"  recovery refused: {refused}")
                raise
            except SafetyStop as again:
                self.say(f"  recovery stopped: {again}")
                cause = again

    def _recover(self, cause: str, q_start: np.ndarray, interrupt: Interrupt) -> None:
        """Quick stop to rest (not confirmed: :class:`RecoveryRefused`, nothing reset),
        recommission every node (reset, identify, commission, start), enable with the faults
        reset, and move back to ``q_start``."""
        master, now = self.cycle.master, self.cycle.master.clock.now_ns
        stopped_s = now() * 1e-9
        why = self._halt()
        if why is not None:
            raise RecoveryRefused(cause, why, stopped_s)
        halted_s = now() * 1e-9
        self.cycle.stopping(master.collect())  # the quick stop's last cycle: the log misses none
        self.say(f"  recovering from: {cause}")
        try:
            master.configure()
            master.activate()
            master.enable_all(reset_faults=True, each_cycle=self.enabling)
        except HilError as exc:
            raise SafetyStop(f"recovery from ({cause}) failed: {exc}") from exc
        move_to_start(self.cycle, q_start, self.say, interrupt)
        self.done.append(Recovery(cause, stopped_s, halted_s, now() * 1e-9))
        self.say(f"  recovered; the next trial starts at {now() * 1e-9:.3f} s")
