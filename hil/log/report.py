"""``hil report SESSION.mcap``: the per-trial table of a session, from its log alone.

Reads ``/hil/trial`` (the figures on the true TCP in simulated sessions, Table II columns) and,
from ``/hil/cycle``, the tracker's own view of each trial: max and RMS of |x_r − x̂| over the
cycles with a valid estimate. The CDR messages are read straight into the records' numpy dtypes
(``hil/log/records.py``); a message of another layout is refused. ``read_log`` is that reading,
for any topics (the plots of ``hil/log/plots.py`` use it too).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.errors import ConfigError
from hil.log.records import CDR_HEADER, CYCLE, TRIAL, MessageType
from hil.metrics import SOURCE_TEXT, Source, format_table


@dataclass(frozen=True)
class LoggedTrial:
    """One trial as the log has it (the figures of ``/hil/trial``, the tracker's view)."""

    index: int
    speed: float
    learning: bool
    output: bool
    complete: bool
    max_mm: float
    rms_mm: float
    max_mdeg: float
    rms_mdeg: float
    tracker_max_mm: float = math.nan
    tracker_rms_mm: float = math.nan
    source: Source = Source.NOT_SAID


@dataclass(frozen=True)
class SessionReport:
    path: Path
    metadata: dict[str, str]
    trials: list[LoggedTrial]
    cycles: int


def _records(messages: Iterator[bytes], mtype: MessageType, topic: str) -> np.ndarray:
    """The messages as records; one of an older layout (its fields a prefix of today's, as
    fields are only ever added at the end) gets zeros for the fields it has not got."""
    size = mtype.dtype.itemsize
    older = mtype.prefix_sizes()
    body = bytearray()
    for data in messages:
        if data[:4] != CDR_HEADER or len(data) - 4 not in older:
            raise ConfigError(f"{topic}: a message of {len(data)} bytes is not a {mtype.name} "
                              f"({4 + size} bytes, CDR little endian)")
        body += data[4:] + bytes(size - (len(data) - 4))
    return np.frombuffer(bytes(body), mtype.dtype)


def missing_cycles(cycle: np.ndarray) -> int:
    """Cycles a log lacks, from its ``/hil/cycle`` records' ``cycle`` field (which counts up
    by one): the gaps, and one for every record out of order."""
    steps = np.diff(np.asarray(cycle, dtype=np.int64))
    return int(np.sum(steps[steps > 1] - 1)) + int(np.sum(steps < 1))


def read_log(path: str | Path, topics: Mapping[str, MessageType]
             ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, str]]]:
    """The records of ``topics`` in the session log ``path`` and its metadata.

    Returns:
        (topic → records of its ``MessageType.dtype`` in log-time order, an empty array if the
        topic has no message; metadata record name → its key/value map).

    Raises:
        ConfigError: not a readable MCAP file, or a message of another layout.
    """
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    path = Path(path)
    raw: dict[str, list[bytes]] = {topic: [] for topic in topics}
    times: dict[str, list[int]] = {topic: [] for topic in topics}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            # file order, sorted below: the reader's own log-time merge costs twice the time
            for _, channel, message in reader.iter_messages(topics=list(raw),
                                                            log_time_order=False):
                raw[channel.topic].append(bytes(message.data))
                times[channel.topic].append(message.log_time)
            meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    except (OSError, McapError, ValueError) as exc:
        raise ConfigError(f"{path}: not a readable session log: {exc}") from exc
    records = {}
    for topic, mtype in topics.items():
        try:
            found = _records(iter(raw[topic]), mtype, topic)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from exc
        log_time = np.asarray(times[topic], np.uint64)
        if np.any(log_time[1:] < log_time[:-1]):  # stable: equal times keep the file's order
            found = found[np.argsort(log_time, kind="stable")]
        records[topic] = found
    return records, meta


def read_report(path: str | Path) -> SessionReport:
    """The trials of the session log ``path``; ConfigError if it is not one."""
    path = Path(path)
    records, meta = read_log(path, {"/hil/trial": TRIAL, "/hil/cycle": CYCLE})
    trials, cycles = records["/hil/trial"], records["/hil/cycle"]
    if not trials.size:
        raise ConfigError(f"{path}: no /hil/trial messages: not a session log, or the session "
                          "ended before its first trial did")
    rows = []
    for t in trials:
        mine = cycles[(cycles["trial"] == t["index"]) & (cycles["tracker_valid"] != 0)]
        err = 1e3 * np.linalg.norm(mine["e"], axis=1) if mine.size else np.zeros(0)
        rows.append(LoggedTrial(
            int(t["index"]), float(t["speed"]), bool(t["learning"]), bool(t["output"]),
            bool(t["complete"]), float(t["max_mm"]), float(t["rms_mm"]), float(t["max_mdeg"]),
            float(t["rms_mdeg"]),
            float(err.max()) if err.size else math.nan,
            math.sqrt(float(np.mean(err**2))) if err.size else math.nan,
            Source(int(t["source"]))))
    return SessionReport(path, meta.get("session", {}), rows, int(cycles.size))


def format_report(report: SessionReport) -> str:
    """The table (true TCP where simulated), the tracker's view next to it, and the session."""
    meta = report.metadata
    head = (f"session log {report.path}: plan {meta.get('plan', '?')}, plant "
            f"{meta.get('plant', '?')}, placement {meta.get('placement', '?')}, seed "
            f"{meta.get('seed', '?')}, {report.cycles} cycles, revision "
            f"{meta.get('git_revision', '?')[:12]}")
    sources = {t.source for t in report.trials} - {Source.NOT_SAID}
    if len(sources) == 1:
        said = SOURCE_TEXT[sources.pop()]
    else:  # an older log: its session metadata tells a simulated one
        said = SOURCE_TEXT[Source.TRUTH if meta.get("plant", "real") != "real"
                           else Source.TRACKER]
    lines = [head, f"{said}:", format_table(report.trials), "",
             "the tracker's view (|x_r − x̂| over valid estimates):",
             "trial  ‖e‖∞ (mm)  RMS(e) (mm)"]
    lines += [f"{t.index:5d}  {t.tracker_max_mm:9.3f}  {t.tracker_rms_mm:11.4f}"
              for t in report.trials]
    return "\n".join(lines)
