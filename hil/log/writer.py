"""The logger process: ``python -m hil.log.writer RING TRACKER_RING CAPACITY FILE FLUSH_S [LIVE]``.

Started by ``hil.log.logger.SessionLog``. It attaches to the session's shared-memory rings,
reads sparse frames (``hil.log.logger.frame``) from stdin on a thread, and writes the MCAP file:
zstd chunks, message indexes and statistics, a flush with fsync at least every FLUSH_S seconds.
It ends on a "finish" frame once the ring is closed and drained, or when stdin ends (the
controller died): then it drains the ring and finishes the file all the same. The last line on
stdout is a JSON summary: messages per topic and the error, if any.
"""

from __future__ import annotations

import json
import os
import queue
import sys
import threading
import time
from typing import Any, BinaryIO

import numpy as np
from mcap.writer import CompressionType, Writer

from hil.log.cycle_slot import SLOT, cycle_records
from hil.log.live import ChannelSpec, LiveView
from hil.log.logger import TRACKER_SLOT
from hil.log.records import (
    CDR_HEADER,
    CYCLE,
    DRIVE_STATUS_SCHEMA,
    LOG_SCHEMA,
    POSE_SCHEMA,
    TCP_TRUTH,
    TRACKER_RAW,
    TRIAL,
    cdr,
    pose_json,
    quaternion_wxyz,
)
from hil.log.ring import Ring

_EOF = {"kind": "eof"}
#: Poses for Foxglove's 3D panel, every VIZ_EVERY-th cycle: the reference TCP, the tracker's
#: estimate and (simulated sessions) the true TCP with its orientation.
VIZ_TOPICS = ("/viz/reference", "/viz/measured", "/viz/truth")
VIZ_EVERY = 10
#: The logger drains the rings every POLL_S (s), at most BATCH records of each at a time: ~20
#: cycles a batch, so that it wakes 50 times a second, not once every cycle or two.
POLL_S = 0.02
BATCH = 4096
#: How long the logger waits at its end for stdin to end (s).
READER_JOIN_S = 5.0


def read_frames(stream: BinaryIO, out: queue.SimpleQueue[tuple[dict[str, Any], bytes]]) -> None:
    """Frames from ``stream`` into ``out`` until it ends (then an "eof" frame)."""
    while len(lengths := stream.read(8)) == 8:
        head_len, payload_len = (int.from_bytes(lengths[i:i + 4], "little") for i in (0, 4))
        head = json.loads(stream.read(head_len))
        out.put((head, stream.read(payload_len)))
    out.put((_EOF, b""))


def channel_specs() -> list[ChannelSpec]:
    """Every topic of a session log: (topic, schema name, schema encoding, schema, encoding)."""
    ros2 = [(topic, m.name, "ros2msg", m.schema, "cdr") for topic, m in
            (("/hil/cycle", CYCLE), ("/sim/tcp_truth", TCP_TRUTH), ("/hil/trial", TRIAL),
             ("/tracker/raw", TRACKER_RAW))]
    json_topics = [("/hil/events", "foxglove.Log", LOG_SCHEMA),
                   ("/sim/faults", "foxglove.Log", LOG_SCHEMA),
                   ("/drives/status", "hil.DriveStatus", DRIVE_STATUS_SCHEMA)]
    json_topics += [(topic, "foxglove.PoseInFrame", POSE_SCHEMA) for topic in VIZ_TOPICS]
    return ros2 + [(topic, name, "jsonschema", schema, "json")
                   for topic, name, schema in json_topics]


