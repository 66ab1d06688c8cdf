"""Online path-indexed PD ILC: equations (10)–(19) and Algorithm 1 of the paper.

λ ∈ [0, 1] is split into ``N`` intervals of length δ = 1/N. Two tables of shape
``(N, n_joints)`` (rad) hold the learned data: ``alpha`` (the unfiltered PD update (10)) and ``u``
(the Q-filtered correction (19), the ILC output). :meth:`PathIlc.step` runs Algorithm 1 once per
control cycle:

1. ``l_k = round(λ_k/δ)``;
2. for every interval entered since the last cycle, once per trial:
   ``α[l] = u[l] + K_p,ilc e_q + K_d,ilc ė_q`` (10), then ``u[l − N_q] = Σ q_G[m] α[l − N_q − m] /
   Σ q_G[m]`` (19) over ``m = −N_q … N_q``;
3. return ``u[l_{k+1}]`` with the lead applied as a *time*.

The entries of u whose window straddles the trial seam are finished when index N − 1 is updated;
their sums are kept current as α changes, so that finishing them is a clip, not 2N_q filters in
one cycle (docs/ilc-trial-seam.md).

What the paper leaves open, decided here (each with a test in ``tests/test_ilc.py``): docs/ilc-*.md
(σ in path indices, lead, crossed intervals, standstill, closed path and trials, trial seam,
invalid measurement, bounds).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.errors import ConfigError

FloatArray = NDArray[np.float64]


def _per_joint(name: str, value: float | Sequence[float], n: int, *, positive: bool,
               allow_inf: bool = False) -> tuple[float, ...]:
    """A scalar or ``(n,)`` configuration value as a tuple, validated (ConfigError names key)."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ConfigError(f"ilc.{name}: expected a scalar or {n} values (one per joint), got "
                          f"shape {arr.shape}")
    finite = np.isfinite(arr) | (np.isposinf(arr) if allow_inf else False)
    in_range = arr > 0 if positive else arr >= 0
    if not (finite & in_range).all():
        rng = "> 0" if positive else ">= 0"
        raise ConfigError(f"ilc.{name}: every value must be finite and {rng}, got {arr.tolist()}")
    return tuple(float(x) for x in arr)


