"""The resampler's Kalman filter: three independent axes, closed form, in Python floats.

Each axis is the same 1-D model (constant velocity or constant acceleration) with its own
measurement variance; ``F`` and ``Q`` are the same for the three, ``H`` picks the position and
``R`` is diagonal, so a covariance that starts block-diagonal stays so and the 3-D filter is
three filters of one axis: the same numbers (to rounding), without the matrix code. The filter
is plain float arithmetic (a few µs a step); the smoother, off the cycle, is numpy.

* :class:`Transition` and :class:`Transitions`: ``F``, ``Q`` of one step, and their cache;
* :func:`predict`, :func:`nis`, :func:`update`, :func:`initial`: the filter, on immutable
  states (kept by reference by the smoother, never copied);
* :func:`position`: a state predicted to a time; :class:`RtsStep` and :func:`rts`: the
  Rauch-Tung-Striebel smoother;
* :func:`chi2_3_quantile`: the gate on the normalised innovation squared (3 dof).

An axis state is the 9-tuple ``(x, v, a, Pxx, Pxv, Pxa, Pvv, Pva, Paa)``: position m, velocity
m/s, acceleration m/s² and the upper triangle of their covariance. A constant velocity axis
carries ``a = 0`` with zero variance and zero noise (``F`` does not couple it), which adds
exact zeros to the same equations. A :data:`State` is one axis state per axis ``(x, y, z)``.
Design note: docs/resampler-per-axis-filter.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: ``(x, v, a, Pxx, Pxv, Pxa, Pvv, Pva, Paa)`` of one axis (see the module docstring)
AxisState = tuple[float, ...]
State = tuple[AxisState, AxisState, AxisState]

_CACHE_MAX = 64
#: where in an axis state each entry (row, column) of its covariance is
_SYM = np.array([[3, 4, 5], [4, 6, 7], [5, 7, 8]])


@dataclass(frozen=True, slots=True)
class Transition:
    """One step of one axis.

    Attributes:
        f: ``(3, 3)`` ``F``, unit upper triangular.
        q: ``(3, 3)`` ``Q``, m², m²/s, m²/s², … (zero acceleration row for ``"cv"``).
        coeffs: what :func:`predict` uses: ``(F01, F02, F12, Q00, Q01, Q02, Q11, Q12, Q22)``.
    """

    f: np.ndarray
    q: np.ndarray
    coeffs: tuple[float, ...]

    @classmethod
    def of(cls, f: np.ndarray, q: np.ndarray) -> Transition:
        """The transition of ``F`` and ``Q``, both ``(3, 3)``."""
        coeffs = (f[0, 1], f[0, 2], f[1, 2], q[0, 0], q[0, 1], q[0, 2], q[1, 1], q[1, 2], q[2, 2])
        return cls(f, q, tuple(float(c) for c in coeffs))


def white_noise(order: int, dt: float, density: float) -> Transition:
    """The step of ``dt`` s of a continuous white-noise model of ``order`` 2 (constant
    velocity, ``density`` in m²/s³) or 3 (constant acceleration, m²/s⁵)."""
    f = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    q = np.zeros((3, 3))
    if order == 2:
        f[0, 2] = f[1, 2] = 0.0
        q[:2, :2] = [[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]]
    else:
        q[:] = [[dt**5 / 20.0, dt**4 / 8.0, dt**3 / 6.0],
                [dt**4 / 8.0, dt**3 / 3.0, dt**2 / 2.0],
                [dt**3 / 6.0, dt**2 / 2.0, dt]]
    return Transition.of(f, q * density)


class Transitions:
    """The transitions of the steps between samples, cached (at most 64).

    A multiple ``k`` of the nominal period (a drop) is ``k`` nominal steps folded into one:
    ``F_k = F^k``, ``Q_k = Σ F^i Q F^iᵀ``; any other step is built for its own ``dt`` (rounded
    to 1 µs). A step within a quarter period of the grid counts as on it.
    """

    def __init__(self, order: int, period_s: float, density: float) -> None:
        self._order, self._density = order, density
        self._period_ns = round(period_s * 1e9)
        self._nominal = white_noise(order, period_s, density)
        self._cache: dict[int, Transition] = {self._period_ns: self._nominal}

    def __call__(self, dt_ns: int) -> Transition:
        """The transition over ``dt_ns`` (ns, > 0)."""
        period = self._period_ns
        if dt_ns == period:
            return self._nominal  # nearly every step
        k = round(dt_ns / period)
        if k >= 1 and abs(dt_ns - k * period) * 4 <= period:
            key = k * period  # on the grid
        else:
            key = -max(1, round(dt_ns / 1000))  # negative: off the grid, in µs
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        if len(self._cache) >= _CACHE_MAX:
            self._cache.pop(next(c for c in self._cache if c != period))
        if key > 0:
            f1, q1 = self._nominal.f, self._nominal.q
            f, q = np.eye(3), np.zeros((3, 3))
            for _ in range(k):
                f, q = f1 @ f, f1 @ q @ f1.T + q1
            entry = Transition.of(f, q)
        else:
            entry = white_noise(self._order, -key * 1e-6, self._density)
        self._cache[key] = entry
        return entry


def initial(z: list[float], r: tuple[float, float, float], velocity_var: float,
            accel_var: float) -> State:
    """The state on a first measurement: position ``z`` ``(3,)`` m with variance ``r`` ``(3,)``
    m², velocity 0 ± √``velocity_var`` m/s, acceleration 0 ± √``accel_var`` m/s² (0: none)."""
    return ((z[0], 0.0, 0.0, r[0], 0.0, 0.0, velocity_var, 0.0, accel_var),
            (z[1], 0.0, 0.0, r[1], 0.0, 0.0, velocity_var, 0.0, accel_var),
            (z[2], 0.0, 0.0, r[2], 0.0, 0.0, velocity_var, 0.0, accel_var))


def predict(state: State, tr: Transition) -> State:
    """``x⁻ = F x``, ``P⁻ = F P Fᵀ + Q`` on each axis."""
    f01, f02, f12, q00, q01, q02, q11, q12, q22 = tr.coeffs
    out = []
    for x, v, a, pxx, pxv, pxa, pvv, pva, paa in state:
        r00 = pxx + f01 * pxv + f02 * pxa  # the rows of F P
        r01 = pxv + f01 * pvv + f02 * pva
        r02 = pxa + f01 * pva + f02 * paa
        r11 = pvv + f12 * pva
        r12 = pva + f12 * paa
        out.append((x + f01 * v + f02 * a, v + f12 * a, a,
                    r00 + f01 * r01 + f02 * r02 + q00, r01 + f12 * r02 + q01, r02 + q02,
                    r11 + f12 * r12 + q11, r12 + q12, paa + q22))
    return out[0], out[1], out[2]


def nis(prior: State, z: list[float], r: tuple[float, float, float]) -> float:
    """Normalised innovation squared ``yᵀ S⁻¹ y`` of measurement ``z`` ``(3,)`` m with variances
    ``r`` ``(3,)`` m² against ``prior`` (``S`` is diagonal: a sum over the axes)."""
    s0, s1, s2 = prior
    y0, y1, y2 = z[0] - s0[0], z[1] - s1[0], z[2] - s2[0]
    return y0 * y0 / (s0[3] + r[0]) + y1 * y1 / (s1[3] + r[1]) + y2 * y2 / (s2[3] + r[2])


def update(prior: State, z: list[float], r: tuple[float, float, float]) -> State:
    """The Kalman update by measurement ``z`` ``(3,)`` m with variances ``r`` ``(3,)`` m²:
    ``K = P⁻Hᵀ S⁻¹``, ``x = x⁻ + K y``, ``P = P⁻ − K H P⁻`` on each axis."""
    out = []
    for (x, v, a, pxx, pxv, pxa, pvv, pva, paa), zi, ri in zip(prior, z, r, strict=True):
        si = 1.0 / (pxx + ri)
        y = zi - x
        kx, kv, ka = pxx * si, pxv * si, pxa * si
        out.append((x + kx * y, v + kv * y, a + ka * y,
                    pxx - kx * pxx, pxv - kx * pxv, pxa - kx * pxa,
                    pvv - kv * pxv, pva - kv * pxa, paa - ka * pxa))
    return out[0], out[1], out[2]


def position(state: State, dt: float) -> tuple[list[float], list[float]]:
    """Position ``(3,)`` m of ``state`` predicted by ``dt`` s without process noise, and its
    variance per axis ``(3,)`` m² (the covariance is diagonal)."""
    g1, g2 = dt, 0.5 * dt * dt
    pos, var = [], []
    for x, v, a, pxx, pxv, pxa, pvv, pva, paa in state:
        pos.append(x + g1 * v + g2 * a)
        var.append(pxx + g1 * (2.0 * pxv + g1 * pvv) + g2 * (2.0 * pxa + 2.0 * g1 * pva
                                                             + g2 * paa))
    return pos, var


@dataclass(frozen=True, slots=True)
class RtsStep:
    """One backward step of the Rauch-Tung-Striebel smoother, from step ``j + 1`` to step ``j``,
    on the three axes at once (``o`` = order).

    With the gain ``C = P Fᵀ P⁻₊⁻¹`` (``P`` filtered at ``j``; ``F``, ``P⁻₊`` of ``j + 1``), the
    smoothed ``x ← x + C (x₊ − x⁻₊)`` and ``P ← P + C (P₊ − P⁻₊) Cᵀ`` are carried together as
    ``M = [P | x]`` ``(3, o, o + 1)``: ``M ← C M Cₐᵀ + [P − C P⁻₊ Cᵀ | x − C x⁻₊]``, with
    ``Cₐᵀ = diag(Cᵀ, 1)``: two products and a sum per step.

    Attributes:
        c: ``(3, o, o)`` ``C``.
        ct: ``(3, o + 1, o + 1)`` ``Cₐᵀ``.
        offset: ``(3, o, o + 1)`` ``[P − C P⁻₊ Cᵀ | x − C x⁻₊]``.
    """

    c: np.ndarray
    ct: np.ndarray
    offset: np.ndarray

    @classmethod
    def of(cls, post: State, prior_next: State, f_next: np.ndarray, order: int) -> RtsStep:
        """The step back from the state predicted as ``prior_next`` by ``f_next`` ``(3, 3)``
        to the filtered ``post``."""
        o = order
        sym = _SYM[:o, :o]
        post_a, prior_a = np.array(post), np.array(prior_next)  # (3, 9)
        p, p_next = post_a[:, sym], prior_a[:, sym]  # (3, o, o)
        ct = np.linalg.solve(p_next, f_next[:o, :o] @ p)  # Cᵀ = P⁻₊⁻¹ F P (P symmetric)
        c = ct.swapaxes(1, 2)
        offset = np.empty((3, o, o + 1))
        offset[:, :, :o] = p - c @ p_next @ ct
        offset[:, :, o] = post_a[:, :o] - (c @ prior_a[:, :o, None])[:, :, 0]
        ct_a = np.zeros((3, o + 1, o + 1))
        ct_a[:, :o, :o] = ct
        ct_a[:, o, o] = 1.0
        return cls(c, ct_a, offset)


def rts(last: State, steps: list[RtsStep], order: int) -> State:
    """The filtered state ``last`` smoothed back by ``steps`` (from the last to the first)."""
    o = order
    sym = _SYM[:o, :o]
    last_a = np.array(last)
    m = np.empty((3, o, o + 1))
    m[:, :, :o] = last_a[:, sym]
    m[:, :, o] = last_a[:, :o]
    for step in reversed(steps):
        m = step.c @ m @ step.ct + step.offset
    upper = np.triu_indices(o)
    out = np.zeros((3, 9))
    out[:, :o] = m[:, :, o]
    out[:, sym[upper]] = m[:, upper[0], upper[1]]
    rows = out.tolist()
    return tuple(rows[0]), tuple(rows[1]), tuple(rows[2])


def stacked(state: State, order: int) -> tuple[np.ndarray, np.ndarray]:
    """``state`` as one filter over ``[x, vx, (ax), y, vy, (ay), z, vz, (az)]``: ``x``
    ``(n, 1)`` and ``P`` ``(n, n)``, ``n = 3·order`` (zero between the axes)."""
    n = 3 * order
    x, p = np.zeros((n, 1)), np.zeros((n, n))
    sym = _SYM[:order, :order]
    for i, axis in enumerate(state):
        s = np.asarray(axis)
        x[i * order:(i + 1) * order, 0] = s[:order]
        p[i * order:(i + 1) * order, i * order:(i + 1) * order] = s[sym]
    return x, p


def chi2_3_quantile(probability: float) -> float:
    """``x`` with ``P(χ²₃ ≤ x) = probability`` (3 degrees of freedom), ``probability`` in
    (0, 1); by bisection on the survival function ``erfc(√(x/2)) + √(2x/π)·e^(−x/2)``,
    to the last bit."""
    tail = 1.0 - probability
    lo, hi = 0.0, 1.0
    while _chi2_3_sf(hi) > tail:
        lo, hi = hi, 2.0 * hi
    while True:
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            return mid
        if _chi2_3_sf(mid) > tail:
            lo = mid
        else:
            hi = mid


def _chi2_3_sf(x: float) -> float:
    return math.erfc(math.sqrt(0.5 * x)) + math.sqrt(2.0 * x / math.pi) * math.exp(-0.5 * x)
