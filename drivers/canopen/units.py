"""A CiA 402 drive's units, link side: from its factor group to SI, shared by the master and the
virtual drive (docs/drive-units-from-the-factor-group.md)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from drivers.canopen.objects import ObjectKey
from drivers.errors import ConfigError

#: The factor-group objects, each (index, subindex), as :class:`FactorGroup` reads them.
ENCODER = ((0x608F, 1), (0x608F, 2))  # increments, motor revolutions
GEAR = ((0x6091, 1), (0x6091, 2))  # motor revolutions, shaft revolutions
FEED = ((0x6092, 1), (0x6092, 2))  # feed, shaft revolutions
POSITION_FACTOR = ((0x6093, 1), (0x6093, 2))  # numerator, divisor (increments per unit)
VELOCITY_ENCODER_FACTOR = ((0x6094, 1), (0x6094, 2))  # numerator, divisor
SI_POSITION: ObjectKey = (0x60A8, 0)
SI_VELOCITY: ObjectKey = (0x60A9, 0)
RATED_TORQUE: ObjectKey = (0x6076, 0)  # mN·m
KEYS: tuple[ObjectKey, ...] = (*ENCODER, *GEAR, *FEED, *POSITION_FACTOR,
                               *VELOCITY_ENCODER_FACTOR, SI_POSITION, SI_VELOCITY, RATED_TORQUE)

#: SI unit codes of 0x60A8/0x60A9 (CiA 402, the codes of CiA 303-2) for an angle: (name, rad).
ANGLES = {0x10: ("rad", 1.0), 0x41: ("°", math.pi / 180.0), 0xB4: ("rev", 2.0 * math.pi)}
#: ... and for the time of a velocity: (name, s).
TIMES = {0x03: ("s", 1.0), 0x47: ("min", 60.0), 0x48: ("h", 3600.0)}


@dataclass(frozen=True)
class FactorGroup:
    """The drive's unit objects as it reports them (None: the drive has not got the object).

    Attributes:
        encoder: 0x608F, (encoder increments, motor revolutions).
        gear: 0x6091, (motor revolutions, shaft revolutions).
        feed: 0x6092, (feed in position units, shaft revolutions).
        position_factor: 0x6093 (CiA DSP 402 v2), (numerator, divisor): increments per unit.
        velocity_encoder_factor: 0x6094, (numerator, divisor): increments/s per velocity unit.
        si_position: 0x60A8, the SI unit of positions (prefix, unit, 0, 0 as bytes).
        si_velocity: 0x60A9, the SI unit of velocities (prefix, unit, time, 0).
        rated_torque: 0x6076, the motor's rated torque (mN·m).
    """

    encoder: tuple[int, int] | None = None
    gear: tuple[int, int] | None = None
    feed: tuple[int, int] | None = None
    position_factor: tuple[int, int] | None = None
    velocity_encoder_factor: tuple[int, int] | None = None
    si_position: int | None = None
    si_velocity: int | None = None
    rated_torque: int | None = None

    @classmethod
    def read(cls, value: Callable[[ObjectKey], int | None]) -> FactorGroup:
        """From ``value(key)``: the object's value, or None where the drive has not got it."""
        def pair(keys: tuple[ObjectKey, ObjectKey]) -> tuple[int, int] | None:
            a, b = value(keys[0]), value(keys[1])
            return None if a is None or b is None else (a, b)

        return cls(pair(ENCODER), pair(GEAR), pair(FEED), pair(POSITION_FACTOR),
                   pair(VELOCITY_ENCODER_FACTOR), value(SI_POSITION), value(SI_VELOCITY),
                   value(RATED_TORQUE))


def si_unit(code: int) -> tuple[int, int, int]:
    """(prefix exponent, unit code, time code) of a 0x60A8/0x60A9 value."""
    prefix = (code >> 24) & 0xFF
    return (prefix - 256 if prefix > 127 else prefix), (code >> 16) & 0xFF, (code >> 8) & 0xFF


def describe_si(code: int) -> str:
    """A 0x60A8/0x60A9 value in words, e.g. ``0.1 °`` or ``rev/min``."""
    prefix, unit, time = si_unit(code)
    name = ANGLES.get(unit, (f"unit 0x{unit:02X}", 0.0))[0]
    scale = "" if prefix == 0 else f"{10.0**prefix:g} "
    return f"{scale}{name}" + (f"/{TIMES.get(time, (f'0x{time:02X}', 0))[0]}" if time else "")


