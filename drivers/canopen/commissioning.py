"""Commissioning over SDO: every object the master writes to a drive, from what the drive has.

The commissioning writes are data (:class:`SdoWrite` entries with the reason for each), built from
the cabinet and the drive's profile (its EDS, and what it reports: ``drive_profile``); the master
writes nothing that is not in them. An object the drive lacks is not written and its consequence
is noted; motor and feedback parameters are written only where the cabinet file says so
(``write_units``). PDO mappings follow CiA 301 §7.5.2.35: disable the PDO (COB-ID bit 31, bit 30
as the drive has it), clear the mapping count, write the entries, set the count, set the
transmission type, enable the PDO; a read-only mapping is used as the drive has it. Unused PDOs
are left disabled.

Every value is checked against its object's data type and the EDS LowLimit..HighLimit when the
writes are built (``load_cabinet`` builds them): a value that does not fit is a ConfigError naming
the cabinet file, the axis, the key it comes from and the allowed range, before anything is sent.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction

from drivers.cabinet import AxisConfig, CabinetConfig
from drivers.canopen import cob
from drivers.canopen.datatypes import DataType
from drivers.canopen.drive_profile import DriveProfile, eds_profile
from drivers.canopen.eds import ObjectInfo, lookup
from drivers.canopen.guarding import (
    DEFAULT_LIFE_TIME_FACTOR,
    GUARD_TIME,
    LIFE_TIME_FACTOR,
    GuardTimes,
)
from drivers.canopen.layout import AxisLayout
from drivers.canopen.pdo import COB_ID_NO_RTR, PdoMap
from drivers.errors import ConfigError


@dataclass(frozen=True)
class SdoWrite:
    node_id: int
    index: int
    subindex: int
    data_type: int
    value: int | float
    why: str

    def __str__(self) -> str:
        return (f"node {self.node_id} 0x{self.index:04X}:{self.subindex:02X} = {self.value} "
                f"({self.why})")


def interpolation_period(cycle_time: float) -> tuple[int, int]:
    """0x60C2 (value, index) with cycle_time = value * 10**index s, value in 1..255."""
    for index in range(0, -8, -1):
        value = cycle_time / 10.0**index
        if abs(value - round(value)) < 1e-9 * max(1.0, value) and 1 <= round(value) <= 255:
            return round(value), index
    raise ConfigError(f"cycle_time {cycle_time} s cannot be written as value*10^index with an "
                      "8-bit value (0x60C2)")


#: Value range of each numeric data type (CiA 301 table 44).
_RANGES: dict[int, tuple[float, float]] = {
    DataType.BOOLEAN: (0, 1),
    DataType.INTEGER8: (-(2**7), 2**7 - 1), DataType.UNSIGNED8: (0, 2**8 - 1),
    DataType.INTEGER16: (-(2**15), 2**15 - 1), DataType.UNSIGNED16: (0, 2**16 - 1),
    DataType.INTEGER32: (-(2**31), 2**31 - 1), DataType.UNSIGNED32: (0, 2**32 - 1),
    DataType.INTEGER64: (-(2**63), 2**63 - 1), DataType.UNSIGNED64: (0, 2**64 - 1),
    DataType.REAL32: (-3.4028234663852886e38, 3.4028234663852886e38),
    DataType.REAL64: (-1.7976931348623157e308, 1.7976931348623157e308),
}


def allowed_range(info: ObjectInfo) -> tuple[float, float] | None:
    """The values an object accepts: its data type's range narrowed by the EDS LowLimit and
    HighLimit; None for a type without a numeric range."""
    bounds = _RANGES.get(info.data_type)
    if bounds is None:
        return None
    low, high = bounds
    if info.low is not None:
        low = max(low, info.low)
    if info.high is not None:
        high = min(high, info.high)
    return low, high


def _text(bound: float) -> str:
    return str(int(bound)) if float(bound).is_integer() and abs(bound) < 2**64 else f"{bound:g}"


@dataclass(frozen=True)
class Commissioning:
    """What commissioning does: the SDO ``writes`` in order, and ``notes``: every object it
    does not write because the drive has not got it, with the consequence, and what is odd in
    the drive's EDS (one line each, naming the axis)."""

    writes: list[SdoWrite]
    notes: list[str]

    def guarded(self) -> dict[int, GuardTimes]:
        """The nodes given a guard time and a life time factor (0x100C, 0x100D ≠ 0): the master
        guards them (:mod:`drivers.canopen.guarding`)."""
        values = {(w.node_id, w.index, w.subindex): w.value for w in self.writes}
        out = {}
        for node, index, sub in values:
            guard = values.get((node, *GUARD_TIME))
            factor = values.get((node, *LIFE_TIME_FACTOR))
            if (index, sub) == GUARD_TIME and guard and factor:
                out[node] = GuardTimes(int(guard), int(factor))
        return out

    def heartbeat_producers(self) -> frozenset[int]:
        """The nodes given a heartbeat period (0x1017 ≠ 0): the master supervises their
        heartbeats."""
        return frozenset(w.node_id for w in self.writes
                         if (w.index, w.subindex) == (0x1017, 0) and w.value)


