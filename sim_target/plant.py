"""The plant interface seen by the virtual drives (a plant, a robot plant), and the ``ideal``
plant."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from drivers.canopen.cia402 import Mode


@dataclass
class AxisCommand:
    """What one drive asks of its motor in this step.

    ``mode`` selects the setpoint that is followed: CSP ``position`` (+ ``velocity`` as
    feedforward), CSV ``velocity``, CST ``torque``. ``powered`` False means the power stage is
    off: the holding brake is applied and the axis is held where it is.
    """

    mode: Mode = Mode.CSP
    powered: bool = False
    position: float = 0.0  # rad, motor
    velocity: float = 0.0  # rad/s, motor
    torque: float = 0.0  # N·m, motor


@dataclass
class AxisState:
    position: float = 0.0  # rad, motor
    velocity: float = 0.0  # rad/s, motor
    torque: float = 0.0  # N·m, motor (what the motor produces)


class Plant(Protocol):
    """Mechanics behind the drives of one cabinet, stepped once per SYNC for all axes together
    (a robot couples its axes). Quantities are on the motor side in SI units: angle (rad),
    velocity (rad/s), torque (N·m); the drives convert to and from wire units (counts,
    counts/s, per mille of rated torque).

    ``torque_driven`` plants take only torque: the drives then close their own position and
    velocity loops (``sim_target.servo``) and send every command as CST torque.
    """

    n_axes: int
    torque_driven: bool

    def step(self, commands: Sequence[AxisCommand], dt: float) -> None:
        """Advance by ``dt`` s under ``commands`` (one per axis)."""

    def state(self, axis: int) -> AxisState:
        """The axis' motor-side state after the last step."""


@dataclass(frozen=True)
class TcpPose:
    """The true tool centre point: position (3,) m, world frame, and rotation matrix (3, 3)."""

    position: np.ndarray
    rotation: np.ndarray


class RobotPlant(Plant, Protocol):
    """A plant that is a robot arm: its true TCP pose, and torques from outside on its links.

    ``external_torque``: (n_joints,) N·m, link side, added to every step's joint torques until
    changed (fault injection: a collision; NaN: a diverging physics). ``peak_torque``:
    (n_joints,) N·m, motor side, what each motor can give (the torque limit of a drive that
    has no 0x6072).
    """

    external_torque: np.ndarray
    peak_torque: np.ndarray

    def tcp_truth(self) -> TcpPose:
        """The true TCP pose after the last step (the caller's own arrays)."""


class IdealPlant:
    """Axes that follow their command exactly (the ``ideal`` plant).

    CSP: the motor is where the target says, velocity is the finite difference of the targets.
    CSV: the motor moves at the target velocity. In CSP and CSV the motor speed is limited to
    ``max_velocities`` (rad/s, motor side): a target it cannot reach in one step is followed at
    that speed, which is what makes a following error possible. CST: a rigid inertia (motor side,
    kg·m²) is accelerated by the commanded torque, no friction, no gravity. Unpowered axes are
    held by their brake (velocity 0).

    With ``torque_driven`` (the ``inertia`` plant) every axis is the CST case: the drives' own
    loops turn CSP/CSV setpoints into torque, as they do for the MuJoCo plant.
    """

    def __init__(self, inertias: Sequence[float], max_velocities: Sequence[float], *,
                 torque_driven: bool = False) -> None:
        if any(j <= 0 for j in inertias) or any(v <= 0 for v in max_velocities):
            raise ValueError("ideal plant inertias (kg·m²) and speed limits (rad/s) must be > 0")
        self.n_axes = len(inertias)
        self.torque_driven = torque_driven
        self._inertia = list(inertias)
        self._vmax = list(max_velocities)
        self._state = [AxisState() for _ in inertias]

    def set_position(self, axis: int, position: float) -> None:
        """Place an axis (rad, motor side), at rest; for tests and start poses."""
        self._state[axis] = AxisState(position, 0.0, 0.0)

    def step(self, commands: Sequence[AxisCommand], dt: float) -> None:
        for s, c, inertia, vmax in zip(self._state, commands, self._inertia, self._vmax,
                                       strict=True):
            if not c.powered:
                s.velocity, s.torque = 0.0, 0.0
            elif c.mode == Mode.CSP:
                s.velocity = max(-vmax, min(vmax, (c.position - s.position) / dt))
                s.position, s.torque = s.position + s.velocity * dt, 0.0
            elif c.mode == Mode.CSV:
                s.velocity, s.torque = max(-vmax, min(vmax, c.velocity)), 0.0
                s.position += s.velocity * dt
            else:  # CST: semi-implicit Euler on J * a = tau
                s.torque = c.torque
                s.velocity += c.torque / inertia * dt
                s.position += s.velocity * dt

    def state(self, axis: int) -> AxisState:
        return self._state[axis]
