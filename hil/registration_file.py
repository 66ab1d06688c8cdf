"""The registration file: a solved registration, for which tracker, measured when (TOML).

``write_registration``/``read_registration`` keep a :class:`hil.registration.Registration` with
the tracker it is for (its serial or sender id) and its date; ``read_registration`` refuses a
file that is not one, naming the file and the key. Format: docs/tracker-registration.md.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.errors import ConfigError
from drivers.tomlfile import numbers, only_keys, read_toml
from hil.registration import MIN_POSES, N_PARAMETERS, Registration, RegistrationError

FORMAT_VERSION = 2  #: 2: the compliance scale c (format 1 had none; re-register)


@dataclass(frozen=True)
class RegistrationFile:
    """A registration as kept on disk: for which tracker (serial or sender id), of which robot
    (the description's name: its TCP frame is the offset's), and when (UTC)."""

    registration: Registration
    tracker: str
    date: datetime
    robot: str

    def __post_init__(self) -> None:
        for key in ("tracker", "robot"):
            value = getattr(self, key)
            if not isinstance(value, str) or not value:
                raise RegistrationError(f"{key} must be a non-empty string, got {value!r}")
        if self.date.tzinfo is None:
            raise RegistrationError("date must carry its time zone (e.g. datetime.now(UTC))")

    def age_s(self, now: datetime | None = None) -> float:
        """How old the registration is (s) at ``now`` (default: the present, UTC)."""
        return ((now or datetime.now(UTC)) - self.date).total_seconds()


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
        f"robot = {json.dumps(record.robot, ensure_ascii=False)}",
        "", "[transform]   # tracker ← base: m = R·x + t",
        f"quaternion = {_floats(quat)}   # R as w, x, y, z",
        f"translation_m = {_floats(reg.translation)}",
        "", "[reflector]   # from the model's TCP, TCP axes",
        f"offset_m = {_floats(reg.offset)}",
        "", "[joints]   # at rest the links stand at q − c·K⁻¹·g(q) (nominal gravity, stiffness)",
        f"compliance_scale = {reg.compliance!r}",
        "", "[quality]",
        f"residual_rms_m = {reg.rms!r}", f"residual_max_m = {reg.max!r}",
        f"condition = {reg.condition!r}",
        f"sigma_rotation_rad = {_floats(reg.sigma_rotation)}",
        f"sigma_translation_m = {_floats(reg.sigma_translation)}",
        f"sigma_offset_m = {_floats(reg.sigma_offset)}",
        f"sigma_compliance_scale = {reg.sigma_compliance!r}",
        "covariance = [   # of hil.registration.PARAMETERS: rotation x y z (rad), translation, "
        "offset (m), compliance scale",
        *(f"    {_floats(row)}," for row in reg.covariance), "]",
    ]
    for q, m, r in zip(reg.poses, reg.measurements, reg.residuals, strict=True):
        lines += ["", "[[pose]]", f"q_rad = {_floats(q)}", f"measured_m = {_floats(m)}",
                  f"residual_m = {_floats(r)}"]
    return "\n".join(lines) + "\n"


def write_registration(path: str | Path, record: RegistrationFile) -> None:
    """Write ``record`` to ``path`` (TOML)."""
    Path(path).write_text(dump_registration(record), encoding="utf-8")


_TOP = {"format", "date", "tracker", "robot", "transform", "reflector", "joints", "quality", "pose"}
_TABLES = {"transform": {"quaternion", "translation_m"}, "reflector": {"offset_m"},
           "joints": {"compliance_scale"},
           "quality": {"residual_rms_m", "residual_max_m", "condition", "sigma_rotation_rad",
                       "sigma_translation_m", "sigma_offset_m", "sigma_compliance_scale",
                       "covariance"},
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


def _number(value: Any, where: str) -> float:
    return float(numbers([value], 1, where)[0])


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
                          f"{FORMAT_VERSION} (a file of format 1 has no compliance scale: "
                          "run hil tracker register again)")
    date, tracker = raw.get("date"), raw.get("tracker")
    if not isinstance(date, datetime) or date.tzinfo is None:
        raise ConfigError(f"{where}: date must be an ISO 8601 date-time with zone, got {date!r}")
    robot = raw.get("robot")
    for key, value in (("tracker", tracker), ("robot", robot)):
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{where}: {key} must be a non-empty string, got {value!r}")
    transform = _table(raw, "transform", where)
    quat = np.array(numbers(transform["quaternion"], 4, f"{where}: transform.quaternion"))
    if abs(float(np.linalg.norm(quat)) - 1.0) > 1e-9:
        raise ConfigError(f"{where}: transform.quaternion must be a unit [w, x, y, z] (norm "
                          f"{np.linalg.norm(quat):.12g})")
    translation = numbers(transform["translation_m"], 3, f"{where}: transform.translation_m")
    offset = numbers(_table(raw, "reflector", where)["offset_m"], 3, f"{where}: "
                     f"reflector.offset_m")
    compliance = _number(_table(raw, "joints", where)["compliance_scale"],
                         f"{where}: joints.compliance_scale")
    quality = _table(raw, "quality", where)
    cov_raw = quality["covariance"]
    if not isinstance(cov_raw, list) or len(cov_raw) != N_PARAMETERS:
        raise ConfigError(f"{where}: quality.covariance must be {N_PARAMETERS} rows of "
                          f"{N_PARAMETERS} numbers")
    covariance = np.array([numbers(row, N_PARAMETERS, f"{where}: quality.covariance[{i}]")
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
                       compliance=compliance, poses=np.array([q for q, _, _ in rows]),
                       measurements=np.array([m for _, m, _ in rows]),
                       residuals=np.array([r for _, _, r in rows]), covariance=covariance,
                       condition=_number(quality["condition"], f"{where}: quality.condition"))
    for name, stored, value in (("residual_rms_m", quality["residual_rms_m"], reg.rms),
                                ("residual_max_m", quality["residual_max_m"], reg.max)):
        number = _number(stored, f"{where}: quality.{name}")
        if not math.isclose(number, value, rel_tol=1e-9, abs_tol=1e-12):
            raise ConfigError(f"{where}: quality.{name} = {number!r} does not match the "
                              f"per-pose residuals ({value!r})")
    assert isinstance(tracker, str) and isinstance(robot, str)
    return RegistrationFile(registration=reg, tracker=tracker, date=date, robot=robot)