#: One write of :meth:`_AxisWrites.optional`: index, sub-index, value, why, the cabinet key.
_Write = tuple[int, int, int | float, str, str | None]


class _AxisWrites:
    def __init__(self, profile: DriveProfile, source: str) -> None:
        self.profile = profile
        self.axis, self.od = profile.axis, profile.od
        self.where = f"{source}: axis {self.axis.name} (node {self.axis.node_id})"
        self.writes: list[SdoWrite] = []
        self.notes: list[str] = []

    def add(self, index: int, sub: int, value: int | float, why: str,
            key: str | None = None) -> None:
        """One write the drive must take; ``key``: the cabinet key the value comes from."""
        info = lookup(self.od, (index, sub), f"commissioning axis {self.axis.name}")
        if not info.writable:
            raise ConfigError(f"axis {self.axis.name}: 0x{index:04X}:{sub:02X} ({info.name}) is "
                              "not writable in the EDS, but commissioning must set it")
        bounds = allowed_range(info)
        if bounds is not None and not bounds[0] <= value <= bounds[1]:  # NaN fails too
            raise ConfigError(
                f"{self.where}: {key or why} gives 0x{index:04X}:{sub:02X} ({info.name}) = "
                f"{value}, outside its allowed range {_text(bounds[0])}..{_text(bounds[1])} "
                f"(data type 0x{info.data_type:04X}, LowLimit/HighLimit of the EDS "
                f"{getattr(self.od, 'source', '')})")
        self.writes.append(SdoWrite(self.axis.node_id, index, sub, info.data_type, value, why))

    def optional(self, writes: list[_Write], consequence: str) -> None:
        """Writes of objects a drive may lack: all of them if it has them all, else none and a
        note saying ``consequence``."""
        missing = [(i, s) for i, s, *_ in writes if not self.profile.writable((i, s))]
        if missing:
            names = ", ".join(f"0x{i:04X}:{s:02X}" for i, s in missing)
            self.notes.append(f"axis {self.axis.name}: not written, the drive has no writable "
                              f"{names}: {consequence}")
            return
        for index, sub, value, why, key in writes:
            self.add(index, sub, value, why, key)

    def pdo(self, pdo: PdoMap | None, number: int, rx: bool) -> None:
        kind = "RPDO" if rx else "TPDO"
        comm = (0x1400 if rx else 0x1800) + number - 1
        mapping = (0x1600 if rx else 0x1A00) + number - 1
        if not self.profile.has((comm, 1)):
            return  # the drive has no such PDO (the layout made sure nothing needs it)
        raw_default = self.od[(comm, 1)].default
        default = raw_default if isinstance(raw_default, int) else None
        no_rtr = default is not None and bool(default & COB_ID_NO_RTR)
        default_cob = cob.rpdo(number, self.axis.node_id) if rx else cob.tpdo(number,
                                                                              self.axis.node_id)
        cob_id = pdo.cob_id_value if pdo else default_cob | (COB_ID_NO_RTR if no_rtr else 0)
        if not self.profile.writable((comm, 1)):
            if pdo is None or default != pdo.cob_id_value:
                needs = f"0x{pdo.cob_id_value:08X}" if pdo else "it disabled"
                raise ConfigError(f"{self.where}: {kind}{number}'s COB-ID is read-only "
                                  f"(0x{default or 0:08X} in the EDS): the layout needs {needs}")
            self.notes.append(f"axis {self.axis.name}: {kind}{number}'s COB-ID is read-only: "
                              "used as the drive has it")
        else:
            self.add(comm, 1, cob_id | cob.COB_ID_INVALID, f"{kind}{number} disable")
        if pdo is None:
            return
        key = "rpdos" if rx else "tpdos"
        if pdo.static:
            self.notes.append(f"axis {self.axis.name}: {kind}{number}'s mapping is read-only: "
                              "used as the drive has it (read back at commissioning)")
        else:
            self.add(mapping, 0, 0, f"{kind}{number} clear mapping")
            for i, entry in enumerate(pdo.entries, start=1):
                self.add(mapping, i, entry.mapping_value, f"{kind}{number} entry {i}", key)
            self.add(mapping, 0, len(pdo.entries), f"{kind}{number} {len(pdo.entries)} entries",
                     key)
        self.add(comm, 2, pdo.transmission_type, f"{kind}{number} transmission type")
        if self.profile.writable((comm, 1)):
            self.add(comm, 1, cob_id, f"{kind}{number} enable on COB-ID 0x{pdo.cob_id:03X}")


