"""``hil tracker register`` on the embedded rig: the virtual tracker placed in the cell, the
registration that finds it again, its refusals, and its file.

A registration run of the tests is ~25 s of simulated motion: six poses near the robot's home
(12 s of moves from there with the session's 0.25 rad/s joint move, condition number 19.4),
instead of the compact set's ~45 s and the default set's ~300 s. Measured numbers and the
reasons for the bounds: docs/tracker-registration.md.
"""

from __future__ import annotations

import contextlib
import io
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.cabinet_file import load_cabinet
from drivers.errors import ConfigError
from drivers.tracker import codec
from hil.cli import builtin_cabinet, main
from hil.embedded import EmbeddedRig
from hil.model.description import load_robot
from hil.motion import JointMove
from hil.registration import RegistrationError
from hil.registration_file import dump_registration, read_registration
from hil.tracker_register import RegisterOptions, load_poses, prepare_registration, run_registration
from sim_target.fault_spec import parse_fault_arg
from sim_target.profile import PROFILE_DIR, load_profile
from sim_target.tracker import TrackerConfig, VirtualTracker
from sim_target.tracker_placement import (
    TrackerPlacement,
    matrix_to_quat,
    parse_placement,
    quat_to_matrix,
)
from tests.conftest import registration_of

#: The test's cell: the tracker 3 m from the base, turned 30° about z (and tilted), the
#: reflector a few mm off the TCP.
TRACKER = """
[tracker]
position_m = [2.6, 1.5, 0.5]
rpy_deg = [1.0, -2.0, 30.0]
reflector_offset_m = [0.002, -0.003, 0.004]
"""
#: The registrations of the ``registered`` fixture take 45-60 s of wall time each, more on a
#: loaded machine: the first test that asks for them waits for both.
REGISTERED_TIMEOUT = 400
#: A pose file: six poses near the robot's home (deg), 12 s of moves from there, condition 19.4.
POSES = """unit = "deg"
poses = [[-21, 23, -63, -26, 25, 27], [-14, 29, -57, -21, 26, 35], [-1, 34, -69, -28, 38, 35],
         [10, 24, -80, -18, 49, 31], [7, -1, -56, 6, 28, 55], [16, 9, -66, 14, 20, 65]]
"""


def _files(folder: Path, plant: str, *, tracker: str = TRACKER) -> tuple[Path, Path]:
    """The plant profile with ``tracker`` appended, and the pose file ``POSES``."""
    profile = folder / f"{plant}_placed.toml"
    profile.write_text((PROFILE_DIR / f"{plant}.toml").read_text() + tracker)
    poses = folder / "poses.toml"
    poses.write_text(POSES)
    return profile, poses


def _errors(out: Path, profile: Path) -> tuple[float, float, float]:
    """‖rotation error‖ (rad), ‖translation error‖ and ‖offset error‖ (m) of the registration
    in ``out`` against the truth of ``profile``'s [tracker]."""
    reg = read_registration(out).registration
    truth = load_profile(str(profile)).tracker
    r, t = truth.tracker_from_base()
    rotation = float(np.linalg.norm(Rotation.from_matrix(r.T @ reg.rotation).as_rotvec()))
    return (rotation, float(np.linalg.norm(reg.translation - t)),
            float(np.linalg.norm(reg.offset - np.array(truth.reflector_offset_m))))


@pytest.fixture(scope="module")
def registered(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, Path, str]]:
    """``hil tracker register --poses FILE --yes`` on the rigid plant: the registration file,
    the profile (the truth) and what the command printed. (The paper plant without its
    kinematic deviations is within 23 µrad / 38 µm / 28 µm, `tools/registration_accuracy.py`;
    the paper cell's registration that the sessions measure is tested below.)"""
    out = {}
    for plant in ("rigid",):
        folder = tmp_path_factory.mktemp(plant)
        profile, poses = _files(folder, plant)
        target = folder / "registration.toml"
        buffer = io.StringIO()
        with contextlib.redirect_stdout(buffer):
            code = main(["tracker", "register", "--profile", str(profile), "--poses",
                         str(poses), "--out", str(target), "--yes"])
        assert code == 0, buffer.getvalue()
        out[plant] = (target, profile, buffer.getvalue())
    return out


# -- the virtual tracker in the cell ----------------------------------------------------------

