"""A session's checks of its registration: the tracker it is for, and the quick check at rest.

:func:`check_tracker_id`, once the drives are enabled and before anything moves: the stream
must carry only the sender id the registration is for. :func:`check_registration`, at rest at
the calibration pose before the calibration: the tracker's TCP against where the registration
puts it (``TrackerFrame.expected_tcp``); farther than the bound, the tracker or the robot moved
since it was registered. Both stop the session with SafetyStop. Design notes:
docs/tracker-registration.md.
"""

from __future__ import annotations

from collections.abc import Callable, Set

import numpy as np

from hil.cycle import ControlCycle, Measured
from hil.session_setup import PreparedSession
from hil.supervisor import SafetyStop
from hil.tracker_frame import TrackerFrame

#: The quick check waits up to this many averaging windows for valid tracker estimates (a
#: free-running tracker's clock may still be settling).
CHECK_PATIENCE = 5
#: How long the quick check holds before it averages (s): the move to the start ended in a
#: 0.5 s hold already, and its bound (1 mm) is far above what stick-slip at rest moves.
CHECK_SETTLE_S = 0.3


def check_tracker_id(session: PreparedSession, senders: Set[int]) -> None:
    """Stop when the stream carried a tracker (sender id) other than the one registered."""
    other = sorted(set(senders) - {session.tracker_id})
    if other:
        raise SafetyStop(f"the tracker stream carries sender id {', '.join(map(str, other))}, "
                         f"the registration {session.options.registration} is for "
                         f"{session.registration.tracker}: register this tracker (hil tracker "
                         "register), or filter the stream")


def measure_registration(session: PreparedSession, cycle: ControlCycle, frame: TrackerFrame,
                         hold: Callable[[], Measured], dt: float) -> float:
    """Hold at rest (``hold``: one cycle at the calibration pose) for ``CHECK_SETTLE_S``,
    average the calibration's ``average_s`` of valid estimates and the encoders, and return how
    far (m) the tracker sees the TCP from where the registration puts it."""
    cal = session.options.experiment.calibration
    settle, average = round(CHECK_SETTLE_S / dt), max(1, round(cal.average_s / dt))
    seen: list[np.ndarray] = []
    angles: list[np.ndarray] = []
    limit = settle + CHECK_PATIENCE * average
    for k in range(limit):
        m = hold()
        if k >= settle and m.x is not None:
            seen.append(m.x)
            angles.append(m.q)
            if len(seen) == average:
                break
    check_tracker_id(session, cycle.senders)
    if len(seen) < average:
        raise SafetyStop(f"registration check: the tracker gave a valid estimate in only "
                         f"{len(seen)} of {limit - settle} cycles at rest; check the beam and "
                         "the tracker stream")
    return float(np.linalg.norm(np.mean(seen, axis=0)
                                - frame.expected_tcp(np.mean(angles, axis=0))))


def judge_registration(session: PreparedSession, distance: float) -> None:
    """Say the check's ``distance`` (m), or stop the session when it is over the bound
    (``registration_check_m``, or 3 × the registration's largest residual if more)."""
    cal = session.options.experiment.calibration
    record = session.registration
    bound = max(session.options.registration_check_m, 3.0 * record.registration.max)
    text = (f"registration check at λ = {cal.lam:g}: the tracker sees the TCP "
            f"{distance * 1e3:.3f} mm from where the registration of "
            f"{record.date:%Y-%m-%d %H:%M} UTC puts it (bound {bound * 1e3:.3f} mm)")
    if distance > bound:
        raise SafetyStop(f"{text}: the tracker or the robot moved since; register again "
                         "(hil tracker register)")
    session.say(text)
