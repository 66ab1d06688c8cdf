"""Per-trial accuracy figures, the columns of the paper's Tables II and III.

Position error ``e = x_r − x`` (m, reported in mm). Orientation error as in Sec. V of the paper:
the ZYX Euler angles ``e_o`` of ``R_e = R_ref·Rᵀ`` (rad, reported in 10⁻³ deg), its norm per
sample. Samples are taken at the cycle, never shifted: docs/metrics-same-cycle-samples.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Protocol

import numpy as np


def euler_zyx(r: np.ndarray) -> np.ndarray:
    """ZYX Euler angles (z, y, x) in rad of rotation matrices ``(m, 3, 3)`` → ``(m, 3)``."""
    z = np.arctan2(r[:, 1, 0], r[:, 0, 0])
    y = -np.arcsin(np.clip(r[:, 2, 0], -1.0, 1.0))
    x = np.arctan2(r[:, 2, 1], r[:, 2, 2])
    return np.stack([z, y, x], axis=1)


def orientation_errors(r_ref: np.ndarray, r: np.ndarray) -> np.ndarray:
    """|e_o| (rad) per sample: ZYX Euler angles of ``R_ref·Rᵀ``, both ``(m, 3, 3)``."""
    r_e = np.einsum("nij,nkj->nik", r_ref, r)
    return np.linalg.norm(euler_zyx(r_e), axis=1)


class Source(IntEnum):
    """What a trial's figures are measured on (the ``source`` field of ``/hil/trial``)."""

    NOT_SAID = 0  #: a log from before the field
    TRUTH = 1  #: the plant's true TCP pose (a simulated rig)
    TRACKER = 2  #: the tracker's position estimate and the encoders' orientation (a real rig)


#: How a table says where its figures come from.
SOURCE_TEXT = {Source.TRUTH: "figures on the plant's true TCP",
               Source.TRACKER: "figures from the tracker (position) and the motor encoders "
                               "(orientation): this rig has no ground truth",
               Source.NOT_SAID: "figures on the true TCP where the session was simulated"}


@dataclass
class TrialResult:
    """One trial's figures (errors stored per cycle: position m, orientation rad), and what
    they are measured on."""

    index: int
    speed: float
    learning: bool
    output: bool
    position: np.ndarray = field(default_factory=lambda: np.zeros(0))
    orientation: np.ndarray = field(default_factory=lambda: np.zeros(0))
    complete: bool = True
    source: Source = Source.TRUTH

    @property
    def max_mm(self) -> float:
        return 1e3 * float(self.position.max()) if self.position.size else math.nan

    @property
    def rms_mm(self) -> float:
        return _rms(self.position) * 1e3

    @property
    def max_mdeg(self) -> float:
        o = self.orientation
        return math.degrees(float(o.max())) * 1e3 if o.size else math.nan

    @property
    def rms_mdeg(self) -> float:
        return math.degrees(_rms(self.orientation)) * 1e3


def _rms(x: np.ndarray) -> float:
    return math.sqrt(float(np.mean(np.square(x)))) if x.size else math.nan


class TrialFigures(Protocol):
    """What a per-trial table shows (a ``TrialResult``, or a trial read back from a log)."""

    @property
    def index(self) -> int: ...

    @property
    def speed(self) -> float: ...

    @property
    def learning(self) -> bool: ...

    @property
    def output(self) -> bool: ...

    @property
    def complete(self) -> bool: ...

    @property
    def max_mm(self) -> float: ...

    @property
    def rms_mm(self) -> float: ...

    @property
    def max_mdeg(self) -> float: ...

    @property
    def rms_mdeg(self) -> float: ...


def ilc_label(r: TrialFigures) -> str:
    """'on', 'off', 'ff' (applied, not learning) or 'learn' (learning, not applied)."""
    return {(True, True): "on", (False, False): "off", (False, True): "ff",
            (True, False): "learn"}[(r.learning, r.output)]


def progress_line(r: TrialFigures, wall_s: float | None = None) -> str:
    """The line shown at the end of each trial."""
    tail = "" if wall_s is None else f"  ({wall_s:.0f} s)"
    part = "" if r.complete else "  (partial)"
    return (f"  trial {r.index}: λ̇ {r.speed:.2f}  ILC {ilc_label(r):5s} max {r.max_mm:.3f} mm  "
            f"RMS {r.rms_mm:.3f} mm  orientation max {r.max_mdeg:.1f}e-3°{part}{tail}")


def format_table(results: Sequence[TrialFigures]) -> str:
    """The per-trial table: the columns of Table II, and max error against trial 0."""
    base = results[0].max_mm if results else math.nan
    lines = ["trial  λ̇ (1/s)  ILC    ‖e‖∞ (mm)  RMS(e) (mm)  ‖e_o‖∞ (1e-3°)  RMS(e_o) (1e-3°)"
             "  ‖e‖∞ vs trial 0"]
    lines += [f"{r.index:5d}  {r.speed:8.2f}  {ilc_label(r):5s}  {r.max_mm:9.3f}  "
              f"{r.rms_mm:11.4f}  {r.max_mdeg:14.2f}  {r.rms_mdeg:16.2f}  "
              f"{100 * r.max_mm / base:13.1f} %" + ("" if r.complete else "  (partial)")
              for r in results]
    return "\n".join(lines)
