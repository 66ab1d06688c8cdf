"""Kalman resampler: tracker measurements in, a position estimate at any controller tick out.

* :class:`ClockEstimator` and :class:`SynchronizedClock`: tracker → controller clock maps;
* :class:`Resampler`: a Kalman filter (constant velocity or constant acceleration, three
  independent axes: :mod:`drivers.tracker.kalman`) on the measurement timestamps that gates
  outliers with a chi-square test, predicts over drops and refuses to bridge gaps or beam
  breaks; :meth:`Resampler.estimate` predicts it to a controller tick (causal) and
  :meth:`Resampler.smoothed` gives a fixed-lag Rauch-Tung-Striebel estimate for learning.

Nothing here raises inside the cycle: :meth:`Resampler.ingest` counts what it discards and
:meth:`Resampler.estimate` returns a ``valid`` flag. Only the configuration raises
(:class:`~drivers.errors.ConfigError`).

Design notes: docs/resampler-clock-estimation.md, docs/resampler-tracker-trouble.md,
docs/resampler-per-axis-filter.md.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import IntEnum
from typing import Literal

import numpy as np

from drivers.errors import ConfigError
from drivers.tracker import kalman
from drivers.tracker.kalman import RtsStep, State, Transitions

_NS = 1_000_000_000
_EYE = np.eye(3)  # the transition into the first step of a track (not used by the smoother)
_NAN3, _NAN33 = np.full(3, np.nan), np.full((3, 3), np.nan)  # copied for invalid estimates
_F64 = np.dtype(float)


@dataclass(frozen=True, slots=True)
class Measurement:
    """One tracker sample, independent of the wire format.

    Attributes:
        t_ns: acquisition time in the tracker clock, ns.
        position: ``(3,)`` TCP position, m.
        sigma: ``(3,)`` a-priori standard deviation per axis, m.
        valid: status VALID and beam not broken.
        arrival_ns: time the host received it, ns, in the controller clock.
    """

    t_ns: int
    position: np.ndarray
    sigma: np.ndarray
    valid: bool
    arrival_ns: int


class EstimateStatus(IntEnum):
    """Why an estimate is (in)valid; ``OK`` iff ``Estimate.valid``."""

    OK = 0
    NO_TRACK = 1  #: no measurement since the start, a beam break, a gap or a re-lock
    WARMING_UP = 2  #: fewer than ``warmup_samples`` since the filter (re)started
    TOO_OLD = 3  #: the last accepted measurement is older than the limit
    DEGRADED = 4  #: the stream scatters beyond its σ (windowed NIS above ``nis_limit``)
    FROZEN = 5  #: the stream repeats one position bit for bit
    CLOCK = 6  #: the timestamps disagree with the synchronised clock (a step, re-locking)
    OUT_OF_WINDOW = 7  #: smoothed only: the query is not (yet) within the smoother's window


@dataclass(frozen=True, slots=True)
class Estimate:
    """A position estimate at one controller time.

    Attributes:
        position: ``(3,)`` m (NaN when not ``valid``).
        covariance: ``(3, 3)`` m² (NaN when not ``valid``).
        valid: usable for learning and control; false during a beam break, after a gap, before
            warm-up, and while the stream is degraded, frozen or off the clock.
        age_s: controller time minus the acquisition time of the last accepted measurement, s
            (includes the transport latency); ``inf`` if there is none.
        status: why it is (in)valid.
    """

    position: np.ndarray
    covariance: np.ndarray
    valid: bool
    age_s: float
    status: EstimateStatus = EstimateStatus.OK


@dataclass(frozen=True)
class ResamplerConfig:
    """Resampler settings (frozen; validated on construction).

    Attributes:
        model: ``"cv"`` constant velocity (white acceleration) or ``"ca"`` constant acceleration
            (white jerk), per axis.
        period_s: nominal tracker sample period, s.
        process_noise: continuous white-noise spectral density per axis: m²/s³ (acceleration
            noise) for ``"cv"``, m²/s⁵ (jerk noise) for ``"ca"``.
        gate_probability: probability mass of the chi-square (3 dof) gate on the normalised
            innovation squared; a measurement beyond it is an outlier.
        warmup_samples: samples after (re)initialisation accepted without gating; the output is
            valid only after them.
        reopen_after: consecutive gated samples after which the filter re-initialises on the
            current measurement (a tight gate must not lock the filter out).
        max_gap_s: longest hole in the stream that is bridged by prediction, s. A timestamp gap
            longer than this re-initialises the filter; an estimate whose age exceeds
            ``max_gap_s + nominal_latency_s`` is invalid.
        lag_s: fixed lag of :meth:`Resampler.smoothed`, s.
        init_velocity_sigma: prior standard deviation of the velocity at initialisation, m/s.
        init_accel_sigma: prior standard deviation of the acceleration at initialisation, m/s²
            (``"ca"`` only).
        nominal_latency_s: configured transport latency (tracker acquisition to host arrival),
            s. Not observable from timestamps; subtracted from the clock envelope.
        clock_block_s: length of the blocks whose minimum of ``arrival - t`` feeds the clock
            fit, s.
        clock_forgetting: forgetting factor per block of the clock fit, in (0, 1].
        clock_jump_s: a sample whose ``arrival - t`` lies this far below the clock envelope
            (impossible for a delay), or this far above it for ``clock_jump_confirm``
            samples in a row, is a jump of a clock: the clock fit and the track restart and
            the output is invalid until the filter has warmed up again, s. So is a timestamp
            that goes back (the receiver orders the stream by sequence number). For a
            synchronised clock, samples this much later than the delay floor are refused (see
            :class:`SynchronizedClock`).
        clock_jump_confirm: consecutive samples above the envelope that confirm a jump (and,
            for a synchronised clock, consecutive consistent samples off the clock that confirm a
            step, see :class:`SynchronizedClock`).
        clock_tolerance_s: a sample that arrives this much earlier than the delay floor (a
            synchronised clock) or the clock envelope (an estimated one, once its first block
            closed) allows is time-stamped ahead: the tracker clock stepped, s.
        nis_window: samples (after warm-up) over which the NIS is averaged to tell a degraded
            stream.
        nis_limit: the stream is degraded while that mean, each NIS capped at the gate (so that
            a lone outlier weighs as much as any gated sample), exceeds this; 3 is its
            expectation (3 dof), the default 6 means a scatter about √2 times the σ the tracker
            claims (``inf`` disables). A window of 20 and a limit of 6 find a burst after 3 to 4
            gated samples, and 2 outliers of 20 samples rarely reach it.
        frozen_after: a stream that has shown its noise (this many consecutive samples each
            differing from the one before) and then repeats one position bit for bit this many
            times in a row is frozen: its samples are refused until the position changes, and
            the filter restarts then (0 disables). Gaussian noise never repeats a float64.
        clock: ``"estimate"``: the tracker runs free and its clock is estimated from arrivals
            (:class:`ClockEstimator`); ``"synchronized"``: its timestamps are controller time
            (the tracker is triggered by the controller or synchronised by PTP), nothing is
            estimated. Estimation is only as good as the arrival stamps: stamped once per
            control cycle (as a lock-step session does) they are quantised to the cycle, and the
            envelope sits up to one cycle high — a time shift that at 1 m/s is up to 1 mm.
    """

    model: Literal["cv", "ca"] = "ca"
    period_s: float = 1e-3
    process_noise: float = 20.0
    gate_probability: float = 0.9999
    warmup_samples: int = 10
    reopen_after: int = 10
    max_gap_s: float = 0.010
    lag_s: float = 0.020
    init_velocity_sigma: float = 2.0
    init_accel_sigma: float = 20.0
    nominal_latency_s: float = 0.003
    clock_block_s: float = 0.1
    clock_forgetting: float = 0.98
    clock_jump_s: float = 0.02
    clock_jump_confirm: int = 50
    clock_tolerance_s: float = 0.0005
    nis_window: int = 20
    nis_limit: float = 6.0
    frozen_after: int = 3
    clock: Literal["estimate", "synchronized"] = "estimate"

    def __post_init__(self) -> None:
        def need(ok: bool, key: str, allowed: str) -> None:
            if not ok:
                raise ConfigError(f"resampler.{key} = {getattr(self, key)!r}: must be {allowed}")

        need(self.model in ("cv", "ca"), "model", '"cv" or "ca"')
        need(1e-5 <= self.period_s <= 1.0, "period_s", "in [1e-5, 1] s")
        need(math.isfinite(self.process_noise) and self.process_noise > 0, "process_noise",
             "finite and > 0")
        need(0.5 <= self.gate_probability < 1.0, "gate_probability", "in [0.5, 1)")
        need(1 <= self.warmup_samples <= 10_000, "warmup_samples", "in [1, 10000]")
        need(1 <= self.reopen_after <= 10_000, "reopen_after", "in [1, 10000]")
        need(self.period_s < self.max_gap_s <= 10.0, "max_gap_s", "in (period_s, 10] s")
        need(0.0 <= self.lag_s <= 1.0 and self.lag_s <= 2000 * self.period_s, "lag_s",
             "in [0, 1] s and at most 2000 periods")
        need(self.init_velocity_sigma > 0, "init_velocity_sigma", "> 0")
        need(self.init_accel_sigma > 0, "init_accel_sigma", "> 0")
        need(0.0 <= self.nominal_latency_s <= 1.0, "nominal_latency_s", "in [0, 1] s")
        need(2 * self.period_s <= self.clock_block_s <= 10.0, "clock_block_s",
             "in [2 period_s, 10] s")
        need(0.5 <= self.clock_forgetting <= 1.0, "clock_forgetting", "in [0.5, 1]")
        need(0.0 < self.clock_jump_s <= 10.0, "clock_jump_s", "in (0, 10] s")
        need(1 <= self.clock_jump_confirm <= 10_000, "clock_jump_confirm", "in [1, 10000]")
        need(0.0 < self.clock_tolerance_s <= self.clock_jump_s, "clock_tolerance_s",
             "in (0, clock_jump_s] s")
        need(1 <= self.nis_window <= 10_000, "nis_window", "in [1, 10000]")
        need(self.nis_limit > 3.0, "nis_limit", "> 3 (the expected NIS; inf disables)")
        need(0 <= self.frozen_after <= 10_000, "frozen_after", "in [0, 10000] (0: off)")
        need(self.clock in ("estimate", "synchronized"), "clock", '"estimate" or "synchronized"')


def _xyz(a: np.ndarray | list[float]) -> list[float]:
    """Three numbers ``(3,)`` or ``(3, 1)`` as a list of Python floats."""
    if type(a) is np.ndarray and a.shape == (3,) and a.dtype is _F64:
        return a.tolist()  # the usual case, without the conversions
    return np.asarray(a, dtype=float).reshape(3).tolist()


class ClockEstimator:
    """Online tracker → controller clock map: offset and drift.

    ``arrival_ns - t_ns = offset(t) + latency + jitter`` with ``jitter >= 0``, so the lower
    envelope of ``d = arrival_ns - t_ns`` is ``offset(t) + latency_min``. The minimum of ``d`` in
    each block of ``clock_block_s`` is fed to a recursive least squares line fit (forgetting
    factor per block, a weak prior of zero drift) giving the envelope ``a + b·(t - t_ref)``.
    Absolute latency is *not* observable from timestamps alone: a constant latency and a constant
    offset look the same, so the configured ``nominal_latency_s`` is subtracted. An error in it,
    and the bias of the block minimum above the true envelope, are a constant time shift.

    ``drift`` is ``d(controller - tracker)/d(tracker time)``, s/s. Before the first block closes
    the envelope is the running minimum of ``d`` with zero drift.
    """

    def __init__(self, config: ResamplerConfig) -> None:
        self._block_ns = round(config.clock_block_s * _NS)
        self._latency_ns = round(config.nominal_latency_s * _NS)
        self._lam = config.clock_forgetting
        self._t_ref: int | None = None
        self._d_ref = 0
        self._block_start = 0
        self._block_min_d = 0
        self._block_min_t = 0
        # [a µs, b µs/s]: envelope of d - d_ref against (t - t_ref) in s; the fit's
        # measurement variance is 1 µs², its prior (1 ms)² on a and (100 µs/s)² on b
        self._theta = np.zeros(2)
        self._p = np.diag([1e6, 1e4])
        self._a_ns = 0.0  # envelope at t_ref relative to d_ref, ns (Python float: fast maps)
        self._b = 0.0  # slope, ns/ns
        self._blocks = 0

    @property
    def drift(self) -> float:
        """Estimated drift of the controller clock against the tracker clock, s/s."""
        return float(self._theta[1]) * 1e-6

    @property
    def ready(self) -> bool:
        """True once at least one sample has been observed."""
        return self._t_ref is not None

    @property
    def fitted(self) -> bool:
        """True once the first block has closed: the envelope is a fit, not a running minimum."""
        return self._blocks > 0

    def observe(self, t_ns: int, arrival_ns: int) -> None:
        """Feed one sample's tracker timestamp and host arrival time (ns)."""
        d = arrival_ns - t_ns
        if self._t_ref is None:
            self._t_ref, self._d_ref = t_ns, d
            self._block_start, self._block_min_d, self._block_min_t = t_ns, d, t_ns
            return
        if t_ns - self._block_start >= self._block_ns:
            self._close_block()
            self._block_start, self._block_min_d, self._block_min_t = t_ns, d, t_ns
        elif d < self._block_min_d:
            self._block_min_d, self._block_min_t = d, t_ns
        if self._blocks == 0 and d - self._d_ref < self._theta[0] * 1e3:
            self._theta[0] = (d - self._d_ref) / 1e3  # running minimum until the first block
            self._a_ns = float(d - self._d_ref)

    def _close_block(self) -> None:
        assert self._t_ref is not None
        phi = np.array([1.0, (self._block_min_t - self._t_ref) / _NS])
        y = (self._block_min_d - self._d_ref) / 1e3
        pphi = self._p @ phi
        gain = pphi / (self._lam + phi @ pphi)
        self._theta = self._theta + gain * (y - phi @ self._theta)
        self._p = (self._p - np.outer(gain, pphi)) / self._lam
        self._a_ns, self._b = float(self._theta[0]) * 1e3, float(self._theta[1]) * 1e-6
        self._blocks += 1

    def residual_ns(self, t_ns: int, arrival_ns: int) -> float:
        """``arrival - t`` minus the clock envelope at ``t`` (ns): >= 0 up to the jitter."""
        assert self._t_ref is not None
        return (arrival_ns - t_ns) - (self._d_ref + self._a_ns + self._b * (t_ns - self._t_ref))

    def _offset_ns(self, t_ns: int) -> float:
        assert self._t_ref is not None
        return self._d_ref + self._a_ns + self._b * (t_ns - self._t_ref) - self._latency_ns

    def to_controller(self, t_ns: int) -> int:
        """Tracker time → controller time, ns (0 offset before any sample)."""
        if self._t_ref is None:
            return t_ns
        return t_ns + round(self._offset_ns(t_ns))

    def to_tracker(self, t_ctrl_ns: int) -> int:
        """Controller time → tracker time, ns (inverse of :meth:`to_controller`)."""
        if self._t_ref is None:
            return t_ctrl_ns
        rel = t_ctrl_ns - self._t_ref - self._d_ref + self._latency_ns
        return self._t_ref + round((rel - self._a_ns) / (1.0 + self._b))


