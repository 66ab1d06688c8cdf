"""A plain NumPy transcription of Algorithm 1 of the paper: the baseline of tools/bench_ilc.py.

Written from the paper (Algorithm 1, the PD law (10), the Gaussian (15), (16), (18) and the
normalised window (19)) and from the points the paper leaves open as docs/ilc-*.md decides them
(every interval crossed is updated with the error interpolated at its centre, once per trial, the
lead as a time, an invalid sample learns nothing, the filters across the seam run when index
N − 1 is updated, |u| and the output's rate bounded, closed paths wrap). It reads only the
parameters of an :class:`~hil.ilc.IlcConfig` and shares no code with ``hil/ilc.py``: its tables
equal ``PathIlc``'s on the same samples (``tests/test_ilc.py`` and ``tools/bench_ilc.py`` check
it), so the benchmark compares two implementations of one law.

It is kept straightforward on purpose: every line of Algorithm 1 is one or two NumPy expressions,
nothing is preallocated, and the seam's filters run one after the other in one cycle.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:  # its parameters only: nothing of hil.ilc runs here
    from hil.ilc import IlcConfig


def gaussian_taps(n_q: int, f_hz: float, lam_dot_nominal: float, n_intervals: int,
                  ) -> NDArray[np.float64]:
    """q_G[m] of (18) for m = −N_q … N_q, divided by their sum as in (19), ``(2N_q + 1,)``.

    σ of (16) is a time (s); the filter runs over path indices, which pass at λ̇_nominal·N per
    second, so σ is σ_time · λ̇_nominal · N indices (docs/ilc-sigma-in-path-indices.md).
    """
    sigma_s = math.sqrt(math.log(2.0)) / (2.0 * math.pi * f_hz)  # (16), s
    sigma = sigma_s * lam_dot_nominal * n_intervals  # path indices
    m = np.arange(-n_q, n_q + 1)
    q = np.exp(-(m * m) / (2.0 * sigma * sigma)) / (sigma * math.sqrt(2.0 * math.pi))  # (18)
    return q / q.sum()


class BaselineIlc:
    """Algorithm 1 cycle by cycle; ``alpha`` and ``u`` are ``(N, n_joints)`` rad.

    Same call as :meth:`hil.ilc.PathIlc.step`; ``begin_trial`` starts a trial by hand.
    """

    def __init__(self, config: IlcConfig) -> None:
        self.n = config.n_intervals
        self.n_q = config.n_q
        self.closed = config.closed
        self.kp = np.array(config.kp, dtype=float)
        self.kd = np.array(config.kd, dtype=float)
        self.t_d = config.t_d
        self.u_max = np.array(config.u_max, dtype=float)
        self.du_max = np.array(config.du_max, dtype=float)
        self.q = gaussian_taps(config.n_q, config.f_hz, config.lam_dot_nominal, self.n)
        self.alpha = np.zeros((self.n, config.n_joints))
        self.u = np.zeros((self.n, config.n_joints))
        self.done = np.zeros(self.n, dtype=bool)  # intervals updated in this trial
        self.pending = False  # the seam's filters are still to run
        self.l_last: int | None = None  # l_{k−1}; None: the next sample starts a trial
        self.lam_last = 0.0
        self.e_last = np.zeros(config.n_joints)
        self.ed_last = np.zeros(config.n_joints)
        self.valid_last = False
        self.out = np.zeros(config.n_joints)
        self.learning = True  # update α and u (off: feedforward only)
        self.output = True  # return the table (off: 0, rate-limited)

    def interval(self, lam: float) -> int:
        """round(λ/δ), wrapped (closed path) or clipped to [0, N − 1]."""
        l_ = math.floor(lam * self.n + 0.5)
        return l_ % self.n if self.closed else min(max(l_, 0), self.n - 1)

    def in_seam(self, j: int) -> bool:
        """u[j] is filtered at the end of the trial: its window reaches across index 0."""
        return j >= self.n - self.n_q or (self.closed and j < self.n_q)

    def filtered(self, j: int) -> NDArray[np.float64]:
        """(19) at j: Σ q[m] α[j − m] / Σ q[m] over the window (cut at the ends of an open path)."""
        lo, hi = j - self.n_q, j + self.n_q + 1
        if lo >= 0 and hi <= self.n:  # the window lies inside the table
            value = self.q @ self.alpha[lo:hi]
        elif self.closed:
            value = self.q @ self.alpha[np.arange(lo, hi) % self.n]
        else:
            rows = np.arange(lo, hi)
            inside = (rows >= 0) & (rows < self.n)
            value = self.q[inside] @ self.alpha[rows[inside]] / self.q[inside].sum()
        return np.clip(value, -self.u_max, self.u_max)

    def run_seam(self) -> None:
        """The filters whose window reaches across index 0, all at once."""
        seam = [*range(self.n - self.n_q, self.n), *(range(self.n_q) if self.closed else [])]
        for j in seam:
            self.u[j] = self.filtered(j)
        self.pending = False

    def new_trial(self) -> None:
        """λ passed 1 → 0, or a trial begun by hand: the seam's filters of the last trial, then
        every interval learns again."""
        if self.pending:
            self.run_seam()
        self.done[:] = False

    def begin_trial(self) -> None:
        """A new trial by hand: its first sample updates its own interval only."""
        self.new_trial()
        self.l_last = None
        self.valid_last = False

    def learn(self, l_: int, e: NDArray[np.float64] | None, ed: NDArray[np.float64] | None,
              ) -> None:
        """Lines 3–5 of Algorithm 1 for interval l_ (e None: an invalid sample, α = u)."""
        if self.done[l_]:
            return
        self.done[l_] = True
        if e is None or ed is None:
            self.alpha[l_] = self.u[l_]
        else:
            self.alpha[l_] = self.u[l_] + self.kp * e + self.kd * ed  # (10)
        self.pending = True
        j = l_ - self.n_q
        if self.closed:
            j = j % self.n
        if j >= 0 and not self.in_seam(j):
            self.u[j] = self.filtered(j)  # (19)
        if l_ == self.n - 1:
            self.run_seam()

    def step(self, lam: float, lam_dot: float, e_q: ArrayLike, ed_q: ArrayLike, valid: bool,
             t_s: float) -> NDArray[np.float64]:
        """One cycle: λ_k, λ̇ (trials/s), e_q ``(n,)`` rad, ė_q ``(n,)`` rad/s, T_s (s) →
        u[l_{k+1}] ``(n,)`` rad, rate-limited."""
        if not lam_dot > 0:  # standstill: nothing learned, the same output
            return self.out.copy()
        e = np.array(e_q, dtype=float)
        ed = np.array(ed_q, dtype=float)
        ok = valid and bool(np.isfinite(e).all() and np.isfinite(ed).all())
        l_k = self.interval(lam)  # line 1
        # line 2: the intervals entered since the last cycle, each with the weight of its centre
        # between the last sample (0) and this one (1)
        entered: list[tuple[int, float]] = []
        wrapped = False  # λ passed 1 → 0 on a closed path: a new trial at interval 0
        if self.l_last is None:
            entered = [(l_k, 1.0)]
        elif l_k != self.l_last:
            ahead = (l_k - self.l_last) % self.n if self.closed else l_k - self.l_last
            if 0 < ahead <= self.n // 2:
                x_last, x_now = self.lam_last * self.n, lam * self.n  # in intervals
                if self.closed:  # unwrap: the last sample near l_last, this one ahead of it
                    x_last -= self.n * round((x_last - self.l_last) / self.n)
                    x_now = x_last + (x_now - x_last) % self.n
                    wrapped = l_k < self.l_last
                for centre in range(self.l_last + 1, self.l_last + ahead + 1):
                    w = 1.0 if x_now <= x_last else (centre - x_last) / (x_now - x_last)
                    entered.append((centre % self.n, min(max(w, 0.0), 1.0)))
            else:  # backwards, or a jump of more than half the path: this interval only
                entered = [(l_k, 1.0)]
        if wrapped and not self.learning:
            self.new_trial()
        for l_, w in entered if self.learning else []:
            if wrapped and l_ == 0:
                self.new_trial()
            if not ok:
                self.learn(l_, None, None)
            elif self.valid_last and w < 1.0:
                self.learn(l_, self.e_last + w * (e - self.e_last),
                           self.ed_last + w * (ed - self.ed_last))
            else:
                self.learn(l_, e, ed)
        self.l_last, self.lam_last = l_k, lam
        if ok:
            self.e_last, self.ed_last = e, ed
        self.valid_last = ok
        # lines 7–8: the output λ(t_{k+1} + t_d) ahead, bounded in rate
        l_next = self.interval(lam + lam_dot * (t_s + self.t_d))
        target = self.u[l_next] if self.output else np.zeros_like(self.out)
        limit = self.du_max * max(t_s, 0.0)
        self.out = self.out + np.clip(target - self.out, -limit, limit)
        return self.out.copy()
