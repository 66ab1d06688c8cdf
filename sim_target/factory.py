"""A virtual drive as delivered: the dictionary it serves (its EDS, the virtual drive's own or any
vendor's, with the virtual cabinet's clock object 0x5FF0), the values it was set up with for
the machine it drives, and what it does where its EDS lacks an object
(docs/virtual-drive-any-vendor-eds.md)."""

from __future__ import annotations

import logging
import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from fractions import Fraction

from drivers.cabinet import AxisConfig, CabinetConfig
from drivers.canopen import datatypes
from drivers.canopen.datatypes import DataType
from drivers.canopen.drive_profile import axis_where as where
from drivers.canopen.eds import Dictionary, ObjectInfo
from drivers.canopen.objects import ObjectKey
from drivers.errors import ConfigError
from sim_target.object_store import Value
from sim_target.servo import ServoGains

log = logging.getLogger(__name__)

#: Manufacturer object of every virtual drive: how its cabinet is clocked (UNSIGNED8, ro).
CLOCK_OBJECT: ObjectKey = (0x5FF0, 0)
CLOCK_SYNC = 1  # SYNC-clocked lock-step: the drive's time advances only by SYNC
CLOCK_WALL = 0  # the wall clock, as a real drive
CLOCKS = {"sync": CLOCK_SYNC, "wall": CLOCK_WALL}
CLOCK_INFO = ObjectInfo(CLOCK_OBJECT, "Virtual cabinet clock", DataType.UNSIGNED8, "ro", False,
                        CLOCK_WALL)

#: 0x1018:01 of the virtual drive's own EDS (tools/gen_eds.py): "HIL\0".
VENDOR_ID = 0x48494C00
#: 0x6502 of a drive whose EDS gives none: the virtual drive's own modes, CSP | CSV | CST.
OWN_MODES = 0x00000380
SUPPORTED_MODES: ObjectKey = (0x6502, 0)
DEVICE_TYPE: ObjectKey = (0x1000, 0)
#: 0x1000 of a drive whose EDS leaves it 0 (a sample file): CiA 402, a servo drive (type 0x02).
CIA402_SERVO = 0x00020192
RATED_TORQUE: ObjectKey = (0x6076, 0)
GEAR = ((0x6091, 1), (0x6091, 2))


@dataclass(frozen=True)
class Factory:
    """What a virtual drive was set up with before any master saw it (motor side, SI).

    Attributes:
        values: object values over the EDS defaults at every reset, as a vendor's tool stores
            them in a real drive: the machine's factor group (0x608F, 0x6091, 0x6076, 0x6072),
            0x6502 where the EDS gives no default, 0x1000 where it says no profile (0), the
            clock 0x5FF0.
        rated_torque: N·m, the motor's, where the drive has no 0x6076 (or it says 0).
        counts_per_rev: encoder increments per motor revolution, where the drive's positions
            have no unit of their own (no 0x608F, 0x60A8, 0x6093 or 0x6092).
        gear_ratio: motor per shaft revolutions, where the drive has no 0x6091.
        torque_limit: N·m, where the drive has no 0x6072 (inf: none).
        cycle_time: s, where the drive has neither 0x1006 ≠ 0 nor 0x60C2.
        quick_stop_deceleration: rad/s² (motor), where the drive has no 0x6085 (inf: at once).
        gains: of the drive's own loops, where its EDS is not the virtual drive's (no 0x2010).
    """

    values: Mapping[ObjectKey, Value] = field(default_factory=dict)
    rated_torque: float | None = None
    counts_per_rev: int | None = None
    gear_ratio: float = 1.0
    torque_limit: float = math.inf
    cycle_time: float = 0.001
    quick_stop_deceleration: float = math.inf
    gains: ServoGains = field(default_factory=ServoGains)


def served_dictionary(dictionary: Dictionary) -> Dictionary:
    """``dictionary`` with the virtual cabinet clock 0x5FF0:00 (a copy where it had to be added:
    the loaded dictionary is shared)."""
    info = dictionary.get(CLOCK_OBJECT)
    if info is not None and (info.data_type, info.access) == (DataType.UNSIGNED8, "ro"):
        return dictionary
    if info is not None:
        log.warning("%s: object 0x5FF0:00 (%s) is replaced by the virtual cabinet clock",
                    dictionary.source, info.name)
    served = Dictionary(dictionary.source)
    served.update(dictionary)
    served.warnings = list(dictionary.warnings)
    served[CLOCK_OBJECT] = CLOCK_INFO
    return served


def own_objects(dictionary: Dictionary) -> bool:
    """The EDS is the virtual drive's own (0x1018:01 is its vendor id): its manufacturer
    objects 0x2010 (servo gains) and 0x2100 (safe torque off) mean what the virtual drive
    says. In a vendor's EDS those indices are the vendor's, served as plain data."""
    info = dictionary.get((0x1018, 1))
    return info is not None and info.default == VENDOR_ID


