"""A registration applied on the cycle: the tracker's estimate into the base frame, the TCP from
the reflector, and where the registration expects the TCP at rest (the quick check).

The resampler filters the tracker's stream in the tracker's own frame (where its σ per axis
holds); once per cycle :meth:`TrackerFrame.tcp` maps the estimated reflector into the robot's
base, x = Rᵀ(m − t), and takes the reflector's offset off with the TCP's orientation at the
encoders, x_tcp = x − Q(q)·o. A rig's ground truth (the TCP as a perfect tracker
standing where the tracker stands sees it) goes through the same map (:meth:`TrackerFrame.pose`).
Units: m, rad. Design notes: docs/tracker-registration.md.
"""

from __future__ import annotations

import numpy as np

from hil.cycle_record import TcpPose
from hil.nominal import NominalModel
from hil.registration import Registration, sag


class TrackerFrame:
    """``registration`` applied with ``model``'s kinematics (its TCP frame is the offset's)."""

    def __init__(self, registration: Registration, model: NominalModel) -> None:
        self.registration = registration
        self.model = model
        self._rt = np.ascontiguousarray(registration.rotation.T)  # base ← tracker
        self._origin = -self._rt @ np.asarray(registration.translation, dtype=float)
        self._o = np.asarray(registration.offset, dtype=float)
        self._offset = bool(np.any(self._o != 0.0))

    def point(self, m: np.ndarray) -> np.ndarray:
        """A tracker-frame point (3,) m in the base frame (3,) m: Rᵀ·m − Rᵀ·t."""
        return np.asarray(self._rt @ m + self._origin)

    def tcp(self, reflector: np.ndarray, q: np.ndarray) -> np.ndarray:
        """The TCP (3,) m, base frame, from the ``reflector`` (3,) m, tracker frame, with the
        arm at encoder angles ``q`` (rad): the cycle's map."""
        x = self._rt @ reflector + self._origin
        if self._offset:
            x -= self.model.tcp_rotation(q) @ self._o
        return np.asarray(x)

    def pose(self, pose: TcpPose) -> TcpPose:
        """A TCP pose in the tracker frame as one in the base frame."""
        return TcpPose(self.point(pose.position), self._rt @ pose.rotation)

    def expected_tcp(self, q: np.ndarray) -> np.ndarray:
        """Where the registration's model puts the TCP (3,) m, base frame, with the arm at rest
        at encoder angles ``q`` (rad): the nominal kinematics at q − c·K⁻¹·g(q)."""
        q = np.asarray(q, dtype=float)
        c = self.registration.compliance
        return np.asarray(self.model.fk(q - c * sag(self.model, q))[0])