@dataclass(frozen=True)
class AxisUnits:
    """One axis' conversions between link-side SI and the drive's wire units.

    Attributes:
        position_per_rad: position units per link radian (the axis' direction's sign included).
        zero: position units at link angle 0.
        velocity_per_rad_s: velocity units per link rad/s (signed as positions).
        gear_ratio: motor revolutions per link revolution.
        rated_torque: the motor's rated torque (N·m), what 0x6071/0x6077 count in per mille
            of; None: not known (the axis cannot command or read torques).
        direction: +1 or −1, between link angle and the drive's positive direction.
        derivation: how the units were found, in words (``hil plan``, ``hil doctor``).
    """

    position_per_rad: float
    zero: int
    velocity_per_rad_s: float
    gear_ratio: float
    rated_torque: float | None
    direction: int
    derivation: str

    def position(self, angle: float) -> int:
        """Link angle (rad) → position (0x607A, 0x6064)."""
        return round(angle * self.position_per_rad) + self.zero

    def angle(self, position: int) -> float:
        """Position → link angle (rad)."""
        return (position - self.zero) / self.position_per_rad

    def velocity(self, rate: float) -> int:
        """Link velocity (rad/s) → velocity (0x60FF, 0x606C, 0x60B1)."""
        return round(rate * self.velocity_per_rad_s)

    def rate(self, velocity: int) -> float:
        """Velocity → link velocity (rad/s)."""
        return velocity / self.velocity_per_rad_s

    def permille(self, torque: float) -> int:
        """Link torque (N·m) → motor torque in per mille of the rated torque (0x6071, 0x6077,
        0x60B2)."""
        if self.rated_torque is None:
            raise ConfigError("the drive's rated torque (0x6076) is not known: give the axis "
                              "rated_torque (N·m) in the cabinet file")
        return round(1000.0 * torque / (self.gear_ratio * self.rated_torque)) * self.direction

    def torque(self, permille: int) -> float:
        """Per mille of the rated motor torque → link torque (N·m); 0 if it is not known."""
        if self.rated_torque is None:
            return 0.0
        return permille * self.direction * self.gear_ratio * self.rated_torque / 1000.0


def axis_units(group: FactorGroup, *, direction: int, zero_offset: int = 0,
               counts_per_rev: int | None = None, gear_ratio: float | None = None,
               rated_torque: float | None = None, where: str = "axis") -> AxisUnits:
    """The units of an axis from its drive's factor ``group`` and what the cabinet file says
    (``counts_per_rev`` increments per motor revolution, ``gear_ratio`` motor per link
    revolutions, ``rated_torque`` N·m; None: not said). What the drive reports wins where the
    file says nothing; where both say, they must agree (ConfigError with both values).

    Positions, in turn of what the drive has: an angle unit in 0x60A8 (its SI prefix and unit);
    else a position factor 0x6093 (increments per unit); else a feed constant 0x6092 (units per
    shaft revolution); else increments. Velocities: an SI unit in 0x60A9; else a velocity
    encoder factor 0x6094; else position units per second."""
    increments = _agreed("encoder increments per motor revolution (0x608F)",
                         None if group.encoder is None else group.encoder[0] / group.encoder[1],
                         counts_per_rev, "counts_per_rev", where)
    gear = _agreed("gear ratio (0x6091)",
                   None if group.gear is None else group.gear[0] / group.gear[1],
                   gear_ratio, "gear_ratio", where)
    rated = _agreed("rated torque (0x6076)",
                    None if group.rated_torque is None or group.rated_torque == 0
                    else group.rated_torque / 1000.0, rated_torque, "rated_torque", where)
    if gear is None:
        raise ConfigError(f"{where}: the gear ratio is not known: the drive has no 0x6091 and "
                          "the cabinet file gives no gear_ratio")
    per_rev, how = _position_units_per_rev(group, increments, gear, where)
    position_per_rad = direction * per_rev / (2.0 * math.pi)
    velocity_per_rad_s, how_v = _velocity_per_rad_s(group, increments, gear, position_per_rad,
                                                   direction, where)
    return AxisUnits(position_per_rad, zero_offset, velocity_per_rad_s, gear, rated, direction,
                     f"positions in {how}, velocities in {how_v}")


def _agreed(what: str, drive: float | None, file: float | None, key: str,
            where: str) -> float | None:
    if drive is not None and file is not None and not math.isclose(drive, file, rel_tol=1e-9):
        raise ConfigError(f"{where}: the drive reports {what} = {drive:g}, the cabinet file "
                          f"says {key} = {file:g}: correct the file, or set write_units = true "
                          "to write the file's values into the drive")
    return file if file is not None else drive


