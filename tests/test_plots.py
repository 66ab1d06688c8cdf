"""The session plots: the series they draw against a synthetic log of known error, and the PNGs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from drivers.errors import ConfigError
from hil.log import plots
from hil.log.logger import SessionLog
from hil.log.plots import plot_session, session_series
from hil.log.records import CYCLE, TRIAL

CYCLES = 2000  # per trial
DT = 1e-3  # s
T_START = 5.0  # s, controller clock of trial 0's first cycle
#: The true TCP is the reference plus this offset (m), one per trial: 0.5 mm and 0.12 mm.
OFFSETS = np.array([[0.3e-3, 0.0, 0.4e-3], [0.0, -0.12e-3, 0.0]])
SPIKE = (1234, np.array([0.0, 0.0, 2.0e-3]))  # one cycle of trial 0 is 2 mm off
SPEEDS = (0.1, 0.12)  # λ̇, trials/s


@dataclass(frozen=True)
class Known:
    """What the synthetic log holds, cycle by cycle."""

    path: Path
    x_r: np.ndarray  # (n, 3) m
    x: np.ndarray  # (n, 3) m, true TCP (or the tracker's estimate, NaN where invalid)
    u: np.ndarray  # (n, 6) rad
    lam_dot: np.ndarray  # (n,)


def write_log(path: Path, *, truth: bool) -> Known:
    """Two trials of CYCLES cycles on a circle; trial 0 with the ILC off, trial 1 on. Without
    ``truth`` the offsets are the tracker's estimate instead, invalid every 100th cycle."""
    n = 2 * CYCLES
    k = np.arange(n)
    trial = k // CYCLES
    phase = 2 * np.pi * (k % CYCLES) / CYCLES
    x_r = np.stack([0.8 + 0.2 * np.cos(phase), 0.2 * np.sin(phase), 1.0 + 0.05 * phase], 1)
    offset = OFFSETS[trial].copy()
    offset[SPIKE[0]] = SPIKE[1]
    x = x_r + offset
    u = 1e-4 * np.arange(1, 7) * np.sin(phase)[:, None] * trial[:, None]
    lam_dot = np.asarray(SPEEDS)[trial]
    valid = truth | (k % 100 != 0)
    log = SessionLog(path)
    for i in range(n):
        slot = log.claim()
        assert slot is not None
        rec = slot["cycle"]
        rec["cycle"], rec["t"], rec["trial"] = 1000 + i, T_START + i * DT, trial[i]
        rec["lam"], rec["lam_dot"] = (i % CYCLES) / CYCLES, lam_dot[i]
        rec["u"], rec["x_r"] = u[i], x_r[i]
        if truth:  # a tracker without error: the figures must not take it for the truth
            rec["x"] = x_r[i]
        else:
            rec["x"] = x[i] if valid[i] else np.nan
        rec["e"] = x_r[i] - rec["x"]
        # as a session does, the output is on ahead of the trial that switches it on
        rec["tracker_valid"], rec["learning"] = valid[i], trial[i]
        rec["output"] = trial[i] or i >= CYCLES - 100
        slot["truth_position"], slot["truth_rotation"] = x[i], np.eye(3).ravel()
        slot["has_truth"] = truth
        log.commit()
    for index in (0, 1):
        figures = np.zeros((), TRIAL.dtype)
        figures["index"], figures["speed"], figures["complete"] = index, SPEEDS[index], 1
        figures["learning"] = figures["output"] = index == 1
        log.trial(figures, int((T_START + (index + 1) * CYCLES * DT) * 1e9))
    log.metadata("session", {"plan": "synthetic", "plant": "test"})
    summary = log.close()
    assert summary.error is None and summary.dropped == 0
    if not truth:
        x[~valid] = np.nan
    return Known(path, x_r, x, u, lam_dot)


@pytest.fixture(scope="module")
def known(tmp_path_factory: pytest.TempPathFactory) -> Known:
    return write_log(tmp_path_factory.mktemp("plots") / "session.mcap", truth=True)


def expected_error_mm() -> np.ndarray:
    err = 1e3 * np.linalg.norm(OFFSETS, axis=1).repeat(CYCLES)
    err[SPIKE[0]] = 2.0
    return err


