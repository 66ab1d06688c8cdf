"""What a session writes into its log: the ``session`` metadata, attachments, and per cycle,
per trial and per event records (``hil/log/logger.py`` does the writing)."""

from __future__ import annotations

import hashlib
import math
import platform
import struct
import subprocess
from collections.abc import Mapping
from datetime import UTC, datetime
from importlib import metadata as importlib_metadata
from pathlib import Path

import numpy as np
import pinocchio as pin

from hil.log.logger import SLOT, SessionLog
from hil.log.records import CYCLE, TCP_TRUTH, TRIAL, struct_format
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
    """Packs one ``/hil/cycle`` record (and the truth) per cycle straight into the log's ring:
    one ``struct.pack_into`` of plain floats, about a tenth of filling the record's fields."""

    def __init__(self, log: SessionLog, n_intervals: int) -> None:
        self.log = log
        self.n = n_intervals
        self._packer = struct.Struct("<" + struct_format(CYCLE) + struct_format(TCP_TRUTH)
                                     + "B")
        assert self._packer.size == SLOT.itemsize
        self._no_truth = [0] + [math.nan] * 7

    def cycle(self, cycle: int, time_ns: int, trial: int, lam: float, lam_dot: float,
              q_r: np.ndarray, q: np.ndarray, qd: np.ndarray, command: np.ndarray,
              u: np.ndarray, e_q: np.ndarray, x_r: np.ndarray, x: np.ndarray | None,
              flags: tuple[bool, bool, bool], counters: tuple[int, int],
              truth: tuple[np.ndarray, np.ndarray] | None) -> None:
        """One cycle: x None when the tracker estimate is invalid; flags (tracker valid,
        learning, output); counters (overruns, missing TPDOs); truth (position, rotation)."""
        xr = x_r.tolist()
        if x is None:
            xs = e = [math.nan] * 3
        else:
            xs = x.tolist()
            e = [a - b for a, b in zip(xr, xs, strict=True)]
        if truth is None:
            pose, has_truth = self._no_truth, 0
        else:
            w = pin.Quaternion(truth[1]).coeffs().tolist()  # x, y, z, w
            pose, has_truth = [cycle, *truth[0].tolist(), w[3], w[0], w[1], w[2]], 1
        self.log.pack(self._packer, cycle, time_ns * 1e-9, trial,
                      int(lam * self.n + 0.5) % self.n, lam, lam_dot, *q_r.tolist(),
                      *q.tolist(), *qd.tolist(), *command.tolist(), *u.tolist(),
                      *e_q.tolist(), *xr, *xs, *e, *flags, *counters, self.log.dropped,
                      *pose, has_truth)


def trial_record(res: TrialResult) -> np.ndarray:
    """The ``/hil/trial`` record of a trial's figures."""
    rec = np.zeros((), TRIAL.dtype)
    rec["index"], rec["speed"] = res.index, res.speed
    rec["learning"], rec["output"], rec["complete"] = res.learning, res.output, res.complete
    rec["max_mm"], rec["rms_mm"] = res.max_mm, res.rms_mm
    rec["max_mdeg"], rec["rms_mdeg"] = res.max_mdeg, res.rms_mdeg
    rec["cycles"] = res.position.size
    return rec
