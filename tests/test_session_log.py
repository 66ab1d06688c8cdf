"""Session logs: records decoded by the public mcap reader, a full ring, a controller killed."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from hil.log.logger import SLOT, SessionLog
from hil.log.records import CYCLE, TCP_TRUTH, TRIAL, MessageType
from hil.log.ring import Ring


def filled(mtype: MessageType, seed: int) -> np.ndarray:
    """A record with a distinct value in every field (bools alternate)."""
    rec = np.zeros((), mtype.dtype)
    rng = np.random.default_rng(seed)
    for f in mtype.fields:
        if f.type == "bool":
            rec[f.name] = seed % 2
        elif f.type.startswith("float"):
            rec[f.name] = rng.normal(size=f.count) if f.count > 1 else rng.normal()
        else:
            rec[f.name] = rng.integers(0, 1000, size=f.count) if f.count > 1 else \
                rng.integers(0, 1000)
    return rec


def read(path: Path) -> tuple[dict[str, list[Any]], Any]:
    """Messages per topic (ROS 2 ones decoded by mcap_ros2, JSON ones parsed), the summary."""
    out: dict[str, list[Any]] = {}
    factory = DecoderFactory()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if channel.message_encoding == "json":
                value = json.loads(message.data)
            else:
                decoder = factory.decoder_for(channel.message_encoding, schema)
                assert decoder is not None
                value = decoder(message.data)
            out.setdefault(channel.topic, []).append(value)
    return out, summary


def test_every_field_round_trips_through_the_public_reader(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    log = SessionLog(path)
    written = []
    for k in range(50):
        slot = log.claim()
        assert slot is not None
        rec = filled(CYCLE, k)
        rec["t"] = k * 1e-3
        slot["cycle"] = rec
        slot["truth"] = filled(TCP_TRUTH, k)
        slot["has_truth"] = k % 5 == 0
        written.append((rec.copy(), slot["truth"].copy()))
        log.commit()
    trial = filled(TRIAL, 7)
    log.trial(trial, 49_000_000)
    log.event(2_500_000, "fault", "node 3: EMCY 0x8611 (following error)")
    log.metadata("session", {"seed": "5"})
    log.attach("plan.toml", "application/toml", b'name = "x"\n', 0)
    summary = log.close()
    assert summary.error is None and summary.dropped == 0
    assert summary.messages == {"/hil/cycle": 50, "/sim/tcp_truth": 10, "/hil/trial": 1,
                                "/hil/events": 1}
    topics, info = read(path)
    for (rec, _), got in zip(written, topics["/hil/cycle"], strict=True):
        for f in CYCLE.fields:
            expect = rec[f.name]
            value = getattr(got, f.name)
            if f.name == "dropped":
                continue  # set by the log itself
            if f.type == "bool":
                assert value == bool(expect), f.name
            else:
                np.testing.assert_array_equal(np.asarray(value), expect, err_msg=f.name)
    truths = [w[1] for w in written[::5]]
    for truth, got in zip(truths, topics["/sim/tcp_truth"], strict=True):
        np.testing.assert_array_equal(got.position, truth["position"])
        np.testing.assert_array_equal(got.orientation, truth["orientation"])
    got_trial = topics["/hil/trial"][0]
    assert got_trial.max_mm == trial["max_mm"] and got_trial.index == trial["index"]
    event = topics["/hil/events"][0]
    assert event["level"] == 4 and "EMCY 0x8611" in event["message"]
    assert event["timestamp"] == {"sec": 0, "nsec": 2_500_000}
    assert {c.topic: info.schemas[c.schema_id].name for c in info.channels.values()} == {
        "/hil/cycle": "hil/msg/Cycle", "/sim/tcp_truth": "hil/msg/TcpTruth",
        "/hil/trial": "hil/msg/Trial", "/hil/events": "foxglove.Log"}
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert [(a.name, a.data) for a in reader.iter_attachments()] == [
            ("plan.toml", b'name = "x"\n')]
        assert [dict(m.metadata) for m in reader.iter_metadata()] == [{"seed": "5"}]


def test_a_full_ring_drops_and_counts_never_blocks() -> None:
    ring = Ring.create(SLOT, 4)
    try:
        for k in range(6):
            slot = ring.claim()
            if slot is not None:
                slot["cycle"]["cycle"] = k
                ring.publish()
        assert ring.dropped == 2
        assert ring.take()["cycle"]["cycle"].tolist() == [0, 1, 2, 3]
        assert ring.claim() is not None  # room again
    finally:
        ring.release()


KILLED = textwrap.dedent("""
    import os, signal, sys, time
    from hil.log.logger import SessionLog
    log = SessionLog(sys.argv[1], flush_s=0.2)
    print(log._process.pid, flush=True)
    for k in range(3000):
        slot = log.claim()
        slot["cycle"]["cycle"] = k
        slot["cycle"]["t"] = k * 1e-3
        log.commit()
        time.sleep(0.0005)
    log.event(1_000_000_000, "stop", "about to be killed")
    time.sleep(0.5)
    os.kill(os.getpid(), signal.SIGKILL)
""")


def test_a_killed_controller_leaves_a_complete_indexed_file(tmp_path: Path) -> None:
    """SIGKILL of the controller: the logger sees its stdin end, drains the ring and finishes
    the file (summary and indexes), so the default time-ordered read returns everything."""
    path = tmp_path / "killed.mcap"
    proc = subprocess.run([sys.executable, "-c", KILLED, str(path)], capture_output=True,
                          text=True, timeout=120, cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == -9, proc.stderr
    logger = int(proc.stdout.split()[0])
    deadline = time.monotonic() + 30
    while _running(logger) and time.monotonic() < deadline:
        time.sleep(0.05)
    if _running(logger):
        os.kill(logger, 9)
        pytest.fail("the orphaned logger did not finish within 30 s")
    topics, summary = read(path)
    assert [m.cycle for m in topics["/hil/cycle"]] == list(range(3000))
    assert topics["/hil/events"][0]["message"] == "about to be killed"
    assert summary.statistics.message_count == 3001


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_the_readme_documents_every_field() -> None:
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    for mtype in (CYCLE, TCP_TRUTH, TRIAL):
        for f in mtype.fields:
            kind = f.type + (f"[{f.count}]" if f.count > 1 else "")
            assert f"| `{f.name}` | {kind} |" in text, (mtype.name, f.name)
