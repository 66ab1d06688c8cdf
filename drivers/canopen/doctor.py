"""``hil doctor``: the bring-up report of a cabinet's drives, read over SDO; nothing is written.

Per axis: identity and supported modes; the PDO mappings as the drive holds them now (read back
and decoded); its units and where they come from; its heartbeat and guarding set-up; its error
register and error history; and the commissioning the master would do for it, with every object
it would skip and why. The drives are only read: no NMT command, no SDO download, no PDO.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import can

from drivers.cabinet import AxisConfig, CabinetConfig
from drivers.canopen import cob
from drivers.canopen.bring_up import read_profiles
from drivers.canopen.commissioning import commissioning_writes
from drivers.canopen.datatypes import DataType
from drivers.canopen.drive_profile import DriveProfile, axis_where, modes_text
from drivers.canopen.emcy import describe, describe_register
from drivers.canopen.layout import axis_layouts
from drivers.canopen.network import Network
from drivers.canopen.objects import name_of
from drivers.canopen.pdo import COB_ID_NO_RTR, unpack_mapping_value
from drivers.canopen.sdo import SdoClient
from drivers.canopen.sdo_codec import SdoAbortError
from drivers.errors import ConfigError, HilError

REFUSED = "commissioning: refused, nothing would be written: "


@dataclass
class AxisReport:
    """What ``hil doctor`` found of one axis' drive (``error``: why it could not be read)."""

    axis: AxisConfig
    lines: list[str] = field(default_factory=list)
    error: str | None = None
    refused: bool = False  # read, but its commissioning would be refused (said in the lines)


def doctor(cabinet: CabinetConfig, bus: can.BusABC, *, timeout: float = 0.5) -> list[AxisReport]:
    """Read every axis' drive of ``cabinet`` on ``bus`` (opened by the caller)."""
    network = Network(bus, cabinet.node_ids, heartbeat_timeout=3600.0)
    sdo = {n: SdoClient(n, network, timeout=timeout) for n in cabinet.node_ids}
    reports = []
    for axis in cabinet.axes:
        report = AxisReport(axis)
        one = CabinetConfig(cabinet.source, cabinet.bus, (axis,), cabinet.timeouts,
                            cabinet.master, cabinet.robot)
        try:
            (profile,) = read_profiles(one, sdo, check=False)
            report.lines += _device_type(sdo[axis.node_id]) + _identity(profile)
            report.lines += _pdos(profile, sdo[axis.node_id])
            report.lines += _supervision(profile, sdo[axis.node_id])
            report.lines += error_lines(sdo[axis.node_id])
            commissioning = _commissioning(one, profile)
            report.lines += commissioning
            report.refused = commissioning[0].startswith(REFUSED)
        except (HilError, ConfigError) as exc:
            report.error = str(exc)
        reports.append(report)
    return reports


def format_doctor(reports: list[AxisReport]) -> str:
    out = []
    for r in reports:
        out.append(f"axis {r.axis.name} (node {r.axis.node_id}), EDS {r.axis.eds}:")
        out += [f"  {line}" for line in r.lines]
        if r.error is not None:
            out.append(f"  NOT READ: {r.error}")
    return "\n".join(out)


def _read(client: SdoClient, index: int, sub: int, data_type: int) -> int | None:
    try:
        value = client.read(index, sub, data_type)
    except SdoAbortError:
        return None
    return value if isinstance(value, int) else None


def _hex(value: int | None) -> str:
    return "-" if value is None else f"0x{value:08X}"


def _device_type(client: SdoClient) -> list[str]:
    value = _read(client, 0x1000, 0, DataType.UNSIGNED32)
    if not isinstance(value, int):
        return ["device type: not read (0x1000)"]
    return [f"device type: 0x{value:08X} (profile {value & 0xFFFF}, additional information "
            f"0x{value >> 16:04X})"]


def _identity(p: DriveProfile) -> list[str]:
    vendor, product, revision, serial = p.identity
    modes = "not reported (no 0x6502)" if p.modes is None else \
        f"{modes_text(p.modes)} (0x6502 = 0x{p.modes:08X})"
    return [f"identity: vendor {_hex(vendor)}, product {_hex(product)}, revision "
            f"{_hex(revision)}, serial {_hex(serial)}",
            f"modes: {modes}",
            f"units: {p.units.derivation}; {abs(p.units.position_per_rad):.6g} position units "
            f"per link rad, gear {p.units.gear_ratio:g}, rated torque "
            + ("not known" if p.units.rated_torque is None else f"{p.units.rated_torque:g} N·m")]


