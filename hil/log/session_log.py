"""What a session writes into its log: the ``session`` metadata, attachments, and per cycle,
per trial and per event records (``hil/log/logger.py`` does the writing)."""

from __future__ import annotations

import hashlib
import platform
import subprocess
from collections.abc import Mapping
from datetime import UTC, datetime
from importlib import metadata as importlib_metadata
from pathlib import Path

import numpy as np
import pinocchio as pin

from hil.log.logger import SessionLog
from hil.log.records import TRIAL
from hil.metrics import TrialResult


def git_revision() -> str:
    """The checkout's git revision (with ``-dirty``), or ``unknown`` outside a checkout."""
    root = Path(__file__).resolve().parents[2]
    try:
        rev = subprocess.run(["git", "-C", str(root), "describe", "--always", "--dirty",
                              "--abbrev=40"], capture_output=True, text=True, timeout=5,
                             check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return rev or "unknown"


def version() -> str:
    try:
        return importlib_metadata.version("hil-bridge")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def describe_session(log: SessionLog, fields: Mapping[str, str],
                     attachments: Mapping[str, tuple[str, bytes]]) -> None:
    """The ``session`` metadata record (``fields`` plus version, revision, time, python, and
    the sha256 of every attachment) and the attachments (name → (media type, bytes))."""
    data = {"project_version": version(), "git_revision": git_revision(),
            "started_utc": datetime.now(UTC).isoformat(timespec="seconds"),
            "python": platform.python_version(), **fields}
    data.update({f"sha256:{name}": sha256(body) for name, (_, body) in attachments.items()})
    log.metadata("session", {k: str(v) for k, v in data.items()})
    for name, (media_type, body) in attachments.items():
        log.attach(name, media_type, body, 0)


class CycleRecorder:
    """Fills one ``/hil/cycle`` record (and the truth) per cycle into the log's ring."""

    def __init__(self, log: SessionLog, n_intervals: int) -> None:
        self.log = log
        self.n = n_intervals

    def cycle(self, cycle: int, time_ns: int, trial: int, lam: float, lam_dot: float,
              q_r: np.ndarray, q: np.ndarray, qd: np.ndarray, command: np.ndarray,
              u: np.ndarray, e_q: np.ndarray, x_r: np.ndarray, x: np.ndarray | None,
              flags: tuple[bool, bool, bool], counters: tuple[int, int],
              truth: tuple[np.ndarray, np.ndarray] | None) -> None:
        """One cycle: x None when the tracker estimate is invalid; flags (tracker valid,
        learning, output); counters (overruns, missing TPDOs); truth (position, rotation)."""
        slot = self.log.claim()
        if slot is None:
            return
        rec = slot["cycle"]
        rec["cycle"], rec["t"], rec["trial"] = cycle, time_ns * 1e-9, trial
        rec["path_index"] = int(lam * self.n + 0.5) % self.n
        rec["lam"], rec["lam_dot"] = lam, lam_dot
        rec["q_r"], rec["q"], rec["qd"], rec["command"] = q_r, q, qd, command
        rec["u"], rec["e_q"], rec["x_r"] = u, e_q, x_r
        if x is None:
            rec["x"] = rec["e"] = np.nan
        else:
            rec["x"], rec["e"] = x, x_r - x
        rec["tracker_valid"], rec["learning"], rec["output"] = flags
        rec["overruns"], rec["missing_tpdos"] = counters
        if truth is not None:
            t = slot["truth"]
            t["cycle"], t["position"] = cycle, truth[0]
            xyzw = pin.Quaternion(truth[1]).coeffs()
            t["orientation"] = (xyzw[3], xyzw[0], xyzw[1], xyzw[2])
            slot["has_truth"] = 1
        else:
            slot["has_truth"] = 0
        self.log.commit()


def trial_record(res: TrialResult) -> np.ndarray:
    """The ``/hil/trial`` record of a trial's figures."""
    rec = np.zeros((), TRIAL.dtype)
    rec["index"], rec["speed"] = res.index, res.speed
    rec["learning"], rec["output"], rec["complete"] = res.learning, res.output, res.complete
    rec["max_mm"], rec["rms_mm"] = res.max_mm, res.rms_mm
    rec["max_mdeg"], rec["rms_mdeg"] = res.max_mdeg, res.rms_mdeg
    rec["cycles"] = res.position.size
    return rec
