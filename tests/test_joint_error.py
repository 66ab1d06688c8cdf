"""The joint error the ILC learns from, (11)–(13) and (17), against the nominal model's own
kinematics: what the encoders see, what the tracker adds, and first-order accuracy."""

from __future__ import annotations

import numpy as np
import pytest

from hil.joint_error import joint_error
from hil.model.description import load_robot
from hil.nominal import NominalModel


@pytest.fixture(scope="module")
def model() -> NominalModel:
    return NominalModel(load_robot())


@pytest.fixture(scope="module")
def q_r(model: NominalModel) -> np.ndarray:
    return np.asarray(model.robot.home, dtype=float) + np.array([0.2, -0.1, 0.15, 0.3, -0.4,
                                                                 0.5])


def test_a_joint_error_the_encoders_see_comes_back(model: NominalModel,
                                                   q_r: np.ndarray) -> None:
    """The arm is off by e_q at the joints and the tracker measures the TCP there: the main
    axes get e_q back to first order (the residual is second order in e_q), the wrist exactly
    from the encoders."""
    for size in (1e-3, 1e-4):
        e_true = size * np.array([1.0, -0.7, 0.4, 0.9, -0.5, 0.3])
        q = q_r - e_true
        e_q = joint_error(model, q_r, q, model.fk(q_r)[0], model.fk(q)[0])
        np.testing.assert_array_equal(e_q[3:], q_r[3:] - q[3:])
        residual = np.abs(e_q[:3] - e_true[:3]).max()
        assert residual < 5 * size**2, (size, residual)
        assert residual > 0  # a linearisation, not the identity


def test_a_tcp_error_the_encoders_miss_goes_to_the_main_axes(model: NominalModel,
                                                             q_r: np.ndarray) -> None:
    """Encoders on the reference, the TCP 0.3 mm off (an elastic deflection the motor side
    does not see): the main axes carry it, J_v,main · e_q,main = e; the wrist none."""
    e = np.array([0.3e-3, -0.1e-3, 0.2e-3])
    x_r = model.fk(q_r)[0]
    e_q = joint_error(model, q_r, q_r.copy(), x_r, x_r - e)
    np.testing.assert_array_equal(e_q[3:], np.zeros(3))
    jv = model.jacobian(q_r)[:3]
    np.testing.assert_allclose(jv[:, :3] @ e_q[:3], e, rtol=0, atol=1e-15)


def test_the_wrist_part_of_the_tcp_error_is_not_learned_twice(model: NominalModel,
                                                              q_r: np.ndarray) -> None:
    """Only the wrist is off: the tracker sees the TCP move, but (17) already carries that
    error on the wrist axes, so the main axes get (almost) nothing: their own error, zero, to
    second order."""
    e_true = np.array([0.0, 0.0, 0.0, 1e-3, -1e-3, 2e-3])
    q = q_r - e_true
    e_q = joint_error(model, q_r, q, model.fk(q_r)[0], model.fk(q)[0])
    np.testing.assert_array_equal(e_q[3:], q_r[3:] - q[3:])
    assert np.abs(e_q[:3]).max() < 1e-5
    x_r, x = model.fk(q_r)[0], model.fk(q)[0]
    naive = np.linalg.solve(model.jacobian(q_r)[:3, :3], x_r - x)  # (12) on the main axes alone
    assert np.abs(naive).max() > 100 * np.abs(e_q[:3]).max()


def test_without_a_valid_estimate_every_axis_comes_from_the_encoders(
        model: NominalModel, q_r: np.ndarray) -> None:
    q = q_r - 1e-3
    before = q_r.copy(), q.copy()
    e_q = joint_error(model, q_r, q, model.fk(q_r)[0], None)
    np.testing.assert_array_equal(e_q, q_r - q)
    np.testing.assert_array_equal(q_r, before[0])  # the inputs are not written
    np.testing.assert_array_equal(q, before[1])


def test_the_3x3_solve_is_numpys_to_rounding_and_refuses_a_singular_matrix() -> None:
    from hil.joint_error import solve3

    rng = np.random.default_rng(11)
    for _ in range(2000):
        a, b = rng.normal(size=(3, 3)), rng.normal(size=3)
        x = np.linalg.solve(a, b)
        bound = 1e-14 * np.linalg.cond(a) * max(1.0, float(np.abs(x).max()))
        assert np.abs(np.asarray(solve3(a, b)) - x).max() <= bound
    singular = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 1.0, 1.0]])
    with pytest.raises(np.linalg.LinAlgError):
        solve3(singular, np.ones(3))
    with pytest.raises(np.linalg.LinAlgError):
        solve3(np.full((3, 3), np.nan), np.ones(3))
