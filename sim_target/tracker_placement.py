"""Where the virtual tracker stands in the cell, and where its reflector sits on the tool.

A real laser tracker measures in its own frame, and its reflector is never exactly at the model's
TCP. :class:`TrackerPlacement` says both for the virtual tracker: the tracker's origin and axes in
the robot's base frame, and the reflector's offset from the TCP in the TCP's axes. The tracker
then measures m = R_btᵀ·(x + Q·o − p_bt) (x, Q the TCP's true pose in the base frame) and sends
the probe's orientation as R_btᵀ·Q; ``hil tracker register`` finds R_btᵀ, −R_btᵀ·p_bt and o.
The arithmetic is plain float math on tuples (docs/virtual-tracker-float-math.md). Read from a
plant profile's ``[tracker]`` table (:func:`parse_placement`); design notes:
docs/tracker-registration.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.errors import ConfigError
from drivers.tomlfile import numbers, only_keys

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

IDENTITY_Q: Quat = (1.0, 0.0, 0.0, 0.0)
#: How far from 1 a quaternion's norm may be in a file (it is normalised then).
UNIT_TOLERANCE = 1e-6


def quat_multiply(a: Sequence[float], b: Sequence[float]) -> Quat:
    """The Hamilton product a ⊗ b of two quaternions ``(w, x, y, z)``."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)


def quat_to_matrix(q: Sequence[float]) -> tuple[Vec3, Vec3, Vec3]:
    """The rotation matrix (rows) of a unit quaternion ``(w, x, y, z)``."""
    w, x, y, z = q
    return ((1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)),
            (2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)),
            (2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)))


def matrix_to_quat(r: np.ndarray) -> Quat:
    """The unit quaternion ``(w, x, y, z)``, w ≥ 0, of a rotation matrix (3, 3) (Shepperd's
    method: the largest of the four squares first, so it never divides by a small number)."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = np.asarray(r, dtype=float).tolist()
    trace = m00 + m11 + m22
    if trace >= max(m00, m11, m22):
        s = 2.0 * math.sqrt(1.0 + trace)
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 >= m11 and m00 >= m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 >= m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    norm = math.sqrt(sum(v * v for v in q))
    sign = 1.0 if q[0] >= 0.0 else -1.0
    return (sign * q[0] / norm, sign * q[1] / norm, sign * q[2] / norm, sign * q[3] / norm)


def rpy_quat(roll: float, pitch: float, yaw: float) -> Quat:
    """The quaternion of R = Rz(yaw)·Ry(pitch)·Rx(roll) (rad): roll, pitch, yaw about the fixed
    x, y, z axes, in that order (the URDF convention)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


@dataclass(frozen=True)
class TrackerPlacement:
    """The virtual tracker's pose in the cell and its reflector on the tool.

    Attributes:
        position_m: the tracker's origin in the robot's base frame (m), ``(3,)``.
        orientation: the tracker's axes in the base frame, a unit quaternion ``(w, x, y, z)``
            of base ← tracker.
        reflector_offset_m: the reflector from the model's TCP, in the TCP's axes (m), ``(3,)``.

    The default (origin, identity, no offset) is a tracker that measures the TCP in the base
    frame; a plant profile without a ``[tracker]`` table has :data:`CELL` instead.
    """

    position_m: Vec3 = (0.0, 0.0, 0.0)
    orientation: Quat = IDENTITY_Q
    reflector_offset_m: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for key, value, n in (("position_m", self.position_m, 3),
                              ("orientation", self.orientation, 4),
                              ("reflector_offset_m", self.reflector_offset_m, 3)):
            if len(value) != n or not all(math.isfinite(float(v)) for v in value):
                raise ConfigError(f"tracker placement: {key} = {value!r}; allowed: {n} finite "
                                  "numbers")
        norm = math.sqrt(sum(float(v) ** 2 for v in self.orientation))
        if abs(norm - 1.0) > 1e-9:
            raise ConfigError(f"tracker placement: orientation {self.orientation!r} is not a "
                              f"unit quaternion (norm {norm:.12g})")

    @property
    def is_identity(self) -> bool:
        """The tracker measures the TCP in the base frame (the default placement)."""
        return (tuple(self.position_m) == (0.0, 0.0, 0.0)
                and tuple(self.orientation) == IDENTITY_Q
                and tuple(self.reflector_offset_m) == (0.0, 0.0, 0.0))

    def tracker_from_base(self) -> tuple[np.ndarray, np.ndarray]:
        """(R (3, 3), t (3,) m) of tracker ← base, m = R·x + t: what a registration finds
        (``hil.registration``)."""
        r_bt = np.array(quat_to_matrix(self.orientation))
        return r_bt.T, -r_bt.T @ np.array(self.position_m, dtype=float)


