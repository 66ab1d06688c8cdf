"""Recovering session logs: a killed logger, files cut anywhere, a complete file, refusals."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from drivers.errors import ConfigError
from hil.log.logger import SessionLog
from hil.log.records import TRIAL
from hil.log.recover import Ending, RecoveryReport, format_recovery, recover
from tests.test_session_log import decode

PLAN = b'name = "square"\nspeed = 0.25\n'


def _cycles(log: SessionLog, first: int, n: int) -> None:
    """Cycles first..first+n-1 at 1 ms, with the true TCP pose every 4th cycle."""
    for k in range(first, first + n):
        slot = log.claim()
        assert slot is not None
        slot["cycle"]["cycle"] = k
        slot["cycle"]["t"] = k * 1e-3
        slot["truth_position"] = (k, 0.0, 0.0)
        slot["truth_rotation"] = np.eye(3).ravel()
        slot["has_truth"] = k % 4 == 0
        log.commit()


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except FileNotFoundError:  # the logger has not started yet
        return 0


def _session(log: SessionLog, batches: int) -> int:
    """Metadata, an attachment, then batches of 100 cycles each with a trial and an event,
    each batch flushed to the file (one chunk at least) before the next; the cycles written."""
    log.metadata("session", {"seed": "5", "plan": "square"})
    log.attach("plan.toml", "application/toml", PLAN, 0)
    for b in range(batches):
        _cycles(log, 100 * b, 100)
        trial = np.zeros((), TRIAL.dtype)
        trial["index"] = b
        log.trial(trial, (100 * b + 99) * 1_000_000)
        log.event((100 * b + 50) * 1_000_000, "info", f"batch {b}")
        size, deadline = _size(log.path), time.monotonic() + 30
        while _size(log.path) == size and time.monotonic() < deadline:
            time.sleep(0.01)
        assert _size(log.path) > size, "the logger flushed nothing within 30 s"
    return 100 * batches


def _kill_logger(log: SessionLog) -> None:
    """SIGKILL the logger process itself, then free what the controller side holds."""
    log.kill_logger()


@dataclass
class _Log:
    """A file as the public reader's default, time-ordered read sees it."""

    topics: dict[str, list[Any]]  # decoded messages per topic
    span: tuple[int, int] | tuple[None, None]  # first and last log time, ns
    summary: Any
    attachments: list[Any]
    metadata: list[Any]


def _read(path: Path) -> _Log:
    factory = DecoderFactory()
    topics: dict[str, list[Any]] = {}
    times = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            times.append(message.log_time)
            topics.setdefault(channel.topic, []).append(
                decode(factory, schema, channel, message))
        log = _Log(topics, (times[0], times[-1]) if times else (None, None),
                   reader.get_summary(), list(reader.iter_attachments()),
                   list(reader.iter_metadata()))
    assert times == sorted(times)
    return log


def _default_read(path: Path) -> list[Any] | Exception:
    """The messages of the public reader's default read, or what it raised."""
    try:
        with open(path, "rb") as f:
            return list(make_reader(f).iter_messages(log_time_order=True))
    except Exception as exc:  # any failure is the point here
        return exc


def _check_against_read(report: RecoveryReport, path: Path) -> _Log:
    """``path`` reads back with the public reader, its summary and content as reported."""
    log = _read(path)
    assert (report.start_ns, report.end_ns) == log.span
    assert {t: len(m) for t, m in log.topics.items()} == report.messages
    assert log.summary is not None and log.summary.statistics is not None
    assert log.summary.statistics.message_count == report.total
    assert len(log.attachments) == report.attachments
    assert len(log.metadata) == report.metadata
    return log


