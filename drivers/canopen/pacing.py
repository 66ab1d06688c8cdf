"""Cycle clocks of the master: virtual (lock-step) or paced on the wall clock.

Both give the master's time in integer nanoseconds. The paced clock waits for absolute deadlines
``t0 + k * period`` (no drift accumulates) and counts overruns: a cycle whose work ended after its
deadline. It also keeps the distribution of every cycle's work (from its wake-up to the next
wait) and of its wake-up lateness (:class:`CycleTiming`). Lock-step time is ``k * period`` and
never waits.
"""

from __future__ import annotations

import time

import numpy as np

#: The histograms' bin (ns) and range: 1 µs bins to 50 ms, the rest in the last bin.
BIN_NS, BINS = 1_000, 50_000


class CycleTiming:
    """Histograms of the cycles' work, bus wait and wake-up lateness, 1 µs bins (no allocation
    per cycle). Work: from a cycle's wake-up to its next wait, less the time it waited for the
    cabinet's frames (what the controller itself spent). Bus wait: the time it waited for
    them (the drives' answer to SYNC, the link). Late: from a deadline to the wake-up after it
    (the OS's share)."""

    def __init__(self) -> None:
        self.work = np.zeros(BINS, dtype=np.int64)
        self.wait = np.zeros(BINS, dtype=np.int64)
        self.late = np.zeros(BINS, dtype=np.int64)
        self.cycles = 0
        self.max_work_ns = 0
        self.max_wait_ns = 0
        self.max_late_ns = 0

    def add(self, work_ns: int, late_ns: int, wait_ns: int = 0) -> None:
        """One cycle's work and bus wait, and the lateness of the wake-up before it (ns)."""
        self.work[min(max(work_ns, 0) // BIN_NS, BINS - 1)] += 1
        self.wait[min(wait_ns // BIN_NS, BINS - 1)] += 1
        self.late[min(max(late_ns, 0) // BIN_NS, BINS - 1)] += 1
        self.cycles += 1
        if work_ns > self.max_work_ns:
            self.max_work_ns = work_ns
        if wait_ns > self.max_wait_ns:
            self.max_wait_ns = wait_ns
        if late_ns > self.max_late_ns:
            self.max_late_ns = late_ns

    @staticmethod
    def quantile_us(histogram: np.ndarray, q: float) -> float:
        """The ``q`` quantile (0..1) of a histogram, as the upper edge of its bin (µs); NaN
        when it is empty."""
        total = int(histogram.sum())
        if total == 0:
            return float("nan")
        k = int(np.searchsorted(np.cumsum(histogram), q * total, side="left"))
        return (k + 1) * BIN_NS / 1e3

    def summary(self) -> dict[str, float]:
        """Median, p99, p99.9 and max of the work, the bus wait and the lateness (µs), and the
        cycles."""
        out: dict[str, float] = {"cycles": float(self.cycles)}
        for name, histogram, largest in (("work", self.work, self.max_work_ns),
                                         ("wait", self.wait, self.max_wait_ns),
                                         ("late", self.late, self.max_late_ns)):
            for label, q in (("median", 0.5), ("p99", 0.99), ("p999", 0.999)):
                out[f"{name}_{label}_us"] = self.quantile_us(histogram, q)
            out[f"{name}_max_us"] = largest / 1e3
        return out


class LockstepClock:
    """Virtual time: advanced by one period per cycle."""

    realtime = False

    def __init__(self, period_ns: int) -> None:
        self.period_ns = period_ns
        self.cycle = 0
        self.overruns = 0

    def now_ns(self) -> int:
        return self.cycle * self.period_ns

    def wait_next(self) -> None:
        self.cycle += 1

    def waited(self, ns: int) -> None:
        """Time spent waiting for the cabinet's frames (not timed in lock-step)."""


class PacedClock:
    """Wall time (monotonic), with absolute deadlines one period apart."""

    realtime = True

    def __init__(self, period_ns: int) -> None:
        self.period_ns = period_ns
        self.cycle = 0
        self.overruns = 0
        self._t0 = time.monotonic_ns()
        self.timing = CycleTiming()
        self._woke = self._t0  # when the cycle under way began
        self._late = 0  # how late that wake-up was (ns)
        self._waited = 0  # how long it has waited for the cabinet's frames so far (ns)

    def now_ns(self) -> int:
        return time.monotonic_ns() - self._t0

    def waited(self, ns: int) -> None:
        """The cycle under way waited ``ns`` for the cabinet's frames (its TPDOs)."""
        self._waited += ns

    def wait_next(self) -> None:
        """Sleep until the next cycle's deadline; a deadline already passed is an overrun."""
        self.cycle += 1
        deadline = self._t0 + self.cycle * self.period_ns
        now = time.monotonic_ns()
        self.timing.add(now - self._woke - self._waited, self._late, self._waited)
        self._waited = 0
        if now > deadline:
            self.overruns += 1
            missed = (now - deadline) // self.period_ns
            self.cycle += missed  # skip the cycles that are gone; keep the phase
            # the next cycle starts at once: late by what is left of the one it stands for
            self._woke, self._late = now, now - (self._t0 + self.cycle * self.period_ns)
            return
        remaining = deadline - now
        if remaining > 200_000:
            time.sleep((remaining - 150_000) / 1e9)
        while (woke := time.monotonic_ns()) < deadline:
            pass
        self._woke, self._late = woke, woke - deadline
