"""Tracker registration: the tracker ← base transform, the reflector's offset from the TCP, and
how much the joints sag under gravity.

A laser tracker measures the reflector in its own frame. At rest at encoder angles q_i the
links stand at θ_i = q_i − c·K⁻¹·g(q_i): the gears deflect under the nominal gravity torques
g (``hil.nominal``) through the description's stiffness K, scaled by one factor c (1: as the
description says; 0: a rigid arm; the payload and stiffness a real arm has make it differ).
With the model's TCP at (p, Q)(θ_i) in the base frame, the tracker sees

    m_i = R · (p(θ_i) + Q(θ_i) · o) + t + noise

with (R, t) the tracker ← base transform and o the reflector's offset from the model's TCP, in
the TCP frame's axes. ``register`` solves for (R, t, o, c) by least squares, with the residual
per pose, the parameters' covariance and the refusals of a set that cannot give a trustworthy
answer; ``hil.tracker_frame`` applies it on the cycle; the file is ``hil.registration_file``.
Units: m, rad; poses (n, n_joints) rad, points (..., 3) m.

Design notes: docs/tracker-registration.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.errors import HilError
from hil.nominal import NominalModel

#: Poses a solve needs: 10 unknowns, 3 equations per pose, and 3n − 10 ≥ 8 degrees of freedom
#: left for the residual-based noise estimate.
MIN_POSES = 6
#: Largest condition number of the column-scaled Jacobian a set may have (docs: Numbers).
MAX_CONDITION = 30.0
#: The ten parameters in the order of ``Registration.covariance``.
PARAMETERS = ("rotation x", "rotation y", "rotation z", "translation x", "translation y",
              "translation z", "offset x", "offset y", "offset z", "compliance scale")
N_PARAMETERS = len(PARAMETERS)

#: Default pose set (deg), j1..j6: positions over the workspace, the flange turned about all
#: three of its axes (docs/tracker-registration.md).
_DEFAULT_POSES_DEG = (
    (25, 54, -73, -134, 27, 128),
    (17, 51, -78, 122, 5, 45),
    (-3, 50, -63, 86, 61, -70),
    (-89, 44, -105, -85, 98, -149),
    (88, 22, -82, -134, -95, -71),
    (-82, 23, -45, 136, 41, -45),
    (-28, 54, -88, 120, 93, 144),
    (-88, 24, -125, 137, -67, -66),
    (88, 35, -57, -51, -87, 82),
    (78, 50, -71, 53, 48, 27),
    (-8, 35, -97, 106, -21, -70),
    (-74, 11, -78, -101, 43, 57),
)
#: Compact pose set (deg): eight poses in front of the robot, 19 s of moves at the session's
#: joint speed, condition number 8.2 (docs/tracker-registration.md): the embedded rig's.
_COMPACT_POSES_DEG = (
    (31, 48, -53, -26, 10, 21),
    (24, 52, -58, -26, 18, 24),
    (-6, 53, -69, 2, 48, 13),
    (-21, 43, -88, -19, 61, -8),
    (-37, 44, -85, -36, 46, -25),
    (-24, 34, -72, -49, 47, -39),
    (-14, 21, -59, -39, 48, -51),
    (23, -17, -20, 0, 28, -14),
)
#: The pose sets by name (``hil tracker register --poses NAME``).
POSE_SETS = ("default", "compact")


class RegistrationError(HilError, ValueError):
    """A pose set or its measurements cannot give a registration (the message names the pose
    and the number). ``pose`` is the index of the pose concerned, or None for the whole set."""

    def __init__(self, message: str, *, pose: int | None = None) -> None:
        super().__init__(message)
        self.pose = pose


@dataclass(frozen=True)
class Registration:
    """A solved registration.

    ``rotation`` (3, 3) and ``translation`` (3,) m: tracker ← base, m = R·x + t. ``offset``
    (3,) m: the reflector from the model's TCP, TCP-frame axes. ``compliance``: c, the scale of
    the nominal gravity deflection K⁻¹·g(q). ``poses`` (n, n_joints) rad (encoders) and
    ``measurements`` (n, 3) m (tracker frame) are the input; ``residuals`` (n, 3) m are
    measured − predicted, tracker axes. ``covariance`` (10, 10): σ²(JᵀJ)⁻¹ over ``PARAMETERS``
    (rotation as a small rotation vector δφ, rad, base axes: R̂ = R·exp([δφ]×)),
    σ² = Σ‖r_i‖² / (3n − 10). ``condition``: of the column-scaled Jacobian at the solution.
    """

    rotation: np.ndarray
    translation: np.ndarray
    offset: np.ndarray
    compliance: float
    poses: np.ndarray
    measurements: np.ndarray
    residuals: np.ndarray
    covariance: np.ndarray
    condition: float

    def __post_init__(self) -> None:
        r = np.asarray(self.rotation, dtype=float)
        if r.shape != (3, 3) or not np.allclose(r.T @ r, np.eye(3), atol=1e-9) \
                or np.linalg.det(r) <= 0.0:
            raise RegistrationError("rotation must be a proper orthonormal (3, 3) matrix")
        if np.shape(self.covariance) != (N_PARAMETERS, N_PARAMETERS):
            raise RegistrationError(f"covariance must be ({N_PARAMETERS}, {N_PARAMETERS})")

    @property
    def residual_norms(self) -> np.ndarray:
        """‖r_i‖ per pose (n,), m."""
        return np.linalg.norm(self.residuals, axis=1)

    @property
    def rms(self) -> float:
        """RMS of the per-pose residual norms, m."""
        return float(np.sqrt(np.mean(self.residual_norms ** 2)))

    @property
    def max(self) -> float:
        """Largest per-pose residual norm, m."""
        return float(np.max(self.residual_norms))

    @property
    def sigma_rotation(self) -> np.ndarray:
        """1-σ of the rotation vector δφ (3,), rad, base axes."""
        return np.sqrt(np.diag(self.covariance)[0:3])

    @property
    def sigma_translation(self) -> np.ndarray:
        """1-σ of t (3,), m: the base origin as the tracker sees it."""
        return np.sqrt(np.diag(self.covariance)[3:6])

    @property
    def sigma_offset(self) -> np.ndarray:
        """1-σ of o (3,), m."""
        return np.sqrt(np.diag(self.covariance)[6:9])

    @property
    def sigma_compliance(self) -> float:
        """1-σ of c."""
        return float(np.sqrt(self.covariance[9, 9]))


# -- the model --------------------------------------------------------------------------------

def sag(model: NominalModel, q: np.ndarray) -> np.ndarray:
    """K⁻¹·g(q) (n,) rad: how far the nominal gravity torques deflect the description's gears
    at encoder angles ``q`` (rad); the links stand at q − c·sag."""
    return model.gravity(q) / model.robot.stiffness


def predict(model: NominalModel, reg: Registration, q: np.ndarray) -> np.ndarray:
    """Where the tracker should see the reflector (3,) m, tracker frame, with the arm at rest at
    encoder angles ``q`` (rad)."""
    p, rot = model.fk(np.asarray(q, dtype=float) - reg.compliance * sag(model, q))
    return np.asarray(reg.rotation @ (p + rot @ reg.offset) + reg.translation)


def _skew(v: np.ndarray) -> np.ndarray:
    """[v_i]× (n, 3, 3) of vectors (n, 3)."""
    s = np.zeros((len(v), 3, 3))
    s[:, 0, 1], s[:, 0, 2] = -v[:, 2], v[:, 1]
    s[:, 1, 0], s[:, 1, 2] = v[:, 2], -v[:, 0]
    s[:, 2, 0], s[:, 2, 1] = -v[:, 1], v[:, 0]
    return s


class _Poses:
    """The nominal kinematics at the link angles θ_i = q_i − c·sag_i of a pose set: TCP
    positions (n, 3), orientations (n, 3, 3) and the reflector's point Jacobian times −sag
    (n, 3): d(p + Q·o)/dc."""

    def __init__(self, model: NominalModel, poses: np.ndarray, compliance: float,
                 offset: np.ndarray) -> None:
        n = len(poses)
        self.p, self.rot, self.dc = np.empty((n, 3)), np.empty((n, 3, 3)), np.empty((n, 3))
        for i, q in enumerate(poses):
            d = sag(model, q)
            theta = q - compliance * d
            p, rot = model.fk(theta)
            jac = model.jacobian(theta)
            lever = rot @ offset  # the reflector from the TCP, base axes
            # the reflector point's velocity: J_v q̇ + ω × lever = (J_v − [lever]× J_ω) q̇
            point = jac[:3] - _skew(lever[None])[0] @ jac[3:]
            self.p[i], self.rot[i], self.dc[i] = p, rot, -(point @ d)

    def reflector(self, offset: np.ndarray) -> np.ndarray:
        """The reflector points (n, 3), base frame."""
        return self.p + np.einsum("nij,j->ni", self.rot, offset)


def _jacobian(rotation: np.ndarray, points: np.ndarray, at: _Poses) -> np.ndarray:
    """d(prediction)/d(δφ, t, o, c) (3n, 10) at the base-frame reflector points (n, 3), for
    R̂ = R·exp([δφ]×): the rotation columns are −R·[x_i]×."""
    n = len(points)
    jac = np.zeros((n, 3, N_PARAMETERS))
    jac[:, :, 0:3] = -rotation @ _skew(points)
    jac[:, :, 3:6] = np.eye(3)
    jac[:, :, 6:9] = rotation @ at.rot
    jac[:, :, 9] = at.dc @ rotation.T
    return jac.reshape(3 * n, N_PARAMETERS)


def _condition(jac: np.ndarray) -> tuple[float, int]:
    """Condition number of ``jac`` with unit columns, and the parameter that dominates its
    weakest direction."""
    norms = np.linalg.norm(jac, axis=0)
    if np.any(norms == 0.0):  # e.g. no gravity torque anywhere: c is not seen at all
        return math.inf, int(np.argmin(norms))
    _, s, vt = np.linalg.svd(jac / norms, full_matrices=False)
    cond = math.inf if s[-1] <= s[0] * 1e-15 else float(s[0] / s[-1])
    return cond, int(np.argmax(np.abs(vt[-1])))


def _check_condition(jac: np.ndarray, max_condition: float) -> float:
    cond, weakest = _condition(jac)
    if not (math.isfinite(cond) and cond <= max_condition):
        raise RegistrationError(f"the pose set is badly conditioned: condition number "
                                f"{cond:.4g} > {max_condition:.4g} (weakest: "
                                f"{PARAMETERS[weakest]}); vary the flange orientation, spread "
                                f"the positions and the arm's reach (its gravity load)")
    return cond


def _kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) minimising Σ‖R·a_i + t − b_i‖² (points (n, 3))."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rotation = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return rotation, cb - rotation @ ca


def _measurements(measurements: Sequence[Any] | np.ndarray, n: int) -> np.ndarray:
    if len(measurements) != n:
        raise RegistrationError(f"{len(measurements)} measurements for {n} poses")
    out = np.empty((n, 3))
    for i, m in enumerate(measurements):
        value = None if m is None else np.asarray(m, dtype=float)
        if value is None or value.shape != (3,) or not np.all(np.isfinite(value)):
            raise RegistrationError(f"pose {i}: no measurement ({m!r}; the tracker did not "
                                    f"see the reflector, a beam break?)", pose=i)
        out[i] = value
    return out


def _poses(model: NominalModel, poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != model.n_joints or not np.all(np.isfinite(poses)):
        raise RegistrationError(f"poses must be finite, shape (n, {model.n_joints}); got "
                                f"shape {poses.shape}")
    n = len(poses)
    if n < MIN_POSES:
        raise RegistrationError(f"{n} poses; a registration needs at least {MIN_POSES} "
                                f"({N_PARAMETERS} unknowns, 3 equations per pose, and a noise "
                                "estimate)")
    return poses


# -- the solve --------------------------------------------------------------------------------

def default_poses() -> np.ndarray:
    """The default pose set (12, 6) rad, inside the shipped robot's joint limits: over the
    whole workspace (about 290 s of moves at the session's joint speed)."""
    return np.radians(np.array(_DEFAULT_POSES_DEG))


def compact_poses() -> np.ndarray:
    """The compact pose set (8, 6) rad: in front of the robot, 19 s of moves; less spread, so
    a larger σ than the default set's for the same noise."""
    return np.radians(np.array(_COMPACT_POSES_DEG))


def check_pose_set(model: NominalModel, poses: np.ndarray, *,
                   max_condition: float = MAX_CONDITION) -> float:
    """The checks :func:`register` makes of a pose set before it sees a measurement (enough
    poses, its condition number at c = 1): a set refused here is refused before anything moves.
    Returns the condition number (it depends on the pose set only, not on where the tracker
    stands). Raises RegistrationError as :func:`register` does."""
    poses = _poses(model, poses)
    at = _Poses(model, poses, 1.0, np.zeros(3))
    return _check_condition(_jacobian(np.eye(3), at.p, at), max_condition)


def register(model: NominalModel, poses: np.ndarray, measurements: Sequence[Any] | np.ndarray,
             *, max_residual: float | None = None,
             max_condition: float = MAX_CONDITION) -> Registration:
    """Solve for the tracker ← base transform, the reflector offset and the compliance scale.

    Args:
        model: the nominal kinematics, gravity and stiffness; its TCP frame is the one ``o`` is
            relative to.
        poses: (n, n_joints) rad, the encoders at rest, n ≥ ``MIN_POSES``.
        measurements: n reflector positions (3,) m in the tracker frame, each at rest; None or
            NaN for a pose the tracker did not see.
        max_residual: refuse when a pose's residual norm exceeds this (m); None: no bound.
        max_condition: refuse a set whose column-scaled Jacobian is worse conditioned.

    Raises:
        RegistrationError: too few poses, a pose without measurement, a badly conditioned set,
            a residual over ``max_residual``; the message names the pose and the number.
    """
    poses = _poses(model, poses)
    n = len(poses)
    meas = _measurements(measurements, n)
    compliance, offset = 1.0, np.zeros(3)
    at = _Poses(model, poses, compliance, offset)
    rotation, translation = _kabsch(at.p, meas)
    _check_condition(_jacobian(rotation, at.p, at), max_condition)

    def residual(rot: np.ndarray, t: np.ndarray, o: np.ndarray, at: _Poses) -> np.ndarray:
        return meas - (at.reflector(o) @ rot.T + t)

    r = residual(rotation, translation, offset, at)
    cost, damping = float(np.sum(r ** 2)), 1e-6
    for _ in range(50):
        jac = _jacobian(rotation, at.reflector(offset), at)
        jtj, jtr = jac.T @ jac, jac.T @ r.ravel()
        step = np.linalg.solve(jtj + damping * np.diag(np.diag(jtj)), jtr)
        rot_new = rotation @ Rotation.from_rotvec(step[0:3]).as_matrix()
        t_new, o_new, c_new = translation + step[3:6], offset + step[6:9], compliance + step[9]
        at_new = _Poses(model, poses, c_new, o_new)
        r_new = residual(rot_new, t_new, o_new, at_new)
        cost_new = float(np.sum(r_new ** 2))
        if cost_new <= cost:
            rotation, translation, offset, compliance = rot_new, t_new, o_new, c_new
            at, r, cost = at_new, r_new, cost_new
            damping = max(damping / 10.0, 1e-12)
        else:
            damping *= 10.0
        # 0.1 nrad, 0.1 nm, 1e-10 of the nominal sag
        if float(np.max(np.abs(step))) < 1e-10 or damping > 1e6:
            break
    u, _, vt = np.linalg.svd(rotation)
    rotation = u @ vt
    r = residual(rotation, translation, offset, at)
    cost = float(np.sum(r ** 2))
    jac = _jacobian(rotation, at.reflector(offset), at)
    cond = _check_condition(jac, max_condition)
    reg = Registration(rotation=rotation, translation=translation, offset=offset,
                       compliance=float(compliance), poses=poses, measurements=meas,
                       residuals=r,
                       covariance=cost / (3 * n - N_PARAMETERS) * np.linalg.inv(jac.T @ jac),
                       condition=cond)
    if max_residual is not None and reg.max > max_residual:
        worst = int(np.argmax(reg.residual_norms))
        raise RegistrationError(f"pose {worst}: residual {reg.max * 1e6:.1f} µm > the bound "
                                f"{max_residual * 1e6:.1f} µm (RMS over the set "
                                f"{reg.rms * 1e6:.1f} µm)", pose=worst)
    return reg