#: 0x6007 abort connection option code: quick stop (CiA 402-2), where the drive takes it.
ABORT_QUICK_STOP, ABORT_FAULT = 3, 1


def commissioning_writes(cabinet: CabinetConfig, layouts: tuple[AxisLayout, ...],
                         profiles: Sequence[DriveProfile] | None = None) -> Commissioning:
    """Every SDO write, in order, that brings the cabinet's drives to their configuration, for
    the drives as ``profiles`` describes them (None: as their EDS files do)."""
    if profiles is None:
        profiles = [eds_profile(cabinet, layout.axis) for layout in layouts]
    writes: list[SdoWrite] = []
    notes: list[str] = []
    value, index = interpolation_period(cabinet.bus.cycle_time)
    source = str(cabinet.source) if cabinet.source is not None else "cabinet"
    m = cabinet.master
    consumer_ms = round(m.drive_heartbeat_timeout * 1e3)
    if consumer_ms > 0xFFFF:  # the low 16 bits of 0x1016:1; more would change the node id
        raise ConfigError(f"{source}: [master] drive_heartbeat_timeout = "
                          f"{m.drive_heartbeat_timeout} s is {consumer_ms} ms; 0x1016:01 holds "
                          "1..65535 ms")
    for layout, profile in zip(layouts, profiles, strict=True):
        a, units = layout.axis, profile.units
        out = _AxisWrites(profile, source)
        out.notes += [f"axis {a.name}: {note}" for note in profile.notes]
        cpr = abs(units.position_per_rad)
        lo, hi = sorted((units.position(a.position_limits[0]),
                         units.position(a.position_limits[1])))
        out.optional([(0x1006, 0, round(cabinet.bus.cycle_time * 1e6),
                       "communication cycle period, µs", "[bus] cycle_time")],
                     "the drive does not learn the SYNC period and does not supervise SYNC")
        out.optional([(0x60C2, 1, value, "interpolation period value", "[bus] cycle_time"),
                      (0x60C2, 2, index, "interpolation period index (10^index s)",
                       "[bus] cycle_time")], "the drive interpolates on its own period")
        _error_control(out, cabinet, consumer_ms)
        if a.write_units:
            _units(out, a)
        out.optional([(0x6065, 0, max(1, round(a.following_error_window * cpr)),
                       "following error window, position units", "following_error_window")],
                     "the following error is supervised by the master only")
        out.optional([(0x6066, 0, round(a.following_error_timeout * 1e3),
                       "following error timeout, ms", "following_error_timeout")],
                     "the drive's own following-error time")
        out.optional([(0x607D, 1, lo, "software position limit min, position units",
                       "position_limits"),
                      (0x607D, 2, hi, "software position limit max, position units",
                       "position_limits")],
                     "the drive has no software limits: the master's supervisor checks the "
                     "joint limits")
        out.optional([(0x605A, 0, a.quick_stop_option, "quick stop option code",
                       "quick_stop_option")], "the drive's own quick stop reaction")
        out.optional([(0x6085, 0, min(2**32 - 1, round(a.quick_stop_deceleration * cpr)),
                       "quick stop deceleration, position units/s²",
                       "quick_stop_deceleration")], "the drive's own quick stop ramp")
        _abort_option(out)
        if a.servo_gains is not None:
            for sub, gain, what in zip((1, 2, 3), a.servo_gains,
                                       ("position loop gain, 1/s", "velocity loop gain, N·m·s/rad",
                                        "velocity integral gain, N·m/rad"), strict=True):
                out.add(0x2010, sub, gain, f"drive servo {what} (link side)", "servo_gains")
        for number in range(1, 5):
            out.pdo(layout.rpdos[number - 1] if number <= len(layout.rpdos) else None, number,
                    True)
            out.pdo(layout.tpdos[number - 1] if number <= len(layout.tpdos) else None, number,
                    False)
        out.add(0x6060, 0, int(a.mode), f"mode of operation {a.mode.name}", "mode")
        writes += out.writes
        notes += out.notes
    return Commissioning(writes, notes)


