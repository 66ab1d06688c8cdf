"""The virtual drive as any vendor's drive (docs/virtual-drive-any-vendor-eds.md).

1. Small EDS fixtures this test writes itself, each reproducing one quirk of a real drive's EDS:
   objects missing, a static (read-only) PDO mapping, a default COB-ID with bit 30, a signed hex
   default, no cyclic mode, positions in 0.1° (0x60A8), defaults the loader cannot use. The
   drive is driven through frames, as a master would (SDO, NMT, SYNC).
2. The factory parameters (docs/virtual-drive-factory-parameters.md), the SYNC watchdog
   (docs/virtual-drive-sync-watchdog.md), the clock object 0x5FF0
   (docs/virtual-drive-clock-object.md) and the units from the factor group
   (docs/virtual-drive-units-from-the-factor-group.md).
3. With ``../shared/eds`` (CI has it): a cabinet serving each public vendor file, read over SDO
   by python canopen as a master would read it.
"""

from __future__ import annotations

import logging
import math
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import canopen
import pytest

from drivers.cabinet import AxisConfig, CabinetConfig
from drivers.cabinet_file import load_cabinet, parse_cabinet
from drivers.canopen import cob, nmt
from drivers.canopen.cia402 import Mode, State
from drivers.canopen.datatypes import DataType, decode, encode
from drivers.canopen.eds import load_dictionary
from drivers.canopen.sdo_codec import (
    ABORT_INVALID_VALUE,
    ABORT_OBJECT_DOES_NOT_EXIST,
    ABORT_READ_ONLY,
    ABORT_UNSUPPORTED_ACCESS,
    download_initiate_expedited,
    upload_initiate_request,
)
from drivers.canopen.units import FactorGroup, motor_units
from drivers.errors import ConfigError
from sim_target import factory
from sim_target.cabinet import VirtualCabinet, ideal_plant, machine_gears, motor_angle
from sim_target.drive import VirtualDrive
from sim_target.factory import CIA402_SERVO, Factory
from sim_target.plant import AxisCommand, AxisState

ROOT = Path(__file__).resolve().parents[1]
SHARED_EDS = ROOT.parent / "shared" / "eds"
NODE = 4
U8, U16, U32, I8, I16, I32 = 0x05, 0x06, 0x07, 0x02, 0x03, 0x04

# -- EDS fixtures -------------------------------------------------------------------------------

Entry = tuple[str, int, str, str, bool]  # name, data type, access, DefaultValue ("": none), PDO


def var(name: str, dtype: int, access: str, default: str = "0", pdo: bool = False) -> Entry:
    return (name, dtype, access, default, pdo)


def record(*entries: Entry) -> list[Entry]:
    """A record: sub 0 (the highest sub-index) and ``entries`` as subs 1, 2, ..."""
    return [var("Highest sub-index supported", U8, "ro", str(len(entries))), *entries]


def mapping(entries: list[str], *, capacity: int = 4, access: str = "rw") -> list[Entry]:
    """A PDO mapping parameter: ``entries`` (hex mapping values), room for ``capacity``."""
    subs = [var(f"Mapping entry {i + 1}", U32, access, entries[i] if i < len(entries) else "0")
            for i in range(capacity)]
    return [var("Number of mapped objects", U8, access, str(len(entries))), *subs]


def base_objects() -> dict[int, Entry | list[Entry]]:
    """A small vendor's CiA 402 drive: identity, PDO1 both ways, CSP/CSV/CST, encoder and gear,
    rated torque. It lacks on purpose 0x1006, 0x1016, 0x60C2, 0x6072, 0x6065/0x6066, 0x607D,
    0x605A, 0x6085, 0x60B1/0x60B2, and the virtual drive's manufacturer objects."""
    return {
        0x1000: var("Device type", U32, "ro", "0x00020192"),
        0x1001: var("Error register", U8, "ro", "0"),
        0x1008: var("Manufacturer device name", 0x09, "const", "Fixture drive"),
        0x1017: var("Producer heartbeat time", U16, "rw", "0"),
        0x1018: record(var("Vendor-ID", U32, "ro", "0x000000AB"),
                       var("Product code", U32, "ro", "0x00001234"),
                       var("Revision number", U32, "ro", "0x00010002"),
                       var("Serial number", U32, "ro", "$NODEID+0x100")),
        0x1400: record(var("COB-ID", U32, "rw", "$NODEID+0x200"),
                       var("Transmission type", U8, "rw", "1")),
        0x1600: mapping(["0x60400010", "0x607A0020"]),
        0x1800: record(var("COB-ID", U32, "rw", "$NODEID+0x180"),
                       var("Transmission type", U8, "rw", "1")),
        0x1A00: mapping(["0x60410010", "0x60640020"]),
        0x6040: var("Controlword", U16, "rw", "0", True),
        0x6041: var("Statusword", U16, "ro", "0", True),
        0x6060: var("Modes of operation", I8, "rw", "8", True),
        0x6061: var("Modes of operation display", I8, "ro", "0", True),
        0x6064: var("Position actual value", I32, "ro", "0", True),
        0x606C: var("Velocity actual value", I32, "ro", "0", True),
        0x6071: var("Target torque", I16, "rw", "0", True),
        0x6076: var("Motor rated torque", U32, "rw", "500"),
        0x6077: var("Torque actual value", I16, "ro", "0", True),
        0x607A: var("Target position", I32, "rw", "0", True),
        0x608F: record(var("Encoder increments", U32, "rw", "4096"),
                       var("Motor revolutions", U32, "rw", "1")),
        0x6091: record(var("Motor revolutions", U32, "rw", "50"),
                       var("Shaft revolutions", U32, "rw", "1")),
        0x60FF: var("Target velocity", I32, "rw", "0", True),
        0x6502: var("Supported drive modes", U32, "ro", "0x00000380"),
    }


