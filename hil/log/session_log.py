"""What a session writes into its log: the ``session`` metadata, attachments, and per cycle,
per trial and per event records (``hil/log/logger.py`` does the writing)."""

from __future__ import annotations

import hashlib
import math
import platform
import subprocess
from collections.abc import Mapping
from datetime import UTC, datetime
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import numpy as np

from hil.cycle_record import CycleRecord, TcpPose
from hil.log.cycle_slot import COPIED, SCALARS, SCALARS_AT, SLOT, VALUES_AT
from hil.log.logger import SessionLog
from hil.log.records import TRIAL
from hil.log.ring import DROPPED, READ, WRITTEN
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
    """Copies one cycle's values (and the truth) per cycle into the log's ring: the float64
    arrays by memoryview slice assignments, the integers and flags with one
    ``struct.pack_into``; the logger makes the ``/hil/cycle`` record of them
    (``hil/log/cycle_slot.py``). Each step costs a cold start in a paced cycle, so the cycle
    takes as few and as small ones as it can: docs/log-nothing-written-on-the-cycle.md."""

    def __init__(self, log: SessionLog, n_intervals: int) -> None:
        """``n_intervals``: N of the path (≥ 1), for l_k = round(λ·N)."""
        if n_intervals < 1:
            raise ValueError(f"n_intervals is {n_intervals}, it must be at least 1")
        self.log = log
        self.n = n_intervals
        ring = log.cycle_ring
        self._counters, self._capacity = ring.counters, ring.capacity
        self._buffer = ring.buffer
        base = ring.slot_offset(0)
        self._scalars_at = base + SCALARS_AT
        self._size = SLOT.itemsize
        # every slot as float64 (slot k's values from _at + k * _stride on), as a memoryview:
        # a slice assignment to it is a copy with the source's format checked. Through a numpy
        # view of the block, so that it holds no export of the block (which would keep the
        # ring from closing). Any: numpy's stubs do not say an ndarray is a Buffer (it is).
        assert VALUES_AT % 8 == 0 and SLOT.itemsize % 8 == 0 and COPIED == 54
        self._stride = SLOT.itemsize // 8
        self._floats: Any = np.ndarray((ring.capacity * self._stride,), "<f8", self._buffer,
                                       base).data
        self._at = VALUES_AT // 8
        # the same as numpy views: the values and the truth's position, and its rotation
        self._rows = np.ndarray((ring.capacity, COPIED - 9), "<f8", self._buffer,
                                base + VALUES_AT, (SLOT.itemsize, 8))
        self._rotations = np.ndarray((ring.capacity, 3, 3), "<f8", self._buffer,
                                     base + VALUES_AT + 8 * (COPIED - 9), (SLOT.itemsize, 24, 8))
        self._pack = SCALARS.pack_into
        self._nan3 = np.full(3, math.nan)
        self._no_truth = TcpPose(np.zeros(3), np.zeros((3, 3)))

    def cycle(self, record: CycleRecord) -> None:
        """One cycle's record (and its truth, if it has one); none if the ring is full (then
        counted in the ring's ``dropped``)."""
        counters = self._counters  # claimed as Ring.claim_index claims, published as it does
        written = counters[WRITTEN]
        if written - counters[READ] >= self._capacity:
            counters[DROPPED] += 1
            return
        k = written % self._capacity
        x, truth = record.x, record.truth
        if x is None:
            x = self._nan3
        pose = self._no_truth if truth is None else truth
        f, at = self._floats, self._at + k * self._stride
        try:  # float64 arrays (VALUES, the truth's position): a copy each, the format checked
            f[at:at + 6] = record.q_r
            f[at + 6:at + 12] = record.q
            f[at + 12:at + 18] = record.qd
            f[at + 18:at + 24] = record.command
            f[at + 24:at + 30] = record.u
            f[at + 30:at + 36] = record.e_q
            f[at + 36:at + 39] = record.x_r
            f[at + 39:at + 42] = x
            f[at + 42:at + 45] = pose.position
        except (TypeError, ValueError):  # another dtype or shape: numpy converts (or refuses)
            np.concatenate((record.q_r, record.q, record.qd, record.command, record.u,
                            record.e_q, record.x_r, x, pose.position), out=self._rows[k])
        self._rotations[k] = pose.rotation  # (3, 3): numpy's copy, no reshape to make
        self._pack(self._buffer, self._scalars_at + k * self._size, truth is not None, True,
                   record.x is not None, record.learning, record.output, record.cycle,
                   record.time_ns, record.lam, record.lam_dot, record.trial, self.n,
                   record.overruns, record.missing, counters[DROPPED])
        counters[WRITTEN] = written + 1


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