def test_the_series_are_the_logged_ones(known: Known) -> None:
    s = session_series(known.path)
    assert s.plan == "synthetic" and s.truth and s.t0 == pytest.approx(T_START)
    assert "synthetic: position error on the true TCP" in plots._time_view(s).get_suptitle()
    np.testing.assert_allclose(s.t, np.arange(2 * CYCLES) * DT, atol=1e-9)
    np.testing.assert_allclose(s.error_mm, expected_error_mm(), rtol=1e-9)
    assert [(b.index, b.output, b.learning) for b in s.trials] == [(0, False, False),
                                                                    (1, True, True)]
    np.testing.assert_allclose([(b.start_s, b.end_s) for b in s.trials],
                               [(0.0, CYCLES * DT), (CYCLES * DT, 2 * CYCLES * DT)], atol=1e-9)
    np.testing.assert_allclose([b.max_mm for b in s.trials], [2.0, 0.12], rtol=1e-9)
    # short enough to draw every cycle
    assert s.stride == 1 and s.stride_3d == 1
    np.testing.assert_array_equal(s.error_env_mm, s.error_mm)
    np.testing.assert_allclose(s.u_mrad, 1e3 * known.u, rtol=1e-12)
    np.testing.assert_array_equal(s.lam_dot, known.lam_dot)
    # the 3-D view: the reference, and x_r + 50·offset for trials 0 and 1
    assert s.gain == 50.0 and list(s.amplified) == [0, 1]
    np.testing.assert_array_equal(s.reference, known.x_r)
    for k in (0, 1):
        mine = slice(k * CYCLES, (k + 1) * CYCLES)
        offset = np.broadcast_to(OFFSETS[k], (CYCLES, 3)).copy()
        if k == 0:
            offset[SPIKE[0]] = SPIKE[1]
        np.testing.assert_allclose(s.amplified[k], known.x_r[mine] + 50 * offset, atol=1e-12)


def test_decimation_keeps_every_maximum_of_the_error(known: Known) -> None:
    s = session_series(known.path, max_points=400, trials_3d=(1,))
    assert s.stride == 10 and s.error_t.size <= 400
    np.testing.assert_allclose(s.t_dec, s.t[::10])
    np.testing.assert_allclose(s.u_mrad, 1e3 * known.u[::10], rtol=1e-12)
    for band, top in zip(s.trials, (2.0, 0.12), strict=True):
        mine = (s.error_t >= band.start_s) & (s.error_t < band.end_s)
        assert np.max(s.error_env_mm[mine]) == pytest.approx(top, rel=1e-9)
    assert np.min(s.error_env_mm) == pytest.approx(0.12, rel=1e-9)
    # the envelope's points are points of the series, in time order
    assert np.all(np.diff(s.error_t) >= 0)
    at = np.rint(s.error_t / DT).astype(int)
    np.testing.assert_allclose(s.error_env_mm, expected_error_mm()[at], rtol=1e-9)
    assert list(s.amplified) == [1] and s.stride_3d == 5
    np.testing.assert_allclose(s.amplified[1],
                               (known.x_r + 50 * OFFSETS[1])[CYCLES::5], atol=1e-12)
    np.testing.assert_array_equal(s.reference, known.x_r[CYCLES::5])


def test_plot_session_writes_both_pngs(known: Known, tmp_path: Path) -> None:
    out = tmp_path / "session.png"
    written = plot_session(known.path, out)
    assert written == [out, tmp_path / "session_3d.png"]
    for path, size in zip(written, [(1440, 1080), (1080, 960)], strict=True):
        with Image.open(path) as image:
            assert image.format == "PNG" and image.size == size
            colors = image.convert("RGB").getcolors(maxcolors=1 << 20)
            assert colors is not None and len(colors) > 50  # drawn, not blank


def test_without_truth_the_tracker_is_plotted_and_the_title_says_so(tmp_path: Path) -> None:
    known = write_log(tmp_path / "tracker.mcap", truth=False)
    s = session_series(known.path)
    assert not s.truth
    expected = expected_error_mm()
    expected[::100] = np.nan  # the invalid estimates
    np.testing.assert_allclose(s.error_mm, expected, rtol=1e-9)
    assert np.isnan(s.amplified[0][::100]).all()
    assert "tracker's estimate (no /sim/tcp_truth" in plots._time_view(s).get_suptitle()


def test_bad_input_is_refused_naming_the_file(known: Known, tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(ConfigError, match=r"junk\.mcap: not a readable session log"):
        plot_session(junk, tmp_path / "junk.png")
    with pytest.raises(ConfigError, match=r"missing\.mcap: not a readable session log"):
        session_series(tmp_path / "missing.mcap")
    empty = tmp_path / "empty.mcap"
    SessionLog(empty).close()
    with pytest.raises(ConfigError, match=r"empty\.mcap: no /hil/cycle messages"):
        plot_session(empty, tmp_path / "empty.png")
    other = tmp_path / "other.mcap"
    _write_foreign(other)
    with pytest.raises(ConfigError, match=r"other\.mcap: /hil/cycle: a message of 12 bytes "
                                          r"is not a hil/msg/Cycle"):
        session_series(other)
    with pytest.raises(ConfigError, match=r"plot\.pdf: .*PNG"):
        plot_session(known.path, tmp_path / "plot.pdf")
    with pytest.raises(ConfigError, match="folder does not exist"):
        plot_session(known.path, tmp_path / "nowhere" / "plot.png")
    assert not list(tmp_path.glob("*.png"))


def _write_foreign(path: Path) -> None:
    """An MCAP file whose /hil/cycle messages are of another layout."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        schema = writer.register_schema(CYCLE.name, "ros2msg", b"float64 a\n")
        channel = writer.register_channel("/hil/cycle", "cdr", schema)
        writer.add_message(channel, log_time=1, data=b"\x00\x01\x00\x00" + bytes(8),
                           publish_time=1)
        writer.finish()