def render(objects: dict[int, Entry | list[Entry]]) -> str:
    """The objects as an EDS (CiA 306) that python canopen's importer reads."""
    out = ["[FileInfo]", "FileName=fixture.eds", "EDSVersion=4.0", "",
           "[DeviceInfo]", "VendorName=Fixture", "ProductName=Fixture drive",
           "NrOfRXPDO=1", "NrOfTXPDO=1", "", "[DummyUsage]",
           *[f"Dummy000{i}={int(i >= 2)}" for i in range(1, 8)], "",
           "[OptionalObjects]", f"SupportedObjects={len(objects)}",
           *[f"{n + 1}=0x{index:04X}" for n, index in enumerate(sorted(objects))], ""]

    def lines(section: str, e: Entry) -> list[str]:
        name, dtype, access, default, pdo = e
        return [f"[{section}]", f"ParameterName={name}", "ObjectType=0x7",
                f"DataType=0x{dtype:04X}", f"AccessType={access}",
                *([f"DefaultValue={default}"] if default != "" else []),
                f"PDOMapping={int(pdo)}", ""]

    for index in sorted(objects):
        obj = objects[index]
        if isinstance(obj, tuple):
            out += lines(f"{index:04X}", obj)
            continue
        out += [f"[{index:04X}]", f"ParameterName=Object {index:04X}", "ObjectType=0x9",
                f"SubNumber={len(obj)}", ""]
        for sub, entry in enumerate(obj):
            out += lines(f"{index:04X}sub{sub:X}", entry)
    return "\n".join(out)


def write_eds(folder: Path, objects: dict[int, Entry | list[Entry]], name: str = "v") -> Path:
    path = folder / f"{name}-{uuid.uuid4().hex[:6]}.eds"
    path.write_text(render(objects))
    return path


# -- a drive on its own, driven by frames -------------------------------------------------------


