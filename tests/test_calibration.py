"""The static joint-offset calibration before trial 0 (Sec. V of the paper)."""

from __future__ import annotations

import numpy as np
import pytest

from hil.calibration import CalibrationError, calibrate
from hil.experiment import Calibration
from hil.model.description import load_robot
from hil.nominal import NominalModel

SETTINGS = Calibration(settle_s=0.002, average_s=0.01, iterations=3)


@pytest.fixture(scope="module")
def model() -> NominalModel:
    return NominalModel(load_robot())


def test_offsets_put_the_measured_tcp_on_the_point(model: NominalModel) -> None:
    """A robot whose joints sit 0.03° off (and whose TCP the tracker sees with 5 µm noise)."""
    rng = np.random.default_rng(7)
    q_point = np.array([0.1, -0.3, 0.4, 0.2, -0.8, 0.3])
    x_point = model.fk(q_point)[0]
    bias = np.radians([0.03, -0.03, 0.02, 0.05, 0.04, -0.05])

    def hold(q_ref: np.ndarray) -> np.ndarray:
        return model.fk(q_ref + bias)[0] + rng.normal(0.0, 5e-6, 3)

    res = calibrate(hold, model, q_point, x_point, SETTINGS, 1e-3)
    assert np.linalg.norm(res.error_before) > 0.5e-3  # the offsets matter (~1 mm)
    assert np.linalg.norm(res.error_after) < 20e-6
    assert np.all(res.offsets[3:] == 0.0)  # a 3-D measurement moves the main axes only
    residual = x_point - model.fk(q_point + res.offsets + bias)[0]
    assert np.linalg.norm(residual) < 20e-6


def test_no_valid_tracker_estimate_is_a_clear_error(model: NominalModel) -> None:
    q_point = np.zeros(6)
    with pytest.raises(CalibrationError, match="valid estimate in only 0 of 10 cycles"):
        calibrate(lambda q: None, model, q_point, model.fk(q_point)[0], SETTINGS, 1e-3)


def test_a_robot_that_does_not_follow_the_offsets_is_refused(model: NominalModel) -> None:
    q_point = np.array([0.1, -0.3, 0.4, 0.2, -0.8, 0.3])
    stuck = model.fk(q_point)[0] + np.array([1e-3, 0.0, 0.0])
    with pytest.raises(CalibrationError, match="did not converge"):
        calibrate(lambda q: stuck, model, q_point, model.fk(q_point)[0], SETTINGS, 1e-3)
