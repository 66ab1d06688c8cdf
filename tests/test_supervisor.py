"""The supervisor's findings and reactions, one per row of its table."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.canopen.cyclic import CycleStatus
from drivers.canopen.master import CycleReport
from drivers.errors import DriveError
from hil.supervisor import SafetyStop, Supervisor, SupervisorLimits

NAMES = ("j1", "j2")


def _sup() -> Supervisor:
    return Supervisor(np.array([-1.0, -1.0]), np.array([1.0, 1.0]), 1e-3,
                      SupervisorLimits(following_error=(0.01, 0.02), missing_limit=3,
                                       limit_margin=0.0, tracker_event_s=0.005),
                      say=lambda s: None)


def _report(missing: tuple[int, ...] = ()) -> CycleReport:
    return CycleReport(0, 0, CycleStatus(not missing, missing, 0))


def test_a_drive_fault_stops_with_its_text() -> None:
    sup = _sup()
    report = _report()
    report.faults.append(DriveError("axis j2 (node 2): EMCY 0x2310 over-current", node_id=2))
    with pytest.raises(SafetyStop, match="over-current"):
        sup.check_report(report, 1.0)
    assert sup.events[-1].kind == "fault" and "node 2" in sup.events[-1].text


def test_single_lost_tpdos_are_bridged_a_burst_stops() -> None:
    sup = _sup()
    for _ in range(5):  # isolated losses: bridged, counted, and noted each
        sup.check_report(_report((0x181,)), 0.0)
        sup.check_report(_report(), 0.0)
    assert sup.lost_tpdo_cycles == 5 and [e.kind for e in sup.events] == ["bus"] * 5
    assert "0x181 missing: bridged" in sup.events[0].text
    # a run of losses is noted once, at its start
    sup.check_report(_report((0x181,)), 0.0)
    sup.check_report(_report((0x181,)), 0.0)
    assert len(sup.events) == 6
    with pytest.raises(SafetyStop, match="0x181 missing 3 cycles in a row"):
        sup.check_report(_report((0x181,)), 0.0)


def test_following_error_and_joint_limits() -> None:
    sup = _sup()
    sup.check_state(np.array([0.0, 0.0]), np.array([0.009, 0.019]), 0.0, NAMES)  # inside
    with pytest.raises(SafetyStop, match="following error on j2"):
        sup.check_state(np.array([0.0, 0.0]), np.array([0.0, 0.021]), 0.0, NAMES)
    with pytest.raises(SafetyStop, match=r"j1 at 68\.755° outside its limits"):
        sup.check_state(np.array([1.2, 0.0]), np.array([1.2, 0.0]), 0.0, NAMES)


def test_tracker_loss_is_an_event_not_a_stop() -> None:
    sup = _sup()
    for k in range(10):
        sup.check_tracker(False, k * 1e-3)
    sup.check_tracker(True, 0.01)
    kinds = [(e.kind, "paused" in e.text, "resumes" in e.text) for e in sup.events]
    assert kinds == [("tracker", True, False), ("tracker", False, True)]
    assert math.isclose(sup.events[0].time_s, 0.004)
