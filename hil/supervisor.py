"""The session's supervisor: what is checked every cycle, and the reaction to each finding.

| finding                                   | reaction                                        |
|-------------------------------------------|-------------------------------------------------|
| drive fault, EMCY (not 0x0000), heartbeat | quick stop of all axes; session ends, exit 1    |
| loss                                      |                                                 |
| a drive leaves NMT OPERATIONAL or reboots | quick stop of all axes; session ends, exit 1    |
| TPDOs missing ``missing_limit`` cycles in  | quick stop of all axes; session ends, exit 1    |
| a row                                     |                                                 |
| a lost or malformed TPDO (fewer in a row) | bridged: the last values are used; counted and  |
|                                           | noted (once per run of losses)                  |
| following error |q_ref − q| > limit        | quick stop of all axes; session ends, exit 1    |
| joint outside its limits (+ margin)       | quick stop of all axes; session ends, exit 1    |
| tracker estimate invalid                  | learning pauses for those intervals (no update),|
|                                           | the table stays applied; an event on change      |
| tracker datagrams or samples dropped      | counted; an event (at most every 0.1 s) with    |
| (malformed, foreign, duplicate, outlier)  | what was dropped and why                        |
| Ctrl-C / SIGTERM                          | λ̇ ramps down, drives disabled, session ends      |
| second Ctrl-C                             | quick stop of all axes                          |

Every finding is an :class:`Event` with its time and cause. A reaction that stops the robot
raises :class:`SafetyStop`; the session catches it, quick-stops and reports it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NoReturn

import numpy as np

from drivers.canopen.master import CycleReport
from drivers.errors import HilError


class SafetyStop(HilError):
    """The supervisor stopped the robot; the message is the cause."""


@dataclass(frozen=True)
class Event:
    """Something the session noted: time (s since start), kind, and text."""

    time_s: float
    kind: str
    text: str


@dataclass(frozen=True)
class SupervisorLimits:
    """Thresholds: following error (rad, per joint), cycles of missing TPDOs, joint-limit margin
    (rad, beyond the description's limits), tracker loss (s) before an event."""

    following_error: tuple[float, ...] = (0.02, 0.02, 0.02, 0.05, 0.05, 0.05)
    missing_limit: int = 3
    limit_margin: float = math.radians(0.5)
    tracker_event_s: float = 0.05


@dataclass
class Supervisor:
    """Per-cycle checks; ``events`` collects what was found, ``say`` shows it."""

    lower: np.ndarray
    upper: np.ndarray
    dt: float
    limits: SupervisorLimits = field(default_factory=SupervisorLimits)
    say: Callable[[str], None] = print
    events: list[Event] = field(default_factory=list)
    #: called with every event as it is noted (e.g. the session log)
    listeners: list[Callable[[Event], None]] = field(default_factory=list)
    missing_in_row: int = 0
    lost_tpdo_cycles: int = 0
    _tracker_bad: int = 0
    _tracker_reported: bool = False
    _drops: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._lower, self._upper = self.lower.tolist(), self.upper.tolist()

    def note(self, time_s: float, kind: str, text: str) -> None:
        event = Event(time_s, kind, text)
        self.events.append(event)
        self.say(f"  [{time_s:8.3f} s] {kind}: {text}")
        for listener in self.listeners:
            listener(event)

    def _stop(self, time_s: float, text: str) -> NoReturn:
        self.note(time_s, "fault", text)
        raise SafetyStop(text)

    def check_report(self, report: CycleReport, time_s: float) -> None:
        """Faults, EMCY, lost nodes, NMT state changes, missing and malformed TPDOs."""
        if report.faults:
            text = "; ".join(str(f) for f in report.faults)
            self._stop(time_s, text)
        if report.lost_nodes:
            text = (f"node(s) {', '.join(map(str, report.lost_nodes))} lost (no heartbeat or "
                    "node-guarding answer within its time)")
            self._stop(time_s, text)
        for event in report.events:
            # an EMCY that is not "error reset" (0x0000), before its statusword says FAULT (a
            # drive that left OPERATIONAL sends no more statuswords)
            if event.kind == "emcy" and event.code:
                self._stop(time_s, event.text)
            # the network words a state change "... OLD -> NEW"
            if event.kind == "bootup" or (event.kind == "nmt-state"
                                          and not event.text.endswith("-> OPERATIONAL")):
                self._stop(time_s, f"{event.text} during the session")
            if event.kind == "malformed":
                self.note(time_s, "bus", event.text)
        status = report.status
        if status.missing:
            self.lost_tpdo_cycles += 1
            self.missing_in_row += 1
            ids = ", ".join(f"0x{c:03X}" for c in status.missing)
            if self.missing_in_row >= self.limits.missing_limit:
                text = (f"TPDOs {ids} missing {self.missing_in_row} cycles in a row "
                        f"(limit {self.limits.missing_limit})")
                self._stop(time_s, text)
            if self.missing_in_row == 1:
                self.note(time_s, "bus", f"TPDOs {ids} missing: bridged with the last values "
                          f"(a stop after {self.limits.missing_limit} cycles in a row)")
        else:
            self.missing_in_row = 0

    def check_state(self, q: np.ndarray, q_ref: np.ndarray, time_s: float,
                    names: tuple[str, ...]) -> None:
        """Following error and joint limits (rad)."""
        err = np.abs(q_ref - q)
        m = self.limits.limit_margin
        following = self.limits.following_error
        # the common case, every joint well inside, in one pass of plain floats
        if all(e <= f for e, f in zip(err.tolist(), following, strict=True)) \
                and all(lo - m <= v <= hi + m for v, lo, hi in zip(
                    q.tolist(), self._lower, self._upper, strict=True)):
            return
        over = np.flatnonzero(err > np.asarray(following))
        out = np.flatnonzero((q < self.lower - m) | (q > self.upper + m))
        if over.size:
            j = int(over[0])
            self._stop(time_s, f"following error on {names[j]}: {math.degrees(err[j]):.3f}° "
                       f"(limit {math.degrees(self.limits.following_error[j]):.3f}°)")
        if out.size:
            j = int(out[0])
            self._stop(time_s, f"{names[j]} at {math.degrees(q[j]):.3f}° outside its limits "
                       f"[{math.degrees(self.lower[j]):.3f}, {math.degrees(self.upper[j]):.3f}]°")

    def check_drops(self, counts: dict[str, int], time_s: float) -> None:
        """What the tracker chain dropped (cumulative counts by reason, e.g. ``crc``,
        ``foreign_sender``, ``gated``): an event with what is new since the last call."""
        new = {k: v - self._drops.get(k, 0) for k, v in counts.items()
               if v > self._drops.get(k, 0)}
        self._drops = dict(counts)
        # one gated sample between two looks is the gate's false-alarm rate (1e-4 of a 1 kHz
        # stream: one in 10 s), not trouble
        if new == {"gated": 1}:
            return
        if new:
            what = ", ".join(f"{k} {v}" for k, v in new.items())
            self.note(time_s, "tracker", f"dropped (counted): {what}")

    def check_tracker(self, valid: bool, time_s: float, why: str = "") -> None:
        """Tracker trouble: learning pauses (the ILC skips invalid intervals); an event,
        with ``why`` the estimate is invalid (the resampler's status)."""
        if valid:
            if self._tracker_reported:
                self.note(time_s, "tracker", f"estimate valid again after "
                          f"{self._tracker_bad * self.dt:.3f} s; learning resumes")
            self._tracker_bad, self._tracker_reported = 0, False
            return
        self._tracker_bad += 1
        if not self._tracker_reported and self._tracker_bad * self.dt >= \
                self.limits.tracker_event_s:
            self._tracker_reported = True
            self.note(time_s, "tracker", f"estimate invalid ({why or 'no estimate'}); "
                      "learning paused, the table stays applied")
