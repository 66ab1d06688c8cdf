"""Interop with real vendors' EDS files (../shared/eds, as CI has it): `hil plan` builds the
commissioning of each drive that has a cyclic synchronous mode and refuses the one without,
with the reason. The files are read where they are, never copied into the repository."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.cabinet_file import load_cabinet
from hil.cli import main
from sim_target.cabinet import VirtualCabinet

SHARED = Path(__file__).resolve().parents[2] / "shared" / "eds"
FILES = sorted(SHARED.glob("*.eds")) if SHARED.is_dir() else []
pytestmark = pytest.mark.skipif(not FILES, reason=f"{SHARED} (the public vendor EDS files) "
                                "is not here")


def _cabinet(folder: Path, eds: Path, extra: str = "", mode: str = "csp") -> Path:
    path = folder / f"{eds.stem}.toml"
    path.write_text(f'[bus]\ninterface = "virtual"\nchannel = "vendor"\ncycle_time = 0.001\n\n'
                    f'[[axis]]\nname = "A1"\nnode_id = 1\neds = "{eds}"\nmode = "{mode}"\n'
                    f'gear_ratio = 1.0\ncounts_per_rev = 4096\n{extra}')
    return path


def _plan(tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str,
          extra: str = "", mode: str = "csp") -> tuple[int, str, str]:
    code = main(["plan", "--cabinet", str(_cabinet(tmp_path, SHARED / name, extra, mode))])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_every_vendor_file_is_planned_or_refused_with_the_reason(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    seen = {}
    for eds in FILES:
        seen[eds.name] = _plan(tmp_path, capsys, eds.name)
    for name, (code, out, err) in seen.items():
        if name.startswith("technosoft"):  # PP, PV, HM, IP: no cyclic synchronous mode
            assert code == 2 and "no cyclic synchronous mode" in err, err
            assert "PP, PV, HM, IP" in err and len(err.strip().splitlines()) == 1
        else:
            assert code == 0, (name, err)
            assert "0x6060:00 = 8 (mode of operation CSP)" in out, out
            assert "notes" in out and "units:" in out


def test_the_nanotec_c5e_writes_what_it_has(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _plan(tmp_path, capsys, "nanotec_C5-E-2-09.eds")
    assert code == 0, err
    assert "0x6076" not in out.split("notes")[0]  # it has no rated torque: not written
    assert "0x1006:00 = 1000" in out  # it learns the SYNC period
    assert "units: positions in 0.1 ° (0x60A8) of the link, velocities in rev/min" in out
    code, _, err = _plan(tmp_path, capsys, "nanotec_C5-E-2-09.eds", mode="cst")
    assert code == 2  # a torque mode needs the rated torque it has not got
    assert "rated torque is not known (no 0x6076)" in err


def test_the_epos2_notes_its_quirks_and_leaves_its_modes_to_the_drive(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _plan(tmp_path, capsys, "maxon_epos2_347717.eds")
    assert code == 0, err
    assert "0x60C0:00" in out and "read as -1 (two's complement" in out  # was a refusal
    assert "supported modes (0x6502) not known" in out
    assert "0x6077" not in out.split("notes")[0]  # no torque actual value: not mapped
    # its TPDO COB-IDs say "no RTR" (bit 30): kept when disabled and when enabled
    assert f"0x1800:01 = {0xC0000181} (TPDO1 disable)" in out
    assert f"0x1800:01 = {0x40000181} (TPDO1 enable on COB-ID 0x181)" in out


def test_the_doctor_reports_every_vendor_drive_served_from_its_file(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # the virtual drive serves each file's dictionary; `hil doctor` reads it back over SDO
    for eds in FILES:
        path = _cabinet(tmp_path, eds, "rated_torque = 0.5\nplant = \"ideal\"\n")
        with VirtualCabinet(load_cabinet(path, check_bus_load=False), clock="wall"):
            code = main(["doctor", "--cabinet", str(path)])
        out = capsys.readouterr().out
        assert "identity: vendor 0x" in out and "device type: 0x" in out, (eds.name, out)
        assert "TPDO1:" in out and "error history:" in out and "commissioning:" in out, out
        if eds.name.startswith("technosoft"):
            assert code == 1 and "commissioning: refused, nothing would be written" in out, out
            assert "not ready: the commissioning of axes A1 is refused" in out
        else:
            assert code == 0, (eds.name, out)
            assert "0x6060:00 = 8 (mode of operation CSP)" in out, (eds.name, out)
