"""The paper's figures of a session, from its log alone (``plot_session``).

Two PNG files: the time view of Fig. 5/7 — (a) the position error |x_r − x| in mm, (b) the ILC
input u per joint in mrad, (c) the path speed λ̇ in trials/s, over the time since trial 0
started, trials shaded — and the 3-D view of Fig. 4: the reference path and the TCP paths of
trials 0 and 1 with their deviation from the reference amplified (×50). ``session_series``
computes what the figures draw.

Design notes: docs/plots-error-on-true-tcp.md, docs/plots-min-max-decimation.md,
docs/plots-matplotlib-object-api.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.errors import ConfigError
from hil.cycle_record import Phase
from hil.log.records import CYCLE, TCP_TRUTH, TRIAL
from hil.log.report import read_log

#: The bands of the cycles of no trial (``hil/cycle_record.py``), as the time view labels them.
PHASE_LABELS: dict[int, str] = {Phase.CALIBRATION: "calibration", Phase.ENABLING: "enabling",
                                Phase.QUICK_STOP: "stop", Phase.TO_START: "to start",
                                Phase.CHECK: "registration check"}
#: Deviation gain of the 3-D view (Fig. 4 amplifies the deviation 50×).
GAIN = 50.0
DPI = 120


@dataclass(frozen=True)
class TrialBand:
    """One trial on the time axis: [start_s, end_s) in s from trial 0's start."""

    index: int
    start_s: float
    end_s: float
    learning: bool
    output: bool  # the ILC output was applied (False: drawn hatched, "ILC off")
    max_mm: float  # max of the error series over the trial (NaN if it has none)


@dataclass(frozen=True)
class SessionSeries:
    """What the figures of one session log draw. Times in s from trial 0's start.

    Attributes:
        t: (n,) s, every cycle record.
        error_mm: (n,) |x_r − x| of every cycle, mm (NaN where there is no x).
        error_t, error_env_mm: the error as drawn: per bin of cycles its minimum and its
            maximum in time order, (2·bins,) s and mm (the same as ``t``, ``error_mm`` if
            the session is short).
        t_dec: (k,) s, every ``stride``-th cycle; ``u_mrad`` (k, 6) and ``lam_dot`` (k,)
            trials/s at those cycles.
        reference: (r, 3) m, x_r of the trials of the 3-D view, every ``stride_3d``-th cycle.
        amplified: trial index → (p, 3) m, x_r + ``gain``·(x − x_r) of its cycles, every
            ``stride_3d``-th cycle of the trial (NaN rows where there is no x).
    """

    path: Path
    plan: str
    truth: bool  # the error is on the true TCP (else on the tracker's estimate)
    t0: float  # s, controller clock of trial 0's first cycle
    t: np.ndarray
    error_mm: np.ndarray
    error_t: np.ndarray
    error_env_mm: np.ndarray
    stride: int
    t_dec: np.ndarray
    u_mrad: np.ndarray
    lam_dot: np.ndarray
    trials: tuple[TrialBand, ...]
    gain: float
    stride_3d: int
    reference: np.ndarray
    amplified: dict[int, np.ndarray]