def test_the_placed_tracker_measures_the_reflector_in_its_own_frame() -> None:
    placement = parse_placement({"position_m": [2.6, 1.5, 0.5], "rpy_deg": [1.0, -2.0, 30.0],
                                 "reflector_offset_m": [0.002, -0.003, 0.004]}, "test")
    r_bt = Rotation.from_euler("xyz", [1.0, -2.0, 30.0], degrees=True).as_matrix()
    np.testing.assert_allclose(quat_to_matrix(placement.orientation), r_bt, atol=1e-15)
    cfg = TrackerConfig(clock_offset_s=0.0, clock_drift=0.0, noise_floor_m=0.0,
                        noise_per_m=0.0, samples_per_datagram=1, orientation_every=1,
                        orientation_sigma_rad=0.0, placement=placement)
    tracker = VirtualTracker(cfg)
    x = np.array([0.9, -0.2, 1.1])
    q_tcp = Rotation.from_euler("zyx", [40.0, -70.0, 15.0], degrees=True)
    payloads = []
    for k in range(5):
        tracker.observe_pose(k * 1_000_000, x, q_tcp.as_matrix())
        payloads += tracker.due(k * 1_000_000 + 10_000_000)
    sample = codec.unpack(payloads[-1]).samples[-1]
    expected = r_bt.T @ (x + q_tcp.as_matrix() @ np.array([0.002, -0.003, 0.004])
                         - np.array([2.6, 1.5, 0.5]))
    np.testing.assert_allclose(sample.position, expected, atol=1e-12)
    assert sample.orientation is not None
    probe = Rotation.from_quat(sample.orientation, scalar_first=True).as_matrix()
    np.testing.assert_allclose(probe, r_bt.T @ q_tcp.as_matrix(), atol=1e-12)
    # what a registration finds: m = R·x + t
    r, t = placement.tracker_from_base()
    np.testing.assert_allclose(r @ (x + q_tcp.as_matrix() @ [0.002, -0.003, 0.004]) + t,
                               expected, atol=1e-12)


def test_the_default_placement_is_the_base_frame_bit_for_bit() -> None:
    x = np.array([0.9, -0.2, 1.1])
    rot = Rotation.from_euler("z", 10.0, degrees=True).as_matrix()
    a, b = VirtualTracker(TrackerConfig(seed=3)), VirtualTracker(TrackerConfig(seed=3))
    for k in range(100):
        a.observe(k * 1_000_000, x)
        b.observe_pose(k * 1_000_000, x, rot)
    assert a.due(10**9) == b.due(10**9)
    assert TrackerPlacement().is_identity


def test_matrix_to_quaternion_round_trips() -> None:
    for rotvec in np.random.default_rng(5).normal(0.0, 2.0, (200, 3)):
        m = Rotation.from_rotvec(rotvec).as_matrix()
        np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(m)), m, atol=1e-12)


