"""Plant profiles: how real the virtual cabinet's mechanics are, in one TOML file, read once and
validated (errors name the file and key). Built in: ``ideal``, ``rigid``, ``paper``; see
docs/plant-profiles.md.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers.errors import ConfigError
from drivers.tomlfile import only_keys, read_toml
from sim_target.tracker_placement import CELL, TrackerPlacement, parse_placement

PROFILE_DIR = Path(__file__).with_name("profiles")
BUILTIN = ("ideal", "rigid", "paper")


@dataclass(frozen=True)
class HarmonicSpec:
    order: float  # cycles per motor revolution (k/N: the k-th output-side harmonic)
    amplitude: float  # rad at the link
    phase: float = 0.0  # rad


@dataclass(frozen=True)
class PayloadSpec:
    mass: float  # kg
    com: tuple[float, float, float]  # m, flange frame
    inertia: tuple[float, float, float, float, float, float]  # kg·m², about the COM


@dataclass(frozen=True)
class PlantProfile:
    """One plant profile. ``kind`` "ideal" has no further content.

    Every per-joint array has one entry per joint of the robot description (j1..j6). Units: SI,
    link side (N·m, N·m/rad, N·m·s/rad, rad, rad/s, m, kg), except the keys that say ``_mm`` /
    ``_deg`` / ``_urad``.
    """

    name: str
    kind: str  # "ideal" | "mujoco"
    source: Path | None = None
    seed: int = 0
    elastic: bool = True
    timestep: float = 0.25e-3  # s, MuJoCo substep
    error_update: str = "cycle"  # "cycle" | "substep" | "off"
    payload: PayloadSpec | None = None  # the plant's true payload; None: the description's
    stiffness: tuple[float, ...] | None = None  # N·m/rad; None: the description's
    damping: tuple[float, ...] | None = None  # N·m·s/rad; None: the description's
    coulomb: tuple[float, ...] | None = None  # N·m; None: the description's
    viscous: tuple[float, ...] | None = None  # N·m·s/rad; None: the description's
    breakaway: tuple[float, ...] | None = None  # N·m; None: no Stribeck effect
    stribeck_velocity: tuple[float, ...] | None = None  # rad/s (motor-side speed, link units)
    friction: bool = True  # False: no joint friction at all (rigid)
    transmission_error: tuple[tuple[HarmonicSpec, ...], ...] = ()  # per joint
    origin_sigma_mm: float = 0.0  # joint-origin deviations, seeded
    offset_sigma_deg: float = 0.0  # joint zero offsets (encoder vs. true link), seeded
    disturbance_std: tuple[float, ...] | None = None  # N·m, non-repetitive torque noise
    disturbance_time: float = 0.02  # s, correlation time of that noise
    #: the virtual tracker's pose in the cell and its reflector's offset from the TCP
    #: (no ``[tracker]`` table: ``CELL``, 3 m away and turned)
    tracker: TrackerPlacement = CELL

    @property
    def is_ideal(self) -> bool:
        return self.kind == "ideal"


def profile_path(name: str) -> Path:
    """A built-in profile's file, or ``name`` itself if it is a path to a TOML file."""
    if name in BUILTIN:
        return PROFILE_DIR / f"{name}.toml"
    return Path(name)


def load_profile(name: str, n_joints: int = 6) -> PlantProfile:
    """Read and validate a profile by built-in name or path."""
    path = profile_path(name)
    if not path.is_file():
        raise ConfigError(f"plant profile {name!r}: {path} not found; built-in profiles: "
                          f"{', '.join(BUILTIN)}")
    raw = read_toml(path, "plant profile")
    return parse_profile(raw, name=path.stem, source=path, n_joints=n_joints)


_TOP = {"kind", "seed", "elastic", "integration", "payload", "joints", "transmission_error",
        "kinematics", "disturbance", "friction", "tracker"}


