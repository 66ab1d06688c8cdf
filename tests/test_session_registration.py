"""Sessions and their tracker's registration: none, corrupt, for another robot or another
tracker, too old, and a tracker moved since it was registered. Each is refused before the arm
moves, or stops it at rest before the first trial."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from drivers.cabinet_file import load_cabinet
from drivers.errors import ConfigError
from hil.cli import EXIT_CONFIG, builtin_cabinet, main
from hil.cycle_record import TcpPose
from hil.embedded import run_embedded
from hil.experiment import parse_experiment
from hil.model.description import load_robot
from hil.nominal import NominalModel
from hil.registration_file import read_registration
from hil.session_setup import SessionOptions, prepare_session
from hil.tracker_frame import TrackerFrame
from sim_target.profile import PROFILE_DIR
from sim_target.tracker_placement import CELL
from tests.conftest import registration_of, synthetic_registration

PLAN = {"name": "one", "trial": [{"speed": 0.2}]}


def _options(registration: Path | None, **extra: object) -> SessionOptions:
    return SessionOptions(parse_experiment(PLAN), registration=registration,
                          **extra)  # type: ignore[arg-type]


def test_an_external_session_without_a_registration_is_refused(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--external", "--yes", "--no-log"]) == EXIT_CONFIG
    err = capsys.readouterr().err
    assert err.startswith("hil: configuration error: no registration of the tracker")
    assert "hil tracker register" in err and "--registration FILE" in err


def test_a_corrupt_registration_is_refused_before_anything_starts(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = synthetic_registration(tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_text(good.read_text().replace("compliance_scale = ", "compliance_scale = 'x' #"))
    assert main(["run", "--no-log", "--registration", str(bad)]) == EXIT_CONFIG
    out = capsys.readouterr()
    assert out.err.startswith(f"hil: configuration error: {bad}: joints.compliance_scale")
    assert "drives enabled" not in out.out and out.err.count("\n") == 1
    missing = tmp_path / "missing.toml"
    assert main(["run", "--no-log", "--external", "--yes", "--registration",
                 str(missing)]) == EXIT_CONFIG
    assert str(missing) in capsys.readouterr().err


@pytest.mark.parametrize(("old", "new", "message"), [
    ('robot = "comau-racer-7-14"', 'robot = "kuka-kr6"',
     r"robot = 'kuka-kr6', this session's robot is 'comau-racer-7-14'"),
    ('tracker = "sender_id 1"', 'tracker = "AT960 123456"',
     r"tracker = 'AT960 123456': a session checks the stream's sender id")])
def test_a_registration_of_another_robot_or_tracker_kind_is_refused(
        tmp_path: Path, old: str, new: str, message: str) -> None:
    good = synthetic_registration(tmp_path)
    other = tmp_path / "other.toml"
    text = good.read_text()
    assert old in text
    other.write_text(text.replace(old, new))
    with pytest.raises(ConfigError, match=message):
        prepare_session(load_cabinet(builtin_cabinet()), _options(other), say=lambda _: None)


def test_an_old_registration_is_warned_about(tmp_path: Path) -> None:
    cabinet = load_cabinet(builtin_cabinet())
    lines: list[str] = []
    prepare_session(cabinet, _options(synthetic_registration(tmp_path, days_old=9.5)),
                    say=lines.append)
    (warning,) = [line for line in lines if line.startswith("warning: the registration")]
    assert "is 9.5 days old (more than 7)" in warning and "register the tracker again" in warning
    lines.clear()
    prepare_session(cabinet, _options(synthetic_registration(tmp_path, days_old=9.5),
                                      registration_max_age_s=10 * 86400.0), say=lines.append)
    assert not [line for line in lines if line.startswith("warning")]


def test_a_registration_of_another_tracker_stops_the_session_before_the_arm_moves(
        tmp_path: Path) -> None:
    """The embedded tracker streams as sender id 1; a registration for sender id 9 stops the
    session once the drives are enabled, before the move to the start."""
    lines: list[str] = []
    result = run_embedded(load_cabinet(builtin_cabinet()),
                          _options(synthetic_registration(tmp_path, sender_id=9)),
                          say=lines.append)
    assert result.stopped is not None and result.trials == []
    assert result.stopped.startswith("the tracker stream carries sender id 1, the "
                                     "registration") and "sender_id 9" in result.stopped
    assert not [line for line in lines if line.startswith("move to the path's start")]


def test_a_tracker_moved_since_its_registration_stops_the_session_at_the_check(
        tmp_path: Path) -> None:
    """The cell's registration, then the tracker moved by 3 mm (the profile's [tracker]): the
    quick check at the calibration pose sees it and stops before the first trial. (The cell as
    registered passes it: every other session, e.g. tests/test_session.py's.)"""
    cabinet = load_cabinet(builtin_cabinet())
    registration = registration_of(cabinet)
    x, y, z = CELL.position_m
    w, qx, qy, qz = CELL.orientation
    ox, oy, oz = CELL.reflector_offset_m
    moved = tmp_path / "moved.toml"
    moved.write_text((PROFILE_DIR / "paper.toml").read_text()
                     + f"\n[tracker]\nposition_m = [{x + 0.003!r}, {y!r}, {z!r}]\n"
                     f"quaternion = [{w!r}, {qx!r}, {qy!r}, {qz!r}]\n"
                     f"reflector_offset_m = [{ox!r}, {oy!r}, {oz!r}]\n")
    result = run_embedded(cabinet, _options(registration), profile=str(moved),
                          say=lambda _: None)
    assert result.trials == [] and result.stopped is not None
    assert result.stopped.startswith("registration check at λ = 0: the tracker sees the TCP ")
    assert "the tracker or the robot moved since" in result.stopped
    assert result.registration_check is not None and 2.5e-3 < result.registration_check < 3.5e-3


def test_the_frame_maps_the_tracker_into_the_base_and_takes_the_offset_off(
        tmp_path: Path) -> None:
    """The registration's frame: a tracker point back into the base (x = Rᵀ(m − t)), and the
    TCP from the reflector with the encoders' orientation; the expected TCP at rest is the
    nominal kinematics at the sagged link angles."""
    model = NominalModel(load_robot())
    reg = read_registration(synthetic_registration(tmp_path)).registration
    reg = replace(reg, offset=np.array([0.002, -0.003, 0.004]), compliance=1.0)
    frame = TrackerFrame(reg, model)
    q = np.radians([10.0, 40.0, -70.0, 20.0, 50.0, -30.0])
    tcp, rot = model.fk(q)
    reflector = reg.rotation @ (tcp + rot @ reg.offset) + reg.translation
    np.testing.assert_allclose(frame.point(reflector), tcp + rot @ reg.offset, atol=1e-12)
    np.testing.assert_allclose(frame.tcp(reflector, q), tcp, atol=1e-12)
    pose = frame.pose(TcpPose(reg.rotation @ tcp + reg.translation, reg.rotation @ rot))
    np.testing.assert_allclose(pose.position, tcp, atol=1e-12)
    np.testing.assert_allclose(pose.rotation, rot, atol=1e-12)
    sagged = q - model.gravity(q) / model.robot.stiffness
    np.testing.assert_allclose(frame.expected_tcp(q), model.fk(sagged)[0], atol=1e-15)
    assert float(np.linalg.norm(frame.expected_tcp(q) - tcp)) > 1e-4  # the sag is seen
