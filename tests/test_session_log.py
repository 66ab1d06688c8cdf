"""Session logs: records decoded by the public mcap reader, a full ring, a controller killed."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from hil.log.logger import SLOT, SessionLog
from hil.log.records import (
    CYCLE,
    TCP_TRUTH,
    TRACKER_RAW,
    TRIAL,
    MessageType,
    quaternion_wxyz,
)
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
            out.setdefault(channel.topic, []).append(decode(factory, schema, channel, message))
    return out, summary


def decode(factory: DecoderFactory, schema: Any, channel: Any, message: Any) -> Any:
    """A message as its reader sees it: JSON parsed, CDR through mcap_ros2's decoder."""
    if channel.message_encoding == "json":
        return json.loads(message.data)
    decoder = factory.decoder_for(channel.message_encoding, schema)
    assert decoder is not None
    return decoder(message.data)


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
        truth = filled(TCP_TRUTH, k)
        rotation = pin.exp3(np.random.default_rng(k).normal(size=3))
        truth["orientation"] = quaternion_wxyz(rotation)
        slot["truth_position"], slot["truth_rotation"] = truth["position"], rotation.ravel()
        slot["has_truth"] = k % 5 == 0
        written.append((rec.copy(), truth, bool(slot["has_truth"])))
        log.commit()
    sample = filled(TRACKER_RAW, 11)
    assert log.tracker_sample(*(sample[f.name].tolist() for f in TRACKER_RAW.fields))
    trial = filled(TRIAL, 7)
    log.trial(trial, 49_000_000)
    log.event(2_500_000, "fault", "node 3: EMCY 0x8611 (following error)")
    log.metadata("session", {"seed": "5"})
    log.attach("plan.toml", "application/toml", b'name = "x"\n', 0)
    summary = log.close()
    assert summary.error is None and summary.dropped == 0
    viz = [w for w in written if w[0]["cycle"] % 10 == 0]
    expected = {"/hil/cycle": 50, "/sim/tcp_truth": 10, "/hil/trial": 1, "/hil/events": 1,
                "/tracker/raw": 1, "/viz/reference": len(viz),
                "/viz/measured": sum(bool(w[0]["tracker_valid"]) for w in viz),
                "/viz/truth": sum(bool(w[2]) for w in viz)}
    assert summary.messages == {k: v for k, v in expected.items() if v}
    topics, info = read(path)
    for (rec, _, _), got in zip(written, topics["/hil/cycle"], strict=True):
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
    got_sample = topics["/tracker/raw"][0]
    for f in TRACKER_RAW.fields:
        np.testing.assert_array_equal(np.asarray(getattr(got_sample, f.name)), sample[f.name])
    got_trial = topics["/hil/trial"][0]
    assert got_trial.max_mm == trial["max_mm"] and got_trial.index == trial["index"]
    event = topics["/hil/events"][0]
    assert event["level"] == 4 and "EMCY 0x8611" in event["message"]
    assert event["timestamp"] == {"sec": 0, "nsec": 2_500_000}
    assert {c.topic: info.schemas[c.schema_id].name for c in info.channels.values()} == {
        "/hil/cycle": "hil/msg/Cycle", "/sim/tcp_truth": "hil/msg/TcpTruth",
        "/hil/trial": "hil/msg/Trial", "/hil/events": "foxglove.Log", "/sim/faults": "foxglove.Log",
        "/tracker/raw": "hil/msg/TrackerSample", "/drives/status": "hil.DriveStatus",
        **dict.fromkeys(("/viz/reference", "/viz/measured", "/viz/truth"),
                        "foxglove.PoseInFrame")}
    for pose, (_, truth, has) in zip(topics.get("/viz/truth", []),
                                       [w for w in viz if w[2]], strict=True):
        p, q = pose["pose"]["position"], pose["pose"]["orientation"]
        assert [p["x"], p["y"], p["z"]] == truth["position"].tolist()
        assert [q["w"], q["x"], q["y"], q["z"]] == truth["orientation"].tolist()
        assert pose["frame_id"] == "world" and has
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


def test_a_record_is_taken_from_the_ring_byte_for_byte() -> None:
    """The records' alignment gaps too (numpy copies a structured record field by field, which
    would leave them as whatever memory held): a session's log is the same bytes every time."""
    ring = Ring.create(SLOT, 4)
    try:
        for k in range(3):
            index = ring.claim_index()
            assert index is not None
            start = ring.slot_offset(index)
            ring.buffer[start:start + SLOT.itemsize] = bytes([k + 1]) * SLOT.itemsize
            ring.publish()
        taken = ring.take()
        assert [bytes(r.tobytes()) for r in taken] == [bytes([k + 1]) * SLOT.itemsize
                                                       for k in range(3)]
        assert [r["cycle"].tobytes() for r in taken] == [
            bytes([k + 1]) * CYCLE.dtype.itemsize for k in range(3)]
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
    assert summary.statistics.message_count == 3001 + 300  # and /viz/reference at 100 Hz


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_the_readme_documents_every_field() -> None:
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    for mtype in (CYCLE, TCP_TRUTH, TRIAL, TRACKER_RAW):
        for f in mtype.fields:
            kind = f.type + (f"[{f.count}]" if f.count > 1 else "")
            assert f"| `{f.name}` | {kind} |" in text, (mtype.name, f.name)