#: Where a plant profile without a ``[tracker]`` table puts the tracker: 3 m from the base,
#: turned 30° about z and tilted by 1° and −2°, the reflector 2, −3 and 4 mm off the TCP. Every
#: embedded session goes through a registration.
CELL = TrackerPlacement((2.6, 1.5, 0.5), rpy_quat(math.radians(1.0), math.radians(-2.0),
                                                  math.radians(30.0)), (0.002, -0.003, 0.004))


class Placer:
    """A placement's arithmetic, once per observation: the TCP's true pose (base frame) to the
    reflector's position and the probe's orientation in the tracker's frame."""

    def __init__(self, placement: TrackerPlacement) -> None:
        self.identity = placement.is_identity
        px, py, pz = (float(v) for v in placement.position_m)
        self._p = (px, py, pz)
        self._r_tb = tuple(zip(*quat_to_matrix(placement.orientation), strict=True))  # R_btᵀ
        w, x, y, z = (float(v) for v in placement.orientation)
        self._q_tb = (w, -x, -y, -z)
        ox, oy, oz = (float(v) for v in placement.reflector_offset_m)
        self._o = (ox, oy, oz)
        self.has_offset = self._o != (0.0, 0.0, 0.0)

    def to_tracker(self, position: Vec3, orientation: Sequence[float] | None) -> tuple[Vec3, Quat]:
        """The reflector (m) and the probe's orientation (unit quaternion) in the tracker frame,
        of the TCP at ``position`` (m) with ``orientation`` (unit quaternion, base ← TCP;
        None: the base's axes)."""
        x, y, z = position
        if self.has_offset:
            ox, oy, oz = self._o
            if orientation is None:
                x, y, z = x + ox, y + oy, z + oz
            else:
                (a, b, c), (d, e, f), (g, h, i) = quat_to_matrix(orientation)
                x, y, z = (x + a * ox + b * oy + c * oz, y + d * ox + e * oy + f * oz,
                           z + g * ox + h * oy + i * oz)
        px, py, pz = self._p
        dx, dy, dz = x - px, y - py, z - pz
        (a, b, c), (d, e, f), (g, h, i) = self._r_tb
        m = (a * dx + b * dy + c * dz, d * dx + e * dy + f * dz, g * dx + h * dy + i * dz)
        q = quat_multiply(self._q_tb, orientation if orientation is not None else IDENTITY_Q)
        return m, q


def parse_placement(raw: Any, where: str) -> TrackerPlacement:
    """A ``[tracker]`` table: ``position_m = [x, y, z]`` (the tracker's origin in the base
    frame, m), its orientation as ``rpy_deg = [roll, pitch, yaw]`` (about the fixed x, y, z
    axes, Rz·Ry·Rx) or ``quaternion = [w, x, y, z]`` (unit within 1e-6, normalised; base ←
    tracker), ``reflector_offset_m = [x, y, z]`` (from the model's TCP, TCP axes, m). Every key
    is optional (default: the origin, identity, no offset); ConfigError naming the key. No
    table (None): :data:`CELL`."""
    if raw is None:
        return CELL
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{where}: [tracker] must be a table")
    here = f"{where}: [tracker]"
    only_keys(raw, {"position_m", "rpy_deg", "quaternion", "reflector_offset_m"}, here)
    if "rpy_deg" in raw and "quaternion" in raw:
        raise ConfigError(f"{here}: give the orientation as rpy_deg or as quaternion, not both")
    position = numbers(raw.get("position_m", [0.0, 0.0, 0.0]), 3, f"{here} position_m")
    offset = numbers(raw.get("reflector_offset_m", [0.0, 0.0, 0.0]), 3,
                     f"{here} reflector_offset_m")
    if any(abs(v) > 1.0 for v in offset):
        raise ConfigError(f"{here} reflector_offset_m = {list(offset)}: each component must be "
                          "within ±1 m of the TCP (it is in metres)")
    orientation = IDENTITY_Q
    if "rpy_deg" in raw:
        roll, pitch, yaw = numbers(raw["rpy_deg"], 3, f"{here} rpy_deg")
        orientation = rpy_quat(math.radians(roll), math.radians(pitch), math.radians(yaw))
    elif "quaternion" in raw:
        w, x, y, z = numbers(raw["quaternion"], 4, f"{here} quaternion")
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        if abs(norm - 1.0) > UNIT_TOLERANCE:
            raise ConfigError(f"{here} quaternion = {[w, x, y, z]} must be a unit [w, x, y, z] "
                              f"(norm {norm:.9g}, allowed 1 ± {UNIT_TOLERANCE:g})")
        orientation = (w / norm, x / norm, y / norm, z / norm)
    return TrackerPlacement((position[0], position[1], position[2]), orientation,
                            (offset[0], offset[1], offset[2]))
