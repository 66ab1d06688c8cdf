"""A time-synchronised tracker: its timestamps are controller time, nothing is estimated."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.errors import ConfigError
from drivers.tracker.resampler import Measurement, Resampler, ResamplerConfig

V = np.array([1.0, -0.5, 0.2])  # m/s


def _lag_after(clock: str) -> float:
    """Stream a constant-velocity TCP; arrivals 2.7-3.0 ms late and stamped on the 1 ms cycle
    that reads them (as a lock-step session does). Returns the mean lag of the estimate (s)."""
    res = Resampler(ResamplerConfig(clock=clock, nominal_latency_s=0.0027))
    rng = np.random.default_rng(2)
    lags = []
    for k in range(3000):
        t = k * 1_000_000 + 400_000  # tracker samples 0.4 ms after the controller's ticks
        arrival = t + 2_700_000 + int(rng.uniform(0, 300_000))
        stamped = -(-arrival // 1_000_000) * 1_000_000  # the cycle that reads it
        res.ingest(Measurement(t, V * t * 1e-9, np.full(3, 1e-6), True, stamped))
        now = (k + 3) * 1_000_000
        est = res.estimate(now)
        if k > 500 and est.valid:
            lags.append(float(V @ (V * now * 1e-9 - est.position)) / float(V @ V))
    return float(np.mean(lags))


def test_synchronised_timestamps_give_no_lag_where_estimation_is_biased() -> None:
    assert abs(_lag_after("synchronized")) < 5e-6
    # estimated from quantised arrivals: the envelope sits high, the estimate lags
    assert _lag_after("estimate") > 100e-6


def test_clock_mode_is_validated() -> None:
    with pytest.raises(ConfigError, match="clock"):
        ResamplerConfig(clock="ptp")  # type: ignore[arg-type]
    assert math.isclose(Resampler(ResamplerConfig(clock="synchronized")).clock.drift, 0.0)
