"""The session logger: the control cycle fills ring slots, a logger process writes the MCAP file.

Per cycle the session copies its values into a slot of a shared-memory ring (``hil/log/ring.py``,
the slot: ``hil/log/cycle_slot.py``), or fills a record there in place (:meth:`SessionLog.claim`);
sparse things (trials, events, metadata, attachments) go as frames over the logger's stdin; the
logger (``python -m hil.log.writer``) drains both and writes one MCAP file. Log times are the
controller's clock (the master's cycle clock, ns) for every topic.

Design notes: docs/log-nothing-written-on-the-cycle.md, docs/log-crash-safety.md.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import struct
import subprocess
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.errors import ConfigError
from hil.log.cycle_slot import SLOT
from hil.log.records import TRACKER_RAW, cdr, struct_format
from hil.log.ring import Ring

#: The tracker samples' ring: one ``/tracker/raw`` record per slot.
TRACKER_SLOT = TRACKER_RAW.dtype
_TRACKER_PACKER = struct.Struct("<" + struct_format(TRACKER_RAW))

#: Event kinds → foxglove.Log levels (1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL).
LEVELS = {"fault": 4, "tracker": 3, "stop": 2, "info": 2, "warning": 3, "bus": 3}


@dataclass
class LogSummary:
    """What the logger wrote: messages per topic, records dropped, and any error."""

    path: Path
    messages: dict[str, int] = field(default_factory=dict)
    dropped: int = 0
    error: str | None = None
    tracker_dropped: int = 0


def frame(kind: str, meta: dict[str, object], payload: bytes = b"") -> bytes:
    """One stdin frame: lengths of the JSON header and the payload (uint32 LE), then both."""
    head = json.dumps({"kind": kind, **meta}).encode()
    return (len(head).to_bytes(4, "little") + len(payload).to_bytes(4, "little") + head
            + payload)


class SessionLog:
    """The controller's side of a session log (one per session; ``close`` ends it)."""

    def __init__(self, path: str | os.PathLike[str], *, capacity: int = 16_384,
                 flush_s: float = 0.5, live: tuple[str, int] | None = None) -> None:
        """``live``: also serve the topics on Foxglove's WebSocket protocol at (host, port)
        (``hil/log/live.py``)."""
        self.path = Path(path)
        if not self.path.parent.is_dir():
            raise ConfigError(f"{self.path}: its folder does not exist")
        self._ring = Ring.create(SLOT, capacity)
        self._tracker = Ring.create(TRACKER_SLOT, capacity)
        self._process = subprocess.Popen(
            [sys.executable, "-m", "hil.log.writer", self._ring.name, self._tracker.name,
             str(capacity), str(self.path), str(flush_s),
             f"{live[0]}:{live[1]}" if live is not None else ""],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=_child_env())
        self._outbox: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
        self._feeder = threading.Thread(target=self._feed, name="hil-log-feeder", daemon=True)
        self._feeder.start()
        self._slot: np.ndarray | None = None
        self._summary: LogSummary | None = None

    # -- per cycle ---------------------------------------------------------------------------
    def claim(self) -> np.ndarray | None:
        """The slot to fill this cycle (``slot["cycle"]``, the record as it is written,
        ``slot["truth_position"]``, ``slot["truth_rotation"]``, ``slot["has_truth"]``), or None
        if the ring is full (counted). The control cycle's recorder fills slots its own way
        (``hil.log.session_log.CycleRecorder``, through :attr:`cycle_ring`)."""
        slot = self._ring.claim()
        if slot is not None:
            slot["cycle"]["dropped"] = self._ring.dropped
            slot["encode"] = 0
        self._slot = slot
        return slot

    @property
    def cycle_ring(self) -> Ring:
        """The ring of cycle slots (``hil/log/cycle_slot.py``), for the cycle's recorder."""
        return self._ring

    def tracker_sample(self, t_device: int, t_arrival: int, sender_id: int, sequence: int,
                       position: Sequence[float], sigma: Sequence[float], status: int) -> bool:
        """One tracker sample (``/tracker/raw``); False if its ring was full (counted)."""
        offset = self._tracker.claim_offset()
        if offset is None:
            return False
        _TRACKER_PACKER.pack_into(self._tracker.buffer, offset, t_device, t_arrival, sender_id,
                                  sequence, *position, *sigma, status)
        self._tracker.publish()
        return True

    def commit(self) -> None:
        """Publish the slot filled since ``claim``."""
        if self._slot is not None:
            self._ring.publish()
            self._slot = None

    @property
    def dropped(self) -> int:
        """Cycle records lost (ring full)."""
        return self._ring.dropped

    @property
    def tracker_dropped(self) -> int:
        """Tracker samples lost (their ring full)."""
        return self._tracker.dropped

    @property
    def free(self) -> int:
        """Slots the ring has left before records are dropped."""
        return self._ring.capacity - self._ring.backlog

    # -- sparse -------------------------------------------------------------------------------
    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._outbox.put(frame("metadata", {"name": name, "data": data}))

    def attach(self, name: str, media_type: str, data: bytes, time_ns: int) -> None:
        self._outbox.put(frame("attach", {"name": name, "media_type": media_type,
                                          "time_ns": int(time_ns)}, bytes(data)))

    def trial(self, record: np.ndarray, time_ns: int) -> None:
        """A ``hil.log.records.TRIAL.dtype`` record."""
        self._outbox.put(frame("message", {"topic": "/hil/trial", "time_ns": int(time_ns)},
                               cdr(record)))

    def drive_status(self, time_ns: int, node: int, axis: str, state: str,
                     fault: bool) -> None:
        """A drive's CiA 402 state changed (``/drives/status``)."""
        msg = {"node": node, "axis": axis, "state": state, "fault": fault}
        self._outbox.put(frame("message", {"topic": "/drives/status", "time_ns": int(time_ns)},
                               json.dumps(msg).encode()))

    def event(self, time_ns: int, kind: str, text: str, topic: str = "/hil/events") -> None:
        """A foxglove.Log message on ``/hil/events`` (or ``/sim/faults``: what was injected)."""
        sec, nsec = divmod(int(time_ns), 1_000_000_000)
        msg = {"timestamp": {"sec": sec, "nsec": nsec}, "level": LEVELS.get(kind, 2),
               "message": text, "name": kind, "file": "", "line": 0}
        self._outbox.put(frame("message", {"topic": topic, "time_ns": int(time_ns)},
                               json.dumps(msg).encode()))

    def _feed(self) -> None:
        pipe = self._process.stdin
        assert pipe is not None
        try:
            while (data := self._outbox.get()) is not None:
                pipe.write(data)
                pipe.flush()
        except (BrokenPipeError, OSError):
            pass  # the logger is gone: close() reports it
        finally:
            with contextlib.suppress(OSError):
                pipe.close()

    # -- end ----------------------------------------------------------------------------------
    def kill_logger(self) -> None:
        """Fault injection: SIGKILL the logger process (its file stays as it is on disk, with
        no footer) and free this side; the log is closed after it."""
        if self._summary is not None:
            return
        self._process.kill()
        self._process.wait()
        self._outbox.put(None)  # ends the feeder thread
        self._feeder.join(10)
        if self._process.stdout is not None:
            self._process.stdout.close()
        self._summary = LogSummary(self.path, dropped=self._ring.dropped,
                                   tracker_dropped=self._tracker.dropped,
                                   error="the logger was killed")
        self._ring.release()
        self._tracker.release()

    def close(self, timeout: float = 60.0) -> LogSummary:
        """Drain, finish the file, stop the logger; the summary. Safe to call twice."""
        if self._summary is not None:
            return self._summary
        self._ring.close()
        self._tracker.close()
        self._outbox.put(frame("finish", {}))
        self._outbox.put(None)
        self._feeder.join(timeout)
        summary = LogSummary(self.path, dropped=self._ring.dropped,
                             tracker_dropped=self._tracker.dropped)
        try:
            self._process.wait(timeout)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
            summary.error = f"the logger did not finish within {timeout:g} s"
        assert self._process.stdout is not None
        lines = self._process.stdout.read().decode(errors="replace").strip().splitlines()
        self._process.stdout.close()
        try:
            report = json.loads(lines[-1])
            summary.messages, summary.error = report["messages"], report["error"]
        except (ValueError, IndexError, KeyError):
            summary.error = summary.error or (f"the logger ended with status "
                                              f"{self._process.returncode} and no summary")
        self._ring.release()
        self._tracker.release()
        self._summary = summary
        return summary


def _child_env() -> dict[str, str]:
    """The logger imports ``hil``: put this checkout first on its path."""
    root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    return env