def _error_control(out: _AxisWrites, cabinet: CabinetConfig, consumer_ms: int) -> None:
    """How the drive and the master watch each other (CiA 301 §7.2.8.3.2): the drive's
    heartbeat (0x1017) and its consumer of the master's (0x1016) where it has them; where it
    lacks either but has a guard time and a life time factor (0x100C, 0x100D), node guarding
    instead: the master guards it every heartbeat period (``[timeouts] heartbeat_producer``),
    and the drive stops when no request comes for 3 of them (docs/node-guarding-fallback.md)."""
    a, p, m = out.axis, out.profile, cabinet.master
    producer_ms = round(cabinet.timeouts.heartbeat_producer * 1e3)
    heartbeat: list[_Write] = [(0x1017, 0, producer_ms, "producer heartbeat, ms",
                                "[timeouts] heartbeat_producer")]
    consumer: list[_Write] = [(0x1016, 1, (m.node_id << 16) | consumer_ms,
                               "consume the master's heartbeat (node << 16 | ms)",
                               "[master] node_id, drive_heartbeat_timeout")]
    guards = p.writable(GUARD_TIME) and p.writable(LIFE_TIME_FACTOR)
    has_consumer = p.writable((0x1016, 1))
    if not guards or (has_consumer and p.writable((0x1017, 0))):
        out.optional(heartbeat, "the drive sends no heartbeat: the master cannot tell it is "
                                "lost (only by its missing TPDOs)")
        out.optional(consumer, "the drive does not watch the master's heartbeat: a lost master "
                               "does not stop it (no node guarding either)")
        return
    guard_ms, factor = max(1, producer_ms), DEFAULT_LIFE_TIME_FACTOR
    life_ms = guard_ms * factor
    if has_consumer:  # it sends no heartbeat: guarded, and it still watches the master's
        out.add(*consumer[0])
        out.notes.append(f"axis {a.name}: the drive sends no heartbeat (no writable 0x1017): "
                         f"node guarding instead: the master guards it every {guard_ms} ms "
                         f"(0x100C) and reports it lost after {life_ms} ms without an answer "
                         f"(0x100D = {factor}, the drive's life time too)")
    else:
        if p.writable((0x1017, 0)):  # one error-control protocol per node (CiA 301)
            out.add(0x1017, 0, 0, "producer heartbeat off: the drive is guarded instead")
        out.notes.append(f"axis {a.name}: the drive has no writable 0x1016 (heartbeat "
                         f"consumer): it is life-guarded instead: the master guards it every "
                         f"{guard_ms} ms (0x100C) and reports it lost after {life_ms} ms "
                         f"without an answer; the drive stops when no request comes for "
                         f"{life_ms} ms (0x100D = {factor})")
    out.add(*GUARD_TIME, guard_ms, "guard time, ms (node guarding)",
            "[timeouts] heartbeat_producer")
    out.add(*LIFE_TIME_FACTOR, factor, "life time factor (life time = guard time × factor)")


def _units(out: _AxisWrites, a: AxisConfig) -> None:
    """``write_units``: the file's motor and feedback parameters into the drive."""
    if a.counts_per_rev is not None:
        out.add(0x608F, 1, a.counts_per_rev, "encoder increments per motor revolution",
                "counts_per_rev")
        out.add(0x608F, 2, 1, "motor revolutions")
    if a.gear_ratio is not None:
        gear = Fraction(abs(a.gear_ratio)).limit_denominator(1000)
        out.add(0x6091, 1, gear.numerator, "gear ratio: motor revolutions", "gear_ratio")
        out.add(0x6091, 2, gear.denominator, "gear ratio: shaft revolutions", "gear_ratio")
    if a.rated_torque is not None:
        out.add(0x6076, 0, round(a.rated_torque * 1e3), "motor rated torque, mN·m",
                "rated_torque")
    if a.max_torque is not None:
        out.add(0x6072, 0, round(a.max_torque * 1e3), "max torque, per mille of rated",
                "max_torque")


def _abort_option(out: _AxisWrites) -> None:
    """0x6007: what the drive does when its connection to the master is lost (a missed
    heartbeat, a bus-off): a quick stop where the drive takes it, else a fault."""
    key = (0x6007, 0)
    if not out.profile.writable(key):
        out.notes.append(f"axis {out.axis.name}: no writable 0x6007 (abort connection option): "
                         "the drive's own reaction to a lost connection")
        return
    bounds = allowed_range(out.od[key])
    code = ABORT_QUICK_STOP if bounds is None or bounds[0] <= 3 <= bounds[1] else ABORT_FAULT
    out.add(0x6007, 0, code, "abort connection option: " + (
        "quick stop" if code == ABORT_QUICK_STOP else "fault"))
