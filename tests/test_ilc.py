"""Online path ILC (hil/ilc.py): Algorithm 1, the points the paper leaves open, batch equality."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from drivers.errors import ConfigError
from hil.ilc import IlcConfig, PathIlc, batch_trial, filter_table
from hil.ilc_table import load_table, save_table
from tools.ilc_baseline import BaselineIlc

TS = 1e-3


def lam_samples(lam_dot: float, start: float = 0.0, stop: float = 1.0 - 1e-4) -> np.ndarray:
    """λ at 1 ms cycles from ``start``, ending at ``stop`` (default: one whole trial reaching
    index N − 1 with N = 10 000 but never rounding to N)."""
    k = np.arange(int((stop - start) / (lam_dot * TS)) + 1)
    lam = start + lam_dot * TS * k
    lam = lam[lam < stop]
    return np.append(lam, stop)


def run(ilc: PathIlc, lam: np.ndarray, e: np.ndarray, ed: np.ndarray, valid: np.ndarray,
        lam_dot: float) -> np.ndarray:
    out = np.empty((lam.size, ilc.config.n_joints))
    for k in range(lam.size):
        out[k] = ilc.step(float(lam[k]), lam_dot, e[k], ed[k], bool(valid[k]), TS)
    return out


def smooth_error(lam: np.ndarray, n: int) -> np.ndarray:
    j = np.arange(n)
    return 1e-3 * np.sin(2 * np.pi * (lam[:, None] * (1 + j) + 0.3 * j))


# -- configuration -------------------------------------------------------------------------------

@pytest.mark.parametrize(("kwargs", "key"), [
    ({"n_intervals": 10}, "n_intervals"), ({"n_q": -1}, "n_q"), ({"f_hz": 0.0}, "f_hz"),
    ({"kp": [1.0, 1.0]}, "kp"), ({"kd": -0.1}, "kd"), ({"u_max": 0.0}, "u_max"),
    ({"du_max": float("nan")}, "du_max"), ({"t_d": -1.0}, "t_d"),
    ({"lam_dot_nominal": -0.1}, "lam_dot_nominal"), ({"n_joints": 0}, "n_joints"),
])
def test_config_refuses_bad_values_naming_the_key(kwargs: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=f"ilc.{key}"):
        IlcConfig(**kwargs)


def test_defaults_are_table_one_and_sigma_in_indices() -> None:
    cfg = IlcConfig()
    assert (cfg.n_intervals, cfg.n_q, cfg.f_hz) == (10_000, 45, 5.0)
    assert cfg.kp == (1.0,) * 6 and cfg.kd == (0.01,) * 6
    assert cfg.sigma_index == pytest.approx(
        math.sqrt(math.log(2)) / (2 * math.pi * 5.0) * 0.1 * 10_000)
    assert cfg.taps.shape == (91,) and cfg.taps.sum() == pytest.approx(1.0, abs=1e-15)
    assert np.argmax(cfg.taps) == 45 and np.allclose(cfg.taps, cfg.taps[::-1])


def amplitude_at_f(cfg: IlcConfig) -> float:
    """Filter a 5 Hz sine laid on the path at λ̇_nominal (time domain) and return its gain."""
    t = np.arange(cfg.n_intervals) / (cfg.lam_dot_nominal * cfg.n_intervals)  # s per index
    alpha = np.sin(2 * np.pi * cfg.f_hz * t)[:, None]
    return float(np.abs(filter_table(cfg, alpha)).max())


def test_gaussian_is_minus_3_db_at_f_untruncated_and_paper_window_reported() -> None:
    wide = IlcConfig(n_joints=1, n_q=200, u_max=math.inf)
    assert 20 * math.log10(amplitude_at_f(wide)) == pytest.approx(-3.0103, abs=0.01)
    paper = IlcConfig(n_joints=1, u_max=math.inf)  # N_q = 45 = 1.7 σ: the window lifts the gain
    assert 20 * math.log10(amplitude_at_f(paper)) == pytest.approx(paper.gain_at_f_db(), abs=0.01)
    assert paper.gain_at_f_db() == pytest.approx(-2.04, abs=0.02)


# -- points 1 and 8: index, (10) once per interval and trial, (19) at l − N_q ------------------

def test_first_value_in_an_interval_is_kept_and_filter_runs_at_l_minus_nq() -> None:
    cfg = IlcConfig(n_intervals=1000, n_joints=2, n_q=5, closed=False, kd=0.5)
    ilc = PathIlc(cfg)
    ilc.step(0.1004, 0.1, [1e-3, 2e-3], [1e-2, 0.0], True, TS)  # l = round(100.4) = 100
    assert ilc.visited[100] and ilc.visited.sum() == 1
    np.testing.assert_allclose(ilc.alpha[100], [1e-3 + 0.5e-2, 2e-3])
    ilc.step(0.1004, 0.1, [9.0, 9.0], [9.0, 9.0], True, TS)  # same interval: not updated again
    np.testing.assert_allclose(ilc.alpha[100], [1e-3 + 0.5e-2, 2e-3])
    expected = cfg.taps[0] * ilc.alpha[100]  # u[95] sees α[100] at tap m = −5 only
    np.testing.assert_allclose(ilc.u[95], expected, rtol=1e-14)
    assert np.all(ilc.u[96:] == 0)
    ilc.begin_trial()
    assert not ilc.visited.any() and ilc.trial == 1
    ilc.step(0.0, 0.1, [4e-3, 0.0], [0.0, 0.0], True, TS)  # new trial: the jump back updates
    np.testing.assert_allclose(ilc.alpha[0], [4e-3, 0.0])


# -- point 3: several intervals per cycle --------------------------------------------------------

def test_no_interval_skipped_at_0_12_and_interpolated() -> None:
    cfg = IlcConfig(closed=False, n_joints=1, u_max=math.inf)
    lam = lam_samples(0.12)
    naive = np.unique(np.floor(lam * cfg.n_intervals + 0.5)).size / cfg.n_intervals
    assert naive == pytest.approx(1 / 1.2, abs=0.01)  # updating l_k only: 17 % skipped
    e = lam[:, None] * 1e-3  # linear in λ: interpolation is exact at every interval centre
    ilc = PathIlc(cfg)
    run(ilc, lam, e, np.zeros_like(e), np.ones(lam.size, bool), 0.12)
    assert ilc.visited[: cfg.index(lam[-1]) + 1].all()
    l_end = cfg.index(lam[-1])
    centres = np.arange(l_end + 1) / cfg.n_intervals
    # interpolation at the interval centre, clipped to the cycle (no extrapolation): within half
    # an interval of the centre, and exact wherever the centre lies inside the cycle
    dev = np.abs(ilc.alpha[1: l_end + 1, 0] - 1e-3 * centres[1:])
    assert dev.max() <= 1e-3 * 0.5 / cfg.n_intervals + 1e-15
    assert np.mean(dev < 1e-15) > 0.5


# -- point 2: the lead is a time ------------------------------------------------------------------

def test_output_index_is_lambda_at_t_plus_ts_plus_td() -> None:
    cfg = IlcConfig(n_joints=1, t_d=0.05, u_max=math.inf, du_max=math.inf)
    ilc = PathIlc(cfg)
    ilc.set_tables(np.zeros((10_000, 1)), np.arange(10_000.0)[:, None])
    ilc.learning = False
    out = ilc.step(0.5, 0.12, [0.0], [0.0], True, TS)
    assert out[0] == round((0.5 + 0.12 * (TS + 0.05)) * 10_000)  # 5061, not round(λ·N + t_d)


# -- point 4: standstill --------------------------------------------------------------------------

def test_lambda_dot_zero_repeats_last_output_without_updates() -> None:
    cfg = IlcConfig(n_joints=1, u_max=math.inf, du_max=math.inf)
    ilc = PathIlc(cfg)
    ilc.set_tables(np.zeros((10_000, 1)), np.arange(10_000.0)[:, None] * 1e-6)
    first = ilc.step(0.3, 0.1, [1e-3], [0.0], True, TS)
    alpha = ilc.alpha.copy()
    for lam in (0.3, 0.3002, 0.31):
        np.testing.assert_array_equal(ilc.step(lam, 0.0, [5.0], [5.0], True, TS), first)
    np.testing.assert_array_equal(ilc.alpha, alpha)
    assert ilc.updates == 1


# -- point 5: closed path wraps ------------------------------------------------------------------

def test_closed_path_wraps_filter_and_starts_a_trial() -> None:
    cfg = IlcConfig(n_joints=2, u_max=math.inf)
    lam = lam_samples(0.1)
    e = smooth_error(lam, 2)
    ilc = PathIlc(cfg)
    run(ilc, lam, e, np.zeros_like(e), np.ones(lam.size, bool), 0.1)
    assert ilc.visited.all() and ilc.trial == 0
    # u[0] and u[N−1] use α on both sides of the seam: the circular filter
    m = np.arange(-45, 46)
    for j in (0, 3, 9_999, 9_960):
        np.testing.assert_allclose(ilc.u[j], cfg.taps @ ilc.alpha[(j - m) % 10_000], atol=1e-15)
    ilc.step(0.99995, 0.1, e[-1], [0, 0], True, TS)  # rounds to N: index 0, a new trial
    assert ilc.trial == 1 and ilc.visited.sum() == 1 and ilc.visited[0]
    np.testing.assert_allclose(ilc.alpha[0], ilc.u[0] + e[-1], rtol=1e-12)


# -- point 6: invalid estimate --------------------------------------------------------------------

def test_invalid_estimate_learns_nothing_for_its_intervals() -> None:
    cfg = IlcConfig(n_joints=1, closed=False, u_max=math.inf)
    lam = lam_samples(0.1)
    ilc = PathIlc(cfg)
    u_prev = np.full((10_000, 1), 2e-4)
    ilc.set_tables(np.zeros((10_000, 1)), u_prev)
    valid = ~((lam > 0.4) & (lam < 0.6))
    e = np.full((lam.size, 1), 1e-3)
    e[~valid] = 1.0  # garbage while invalid
    run(ilc, lam, e, np.zeros_like(e), valid, 0.1)
    np.testing.assert_allclose(ilc.alpha[4_100:5_900, 0], 2e-4)
    np.testing.assert_allclose(ilc.alpha[1_000:3_900, 0], 12e-4)
    assert np.abs(ilc.u).max() < 2e-3


def test_non_finite_error_learns_nothing_even_if_flagged_valid() -> None:
    cfg = IlcConfig(n_intervals=1000, n_joints=2, n_q=5, closed=False, u_max=math.inf)
    ilc = PathIlc(cfg)
    ilc.set_tables(np.zeros((1000, 2)), np.full((1000, 2), 3e-4))
    ilc.step(0.1000, 0.1, [1e-3, 1e-3], [0.0, 0.0], True, TS)  # l = 100
    for lam, e, ed in ((0.1011, [math.nan, 0.0], [0.0, 0.0]),  # l = 101
                       (0.1021, [0.0, 0.0], [0.0, math.inf]),  # l = 102
                       (0.1031, [-math.inf, 0.0], [0.0, 0.0])):  # l = 103
        ilc.step(lam, 0.1, e, ed, True, TS)
    np.testing.assert_array_equal(ilc.alpha[101:104], 3e-4)
    assert np.isfinite(ilc.alpha).all() and np.isfinite(ilc.u).all()
    ilc.step(0.1045, 0.1, [2e-3, 0.0], [0.0, 0.0], True, TS)  # l = 104, after invalid: no blend
    np.testing.assert_allclose(ilc.alpha[104], [3e-4 + 2e-3, 3e-4], rtol=1e-14)


def test_partial_trial_learns_only_what_was_measured() -> None:
    cfg = IlcConfig(n_joints=1, closed=False, u_max=math.inf)
    lam = lam_samples(0.1, 0.2, 0.5)
    ilc = PathIlc(cfg)
    e = np.full((lam.size, 1), 1e-3)
    run(ilc, lam, e, np.zeros_like(e), np.ones(lam.size, bool), 0.1)
    assert ilc.visited[2_000:5_000].all() and not ilc.visited[:2_000].any()
    assert not ilc.visited[5_001:].any()
    assert np.all(ilc.alpha[:2_000] == 0) and np.all(ilc.alpha[5_001:] == 0)


# -- point 7: bounds ------------------------------------------------------------------------------

def test_u_and_its_rate_are_bounded() -> None:
    cfg = IlcConfig(n_joints=2, closed=False, u_max=[1e-3, 5e-3], du_max=0.1)
    lam = lam_samples(0.1)
    ilc = PathIlc(cfg)
    e = np.full((lam.size, 2), 3e-3)
    last = run(ilc, lam, e, np.zeros_like(e), np.ones(lam.size, bool), 0.1)[-1]
    assert np.abs(ilc.u[:, 0]).max() == pytest.approx(1e-3)
    assert np.abs(ilc.u[:, 1]).max() == pytest.approx(3e-3)
    ilc.begin_trial()
    out = run(ilc, lam, e * 0, e * 0, np.zeros(lam.size, bool), 0.1)  # learning nothing
    rate = np.abs(np.diff(np.vstack([last, out]), axis=0)) / TS
    assert rate.max() <= 0.1 + 1e-9 and rate.max() > 0.09  # the limiter was active
    assert np.abs(out).max(0) == pytest.approx([1e-3, 3e-3])


def test_switches_output_off_is_bumpless_and_learning_off_keeps_tables() -> None:
    cfg = IlcConfig(n_joints=1, du_max=0.05)
    ilc = PathIlc(cfg)
    ilc.set_tables(np.zeros((10_000, 1)), np.full((10_000, 1), 1e-3))
    ilc.learning = False
    outs = [ilc.step(0.1 + k * 1e-4, 0.1, [1.0], [1.0], True, TS)[0] for k in range(40)]
    assert outs[-1] == pytest.approx(1e-3) and outs[0] == pytest.approx(5e-5)
    ilc.output = False
    outs = [ilc.step(0.2 + k * 1e-4, 0.1, [1.0], [1.0], True, TS)[0] for k in range(40)]
    assert outs[0] == pytest.approx(9.5e-4) and outs[-1] == pytest.approx(0.0)
    assert np.all(ilc.alpha == 0) and np.all(ilc.u == 1e-3) and ilc.updates == 0


# -- online == batch ------------------------------------------------------------------------------

@pytest.mark.parametrize("closed", [True, False])
def test_online_equals_batch_on_the_same_recorded_trial(closed: bool) -> None:
    cfg = IlcConfig(closed=closed, n_joints=3, kd=[0.01, 0.02, 0.0], u_max=2e-3)
    rng = np.random.default_rng(7)
    ilc = PathIlc(cfg)
    tables = []
    for trial, lam_dot in enumerate((0.1, 0.12)):
        lam = lam_samples(lam_dot)
        lam = np.sort(lam + rng.uniform(0, 3e-5, lam.size))  # jittery speed
        lam = np.append(lam[lam < 1 - 1e-4], 1 - 1e-4)  # the trial ends in interval N − 1
        e = smooth_error(lam, 3) + rng.normal(0, 2e-5, (lam.size, 3))
        ed = rng.normal(0, 1e-3, (lam.size, 3))
        valid = rng.random(lam.size) > 0.03
        a0, u0 = ilc.alpha.copy(), ilc.u.copy()
        if trial:
            ilc.begin_trial()
        run(ilc, lam, e, ed, valid, lam_dot)
        a_b, u_b = batch_trial(cfg, a0, u0, lam, e, ed, valid)
        np.testing.assert_allclose(ilc.alpha, a_b, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ilc.u, u_b, rtol=0, atol=1e-12)
        tables.append(ilc.u.copy())
    assert np.abs(tables[1] - tables[0]).max() > 1e-5  # the second trial learned


def test_seam_entries_are_finished_in_the_cycle_that_updates_n_minus_1() -> None:
    """The entries across the seam keep last trial's values until index N − 1 is updated, then
    equal (19) of the whole table, trial after trial (their running sums do not drift), also
    after the tables are loaded mid-session."""
    cfg = IlcConfig(n_intervals=1_000, n_joints=2, u_max=1.5e-3)
    seam = cfg.seam()
    rng = np.random.default_rng(3)
    lam_dot = 1.0 / (cfg.n_intervals * TS)  # one interval a cycle: N − 1 and 0 in two cycles
    lam_u = (np.arange(5_500) + 0.3) / cfg.n_intervals  # λ unwrapped
    lam = lam_u % 1.0
    updates_last = np.floor(lam_u * cfg.n_intervals + 0.5) % cfg.n_intervals == 999
    e = smooth_error(lam, 2) + rng.normal(0, 1e-4, (lam.size, 2))
    ed = rng.normal(0, 1e-2, (lam.size, 2))
    ilc = PathIlc(cfg)
    finished = 0
    for k in range(lam.size):
        if k == lam.size // 2:  # a table loaded between two cycles
            ilc.set_tables(rng.normal(0, 1e-3, (1_000, 2)), ilc.u)
        before = ilc.u[seam].copy()
        ilc.step(float(lam[k]), lam_dot, e[k], ed[k], True, TS)
        if updates_last[k]:
            finished += 1
            np.testing.assert_allclose(ilc.u[seam], filter_table(cfg, ilc.alpha)[seam],
                                       rtol=0, atol=1e-16)
        else:
            np.testing.assert_array_equal(ilc.u[seam], before)
    assert finished == 5


def test_baseline_transcription_gives_the_same_tables_and_outputs() -> None:
    """tools/ilc_baseline.py (the benchmark's baseline, written from the paper) and PathIlc on
    one random recording: jittery speed, invalid and non-finite samples, a lead, bound u."""
    for closed in (True, False):
        cfg = IlcConfig(n_intervals=1_000, n_joints=3, n_q=12, closed=closed, kd=[0.01, 0.03, 0],
                        t_d=0.02, u_max=1e-3, du_max=0.2)
        rng = np.random.default_rng(11)
        lam = np.cumsum(rng.uniform(0.0, 2.4, 2_200)) / cfg.n_intervals  # 0–2.4 intervals a cycle
        lam = lam % 1.0 if closed else np.minimum(lam, 1.0)
        e = smooth_error(lam, 3) + rng.normal(0, 1e-4, (lam.size, 3))
        ed = rng.normal(0, 1e-2, (lam.size, 3))
        e[rng.random(lam.size) < 0.01, 1] = math.nan
        valid = rng.random(lam.size) > 0.05
        ilc, base = PathIlc(cfg), BaselineIlc(cfg)
        for k in range(lam.size):
            args = (float(lam[k]), 1.2, e[k], ed[k], bool(valid[k]), TS)
            np.testing.assert_allclose(ilc.step(*args), base.step(*args), rtol=0, atol=1e-15)
        assert ilc.updates > 2 * cfg.n_intervals if closed else ilc.visited.all()
        np.testing.assert_allclose(ilc.alpha, base.alpha, rtol=0, atol=1e-15)
        np.testing.assert_allclose(ilc.u, base.u, rtol=0, atol=1e-15)


# -- convergence on a toy repetitive plant ---------------------------------------------------------

def test_converges_on_a_static_unknown_error() -> None:
    """Position error e = d(λ) − u: u must cancel d within a few trials."""
    cfg = IlcConfig(n_intervals=2_000, n_joints=2)
    lam = lam_samples(0.2)
    d = np.column_stack([1e-3 * np.sin(2 * np.pi * lam), 5e-4 * np.cos(4 * np.pi * lam) + 2e-4])
    ilc = PathIlc(cfg)
    peaks = []
    out = np.zeros(2)
    for _ in range(4):
        err = np.empty_like(d)
        for k in range(lam.size):
            err[k] = d[k] - out
            out = ilc.step(float(lam[k]), 0.2, err[k], np.zeros(2), True, TS)
        peaks.append(np.abs(err).max())
        ilc.begin_trial()
    assert peaks[1] < 0.1 * peaks[0] and peaks[3] < 0.03 * peaks[0]


# -- tables on disk --------------------------------------------------------------------------------

def test_save_load_round_trip_and_refusals(tmp_path: Path) -> None:
    cfg = IlcConfig(n_intervals=500, n_joints=2, n_q=10)
    ilc = PathIlc(cfg)
    rng = np.random.default_rng(1)
    ilc.set_tables(rng.normal(size=(500, 2)), rng.normal(size=(500, 2)))
    target = tmp_path / "table.npz"
    save_table(target, ilc, {"path_hash": "abc", "speed": 0.12})
    assert [p.name for p in tmp_path.iterdir()] == ["table.npz"]  # no temporary left
    tables = load_table(target, {"n_intervals": 500, "n_joints": 2, "path_hash": "abc"})
    np.testing.assert_array_equal(tables.alpha, ilc.alpha)
    np.testing.assert_array_equal(tables.u, ilc.u)
    assert tables.metadata["speed"] == 0.12 and tables.metadata["kp"] == [1.0, 1.0]
    for key, value, word in (("n_intervals", 10_000, "N"), ("n_joints", 6, "joints"),
                             ("path_hash", "xyz", "path hash")):
        with pytest.raises(ConfigError, match=f"incompatible {word} .*'?{value}'?"):
            load_table(target, {key: value})
    with pytest.raises(ConfigError, match="unreadable"):
        load_table(tmp_path / "missing.npz", {})
    bad = tmp_path / "pickled.npz"
    np.savez(bad, alpha=np.zeros((500, 2)), u=np.zeros((500, 2)),
             metadata=np.array([{"x": 1}], dtype=object))
    with pytest.raises(ConfigError, match="unreadable"):  # allow_pickle=False
        load_table(bad, {})
    other = PathIlc(cfg)
    other.set_tables(tables.alpha, tables.u)
    np.testing.assert_array_equal(other.u, ilc.u)