def msg(can_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


@dataclass
class Wire:
    """One virtual drive and the frames it sent: on its own (``frames`` is its bus), or served
    by a cabinet on the caller's thread (``client``: a bus on the cabinet's channel)."""

    drive: VirtualDrive
    frames: list[can.Message]
    cabinet: VirtualCabinet | None = None
    client: can.BusABC | None = None
    now_ns: int = 0  # the drive's time of the frames delivered (a drive on its own)

    def deliver(self, m: can.Message) -> None:
        """A frame to the drive; what it sends in answer into :attr:`frames`."""
        self.frames.clear()
        if self.cabinet is None or self.client is None:
            self.drive.receive(m, self.now_ns)
            return
        self.client.send(m)
        self.cabinet.serve_pending()
        while (reply := self.client.recv(0.0)) is not None:
            self.frames.append(reply)

    def sdo_read(self, index: int, sub: int, dtype: int) -> Any:
        """The value, or the abort code (an int with the attribute ``abort``)."""
        data = self._sdo(upload_initiate_request(index, sub))
        if data[0] == 0x80:
            return Abort(int.from_bytes(data[4:8], "little"))
        assert data[0] & 0xE0 == 0x40 and data[0] & 0x02, "expedited upload expected"
        size = 4 - ((data[0] >> 2) & 0x03) if data[0] & 0x01 else 4
        raw = bytes(data[4:4 + size])
        if dtype in (U8, U16, U32, I8, I16, I32):  # whatever size the drive answered with
            return int.from_bytes(raw, "little", signed=dtype in (I8, I16, I32))
        return decode(dtype, raw)

    def sdo_write(self, index: int, sub: int, dtype: int, value: int) -> int | None:
        """None when taken, else the abort code."""
        data = self._sdo(download_initiate_expedited(index, sub, encode(dtype, value)))
        return int.from_bytes(data[4:8], "little") if data[0] == 0x80 else None

    def _sdo(self, request: bytes) -> bytes:
        self.deliver(msg(cob.sdo_rx(NODE), request))
        replies = [m for m in self.frames if m.arbitration_id == cob.sdo_tx(NODE)]
        assert len(replies) == 1
        return bytes(replies[0].data)

    def nmt(self, command: nmt.NmtCommand) -> None:
        self.deliver(msg(cob.NMT, nmt.encode_command(command, NODE)))

    def sync(self, actual: AxisState | None = None, now_ns: int = 0) -> AxisCommand:
        self.frames.clear()
        command = self.drive.begin_step(now_ns)
        self.drive.end_step(actual or AxisState(command.position, 0.0, 0.0), 0.001)
        return command

    def enable(self) -> None:
        self.nmt(nmt.NmtCommand.START)
        for cw in (0x06, 0x07, 0x0F):
            assert self.sdo_write(0x6040, 0, U16, cw) is None
        self.sync()
        assert self.drive.state == State.OPERATION_ENABLED


class Abort(int):
    """An SDO abort code read back instead of a value."""


def wire(eds: Path, fact: Factory | None = None) -> Wire:
    frames: list[can.Message] = []
    drive = VirtualDrive(NODE, load_dictionary(eds, NODE), frames.append, fd=False,
                         factory=fact, where="fixture")
    drive.power_on(0)
    return Wire(drive, frames)


def config_for(eds: Path, **axis: Any) -> CabinetConfig:
    """A one-axis cabinet (ideal plant) whose drive serves ``eds``; ``axis``: its keys."""
    return parse_cabinet({
        "bus": {"interface": "virtual", "channel": f"vd-{uuid.uuid4().hex[:8]}", "fd": False,
                "rpdo_layout": "per-axis"},
        "axis": [{"name": "J1", "node_id": NODE, "eds": str(eds),
                  "position_limits": [-3.0, 3.0], **axis}]})


@contextmanager
def cabinet(eds: Path, clock: str = "sync", **axis: Any) -> Iterator[Wire]:
    """:func:`config_for`'s cabinet, started, served on this thread; its drive on a wire."""
    config = config_for(eds, **axis)
    cab = VirtualCabinet(config, clock=clock)
    client = can.Bus(interface="virtual", channel=config.bus.channel)
    try:
        cab.start(threaded=False)
        w = Wire(cab.drives[0], [], cab, client)
        w.deliver(msg(0x7E5, b""))  # nobody's frame: the boot-up is read
        yield w
        assert cab.error is None
    finally:
        cab.shutdown()
        client.shutdown()


# -- 1. fixtures, one quirk each ------------------------------------------------------------


def test_objects_the_eds_lacks_abort_and_the_drive_works_without_them(tmp_path: Path) -> None:
    w = wire(write_eds(tmp_path, base_objects()))
    for index in (0x1006, 0x1016, 0x60C2, 0x6072, 0x6065, 0x607D, 0x605A, 0x6085, 0x2010,
                  0x2100):
        assert w.sdo_read(index, 0, U32) == ABORT_OBJECT_DOES_NOT_EXIST, hex(index)
        assert w.sdo_write(index, 0, U32, 1) == ABORT_OBJECT_DOES_NOT_EXIST, hex(index)
    assert w.sdo_read(0x1018, 9, U32) == 0x06090011  # the object is there, not the sub-index
    p = w.drive.parameters
    assert p.sync_period_ns == 0 and p.cycle_time == Factory().cycle_time  # no 0x1006/0x60C2
    assert p.heartbeat_ms == 0 and p.consumer_timeout_ns == 0  # 0x1017 = 0, no 0x1016
    assert p.torque_limit == math.inf and p.following_window == math.inf
    assert (p.position_min, p.position_max) == (-math.inf, math.inf)
    assert p.quick_stop_option == 2  # CiA 402's default option: ramp, then switch on disabled
    assert p.safe_torque_off == 0 and p.gains == Factory().gains  # not the vendor's 0x2xxx
    # CSP far from the actual position: no following error, no software limit, no clamp
    w.enable()
    assert w.sdo_write(0x607A, 0, I32, 2_000_000_000) is None
    command = w.sync(AxisState(0.0, 0.0, 0.0))
    assert command.powered and command.position == pytest.approx(2e9 / (4096 / (2 * math.pi)))
    w.sync(AxisState(0.0, 0.0, 0.0))
    assert w.drive.fault is None and w.drive.state == State.OPERATION_ENABLED
    # a quick stop ramps at the factory's deceleration (none given: at once), then holds
    assert w.sdo_write(0x6040, 0, U16, 0x02) is None
    assert w.drive.state == State.QUICK_STOP_ACTIVE
    w.sync(AxisState(0.0, 5.0, 0.0))
    assert w.drive.stopped


def test_a_drive_without_rated_torque_takes_the_cabinet_files(tmp_path: Path) -> None:
    objects = base_objects()
    del objects[0x6076]
    eds = write_eds(tmp_path, objects)
    with pytest.raises(ConfigError, match=r"axis J1 \(node 4\): the motor's rated torque is "
                                          "not known.*has no 0x6076.*rated_torque"):
        VirtualCabinet(config_for(eds, gear_ratio=50.0))
    with cabinet(eds, gear_ratio=50.0, rated_torque=2.5) as w:
        assert w.drive.rated_torque == 2.5
        assert w.sdo_read(0x6076, 0, U32) == ABORT_OBJECT_DOES_NOT_EXIST
    w = wire(eds, Factory(rated_torque=2.5))
    w.enable()
    assert w.sdo_write(0x6060, 0, I8, int(Mode.CST)) is None
    assert w.sdo_write(0x6071, 0, I16, 400) is None  # 40 % of 2.5 N·m
    assert w.sync().torque == pytest.approx(1.0)
    w.sync(AxisState(0.0, 0.0, 1.25))
    assert w.sdo_read(0x6077, 0, I16) == 500


def test_a_static_mapping_is_honoured(tmp_path: Path) -> None:
    objects = base_objects()
    objects[0x1A00] = mapping(["0x60410010", "0x606C0020"], access="ro")
    objects[0x1600] = mapping(["0x60400010", "0x60FF0020"], access="const")
    objects[0x606C] = var("Velocity actual value", I32, "ro", "0", False)  # PDOMapping=0
    w = wire(write_eds(tmp_path, objects))
    assert w.sdo_write(0x1800, 1, U32, 0x80000000 | (0x180 + NODE)) is None  # may disable
    assert w.sdo_write(0x1A00, 0, U8, 0) == ABORT_READ_ONLY
    assert w.sdo_write(0x1A00, 1, U32, 0x60640020) == ABORT_READ_ONLY
    assert w.sdo_write(0x1600, 2, U32, 0x607A0020) == ABORT_READ_ONLY
    assert w.sdo_write(0x1800, 1, U32, 0x180 + NODE) is None
    assert [w.sdo_read(0x1A00, s, U32) for s in (0, 1, 2)] == [2, 0x60410010, 0x606C0020]
    w.nmt(nmt.NmtCommand.START)
    assert w.sdo_write(0x6060, 0, I8, int(Mode.CSV)) is None
    for cw in (0x06, 0x07):
        assert w.sdo_write(0x6040, 0, U16, cw) is None
    # the static RPDO: controlword + target velocity, latched to the next SYNC
    w.drive.receive(msg(0x200 + NODE, (0x0F).to_bytes(2, "little")
                        + (8192).to_bytes(4, "little", signed=True)), 0)
    w.sync()
    assert w.drive.state == State.OPERATION_ENABLED
    command = w.sync(AxisState(0.0, 2 * math.pi, 0.0))
    assert command.velocity == pytest.approx(2 * 2 * math.pi)  # 8192 counts/s, 4096 per rev
    tpdos = [m for m in w.frames if m.arbitration_id == 0x180 + NODE]
    assert len(tpdos) == 1 and bytes(tpdos[0].data)[2:] == (4096).to_bytes(4, "little")


def test_a_default_cob_id_with_bit_30_is_kept(tmp_path: Path) -> None:
    objects = base_objects()
    objects[0x1800] = record(var("COB-ID", U32, "rw", "$NODEID+0x40000180"),
                             var("Transmission type", U8, "rw", "1"))
    w = wire(write_eds(tmp_path, objects))
    assert w.sdo_read(0x1800, 1, U32) == 0x40000180 + NODE
    w.nmt(nmt.NmtCommand.START)
    w.sync()
    assert [m.arbitration_id for m in w.frames] == [0x180 + NODE]
    # disabled and enabled again as a master does, keeping bit 30
    assert w.sdo_write(0x1800, 1, U32, 0xC0000180 + NODE) is None
    assert w.sdo_write(0x1800, 1, U32, 0x40000180 + NODE) is None
    assert w.sdo_read(0x1800, 1, U32) == 0x40000180 + NODE
    w.deliver(can.Message(arbitration_id=0x180 + NODE, is_remote_frame=True,
                          is_extended_id=False))
    assert w.frames == []  # no RTR: a remote frame on the TPDO's COB-ID is not answered


def test_a_signed_hex_default_is_its_twos_complement(tmp_path: Path) -> None:
    objects = base_objects()
    objects[0x60C2] = record(var("Interpolation time period value", U8, "rw", "4"),
                             var("Interpolation time index", I8, "rw", "0xFD"))
    objects[0x607D] = record(var("Min position limit", I32, "rw", "0x80000000"),
                             var("Max position limit", I32, "rw", "0x7FFFFFFF"))
    w = wire(write_eds(tmp_path, objects))
    assert w.sdo_read(0x60C2, 2, I8) == -3
    assert w.drive.cycle_time == pytest.approx(0.004)
    assert w.sdo_read(0x607D, 1, I32) == -(2**31)
    p = w.drive.parameters
    assert (p.position_min, p.position_max) == (-(2**31), 2**31 - 1)


def test_a_drive_without_a_cyclic_mode_refuses_them(tmp_path: Path) -> None:
    objects = base_objects()
    objects[0x6502] = var("Supported drive modes", U32, "ro", "0x00000065")  # PP, PV, HM, IP
    objects[0x6060] = var("Modes of operation", I8, "rw", "1", True)
    w = wire(write_eds(tmp_path, objects))
    assert w.sdo_read(0x6502, 0, U32) == 0x65
    for mode in (Mode.CSP, Mode.CSV, Mode.CST, Mode.PROFILE_POSITION):
        assert w.sdo_write(0x6060, 0, I8, int(mode)) == ABORT_INVALID_VALUE, mode
    # enabled in its own mode (profile position, which the virtual drive does not run): the
    # motor is not powered, its brake holds it
    w.enable()
    assert w.drive.mode == 1 and not w.sync().powered
    # an RPDO mapping 0x6060 is refused as the SDO write is: the drive keeps its mode
    assert w.sdo_write(0x1400, 1, U32, 0x80000200 + NODE) is None
    assert w.sdo_write(0x1600, 0, U8, 0) is None
    assert w.sdo_write(0x1600, 1, U32, 0x60600008) is None
    assert w.sdo_write(0x1600, 0, U8, 1) is None
    assert w.sdo_write(0x1400, 1, U32, 0x200 + NODE) is None
    w.drive.receive(msg(0x200 + NODE, bytes((8,))), 0)
    w.sync()
    assert w.drive.mode == 1 and w.drive.counters.rpdo_refused == 1


def test_modes_without_0x6502_or_its_default_are_the_virtual_drives_own(tmp_path: Path) -> None:
    objects = base_objects()
    del objects[0x6502]
    w = wire(write_eds(tmp_path, objects))
    assert w.sdo_read(0x6502, 0, U32) == ABORT_OBJECT_DOES_NOT_EXIST
    assert w.sdo_write(0x6060, 0, I8, int(Mode.CST)) is None
    objects[0x6502] = var("Supported drive modes", U32, "ro", "")
    del objects[0x6071]  # no target torque: no CST
    with cabinet(write_eds(tmp_path, objects), gear_ratio=50.0) as w:
        assert w.sdo_read(0x6502, 0, U32) == factory.OWN_MODES
        assert w.sdo_write(0x6060, 0, I8, int(Mode.CST)) == ABORT_INVALID_VALUE
        assert w.sdo_write(0x6060, 0, I8, int(Mode.CSV)) is None


def test_positions_in_tenths_of_a_degree_and_velocities_in_rev_per_min(tmp_path: Path) -> None:
    objects = base_objects()
    objects[0x60A8] = var("SI unit position", U32, "rw", "0xFF410000")  # 0.1 °
    objects[0x60A9] = var("SI unit velocity", U32, "rw", "0x00B44700")  # rev/min
    w = wire(write_eds(tmp_path, objects))
    gear = 50.0
    assert w.drive.units.position_per_rad == pytest.approx(3600 / (2 * math.pi) / gear)
    # the link at 90° (motor 50 × 90°), turning at 6 rev/min
    link_rate = 6 * 2 * math.pi / 60
    w.drive.set_actual(AxisState(gear * math.pi / 2, gear * link_rate, 0.0))
    assert w.sdo_read(0x6064, 0, I32) == 900
    assert w.sdo_read(0x606C, 0, I32) == 6
    w.enable()
    assert w.sdo_write(0x607A, 0, I32, -450) is None  # −45° of the link
    assert w.sync().position == pytest.approx(-gear * math.pi / 4)
    # as units.py derives them for the master, from what the drive reports
    group = FactorGroup.read(lambda key: w.sdo_read(*key, U32) if key[0] in (0x608F, 0x6091,
                                                                             0x60A8, 0x60A9)
                             else None)
    assert motor_units(group).position_per_rad == w.drive.units.position_per_rad


def test_defaults_the_loader_cannot_use_start_as_zero_logged_once(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    objects = base_objects()
    objects[0x6041] = var("Statusword", U16, "ro", "", True)  # no DefaultValue
    objects[0x1008] = var("Manufacturer device name", 0x09, "const", "")
    objects[0x1017] = var("Producer heartbeat time", U16, "rw", "abc")  # not a number
    objects[0x2200] = var("Vendor's 24-bit object", 0x10, "rw", "0")  # INTEGER24
    eds = write_eds(tmp_path, objects)
    assert load_dictionary(eds, NODE)[(0x1017, 0)].default is None
    with caplog.at_level(logging.INFO, logger="sim_target.drive"):
        w = wire(eds)
        w.nmt(nmt.NmtCommand.RESET_NODE)
        w.nmt(nmt.NmtCommand.RESET_COMMUNICATION)
    said = [r.getMessage() for r in caplog.records if "start as zero" in r.getMessage()]
    assert len(said) == 1 and "0x1008:00" in said[0] and "0x1017:00" in said[0]
    assert w.sdo_read(0x1017, 0, U16) == 0
    assert w.drive.store[(0x1008, 0)] == ""
    assert w.sdo_read(0x2200, 0, U32) == ABORT_UNSUPPORTED_ACCESS


def test_a_default_mapping_the_drive_cannot_send_leaves_that_pdo_out(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    objects = base_objects()
    objects[0x1801] = record(var("COB-ID", U32, "rw", "$NODEID+0x280"),
                             var("Transmission type", U8, "rw", "1"))
    objects[0x1A01] = mapping(["0x60FD0020"])  # digital inputs: not in this EDS
    with caplog.at_level(logging.WARNING, logger="sim_target.pdo_image"):
        w = wire(write_eds(tmp_path, objects))
        w.nmt(nmt.NmtCommand.START)
        w.sync()
        w.sync()
    assert [m.arbitration_id for m in w.frames] == [0x180 + NODE]
    said = [r.getMessage() for r in caplog.records]
    assert len(said) == 1 and "TPDO 0x1801" in said[0] and "left out" in said[0]


# -- 2. factory parameters, units, watchdog, clock ------------------------------------------


def test_the_drive_powers_on_set_up_for_its_machine(tmp_path: Path) -> None:
    objects = base_objects()
    objects[0x6072] = var("Max torque", U16, "rw", "1000")
    eds = write_eds(tmp_path, objects)
    with cabinet(eds, counts_per_rev=1 << 20, gear_ratio=121.5, rated_torque=2.4,
                 max_torque=3.0) as w:
        expected = {(0x608F, 1): 1 << 20, (0x608F, 2): 1, (0x6091, 1): 243, (0x6091, 2): 2,
                    (0x6076, 0): 2400, (0x6072, 0): 3000}
        assert {k: w.sdo_read(*k, U32 if k != (0x6072, 0) else U16) for k in expected} \
            == expected
        assert w.drive.gear_ratio == 121.5
        assert w.drive.parameters.torque_limit == pytest.approx(7.2)
        # stored as a vendor's tool stores them: a reset node restores them, not the EDS's
        assert w.sdo_write(0x6076, 0, U32, 1000) is None
        w.nmt(nmt.NmtCommand.RESET_NODE)
        assert w.sdo_read(0x6076, 0, U32) == 2400
    # the file says nothing: the EDS's values
    with cabinet(eds, gear_ratio=50.0) as w:
        assert [w.sdo_read(0x608F, 1, U32), w.sdo_read(0x6076, 0, U32)] == [4096, 500]


def test_a_master_that_reads_the_units_sees_the_machines(tmp_path: Path) -> None:
    """write_units = false: the master reads the factor group; it is the machine's."""
    with cabinet(write_eds(tmp_path, base_objects()), counts_per_rev=1 << 17,
                 gear_ratio=80.0, rated_torque=0.64) as w:
        reported = {key: w.sdo_read(*key, U32) for key in
                    ((0x608F, 1), (0x608F, 2), (0x6091, 1), (0x6091, 2), (0x6076, 0))}
        assert reported == {(0x608F, 1): 1 << 17, (0x608F, 2): 1, (0x6091, 1): 80,
                            (0x6091, 2): 1, (0x6076, 0): 640}
        group = FactorGroup.read(reported.get)
        assert motor_units(group) == w.drive.units
        assert w.drive.units.position_per_rad == (1 << 17) / (2 * math.pi)


def test_the_gear_of_the_mechanics_is_the_files_else_the_drives(tmp_path: Path) -> None:
    objects = base_objects()
    config = config_for(write_eds(tmp_path, objects), plant="inertia", inertia=2.0,
                        velocity_limit=1.0)
    assert machine_gears(config) == [50.0]  # 0x6091 = 50/1
    plant = ideal_plant(config)
    plant.step([AxisCommand(Mode.CST, True, 0.0, 0.0, 1.0)], 1.0)
    assert plant.state(0).velocity == pytest.approx(1.0 / (2.0 / 50.0**2))  # J / N²
    del objects[0x6091]
    with pytest.raises(ConfigError, match=r"axis J1 \(node 4\): the gear ratio is not known"):
        VirtualCabinet(config_for(write_eds(tmp_path, objects)))
    with cabinet(write_eds(tmp_path, objects), gear_ratio=30.0) as w:
        assert w.drive.gear_ratio == 30.0  # the machine's, where the drive has no 0x6091


def test_positions_without_a_unit_take_the_files_encoder(tmp_path: Path) -> None:
    objects = base_objects()
    del objects[0x608F]
    eds = write_eds(tmp_path, objects)
    with pytest.raises(ConfigError, match=r"axis J1 \(node 4\): no encoder resolution"):
        VirtualCabinet(config_for(eds))
    with cabinet(eds, counts_per_rev=2000) as w:
        assert w.drive.units.position_per_rad == 2000 / (2 * math.pi)


def test_a_write_that_leaves_the_drive_without_units_is_refused(tmp_path: Path) -> None:
    w = wire(write_eds(tmp_path, base_objects()))
    for key in ((0x608F, 1), (0x608F, 2), (0x6091, 2)):
        assert w.sdo_write(*key, U32, 0) == ABORT_INVALID_VALUE, key
    assert w.sdo_write(0x6076, 0, U32, 0) == ABORT_INVALID_VALUE  # no other rated torque
    assert w.sdo_write(0x608F, 1, U32, 8192) is None
    assert w.drive.units.position_per_rad == 8192 / (2 * math.pi)
    w = wire(write_eds(tmp_path, base_objects()), Factory(rated_torque=1.0))
    assert w.sdo_write(0x6076, 0, U32, 0) is None  # 0: the factory's rated torque
    assert w.drive.rated_torque == 1.0


def test_motor_angle_is_bit_for_bit_the_old_to_counts() -> None:
    """The start pose of the shipped cabinets: what ``AxisConfig.to_counts`` gave before."""
    for name in ("sim", "classic-4ms", "udp"):
        config = load_cabinet(ROOT / "hil" / "cabinets" / f"{name}.toml")
        for a in config.axes:
            assert a.counts_per_rev is not None and a.gear_ratio is not None
            for angle in (0.0, 0.3, -1.2345678, 2.5):
                old = _old_to_counts(a, angle)
                assert motor_angle(a, angle, a.gear_ratio) == \
                    (old - a.zero_offset) / a.counts_per_rev * 2.0 * math.pi


def _old_to_counts(a: AxisConfig, angle: float) -> int:
    assert a.counts_per_rev is not None and a.gear_ratio is not None
    counts_per_rad = a.direction * a.counts_per_rev * a.gear_ratio / (2.0 * math.pi)
    return round(angle * counts_per_rad) + a.zero_offset


def test_units_of_the_shipped_eds_are_bit_for_bit_the_old_ones() -> None:
    """motor_units over 0x608F: increments / (2π) per motor rad, as the drive computed it."""
    config = load_cabinet(ROOT / "hil" / "cabinets" / "sim.toml")
    cab = VirtualCabinet(config, can.Bus(interface="virtual", channel=uuid.uuid4().hex),
                         plant=_Still(len(config.axes)))
    for drive, a in zip(cab.drives, config.axes, strict=True):
        increments, revs = drive.store[(0x608F, 1)], drive.store[(0x608F, 2)]
        assert isinstance(increments, int) and isinstance(revs, int)
        old = increments / revs / (2.0 * math.pi)
        assert drive.units.position_per_rad == old == drive.units.velocity_per_rad_s, a.name
        assert drive.rated_torque == drive.store[(0x6076, 0)] / 1000.0  # type: ignore
    cab.bus.shutdown()


class _Still:
    """A plant that never moves (the drives' units only)."""

    torque_driven = False

    def __init__(self, n: int) -> None:
        self.n_axes = n

    def step(self, commands: Any, dt: float) -> None:
        pass

    def state(self, axis: int) -> AxisState:
        return AxisState()


def test_sync_watchdog_only_while_0x1006_is_set(tmp_path: Path) -> None:
    objects = base_objects()
    objects[0x1006] = var("Communication cycle period", U32, "rw", "0")
    w = wire(write_eds(tmp_path, objects))
    w.drive.sync_timeout_cycles = 50
    w.enable()
    assert w.drive.sync_timeout_ns is None
    w.drive.tick(10**10)  # 10 s without SYNC: 0x1006 = 0 is "not used"
    assert w.drive.fault is None
    w.now_ns = 10**10  # set while SYNC pauses: the watchdog counts from the write
    assert w.sdo_write(0x1006, 0, U32, 4000) is None  # 4 ms
    assert w.drive.sync_timeout_ns == 50 * 4_000_000
    w.drive.tick(10**10 + 200_000_000)  # 50 periods exactly: not yet
    assert w.drive.fault is None
    w.drive.tick(10**10 + 200_000_001)
    assert w.drive.fault is not None and w.drive.fault[0] == 0x8700
    assert w.drive.state in (State.FAULT_REACTION_ACTIVE, State.FAULT)


def test_the_clock_object_is_there_whatever_the_eds(tmp_path: Path) -> None:
    shipped = load_dictionary(ROOT / "drivers" / "canopen" / "eds" / "hil_virtual_drive.eds",
                              NODE)
    info = shipped[(0x5FF0, 0)]
    assert (info.data_type, info.access, info.default) == (DataType.UNSIGNED8, "ro", 0)
    assert shipped[(0x1018, 1)].default == factory.VENDOR_ID  # tools/gen_eds.py's
    eds = write_eds(tmp_path, base_objects())
    assert (0x5FF0, 0) not in load_dictionary(eds, NODE)
    for clock, said in (("sync", 1), ("wall", 0)):
        for path in (eds, ROOT / "drivers" / "canopen" / "eds" / "hil_virtual_drive.eds"):
            with cabinet(path, clock=clock, gear_ratio=50.0) as w:
                assert w.sdo_read(0x5FF0, 0, U8) == said, (path, clock)
                assert w.sdo_write(0x5FF0, 0, U8, 1 - said) == ABORT_READ_ONLY
    assert (0x5FF0, 0) not in load_dictionary(eds, NODE)  # the loaded dictionary is not changed


# -- 3. the public vendor files -------------------------------------------------------------

VENDOR_FILES = {
    # file: (0x1000, 0x1018:01, cyclic modes it takes, the factor group objects it has)
    "nanotec_C5-E-2-09.eds": (0x00060192, 0x0000026C, {8, 9, 10}),
    "maxon_epos2_347717.eds": (CIA402_SERVO, 0, {8, 9}),
    "technosoft_ipos.eds": (0x00060192, 0x000001A3, set()),
    "kacanopen_CiA_402.eds": (CIA402_SERVO, 0, {8, 9, 10}),
}  # an EDS whose 0x1000 says 0 (no profile): the drive reports a CiA 402 servo drive
FACTOR_GROUP = ((0x608F, 1), (0x608F, 2), (0x6091, 1), (0x6091, 2), (0x6092, 1), (0x6092, 2),
                (0x6093, 1), (0x6093, 2), (0x6094, 1), (0x6094, 2), (0x60A8, 0), (0x60A9, 0),
                (0x6076, 0), (0x6072, 0))


@dataclass
class Served:
    name: str
    dictionary: Any
    node: canopen.RemoteNode
    cabinet: VirtualCabinet

    def upload(self, index: int, sub: int) -> bytes | int:
        """The bytes, or the abort code."""
        try:
            return self.node.sdo.upload(index, sub)
        except canopen.SdoAbortedError as exc:
            return int(exc.code)

    def value(self, index: int, sub: int) -> Any:
        data = self.upload(index, sub)
        if isinstance(data, int):
            return data
        return decode(self.dictionary[(index, sub)].data_type, data)


@pytest.fixture(scope="module", params=sorted(VENDOR_FILES))
def served(request: pytest.FixtureRequest) -> Iterator[Served]:
    if not SHARED_EDS.is_dir():
        pytest.skip(f"{SHARED_EDS} is not there (CI has the public vendor EDS files)")
    path = SHARED_EDS / request.param
    channel = f"vendor-{uuid.uuid4().hex[:8]}"
    config = parse_cabinet({
        "bus": {"interface": "virtual", "channel": channel, "fd": False,
                "rpdo_layout": "per-axis", "cycle_time": 0.004},
        "axis": [{"name": "J1", "node_id": NODE, "eds": str(path), "counts_per_rev": 4096,
                  "gear_ratio": 50.0, "rated_torque": 1.2, "max_torque": 2.0,
                  "position_limits": [-3.0, 3.0]}]})
    network = canopen.Network(can.Bus(interface="virtual", channel=channel))
    network.NOTIFIER_CYCLE = 0.1
    network.connect()
    node = canopen.RemoteNode(NODE, canopen.ObjectDictionary())
    network.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 1.0
    cab = VirtualCabinet(config, can.Bus(interface="virtual", channel=channel), clock="wall")
    try:
        cab.start()
        yield Served(request.param, cab.drives[0].store.dictionary, node, cab)
        assert cab.error is None
    finally:
        cab.shutdown()
        cab.bus.shutdown()
        network.disconnect()


def test_a_vendor_drive_reads_as_its_eds_says(served: Served) -> None:
    device_type, vendor, _ = VENDOR_FILES[served.name]
    eds = load_dictionary(SHARED_EDS / served.name, NODE)
    assert served.value(0x1000, 0) == device_type
    assert served.value(0x1018, 1) == vendor
    for sub in (2, 3, 4):
        default = eds[(0x1018, sub)].default
        assert served.value(0x1018, sub) == (0 if default is None else default)
    modes = eds.get((0x6502, 0))
    if modes is None:
        assert served.value(0x6502, 0) == ABORT_OBJECT_DOES_NOT_EXIST
    else:
        assert served.value(0x6502, 0) == (factory.OWN_MODES if modes.default is None
                                           else modes.default)
    machine = {(0x608F, 1): 4096, (0x608F, 2): 1, (0x6091, 1): 50, (0x6091, 2): 1,
               (0x6076, 0): 1200, (0x6072, 0): 2000}
    for key in FACTOR_GROUP:
        info = eds.get(key)
        if info is None:
            assert served.value(*key) in (ABORT_OBJECT_DOES_NOT_EXIST, 0x06090011), key
        else:
            default = info.default if info.default is not None else 0
            assert served.value(*key) == machine.get(key, default), key
    assert served.value(0x5FF0, 0) == 0  # a wall-clock cabinet
    for base in (0x1400, 0x1600, 0x1800, 0x1A00):
        for n in range(4):
            for sub in range(0, 9):
                info = eds.get((base + n, sub))
                if info is not None:
                    default = info.default if info.default is not None else 0
                    assert served.value(base + n, sub) == default, (hex(base + n), sub)


def test_a_vendor_drive_aborts_what_its_eds_lacks(served: Served) -> None:
    eds = load_dictionary(SHARED_EDS / served.name, NODE)
    absent = [i for i in (0x6076, 0x6072, 0x1006, 0x60C2, 0x2345, 0x5FFE)
              if not any(k[0] == i for k in eds)]
    assert absent
    for index in absent:
        assert served.upload(index, 0) == ABORT_OBJECT_DOES_NOT_EXIST, hex(index)


def test_a_vendor_drive_refuses_a_mode_it_lacks(served: Served) -> None:
    _, _, takes = VENDOR_FILES[served.name]
    for mode in (Mode.CSP, Mode.CSV, Mode.CST, Mode.PROFILE_POSITION):
        try:
            served.node.sdo.download(0x6060, 0, encode(I8, int(mode)))
            taken = True
        except canopen.SdoAbortedError as exc:
            assert exc.code == ABORT_INVALID_VALUE
            taken = False
        assert taken == (int(mode) in takes), (served.name, mode)


def test_a_vendor_drive_steps_on_sync(served: Served) -> None:
    """NMT start and SYNC: no cabinet error, the TPDOs its defaults enable go out."""
    network = served.node.network
    seen: list[int] = []
    network.subscribe(0x180 + NODE, lambda can_id, data, ts: seen.append(can_id))
    network.send_message(cob.NMT, nmt.encode_command(nmt.NmtCommand.START, NODE))
    for _ in range(5):
        network.send_message(cob.SYNC, b"")
    deadline = time.monotonic() + 2.0
    while served.cabinet.drives[0].counters.syncs < 5 and time.monotonic() < deadline:
        time.sleep(0.01)
    network.send_message(cob.NMT, nmt.encode_command(nmt.NmtCommand.ENTER_PRE_OPERATIONAL,
                                                     NODE))
    assert served.cabinet.error is None
    assert served.cabinet.drives[0].counters.syncs >= 5
    eds = load_dictionary(SHARED_EDS / served.name, NODE)
    tpdo1 = (eds[(0x1800, 1)].default or 0) & 0x80000000 == 0 and bool(eds[(0x1A00, 0)].default)
    deadline = time.monotonic() + 2.0
    while tpdo1 and not seen and time.monotonic() < deadline:
        time.sleep(0.01)
    assert bool(seen) == tpdo1, served.name  # TPDO1 as its defaults say: enabled and mapped
