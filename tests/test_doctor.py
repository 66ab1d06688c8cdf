"""`hil doctor`: the bring-up report of every drive, read over SDO only; nothing is written."""

from __future__ import annotations

from pathlib import Path

import can
import pytest

from drivers.cabinet_file import load_cabinet
from drivers.canopen.bus import open_bus
from drivers.canopen.doctor import AxisReport, doctor, format_doctor
from hil.cli import main
from sim_target.cabinet import VirtualCabinet
from tests.conftest import make_cabinet
from tests.eds_fixtures import cabinet, eds


def test_the_report_reads_every_drive_and_writes_nothing() -> None:
    cabinet = make_cabinet(2, axis={"rated_torque": 1.0})
    sent: list[can.Message] = []
    with VirtualCabinet(cabinet, clock="wall"):
        bus = open_bus(cabinet.bus)
        spy = open_bus(cabinet.bus)  # a third node on the channel, hearing the master's frames
        try:
            reports = doctor(cabinet, bus)
            while (msg := spy.recv(0.05)) is not None:
                if 0x601 <= msg.arbitration_id <= 0x67F:
                    sent.append(msg)
        finally:
            bus.shutdown()
            spy.shutdown()
    text = format_doctor(reports)
    assert all(r.error is None for r in reports), text
    for words in ("identity: vendor 0x48494C00", "modes: CSP, CSV, CST (0x6502 = 0x00000380)",
                  "units: positions in motor encoder increments",
                  "TPDO1: enabled on 0x181, transmission type",
                  "heartbeat: produces", "error register: none", "error history: ",
                  "commissioning:", "0x6060:00 = 8 (mode of operation CSP)"):
        assert words in text, text
    assert sent and all(m.data[0] & 0xE0 in (0x40, 0x60) for m in sent), [
        bytes(m.data).hex() for m in sent if m.data[0] & 0xE0 not in (0x40, 0x60)]


def _served_doctor(path: Path) -> tuple[AxisReport, int]:
    """The one axis of the cabinet file ``path`` served by a virtual cabinet: its doctor's
    report, and the exit status of ``hil doctor`` against it."""
    served = load_cabinet(path, check_bus_load=False)
    with VirtualCabinet(served, clock="wall"):
        bus = open_bus(served.bus)
        try:
            (report,) = doctor(served, bus)
        finally:
            bus.shutdown()
        return report, main(["doctor", "--cabinet", str(path)])


def test_a_drive_without_a_cyclic_mode_is_reported_and_the_doctor_says_not_ready(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fixture = eds(edit={"6502": {"DefaultValue": "0x001F0065"}})  # a Technosoft iPOS's modes
    path = cabinet(tmp_path, fixture, axis="rated_torque = 1.0")
    report, status = _served_doctor(path)
    text = format_doctor([report])
    assert report.error is None and report.refused, text
    assert "modes: PP, PV, HM, IP" in text and "0x6502 = 0x001F0065" in text, text
    assert "commissioning: refused, nothing would be written" in text, text
    assert "no cyclic synchronous mode" in text, text
    assert "TPDO1:" in text  # the rest of the report is still read
    out = capsys.readouterr().out
    assert status == 1 and "not ready: the commissioning of axes J1 is refused" in out, out


def test_a_drive_reporting_no_device_type_profile_is_served_as_a_servo_drive(
        tmp_path: Path) -> None:
    # kacanopen's and EPOS2's EDS give 0x1000 a default of 0: the virtual drive serves
    # 0x00020192 (CiA 402, servo) for it, and the master's identity check accepts the drive
    fixture = eds(edit={"1000": {"DefaultValue": "0x00000000"}})
    report, status = _served_doctor(cabinet(tmp_path, fixture, axis="rated_torque = 1.0"))
    text = format_doctor([report])
    assert status == 0 and report.error is None and not report.refused, text
    assert "0x00020192" in text, text
