"""Resampler: accuracy against a synthetic truth, gating, validity, clock estimation, shapes.

The stream (:func:`make_stream`) is what a laser tracker of the AT960 kind delivers: a smooth
3-D Lissajous path with TCP speeds up to 1.3 m/s, sampled at 1 kHz in a tracker clock with an
offset and 20 µs/s drift, 10 µm noise per axis, 3 ms latency plus exponential jitter (mean
0.2 ms, FIFO delivery), 2 % drops and 0.5 % outliers of 2 mm, from a seeded generator.
:func:`run` replays it against 1 kHz controller ticks (phase-shifted from the samples) and scores
hold-last, the causal estimate and the fixed-lag smoothed estimate (3-D error norm, after a
0.5 s settling time). ``tools/bench_tracker.py`` uses the same two functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from drivers.errors import ConfigError
from drivers.tracker import kalman
from drivers.tracker.resampler import Estimate, Measurement, Resampler, ResamplerConfig

NS = 1_000_000_000
HOST0_NS = 5_000_000_000_000  # host monotonic clock at the start of the stream
TRK_OFFSET_NS = 1_234_567_891  # tracker clock ahead of the host at HOST0
DRIFT = 20e-6  # tracker clock runs fast by 20 µs/s
SPEED_MAX = 1.3  # m/s
LATENCY_S = 0.003
JITTER_S = 0.0002
SETTLE_S = 0.5

_AMP = np.array([0.40, 0.30, 0.15])  # m
_FREQ = np.array([0.35, 0.55, 0.25])  # Hz
_PHASE = np.array([0.0, 0.7, 1.9])


def _speed_scale() -> float:
    t = np.linspace(0.0, 40.0, 400_001)
    vel = (_AMP * 2 * np.pi * _FREQ) * np.cos(2 * np.pi * _FREQ * t[:, None] + _PHASE)
    return SPEED_MAX / float(np.linalg.norm(vel, axis=1).max())


_SCALE = _speed_scale()


def truth(t_s: np.ndarray | float) -> np.ndarray:
    """True TCP position at host time ``t_s`` (s since the start), ``(..., 3)`` m."""
    t = np.asarray(t_s, dtype=float)[..., None]
    return np.array([1.0, 0.2, 0.8]) + _AMP * np.sin(
        2 * np.pi * _FREQ * _SCALE * t + _PHASE)


def host_to_tracker(host_ns: np.ndarray) -> np.ndarray:
    """The tracker clock, ns, at host times ``host_ns`` (int64)."""
    rel = host_ns - HOST0_NS
    return host_ns + TRK_OFFSET_NS + np.round(rel * DRIFT).astype(np.int64)


@dataclass
class Stream:
    """Measurements in arrival order, with the host acquisition time of each (ns)."""

    measurements: list[Measurement]
    host_ns: np.ndarray
    outliers: int
    samples: int


def make_stream(duration_s: float = 10.0, *, seed: int = 1, noise: float = 10e-6,
                drop: float = 0.02, outlier: float = 0.005, outlier_size: float = 2e-3,
                beam_breaks: tuple[tuple[float, float], ...] = (),
                holes: tuple[tuple[float, float], ...] = ()) -> Stream:
    """A recorded tracker stream (see the module docstring). ``beam_breaks`` flag samples
    invalid, ``holes`` remove them; both are ``(start_s, duration_s)`` in host time."""
    rng = np.random.default_rng(seed)
    n = round(duration_s * 1000)
    # the tracker samples on its own 1 kHz grid
    trk0 = int(host_to_tracker(np.array([HOST0_NS]))[0])
    t_trk = trk0 + np.arange(n, dtype=np.int64) * 1_000_000
    host_ns = HOST0_NS + np.round((t_trk - trk0) / (1.0 + DRIFT)).astype(np.int64)
    t_s = (host_ns - HOST0_NS) / NS
    pos = truth(t_s) + rng.normal(0.0, noise, (n, 3))
    is_out = rng.random(n) < outlier
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    pos[is_out] += outlier_size * direction[is_out]
    latency = LATENCY_S + rng.exponential(JITTER_S, n)
    arrival = np.maximum.accumulate(host_ns + np.round(latency * NS).astype(np.int64))
    keep = rng.random(n) >= drop
    valid = np.ones(n, dtype=bool)
    for start, dur in beam_breaks:
        valid[(t_s >= start) & (t_s < start + dur)] = False
    for start, dur in holes:
        keep[(t_s >= start) & (t_s < start + dur)] = False
    sigma = np.full(3, noise)
    ms = [Measurement(int(t_trk[i]), pos[i], sigma, bool(valid[i]), int(arrival[i]))
          for i in np.flatnonzero(keep)]
    return Stream(ms, host_ns[keep], int((is_out & keep & valid).sum()), int(keep.sum()))


@dataclass
class Scores:
    """Error statistics (3-D norm, m) of one estimator over the scored ticks."""

    rms: float
    p95: float
    max: float
    valid_fraction: float

    @staticmethod
    def of(err: list[float], n_ticks: int) -> Scores:
        e = np.asarray(err)
        if e.size == 0:
            return Scores(math.nan, math.nan, math.nan, 0.0)
        return Scores(float(np.sqrt(np.mean(e**2))), float(np.percentile(e, 95)),
                      float(e.max()), e.size / max(n_ticks, 1))


@dataclass
class Run:
    """The result of replaying a stream against the controller ticks."""

    hold: Scores
    causal: Scores
    smoothed: Scores
    resampler: Resampler
    tick_ns: np.ndarray
    causal_valid: np.ndarray  # (n_ticks,) bool
    causal_err: np.ndarray  # (n_ticks,) m, NaN where invalid
    cost_ns: np.ndarray = field(default_factory=lambda: np.zeros(0))


def run(stream: Stream, config: ResamplerConfig | None = None, *, smooth_every: int = 1,
        time_it: bool = False) -> Run:
    """Replay ``stream`` at 1 kHz controller ticks (0.37 ms off the sample grid).

    At each tick every measurement that has arrived is ingested, then ``estimate(tick)`` is
    scored against the truth at the tick; every ``smooth_every`` ticks ``smoothed(tick - D)``
    with ``D = lag + 10 ms`` is scored against the truth at ``tick - D``. Hold-last is the last
    arrived valid measurement. With ``time_it`` the ingest+estimate time of each tick is kept.
    """
    import time

    res = Resampler(config)
    cfg = res.config
    duration_ns = stream.measurements[-1].arrival_ns - HOST0_NS
    ticks = HOST0_NS + 370_000 + np.arange(0, duration_ns, 1_000_000, dtype=np.int64)
    back_ns = round((cfg.lag_s + 0.010) * NS)
    ms = stream.measurements
    i = 0
    hold: np.ndarray | None = None
    e_hold: list[float] = []
    e_smooth: list[float] = []
    e_causal = np.full(ticks.size, np.nan)
    valid = np.zeros(ticks.size, dtype=bool)
    cost = np.zeros(ticks.size, dtype=np.int64)
    settle_ns = HOST0_NS + round(SETTLE_S * NS)
    n_scored = 0
    for j, tick_np in enumerate(ticks):
        tick = int(tick_np)
        t0 = time.perf_counter_ns() if time_it else 0
        while i < len(ms) and ms[i].arrival_ns <= tick:
            res.ingest(ms[i])
            if ms[i].valid:
                hold = ms[i].position
            i += 1
        est: Estimate = res.estimate(tick)
        if time_it:
            cost[j] = time.perf_counter_ns() - t0
        true = truth((tick - HOST0_NS) / NS)
        valid[j] = est.valid
        if est.valid:
            e_causal[j] = float(np.linalg.norm(est.position - true))
        if tick < settle_ns:
            continue
        n_scored += 1
        if hold is not None:
            e_hold.append(float(np.linalg.norm(hold - true)))
        if j % smooth_every == 0:
            sm = res.smoothed(tick - back_ns)
            if sm.valid:
                e_smooth.append(float(np.linalg.norm(
                    sm.position - truth((tick - back_ns - HOST0_NS) / NS))))
    scored = ticks >= settle_ns
    causal = [float(e) for e in e_causal[scored & valid]]
    return Run(Scores.of(e_hold, n_scored), Scores.of(causal, n_scored),
               Scores.of(e_smooth, math.ceil(n_scored / smooth_every)), res, ticks, valid,
               e_causal, cost)


# ------------------------------------------------------------------------------ accuracy
@pytest.fixture(scope="module")
def nominal() -> Run:
    return run(make_stream(10.0, seed=1), smooth_every=2)


def test_causal_and_smoothed_accuracy(nominal: Run) -> None:
    print(f"hold {nominal.hold}\ncausal {nominal.causal}\nsmoothed {nominal.smoothed}")
    assert nominal.hold.rms > 3e-3  # the baseline really is bad: latency × speed
    assert nominal.causal.rms <= 30e-6
    assert nominal.causal.valid_fraction > 0.99
    assert nominal.smoothed.rms <= 10e-6
    assert nominal.smoothed.valid_fraction > 0.99
    assert nominal.causal.max < 200e-6


def test_nis_is_consistent(nominal: Run) -> None:
    assert 2.0 <= nominal.resampler.mean_nis <= 4.0


def test_outliers_are_gated(nominal: Run) -> None:
    c = nominal.resampler.counters
    stream_outliers = make_stream(10.0, seed=1).outliers
    assert abs(c.gated - stream_outliers) <= 3
    assert c.reopened == 0 and c.gaps == 0 and c.invalid == 0


def test_clock_drift_is_estimated(nominal: Run) -> None:
    # controller - tracker shrinks by DRIFT per tracker second
    assert nominal.resampler.clock.drift == pytest.approx(-DRIFT / (1 + DRIFT), abs=2e-6)


# ------------------------------------------------------------------------------ validity
def test_beam_break_is_invalid_and_recovers() -> None:
    start, dur = 3.0, 0.2
    r = run(make_stream(5.0, seed=2, beam_breaks=((start, dur),)), smooth_every=10)
    t = (r.tick_ns - HOST0_NS) / NS
    during = (t >= start + LATENCY_S + 0.002) & (t < start + dur)
    assert during.sum() > 190 and not r.causal_valid[during].any()
    after = t >= start + dur + LATENCY_S + 0.030
    assert r.causal_valid[after].mean() > 0.99
    assert np.nanmax(r.causal_err[after & (t < start + dur + 0.5)]) < 100e-6
    assert r.resampler.counters.invalid == pytest.approx(200, abs=8)


def test_gap_longer_than_max_gap_is_invalid_not_extrapolated() -> None:
    start, dur = 2.0, 0.05
    cfg = ResamplerConfig()
    r = run(make_stream(3.0, seed=3, drop=0.0, outlier=0.0, holes=((start, dur),)), cfg,
            smooth_every=10)
    t = (r.tick_ns - HOST0_NS) / NS
    late = (t > start + cfg.max_gap_s + LATENCY_S + 0.002) & (t < start + dur)
    assert late.sum() > 30 and not r.causal_valid[late].any()
    assert r.resampler.counters.gaps == 1
    after = t >= start + dur + LATENCY_S + 0.030
    assert r.causal_valid[after].all()
    assert np.nanmax(r.causal_err[after]) < 100e-6


def test_valid_estimates_are_never_older_than_the_limit() -> None:
    cfg = ResamplerConfig()
    res = Resampler(cfg)
    s = make_stream(1.0, seed=4)
    for m in s.measurements:
        res.ingest(m)
    last = s.measurements[-1]
    t_ctrl = res.clock.to_controller(last.t_ns)
    assert res.estimate(t_ctrl + round(0.005 * NS)).valid
    late = res.estimate(t_ctrl + round((cfg.max_gap_s + cfg.nominal_latency_s + 1e-3) * NS))
    assert not late.valid and np.isnan(late.position).all()


def test_reopens_after_a_jump() -> None:
    """A step of the target larger than the gate is accepted after ``reopen_after`` samples."""
    cfg = ResamplerConfig(reopen_after=5)
    res = Resampler(cfg)
    sigma = np.full(3, 10e-6)
    for k in range(200):
        p = np.zeros(3) if k < 100 else np.array([0.01, 0.0, 0.0])
        res.ingest(Measurement(k * 1_000_000, p, sigma, True, k * 1_000_000 + 3_000_000))
    assert res.counters.reopened == 1 and res.counters.gated == 5
    est = res.estimate(res.clock.to_controller(199 * 1_000_000))
    assert est.valid and est.position[0] == pytest.approx(0.01, abs=1e-5)


def test_stale_and_non_finite_are_counted() -> None:
    res = Resampler()
    sigma = np.full(3, 10e-6)
    res.ingest(Measurement(1_000_000, np.zeros(3), sigma, True, 4_000_000))
    res.ingest(Measurement(1_000_000, np.zeros(3), sigma, True, 4_000_000))
    res.ingest(Measurement(2_000_000, np.array([np.nan, 0, 0]), sigma, True, 5_000_000))
    assert res.counters.stale == 1 and res.counters.invalid == 1
    assert not res.estimate(5_000_000).valid


# -------------------------------------------------------------------------------- shapes
@pytest.mark.parametrize("model", ["cv", "ca"])
def test_an_update_is_the_kalman_update_for_any_input_shape(model: str) -> None:
    """An update equals the hand-written Kalman update of the stacked filter (state
    ``[x, vx, (ax), y, …]`` ``(n, 1)``, covariance ``(n, n)``) and filterpy's own
    ``KalmanFilter.predict``/``update`` with a column ``z``; the same sample given as ``(3,)``,
    ``(3, 1)`` or a list gives the same state, bit for bit.

    A ``(3,)`` measurement next to an ``(n, 1)`` state broadcasts silently (``(3,) - (3, 1)``
    is ``(3, 3)``); the resampler takes any of these shapes to three floats. This checks shapes
    and numbers."""
    cfg = ResamplerConfig(model=model)  # type: ignore[arg-type]
    order = 2 if model == "cv" else 3
    n = 3 * order
    sigma = np.array([10e-6, 20e-6, 30e-6])

    def fed() -> Resampler:  # the same 20 samples, into a new resampler
        res = Resampler(cfg)
        rng = np.random.default_rng(0)
        for k in range(20):
            res.ingest(Measurement(k * 1_000_000, rng.normal(0, 1e-5, 3), sigma, True, k))
        assert res._track is not None
        return res

    res = fed()
    assert res._track is not None
    x0, p0 = kalman.stacked(res._track.state, order)
    one = res._transition(1_000_000)
    f = np.kron(np.eye(3), one.f[:order, :order])
    q = np.kron(np.eye(3), one.q[:order, :order])
    z = np.array([1e-5, -2e-5, 3e-5])
    accepted = res.counters.accepted
    res.ingest(Measurement(20 * 1_000_000, z, sigma, True, 20))
    assert res.counters.accepted == accepted + 1
    x, p = kalman.stacked(res._track.state, order)
    xp, pp = f @ x0, f @ p0 @ f.T + q
    h, r = np.zeros((3, n)), np.diag(sigma**2)
    h[np.arange(3), np.arange(3) * order] = 1.0
    k_gain = pp @ h.T @ np.linalg.inv(h @ pp @ h.T + r)
    x_expected = xp + k_gain @ (z.reshape(3, 1) - h @ xp)
    assert x.shape == (n, 1) and p.shape == (n, n)
    np.testing.assert_allclose(x, x_expected, rtol=1e-9, atol=1e-15)
    ref = KalmanFilter(dim_x=n, dim_z=3)
    ref.x, ref.P, ref.H = x0.copy(), p0.copy(), h
    ref.predict(F=f, Q=q)
    ref.update(z.reshape(3, 1), R=r)
    np.testing.assert_allclose(x, ref.x, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(p, ref.P, rtol=1e-6, atol=1e-18)
    for as_given in (z.reshape(3, 1), z.tolist()):  # the same sample in other shapes
        other = fed()
        other.ingest(Measurement(20 * 1_000_000, as_given, sigma, True, 20))
        assert other._track is not None and other._track.state == res._track.state
    est = res.estimate(res.clock.to_controller(20 * 1_000_000))
    assert est.position.shape == (3,) and est.covariance.shape == (3, 3)


def test_drop_is_folded_predict_steps() -> None:
    """A drop of two samples is three nominal steps folded into one (per axis: the three axes
    share ``F`` and ``Q``), which is the closed-form step of three periods."""
    res = Resampler()
    one, three = res._transition(1_000_000), res._transition(3_000_000)
    f, q = np.eye(3), np.zeros((3, 3))
    for _ in range(3):
        f, q = one.f @ f, one.f @ q @ one.f.T + one.q
    np.testing.assert_allclose(three.f, f)
    np.testing.assert_allclose(three.q, q)
    closed = kalman.white_noise(3, 3e-3, res.config.process_noise)
    np.testing.assert_allclose(three.f, closed.f, rtol=1e-12)
    np.testing.assert_allclose(three.q, closed.q, rtol=1e-12)
    assert res._transition(1_100_000).f[0, 1] == pytest.approx(1e-3)  # on the grid
    assert res._transition(100_000).f[0, 1] == pytest.approx(1e-4)  # off the grid: own dt
    assert res._transition(1_500_000).f[0, 1] == pytest.approx(1.5e-3)


# -------------------------------------------------------------------------------- config
@pytest.mark.parametrize("kwargs", [
    {"model": "cj"}, {"period_s": 0.0}, {"process_noise": -1.0}, {"gate_probability": 1.0},
    {"warmup_samples": 0}, {"reopen_after": 0}, {"max_gap_s": 1e-4}, {"lag_s": -0.1},
    {"clock_forgetting": 0.1}, {"clock_block_s": 1e-3},
])
def test_config_is_validated(kwargs: dict[str, object]) -> None:
    with pytest.raises(ConfigError, match=next(iter(kwargs))):
        ResamplerConfig(**kwargs)  # type: ignore[arg-type]


def test_tracker_clock_jumps_restart_the_clock_and_never_give_wrong_valid_output() -> None:
    """The tracker clock leaps 0.5 s ahead at 2 s and 0.3 s back at 4 s: each jump is counted,
    the clock fit and the track restart, and no estimate is valid while it is wrong."""
    def truth(t: float) -> np.ndarray:
        return np.array([1.0 + 0.2 * math.sin(2 * t), 0.1 * math.sin(3 * t), 1.0])

    res, rng = Resampler(), np.random.default_rng(1)
    errors, valid_after = [], {2000: 0, 4000: 0}
    for k in range(6000):
        jump = 0 if k < 2000 else 500_000_000 if k < 4000 else 200_000_000
        t_ns = k * 1_000_000 + jump
        res.ingest(Measurement(t_ns, truth(k * 1e-3) + rng.normal(0, 1e-5, 3),
                               np.full(3, 1e-5), True, k * 1_000_000 + 3_000_000))
        e = res.estimate(k * 1_000_000)
        if e.valid:
            errors.append(float(np.linalg.norm(e.position - truth(k * 1e-3))))
            for start in valid_after:
                if start <= k < start + 100:
                    valid_after[start] += 1
    assert res.counters.clock_jumps == 2
    assert max(errors) < 1e-4  # nothing valid is off (without the check: 0.24 m)
    assert valid_after[2000] >= 80  # a leap ahead is seen at once
    assert valid_after[4000] >= 40  # a step back once clock_jump_confirm samples agree
