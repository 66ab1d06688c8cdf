"""What an axis' drive is: its identity, its modes, its units and which objects it has; from its
EDS before anything is sent (``hil plan``), or as the drive reports itself (commissioning)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

from drivers.cabinet import AxisConfig, CabinetConfig
from drivers.canopen.cia402 import Mode
from drivers.canopen.eds import Dictionary, load_dictionary
from drivers.canopen.objects import TARGET_TORQUE, TORQUE_OFFSET, ObjectKey
from drivers.canopen.units import AxisUnits, FactorGroup, axis_units
from drivers.errors import ConfigError

SUPPORTED_MODES: ObjectKey = (0x6502, 0)
IDENTITY = ((0x1018, 1), (0x1018, 2), (0x1018, 3), (0x1018, 4))
#: 0x6502 bits (CiA 402-2): the mode each bit says the drive has.
MODE_BITS = {0: "PP", 1: "VL", 2: "PV", 3: "TQ", 5: "HM", 6: "IP", 7: "CSP", 8: "CSV",
             9: "CST", 10: "CSTCA"}
CYCLIC_BITS = {Mode.CSP: 7, Mode.CSV: 8, Mode.CST: 9}


def modes_text(bits: int) -> str:
    """The modes of a 0x6502 value in words, e.g. ``PP, PV, HM, IP``."""
    names = [name for bit, name in MODE_BITS.items() if bits >> bit & 1]
    if bits >> 16:
        names.append(f"manufacturer 0x{bits >> 16:04X}")
    return ", ".join(names) or "none"


@dataclass(frozen=True)
class DriveProfile:
    """One axis' drive.

    Attributes:
        axis: its axis of the cabinet file.
        od: its object dictionary (the EDS).
        online: read from the drive (False: from its EDS, before anything is sent).
        identity: 0x1018 vendor id, product code, revision, serial (None: not known).
        modes: 0x6502 (None: not known: the EDS gives no default, or the drive has no 0x6502).
        factor: its factor group as it reports it (online) or its EDS defaults say.
        units: the axis' link-side SI conversions.
        notes: what the drive lacks and its consequence, and what was odd (one line each).
        refusals: why the axis cannot run on this drive as the file sets it up (a mode it lacks,
            torques without a rated torque); a profile made with ``check=True`` has none, it
            raised the first.
    """

    axis: AxisConfig
    od: Dictionary
    online: bool
    identity: tuple[int | None, ...]
    modes: int | None
    factor: FactorGroup
    units: AxisUnits
    notes: tuple[str, ...] = field(default=())
    refusals: tuple[str, ...] = field(default=())

    def has(self, key: ObjectKey) -> bool:
        """The drive has the object (and its EDS entry is usable)."""
        info = self.od.get(key)
        return info is not None and info.usable

    def writable(self, key: ObjectKey) -> bool:
        info = self.od.get(key)
        return info is not None and info.usable and info.writable


def axis_where(cabinet: CabinetConfig, axis: AxisConfig) -> str:
    """How an error names an axis: the cabinet file, the axis and its node."""
    return f"{cabinet.source or 'cabinet'}: axis {axis.name} (node {axis.node_id})"


def eds_profile(cabinet: CabinetConfig, axis: AxisConfig) -> DriveProfile:
    """The drive as its EDS describes it (defaults for what a drive reports)."""
    od = load_dictionary(cabinet.eds_path(axis), axis.node_id)

    def default(key: ObjectKey) -> int | None:
        info = od.get(key)
        value = None if info is None else info.default
        return value if isinstance(value, int) and not isinstance(value, bool) else None

    return _profile(cabinet, axis, od, False, default, check=True)


def read_profile(cabinet: CabinetConfig, axis: AxisConfig,
                 read: Callable[[ObjectKey, int], int | None], *,
                 check: bool = True) -> DriveProfile:
    """The drive as it reports itself: ``read(key, data_type)`` is its value over SDO, None if
    the drive aborts (an object its EDS has and its firmware has not). Refuses (ConfigError) an
    identity other than the cabinet file's; with ``check``, also what the profile's
    ``refusals`` would list (False: the profile lists them, for a report)."""
    od = load_dictionary(cabinet.eds_path(axis), axis.node_id)

    def value(key: ObjectKey) -> int | None:
        info = od.get(key)
        if info is None or not info.usable or not info.readable:
            return None
        return read(key, info.data_type)

    profile = _profile(cabinet, axis, od, True, value, check=check)
    expected = axis.identity
    if expected is not None:
        for name, want, have in (("vendor id", expected.vendor_id, profile.identity[0]),
                                 ("product code", expected.product_code, profile.identity[1])):
            if want is not None and have != want:
                have_text = "nothing" if have is None else f"0x{have:08X}"
                raise ConfigError(f"{axis_where(cabinet, axis)}: 0x1018 {name} is {have_text}, the "
                                  f"cabinet file's identity says 0x{want:08X}: is this the "
                                  "drive the file describes?")
    return profile


def _profile(cabinet: CabinetConfig, axis: AxisConfig, od: Dictionary, online: bool,
             value: Callable[[ObjectKey], int | None], *, check: bool) -> DriveProfile:
    where = axis_where(cabinet, axis)
    notes: list[str] = [] if online else list(od.warnings)
    refusals: list[str] = []
    modes = value(SUPPORTED_MODES)
    if modes is None:
        notes.append("supported modes (0x6502) not known" + (
            ": the drive has no 0x6502; the mode handshake (0x6061) decides" if online
            else ": the EDS gives no default; read from the drive at commissioning"))
    else:
        said = "the drive reports" if online else f"its EDS {od.source} says"
        cyclic = [m for m, bit in CYCLIC_BITS.items() if modes >> bit & 1]
        if not cyclic:
            refusals.append(f"{where}: the drive has no cyclic synchronous mode (0x6502 = "
                            f"0x{modes:08X}: {modes_text(modes)}, {said}); hil-bridge drives "
                            "a robot in CSP, CSV or CST")
        elif axis.mode not in cyclic:
            refusals.append(f"{where}: mode = {axis.mode.name.lower()}, but the drive has "
                            f"only {modes_text(modes)} (0x6502 = 0x{modes:08X}, {said}): "
                            f"choose {' or '.join(m.name.lower() for m in cyclic)}")
        if check and refusals:
            raise ConfigError(refusals[0])
    factor = FactorGroup.read(value)
    if axis.write_units or not online:
        # the file's values are what the drive will hold (written), or what it is expected to
        # report (checked online): offline, the EDS defaults stand only where the file is silent
        factor = replace(
            factor,
            encoder=None if axis.counts_per_rev is not None else factor.encoder,
            gear=None if axis.gear_ratio is not None else factor.gear,
            rated_torque=None if axis.rated_torque is not None else factor.rated_torque)
    units = axis_units(factor, direction=axis.direction, zero_offset=axis.zero_offset,
                       counts_per_rev=axis.counts_per_rev, gear_ratio=axis.gear_ratio,
                       rated_torque=axis.rated_torque, where=where)
    torque_objects = {key for pdo in axis.rpdos for key in pdo} & {TARGET_TORQUE, TORQUE_OFFSET}
    if units.rated_torque is None and (axis.mode == Mode.CST or torque_objects):
        refusals.append(f"{where}: the axis commands torques ({axis.mode.name} or a torque "
                        "offset) but the drive's rated torque is not known (no 0x6076): give "
                        "rated_torque (N·m) for the axis")
        if check:
            raise ConfigError(refusals[-1])
    notes.append(f"units: {units.derivation}")
    identity = tuple(value(key) for key in IDENTITY)
    return DriveProfile(axis, od, online, identity, modes, factor, units, tuple(notes),
                        tuple(refusals))
