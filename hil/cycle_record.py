"""What one control cycle did, as the session log's ``/hil/cycle`` record carries it."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

import numpy as np


class Phase(IntEnum):
    """The cycles that belong to no trial. The log's ``trial`` field carries the trial index
    (0, 1, ...) in a trial's cycles and one of these negative values in the others."""

    CALIBRATION = -1  #: the static joint-offset calibration before trial 0
    ENABLING = -2  #: the drives are brought to OPERATION ENABLED, each axis held where it is
    QUICK_STOP = -3  #: the drives brake on their own after a stop; nothing is commanded
    #: a joint move to the path's start: before the calibration, and after a recovery
    TO_START = -4
    #: the registration's quick check, at rest at the calibration pose before the calibration
    CHECK = -5


class TcpPose(NamedTuple):
    """A TCP pose: position (3,) m and rotation matrix (3, 3), in the robot's base frame."""

    position: np.ndarray
    rotation: np.ndarray


@dataclass(slots=True)
class CycleRecord:
    """One cycle (SI units; joint arrays ``(n_joints,)``).

    Attributes:
        cycle: the master's cycle count at which the cycle's TPDOs were collected.
        time_ns: the controller's time of that collect (ns).
        trial: the trial index, or a :class:`Phase`.
        lam, lam_dot: path parameter λ and its rate λ̇ (trials/s).
        q_r: the reference incl. the calibration offsets (rad).
        q, qd: measured joint angles (rad) and speeds (rad/s), motor encoders, link side.
        command: torques (N·m, cascade in the controller) or setpoints (rad, in the drive).
        u: the ILC output (rad).
        e_q: the joint error the ILC learns from (rad).
        x_r: the reference TCP position (3,) m.
        x: the tracker's estimate (3,) m; None when it is invalid.
        learning: the ILC updated its table in this cycle.
        output: the ILC output was applied.
        overruns: real-time overruns of the master's clock so far.
        missing: TPDOs missing so far.
        truth: the true TCP pose, where the rig has a ground truth.
    """

    cycle: int
    time_ns: int
    trial: int
    lam: float
    lam_dot: float
    q_r: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    command: np.ndarray
    u: np.ndarray
    e_q: np.ndarray
    x_r: np.ndarray
    x: np.ndarray | None
    learning: bool
    output: bool
    overruns: int
    missing: int
    truth: TcpPose | None