@dataclass(frozen=True)
class IlcConfig:
    """Configuration of the path ILC (defaults: Table I of the paper).

    Attributes:
        n_intervals: N, intervals of the path parameter (δ = 1/N).
        n_joints: n, joints learned.
        n_q: N_q, half width of the Q-filter window (2N_q + 1 taps, path indices).
        f_hz: f, the Q-filter's −3 dB frequency (Hz) at ``lam_dot_nominal``, (16).
        lam_dot_nominal: path speed (trials/s) at which σ (a time) is turned into path indices.
        kp: K_p,ilc per joint (1), scalar or ``(n_joints,)``.
        kd: K_d,ilc per joint (s), scalar or ``(n_joints,)``.
        t_d: lead (s) of the output index.
        u_max: bound of |u| per joint (rad); ``inf`` for none.
        du_max: bound of the output's rate per joint (rad/s); ``inf`` for none.
        closed: the path is closed (λ = 1 is λ = 0): indices, filter and tables wrap.
    """

    n_intervals: int = 10_000
    n_joints: int = 6
    n_q: int = 45
    f_hz: float = 5.0
    lam_dot_nominal: float = 0.1
    kp: float | Sequence[float] = 1.0
    kd: float | Sequence[float] = 0.01
    t_d: float = 0.0
    u_max: float | Sequence[float] = 0.02
    du_max: float | Sequence[float] = 0.5
    closed: bool = True
    _taps: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for key in ("n_intervals", "n_joints", "n_q"):
            value = getattr(self, key)
            if not isinstance(value, int | np.integer) or isinstance(value, bool):
                raise ConfigError(f"ilc.{key}: must be an integer, got {value!r}")
        if self.n_joints < 1:
            raise ConfigError(f"ilc.n_joints: must be >= 1, got {self.n_joints}")
        if self.n_q < 0:
            raise ConfigError(f"ilc.n_q: must be >= 0, got {self.n_q}")
        if self.n_intervals < 4 * self.n_q + 2:
            raise ConfigError(f"ilc.n_intervals: must be >= 4*n_q + 2 = {4 * self.n_q + 2}, "
                              f"got {self.n_intervals}")
        for key in ("f_hz", "lam_dot_nominal"):
            value = getattr(self, key)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(f"ilc.{key}: must be finite and > 0, got {value!r}")
        if not (isinstance(self.t_d, int | float) and math.isfinite(self.t_d) and self.t_d >= 0):
            raise ConfigError(f"ilc.t_d: must be finite and >= 0 (s), got {self.t_d!r}")
        n = self.n_joints
        object.__setattr__(self, "kp", _per_joint("kp", self.kp, n, positive=False))
        object.__setattr__(self, "kd", _per_joint("kd", self.kd, n, positive=False))
        object.__setattr__(self, "u_max", _per_joint("u_max", self.u_max, n, positive=True,
                                                     allow_inf=True))
        object.__setattr__(self, "du_max", _per_joint("du_max", self.du_max, n, positive=True,
                                                      allow_inf=True))
        m = np.arange(-self.n_q, self.n_q + 1, dtype=float)
        q = np.exp(-(m**2) / (2.0 * self.sigma_index**2))  # (18); 1/(σ√2π) cancels in (19)
        object.__setattr__(self, "_taps", q / q.sum())

    @property
    def delta(self) -> float:
        """δ = 1/N, the interval length in λ."""
        return 1.0 / self.n_intervals

    @property
    def sigma_time(self) -> float:
        """σ of (16) in seconds: √ln2 / (2π f)."""
        return math.sqrt(math.log(2.0)) / (2.0 * math.pi * self.f_hz)

    @property
    def sigma_index(self) -> float:
        """σ in path indices: σ_time · λ̇_nominal · N (indices pass at λ̇·N per second)."""
        return self.sigma_time * self.lam_dot_nominal * self.n_intervals

    @property
    def taps(self) -> FloatArray:
        """The normalised Q-filter taps q_G[m]/Σq_G, m = −N_q … N_q, shape ``(2N_q + 1,)``."""
        return self._taps

    def gain_at_f_db(self) -> float:
        """Amplitude response (dB) of the truncated, normalised filter at f and λ̇_nominal."""
        m = np.arange(-self.n_q, self.n_q + 1)
        w = 2.0 * math.pi * self.f_hz / (self.lam_dot_nominal * self.n_intervals)  # rad/index
        return float(20.0 * np.log10(abs(np.sum(self._taps * np.exp(-1j * w * m)))))

    def kp_array(self) -> FloatArray:
        """K_p,ilc as ``(n_joints,)``."""
        return np.asarray(self.kp, dtype=float)

    def kd_array(self) -> FloatArray:
        """K_d,ilc as ``(n_joints,)`` (s)."""
        return np.asarray(self.kd, dtype=float)

    def u_max_array(self) -> FloatArray:
        """|u| bound as ``(n_joints,)`` (rad)."""
        return np.asarray(self.u_max, dtype=float)

    def du_max_array(self) -> FloatArray:
        """Output rate bound as ``(n_joints,)`` (rad/s)."""
        return np.asarray(self.du_max, dtype=float)

    def index(self, lam: float) -> int:
        """``round(λ/δ)``, wrapped modulo N (closed) or clipped to ``[0, N − 1]`` (open)."""
        n = self.n_intervals
        l_raw = math.floor(lam * n + 0.5)
        return l_raw % n if self.closed else min(max(l_raw, 0), n - 1)

    def seam(self) -> FloatArray:
        """Boolean ``(N,)`` mask of the table entries filtered at the trial seam (see module)."""
        mask = np.zeros(self.n_intervals, dtype=bool)
        mask[self.n_intervals - self.n_q:] = True
        if self.closed:
            mask[: self.n_q] = True
        return mask