def session_series(log: str | Path, *, max_points: int = 10_000,
                   trials_3d: tuple[int, ...] = (0, 1), gain: float = GAIN) -> SessionSeries:
    """The series ``plot_session`` draws from the session log ``log``.

    Args:
        max_points: at most this many points per decimated line (the error envelope too).
        trials_3d: the trials of the 3-D view (those the log has; else its first two).
        gain: the deviation gain of the 3-D view.

    Raises:
        ConfigError: not a readable MCAP file, or no ``/hil/cycle`` records in it.
    """
    path = Path(log)
    records, meta = read_log(path, {"/hil/cycle": CYCLE, "/sim/tcp_truth": TCP_TRUTH,
                                    "/hil/trial": TRIAL})
    cycles, truth, logged = records["/hil/cycle"], records["/sim/tcp_truth"], records["/hil/trial"]
    if not cycles.size:
        raise ConfigError(f"{path}: no /hil/cycle messages: not a session log, or the session "
                          "ended before its first cycle")
    x_r = cycles["x_r"]
    x = _true_positions(cycles, truth) if truth.size else cycles["x"].copy()
    if not truth.size:
        x[cycles["tracker_valid"] == 0] = np.nan
    error_mm = 1e3 * np.linalg.norm(x_r - x, axis=1)

    index = cycles["trial"]
    order = [int(k) for k in dict.fromkeys(index.tolist())]  # trials as they appear
    first = 0 if 0 in order else order[0]  # the calibration (trial −1) comes before it
    t0 = float(cycles["t"][index == first][0])
    t = cycles["t"] - t0
    period = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    by_index = {int(r["index"]): r for r in logged}
    bands = []
    for k in order:
        mine = index == k
        rec = by_index.get(k)
        err = error_mm[mine]
        bands.append(TrialBand(
            k, float(t[mine][0]), float(t[mine][-1]) + period,
            bool(rec["learning"]) if rec is not None else bool(cycles["learning"][mine].any()),
            bool(rec["output"]) if rec is not None else bool(cycles["output"][mine].mean() > 0.5),
            float(np.nanmax(err)) if np.isfinite(err).any() else math.nan))

    stride = max(1, -(-t.size // max_points))
    error_t, error_env = _envelope(t, error_mm, max(1, max_points // 2))
    shown = [k for k in trials_3d if k in order] or order[:2]
    in_3d = np.isin(index, shown)
    stride_3d = max(1, -(-int(in_3d.sum()) // max_points))
    amplified = {k: (x_r + gain * (x - x_r))[index == k][::stride_3d] for k in shown}
    return SessionSeries(
        path, meta.get("session", {}).get("plan", "?"), bool(truth.size), t0, t, error_mm,
        error_t, error_env, stride, t[::stride], 1e3 * cycles["u"][::stride],
        cycles["lam_dot"][::stride].copy(), tuple(bands), gain, stride_3d,
        x_r[in_3d][::stride_3d], amplified)


def plot_session(log: str | Path, out: str | Path) -> list[Path]:
    """Draw the session log ``log``: the time view to ``out`` (a .png), the 3-D view next to
    it (``NAME_3d.png``). Returns the paths written.

    Raises:
        ConfigError: ``out`` is not a .png in an existing folder, or ``log`` is not a session
            log (see :func:`session_series`).
    """
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise ConfigError(f"{out}: the plot is written as PNG: name it *.png")
    if not out.parent.is_dir():
        raise ConfigError(f"{out}: its folder does not exist")
    series = session_series(log)
    out_3d = out.with_name(f"{out.stem}_3d{out.suffix}")
    _save(_time_view(series), out)
    _save(_path_view(series), out_3d)
    return [out, out_3d]


# -- series ---------------------------------------------------------------------------------
def _true_positions(cycles: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(n, 3) m: the true TCP position of each cycle record (NaN where none was logged)."""
    numbers = cycles["cycle"]
    order = np.argsort(numbers, kind="stable")
    at = np.minimum(np.searchsorted(numbers, truth["cycle"], sorter=order), numbers.size - 1)
    hit = numbers[order[at]] == truth["cycle"]
    x = np.full((numbers.size, 3), np.nan)
    x[order[at[hit]]] = truth["position"][hit]
    return x


def _envelope(t: np.ndarray, y: np.ndarray, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Per bin of consecutive samples its minimum and maximum, in time order: (≤ 2·bins,)
    each; an all-NaN bin gives NaN (a gap). ``t``, ``y`` themselves if they are short."""
    size = -(-y.size // bins)
    if size <= 2:
        return t.copy(), y.copy()
    rows = -(-y.size // size)
    pad = rows * size - y.size
    yy = np.concatenate([y, np.full(pad, np.nan)]).reshape(rows, size)
    tt = np.concatenate([t, np.full(pad, t[-1])]).reshape(rows, size)
    finite = np.isfinite(yy)
    lo = np.where(finite, yy, np.inf).argmin(axis=1)
    hi = np.where(finite, yy, -np.inf).argmax(axis=1)
    first, second = np.minimum(lo, hi), np.maximum(lo, hi)
    row = np.arange(rows)
    cols = np.stack([first, second], axis=1).ravel()
    rows2 = np.repeat(row, 2)
    values = yy[rows2, cols]
    values[~finite.any(axis=1).repeat(2)] = np.nan
    return tt[rows2, cols], values


# -- figures --------------------------------------------------------------------------------
def _figure(size: tuple[float, float]) -> Any:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:  # not a dependency of the controller itself
        raise ConfigError(f"plots need matplotlib (pip install matplotlib): {exc}") from exc
    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)  # the non-interactive Agg canvas, this figure only
    return fig


def _save(fig: Any, out: Path) -> None:
    try:
        fig.savefig(out, format="png", dpi=DPI)
    except OSError as exc:
        raise ConfigError(f"{out}: cannot write the plot: {exc}") from exc


def _source(s: SessionSeries) -> str:
    return ("on the true TCP" if s.truth else
            "on the tracker's estimate (no /sim/tcp_truth in the log)")


def _time_view(s: SessionSeries) -> Any:
    """Fig. 5/7: error, ILC input and path speed over time, one axis each."""
    fig = _figure((12.0, 9.0))
    err, u, speed = fig.subplots(3, 1, sharex=True, gridspec_kw={"height_ratios": [3, 3, 2]})
    fig.suptitle(f"{s.plan}: position error {_source(s)}, ILC input and path speed\n"
                 f"{s.path.name}", fontsize=13)
    for i, band in enumerate(s.trials):
        for ax in (err, u, speed):
            ax.axvspan(band.start_s, band.end_s, color="0.86" if i % 2 == 0 else "0.94",
                       zorder=0, lw=0)
            if not band.output:
                ax.axvspan(band.start_s, band.end_s, fill=False, hatch="//", ec="0.65",
                           zorder=0, lw=0)
        label = (PHASE_LABELS.get(band.index, "") if band.index < 0
                 else f"trial {band.index}" + ("\nILC off" if not band.output else ""))
        if math.isfinite(band.max_mm):
            label += f"\nmax {band.max_mm:.3f} mm"
        err.text((band.start_s + band.end_s) / 2, 0.97, label, transform=err.get_xaxis_transform(),
                 ha="center", va="top", fontsize=9,
                 bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "none", "alpha": 0.7})
    err.plot(s.error_t, s.error_env_mm, color="C0", lw=0.8, label="|x_r − x| (min/max envelope)")
    top = np.nanmax(s.error_env_mm) if np.isfinite(s.error_env_mm).any() else 1.0
    err.set_ylim(0.0, 1.35 * top)
    err.set_ylabel("(a) position error (mm)")
    err.legend(loc="center right", fontsize=9)
    for j in range(s.u_mrad.shape[1]):
        u.plot(s.t_dec, s.u_mrad[:, j], lw=1.0, label=f"J{j + 1}")
    u.set_ylabel("(b) ILC input u (mrad)")
    u.legend(loc="upper right", ncol=s.u_mrad.shape[1], fontsize=9)
    speed.plot(s.t_dec, s.lam_dot, color="k", lw=1.2)
    speed.set_ylim(0.0, 1.2 * max(float(np.nanmax(s.lam_dot, initial=0.0)), 1e-3))
    speed.set_ylabel("(c) λ̇ (trials/s)")
    speed.set_xlabel("time since trial 0 started (s)")
    speed.set_xlim(s.trials[0].start_s, s.trials[-1].end_s)
    for ax in (err, u, speed):
        ax.tick_params(labelsize=10)
        ax.grid(True, lw=0.3, alpha=0.6)
    return fig


def _path_view(s: SessionSeries) -> Any:
    """Fig. 4: the reference path and the amplified TCP paths of trials 0 and 1, in 3-D."""
    fig = _figure((9.0, 8.0))
    ax = fig.add_subplot(projection="3d")
    shown = " and ".join(str(k) for k in s.amplified)
    plural = "s" if len(s.amplified) > 1 else ""
    fig.suptitle(f"{s.plan}: TCP path of trial{plural} {shown} {_source(s)},\n"
                 f"its deviation from the reference amplified ×{s.gain:g} ({s.path.name})",
                 fontsize=12)
    off = {b.index for b in s.trials if not b.output}
    ref = s.reference
    ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], color="k", lw=1.2, label="reference x_r")
    for (k, p), color in zip(s.amplified.items(), ("tab:blue", "tab:red", "tab:green",
                                                      "tab:orange"), strict=False):
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=color, lw=1.0,
                label=f"trial {k}{' (ILC off)' if k in off else ''}: "
                      f"x_r + {s.gain:g}·(x − x_r)")
    ax.set_xlabel("x (m)", labelpad=8)
    ax.set_ylabel("y (m)", labelpad=8)
    ax.set_zlabel("z (m)", labelpad=8)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=9)
    ax.legend(loc="upper left", fontsize=10)
    return fig
