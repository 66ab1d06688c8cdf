"""The joint error the ILC learns from: the tracker's TCP error mapped to the joints, (11)–(13)
for the main axes and (17) for the wrist."""

from __future__ import annotations

import math

import numpy as np

from hil.nominal import NominalModel


def joint_error(model: NominalModel, q_r: np.ndarray, q: np.ndarray, x_r: np.ndarray,
                x: np.ndarray | None) -> np.ndarray:
    """e_q ``(n,)`` rad of the reference ``q_r`` (rad), the encoders ``q`` (rad), the
    reference TCP position ``x_r`` (3,) m and the tracker's estimate ``x`` (3,) m.

    - Wrist axes 4–6, from the encoders (17): e_q,w = q_w,r − q_w.
    - Main axes 1–3, from the tracker: the TCP error e = x_r − x (13) is, to first order in
      e_q, e = J_v(q_r)·e_q (11), so (12) e_q ≈ J_v⁻¹(q_r)·e. A 3-D measurement fixes three
      joints; with the wrist's part known from the encoders, the main axes solve
      J_v,main·e_q,main = e − J_v,wrist·e_q,w (J_v the (3, n) position Jacobian).
    - ``x`` None (no valid estimate): the main axes from the encoders too, as the wrist.
    """
    e_q = q_r - q
    if x is not None:
        jv = model.jacobian(q_r)[:3]
        e_q[:3] = solve3(jv[:, :3], (x_r - x) - jv[:, 3:] @ e_q[3:])
    return e_q


def solve3(a: np.ndarray, b: np.ndarray) -> list[float]:
    """x with a·x = b, ``a`` (3, 3), ``b`` (3,), by Cramer's rule in plain floats (a tenth of
    ``np.linalg.solve``'s cost for one 3 × 3 system); LinAlgError for a singular ``a``."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = a.tolist()
    b0, b1, b2 = b.tolist()
    # the cofactors of the first row, and the determinant along it
    c0, c1, c2 = a11 * a22 - a12 * a21, a12 * a20 - a10 * a22, a10 * a21 - a11 * a20
    det = a00 * c0 + a01 * c1 + a02 * c2
    if det == 0.0 or not math.isfinite(det):
        raise np.linalg.LinAlgError("Singular matrix")
    x0 = (b0 * c0 + a01 * (a12 * b2 - b1 * a22) + a02 * (b1 * a21 - a11 * b2)) / det
    x1 = (a00 * (b1 * a22 - a12 * b2) + b0 * c1 + a02 * (a10 * b2 - b1 * a20)) / det
    x2 = (a00 * (a11 * b2 - b1 * a21) + a01 * (b1 * a20 - a10 * b2) + b0 * c2) / det
    return [x0, x1, x2]