def _crossed(cfg: IlcConfig, l_prev: int | None, lam_prev: float, l_k: int, lam_k: float,
             ) -> list[tuple[int, float]]:
    """Intervals entered this cycle with their interpolation weights (0 = last cycle, 1 = now).

    Shared by the online and the batch implementation so that both assign the same samples.
    """
    n = cfg.n_intervals
    if l_prev is None:
        return [(l_k, 1.0)]
    if l_k == l_prev:
        return []
    d = (l_k - l_prev) % n if cfg.closed else l_k - l_prev
    if d <= 0 or d > n // 2:
        return [(l_k, 1.0)]
    delta = cfg.delta
    if cfg.closed:  # unwrap λ so that lam_p is near l_prev·δ and lam_now lies ahead of it
        lam_p = lam_prev - round(lam_prev - l_prev * delta)
        lam_now = lam_p + ((lam_k - lam_p) % 1.0)
    else:
        lam_p, lam_now = lam_prev, lam_k
    span = lam_now - lam_p
    crossed = []
    for m_u in range(l_prev + 1, l_prev + d + 1):
        w = 1.0 if span <= 0 else (m_u * delta - lam_p) / span
        crossed.append((m_u % n, 0.0 if w < 0.0 else 1.0 if w > 1.0 else w))  # clipped to [0, 1]
    return crossed


class _SeamSums:
    """The filters (19) across the trial seam, kept current as α changes, for one configuration.

    The seam's entries (``IlcConfig.seam``) are filtered only when index N − 1 is updated, and
    their windows then need α up to N − 1. Instead of running those 2N_q filters in that one
    cycle, ``sums`` holds their unclipped value for the α of the moment: every write of α inside
    the seam's band (the indices their windows cover) adds its change times the taps it meets
    (an outer product), and :meth:`finish` only clips ``sums`` into u.

    Rows p = 0 … R − 1 of ``sums`` ``(R, n_joints)`` are u[N − N_q + p] (mod N: on a closed path
    R = 2N_q, the last N_q and the first N_q entries; on an open one R = N_q, windows cut at
    N − 1 and renormalised). Band positions b = 0 … B − 1 are α[N − 2N_q + b] (mod N; B = 4N_q
    closed, 2N_q open).
    """

    def __init__(self, cfg: IlcConfig, u: FloatArray) -> None:
        n, nq, nj = cfg.n_intervals, cfg.n_q, cfg.n_joints
        self.n, self.n_q = n, nq
        rows, width = (2 * nq, 4 * nq) if cfg.closed else (nq, 2 * nq)
        weights = np.zeros((rows, width))  # sums = weights @ α[band]
        for p in range(rows):
            cut = cfg.taps[: width - p]  # window of row p: band positions p … p + 2N_q
            weights[p, p: p + cut.size] = cut if cfg.closed else cut / cut.sum()
        self._weights = weights
        self._band = (np.arange(width) + n - 2 * nq) % n
        #: α[l] is in the band iff ``l >= band_from or l < band_to``
        self.band_from, self.band_to = n - 2 * nq, (2 * nq if cfg.closed else 0)
        self._taps_of = np.ascontiguousarray(weights.T)[:, :, None]  # (B, R, 1): α[b]'s taps
        self.sums = np.zeros((rows, nj))
        self._work = np.zeros((rows, nj))
        self._hi = np.tile(cfg.u_max_array(), nq)  # the bound of a half's rows, raveled
        self._lo = -self._hi
        # (the raveled sums, the raveled u entries) of the rows p < N_q and p ≥ N_q
        halves = [(self.sums[:nq], u[n - nq:])] + ([(self.sums[nq:], u[:nq])] if cfg.closed
                                                  else [])
        self._halves = [(a.reshape(-1), b.reshape(-1)) for a, b in halves]

    def add(self, li: int, change: FloatArray) -> None:
        """α[li] changed by ``change`` ``(n_joints,)`` rad; li is in the band."""
        taps = self._taps_of[(li - (self.n - 2 * self.n_q)) % self.n]
        np.dot(taps, change[None, :], out=self._work)  # the outer product: BLAS beats a ufunc
        self.sums += self._work

    def reset(self, alpha: FloatArray) -> None:
        """Recompute the sums for the whole table ``alpha`` ``(N, n_joints)`` rad."""
        np.matmul(self._weights, alpha[self._band], out=self.sums)

    def finish(self) -> None:
        """Write the seam's entries of u (rad), clipped to ±u_max."""
        for sums, u in self._halves:
            _clip_into(sums, self._lo, self._hi, u)


