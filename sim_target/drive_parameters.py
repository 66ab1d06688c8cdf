"""The virtual drive's parameters: what a step reads from objects that only a write through
the object store changes, kept until the next such write; and the SDO writes the drive refuses.
Where the drive's EDS lacks an object, its default is the factory's (:mod:`sim_target.factory`,
docs/virtual-drive-any-vendor-eds.md)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace

from drivers.canopen import cob, units
from drivers.canopen.cia402 import Mode
from drivers.canopen.objects import (
    MODES_OF_OPERATION,
    TARGET_POSITION,
    TARGET_TORQUE,
    TARGET_VELOCITY,
    ObjectKey,
)
from drivers.canopen.sdo_codec import ABORT_INVALID_VALUE, SdoAbort
from drivers.canopen.units import FactorGroup, MotorUnits, motor_units
from drivers.errors import ConfigError
from sim_target.factory import OWN_MODES, SUPPORTED_MODES, Factory, own_objects
from sim_target.object_store import ObjectStore, Value
from sim_target.servo import ServoGains

SAFE_TORQUE_OFF: ObjectKey = (0x2100, 0)  # manufacturer object of our EDS
SERVO_GAINS = ((0x2010, 1), (0x2010, 2), (0x2010, 3))  # manufacturer object of our EDS
#: The objects a write to which may change the drive's units (checked before it is taken).
UNIT_OBJECTS = frozenset(units.KEYS)
#: CiA 402-2 default of 0x605A: slow down on the quick stop ramp, then switch on disabled.
DEFAULT_QUICK_STOP_OPTION = 2
#: The cyclic modes the drive runs: (mode, its bit in 0x6502, the object of its target).
CYCLIC = ((Mode.CSP, 7, TARGET_POSITION), (Mode.CSV, 8, TARGET_VELOCITY),
          (Mode.CST, 9, TARGET_TORQUE))
_MODES = {int(m): m for m in Mode}


@dataclass(frozen=True, slots=True)
class Parameters:
    """What a step reads from the objects that only a write through the store changes; read
    at store generation ``generation`` (motor side, SI). Units: ``position_per_rad`` position
    units per motor radian, ``velocity_per_rad_s`` velocity units per motor rad/s (the
    drive's factor group, :func:`drivers.canopen.units.motor_units`)."""

    generation: int
    position_per_rad: float
    velocity_per_rad_s: float
    rated_torque: float  # N·m, 0x6076, else the factory's
    torque_limit: float  # N·m, 0x6072 (per mille of rated), else the factory's
    mode: int  # 0x6060
    run_mode: Mode | None  # the mode the drive runs (None: 0x6060 is none it supports)
    modes: frozenset[int]  # the cyclic modes 0x6060 takes: 0x6502's with their target object
    gains: ServoGains  # 0x2010, link side, else the factory's
    gear_ratio: float  # motor revolutions per shaft revolution, 0x6091, else the factory's
    cycle_time: float  # s, 0x1006 (µs), else 0x60C2, else the factory's
    sync_period_ns: int  # 0x1006 in ns; 0: not used (no SYNC watchdog)
    position_min: float  # position units, 0x607D (±inf: no limits)
    position_max: float
    following_window: float  # position units, 0x6065 (inf: no following-error supervision)
    following_timeout_ns: int  # 0x6066 (ms)
    quick_stop_option: int  # 0x605A
    quick_stop_deceleration: float  # rad/s² motor, 0x6085, else the factory's
    safe_torque_off: int  # 0x2100
    heartbeat_ms: int  # producer period, 0x1017
    consumed_node: int  # heartbeat consumer, 0x1016 sub 1: node << 16 | timeout (ms)
    consumed_heartbeat: int  # COB-ID of that node's heartbeat
    consumer_timeout_ns: int  # 0: no heartbeat consumer
    life_time_ns: int  # node life time, 0x100C (guard time, ms) × 0x100D; 0: no life guarding

    @classmethod
    def read(cls, store: ObjectStore, factory: Factory, *, own: bool = True,
             where: str = "drive") -> Parameters:
        """From ``store``; ``own``: its EDS is the virtual drive's (0x2010, 0x2100 are ours).
        ConfigError if the drive's units cannot be known."""
        values = store.values
        get = _getter(store)
        motor = drive_units(get, factory, where)
        rated = motor.rated_torque if motor.rated_torque is not None else factory.rated_torque
        assert rated is not None  # drive_units refuses a drive without one
        max_torque = get((0x6072, 0))
        period = get((0x1006, 0)) or 0
        consumer = get((0x1016, 1)) or 0
        consumed = (consumer >> 16) & 0x7F
        lo, hi = get((0x607D, 1)), get((0x607D, 2))
        window = get((0x6065, 0))
        decel = get((0x6085, 0))
        mode = get(MODES_OF_OPERATION) or 0
        supported = get(SUPPORTED_MODES)
        bits = OWN_MODES if supported is None else supported
        modes = frozenset(int(m) for m, bit, target in CYCLIC
                          if bits >> bit & 1 and target in store.dictionary)
        default = factory.gains
        gains = ServoGains(*(_real(values, key, fallback) for key, fallback
                             in zip(SERVO_GAINS, (default.kp, default.kv, default.ki),
                                    strict=True))) if own else replace(default)
        motor_revs, shaft_revs = get((0x6091, 1)), get((0x6091, 2))
        return cls(
            generation=store.generation, position_per_rad=motor.position_per_rad,
            velocity_per_rad_s=motor.velocity_per_rad_s, rated_torque=rated,
            torque_limit=(factory.torque_limit if max_torque is None
                          else max_torque * rated / 1000.0),
            mode=mode, run_mode=_MODES.get(mode) if mode in modes else None, modes=modes,
            gains=gains,
            gear_ratio=(factory.gear_ratio if motor_revs is None
                        else motor_revs / (shaft_revs or 1)),
            cycle_time=_cycle_time(get, period, factory), sync_period_ns=period * 1000,
            position_min=-math.inf if lo is None or hi is None or lo == hi == 0 else lo,
            position_max=math.inf if lo is None or hi is None or lo == hi == 0 else hi,
            following_window=math.inf if window is None else window,
            following_timeout_ns=(get((0x6066, 0)) or 0) * 1_000_000,
            quick_stop_option=_or(get((0x605A, 0)), DEFAULT_QUICK_STOP_OPTION),
            quick_stop_deceleration=(factory.quick_stop_deceleration if decel is None
                                     else decel / motor.velocity_per_rad_s),
            safe_torque_off=(get(SAFE_TORQUE_OFF) or 0) if own else 0,
            heartbeat_ms=get((0x1017, 0)) or 0, consumed_node=consumed,
            consumed_heartbeat=cob.heartbeat(consumed),
            consumer_timeout_ns=(consumer & 0xFFFF) * 1_000_000,
            life_time_ns=(get((0x100C, 0)) or 0) * (get((0x100D, 0)) or 0) * 1_000_000)


def drive_units(get: Callable[[ObjectKey], int | None], factory: Factory,
                where: str = "drive") -> MotorUnits:
    """The drive's units from its factor group (``get``: an object's value, None where the
    drive has not got it); where its positions have no unit of their own, the factory's
    encoder resolution. ConfigError if they cannot be known, or the rated torque cannot."""
    group = FactorGroup.read(get)
    try:
        try:
            motor = motor_units(group, where)
        except ConfigError:
            if factory.counts_per_rev is None or group.encoder is not None:
                raise
            motor = motor_units(replace(group, encoder=(factory.counts_per_rev, 1)), where)
    except ZeroDivisionError:
        raise ConfigError(f"{where}: a ratio of its factor group has a zero term") from None
    if not all(math.isfinite(v) and v > 0 for v in (motor.position_per_rad,
                                                    motor.velocity_per_rad_s)):
        raise ConfigError(f"{where}: its factor group gives positions no usable unit "
                          f"({motor.position_per_rad:g} per motor rad, velocities "
                          f"{motor.velocity_per_rad_s:g} per rad/s), e.g. 0x608F:01 = 0: give "
                          "the axis counts_per_rev in the cabinet file")
    if motor.rated_torque is None and factory.rated_torque is None:
        raise ConfigError(f"{where}: the motor's rated torque is not known (no 0x6076, or 0, "
                          "and no rated_torque in the cabinet file)")
    return motor


class ParameterCache:
    """The :class:`Parameters` of one store, read again only when its
    :attr:`~sim_target.object_store.ObjectStore.generation` has moved (an SDO write, an RPDO
    mapping a parameter, a reset), not at every step. ``factory``: the drive's defaults for
    what its EDS lacks; ``where`` names the drive in messages."""

    def __init__(self, store: ObjectStore, factory: Factory | None = None,
                 where: str = "drive") -> None:
        self._store = store
        self._factory = factory or Factory()
        self._own = own_objects(store.dictionary)
        self._where = where
        self._read: Parameters | None = None

    def current(self) -> Parameters:
        """The parameters, read again if anything was written through the store since."""
        p = self._read
        if p is None or p.generation != self._store.generation:
            p = self._read = Parameters.read(self._store, self._factory, own=self._own,
                                             where=self._where)
        return p

    def check_write(self, key: ObjectKey, value: Value) -> None:
        """Refuse (``SdoAbort`` 0x06090030) an SDO write the drive cannot take: a mode of
        operation it does not run (the cyclic modes of its 0x6502), and a factor-group value
        that would leave it without units (a zero term, no unit)."""
        if key == MODES_OF_OPERATION and value not in self.current().modes:
            raise SdoAbort(ABORT_INVALID_VALUE)
        if key in UNIT_OBJECTS:
            get = _getter(self._store)
            try:
                drive_units(lambda k: value if k == key and isinstance(value, int)
                            else get(k), self._factory, self._where)
            except ConfigError:
                raise SdoAbort(ABORT_INVALID_VALUE) from None


def _getter(store: ObjectStore) -> Callable[[ObjectKey], int | None]:
    """An object's integer value, None where the drive has not got the object."""
    values, dictionary = store.values, store.dictionary

    def get(key: ObjectKey) -> int | None:
        if key not in dictionary:
            return None
        value = values[key]
        return value if isinstance(value, int) and not isinstance(value, bool) else None

    return get


def _cycle_time(get: Callable[[ObjectKey], int | None], period_us: int,
                factory: Factory) -> float:
    """s: 0x1006 (µs), else 0x60C2 (value × 10^index s), else the factory's."""
    if period_us:
        return period_us * 1e-6
    value, index = get((0x60C2, 1)), get((0x60C2, 2))
    if value and index is not None:
        return value * 10.0 ** index
    return factory.cycle_time


def _or(value: int | None, default: int) -> int:
    return default if value is None else value


def _real(store: Mapping[ObjectKey, object], key: ObjectKey, default: float) -> float:
    value = store.get(key, default)
    return float(value) if isinstance(value, int | float) else default
