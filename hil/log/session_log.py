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

from hil.cycle_record import CycleRecord
from hil.log.logger import SLOT, SessionLog
from hil.log.records import CYCLE, TRIAL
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
    """Writes one ``/hil/cycle`` record (and the truth) per cycle straight into the log's ring:
    the 47 float fields (λ … e, contiguous in the record) and the truth (position, rotation
    matrix) with one numpy call each into views of the slots, the integers and flags with two
    ``struct.pack_into``: a handful of steps, since each one costs a cold start in a paced
    cycle."""

    _FLOATS = ("lam", "e")  # the first and last of the contiguous float64 fields

    def __init__(self, log: SessionLog, n_intervals: int) -> None:
        self.log = log
        self.n = n_intervals
        fields = CYCLE.dtype.fields
        assert fields is not None and SLOT.fields is not None
        first, last = (fields[name][1] for name in self._FLOATS)
        self._buffer, self._ring_header, self._floats = log.slot_views(
            first, (last - first) // 8 + 3)
        self._head = struct.Struct("<QdiI")  # cycle, t, trial, path_index
        # flags, the alignment byte (written, so that a log is the same bytes every time),
        # overruns, missing, dropped
        self._tail = struct.Struct("<???BIII")
        self._tail_at = fields["tracker_valid"][1]
        _, _, self._truth = log.slot_views(SLOT.fields["truth_position"][1], 12)
        self._has_truth_at = SLOT.fields["has_truth"][1]
        self._nan3 = np.full(3, math.nan)
        self._scalars = np.zeros(2)

    def cycle(self, record: CycleRecord) -> None:
        """One cycle's record (and its truth, if it has one)."""
        log = self.log
        k = log.claim_slot()
        if k is None:
            return
        base = k * SLOT.itemsize + self._ring_header
        buf = self._buffer
        scalars = self._scalars
        scalars[0], scalars[1] = record.lam, record.lam_dot
        x_r = record.x_r
        xs = self._nan3 if record.x is None else record.x
        np.concatenate((scalars, record.q_r, record.q, record.qd, record.command, record.u,
                        record.e_q, x_r, xs, x_r - xs), out=self._floats[k])
        self._head.pack_into(buf, base, record.cycle, record.time_ns * 1e-9, record.trial,
                             int(record.lam * self.n + 0.5) % self.n)
        self._tail.pack_into(buf, base + self._tail_at, record.x is not None, record.learning,
                             record.output, 0, record.overruns, record.missing, log.dropped)
        truth = record.truth
        if truth is None:
            buf[base + self._has_truth_at] = 0
        else:  # the logger turns the matrix into the quaternion
            np.concatenate((truth.position, truth.rotation.reshape(9)), out=self._truth[k])
            buf[base + self._has_truth_at] = 1
        log.publish()


def trial_record(res: TrialResult) -> np.ndarray:
    """The ``/hil/trial`` record of a trial's figures."""
    rec = np.zeros((), TRIAL.dtype)
    rec["index"], rec["speed"] = res.index, res.speed
    rec["learning"], rec["output"], rec["complete"] = res.learning, res.output, res.complete
    rec["max_mm"], rec["rms_mm"] = res.max_mm, res.rms_mm
    rec["max_mdeg"], rec["rms_mdeg"] = res.max_mdeg, res.rms_mdeg
    rec["cycles"] = res.position.size
    rec["source"] = int(res.source)
    return rec