class _Log:
    """The MCAP file and its channels (and the live view, if any)."""

    def __init__(self, stream: BinaryIO, live: LiveView | None = None) -> None:
        self.writer = Writer(stream, chunk_size=4 * 1024 * 1024,
                             compression=CompressionType.ZSTD)
        self.writer.start(profile="ros2", library="hil-bridge")
        self.channels: dict[str, int] = {}
        schemas: dict[str, int] = {}
        for topic, name, schema_encoding, schema, encoding in channel_specs():
            if name not in schemas:
                schemas[name] = self.writer.register_schema(name, schema_encoding,
                                                            schema.encode())
            self.channels[topic] = self.writer.register_channel(topic, encoding, schemas[name])
        self.live = live
        self.sequence = dict.fromkeys(self.channels, 0)
        self.messages: dict[str, int] = {}

    def add(self, topic: str, data: bytes, time_ns: int) -> None:
        self.writer.add_message(self.channels[topic], log_time=time_ns, data=data,
                                publish_time=time_ns, sequence=self.sequence[topic])
        self.sequence[topic] += 1
        self.messages[topic] = self.messages.get(topic, 0) + 1
        if self.live is not None:
            self.live.log(topic, data, time_ns)

    def slots(self, slots: np.ndarray) -> None:
        """The messages of cycle slots (n,) ``SLOT``, per cycle in this order: /hil/cycle,
        /sim/tcp_truth, and every VIZ_EVERY-th cycle the 3D view's poses."""
        if slots.size == 0:
            return
        records = cycle_records(slots)
        size = CYCLE.dtype.itemsize
        bodies = records.tobytes()
        has_truth = slots["has_truth"] != 0
        truths = self._truths(records[has_truth], slots[has_truth])
        truth_size = TCP_TRUTH.dtype.itemsize
        truth_bodies = truths.tobytes()
        j = 0  # the next truth
        for i, (t, number, valid, has) in enumerate(zip(
                records["t"].tolist(), records["cycle"].tolist(),
                records["tracker_valid"].tolist(), has_truth.tolist(), strict=True)):
            t_ns = round(t * 1e9)
            self.add("/hil/cycle", CDR_HEADER + bodies[i * size:(i + 1) * size], t_ns)
            if has:
                self.add("/sim/tcp_truth",
                         CDR_HEADER + truth_bodies[j * truth_size:(j + 1) * truth_size], t_ns)
            if number % VIZ_EVERY == 0:  # the 3D view, at 100 Hz
                self.add("/viz/reference", pose_json(t_ns, records[i]["x_r"]), t_ns)
                if valid:
                    self.add("/viz/measured", pose_json(t_ns, records[i]["x"]), t_ns)
                if has:
                    self.add("/viz/truth", pose_json(t_ns, truths[j]["position"],
                                                     truths[j]["orientation"]), t_ns)
            j += has

    @staticmethod
    def _truths(records: np.ndarray, slots: np.ndarray) -> np.ndarray:
        """The ``/sim/tcp_truth`` records of ``slots`` that each hold a truth, whose
        ``/hil/cycle`` records are ``records``."""
        truths = np.zeros(slots.size, TCP_TRUTH.dtype)
        truths["cycle"] = records["cycle"]
        truths["position"] = slots["truth_position"]
        orientation = truths["orientation"]
        for j, rotation in enumerate(slots["truth_rotation"].reshape(-1, 3, 3)):
            orientation[j] = quaternion_wxyz(rotation)
        return truths

    def samples(self, samples: np.ndarray) -> None:
        for sample in samples:
            self.add("/tracker/raw", cdr(sample), int(sample["t_arrival"]))

    def sparse(self, head: dict[str, Any], payload: bytes) -> None:
        kind = head["kind"]
        if kind == "message":
            self.add(head["topic"], payload, head["time_ns"])
        elif kind == "metadata":
            self.writer.add_metadata(head["name"], head["data"])
        elif kind == "attach":
            self.writer.add_attachment(create_time=time.time_ns(), log_time=head["time_ns"],
                                       name=head["name"], media_type=head["media_type"],
                                       data=payload)


def write(ring: Ring, tracker: Ring, path: str, flush_s: float,
          inbox: queue.SimpleQueue[Any], live: LiveView | None = None) -> dict[str, int]:
    """Write the file until finished or stdin ends; the messages per topic."""
    with open(path, "wb") as stream:
        log = _Log(stream, live)
        finished = ended = False
        last_flush = time.monotonic()
        while True:
            taken = ring.take(BATCH)
            log.slots(taken)
            log.samples(tracker.take(BATCH))
            while not inbox.empty():
                head, payload = inbox.get()
                finished |= head["kind"] == "finish"
                ended |= head["kind"] == "eof"
                log.sparse(head, payload)
            if time.monotonic() - last_flush >= flush_s:
                log.writer.flush()
                os.fsync(stream.fileno())
                last_flush = time.monotonic()
            if (finished and ring.closed) or ended:
                log.slots(ring.take())
                log.samples(tracker.take())
                break
            if taken.size < BATCH:  # drained: let the next batch gather
                time.sleep(POLL_S)
        log.writer.finish()
        stream.flush()
        os.fsync(stream.fileno())
    return log.messages


def main(argv: list[str]) -> int:
    ring_name, tracker_name, capacity = argv[0], argv[1], int(argv[2])
    path, flush_s = argv[3], float(argv[4])
    live_at = argv[5] if len(argv) > 5 else ""  # HOST:PORT of the live view, or empty
    messages: dict[str, int] = {}
    error = None
    inbox: queue.SimpleQueue[Any] = queue.SimpleQueue()
    reader = threading.Thread(target=read_frames, args=(sys.stdin.buffer, inbox), daemon=True)
    reader.start()
    live = None
    try:
        if live_at:
            host, _, port = live_at.rpartition(":")
            live = LiveView(host, int(port), channel_specs())
        ring = Ring.attach(ring_name, SLOT, capacity)
        tracker = Ring.attach(tracker_name, TRACKER_SLOT, capacity)
        try:
            messages = write(ring, tracker, path, flush_s, inbox, live)
        finally:
            ring.release()
            tracker.release()
            if live is not None:
                live.stop()
    except Exception as exc:  # the reason goes back to the controller
        error = f"{type(exc).__name__}: {exc}"
    print(json.dumps({"messages": messages, "error": error}), flush=True)
    # the controller closes the pipe right after "finish": a reader still blocked in its read
    # at the interpreter's shutdown would abort it
    reader.join(READER_JOIN_S)
    return 0 if error is None else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
