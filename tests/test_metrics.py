"""Per-trial figures: the paper's orientation error (ZYX Euler angles of R_ref·Rᵀ)."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from hil.metrics import TrialResult, euler_zyx, format_table, orientation_errors


def test_euler_zyx_matches_scipy() -> None:
    rots = Rotation.random(50, random_state=3)
    ours = euler_zyx(rots.as_matrix())
    np.testing.assert_allclose(ours, rots.as_euler("ZYX"), atol=1e-12)


def test_orientation_error_of_a_known_small_rotation() -> None:
    base = Rotation.random(20, random_state=4).as_matrix()
    tilt = Rotation.from_euler("ZYX", [1e-3, -2e-3, 0.5e-3]).as_matrix()
    actual = np.einsum("ij,njk->nik", tilt.T, base)  # R = tiltᵀ·R_ref, so R_ref·Rᵀ = tilt
    err = orientation_errors(base, actual)
    np.testing.assert_allclose(err, math.sqrt(1e-6 + 4e-6 + 0.25e-6), rtol=1e-9)
    assert orientation_errors(base, base).max() < 1e-12


def test_table_columns_in_the_papers_units() -> None:
    r0 = TrialResult(0, 0.1, True, True, np.array([1e-3, 3e-3]), np.radians([0.05, 0.02]))
    r1 = TrialResult(1, 0.1, False, False, np.array([0.3e-3]), np.radians([0.01]))
    text = format_table([r0, r1])
    row0, row1 = text.splitlines()[1:]
    assert "3.000" in row0 and "50.00" in row0 and "100.0 %" in row0  # mm, 1e-3 deg
    assert " off " in row1 and "10.0 %" in row1
    assert math.isclose(r0.rms_mm, math.sqrt(5.0))