def machine_gear(config: CabinetConfig, axis: AxisConfig, dictionary: Dictionary) -> float:
    """Motor revolutions per link revolution of the machine: the cabinet file's gear_ratio,
    else the drive's 0x6091 default; ConfigError naming the axis if neither gives one."""
    if axis.gear_ratio is not None:
        return axis.gear_ratio
    motor, shaft = (_int_default(dictionary, key) for key in GEAR)
    if motor and shaft:
        return motor / shaft
    raise ConfigError(f"{where(config, axis)}: the gear ratio is not known: the cabinet file "
                      "gives no gear_ratio and the drive's EDS no 0x6091 default")


def factory_for(config: CabinetConfig, axis: AxisConfig, dictionary: Dictionary, *,
                clock: str, peak_torque: float | None = None) -> Factory:
    """The drive of ``axis`` as delivered for the cabinet's machine: its factor group set to
    the cabinet file's counts_per_rev, gear_ratio, rated_torque and max_torque (where the EDS
    has the object and the file gives the value), its clock object, and its defaults for what
    the EDS lacks. ``peak_torque``: what the plant's motor can give (N·m), the torque limit of
    a drive without 0x6072. ConfigError naming the axis if the drive cannot work."""
    at = where(config, axis)
    values: dict[ObjectKey, Value] = {CLOCK_OBJECT: CLOCKS[clock]}

    def put(key: ObjectKey, value: int, what: str) -> None:
        info = dictionary.get(key)
        if info is not None:
            values[key] = _checked(info, value, f"{at}: {what}")

    if axis.counts_per_rev is not None:
        put((0x608F, 1), axis.counts_per_rev, "counts_per_rev")
        put((0x608F, 2), 1, "counts_per_rev")
    if axis.gear_ratio is not None:
        ratio = Fraction(axis.gear_ratio).limit_denominator(1000)
        put(GEAR[0], ratio.numerator, "gear_ratio")
        put(GEAR[1], ratio.denominator, "gear_ratio")
    if axis.rated_torque is not None:
        put(RATED_TORQUE, round(axis.rated_torque * 1e3), "rated_torque")
    if axis.max_torque is not None:
        put((0x6072, 0), round(axis.max_torque * 1e3), "max_torque")
    modes = dictionary.get(SUPPORTED_MODES)
    if modes is not None and modes.default is None:
        values[SUPPORTED_MODES] = OWN_MODES
    if DEVICE_TYPE in dictionary and not (_int_default(dictionary, DEVICE_TYPE) or 0) & 0xFFFF:
        values[DEVICE_TYPE] = CIA402_SERVO  # a device serves its profile, whatever a sample says
    rated = values.get(RATED_TORQUE, _int_default(dictionary, RATED_TORQUE))
    if not isinstance(rated, int) or not rated:
        rated = None
    if rated is None and axis.rated_torque is None:
        has = "says 0" if RATED_TORQUE in dictionary else "has no 0x6076"
        raise ConfigError(f"{at}: the motor's rated torque is not known: the drive's EDS {has} "
                          "and the cabinet file gives no rated_torque (N·m)")
    gear = machine_gear(config, axis, dictionary)
    limit = peak_torque
    if limit is None and axis.max_torque is not None:
        limit = axis.max_torque * (axis.rated_torque if axis.rated_torque is not None
                                   else (rated or 0) / 1000.0)
    return Factory(values, rated_torque=axis.rated_torque, counts_per_rev=axis.counts_per_rev,
                   gear_ratio=gear, torque_limit=math.inf if limit is None else limit,
                   cycle_time=config.bus.cycle_time,
                   quick_stop_deceleration=axis.quick_stop_deceleration * gear,
                   gains=ServoGains() if axis.servo_gains is None
                   else ServoGains(*axis.servo_gains))


def _int_default(dictionary: Dictionary, key: ObjectKey) -> int | None:
    info = dictionary.get(key)
    value = None if info is None else info.default
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _checked(info: ObjectInfo, value: int, what: str) -> int:
    """``value`` if it fits the object (its data type and the EDS limits), else ConfigError."""
    try:
        datatypes.encode(info.data_type, value)
    except (struct.error, KeyError, ValueError):
        raise ConfigError(f"{what} gives 0x{info.key[0]:04X}:{info.key[1]:02X} ({info.name}) "
                          f"= {value}, which its data type 0x{info.data_type:04X} cannot hold") \
            from None
    if (info.low is not None and value < info.low) or (info.high is not None
                                                      and value > info.high):
        raise ConfigError(f"{what} gives 0x{info.key[0]:04X}:{info.key[1]:02X} ({info.name}) "
                          f"= {value}, outside the EDS's LowLimit..HighLimit "
                          f"{info.low}..{info.high}")
    return value