class _Sync(IntEnum):
    """What a :class:`SynchronizedClock` makes of one sample's timestamp."""

    IN = 0  #: on the clock: take it
    STEP = 1  #: the timestamps stepped (found now): refuse it, measure the step
    OFF = 2  #: refuse it while the step is being measured
    LATE = 3  #: later than ``clock_jump_s`` behind the delay floor: too old to use, refuse it
    RELOCK = 4  #: the step is measured and the offset moved: take it, on a new track


class SynchronizedClock:
    """The clock map of a tracker whose timestamps are controller time: the identity, up to the
    offset of re-locked steps.

    Same interface as :class:`ClockEstimator`; ``residual_ns`` is the transport delay beyond
    ``nominal_latency_s`` (>= 0 up to jitter when the latency is configured right), and
    :meth:`check` rules on each sample before it is used.

    A synchronised clock that jumped. The timestamps of a tracker triggered by the controller or
    synchronised by PTP are controller time. When they step, the synchronisation broke (PTP
    stepped the tracker's clock, its time base was reset) while the samples are still taken when
    they were: only their labels moved, and every delay ``r = arrival − t − nominal_latency``
    moves by the step. The delay floor is the smallest ``r`` taken, learnt over the first
    ``clock_jump_confirm`` samples and lowered by any smaller one since. A step is certain, and
    only then re-locked, when the timestamps themselves prove it:

    * **ahead**: ``r`` below the floor by more than ``clock_tolerance_s``; no transport delivers
      faster than it ever did;
    * **behind**: a timestamp earlier than the one before (or equal, with another position);
      the receiver releases datagrams in sequence order, so only the clock can do that.

    From that sample on, samples are refused (the estimate is invalid, status ``CLOCK``) while
    ``clock_jump_confirm`` of them, agreeing within ``clock_jump_s``, measure the step as the
    shift of the delay floor (exact: the transport did not change). Then the offset moves by the
    step, the filter restarts, and the estimate is valid after its warm-up. A stream that only
    arrives later is never re-locked: a longer delay looks the same, and re-locking on it would
    pass stale samples off as fresh. A sample more than ``clock_jump_s`` later than the floor is
    refused as too old to use (a delay beyond ``max_gap_s`` makes the estimate too old anyway).

    Not seen: a step ahead smaller than ``clock_tolerance_s`` (it shifts the estimate by at most
    that), and a step behind during an outage longer than the step (the timestamps go on
    increasing; the stream looks late and stays refused, or too old, until synchronised again).
    """

    drift = 0.0

    def __init__(self, config: ResamplerConfig) -> None:
        self._latency_ns = round(config.nominal_latency_s * _NS)
        self._tolerance_ns = round(config.clock_tolerance_s * _NS)
        self._late_ns = round(config.clock_jump_s * _NS)
        self._confirm = config.clock_jump_confirm
        self._seen = False
        self.offset_ns = 0  # controller minus tracker time, ns (0: as configured)
        self._floor: int | None = None  # the smallest delay r taken, ns
        self._taken = 0  # samples taken (the floor is learnt over the first _confirm)
        self._run = 0  # samples measuring a step (0: none)
        self._lo = self._hi = 0  # range of r over them, ns

    @property
    def ready(self) -> bool:
        """True once at least one sample has been observed."""
        return self._seen

    @property
    def pending(self) -> bool:
        """True while a step of the timestamps is being measured (samples are refused)."""
        return self._run > 0

    def observe(self, t_ns: int, arrival_ns: int) -> None:
        """Note a sample (nothing to estimate)."""
        self._seen = True

    def check(self, t_ns: int, arrival_ns: int, back: bool) -> _Sync:
        """The ruling on a sample (see the class docstring); ``back``: its timestamp went back
        (earlier than the one before, or equal with another position)."""
        r = arrival_ns - t_ns - self._latency_ns - self.offset_ns
        floor = self._floor
        if floor is None:
            self._floor, self._taken = r, 1
            return _Sync.IN
        if not self._run:
            if not (back or (self._taken >= self._confirm and r < floor - self._tolerance_ns)):
                if r > floor + self._late_ns:
                    return _Sync.LATE
                if r < floor:
                    self._floor = r
                self._taken += 1
                return _Sync.IN
            self._run, self._lo, self._hi = 1, r, r
            return _Sync.STEP if self._confirm > 1 else self._relock(floor)
        if max(self._hi, r) - min(self._lo, r) > self._late_ns:  # not one step: measure anew
            self._run, self._lo, self._hi = 0, r, r
        self._run += 1
        self._lo, self._hi = min(self._lo, r), max(self._hi, r)
        return _Sync.OFF if self._run < self._confirm else self._relock(floor)

    def _relock(self, floor: int) -> _Sync:
        self.offset_ns += self._lo - floor
        self._run = 0
        return _Sync.RELOCK

    def residual_ns(self, t_ns: int, arrival_ns: int) -> float:
        """Transport delay beyond the nominal latency, ns."""
        return float(arrival_ns - t_ns - self._latency_ns - self.offset_ns)

    def to_controller(self, t_ns: int) -> int:
        """Tracker time → controller time (tracker time plus the re-locked offset), ns."""
        return t_ns + self.offset_ns

    def to_tracker(self, t_ctrl_ns: int) -> int:
        """Controller time → tracker time, ns."""
        return t_ctrl_ns - self.offset_ns


