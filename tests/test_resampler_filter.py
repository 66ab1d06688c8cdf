"""The resampler's per-axis filter against an independent reference: filterpy's stacked one.

The reference (:class:`Reference`) is the textbook 3-D filter in filterpy: the state
``[x, vx, (ax), y, vy, (ay), z, vz, (az)]``, ``F`` and ``Q`` as ``(n, n)`` matrices (``Q`` from
filterpy's ``Q_continuous_white_noise``, the closed form for any ``dt``, where the resampler folds
nominal steps over a drop), ``H`` and a diagonal ``R`` per sample, the gate from scipy's
chi-square quantile, filterpy's ``predict``/``update``, and filterpy's ``rts_smoother`` for the
fixed-lag estimate. On one stream with drops, off-grid timestamps, outliers, a beam break and
a different σ per axis and per sample, the resampler's causal and smoothed estimates (position
and covariance) must equal the reference's, and the reference's covariance must stay
block-diagonal (the axes never couple: the reason the resampler can run them apart).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter
from scipy.stats import chi2

from drivers.tracker import kalman
from drivers.tracker.resampler import Measurement, Resampler, ResamplerConfig

PERIOD_NS = 1_000_000
LATENCY_NS = 3_000_000


def modelled_dt(dt_ns: int) -> float:
    """The step the resampler models for ``dt_ns``: whole periods on the grid (within a
    quarter period), else ``dt`` rounded to 1 µs; s."""
    k = round(dt_ns / PERIOD_NS)
    if k >= 1 and abs(dt_ns - k * PERIOD_NS) * 4 <= PERIOD_NS:
        return k * PERIOD_NS / 1e9
    return max(1, round(dt_ns / 1000)) * 1e-6


class Reference:
    """The stacked 3-D filter, in filterpy (see the module docstring)."""

    def __init__(self, cfg: ResamplerConfig) -> None:
        self.cfg = cfg
        self.order = 2 if cfg.model == "cv" else 3
        self.n = 3 * self.order
        self.gate = float(chi2.ppf(cfg.gate_probability, 3))
        self.h = np.zeros((3, self.n))
        self.h[np.arange(3), np.arange(3) * self.order] = 1.0
        self.kf: KalmanFilter | None = None
        self.samples = 0
        #: the current track: (t_ns, x (n, 1), P (n, n), F and Q into it) per step
        self.steps: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    def matrices(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        f1 = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        f1 = f1[: self.order, : self.order]
        q = Q_continuous_white_noise(self.order, dt, self.cfg.process_noise, block_size=3)
        return np.kron(np.eye(3), f1), np.asarray(q, dtype=float)

    def ingest(self, t_ns: int, z: np.ndarray, sigma: np.ndarray, valid: bool) -> None:
        if not valid:
            self.kf = None
            return
        r = np.diag(sigma**2)
        if self.kf is None:
            kf = self.kf = KalmanFilter(dim_x=self.n, dim_z=3)
            kf.H = self.h
            kf.x = self.h.T @ z.reshape(3, 1)
            var = [0.0, self.cfg.init_velocity_sigma**2, self.cfg.init_accel_sigma**2]
            kf.P = np.diag(np.tile(var[: self.order], 3)) + self.h.T @ r @ self.h
            self.samples = 1
            self.steps = [(t_ns, kf.x.copy(), kf.P.copy(), np.eye(self.n),
                           np.zeros((self.n, self.n)))]
            return
        kf = self.kf
        f, q = self.matrices(modelled_dt(t_ns - self.steps[-1][0]))
        kf.predict(F=f, Q=q)
        y = z.reshape(3, 1) - self.h @ kf.x
        nis = float((y.T @ np.linalg.inv(self.h @ kf.P @ self.h.T + r) @ y)[0, 0])
        if self.samples < self.cfg.warmup_samples or nis <= self.gate:
            kf.update(z.reshape(3, 1), R=r)
            self.samples += 1
        self.steps.append((t_ns, kf.x.copy(), kf.P.copy(), f, q))

    def _at(self, x: np.ndarray, p: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        f, q = self.matrices(dt)
        x, p = f @ x, f @ p @ f.T + q
        return (self.h @ x).ravel(), self.h @ p @ self.h.T

    def estimate(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        t, x, p, _, _ = self.steps[-1]
        return self._at(x, p, (t_ns - t) / 1e9)

    def smoothed(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """filterpy's RTS over the steps up to ``lag_s`` after the one at or before ``t_ns``."""
        assert self.kf is not None
        times = [s[0] for s in self.steps]
        k = max(i for i, t in enumerate(times) if t <= t_ns)
        end = min(len(times) - 1, k + max(1, round(self.cfg.lag_s / self.cfg.period_s)))
        # the backward pass from end to k needs no step before k
        xs, ps, fs, qs = (np.array([s[i] for s in self.steps[k : end + 1]]) for i in (1, 2, 3, 4))
        x, p, _, _ = self.kf.rts_smoother(xs, ps, fs, qs)
        return self._at(x[0], p[0], (t_ns - times[k]) / 1e9)