def test_a_killed_logger_leaves_a_file_that_recovers_whole(tmp_path: Path) -> None:
    path, dst = tmp_path / "killed.mcap", tmp_path / "recovered.mcap"
    log = SessionLog(path, flush_s=0.05)
    try:
        written = _session(log, 4)
        # wait until the sparse records and a chunk are on disk (a live file recovers too)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            live = recover(path, tmp_path / "live.mcap", overwrite=True)
            if live.metadata and live.attachments and live.messages.get("/hil/cycle"):
                break
            time.sleep(0.05)
        else:
            pytest.fail("the logger flushed nothing within 30 s")
        _cycles(log, written, 500)  # killed while cycles stream in
    finally:
        _kill_logger(log)

    # mcap 1.6.0: without a footer the default read takes the file's last 37 bytes for one
    # and raises (McapError, e.g. RecordLengthLimitExceeded); it never yields a message
    broken = _default_read(path)
    assert isinstance(broken, Exception) or broken == [], broken

    report = recover(path, dst)
    assert not report.had_footer and not report.copied and not report.data_end
    assert report.ending in (Ending.UNFINISHED, Ending.CUT)
    recovered = _check_against_read(report, dst)
    cycles = [m.cycle for m in recovered.topics["/hil/cycle"]]
    assert 0 < len(cycles) <= written + 500
    assert cycles == list(range(len(cycles)))  # a prefix, in order
    truths = [m.cycle for m in recovered.topics["/sim/tcp_truth"]]
    assert truths == [k for k in cycles if k % 4 == 0]
    assert report.start_ns == 0 and report.end_ns is not None
    assert report.end_ns >= (len(cycles) - 1) * 1_000_000
    assert [(a.name, a.media_type, a.data) for a in recovered.attachments] == [
        ("plan.toml", "application/toml", PLAN)]
    assert [(m.name, m.metadata) for m in recovered.metadata] == [
        ("session", {"seed": "5", "plan": "square"})]
    with open(dst, "rb") as f:
        assert make_reader(f).get_header().profile == "ros2"
    text = format_recovery(report)
    assert f"{report.total} messages" in text and "never reached the file" in text


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, int]]:
    """A complete log of several chunks (written with close()) and its messages per topic."""
    path = tmp_path_factory.mktemp("finished") / "finished.mcap"
    log = SessionLog(path, flush_s=0.05)
    _session(log, 5)
    summary = log.close()
    assert summary.error is None
    return path, summary.messages