def make_clock(config: ResamplerConfig) -> ClockEstimator | SynchronizedClock:
    """The clock map that ``config.clock`` asks for."""
    return SynchronizedClock(config) if config.clock == "synchronized" else ClockEstimator(config)


@dataclass
class ResamplerCounters:
    """What the resampler did with its input (mutable, monotonic).

    Attributes:
        accepted: measurements used in a filter update.
        gated: measurements rejected as outliers by the chi-square gate.
        reopened: re-initialisations after ``reopen_after`` consecutive rejections.
        gaps: re-initialisations after a timestamp gap longer than ``max_gap_s``.
        invalid: measurements flagged invalid (beam broken, bad status) or non-finite.
        stale: measurements not newer than the last one (duplicates, out of order).
        clock_jumps: jumps of the tracker (or host) clock: restarts of the clock estimate, or
            steps of a synchronised clock (each re-locked after ``clock_jump_confirm`` samples).
        clock_rejected: measurements refused by a synchronised clock: while a step is measured,
            or later than ``clock_jump_s`` behind the delay floor.
        frozen: measurements refused because the stream repeats one position bit for bit.
        degraded: measurements taken while the windowed NIS said the stream is degraded.
    """

    accepted: int = 0
    gated: int = 0
    reopened: int = 0
    gaps: int = 0
    invalid: int = 0
    stale: int = 0
    clock_jumps: int = 0
    clock_rejected: int = 0
    frozen: int = 0
    degraded: int = 0