def _clip_into(value: FloatArray, lo: FloatArray, hi: FloatArray, out: FloatArray) -> None:
    """``out = clip(value, lo, hi)`` without allocating (``value`` may be ``out``); two ufuncs
    cost half of what ``np.clip``'s wrapper does."""
    np.minimum(value, hi, out=out)
    np.maximum(out, lo, out=out)


class _Filter:
    """(19) at j = l − N_q into u (rad), clipped to ±u_max, when α[l] is updated: the window
    α[l − 2N_q … l] is a slice of the table (the windows that wrap are the seam's)."""

    def __init__(self, cfg: IlcConfig, alpha: FloatArray, u: FloatArray) -> None:
        self._alpha, self._u, self._taps, self._n_q = alpha, u, cfg.taps, cfg.n_q
        self.first = 2 * cfg.n_q if cfg.closed else cfg.n_q  #: the first l filtered at once
        self._hi = cfg.u_max_array()
        self._lo = -self._hi
        self._bounded = bool(np.isfinite(self._hi).any())

    def at(self, li: int) -> None:
        """u[li − N_q] from α; li ≥ :attr:`first`."""
        nq = self._n_q
        out = self._u[li - nq]
        if li >= 2 * nq:
            np.dot(self._taps, self._alpha[li - 2 * nq: li + 1], out=out)
        else:  # open path, window cut at index 0: renormalised over the taps that exist
            taps = self._taps[2 * nq - li:]
            np.dot(taps, self._alpha[: li + 1], out=out)
            out /= taps.sum()
        if self._bounded:
            _clip_into(out, self._lo, self._hi, out)


class _PdTerms:
    """K_p,ilc e_q + K_d,ilc ė_q (rad) of this sample and of the last valid one, for (10).

    Buffers made once: a sample is copied into one ``(2 n_joints,)`` vector, checked and turned
    into its term by two BLAS calls; the two terms are the rows of one ``(2, n_joints)`` array, so
    that the term interpolated between them is one more.
    """

    def __init__(self, kp: FloatArray, kd: FloatArray) -> None:
        nj = kp.size
        self._gains = np.hstack([np.diag(kp), np.diag(kd)])  # (n, 2n): K_p e + K_d ė
        self._sample = np.zeros(2 * nj)
        self._e, self._ed = self._sample[:nj], self._sample[nj:]
        self._terms = np.zeros((2, nj))
        self._weights = np.zeros(2)
        self._now = 1  # row of this sample's term; the other is the last valid sample's
        self.now = self._terms[1]  #: this sample's term, ``(n_joints,)`` rad

    def take(self, e_q: ArrayLike, ed_q: ArrayLike) -> bool:
        """This sample's term into :attr:`now`; False (and no term) if e_q or ė_q is not finite."""
        self._e[:] = e_q
        self._ed[:] = ed_q
        values = self._sample.tolist()  # Python floats: no NumPy warning for inf or NaN
        if not math.isfinite(sum(values)) and not all(map(math.isfinite, values)):
            return False  # (a finite sum is the common case; an overflowed one is rechecked)
        np.dot(self._gains, self._sample, out=self.now)
        return True

    def keep(self) -> None:
        """This sample's term becomes the last valid one (no copy: the rows swap roles)."""
        self._now ^= 1
        self.now = self._terms[self._now]

    def between(self, w: float, out: FloatArray) -> None:
        """The term interpolated at w (0: the last valid sample's, 1: this one's) into ``out``."""
        self._weights[self._now] = w
        self._weights[self._now ^ 1] = 1.0 - w
        np.dot(self._weights, self._terms, out=out)