def _pdos(p: DriveProfile, client: SdoClient) -> list[str]:
    lines = []
    for rx in (True, False):
        for number in range(1, 5):
            comm = (0x1400 if rx else 0x1800) + number - 1
            if not p.has((comm, 1)):
                break
            kind = f"{'RPDO' if rx else 'TPDO'}{number}"
            cob_id = _read(client, comm, 1, DataType.UNSIGNED32)
            kind_of = _read(client, comm, 2, DataType.UNSIGNED8)
            count = _read(client, comm + 0x200, 0, DataType.UNSIGNED8)
            entries = []
            for sub in range(1, (count or 0) + 1):
                value = _read(client, comm + 0x200, sub, DataType.UNSIGNED32)
                if value is not None:
                    key, bits = unpack_mapping_value(value)
                    entries.append(f"{name_of(key)}/{bits}")
            if cob_id is None:
                lines.append(f"{kind}: not readable")
                continue
            state = "disabled" if cob_id & cob.COB_ID_INVALID else "enabled"
            rtr = ", no RTR" if cob_id & COB_ID_NO_RTR else ""
            static = "" if p.writable((comm + 0x200, 0)) else ", mapping read-only"
            lines.append(f"{kind}: {state} on 0x{cob_id & 0x7FF:03X}{rtr}, transmission type "
                         f"{kind_of}{static}: {', '.join(entries) or 'nothing mapped'}")
    return lines


def _supervision(p: DriveProfile, client: SdoClient) -> list[str]:
    producer = _read(client, 0x1017, 0, DataType.UNSIGNED16) if p.has((0x1017, 0)) else None
    consumer = _read(client, 0x1016, 1, DataType.UNSIGNED32) if p.has((0x1016, 1)) else None
    guard = _read(client, 0x100C, 0, DataType.UNSIGNED16) if p.has((0x100C, 0)) else None
    life = _read(client, 0x100D, 0, DataType.UNSIGNED8) if p.has((0x100D, 0)) else None
    sync = _read(client, 0x1006, 0, DataType.UNSIGNED32) if p.has((0x1006, 0)) else None
    return [
        "heartbeat: produces " + ("no heartbeat (no 0x1017)" if producer is None
                                  else f"every {producer} ms" if producer else "none (0 ms)")
        + "; consumes " + ("nothing (no 0x1016)" if consumer is None else "nothing" if
                           not consumer & 0xFFFF else
                           f"node {consumer >> 16 & 0x7F} within {consumer & 0xFFFF} ms"),
        "node guarding: " + _guarding(guard, life, p.has((0x100D, 0))),
        "SYNC: " + ("no 0x1006" if sync is None else "period not set (0: not supervised)"
                    if sync == 0 else f"period {sync} µs, supervised")]


def _guarding(guard: int | None, life: int | None, has_life: bool) -> str:
    """The drive's node guarding now (0x100C, 0x100D); commissioning sets it where the drive
    has no heartbeat consumer (docs/node-guarding-fallback.md)."""
    if guard is None:
        return "not supported (no 0x100C)"
    if not has_life:
        return f"guard time {guard} ms, no 0x100D (no life guarding)"
    if not guard or not life:
        return f"off (guard time {guard} ms, life time factor {life})"
    return f"guard time {guard} ms, life time factor {life} (life time {guard * life} ms)"


def error_lines(client: SdoClient) -> list[str]:
    """A drive's error register (0x1001) and error history (0x1003, newest first), in words;
    an object it has not got is said so."""
    register = _read(client, 0x1001, 0, DataType.UNSIGNED8)
    count = _read(client, 0x1003, 0, DataType.UNSIGNED8)
    history = []
    for sub in range(1, (count or 0) + 1):
        value = _read(client, 0x1003, sub, DataType.UNSIGNED32)
        if value is not None:
            history.append(f"0x{value & 0xFFFF:04X} {describe(value & 0xFFFF)}")
    return [f"error register: {'-' if register is None else describe_register(register)}",
            "error history: " + ("no 0x1003" if count is None else "; ".join(history)
                                 or "empty")]


def _commissioning(cabinet: CabinetConfig, p: DriveProfile) -> list[str]:
    if p.refusals:
        return [REFUSED
                + "; ".join(r.removeprefix(f"{axis_where(cabinet, p.axis)}: ")
                            for r in p.refusals)]
    try:
        done = commissioning_writes(cabinet, axis_layouts(cabinet), [p])
    except ConfigError as exc:
        return [f"{REFUSED}{exc}"]
    notes = [note.removeprefix(f"axis {p.axis.name}: ") for note in done.notes]
    return [f"commissioning: {len(done.writes)} SDO writes"] + [
        f"  {'skipped' if note.startswith('not written') else 'noted'}: {note}"
        for note in notes] + [f"  {w}" for w in done.writes]
