"""Tracker registration: the tracker ← base transform and the reflector's offset from the TCP.

A laser tracker measures the reflector in its own frame. At joint pose q_i, with the model's
TCP at (p_i, Q_i) in the base frame (nominal kinematics, ``hil.nominal``), it sees

    m_i = R · (p_i + Q_i · o) + t + noise

with (R, t) the tracker ← base transform and o the reflector's offset from the model's TCP, in
the TCP frame's axes. ``register`` solves for (R, t, o) by least squares, with the residual per
pose, the parameters' covariance and the refusals of a set that cannot give a trustworthy
answer; ``write_registration``/``read_registration`` keep it in a TOML file; ``to_base`` and
``tcp_from_reflector`` apply it to tracker samples. Units: m, rad; poses (n, n_joints) rad,
points (..., 3) m.

Design notes: docs/tracker-registration.md.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.errors import ConfigError, HilError
from drivers.tomlfile import numbers, only_keys, read_toml
from hil.nominal import NominalModel

#: Poses a solve needs: 9 unknowns, 3 equations per pose, and 3n − 9 ≥ 9 degrees of freedom
#: left for the residual-based noise estimate.
MIN_POSES = 6
#: Largest condition number of the column-scaled Jacobian a set may have (docs: Numbers).
MAX_CONDITION = 30.0
FORMAT_VERSION = 1
#: The nine parameters in the order of ``Registration.covariance``.
PARAMETERS = ("rotation x", "rotation y", "rotation z", "translation x", "translation y",
              "translation z", "offset x", "offset y", "offset z")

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
    (3,) m: the reflector from the model's TCP, TCP-frame axes. ``poses`` (n, n_joints) rad and
    ``measurements`` (n, 3) m (tracker frame) are the input; ``residuals`` (n, 3) m are
    measured − predicted, tracker axes. ``covariance`` (9, 9): σ²(JᵀJ)⁻¹ over ``PARAMETERS``
    (rotation as a small rotation vector δφ, rad, base axes: R̂ = R·exp([δφ]×)),
    σ² = Σ‖r_i‖² / (3n − 9). ``condition``: of the column-scaled Jacobian at the solution.
    """

    rotation: np.ndarray
    translation: np.ndarray
    offset: np.ndarray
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


# -- the solve ------------------------------------------------------------------------------

def default_poses() -> np.ndarray:
    """The default pose set (12, 6) rad, inside the shipped robot's joint limits."""
    return np.radians(np.array(_DEFAULT_POSES_DEG))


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


