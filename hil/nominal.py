"""The controller's nominal model: rigid-body dynamics and kinematics of the robot description.

Equations (1)–(3) and (5)–(6) of the paper on the nominal robot, with Pinocchio:

- ``fk(q)``: TCP position x = f(q) and orientation (2);
- ``jacobian(q)``: the geometric Jacobian of the TCP (3), rows (v, ω) in the world frame;
- ``mass_matrix(q)`` M(q), ``bias(q, q̇)`` = C(q, q̇) q̇ + g(q), ``gravity(q)`` g(q);
- ``rnea(q, q̇, q̈)`` = M q̈ + C q̇ + g: the computed torque τ_m of (5) is one call;
- ``friction_feedforward(q̇_r)`` = K_v q̇_r + K_c sign(q̇_r), the friction feedforward (6).

The reflected rotor inertias are Pinocchio's armature: docs/nominal-rotor-inertia-as-armature.md.
Units: rad, rad/s, rad/s², N·m, m; arrays are float64 of shape (n,) = (n_joints,) unless stated.
The base frame of the description is the world frame. A ``NominalModel`` owns one Pinocchio
``Data`` workspace: use one instance per thread.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from drivers.errors import ConfigError
from hil.model.description import RobotDescription
from hil.model.urdf import to_urdf

TCP_FRAME = "tcp"
FLANGE_FRAME = "flange"


class NominalModel:
    """Pinocchio model of ``robot`` (its rigid URDF plus the drives' armature).

    Args:
        robot: the robot description (SI units).
        payload: include the description's nominal payload.
        armature: add J_m·N² (kg·m², link side) of each drive as armature.
    """

    def __init__(self, robot: RobotDescription, *, payload: bool = True,
                 armature: bool = True) -> None:
        self.robot = robot
        try:
            model = pin.buildModelFromXML(to_urdf(robot, payload=payload))
        except (RuntimeError, ValueError) as exc:
            raise ConfigError(f"{robot.source or robot.name}: Pinocchio refused the URDF: "
                              f"{exc}") from exc
        names = tuple(model.names)[1:]
        if names != robot.joint_names or model.nq != robot.n_joints \
                or model.nv != robot.n_joints:
            raise ConfigError(f"{robot.source or robot.name}: Pinocchio joints {names} "
                              f"(nq {model.nq}, nv {model.nv}) do not match the description's "
                              f"{robot.joint_names}")
        model.gravity.linear = np.asarray(robot.gravity, dtype=float)
        model.armature = robot.armature if armature else np.zeros(robot.n_joints)
        self.model = model
        self.data = model.createData()
        self.tcp_id = model.getFrameId(TCP_FRAME)
        self.flange_id = model.getFrameId(FLANGE_FRAME)

    @property
    def n_joints(self) -> int:
        return int(self.model.nv)

    def _q(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.model.nq,):
            raise ValueError(f"expected shape ({self.model.nq},), got {q.shape}")
        return q

    def fk(self, q: np.ndarray, frame: str = TCP_FRAME) -> tuple[np.ndarray, np.ndarray]:
        """Pose of ``frame`` (default the TCP) in the world: position (3,) in m, rotation (3, 3)
        whose columns are the frame's axes in world coordinates."""
        fid = self.tcp_id if frame == TCP_FRAME else self.model.getFrameId(frame)
        pin.framesForwardKinematics(self.model, self.data, self._q(q))
        placement = self.data.oMf[fid]
        return placement.translation.copy(), placement.rotation.copy()

    def tcp_rotation(self, q: np.ndarray) -> np.ndarray:
        """The TCP's rotation (3, 3) in the world at ``q`` (the cycle's cheaper half of
        :meth:`fk`: joint placements and the one frame, no copies of the position)."""
        pin.forwardKinematics(self.model, self.data, self._q(q))
        return np.asarray(pin.updateFramePlacement(self.model, self.data, self.tcp_id).rotation)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """TCP Jacobian (6, n): rows (ẋ, ẏ, ż) in m/s and (ω_x, ω_y, ω_z) in rad/s per rad/s of
        each joint, at the TCP, with world axes (``LOCAL_WORLD_ALIGNED``). Rows 0:3 are J_v."""
        return pin.computeFrameJacobian(self.model, self.data, self._q(q), self.tcp_id,
                                        pin.LOCAL_WORLD_ALIGNED).copy()

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space mass matrix M(q) (n, n) in kg·m², symmetric, armature included."""
        upper = np.triu(pin.crba(self.model, self.data, self._q(q)))
        return upper + np.triu(upper, 1).T

    def bias(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Bias torques C(q, q̇) q̇ + g(q) (n,) in N·m (Pinocchio's nonlinear effects)."""
        return pin.nonLinearEffects(self.model, self.data, self._q(q), self._q(qd)).copy()

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torques g(q) (n,) in N·m."""
        return pin.computeGeneralizedGravity(self.model, self.data, self._q(q)).copy()

    def rnea(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Inverse dynamics M(q) q̈ + C(q, q̇) q̇ + g(q) (n,) in N·m, armature included."""
        return pin.rnea(self.model, self.data, self._q(q), self._q(qd), self._q(qdd)).copy()

    def friction_feedforward(self, qd_r: np.ndarray) -> np.ndarray:
        """Friction feedforward (6) of the paper, K_v q̇_r + K_c sign(q̇_r) (n,) in N·m, from the
        description's nominal viscous (N·m·s/rad) and Coulomb (N·m) coefficients."""
        qd_r = self._q(qd_r)
        return self.robot.viscous * qd_r + self.robot.coulomb * np.sign(qd_r)
