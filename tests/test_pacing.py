"""The paced clock's cycle timing: work and wake-up lateness per cycle (drivers/canopen/pacing.py),
on a scripted monotonic clock (no wall time is judged)."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.canopen import pacing
from drivers.canopen.pacing import BIN_NS, CycleTiming, PacedClock

MS = 1_000_000


class ScriptedTime:
    """``time.monotonic_ns`` and ``time.sleep`` of a clock the test moves: a sleep returns
    ``oversleep_ns`` after it was due."""

    def __init__(self) -> None:
        self.now = 10 * MS
        self.oversleep_ns = 0

    def monotonic_ns(self) -> int:
        self.now += 100  # every read costs 0.1 µs
        return self.now

    def sleep(self, s: float) -> None:
        self.now += round(s * 1e9) + self.oversleep_ns


@pytest.fixture
def scripted(monkeypatch: pytest.MonkeyPatch) -> ScriptedTime:
    t = ScriptedTime()
    monkeypatch.setattr(pacing.time, "monotonic_ns", t.monotonic_ns)
    monkeypatch.setattr(pacing.time, "sleep", t.sleep)
    return t


def test_quantiles_are_those_of_the_samples_to_a_bin() -> None:
    rng = np.random.default_rng(3)
    work = rng.gamma(4.0, 50_000.0, 20_000).astype(int)  # ns, ~200 µs
    late = rng.exponential(30_000.0, 20_000).astype(int)
    timing = CycleTiming()
    for w, lt in zip(work.tolist(), late.tolist(), strict=True):
        timing.add(w, lt)
    s = timing.summary()
    assert s["cycles"] == 20_000
    for name, values in (("work", work), ("late", late)):
        for label, q in (("median", 50), ("p99", 99), ("p999", 99.9)):
            exact = float(np.percentile(values, q)) / 1e3
            assert exact - 1e-9 <= s[f"{name}_{label}_us"] <= exact + BIN_NS / 1e3 + 1e-9
        assert s[f"{name}_max_us"] == values.max() / 1e3


def test_an_empty_histogram_has_no_quantile_and_huge_values_land_in_the_last_bin() -> None:
    timing = CycleTiming()
    assert np.isnan(timing.summary()["work_median_us"])
    timing.add(10**12, -5)  # a 1000 s cycle; a wake-up "before" its deadline counts as 0
    assert timing.work[-1] == 1 and timing.late[0] == 1
    assert timing.summary()["work_max_us"] == 1e9


def test_each_wait_records_the_work_since_the_wake_up_and_how_late_it_was(
        scripted: ScriptedTime) -> None:
    clock = PacedClock(MS)
    # the OS wakes the sleeper 190 µs after it asked: 40 µs after the deadline (it sleeps to
    # 150 µs before it, then spins)
    scripted.oversleep_ns = 190_000
    for work in (300_000, 250_000):
        scripted.now += work
        clock.wait_next()
    assert clock.timing.cycles == 2 and clock.overruns == 0
    # the first cycle's work counts from the clock's start; the second's from its wake-up
    assert np.flatnonzero(clock.timing.work).tolist() == [250, 300]  # µs bins
    assert clock.timing.max_work_ns < 301_000
    assert clock.timing.late[0] == 1  # the first cycle was not woken: not late
    assert clock.timing.max_late_ns == pytest.approx(40_000, abs=1_000)


def test_an_overrun_skips_the_lost_cycles_and_the_next_starts_late_by_what_is_left(
        scripted: ScriptedTime) -> None:
    clock = PacedClock(MS)
    scripted.now += 2_600_000  # a cycle of 2.6 ms: deadlines 1 and 2 ms are gone
    clock.wait_next()
    assert clock.overruns == 1 and clock.cycle == 2
    scripted.now += 100_000
    clock.wait_next()
    assert clock.cycle == 3
    # the second cycle began 0.6 ms after the deadline of 2 ms it stands for
    assert clock.timing.max_late_ns == pytest.approx(600_000, abs=1_000)
    assert clock.timing.max_work_ns == pytest.approx(2_600_000, abs=1_000)


def test_the_wait_for_the_cabinet_is_kept_apart_from_the_work(scripted: ScriptedTime) -> None:
    clock = PacedClock(MS)
    scripted.now += 100_000  # computing
    clock.waited(500_000)  # then blocked on the TPDOs (the master says so)
    scripted.now += 500_000
    scripted.now += 50_000
    clock.wait_next()
    s = clock.timing.summary()
    assert clock.timing.max_wait_ns == 500_000
    assert clock.timing.max_work_ns == pytest.approx(150_000, abs=1_000)
    assert s["wait_max_us"] == 500.0 and s["work_max_us"] == pytest.approx(150, abs=1)
    scripted.now += 80_000
    clock.wait_next()  # the next cycle waited for nothing: its wait starts again at 0
    assert np.flatnonzero(clock.timing.wait).tolist() == [0, 500]