def _jacobian(rotation: np.ndarray, points: np.ndarray, tcp_rotations: np.ndarray) -> np.ndarray:
    """d(prediction)/d(δφ, t, o) (3n, 9) at the base-frame reflector points (n, 3), for
    R̂ = R·exp([δφ]×): the rotation columns are −R·[x_i]×."""
    n = len(points)
    skew = np.zeros((n, 3, 3))
    skew[:, 0, 1], skew[:, 0, 2] = -points[:, 2], points[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = points[:, 2], -points[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = -points[:, 1], points[:, 0]
    jac = np.zeros((n, 3, 9))
    jac[:, :, 0:3] = -rotation @ skew
    jac[:, :, 3:6] = np.eye(3)
    jac[:, :, 6:9] = rotation @ tcp_rotations
    return jac.reshape(3 * n, 9)


def _condition(jac: np.ndarray) -> tuple[float, int]:
    """Condition number of ``jac`` with unit columns, and the parameter that dominates its
    weakest direction."""
    scaled = jac / np.linalg.norm(jac, axis=0)
    _, s, vt = np.linalg.svd(scaled, full_matrices=False)
    cond = math.inf if s[-1] <= s[0] * 1e-15 else float(s[0] / s[-1])
    return cond, int(np.argmax(np.abs(vt[-1])))


def _check_condition(jac: np.ndarray, max_condition: float) -> float:
    cond, weakest = _condition(jac)
    if not (math.isfinite(cond) and cond <= max_condition):
        raise RegistrationError(f"the pose set is badly conditioned: condition number "
                                f"{cond:.4g} > {max_condition:.4g} (weakest: "
                                f"{PARAMETERS[weakest]}); vary the flange orientation and "
                                f"spread the positions")
    return cond


def _kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) minimising Σ‖R·a_i + t − b_i‖² (points (n, 3))."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rotation = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return rotation, cb - rotation @ ca


def _poses(model: NominalModel, poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != model.n_joints or not np.all(np.isfinite(poses)):
        raise RegistrationError(f"poses must be finite, shape (n, {model.n_joints}); got "
                                f"shape {poses.shape}")
    n = len(poses)
    if n < MIN_POSES:
        raise RegistrationError(f"{n} poses; a registration needs at least {MIN_POSES} "
                                f"(9 unknowns, 3 equations per pose, and a noise estimate)")
    return poses


def check_pose_set(model: NominalModel, poses: np.ndarray, *,
                   max_condition: float = MAX_CONDITION) -> float:
    """The checks :func:`register` makes of a pose set before it sees a measurement (enough
    poses, its condition number): a set refused here is refused before anything moves.
    Returns the condition number (it depends on the pose set only, not on where the tracker
    stands). Raises RegistrationError as :func:`register` does."""
    poses = _poses(model, poses)
    frames = [model.fk(q) for q in poses]
    return _check_condition(_jacobian(np.eye(3), np.array([f[0] for f in frames]),
                                      np.array([f[1] for f in frames])), max_condition)


def register(model: NominalModel, poses: np.ndarray, measurements: Sequence[Any] | np.ndarray,
             *, max_residual: float | None = None,
             max_condition: float = MAX_CONDITION) -> Registration:
    """Solve for the tracker ← base transform and the reflector offset.

    Args:
        model: the nominal kinematics; its TCP frame is the one ``o`` is relative to.
        poses: (n, n_joints) rad, n ≥ ``MIN_POSES``.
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
    frames = [model.fk(q) for q in poses]
    p = np.array([f[0] for f in frames])
    q_rot = np.array([f[1] for f in frames])

    rotation, translation = _kabsch(p, meas)
    offset = np.zeros(3)
    _check_condition(_jacobian(rotation, p, q_rot), max_condition)

    def residual(rot: np.ndarray, t: np.ndarray, o: np.ndarray) -> np.ndarray:
        return meas - ((p + np.einsum("nij,j->ni", q_rot, o)) @ rot.T + t)

    r = residual(rotation, translation, offset)
    cost, damping = float(np.sum(r ** 2)), 1e-6
    for _ in range(50):
        jac = _jacobian(rotation, p + np.einsum("nij,j->ni", q_rot, offset), q_rot)
        jtj, jtr = jac.T @ jac, jac.T @ r.ravel()
        step = np.linalg.solve(jtj + damping * np.diag(np.diag(jtj)), jtr)
        rot_new = rotation @ Rotation.from_rotvec(step[0:3]).as_matrix()
        t_new, o_new = translation + step[3:6], offset + step[6:9]
        r_new = residual(rot_new, t_new, o_new)
        cost_new = float(np.sum(r_new ** 2))
        if cost_new <= cost:
            rotation, translation, offset, r, cost = rot_new, t_new, o_new, r_new, cost_new
            damping = max(damping / 10.0, 1e-12)
        else:
            damping *= 10.0
        if float(np.max(np.abs(step))) < 1e-10 or damping > 1e6:   # 0.1 nrad, 0.1 nm
            break
    u, _, vt = np.linalg.svd(rotation)
    rotation = u @ vt
    r = residual(rotation, translation, offset)
    cost = float(np.sum(r ** 2))
    jac = _jacobian(rotation, p + np.einsum("nij,j->ni", q_rot, offset), q_rot)
    cond = _check_condition(jac, max_condition)
    reg = Registration(rotation=rotation, translation=translation, offset=offset, poses=poses,
                       measurements=meas, residuals=r,
                       covariance=cost / (3 * n - 9) * np.linalg.inv(jac.T @ jac),
                       condition=cond)
    if max_residual is not None and reg.max > max_residual:
        worst = int(np.argmax(reg.residual_norms))
        raise RegistrationError(f"pose {worst}: residual {reg.max * 1e6:.1f} µm > the bound "
                                f"{max_residual * 1e6:.1f} µm (RMS over the set "
                                f"{reg.rms * 1e6:.1f} µm)", pose=worst)
    return reg


# -- applying it ----------------------------------------------------------------------------

def to_base(reg: Registration, points: np.ndarray) -> np.ndarray:
    """Tracker-frame points (..., 3) m → base frame (..., 3) m: x = Rᵀ·(m − t)."""
    return (np.asarray(points, dtype=float) - reg.translation) @ reg.rotation


def tcp_from_reflector(reg: Registration, reflector: np.ndarray,
                       tcp_rotation: np.ndarray) -> np.ndarray:
    """The model's TCP (..., 3) m from the reflector (..., 3) m, both in the base frame, given
    the TCP orientation (..., 3, 3) (e.g. from the nominal kinematics): x − Q·o."""
    return np.asarray(reflector, dtype=float) - np.einsum("...ij,j->...i", tcp_rotation,
                                                          reg.offset)


# -- the file -------------------------------------------------------------------------------

@dataclass(frozen=True)
class RegistrationFile:
    """A registration as kept on disk: for which tracker (serial or sender id) and when (UTC)."""

    registration: Registration
    tracker: str
    date: datetime

    def __post_init__(self) -> None:
        if not isinstance(self.tracker, str) or not self.tracker:
            raise RegistrationError(f"tracker must be a non-empty string, got {self.tracker!r}")
        if self.date.tzinfo is None:
            raise RegistrationError("date must carry its time zone (e.g. datetime.now(UTC))")


def _floats(values: Any) -> str:
    return "[" + ", ".join(repr(float(v)) for v in np.ravel(values)) + "]"


def dump_registration(record: RegistrationFile) -> str:
    """The TOML text of ``record``; ``read_registration`` reads it back."""
    reg = record.registration
    date = record.date.astimezone(UTC).isoformat().replace("+00:00", "Z")
    quat = Rotation.from_matrix(reg.rotation).as_quat(scalar_first=True)
    lines = [
        f"format = {FORMAT_VERSION}", f"date = {date}",
        f"tracker = {json.dumps(record.tracker, ensure_ascii=False)}",
        "", "[transform]   # tracker ← base: m = R·x + t",
        f"quaternion = {_floats(quat)}   # R as w, x, y, z",
        f"translation_m = {_floats(reg.translation)}",
        "", "[reflector]   # from the model's TCP, TCP axes",
        f"offset_m = {_floats(reg.offset)}",
        "", "[quality]",
        f"residual_rms_m = {reg.rms!r}", f"residual_max_m = {reg.max!r}",
        f"condition = {reg.condition!r}",
        f"sigma_rotation_rad = {_floats(reg.sigma_rotation)}",
        f"sigma_translation_m = {_floats(reg.sigma_translation)}",
        f"sigma_offset_m = {_floats(reg.sigma_offset)}",
        "covariance = [   # of PARAMETERS: rotation x y z (rad), translation, offset (m)",
        *(f"    {_floats(row)}," for row in reg.covariance), "]",
    ]
    for q, m, r in zip(reg.poses, reg.measurements, reg.residuals, strict=True):
        lines += ["", "[[pose]]", f"q_rad = {_floats(q)}", f"measured_m = {_floats(m)}",
                  f"residual_m = {_floats(r)}"]
    return "\n".join(lines) + "\n"


def write_registration(path: str | Path, record: RegistrationFile) -> None:
    """Write ``record`` to ``path`` (TOML)."""
    Path(path).write_text(dump_registration(record), encoding="utf-8")


_TOP = {"format", "date", "tracker", "transform", "reflector", "quality", "pose"}
_TABLES = {"transform": {"quaternion", "translation_m"}, "reflector": {"offset_m"},
           "quality": {"residual_rms_m", "residual_max_m", "condition", "sigma_rotation_rad",
                       "sigma_translation_m", "sigma_offset_m", "covariance"},
           "pose": {"q_rad", "measured_m", "residual_m"}}


def _table(raw: dict[str, Any], key: str, where: str) -> dict[str, Any]:
    value = raw.get(key)
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: [{key}] missing or not a table")
    only_keys(value, _TABLES[key], f"{where}: [{key}]")
    missing = sorted(_TABLES[key] - set(value))
    if missing:
        raise ConfigError(f"{where}: [{key}] lacks {missing[0]!r}")
    return value


def read_registration(path: str | Path) -> RegistrationFile:
    """Read and check a registration file.

    Raises:
        ConfigError: missing, not TOML, a key missing, unknown or out of range, a quaternion
            that is not unit, residuals that do not match the summary; one line naming the
            file and the key.
    """
    where = str(path)
    raw = read_toml(path, "registration file")
    only_keys(raw, _TOP, where)
    if raw.get("format") != FORMAT_VERSION:
        raise ConfigError(f"{where}: format = {raw.get('format')!r}; this reader knows "
                          f"{FORMAT_VERSION}")
    date, tracker = raw.get("date"), raw.get("tracker")
    if not isinstance(date, datetime) or date.tzinfo is None:
        raise ConfigError(f"{where}: date must be an ISO 8601 date-time with zone, got {date!r}")
    if not isinstance(tracker, str) or not tracker:
        raise ConfigError(f"{where}: tracker must be a non-empty string, got {tracker!r}")
    transform = _table(raw, "transform", where)
    quat = np.array(numbers(transform["quaternion"], 4, f"{where}: transform.quaternion"))
    if abs(float(np.linalg.norm(quat)) - 1.0) > 1e-9:
        raise ConfigError(f"{where}: transform.quaternion must be a unit [w, x, y, z] (norm "
                          f"{np.linalg.norm(quat):.12g})")
    translation = numbers(transform["translation_m"], 3, f"{where}: transform.translation_m")
    offset = numbers(_table(raw, "reflector", where)["offset_m"], 3, f"{where}: "
                     f"reflector.offset_m")
    quality = _table(raw, "quality", where)
    cov_raw = quality["covariance"]
    if not isinstance(cov_raw, list) or len(cov_raw) != 9:
        raise ConfigError(f"{where}: quality.covariance must be 9 rows of 9 numbers")
    covariance = np.array([numbers(row, 9, f"{where}: quality.covariance[{i}]")
                           for i, row in enumerate(cov_raw)])
    poses_raw = raw.get("pose")
    if not isinstance(poses_raw, list) or len(poses_raw) < MIN_POSES:
        raise ConfigError(f"{where}: needs at least {MIN_POSES} [[pose]] tables")
    rows = []
    for i, pose in enumerate(poses_raw):
        key = f"{where}: pose[{i}]"
        if not isinstance(pose, dict):
            raise ConfigError(f"{key} must be a table")
        only_keys(pose, _TABLES["pose"], key)
        q_raw = pose.get("q_rad")
        if not isinstance(q_raw, list) or not q_raw:
            raise ConfigError(f"{key}.q_rad must be a list of joint angles (rad), got {q_raw!r}")
        q = numbers(q_raw, len(q_raw), f"{key}.q_rad")
        rows.append((q, numbers(pose.get("measured_m"), 3, f"{key}.measured_m"),
                     numbers(pose.get("residual_m"), 3, f"{key}.residual_m")))
    if len({len(q) for q, _, _ in rows}) != 1:
        raise ConfigError(f"{where}: pose[*].q_rad must all have the same length")
    reg = Registration(rotation=Rotation.from_quat(quat / np.linalg.norm(quat),
                                                   scalar_first=True).as_matrix(),
                       translation=np.array(translation), offset=np.array(offset),
                       poses=np.array([q for q, _, _ in rows]),
                       measurements=np.array([m for _, m, _ in rows]),
                       residuals=np.array([r for _, _, r in rows]), covariance=covariance,
                       condition=float(numbers([quality["condition"]], 1,
                                               f"{where}: quality.condition")[0]))
    for name, stored, value in (("residual_rms_m", quality["residual_rms_m"], reg.rms),
                                ("residual_max_m", quality["residual_max_m"], reg.max)):
        number = numbers([stored], 1, f"{where}: quality.{name}")[0]
        if not math.isclose(number, value, rel_tol=1e-9, abs_tol=1e-12):
            raise ConfigError(f"{where}: quality.{name} = {number!r} does not match the "
                              f"per-pose residuals ({value!r})")
    return RegistrationFile(registration=reg, tracker=tracker, date=date)