@pytest.mark.parametrize(("table", "message"), [
    ({"rpy_deg": [0, 0, 30], "quaternion": [1, 0, 0, 0]}, "not both"),
    ({"quaternion": [1.0, 0.1, 0.0, 0.0]}, "must be a unit"),
    ({"position": [1, 2, 3]}, "unknown key 'position'"),
    ({"position_m": [1, 2]}, "position_m must be a list of 3 numbers"),
    ({"reflector_offset_m": [0, 0, 4]}, "within ±1 m"),
    ({"rpy_deg": [0, 0, "30"]}, "rpy_deg must be a list of 3 numbers"),
])
def test_a_bad_tracker_table_is_refused_naming_the_key(table: dict[str, object],
                                                        message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_placement(table, "profile.toml")


# -- the pose set, before anything moves ------------------------------------------------------

def test_a_pose_file_in_degrees_or_radians(tmp_path: Path) -> None:
    robot = load_robot()
    deg, rad = tmp_path / "deg.toml", tmp_path / "rad.toml"
    deg.write_text(POSES)
    poses = load_poses(deg, robot)
    rad.write_text('unit = "rad"\nposes = ' + str(poses.tolist()) + "\n")
    np.testing.assert_allclose(load_poses(rad, robot), poses)
    assert poses.shape == (6, 6) and math.isclose(poses[0, 0], math.radians(-21))


@pytest.mark.parametrize(("text", "message"), [
    ('poses = [[0, 0, -90, 0, 0, 0]]', "unit = None"),
    ('unit = "deg"\nposes = [[0, 0, -90, 0, 0]]', r"poses\[0\] must be a list of 6"),
    ('unit = "deg"\nposes = []', "poses must be a list"),
    ('unit = "deg"\nposes = [[0, 0, -90, 0, 0, 0]]\nspeed = 1', "unknown key 'speed'"),
])
def test_a_bad_pose_file_is_refused(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "poses.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_poses(path, load_robot())


def test_refusals_before_anything_moves(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "poses.toml"
    path.write_text('unit = "deg"\nposes = [[0, 0, -90, 0, 0, 0], [170, 0, -90, 0, 0, 0]]\n')
    assert main(["tracker", "register", "--poses", str(path)]) == 2
    assert "pose 1: j1 = 170.000° is outside its limits" in capsys.readouterr().err
    path.write_text('unit = "deg"\nposes = ' + str([[10 * k, 30, -60, 0, 30, 0]
                                                   for k in range(5)]) + "\n")
    assert main(["tracker", "register", "--poses", str(path)]) == 2
    assert "refused: 5 poses; a registration needs at least 6" in capsys.readouterr().err
    # one TCP orientation for all: the offset cannot be told from the translation
    path.write_text('unit = "deg"\nposes = ' + str([[10 * k, 30, -60, 0, 30, 0]
                                                   for k in range(6)]) + "\n")
    assert main(["tracker", "register", "--poses", str(path)]) == 2
    assert "badly conditioned: condition number" in capsys.readouterr().err


# -- the registration on the embedded rig -------------------------------------------------------

@pytest.mark.timeout(REGISTERED_TIMEOUT)
def test_registration_recovers_the_tracker_on_the_rigid_plant(
        registered: dict[str, tuple[Path, Path, str]]) -> None:
    """Without the plant's residuals (no kinematic deviations, no elasticity, no friction) the
    nominal-kinematics solve finds the tracker within issue 16's 20 µm / 20 µrad, and no sag
    (docs/tracker-registration.md: the tracker's noise averaged over ~500 samples a pose)."""
    out, profile, printed = registered["rigid"]
    rotation, translation, offset = _errors(out, profile)
    assert rotation <= 20e-6 and translation <= 20e-6 and offset <= 20e-6, \
        (rotation, translation, offset)
    reg = read_registration(out).registration
    assert reg.rms < 5e-6 and reg.condition < 30
    assert abs(reg.compliance) < 0.05, reg.compliance
    assert "residual RMS" in printed and "condition number" in printed
    assert "registration written:" in printed


def test_the_paper_cells_registration_sees_its_joints_sag_under_gravity() -> None:
    """The registration the sessions measure of the paper cell (the compact set; from the run's
    cache): its joints sag under gravity about as the description's stiffness says (c ≈ 1:
    ~480 µrad on J2 at the path's start), which a solve that took the encoders for the link
    angles put into R, t and o (1.6 mrad / 1.1 mm before it was modelled)."""
    reg = read_registration(registration_of(load_cabinet(builtin_cabinet()))).registration
    assert 0.95 < reg.compliance < 1.2 and reg.sigma_compliance < 0.2, \
        (reg.compliance, reg.sigma_compliance)
    # the residuals are the plant's kinematic deviations (±0.2 mm joint origins), not the sag
    assert reg.rms < 300e-6, reg.rms


@pytest.mark.timeout(REGISTERED_TIMEOUT)
def test_the_registration_file_round_trips(registered: dict[str, tuple[Path, Path, str]],
                                           tmp_path: Path) -> None:
    out, _, _ = registered["rigid"]
    record = read_registration(out)
    assert record.tracker == "sender_id 1"
    again = tmp_path / "again.toml"
    again.write_text(dump_registration(record))
    back = read_registration(again)
    reg, other = record.registration, back.registration
    assert (back.tracker, back.date) == (record.tracker, record.date)
    # the rotation goes through its quaternion: equal to the last bits
    np.testing.assert_allclose(other.rotation, reg.rotation, rtol=0, atol=1e-15)
    for name in ("translation", "offset", "poses", "measurements", "residuals", "covariance"):
        np.testing.assert_array_equal(getattr(other, name), getattr(reg, name))
    assert other.condition == reg.condition
    assert reg.poses.shape == (6, 6)
    # the poses are the encoders' at rest: within the cascade's error of the commanded ones
    np.testing.assert_allclose(reg.poses, load_poses(out.parent / "poses.toml", load_robot()),
                               atol=2e-3)


def test_a_beam_break_at_a_pose_is_refused_naming_it(tmp_path: Path) -> None:
    profile, poses_file = _files(tmp_path, "rigid")
    cabinet = load_cabinet(builtin_cabinet())
    prepared = prepare_registration(cabinet, RegisterOptions(poses=str(poses_file),
                                                             out=tmp_path / "r.toml"),
                                    say=lambda s: None)
    robot, poses = prepared.robot, prepared.poses
    # from home to pose 0, its holds, rest and averaging; then the move to pose 1: the beam
    # breaks halfway through that move and stays broken
    first = JointMove.between(np.array(robot.home), poses[0]).duration
    second = JointMove.between(poses[0], poses[1]).duration
    start = first + 1.0 + 0.7 + 0.5 + second / 2
    fault = parse_fault_arg(f"beam_break@{start:.3f}s,duration_s=60")
    rig = EmbeddedRig.for_registration(prepared, profile=str(profile), faults=[fault])
    with pytest.raises(RegistrationError, match=r"^pose 1: the tracker did not see the "
                       r"reflector: 0 valid samples") as info:
        run_registration(prepared, rig)
    assert info.value.pose == 1
    assert not (tmp_path / "r.toml").exists()