class PathIlc:
    """Online path ILC, Algorithm 1 — mutable state for one :class:`IlcConfig`.

    :meth:`step` allocates nothing but the copy it returns and the short list of the intervals a
    cycle enters: the PD terms, the rows it writes and the output live in buffers made here.

    Attributes:
        learning: update α and u (line 2–6 of Algorithm 1); off = pure feedforward.
        output: return the table (off = return 0, rate-limited).
        trial: number of trials begun (λ wraps or :meth:`begin_trial`).
    """

    def __init__(self, config: IlcConfig) -> None:
        self.config = config
        n, nj = config.n_intervals, config.n_joints
        self._n, self._closed = n, config.closed
        self._alpha = np.zeros((n, nj))
        self._u = np.zeros((n, nj))
        self._visited = np.zeros(n, dtype=bool)
        self._seam = _SeamSums(config, self._u)
        self._filter = _Filter(config, self._alpha, self._u)
        self._pd = _PdTerms(config.kp_array(), config.kd_array())
        self._limit = _RateLimit(config.du_max_array())
        self._lead_s = config.t_d
        self._old = np.zeros(nj)  # α[l] before its update, for the seam's sums
        self.learning = True
        self.output = True
        self.trial = 0
        self._dirty = False
        self._l_prev: int | None = None
        self._lam_prev = 0.0
        self._valid_prev = False
        self.updates = 0  #: intervals updated (learned or held for invalid) since construction

    @property
    def alpha(self) -> FloatArray:
        """α table, ``(N, n_joints)`` rad (the live array: do not write, use :meth:`set_tables`)."""
        return self._alpha

    @property
    def u(self) -> FloatArray:
        """u table (filtered correction), ``(N, n_joints)`` rad (live array, read only)."""
        return self._u

    @property
    def visited(self) -> NDArray[np.bool_]:
        """``(N,)`` mask of the intervals updated in the current trial."""
        return self._visited

    def set_tables(self, alpha: ArrayLike, u: ArrayLike) -> None:
        """Load α and u, each ``(N, n_joints)`` rad (e.g. from :func:`load_table`)."""
        shape = (self.config.n_intervals, self.config.n_joints)
        a, b = np.asarray(alpha, dtype=float), np.asarray(u, dtype=float)
        if a.shape != shape or b.shape != shape:
            raise ConfigError(f"ilc tables: expected shape {shape}, got {a.shape} and {b.shape}")
        self._alpha[:] = a
        self._u[:] = b
        self._seam.reset(self._alpha)

    def begin_trial(self) -> None:
        """Start a new trial: finish pending seam filters, clear the once-per-trial mask.

        The next :meth:`step` is the trial's first sample: it updates its own interval only,
        with its own error (no interpolation from the cycle before), as in :func:`batch_trial`.
        """
        self._new_trial()
        self._l_prev = None
        self._valid_prev = False

    def _new_trial(self) -> None:
        self._flush()
        self._visited[:] = False
        self.trial += 1

    def _flush(self) -> None:
        if self._dirty:
            self._seam.finish()
            self._dirty = False

    def _update(self, li: int, ok: bool, w: float) -> None:
        """Lines 3–5 of Algorithm 1 for interval li: α by (10) from this cycle's PD term (w < 1:
        interpolated from the last sample's), or α = u if the sample is invalid (``ok`` false);
        then (19) at li − N_q, or, for the seam's entries, the change into their sums."""
        if self._visited[li]:
            return
        self._visited[li] = True
        self.updates += 1
        row, u, seam = self._alpha[li], self._u, self._seam
        in_band = li >= seam.band_from or li < seam.band_to
        if in_band:
            self._old[:] = row
        if not ok:
            row[:] = u[li]
        elif w < 1.0 and self._valid_prev:
            self._pd.between(w, row)  # e and ė interpolated at the interval's centre
            row += u[li]  # (10)
        else:
            np.add(u[li], self._pd.now, out=row)  # (10)
        self._dirty = True
        if in_band:
            np.subtract(row, self._old, out=self._old)
            seam.add(li, self._old)
        if li >= self._filter.first:  # below, u[li − N_q] is the seam's
            self._filter.at(li)  # (19)
        if li == self._n - 1:
            self._flush()

    def step(self, lam_k: float, lam_dot: float, e_q: ArrayLike, ed_q: ArrayLike, valid: bool,
             t_s: float) -> FloatArray:
        """One control cycle of Algorithm 1; never raises for an expected condition.

        Args:
            lam_k: path parameter λ_k at this cycle, [0, 1].
            lam_dot: path speed λ̇ (trials/s).
            e_q: joint position error, ``(n_joints,)`` rad (from (12) and (17)).
            ed_q: its derivative, ``(n_joints,)`` rad/s.
            valid: the tracker estimate behind e_q is valid.
            t_s: cycle time T_s (s).

        Returns:
            The correction u[l_{k+1}], ``(n_joints,)`` rad (a copy), bounded in size and rate.
        """
        if not lam_dot > 0:  # also NaN
            return self._limit.out.copy()
        n, l_prev = self._n, self._l_prev
        ok = bool(valid) and self._pd.take(e_q, ed_q)
        l_k = math.floor(lam_k * n + 0.5)
        l_k = l_k % n if self._closed else min(max(l_k, 0), n - 1)
        wrapped = (self._closed and l_prev is not None and l_k < l_prev
                   and (l_k - l_prev) % n <= n // 2)
        if self.learning and l_k != l_prev:
            for li, w in _crossed(self.config, l_prev, self._lam_prev, l_k, lam_k):
                if wrapped and li == 0:  # λ passed 1 → 0 on a closed path: a new trial
                    self._new_trial()
                self._update(li, ok, w)
        elif wrapped:
            self._new_trial()
        self._l_prev, self._lam_prev = l_k, lam_k
        if ok:
            self._pd.keep()
        self._valid_prev = ok
        lead = math.floor((lam_k + lam_dot * (t_s + self._lead_s)) * n + 0.5)  # λ(t_{k+1} + t_d)
        lead = lead % n if self._closed else min(max(lead, 0), n - 1)
        return self._limit.toward(self._u[lead] if self.output else None, t_s)


class _RateLimit:
    """The output, moved toward its target by at most du_max·T_s per cycle (rad)."""

    def __init__(self, du_max: FloatArray) -> None:
        self._du_max = du_max
        self.out = np.zeros(du_max.size)  #: the last output, ``(n_joints,)`` rad
        self._change = np.zeros(du_max.size)
        self._zeros = np.zeros(du_max.size)
        self._t_s = math.nan  # T_s (s) for which _hi, _lo hold the bounds of a change
        self._hi = np.zeros(du_max.size)
        self._lo = np.zeros(du_max.size)

    def toward(self, target: FloatArray | None, t_s: float) -> FloatArray:
        """One cycle of T_s (s) toward ``target`` ``(n_joints,)`` rad (None: 0); a copy."""
        if t_s != self._t_s:
            self._t_s = t_s
            np.multiply(self._du_max, max(t_s, 0.0), out=self._hi)
            np.negative(self._hi, out=self._lo)
        out, change = self.out, self._change
        np.subtract(self._zeros if target is None else target, out, out=change)
        _clip_into(change, self._lo, self._hi, change)
        out += change
        return out.copy()


def batch_trial(config: IlcConfig, alpha_prev: ArrayLike, u_prev: ArrayLike, lam: ArrayLike,
                e_q: ArrayLike, ed_q: ArrayLike, valid: ArrayLike,
                ) -> tuple[FloatArray, FloatArray]:
    """Reference: the same law on a whole recorded trial, the whole table filtered at its end.

    Args:
        config: the ILC configuration.
        alpha_prev, u_prev: tables before the trial, ``(N, n_joints)`` rad.
        lam: λ per cycle, ``(K,)``; one trial (no wrap), λ̇ > 0 at every sample; the first
            sample starts the trial (online: the first step after :meth:`PathIlc.begin_trial`).
        e_q, ed_q: errors per cycle, ``(K, n_joints)`` rad and rad/s.
        valid: tracker validity per cycle, ``(K,)`` bool.

    Returns:
        ``(alpha, u)``, each ``(N, n_joints)`` rad; equal to :class:`PathIlc` run cycle by cycle
        over the same samples (same assignment of samples to intervals, same (10) and (19)).
    """
    cfg = config
    lam_a = np.asarray(lam, dtype=float)
    e_a, ed_a = np.asarray(e_q, dtype=float), np.asarray(ed_q, dtype=float)
    ok = np.asarray(valid, dtype=bool) & np.isfinite(e_a).all(1) & np.isfinite(ed_a).all(1)
    u_old = np.asarray(u_prev, dtype=float)
    alpha = np.array(alpha_prev, dtype=float)
    # assignment: interval -> (cycle k, weight), first visit only
    rows: list[int] = []
    ks: list[int] = []
    ws: list[float] = []
    seen = np.zeros(cfg.n_intervals, dtype=bool)
    l_prev: int | None = None
    for k in range(lam_a.size):
        l_k = cfg.index(float(lam_a[k]))
        for li, w in _crossed(cfg, l_prev, float(lam_a[k - 1]) if k else 0.0, l_k,
                              float(lam_a[k])):
            if not seen[li]:
                seen[li] = True
                rows.append(li)
                ks.append(k)
                ws.append(w)
        l_prev = l_k
    r, kk, w_a = np.array(rows, dtype=int), np.array(ks, dtype=int), np.array(ws)
    prev_ok = np.where(kk > 0, ok[np.maximum(kk - 1, 0)], False)
    interp = prev_ok & (w_a < 1.0)
    w_eff = np.where(interp, w_a, 1.0)[:, None]
    kprev = np.maximum(kk - 1, 0)
    e_s = e_a[kprev] + w_eff * (e_a[kk] - e_a[kprev])
    ed_s = ed_a[kprev] + w_eff * (ed_a[kk] - ed_a[kprev])
    learn = ok[kk][:, None]
    alpha[r] = np.where(learn, u_old[r] + cfg.kp_array() * e_s + cfg.kd_array() * ed_s, u_old[r])
    return alpha, filter_table(cfg, alpha)


def filter_table(config: IlcConfig, alpha: ArrayLike) -> FloatArray:
    """(19) on the whole table: ``(N, n_joints)`` in and out, rad, clipped to ±u_max."""
    cfg = config
    a = np.asarray(alpha, dtype=float)
    nq, taps = cfg.n_q, cfg.taps
    if cfg.closed:
        ext = np.concatenate([a[-nq:], a, a[:nq]]) if nq else a
        w = np.ones(a.shape[0])
    else:
        pad = np.zeros((nq, a.shape[1]))
        ext = np.concatenate([pad, a, pad])
        w = np.convolve(np.concatenate([np.zeros(nq), np.ones(a.shape[0]), np.zeros(nq)]),
                        taps, mode="valid")
    out = np.stack([np.convolve(ext[:, i], taps, mode="valid") for i in range(a.shape[1])], 1)
    out /= w[:, None]
    u_max = cfg.u_max_array()
    return np.clip(out, -u_max, u_max)