def stream(seed: int) -> list[Measurement]:
    """1.5 s at 1 kHz of a 3-D Lissajous TCP path (up to ~1 m/s): 3 % drops, 2 % of the
    timestamps 0.4 periods late (off the grid), 0.5 % outliers of 2 mm, a beam break at 0.8 s,
    σ per axis 10, 20 and 30 µm varying by ±30 % along the stream. Arrival 3 ms after the
    timestamp (a synchronised clock)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(1500):
        if rng.random() < 0.03:
            continue
        t_ns = i * PERIOD_NS + (400_000 if rng.random() < 0.02 else 0)
        t = t_ns / 1e9
        true = np.array([0.3 * math.sin(2.0 * t), 0.2 * math.sin(3.0 * t + 0.5),
                         1.0 + 0.1 * math.sin(5.0 * t)])
        sigma = np.array([10e-6, 20e-6, 30e-6]) * (1.0 + 0.3 * math.sin(7.0 * t))
        z = true + rng.normal(0.0, 1.0, 3) * sigma
        if rng.random() < 0.005:
            z += rng.normal(0.0, 2e-3 / math.sqrt(3), 3)
        out.append(Measurement(t_ns, z, sigma, not 0.8 <= t < 0.81, t_ns + LATENCY_NS))
    return out


@pytest.mark.parametrize("model", ["cv", "ca"])
def test_estimates_equal_filterpy_on_a_stream(model: str) -> None:
    cfg = ResamplerConfig(model=model, clock="synchronized",  # type: ignore[arg-type]
                          nominal_latency_s=LATENCY_NS / 1e9,
                          process_noise=5.0 if model == "cv" else 20.0)
    res, ref = Resampler(cfg), Reference(cfg)
    back_ns = round(cfg.lag_s * 1e9) + 5_000_000
    causal = smoothed = 0
    for m in stream(seed=3):
        res.ingest(m)
        ref.ingest(m.t_ns, m.position, m.sigma, m.valid)
        tick = m.arrival_ns + 370_000  # a controller tick after it arrived
        est = res.estimate(tick)
        if est.valid:
            causal += 1
            pos, cov = ref.estimate(tick)
            np.testing.assert_allclose(est.position, pos, rtol=0, atol=1e-12)
            np.testing.assert_allclose(est.covariance, cov, rtol=1e-9, atol=1e-24)
        sm = res.smoothed(tick - back_ns)
        if sm.valid:
            smoothed += 1
            pos, cov = ref.smoothed(tick - back_ns)
            np.testing.assert_allclose(sm.position, pos, rtol=0, atol=1e-12)
            # the gains solve with P⁻, whose entries span 1e-10 m² to 400 m²/s⁴ on the first
            # steps of a track: the two roundings differ there by up to 4e-8 (filterpy's
            # resampler did too), elsewhere by 1e-12
            np.testing.assert_allclose(sm.covariance, cov, rtol=1e-6, atol=1e-24)
        if ref.kf is not None:  # the axes never couple
            o, p = ref.order, ref.kf.P
            blocks = np.kron(np.eye(3), np.ones((o, o))).astype(bool)
            assert not p[~blocks].any()
    c = res.counters
    assert c.gated >= 3 and c.invalid >= 5 and causal > 1300 and smoothed > 1200, (c, causal,
                                                                                   smoothed)


@pytest.mark.parametrize("probability", [0.5, 0.9, 0.99, 0.9973, 0.9999, 0.999999, 1 - 1e-12])
def test_gate_is_the_chi_square_quantile(probability: float) -> None:
    """The gate of 3 degrees of freedom, without scipy, is scipy's ``chi2.ppf``."""
    assert kalman.chi2_3_quantile(probability) == pytest.approx(chi2.ppf(probability, 3),
                                                                rel=1e-13)
    res = Resampler(ResamplerConfig(gate_probability=min(probability, 0.999999)))
    assert res._gate == pytest.approx(chi2.ppf(res.config.gate_probability, 3), rel=1e-13)


@pytest.mark.parametrize("order", [2, 3])
@pytest.mark.parametrize("dt", [1e-4, 1e-3, 3e-3, 0.0123])
def test_white_noise_is_filterpys(order: int, dt: float) -> None:
    """``F`` and ``Q`` of one axis are filterpy's block (``"cv"``: in the leading 2 × 2, the
    acceleration row and column zero)."""
    step = kalman.white_noise(order, dt, 7.0)
    q = Q_continuous_white_noise(order, dt, 7.0)
    np.testing.assert_array_equal(step.q[:order, :order], q)
    assert not step.q[order:].any() and not step.q[:, order:].any()
    f = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(step.f[:order, :order], f[:order, :order])
    assert step.coeffs == tuple(float(v) for v in (step.f[0, 1], step.f[0, 2], step.f[1, 2],
                                                   *step.q[np.triu_indices(3)]))
