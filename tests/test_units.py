"""A drive's units from its factor group (drivers/canopen/units.py): closed forms for each way a
drive states them, the file checked against the drive, and the motor side the drive computes."""

from __future__ import annotations

import math

import pytest

from drivers.canopen.units import FactorGroup, axis_units, describe_si, motor_units, si_unit
from drivers.errors import ConfigError

TURN = 2.0 * math.pi


def test_increments_when_the_drive_says_nothing_else() -> None:
    group = FactorGroup(encoder=(1_048_576, 1), gear=(147, 1), rated_torque=2400)
    u = axis_units(group, direction=-1, zero_offset=12)
    assert u.position_per_rad == -1 * 1_048_576 * 147.0 / TURN  # bit for bit the old formula
    assert u.position(0.0) == 12 and u.angle(u.position(0.3)) == pytest.approx(0.3, abs=1e-7)
    assert u.velocity_per_rad_s == u.position_per_rad  # increments per second
    assert u.permille(2.4 * 147) == -1000 and u.torque(-1000) == pytest.approx(2.4 * 147)
    assert "motor encoder increments" in u.derivation


def test_an_si_angle_unit_of_the_link_sets_the_positions() -> None:
    """The Nanotec C5-E's defaults: 0x60A8 = 0xFF410000 (0.1°), 0x60A9 = 0x00B44700 (rpm)."""
    group = FactorGroup(gear=(1, 1), feed=(1, 1), si_position=0xFF410000, si_velocity=0x00B44700)
    u = axis_units(group, direction=1)
    assert u.position_per_rad * TURN == pytest.approx(3600.0)  # 0.1° units per revolution
    assert u.position(math.pi / 2) == 900
    assert u.velocity_per_rad_s == pytest.approx(60.0 / TURN)  # rad/s → rev/min
    assert describe_si(0xFF410000) == "0.1 °" and describe_si(0x00B44700) == "rev/min"
    assert si_unit(0xFD100000) == (-3, 0x10, 0)  # mrad
    mrad = axis_units(FactorGroup(gear=(1, 1), si_position=0xFD100000), direction=-1)
    assert mrad.position_per_rad == pytest.approx(-1000.0)


def test_a_feed_constant_or_a_position_factor_sets_units_per_revolution() -> None:
    feed = axis_units(FactorGroup(encoder=(4096, 1), gear=(50, 1), feed=(36000, 1)),
                      direction=1)
    assert feed.position_per_rad * TURN == pytest.approx(36000.0)  # 0.01° units
    factor = axis_units(FactorGroup(encoder=(4096, 1), gear=(50, 1), position_factor=(4, 1)),
                        direction=1)
    assert factor.position_per_rad * TURN == pytest.approx(4096 * 50 / 4)
    # 1/1 factors are the increments of a drive that uses none
    same = axis_units(FactorGroup(encoder=(4096, 1), gear=(50, 1), feed=(1, 1),
                                  position_factor=(1, 1)), direction=1)
    assert same.position_per_rad * TURN == pytest.approx(4096 * 50)


def test_the_file_and_the_drive_must_agree_and_say_enough() -> None:
    group = FactorGroup(encoder=(4096, 1), gear=(100, 1))
    with pytest.raises(ConfigError, match=r"reports gear ratio \(0x6091\) = 100.*gear_ratio = 147"):
        axis_units(group, direction=1, gear_ratio=147.0, where="axis J1")
    assert axis_units(group, direction=1, gear_ratio=100.0).gear_ratio == 100.0
    with pytest.raises(ConfigError, match="gear ratio is not known"):
        axis_units(FactorGroup(encoder=(4096, 1)), direction=1)
    with pytest.raises(ConfigError, match="encoder resolution is not known"):
        axis_units(FactorGroup(gear=(1, 1)), direction=1)
    # the file fills in what the drive has not got (an EPOS2 has no factor group at all)
    epos = axis_units(FactorGroup(), direction=1, counts_per_rev=2000, gear_ratio=113.0,
                      rated_torque=0.1)
    assert epos.position_per_rad * TURN == pytest.approx(2000 * 113)
    with pytest.raises(ConfigError, match="rated torque"):
        axis_units(FactorGroup(encoder=(1, 1), gear=(1, 1)), direction=1).permille(1.0)
    assert axis_units(FactorGroup(encoder=(1, 1), gear=(1, 1)), direction=1).torque(5) == 0.0


def test_the_drive_side_is_per_motor_radian() -> None:
    plain = motor_units(FactorGroup(encoder=(1_048_576, 1), gear=(147, 1), rated_torque=2400))
    assert plain.position_per_rad == 1_048_576 / 1 / TURN  # what the virtual drive computed
    assert plain.rated_torque == 2.4
    nanotec = motor_units(FactorGroup(gear=(10, 1), si_position=0xFF410000,
                                      si_velocity=0x00B44700))
    assert nanotec.position_per_rad * TURN * 10 == pytest.approx(3600.0)  # 10 motor turns
    assert nanotec.velocity_per_rad_s * 10 == pytest.approx(60.0 / TURN)
    assert nanotec.rated_torque is None


@pytest.mark.parametrize("gear", [13, 53, 147, 7919])
def test_velocity_in_position_units_is_exactly_the_position_factor(gear: int) -> None:
    """With no velocity unit of its own a drive counts velocity in position units per second:
    the motor's factor is the position factor itself, not off by a rounding of the gear."""
    group = FactorGroup(encoder=(4096, 1), gear=(gear, 1))
    units = motor_units(group)
    assert units.velocity_per_rad_s == units.position_per_rad