def test_the_recorder_packs_what_the_fields_mean(tmp_path: Path) -> None:
    """CycleRecorder packs one struct straight into the ring: every field decodes to the value
    given, the error is x_r − x, an invalid estimate is NaN, the rotation a unit quaternion."""
    import pinocchio as pin

    from hil.cycle_record import CycleRecord, TcpPose
    from hil.log.session_log import CycleRecorder

    path = tmp_path / "r.mcap"
    log = SessionLog(path)
    rec = CycleRecorder(log, 10_000)
    rng = np.random.default_rng(3)
    given = []
    for k in range(3):
        arrays = [rng.normal(size=6) for _ in range(6)]
        x_r, x = rng.normal(size=3), rng.normal(size=3)
        rot = pin.exp3(rng.normal(size=3))
        valid = k != 1
        rec.cycle(CycleRecord(10 + k, 5_000_000 * (k + 1), 2, 0.12345 + k * 0.1, 0.1,
                              *arrays, x_r, x if valid else None, k == 2, True, 7, 8,
                              TcpPose(x_r + 1, rot) if k != 2 else None))
        given.append((arrays, x_r, x, rot, valid))
    assert log.close().error is None
    topics, _ = read(path)
    cycles, truth = topics["/hil/cycle"], topics["/sim/tcp_truth"]
    assert len(cycles) == 3 and len(truth) == 2
    for k, (c, (arrays, x_r, x, _, valid)) in enumerate(zip(cycles, given, strict=True)):
        assert (c.cycle, c.t, c.trial, c.lam_dot) == (10 + k, 5_000_000 * (k + 1) * 1e-9, 2, 0.1)
        assert c.path_index == math.floor((0.12345 + k * 0.1) * 10_000 + 0.5)  # as l_k
        for name, value in zip(("q_r", "q", "qd", "command", "u", "e_q"), arrays, strict=True):
            np.testing.assert_array_equal(getattr(c, name), value)
        np.testing.assert_array_equal(c.x_r, x_r)
        if valid:
            np.testing.assert_allclose(c.e, x_r - x, rtol=0, atol=1e-15)
        else:
            assert np.isnan(c.x).all() and np.isnan(c.e).all()
        assert (c.tracker_valid, c.learning, c.output) == (valid, k == 2, True)
        assert (c.overruns, c.missing_tpdos, c.dropped) == (7, 8, 0)
    for t, (_, x_r, _, rot, _) in zip(truth, given, strict=False):
        np.testing.assert_array_equal(t.position, x_r + 1)
        w, xyz = t.orientation[0], np.asarray(t.orientation[1:])
        np.testing.assert_allclose(pin.Quaternion(w, *xyz).toRotationMatrix(), rot, atol=1e-12)


def test_a_log_of_an_older_layout_still_reads(tmp_path: Path) -> None:
    """/hil/trial gained ``source`` at its end: a log written before reads with the field zero
    (not said), a message of no published layout is still refused."""
    from mcap.writer import Writer

    from drivers.errors import ConfigError
    from hil.log.records import CDR_HEADER, TRIAL
    from hil.log.report import read_log
    from hil.metrics import Source

    record = np.zeros((), TRIAL.dtype)
    record["index"], record["max_mm"], record["cycles"] = 3, 1.25, 900
    old = record.tobytes()[:TRIAL.dtype.fields["source"][1]]  # the layout up to `cycles`

    def write_trials(path: Path, *bodies: bytes) -> Path:
        with open(path, "wb") as f:
            writer = Writer(f)
            writer.start()
            schema = writer.register_schema(TRIAL.name, "ros2msg", TRIAL.schema.encode())
            channel = writer.register_channel("/hil/trial", "cdr", schema)
            for body in bodies:
                writer.add_message(channel, log_time=1, data=CDR_HEADER + body, publish_time=1)
            writer.finish()
        return path

    path = write_trials(tmp_path / "old.mcap", old, record.tobytes())
    trials = read_log(path, {"/hil/trial": TRIAL})[0]["/hil/trial"]
    assert trials["index"].tolist() == [3, 3] and trials["max_mm"].tolist() == [1.25, 1.25]
    assert trials["source"].tolist() == [Source.NOT_SAID, Source.NOT_SAID]
    assert TRIAL.prefix_sizes() == {len(old), TRIAL.dtype.itemsize}
    bad = write_trials(tmp_path / "bad.mcap", old[:8])
    with pytest.raises(ConfigError, match="is not a hil/msg/Trial"):
        read_log(bad, {"/hil/trial": TRIAL})
