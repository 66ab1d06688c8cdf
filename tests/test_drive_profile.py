"""Commissioning from what the drive has (issue 15): each quirk of a real drive's EDS in a fixture
of its own, what `hil plan` then writes and notes, and what is refused (one line, naming the
object, the file and the reason) before anything is sent."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.cabinet_file import load_cabinet
from drivers.canopen.commissioning import commissioning_writes
from drivers.canopen.drive_profile import eds_profile, modes_text, read_profile
from drivers.canopen.layout import axis_layouts
from drivers.canopen.objects import ObjectKey
from drivers.errors import ConfigError
from tests.eds_fixtures import cabinet, eds


def _plan(path: Path) -> tuple[list[tuple[int, int, int | float]], list[str]]:
    cab = load_cabinet(path)
    done = commissioning_writes(cab, axis_layouts(cab))
    return [(w.index, w.subindex, w.value) for w in done.writes], done.notes


def test_the_shipped_drive_is_written_in_full(tmp_path: Path) -> None:
    writes, notes = _plan(cabinet(tmp_path, eds()))
    written = {(i, s) for i, s, _ in writes}
    assert {(0x1006, 0), (0x60C2, 1), (0x1016, 1), (0x6065, 0), (0x607D, 1), (0x605A, 0),
            (0x6085, 0), (0x6091, 1), (0x6060, 0)} <= written
    assert writes[-1] == (0x6060, 0, 8)
    assert any("units: positions in motor encoder increments" in n for n in notes)


def test_objects_a_drive_lacks_are_not_written_and_their_consequence_is_noted(
        tmp_path: Path) -> None:
    writes, notes = _plan(cabinet(tmp_path, eds(drop=(0x1006, 0x6065, 0x607D, 0x605A, 0x1016))))
    written = {(i, s) for i, s, _ in writes}
    assert not written & {(0x1006, 0), (0x6065, 0), (0x607D, 1), (0x607D, 2), (0x605A, 0),
                          (0x1016, 1)}
    text = "\n".join(notes)
    for words in ("0x1006:00: the drive does not learn the SYNC period",
                  "0x6065:00: the following error is supervised by the master only",
                  "0x607D:01, 0x607D:02: the drive has no software limits",
                  "0x605A:00: the drive's own quick stop reaction",
                  "0x1016:01: the drive does not watch the master's heartbeat"):
        assert words in text, text


def test_motor_parameters_are_written_only_where_the_file_says_so(tmp_path: Path) -> None:
    plain = cabinet(tmp_path, eds())
    plain.write_text(plain.read_text().replace("write_units = true", "write_units = false"))
    writes, _ = _plan(plain)
    assert not {(i, s) for i, s, _ in writes} & {(0x608F, 1), (0x6091, 1), (0x6076, 0),
                                                (0x6072, 0)}
    written, _ = _plan(cabinet(tmp_path, eds(), axis="rated_torque = 2.0\nmax_torque = 2.5"))
    assert (0x6076, 0, 2000) in written and (0x6072, 0, 2500) in written


def test_a_drive_without_a_cyclic_mode_is_refused_naming_what_it_has(tmp_path: Path) -> None:
    fixture = eds(edit={"6502": {"DefaultValue": "0x001F0065"}})  # a Technosoft iPOS's modes
    with pytest.raises(ConfigError) as info:
        load_cabinet(cabinet(tmp_path, fixture))
    text = str(info.value)
    assert "no cyclic synchronous mode (0x6502 = 0x001F0065: PP, PV, HM, IP" in text
    assert "drive.eds says" in text and "CSP, CSV or CST" in text
    assert modes_text(0x3EF) == "PP, VL, PV, TQ, HM, IP, CSP, CSV, CST"


def test_a_mode_the_drive_lacks_is_refused_naming_the_ones_it_has(tmp_path: Path) -> None:
    fixture = eds(edit={"6502": {"DefaultValue": "0x00000080"}})  # CSP only
    with pytest.raises(ConfigError, match=r"mode = cst, but the drive has only CSP.*choose csp"):
        load_cabinet(cabinet(tmp_path, fixture, axis='mode = "cst"\nrated_torque = 1.0'))


def test_a_read_only_mapping_is_used_as_the_drive_has_it(tmp_path: Path) -> None:
    static = {"1A00sub0": {"AccessType": "ro", "DefaultValue": "2"},
              "1A00sub1": {"DefaultValue": "0x60410010"},
              "1A00sub2": {"DefaultValue": "0x60640020"}}
    with pytest.raises(ConfigError) as info:  # the default TPDO maps velocity and torque too
        load_cabinet(cabinet(tmp_path, eds(edit=static)))
    assert "TPDO1: the drive's mapping is read-only (statusword, position_actual)" in \
        str(info.value)
    assert "tpdos = [['statusword', 'position_actual']]" in str(info.value)
    writes, notes = _plan(cabinet(tmp_path, eds(edit=static),
                                  axis='tpdos = [["statusword", "position_actual"]]'))
    assert not any(i == 0x1A00 for i, _, _ in writes)  # the mapping is not written
    assert (0x1800, 2, 1) in writes  # the transmission type is
    assert any("TPDO1's mapping is read-only: used as the drive has it" in n for n in notes)


def test_cob_id_bit_30_stays_as_the_drive_has_it(tmp_path: Path) -> None:
    fixture = eds(edit={"1800sub1": {"DefaultValue": "$NODEID+0x40000180"}})  # no RTR
    writes, _ = _plan(cabinet(tmp_path, fixture))
    cob = [v for i, s, v in writes if (i, s) == (0x1800, 1)]
    assert cob == [0xC0000181, 0x40000181]  # disabled, then enabled, bit 30 kept


def test_dummies_only_where_the_drive_allows_them(tmp_path: Path) -> None:
    shared = 'rpdo_layout = "shared"'
    two = ('[[axis]]\nname = "J2"\nnode_id = 2\neds = "drive.eds"\ngear_ratio = 100.0\n'
           'write_units = true\n')
    path = cabinet(tmp_path, eds(dummies=False), axis=two)
    path.write_text(path.read_text().replace('rpdo_layout = "per-axis"', shared))
    with pytest.raises(ConfigError, match=r"allows no dummy.*\[DummyUsage\].*per-axis"):
        load_cabinet(path)


def test_a_drive_with_fewer_pdos_is_refused(tmp_path: Path) -> None:
    fixture = eds(drop=(0x1801, 0x1A01, 0x1802, 0x1A02, 0x1803, 0x1A03))
    with pytest.raises(ConfigError, match=r"TPDO2: the drive has 1 TPDOs"):
        load_cabinet(cabinet(tmp_path, fixture, bus="", axis=(
            'tpdos = [["statusword", "position_actual"], ["velocity_actual"]]')))


def test_a_quirky_default_in_an_object_the_session_does_not_use_is_a_warning(
        tmp_path: Path) -> None:
    fixture = eds(edit={"2100": {"DefaultValue": "abc"},  # not a value of its type
                        "608Fsub1": {"LowLimit": "1", "HighLimit": "4194304000"},
                        "6085": {"DefaultValue": "5", "LowLimit": "10"}})  # below its limit
    writes, notes = _plan(cabinet(tmp_path, fixture))
    text = "\n".join(notes)
    assert writes and "0x2100:00" in text and "DefaultValue = 'abc' is not a value" in text
    assert "0x6085:00" in text and "DefaultValue = 5 is outside LowLimit..HighLimit" in text
    # relied on with a value of the session's, the object is written as always
    assert any(i == 0x6085 for i, _, _ in writes)
    with pytest.raises(ConfigError, match=r"0x607A:00 \(Target position\).*DOMAIN"):
        load_cabinet(cabinet(tmp_path, eds(edit={"607A": {"DataType": "0x0099"}})))


def test_the_drive_reports_what_the_file_is_checked_against(tmp_path: Path) -> None:
    """Online: identity and units as the drive reports them, before anything is written."""
    path = cabinet(tmp_path, eds(), axis="identity = { vendor_id = 0x48494C00 }")
    path.write_text(path.read_text().replace("write_units = true", "write_units = false"))
    cab = load_cabinet(path)
    axis = cab.axes[0]
    values: dict[ObjectKey, int] = {(0x1018, 1): 0x48494C00, (0x6502, 0): 0x380,
                                    (0x608F, 1): 4096, (0x608F, 2): 1, (0x6091, 1): 100,
                                    (0x6091, 2): 1, (0x6076, 0): 1000}
    profile = read_profile(cab, axis, lambda key, _: values.get(key))
    assert profile.online and profile.units.position_per_rad == pytest.approx(4096 * 100 /
                                                                              6.283185307179586)
    values[(0x6091, 1)] = 50  # the drive was set up for another gear
    with pytest.raises(ConfigError, match=r"reports gear ratio \(0x6091\) = 50.*gear_ratio = 100"):
        read_profile(cab, axis, lambda key, _: values.get(key))
    values[(0x6091, 1)], values[(0x1018, 1)] = 100, 0x0000026C
    with pytest.raises(ConfigError, match=r"0x1018 vendor id is 0x0000026C.*says 0x48494C00"):
        read_profile(cab, axis, lambda key, _: values.get(key))
    assert eds_profile(cab, axis).online is False