def _position_units_per_rev(group: FactorGroup, increments: float | None, gear: float,
                            where: str) -> tuple[float, str]:
    """Position units per link revolution, and how that was found."""
    if group.si_position is not None:
        prefix, unit, _ = si_unit(group.si_position)
        if unit in ANGLES:
            rad = ANGLES[unit][1]
            return 2.0 * math.pi / (rad * 10.0**prefix), f"{describe_si(group.si_position)} " \
                f"(0x60A8) of the link"
    if increments is None:
        raise ConfigError(f"{where}: the encoder resolution is not known: the drive has no "
                          "0x608F and the cabinet file gives no counts_per_rev")
    per_rev = increments * gear  # increments per link revolution
    if group.position_factor is not None and group.position_factor != (1, 1):
        numerator, divisor = group.position_factor
        return per_rev * divisor / numerator, f"units of {numerator}/{divisor} increments " \
            "(0x6093)"
    if group.feed is not None and group.feed != (1, 1):
        feed, revolutions = group.feed
        return feed / revolutions, f"units of the feed constant, {feed} per {revolutions} " \
            "link revolutions (0x6092)"
    return per_rev, "motor encoder increments"


_POSITION_PER_SECOND = "position units per second"


def _velocity_per_rad_s(group: FactorGroup, increments: float | None, gear: float,
                        position_per_rad: float, direction: int,
                        where: str) -> tuple[float, str]:
    """Velocity units per link rad/s (signed), and how that was found."""
    if group.si_velocity is not None:
        prefix, unit, time = si_unit(group.si_velocity)
        if unit in ANGLES and time in TIMES:
            rad, seconds = ANGLES[unit][1], TIMES[time][1]
            return direction * seconds / (rad * 10.0**prefix), \
                f"{describe_si(group.si_velocity)} (0x60A9) of the link"
    if group.velocity_encoder_factor not in (None, (1, 1)) and increments is not None:
        assert group.velocity_encoder_factor is not None
        numerator, divisor = group.velocity_encoder_factor
        per_rad = direction * increments * gear / (2.0 * math.pi) * divisor / numerator
        return per_rad, f"units of {numerator}/{divisor} increments/s (0x6094)"
    return position_per_rad, _POSITION_PER_SECOND


@dataclass(frozen=True)
class MotorUnits:
    """A drive's own conversions, motor side (what the drive knows of: its encoder, its gear):
    ``position_per_rad`` position units per motor radian, ``velocity_per_rad_s`` velocity units
    per motor rad/s, ``rated_torque`` N·m (None: the drive has no 0x6076)."""

    position_per_rad: float
    velocity_per_rad_s: float
    rated_torque: float | None


def motor_units(group: FactorGroup, where: str = "drive") -> MotorUnits:
    """The units of a drive's wire values per motor radian, from its factor ``group`` (what a
    drive computes from its own objects, as :func:`axis_units` does for the link side)."""
    gear = 1.0 if group.gear is None else group.gear[0] / group.gear[1]
    increments = None if group.encoder is None else group.encoder[0] / group.encoder[1]
    si_position = group.si_position is not None and si_unit(group.si_position)[1] in ANGLES
    if not si_position and (group.position_factor in (None, (1, 1))
                            and group.feed in (None, (1, 1))):
        if increments is None:
            raise ConfigError(f"{where}: no encoder resolution (0x608F) and no position unit "
                              "(0x60A8): its positions have no unit")
        per_rad = increments / (2.0 * math.pi)  # increments per motor radian
        return MotorUnits(per_rad, _motor_velocity(group, increments, per_rad, gear),
                          None if not group.rated_torque else group.rated_torque / 1000.0)
    per_rev, _ = _position_units_per_rev(group, increments, gear, where)
    per_rad = per_rev / gear / (2.0 * math.pi)
    return MotorUnits(per_rad, _motor_velocity(group, increments, per_rad, gear),
                      None if not group.rated_torque else group.rated_torque / 1000.0)


def _motor_velocity(group: FactorGroup, increments: float | None, position_per_rad: float,
                    gear: float) -> float:
    link, how = _velocity_per_rad_s(group, increments, gear, position_per_rad * gear, 1, "drive")
    if how == _POSITION_PER_SECOND:
        return position_per_rad  # exact: not multiplied by the gear and divided again
    return link / gear