def parse_profile(raw: Mapping[str, Any], *, name: str, source: Path | None = None,
                  n_joints: int = 6) -> PlantProfile:
    where = str(source) if source else f"profile {name}"
    only_keys(raw, _TOP, where)
    kind = raw.get("kind")
    if kind not in ("ideal", "mujoco"):
        raise ConfigError(f"{where}: kind = {kind!r}; allowed: 'ideal', 'mujoco'")
    if kind == "ideal":
        only_keys(raw, {"kind"}, where)
        return PlantProfile(name, "ideal", source)
    seed = raw.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"{where}: seed must be an integer >= 0, got {seed!r}")
    elastic = _bool(raw, "elastic", True, where)
    friction_on = _bool(raw, "friction", True, where)
    integ = _table(raw, "integration", where)
    only_keys(integ, {"timestep", "error_update"}, f"{where}: [integration]")
    timestep = _positive(integ.get("timestep", 0.25e-3), f"{where}: [integration] timestep")
    update = integ.get("error_update", "cycle")
    if update not in ("cycle", "substep", "off"):
        raise ConfigError(f"{where}: [integration] error_update = {update!r}; allowed: "
                          "'cycle', 'substep', 'off'")
    joints = _table(raw, "joints", where)
    keys = ("stiffness", "damping", "coulomb", "viscous", "breakaway", "stribeck_velocity")
    only_keys(joints, set(keys), f"{where}: [joints]")
    arrays = {k: _array(joints.get(k), n_joints, f"{where}: [joints] {k}",
                        positive=k in ("stiffness", "stribeck_velocity")) for k in keys}
    te = _harmonics(raw.get("transmission_error", {}), n_joints, where)
    kin = _table(raw, "kinematics", where)
    only_keys(kin, {"origin_sigma_mm", "offset_sigma_deg"}, f"{where}: [kinematics]")
    dist = _table(raw, "disturbance", where)
    only_keys(dist, {"torque_std", "correlation_time"}, f"{where}: [disturbance]")
    return PlantProfile(
        name=name, kind="mujoco", source=source, seed=seed, elastic=elastic, timestep=timestep,
        error_update=update, payload=_payload(raw.get("payload"), where),
        friction=friction_on, transmission_error=te,
        origin_sigma_mm=_nonneg(kin.get("origin_sigma_mm", 0.0),
                                f"{where}: [kinematics] origin_sigma_mm"),
        offset_sigma_deg=_nonneg(kin.get("offset_sigma_deg", 0.0),
                                 f"{where}: [kinematics] offset_sigma_deg"),
        disturbance_std=_array(dist.get("torque_std"), n_joints,
                               f"{where}: [disturbance] torque_std"),
        disturbance_time=_positive(dist.get("correlation_time", 0.02),
                                   f"{where}: [disturbance] correlation_time"),
        tracker=parse_placement(raw.get("tracker"), where),
        **arrays)



def _table(raw: Mapping[str, Any], key: str, where: str) -> Mapping[str, Any]:
    value = raw.get(key, {})
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: {key} must be a table")
    return value


def _bool(raw: Mapping[str, Any], key: str, default: bool, where: str) -> bool:
    value = raw.get(key, default)
    if not isinstance(value, bool):
        raise ConfigError(f"{where}: {key} must be true or false")
    return value


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where} must be a finite number, got {value!r}")
    return float(value)


def _positive(value: Any, where: str) -> float:
    number = _number(value, where)
    if number <= 0:
        raise ConfigError(f"{where} = {value} must be > 0")
    return number


def _nonneg(value: Any, where: str) -> float:
    number = _number(value, where)
    if number < 0:
        raise ConfigError(f"{where} = {value} must be >= 0")
    return number


def _array(value: Any, n: int, where: str, *, positive: bool = False) -> tuple[float, ...] | None:
    if value is None:
        return None
    if not isinstance(value, list) or len(value) != n:
        raise ConfigError(f"{where} must be a list of {n} numbers (one per joint)")
    check = _positive if positive else _nonneg
    return tuple(check(v, f"{where}[{i}]") for i, v in enumerate(value))


def _harmonics(raw: Any, n: int, where: str) -> tuple[tuple[HarmonicSpec, ...], ...]:
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{where}: [transmission_error] must be a table of j1..j{n}")
    names = [f"j{i + 1}" for i in range(n)]
    only_keys(raw, set(names), f"{where}: [transmission_error]")
    out = []
    for name in names:
        rows = raw.get(name, [])
        here = f"{where}: [transmission_error] {name}"
        if not isinstance(rows, list) or not all(isinstance(r, list) and len(r) == 3
                                                 for r in rows):
            raise ConfigError(f"{here} must be a list of [order, amplitude_urad, phase_deg]")
        out.append(tuple(HarmonicSpec(_positive(r[0], f"{here} order"),
                                      _nonneg(r[1], f"{here} amplitude") * 1e-6,
                                      math.radians(_number(r[2], f"{here} phase")))
                         for r in rows))
    return tuple(out)


def _payload(raw: Any, where: str) -> PayloadSpec | None:
    if raw is None:
        return None
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{where}: [payload] must be a table")
    only_keys(raw, {"mass", "com", "inertia"}, f"{where}: [payload]")
    com, inertia = raw.get("com", [0.0, 0.0, 0.0]), raw.get("inertia", [0.0] * 6)
    if not isinstance(com, list) or len(com) != 3:
        raise ConfigError(f"{where}: [payload] com must be [x, y, z] in m")
    if not isinstance(inertia, list) or len(inertia) != 6:
        raise ConfigError(f"{where}: [payload] inertia must be [ixx, ixy, ixz, iyy, iyz, izz]")
    return PayloadSpec(_nonneg(raw.get("mass", 0.0), f"{where}: [payload] mass"),
                       tuple(_number(v, f"{where}: [payload] com") for v in com),  # type: ignore[arg-type]
                       tuple(_number(v, f"{where}: [payload] inertia") for v in inertia))  # type: ignore[arg-type]


def as_list(values: Sequence[float] | None, default: Iterable[float]) -> list[float]:
    """A profile array, or the description's default when the profile leaves it out."""
    return list(values) if values is not None else [float(v) for v in default]
