"""Cabinet files: validated on load, errors name the file and key, the bus budget is enforced."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from drivers.cabinet_checks import cabinet_budget
from drivers.cabinet_file import load_cabinet, parse_cabinet
from drivers.canopen.commissioning import commissioning_writes, interpolation_period
from drivers.canopen.drive_profile import eds_profile
from drivers.canopen.layout import axis_layouts, master_codecs
from drivers.errors import ConfigError
from hil.cli import builtin_cabinet
from tests.conftest import make_cabinet


def raw(**bus: Any) -> dict[str, Any]:
    return {"bus": {"interface": "virtual", "channel": "x", **bus},
            "axis": [{"name": f"J{i}", "node_id": i} for i in range(1, 7)]}


def test_builtin_cabinet_loads_and_fits_its_bus() -> None:
    cabinet = load_cabinet(builtin_cabinet())
    assert [a.name for a in cabinet.axes] == ["J1", "J2", "J3", "J4", "J5", "J6"]
    assert cabinet.bus.fd and cabinet.bus.cycle_time == 0.001
    budget = cabinet_budget(cabinet)
    assert budget.ok and 0.55 < budget.load < 0.60
    tx, rx = master_codecs(cabinet)
    assert [c.cob_id for c in tx] == [0x200] and tx[0].wire_len == 48  # 36 bytes -> FD 48
    assert [c.cob_id for c in rx] == [0x181, 0x182, 0x183, 0x184, 0x185, 0x186]


def test_six_classic_axes_at_1khz_are_refused_with_the_numbers() -> None:
    cabinet = parse_cabinet(raw(cycle_time=0.001))
    with pytest.raises(ConfigError) as info:
        from drivers.canopen.busload import check_budget

        check_budget(cabinet_budget(cabinet))
    text = str(info.value)
    assert "1000" in text and "%" in text and "60" in text
    assert "CAN FD" in text and "two buses" in text


def test_load_refuses_a_file_over_budget(tmp_path: Path) -> None:
    path = tmp_path / "cab.toml"
    axes = "".join(f'[[axis]]\nname = "J{i}"\nnode_id = {i}\n' for i in range(1, 7))
    path.write_text('[bus]\ninterface = "virtual"\nchannel = "x"\ncycle_time = 0.001\n' + axes)
    with pytest.raises(ConfigError, match="load"):
        load_cabinet(path)
    path.write_text('[bus]\ninterface = "virtual"\nchannel = "x"\ncycle_time = 0.004\n' + axes)
    assert cabinet_budget(load_cabinet(path)).ok


@pytest.mark.parametrize(("change", "message"), [
    ({"bus": {"interface": "virtual"}}, "channel must be a non-empty string"),
    ({"bus": {"interface": "virtual", "channel": "x", "speed": 1}}, "unknown key 'speed'"),
    ({"bus": {"interface": "virtual", "channel": "x", "rpdo_layout": "shared"}}, "needs fd"),
    ({"bus": {"interface": "virtual", "channel": "x", "cycle_time": 0}}, "cycle_time = 0"),
    ({"bus": {"interface": "virtual", "channel": "x", "fd": True, "data_bitrate": 500_000}},
     "data_bitrate = 500000 must be >= 1000000"),
    ({"axis": []}, "at least one [[axis]]"),
    ({"axis": [{"name": "A", "node_id": 1}, {"name": "B", "node_id": 1}]}, "share node_id 1"),
    ({"axis": [{"name": "A", "node_id": 128}]}, "node_id = 128 must be <= 127"),
    ({"axis": [{"name": "A", "node_id": 1, "mode": "pp"}]}, "mode = 'pp'; allowed: csp"),
    ({"axis": [{"name": "A", "node_id": 1, "direction": 2}]}, "direction = 2; allowed: 1, -1"),
    ({"axis": [{"name": "A", "node_id": 1, "position_limits": [1, -1]}]}, "min < max"),
    ({"axis": [{"name": "A", "node_id": 1, "gear": 3}]}, "unknown key 'gear'; allowed:"),
    ({"axis": [{"name": "A", "node_id": 1, "eds": "nope.eds"}]}, "eds file nope.eds not found"),
    ({"axis": [{"name": "A", "node_id": 1, "rpdos": [["statusword"]]}]}, "read-only"),
    ({"axis": [{"name": "A", "node_id": 1, "tpdos": [["bogus"]]}]}, "unknown object 'bogus'"),
    ({"axis": [{"name": "A", "node_id": 1, "tpdos": [["0x1008:00"]]}]}, "not PDO-mappable"),
    ({"axis": [{"name": "A", "node_id": 1, "tpdos": [[
        "statusword", "position_actual", "velocity_actual"]]}]}, "at most 8"),
    ({"master": {"node_id": 1}}, "also the node id of axis"),
])
def test_invalid_cabinets_name_the_key(change: dict[str, Any], message: str) -> None:
    config = {"bus": {"interface": "virtual", "channel": "x"},
              "axis": [{"name": "J1", "node_id": 1}], **change}
    with pytest.raises(ConfigError) as info:
        cabinet = parse_cabinet(config)
        axis_layouts(cabinet)
    assert message in str(info.value)


def test_bad_files_are_refused_naming_the_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_cabinet(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[bus\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        load_cabinet(bad)


def test_unit_scaling_round_trips_with_direction_and_offset() -> None:
    """The units of the file's axis on the virtual drive (increments: its EDS's 2^20 per motor
    revolution), as the master converts them."""
    cabinet = make_cabinet(1, axis={"direction": -1, "zero_offset": 12345, "gear_ratio": 121.5,
                                    "rated_torque": 2.0})
    units = eds_profile(cabinet, cabinet.axes[0]).units
    counts = units.position(0.5)
    assert counts == round(-0.5 * (1 << 20) * 121.5 / (2 * math.pi)) + 12345
    assert units.angle(counts) == pytest.approx(0.5, abs=1e-7)
    assert units.permille(243.0) == -1000  # 243 N·m link = 2 N·m motor = rated
    assert units.torque(-1000) == pytest.approx(243.0)


def test_interpolation_period_encoding() -> None:
    assert interpolation_period(0.001) == (1, -3)
    assert interpolation_period(0.004) == (4, -3)
    assert interpolation_period(0.0025) == (25, -4)
    assert interpolation_period(0.25) == (25, -2)
    with pytest.raises(ConfigError):
        interpolation_period(0.000_000_001_3)


def test_commissioning_maps_pdos_in_the_cia301_order() -> None:
    cabinet = make_cabinet(2)
    plan = [w for w in commissioning_writes(cabinet, axis_layouts(cabinet)).writes
            if w.node_id == 2]
    rpdo1 = [(w.index, w.subindex, w.value) for w in plan if w.index in (0x1400, 0x1600)]
    assert rpdo1 == [
        (0x1400, 1, 0x80000200),  # disable (shared COB-ID 0x200)
        (0x1600, 0, 0),  # clear the mapping
        (0x1600, 1, 0x00060010), (0x1600, 2, 0x00070020),  # dummies over axis 1's bytes
        (0x1600, 3, 0x60400010), (0x1600, 4, 0x607A0020),  # own controlword, target
        (0x1600, 0, 4),
        (0x1400, 2, 1),  # synchronous
        (0x1400, 1, 0x200),  # enable
    ]
    assert (0x1401, 1, 0x80000302) in [(w.index, w.subindex, w.value) for w in plan]
    assert plan[-1].index == 0x6060 and plan[-1].value == 8
    keys = {(w.index, w.subindex) for w in plan}
    for needed in [(0x60C2, 1), (0x60C2, 2), (0x1006, 0), (0x1017, 0), (0x1016, 1),
                   (0x6065, 0), (0x6066, 0), (0x607D, 1), (0x607D, 2), (0x605A, 0)]:
        assert needed in keys


def test_drive_placement_puts_the_velocity_offset_on_a_second_shared_rpdo() -> None:
    """CSP with velocity and torque offsets: 12 bytes x 6 axes do not fit one 64-byte frame."""
    from drivers.canopen.layout import master_codecs
    from hil.cli import builtin_cabinet
    from hil.session_setup import placed_cabinet

    builtin = load_cabinet(builtin_cabinet())
    cabinet = placed_cabinet(builtin, "drive")
    tx, _ = master_codecs(cabinet)
    assert [(c.cob_id, c.wire_len) for c in tx] == [(0x200, 48), (0x300, 24)]
    plan = [w for w in commissioning_writes(cabinet, axis_layouts(cabinet)).writes
            if w.node_id == 3]
    mapping2 = [w.value for w in plan if w.index == 0x1601 and w.subindex > 0]
    # dummies (UNSIGNED32, 0x0007) over axes 1-2 and 4-6, its own 0x60B1 third
    assert mapping2 == [0x00070020] * 2 + [0x60B10020] + [0x00070020] * 3
    assert (0x1401, 1, 0x300) in [(w.index, w.subindex, w.value) for w in plan]
    budget = cabinet_budget(cabinet)
    assert 0.60 < budget.load <= cabinet.bus.load_limit  # over the default, within the file's
    assert cabinet_budget(placed_cabinet(builtin, "controller")).load < 0.60
    with pytest.raises(ConfigError, match="placement 'drives'; allowed: controller, drive"):
        placed_cabinet(builtin, "drives")