def _offsets(path: Path) -> tuple[list[int], int]:
    """Cut offsets: both sides of every chunk's start and end and points inside each, plus
    an even spread from the header to the end; and the start of the summary section."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) >= 3
    cuts = set()
    for c in summary.chunk_indexes:
        start, end = c.chunk_start_offset, c.chunk_start_offset + c.chunk_length
        cuts |= {start - 1, start, start + 1, start + 9, start + 30, (start + end) // 2,
                 end - 1, end, end + 1, end + c.message_index_length}
    size = path.stat().st_size
    cuts |= set(range(40, size, max(1, size // 40)))
    summary_start = max(c.chunk_start_offset + c.chunk_length + c.message_index_length
                        for c in summary.chunk_indexes)
    return sorted(c for c in cuts if 8 < c < size), summary_start


def test_a_cut_anywhere_never_raises_and_recovers_a_growing_prefix(
        tmp_path: Path, finished: tuple[Path, dict[str, int]]) -> None:
    src, messages = finished
    data = src.read_bytes()
    total = sum(messages.values())
    cuts, data_end = _offsets(src)
    previous = 0
    for cut in cuts:
        part, dst = tmp_path / f"cut{cut}.mcap", tmp_path / f"rec{cut}.mcap"
        part.write_bytes(data[:cut])
        report = recover(part, dst)
        assert not report.had_footer and report.size == cut
        assert previous <= report.total <= total, cut
        assert 0 <= report.lost_bytes < cut
        if report.ending is Ending.CUT:
            assert report.lost_bytes > 0
        if cut > data_end:
            assert report.total == total  # the data section is whole
        _check_against_read(report, dst)
        assert format_recovery(report)
        previous = report.total
        part.unlink()
        dst.unlink()
    assert previous == total


def test_a_cut_chunk_is_reported_with_its_time_span(
        tmp_path: Path, finished: tuple[Path, dict[str, int]]) -> None:
    src, _ = finished
    with open(src, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    last = max(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    cut = last.chunk_start_offset + last.chunk_length // 2
    part = tmp_path / "cut.mcap"
    part.write_bytes(src.read_bytes()[:cut])
    report = recover(part, tmp_path / "rec.mcap")
    assert report.ending is Ending.CUT
    assert report.lost_bytes == cut - last.chunk_start_offset
    assert report.lost_chunk == (last.message_start_time, last.message_end_time)
    assert "cut chunk" in format_recovery(report)


def test_corrupt_bytes_and_a_zeroed_tail_end_the_recovered_part(
        tmp_path: Path, finished: tuple[Path, dict[str, int]]) -> None:
    src, messages = finished
    data = src.read_bytes()
    with open(src, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    second = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[1]
    middle = second.chunk_start_offset + second.chunk_length // 2
    flipped = bytearray(data)
    flipped[middle] ^= 0xFF
    zeroed = data[:middle] + bytes(len(data) - middle)  # power loss: allocated, not written
    for name, content in (("flipped", bytes(flipped)), ("zeroed", zeroed)):
        part = tmp_path / f"{name}.mcap"
        part.write_bytes(content)
        report = recover(part, tmp_path / f"{name}-rec.mcap")
        assert report.ending is Ending.CORRUPT, report.detail
        assert report.lost_bytes == len(data) - second.chunk_start_offset
        assert 0 < report.total < sum(messages.values())
        assert report.lost_chunk == (second.message_start_time, second.message_end_time)
        _check_against_read(report, tmp_path / f"{name}-rec.mcap")


def test_a_bad_attachment_crc_or_summary_crc_is_corruption(
        tmp_path: Path, finished: tuple[Path, dict[str, int]]) -> None:
    """The stream reader skips attachment CRCs and never reads the summary CRC: both are
    checked here. A bad summary loses nothing (the file is rewritten, not copied)."""
    src, messages = finished
    data = src.read_bytes()
    attachment = bytearray(data)
    attachment[data.index(PLAN)] ^= 0x01
    part = tmp_path / "attachment.mcap"
    part.write_bytes(bytes(attachment))
    report = recover(part, tmp_path / "attachment-rec.mcap")
    assert report.ending is Ending.CORRUPT and "CRC" in report.detail
    assert report.attachments == 0 and report.total < sum(messages.values())

    summary = bytearray(data)
    summary[-12] ^= 0x01  # the footer's summary_crc (then the 8-byte magic)
    part = tmp_path / "summary.mcap"
    part.write_bytes(bytes(summary))
    report = recover(part, tmp_path / "summary-rec.mcap")
    assert report.ending is Ending.CORRUPT and not report.had_footer and not report.copied
    assert report.data_end and report.messages == messages and report.attachments == 1
    _check_against_read(report, tmp_path / "summary-rec.mcap")


def test_a_complete_file_is_copied_and_reported_complete(
        tmp_path: Path, finished: tuple[Path, dict[str, int]]) -> None:
    src, messages = finished
    dst = tmp_path / "copy.mcap"
    report = recover(src, dst)
    assert report.had_footer and report.copied and report.data_end
    assert report.ending is Ending.COMPLETE and report.lost_bytes == 0
    assert report.messages == messages
    assert dst.read_bytes() == src.read_bytes()
    assert "copied as it is" in format_recovery(report)


def test_refusals(tmp_path: Path, finished: tuple[Path, dict[str, int]]) -> None:
    src, _ = finished
    text = tmp_path / "notes.mcap"
    text.write_text("not an mcap file at all\n")
    with pytest.raises(ConfigError, match=r"notes\.mcap: not an MCAP file \(bad magic\)"):
        recover(text, tmp_path / "out.mcap")
    with pytest.raises(ConfigError, match=r"missing\.mcap: no such file"):
        recover(tmp_path / "missing.mcap", tmp_path / "out.mcap")
    with pytest.raises(ConfigError, match="cannot be the file it recovers"):
        recover(src, src)
    os.symlink(src, tmp_path / "link.mcap")
    with pytest.raises(ConfigError, match="cannot be the file it recovers"):
        recover(src, tmp_path / "link.mcap", overwrite=True)
    existing = tmp_path / "existing.mcap"
    existing.write_bytes(b"keep me")
    with pytest.raises(ConfigError, match=r"existing\.mcap: exists"):
        recover(src, existing)
    assert existing.read_bytes() == b"keep me"
    with pytest.raises(ConfigError, match="its folder does not exist"):
        recover(src, tmp_path / "nowhere" / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "existing.mcap", "link.mcap", "notes.mcap"]  # no temporary file left
    recover(src, existing, overwrite=True)
    assert existing.read_bytes() == src.read_bytes()