@dataclass(slots=True)
class _Step:
    """One filter step kept for the fixed-lag smoother (states of :mod:`~drivers.tracker.kalman`,
    immutable: kept by reference)."""

    t_ns: int
    prior: State
    post: State
    f: np.ndarray  # (3, 3) per-axis transition from the previous step to this one
    back: RtsStep | None = None  # the smoother's step from the next step to this one, made once


@dataclass(slots=True)
class _Track:
    """Mutable filter bookkeeping between (re)initialisations: the filtered ``state`` at
    ``t_ns`` and the smoother's ``window`` (its last step holds ``state``)."""

    state: State
    window: deque[_Step]
    t_ns: int = 0
    t_accepted_ns: int = 0
    samples: int = 0
    rejected_in_row: int = 0


class Resampler:
    """Kalman resampler of tracker measurements to controller ticks.

    Feed every measurement in stream order to :meth:`ingest`; ask :meth:`estimate` at any
    controller tick and :meth:`smoothed` for a fixed-lag estimate. Memory is bounded: the
    smoother keeps ``2·lag/period + 16`` steps, the transition cache at most 64 entries.

    The state is one small filter per axis (:mod:`drivers.tracker.kalman`): position,
    velocity and (CA) acceleration in m, m/s, m/s², and their covariance; the three axes share
    ``F`` and ``Q`` and never couple.
    """

    def __init__(self, config: ResamplerConfig | None = None) -> None:
        self.config = config or ResamplerConfig()
        cfg = self.config
        self._order = 2 if cfg.model == "cv" else 3
        self._velocity_var = cfg.init_velocity_sigma**2
        self._accel_var = cfg.init_accel_sigma**2 if self._order == 3 else 0.0
        self._gap_ns = round(cfg.max_gap_s * _NS)
        self._valid_age_s = cfg.max_gap_s + cfg.nominal_latency_s
        self._gate = kalman.chi2_3_quantile(cfg.gate_probability)
        self._lag_ns = round(cfg.lag_s * _NS)
        self._lag_steps = max(1, round(cfg.lag_s / cfg.period_s))
        self._window_len = 2 * self._lag_steps + 16
        self._transition = Transitions(self._order, cfg.period_s, cfg.process_noise)
        self.clock: ClockEstimator | SynchronizedClock = make_clock(cfg)
        self._sync = self.clock if isinstance(self.clock, SynchronizedClock) else None
        self.counters = ResamplerCounters()
        self._jump_ns = cfg.clock_jump_s * _NS
        self._tolerance_ns = cfg.clock_tolerance_s * _NS
        self._above = 0  # consecutive samples far above the clock envelope
        self._track: _Track | None = None
        self._nis_sum = 0.0
        self._nis_count = 0
        # degraded stream: the last nis_window post-warm-up NIS (capped), their sum and limit
        self._nis_ring = [3.0] * cfg.nis_window  # starts at the expectation
        self._nis_at = 0
        self._nis_window_sum = 3.0 * cfg.nis_window
        self._nis_window_limit = cfg.nis_limit * cfg.nis_window
        self._degraded = False
        self._degraded_ns = -(2**62)  # tracker time of the last sample taken while degraded
        self._prev_t = -(2**63)  # timestamp and position of the last sample, valid or not
        self._prev_p: list[float] = []
        # frozen stream: the last valid position, repeats of it and distinct ones in a row
        self._valid_p: list[float] | None = None
        self._repeats = 0
        self._distinct = 0
        self._noisy = False  # the stream has shown its noise (frozen_after distinct in a row)
        self._frozen = False

    # ----------------------------------------------------------------------------- model
    def _q_pos(self, dt: float) -> float:
        """Position variance added by the process noise over ``dt`` s, m²."""
        dt = abs(dt)
        if self._order == 2:
            return self.config.process_noise * dt**3 / 3.0
        return self.config.process_noise * dt**5 / 20.0

    # ----------------------------------------------------------------------------- input
    def ingest(self, m: Measurement) -> None:
        """Feed one measurement (in stream order). Never raises for bad data; counts it."""
        counters = self.counters
        p = _xyz(m.position)
        # the receiver orders the stream: a timestamp going back is the clock stepping back
        back = m.t_ns < self._prev_t or (m.t_ns == self._prev_t and p != self._prev_p)
        self._prev_t, self._prev_p = m.t_ns, p
        sync = self._sync
        if sync is not None:
            verdict = sync.check(m.t_ns, m.arrival_ns, back)
            if verdict:
                if verdict == _Sync.STEP:
                    counters.clock_jumps += 1
                if verdict != _Sync.RELOCK:
                    counters.clock_rejected += 1
                    return
                self._track = None  # the old track is in the old time base
        elif self.clock.ready and (back or self._clock_jumped(m)):
            counters.clock_jumps += 1
            self.clock = make_clock(self.config)
            self._track = None  # its state is in the old time base: never carried over
            self._above = 0
        self.clock.observe(m.t_ns, m.arrival_ns)
        track = self._track
        if track is not None and m.t_ns <= track.t_ns:
            counters.stale += 1
            return
        sx, sy, sz = _xyz(m.sigma)
        if not (m.valid and math.isfinite(p[0] + p[1] + p[2] + sx + sy + sz)
                and sx > 0 and sy > 0 and sz > 0):
            counters.invalid += 1
            self._track = None  # never bridged: re-initialise on the next valid sample
            return
        if self._repeated(p):
            counters.frozen += 1
            return
        r = (sx * sx, sy * sy, sz * sz)
        if track is None:
            self._init(m.t_ns, p, r)
            return
        dt_ns = m.t_ns - track.t_ns
        if dt_ns > self._gap_ns:
            counters.gaps += 1
            self._init(m.t_ns, p, r)
            return
        transition = self._transition(dt_ns)
        prior = post = kalman.predict(track.state, transition)
        nis = kalman.nis(prior, p, r)  # the gate's, before any update
        track.t_ns = m.t_ns
        warm = track.samples >= self.config.warmup_samples
        if warm:
            self._watch_nis(nis, m.t_ns)
        if not warm or nis <= self._gate:
            post = kalman.update(prior, p, r)
            counters.accepted += 1
            if warm:
                self._nis_sum += nis
                self._nis_count += 1
            track.samples += 1
            track.rejected_in_row = 0
            track.t_accepted_ns = m.t_ns
        else:
            counters.gated += 1
            track.rejected_in_row += 1
            if track.rejected_in_row >= self.config.reopen_after:
                counters.reopened += 1
                self._init(m.t_ns, p, r)
                return
        track.state = post
        track.window.append(_Step(m.t_ns, prior, post, transition.f))  # drops the oldest

    def _repeated(self, p: list[float]) -> bool:
        """True if valid position ``p`` ``(3,)`` m belongs to a frozen stream (``frozen_after``):
        it repeats the one before bit for bit, as the last ``frozen_after`` did, after the
        stream has shown its noise. The track is dropped when the stream freezes."""
        n = self.config.frozen_after
        if p != self._valid_p:
            self._valid_p, self._repeats, self._frozen = p, 0, False
            if not self._noisy:
                self._distinct += 1
                self._noisy = n > 0 and self._distinct >= n
            return False
        self._repeats += 1
        self._distinct = 0
        if not (self._noisy and self._repeats >= n):
            return False
        if not self._frozen:
            self._frozen = True
            self._track = None  # what it filtered of the repeats is not carried on
        return True

    def _watch_nis(self, nis: float, t_ns: int) -> None:
        """Slide the degraded-stream window by one post-warm-up NIS (capped at the gate)."""
        capped = nis if nis < self._gate else self._gate
        ring, at = self._nis_ring, self._nis_at
        self._nis_window_sum += capped - ring[at]
        ring[at] = capped
        at += 1
        if at == len(ring):
            at = 0
            self._nis_window_sum = sum(ring)  # no drift of the running sum
        self._nis_at = at
        self._degraded = self._nis_window_sum > self._nis_window_limit
        if self._degraded:
            self.counters.degraded += 1
            self._degraded_ns = t_ns

    def _init(self, t_ns: int, z: list[float], r: tuple[float, float, float]) -> None:
        state = kalman.initial(z, r, self._velocity_var, self._accel_var)
        window = deque([_Step(t_ns, state, state, _EYE)], maxlen=self._window_len)
        self._track = _Track(state, window, t_ns=t_ns, t_accepted_ns=t_ns, samples=1)
        self.counters.accepted += 1

    # ---------------------------------------------------------------------------- output
    @property
    def mean_nis(self) -> float:
        """Mean normalised innovation squared over accepted post-warm-up updates (≈3 if
        consistent); NaN before any."""
        return self._nis_sum / self._nis_count if self._nis_count else math.nan

    def _estimate(self, state: State, dt: float, age_s: float) -> Estimate:
        """The valid estimate of the position of ``state`` predicted by ``dt`` s."""
        pos, var = kalman.position(state, dt)
        q = self._q_pos(dt)
        cov = np.zeros((3, 3))
        cov[0, 0], cov[1, 1], cov[2, 2] = var[0] + q, var[1] + q, var[2] + q
        return Estimate(np.array(pos), cov, True, age_s)

    def _invalid(self, age_s: float, status: EstimateStatus) -> Estimate:
        return Estimate(_NAN3.copy(), _NAN33.copy(), False, age_s, status)

    @property
    def stream_status(self) -> EstimateStatus:
        """What is wrong with the stream now, ``OK`` if nothing (whatever the filter's state):
        ``CLOCK``, ``FROZEN`` or ``DEGRADED``, in that order."""
        if self._sync is not None and self._sync.pending:
            return EstimateStatus.CLOCK
        if self._frozen:
            return EstimateStatus.FROZEN
        return EstimateStatus.DEGRADED if self._degraded else EstimateStatus.OK

    def _clock_jumped(self, m: Measurement) -> bool:
        clock = self.clock
        residual = clock.residual_ns(m.t_ns, m.arrival_ns)
        if residual < (-self._tolerance_ns if isinstance(clock, ClockEstimator) and clock.fitted
                       else -self._jump_ns):
            return True  # earlier than the latency floor allows: the tracker clock leapt ahead
        self._above = self._above + 1 if residual > self._jump_ns else 0
        return self._above >= self.config.clock_jump_confirm

    def estimate(self, t_ctrl_ns: int) -> Estimate:
        """The causal estimate at controller time ``t_ctrl_ns`` (ns); does not modify the filter.

        Predicts the last filtered state to the tick. Invalid before warm-up, after a beam
        break until re-acquisition and warm-up, when the last accepted measurement is older
        than ``max_gap_s + nominal_latency_s``, and while :attr:`stream_status` is not ``OK``.
        """
        track = self._track
        trouble = self.stream_status
        if track is None:
            return self._invalid(math.inf, trouble or EstimateStatus.NO_TRACK)
        t_trk = self.clock.to_tracker(t_ctrl_ns)
        age_s = (t_trk - track.t_accepted_ns) / _NS
        if trouble:
            return self._invalid(age_s, trouble)
        if track.samples < self.config.warmup_samples:
            return self._invalid(age_s, EstimateStatus.WARMING_UP)
        if age_s > self._valid_age_s:
            return self._invalid(age_s, EstimateStatus.TOO_OLD)
        return self._estimate(track.state, (t_trk - track.t_ns) / _NS, age_s)

    def smoothed(self, t_ctrl_ns: int) -> Estimate:
        """Fixed-lag smoothed estimate at controller time ``t_ctrl_ns`` (ns).

        Valid only once measurements at least ``lag_s`` later than it have been filtered (the
        caller asks about the past, ``≳ lag_s + latency`` ago) and while it lies in the kept
        window of the current track. A Rauch-Tung-Striebel pass runs back over ``lag_s`` from
        the filtered state one lag after the query to the step at or before it, then predicts
        to the query time (less than one period). ``age_s`` is the query's distance to that
        step. Invalid too while :attr:`stream_status` is not ``OK``, and for a query not more
        than one lag after the last sample taken while the stream was degraded.
        """
        track = self._track
        trouble = self.stream_status
        if track is None or trouble or track.samples < self.config.warmup_samples:
            return self._invalid(math.inf, trouble or (EstimateStatus.NO_TRACK if track is None
                                                       else EstimateStatus.WARMING_UP))
        t_trk = self.clock.to_tracker(t_ctrl_ns)
        win = track.window
        if t_trk - self._lag_ns <= self._degraded_ns:
            return self._invalid(math.inf, EstimateStatus.DEGRADED)
        if t_trk + self._lag_ns > win[-1].t_ns or t_trk < win[0].t_ns:
            return self._invalid(math.inf, EstimateStatus.OUT_OF_WINDOW)
        steps = list(win)
        k = len(steps) - 1
        while steps[k].t_ns > t_trk:
            k -= 1
        end = min(len(steps) - 1, k + self._lag_steps)
        back: list[RtsStep] = []
        for cur, nxt in zip(steps[k:end], steps[k + 1 : end + 1], strict=True):
            if cur.back is None:  # fixed once the next step exists
                cur.back = RtsStep.of(cur.post, nxt.prior, nxt.f, self._order)
            back.append(cur.back)
        state = kalman.rts(steps[end].post, back, self._order)
        dt = (t_trk - steps[k].t_ns) / _NS
        return self._estimate(state, dt, dt)
