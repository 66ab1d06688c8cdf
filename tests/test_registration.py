"""Tracker registration: synthetic truths on the nominal kinematics (the joints sagging under
the nominal gravity by a compliance scale c), the refusals, the file."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.errors import ConfigError, HilError
from hil.model.description import load_robot
from hil.nominal import NominalModel
from hil.registration import (
    MAX_CONDITION,
    MIN_POSES,
    N_PARAMETERS,
    Registration,
    RegistrationError,
    compact_poses,
    default_poses,
    predict,
    register,
    sag,
)
from hil.registration_file import (
    RegistrationFile,
    dump_registration,
    read_registration,
    write_registration,
)

NOISE = 10e-6  # m, per axis and pose
#: eᵀΣ⁻¹e of the 10 parameter errors is 10·F(10, 26) (σ² estimated from 3·12 − 10 residual
#: dof); this bound is exceeded with probability 1e-4 (scipy.stats.f.ppf(0.9999, 10, 26) · 10)
MAHALANOBIS_9999 = 60.9


@pytest.fixture(scope="module")
def model() -> NominalModel:
    return NominalModel(load_robot())


Truth = tuple[np.ndarray, np.ndarray, np.ndarray, float]


def truth(rng: np.random.Generator | None = None) -> Truth:
    """(R, t, o, c) of a tracker 2.5-4 m from the base, turned about z by any angle and tilted
    by up to 10°, a reflector a few mm from the TCP, and joints 0.5-1.5 times as compliant as
    the description says. Without ``rng``: 3 m away, 30° yaw, 5° tilt, c = 0.8."""
    if rng is None:
        yaw, tilt, roll, distance, azimuth, height = 30.0, 5.0, 0.0, 3.0, 20.0, 0.5
        offset, compliance = np.array([2e-3, -3e-3, 4e-3]), 0.8
    else:
        yaw, azimuth = rng.uniform(-180.0, 180.0, 2)
        tilt, roll = rng.uniform(-10.0, 10.0, 2)
        distance, height = rng.uniform(2.5, 4.0), rng.uniform(0.0, 1.5)
        offset, compliance = rng.uniform(-5e-3, 5e-3, 3), float(rng.uniform(0.5, 1.5))
    # the tracker's axes and position in the base frame, then tracker ← base
    r_bt = Rotation.from_euler("ZYX", [yaw, tilt, roll], degrees=True).as_matrix()
    a = np.radians(azimuth)
    p_bt = np.array([distance * np.cos(a), distance * np.sin(a), height])
    return r_bt.T, -r_bt.T @ p_bt, offset, compliance


def measure(model: NominalModel, poses: np.ndarray, true: Truth,
            rng: np.random.Generator | None = None, noise: float = NOISE) -> np.ndarray:
    """The reflector in the tracker frame at rest at encoder angles ``poses``: the links at
    q − c·sag(q)."""
    r, t, o, c = true
    out = []
    for q in poses:
        p, rot = model.fk(q - c * sag(model, q))
        out.append(r @ (p + rot @ o) + t)
    m = np.array(out)
    return m if rng is None else m + rng.normal(0.0, noise, m.shape)


def errors(reg: Registration, true: Truth) -> np.ndarray:
    """Rotation error δφ (R̂ = R·exp(δφ)), translation, offset and compliance errors (10,), in
    the order of ``covariance``."""
    r, t, o, c = true
    dphi = Rotation.from_matrix(r.T @ reg.rotation).as_rotvec()
    return np.r_[dphi, reg.translation - t, reg.offset - o, reg.compliance - c]


def test_the_default_set_is_inside_the_limits_and_well_conditioned(model: NominalModel) -> None:
    poses = default_poses()
    assert poses.shape == (12, 6)
    assert np.all(poses >= model.robot.lower) and np.all(poses <= model.robot.upper)
    reg = register(model, poses, measure(model, poses, truth()))
    assert reg.condition < 7.5, reg.condition          # 7.16, docs/tracker-registration.md
    for q in poses:                                    # above the floor, off the column
        tcp, flange = model.fk(q)[0], model.fk(q, "flange")[0]
        assert tcp[2] > 0.3 and flange[2] > 0.3 and np.hypot(*tcp[:2]) > 0.45


@pytest.mark.parametrize("poses", [default_poses(), compact_poses()], ids=["default", "compact"])
def test_noiseless_measurements_give_the_truth(model: NominalModel, poses: np.ndarray) -> None:
    """Exact up to the linearisation of the sag: the solve takes g at the encoder angles, the
    truth too (both K⁻¹·g(q)), so nothing is left but rounding."""
    true = truth()
    reg = register(model, poses, measure(model, poses, true))
    e = errors(reg, true)
    assert np.abs(e[:9]).max() < 1e-11 and abs(e[9]) < 1e-8, e
    assert reg.max < 1e-11
    assert np.abs(predict(model, reg, poses[3]) - measure(model, poses[3:4], true)[0]).max() \
        < 1e-11


def test_a_rigid_arm_gives_a_compliance_scale_of_zero(model: NominalModel) -> None:
    """The rigid plant: the links are where the encoders say; c comes out 0 within its σ."""
    rng = np.random.default_rng(7)
    r, t, o, _ = truth(rng)
    reg = register(model, default_poses(), measure(model, default_poses(), (r, t, o, 0.0), rng))
    assert abs(reg.compliance) < 4 * reg.sigma_compliance and reg.sigma_compliance < 0.02


@pytest.mark.parametrize("seed", range(8))
def test_truth_recovered_within_20_um_and_20_urad(model: NominalModel, seed: int) -> None:
    """A random tracker pose and reflector offset, 10 µm noise: error < 20 µm / 20 µrad / 20 µm
    and consistent with the stated covariance (Mahalanobis distance below its 1e-4 tail)."""
    rng = np.random.default_rng(seed)
    true = truth(None if seed == 0 else rng)
    poses = default_poses()
    reg = register(model, poses, measure(model, poses, true, rng))
    e = errors(reg, true)
    assert np.linalg.norm(e[0:3]) < 20e-6, e
    assert np.linalg.norm(e[3:6]) < 20e-6, e
    assert np.linalg.norm(e[6:9]) < 20e-6, e
    assert e @ np.linalg.solve(reg.covariance, e) < MAHALANOBIS_9999


def test_the_uncertainty_matches_the_actual_error(model: NominalModel) -> None:
    """Over 12 truths and noise draws: the mean χ²/10 of the errors is about 1 (σ neither
    over- nor under-stated by more than a factor ~1.5) and σ from the residuals about 10 µm."""
    chi2, noise = [], []
    poses = default_poses()
    for seed in range(100, 112):
        rng = np.random.default_rng(seed)
        true = truth(rng)
        reg = register(model, poses, measure(model, poses, true, rng))
        e = errors(reg, true)
        chi2.append(e @ np.linalg.solve(reg.covariance, e) / N_PARAMETERS)
        noise.append(np.sqrt(np.sum(reg.residuals ** 2) / (3 * len(poses) - N_PARAMETERS)))
        assert np.all(np.abs(e) < 4 * np.sqrt(np.diag(reg.covariance)))
    assert 0.5 < np.mean(chi2) < 1.6, chi2
    assert 0.8 * NOISE < np.mean(noise) < 1.2 * NOISE, noise


# -- refusals -------------------------------------------------------------------------------

def test_too_few_poses_is_refused(model: NominalModel) -> None:
    poses = default_poses()[:MIN_POSES - 1]
    with pytest.raises(RegistrationError, match=rf"^{MIN_POSES - 1} poses; .*at least "
                                                rf"{MIN_POSES}"):
        register(model, poses, measure(model, poses, truth()))


@pytest.mark.parametrize("missing", [None, [np.nan, 0.0, 0.0]])
def test_a_pose_without_measurement_is_refused(model: NominalModel, missing: object) -> None:
    m: list[object] = list(measure(model, default_poses(), truth()))
    m[7] = missing
    with pytest.raises(RegistrationError, match=r"^pose 7: no measurement") as info:
        register(model, default_poses(), m)
    assert info.value.pose == 7
    assert isinstance(info.value, HilError) and isinstance(info.value, ValueError)


def same_orientation_poses() -> np.ndarray:
    """Twelve poses of one TCP orientation: j2, j3 vary, j5 undoes them (j2, j3, j5 parallel
    at j4 = 0), so the offset o is indistinguishable from t."""
    return np.radians([[10, 10 + d2, -90 + d3, 0, 30 - d2 + d3, 40]
                       for d2 in (-20, 0, 20, 40) for d3 in (-30, 0, 30)])


def test_a_set_of_one_orientation_is_refused(model: NominalModel) -> None:
    poses = same_orientation_poses()
    rot0 = model.fk(poses[0])[1]
    assert all(np.abs(model.fk(q)[1] - rot0).max() < 1e-12 for q in poses)
    m = measure(model, poses, truth(), np.random.default_rng(0))
    with pytest.raises(RegistrationError, match=rf"badly conditioned: condition number "
                                                rf"\S+ > {MAX_CONDITION:.4g} \(weakest: "
                                                rf"(offset|translation)"):
        register(model, poses, m)


def test_a_set_with_a_fixed_wrist_is_refused_by_a_tighter_bound(model: NominalModel) -> None:
    """The default positions with the wrist at one angle: solvable (condition 28.5, the offset
    σ three to ten times the default set's), refused when the caller asks for 10."""
    poses = default_poses().copy()
    poses[:, 3:] = np.radians([0.0, 30.0, 0.0])
    true = truth()
    m = measure(model, poses, true, np.random.default_rng(1))
    reg = register(model, poses, m)
    assert 20.0 < reg.condition < MAX_CONDITION
    assert reg.sigma_offset.max() > 5 * register(
        model, default_poses(), measure(model, default_poses(), true,
                                        np.random.default_rng(1))).sigma_offset.max()
    with pytest.raises(RegistrationError, match=r"condition number 28\.\d+ > 10 "):
        register(model, poses, m, max_condition=10.0)


def test_a_residual_over_the_bound_is_refused(model: NominalModel) -> None:
    rng = np.random.default_rng(5)
    m = measure(model, default_poses(), truth(rng), rng)
    assert register(model, default_poses(), m, max_residual=60e-6).max < 60e-6
    m[5] += [0.0, 0.3e-3, 0.0]                       # a moved tracker or a bad sample
    with pytest.raises(RegistrationError, match=r"^pose 5: residual \d+\.\d µm > the bound "
                                                r"60\.0 µm") as info:
        register(model, default_poses(), m, max_residual=60e-6)
    assert info.value.pose == 5


# -- the file -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def record(model: NominalModel) -> RegistrationFile:
    rng = np.random.default_rng(11)
    reg = register(model, default_poses(), measure(model, default_poses(), truth(rng), rng))
    return RegistrationFile(registration=reg, tracker='AT960 "sn" 123\\4 – ü',
                            date=datetime(2026, 12, 20, 9, 30, 5, 123456, tzinfo=UTC),
                            robot="comau-racer-7-14")


def test_the_file_round_trips(record: RegistrationFile, tmp_path: Path) -> None:
    path = tmp_path / "registration.toml"
    write_registration(path, record)
    back = read_registration(path)
    assert back.tracker == record.tracker and back.date == record.date
    assert back.robot == record.robot and back.registration.compliance == \
        record.registration.compliance
    a, b = record.registration, back.registration
    assert np.abs(a.rotation - b.rotation).max() < 1e-15
    for name in ("translation", "offset", "poses", "measurements", "residuals", "covariance"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert b.condition == a.condition and b.rms == a.rms and b.max == a.max
    assert np.array_equal(a.sigma_rotation, b.sigma_rotation)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda s: s[: len(s) // 2], r"not valid TOML"),
    (lambda s: s.replace("\ntranslation_m = ", "\n# translation_m = "), r"\[transform\] lacks "
                                                                      r"'translation_m'"),
    (lambda s: s.replace("quaternion = [", "quaternion = [0.1, "), r"transform\.quaternion "
                                                                   r"must be a list of 4"),
    (lambda s: s.replace("[transform]", "[transform]\nscale = 1.0"), r"unknown key 'scale'"),
    (lambda s: s.replace("format = 2", "format = 1"), r"format = 1; .*no compliance scale"),
    (lambda s: s.replace("compliance_scale = ", "# compliance_scale = ", 1),
     r"\[joints\] lacks 'compliance_scale'"),
    (lambda s: s.replace("\nrobot = ", "\n# robot = "), r"robot must be a non-empty string"),
    (lambda s: s.replace("date = 2026-12-20T09:30:05.123456Z", "date = 2026-12-20"),
     r"date must be an ISO 8601 date-time"),
    (lambda s: s.replace("measured_m = [", "measured_m = [1.0, ", 1), r"pose\[0\]\.measured_m"),
    (lambda s: s.replace("residual_m = [", "# residual_m = [", 1), r"pose\[0\]\.residual_m "
                                                                    r"must be a list of 3"),
])
def test_a_corrupt_file_is_refused(record: RegistrationFile, tmp_path: Path, edit: object,
                                   message: str) -> None:
    path = tmp_path / "registration.toml"
    text = dump_registration(record)
    assert callable(edit)
    path.write_text(edit(text))
    with pytest.raises(ConfigError, match=message) as info:
        read_registration(path)
    assert str(info.value).startswith(str(path)) and "\n" not in str(info.value)


def test_a_non_unit_quaternion_or_edited_residual_is_refused(record: RegistrationFile,
                                                             tmp_path: Path) -> None:
    path = tmp_path / "registration.toml"
    text = dump_registration(record)
    quat = text.split("quaternion = [")[1].split("]")[0]
    w = float(quat.split(",")[0])
    path.write_text(text.replace(f"quaternion = [{w!r}", f"quaternion = [{w * 1.001!r}"))
    with pytest.raises(ConfigError, match=r"transform\.quaternion must be a unit"):
        read_registration(path)
    first = text.split("residual_m = [")[1].split(",")[0]
    path.write_text(text.replace(f"residual_m = [{first}", "residual_m = [0.5e-3", 1))
    with pytest.raises(ConfigError, match=r"quality\.residual_(rms|max)_m = .* does not match"):
        read_registration(path)
