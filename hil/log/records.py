"""The per-cycle records of a session log: one field list, two views of it.

Each message type is a flat list of fields (name, ROS 2 primitive type, array length, comment).
From that one list come the ``ros2msg`` schema text that Foxglove and ``mcap_ros2`` decode, and a
numpy structured dtype whose bytes ARE the message's CDR body (little endian, every primitive
aligned to its size from the start of the body, fixed-size arrays without a length; XCDR1 as
ROS 2 writes it). The logger process makes records of that dtype of what the control cycle
copied into its ring (``hil/log/cycle_slot.py``), prepends the 4-byte encapsulation header and
writes them: no encoding on the control thread.

Field names are the session-log contract (README, "Session logs"): add fields at the end.
Units are SI: s, rad, rad/s, m, N·m.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

#: CDR encapsulation header: CDR_LE, no options.
CDR_HEADER = b"\x00\x01\x00\x00"

_NUMPY = {"float64": "<f8", "float32": "<f4", "uint64": "<u8", "int64": "<i8", "uint32": "<u4",
          "int32": "<i4", "uint16": "<u2", "int16": "<i2", "uint8": "u1", "bool": "u1"}


@dataclass(frozen=True)
class Field:
    name: str
    type: str  # a ROS 2 primitive: float64, uint32, bool, ...
    count: int = 1  # > 1: a fixed-size array
    doc: str = ""


@dataclass(frozen=True)
class MessageType:
    """A flat message: its ROS 2 name (``package/msg/Name``), doc and fields. ``first``: the
    number of fields its first published layout had (0: all of them): a reader accepts every
    layout since (fields are only ever added at the end)."""

    name: str
    doc: str
    fields: tuple[Field, ...]
    first: int = 0

    @property
    def schema(self) -> str:
        """The ``.msg`` text (ros2msg schema encoding)."""
        lines = [f"# {line}" for line in self.doc.splitlines()]
        for f in self.fields:
            array = f"[{f.count}]" if f.count > 1 else ""
            lines.append(f"{f.type}{array} {f.name}" + (f"  # {f.doc}" if f.doc else ""))
        return "\n".join(lines) + "\n"

    def prefix_sizes(self) -> set[int]:
        """The sizes of the bodies of every published layout, today's and the older ones (the
        body up to the end of each field from the ``first`` on)."""
        fields = self.dtype.fields
        assert fields is not None
        start = self.first or len(self.fields)
        return {fields[f.name][1] + np.dtype(_NUMPY[f.type]).itemsize * f.count
                for f in self.fields[start - 1:]}

    @cached_property
    def dtype(self) -> np.dtype:
        """numpy dtype laid out as the CDR body (offsets aligned as CDR aligns them)."""
        names, formats, offsets = [], [], []
        offset = 0
        for f in self.fields:
            size = np.dtype(_NUMPY[f.type]).itemsize
            offset = -(-offset // size) * size
            names.append(f.name)
            formats.append((_NUMPY[f.type], (f.count,)) if f.count > 1 else _NUMPY[f.type])
            offsets.append(offset)
            offset += size * f.count
        return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                         "itemsize": offset})


CYCLE = MessageType("hil/msg/Cycle", "/hil/cycle: one control cycle of a session (SI units).", (
    Field("cycle", "uint64", doc="cycle count since the drives were configured"),
    Field("t", "float64", doc="s, controller clock (also the log time)"),
    Field("trial", "int32",
          doc="trial; −1 calibration, −2 enabling, −3 quick stop, −4 move to start"),
    Field("path_index", "uint32", doc="l_k = round(λ·N)"),
    Field("lam", "float64", doc="path parameter λ"),
    Field("lam_dot", "float64", doc="λ̇, trials/s"),
    Field("q_r", "float64", 6, "reference joint angles incl. calibration offsets, rad"),
    Field("q", "float64", 6, "measured joint angles (motor encoders, link side), rad"),
    Field("qd", "float64", 6, "measured joint speeds, rad/s"),
    Field("command", "float64", 6, "torque N·m (placement controller) or setpoint rad (drive)"),
    Field("u", "float64", 6, "ILC output, rad"),
    Field("e_q", "float64", 6, "joint error the ILC learns from, rad"),
    Field("x_r", "float64", 3, "reference TCP position, m"),
    Field("x", "float64", 3, "tracker estimate of the TCP position, m (NaN if invalid)"),
    Field("e", "float64", 3, "x_r − x, m (NaN if invalid)"),
    Field("tracker_valid", "bool", doc="the tracker estimate of this cycle is valid"),
    Field("learning", "bool", doc="the ILC updated its table this cycle"),
    Field("output", "bool", doc="the ILC output was applied"),
    Field("overruns", "uint32", doc="real-time overruns so far"),
    Field("missing_tpdos", "uint32", doc="TPDOs missing so far"),
    Field("dropped", "uint32", doc="cycle records the logger lost so far (ring full)"),
))

TCP_TRUTH = MessageType("hil/msg/TcpTruth", "/sim/tcp_truth: the plant's true TCP pose.", (
    Field("cycle", "uint64", doc="the /hil/cycle record of the same cycle"),
    Field("position", "float64", 3, "m, world frame"),
    Field("orientation", "float64", 4, "unit quaternion (w, x, y, z)"),
))

TRACKER_RAW = MessageType("hil/msg/TrackerSample",
                          "/tracker/raw: every tracker sample as it arrived.", (
    Field("t_device", "int64", doc="measurement time in the tracker's clock, ns"),
    Field("t_arrival", "int64", doc="arrival, controller clock (the log time), ns"),
    Field("sender_id", "uint32", doc="the datagram's sender id"),
    Field("sequence", "uint32", doc="the datagram's sequence number"),
    Field("position", "float64", 3, "m, tracker frame"),
    Field("sigma", "float64", 3, "a-priori standard deviations, m"),
    Field("status", "uint32", doc="status bits of wire format v1 (VALID = 1, ...)"),
))

TRIAL = MessageType("hil/msg/Trial", "/hil/trial: one trial's figures (Table II columns).", (
    Field("index", "int32", doc="trial index"),
    Field("speed", "float64", doc="λ̇, trials/s"),
    Field("learning", "bool", doc="the ILC learned in this trial"),
    Field("output", "bool", doc="the ILC output was applied"),
    Field("complete", "bool", doc="the whole path was run"),
    Field("max_mm", "float64", doc="max position error, mm"),
    Field("rms_mm", "float64", doc="RMS position error, mm"),
    Field("max_mdeg", "float64", doc="max orientation error, 1e-3 deg"),
    Field("rms_mdeg", "float64", doc="RMS orientation error, 1e-3 deg"),
    Field("cycles", "uint32", doc="cycles the figures are over"),
    Field("source", "uint8", doc="what the figures are on: 1 the plant's true TCP (simulated), "
                                 "2 the tracker's position and the encoders' orientation (a rig "
                                 "without ground truth); 0 a log from before this field"),
), first=10)

#: foxglove.Log as JSON (the schema Foxglove's log panel reads); levels 1..5 DEBUG..FATAL.
LOG_SCHEMA = """{"title": "foxglove.Log", "type": "object", "properties": {
 "timestamp": {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
   "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}},
 "level": {"type": "integer", "minimum": 0, "maximum": 5},
 "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"},
 "line": {"type": "integer", "minimum": 0}}}"""


_STRUCT = {"float64": "d", "float32": "f", "uint64": "Q", "int64": "q", "uint32": "I",
           "int32": "i", "uint16": "H", "int16": "h", "uint8": "B", "bool": "?"}


def struct_format(mtype: MessageType) -> str:
    """The ``struct`` format (no byte-order prefix) of ``mtype.dtype``'s bytes, padding
    included: packing a record's values with it gives the same bytes as filling the record."""
    fields = mtype.dtype.fields
    assert fields is not None
    out, pos = [], 0
    for f in mtype.fields:
        offset = fields[f.name][1]
        out.append("x" * (offset - pos) + _STRUCT[f.type] * f.count)
        pos = offset + np.dtype(_NUMPY[f.type]).itemsize * f.count
    return "".join(out)


#: /drives/status, JSON: one message per change of a drive's CiA 402 state.
DRIVE_STATUS_SCHEMA = """{"title": "hil.DriveStatus", "type": "object", "properties": {
 "node": {"type": "integer", "description": "CANopen node id"},
 "axis": {"type": "string"},
 "state": {"type": "string", "description": "CiA 402 state, or UNKNOWN"},
 "fault": {"type": "boolean"}}}"""


#: foxglove.PoseInFrame as JSON: the poses Foxglove's 3D panel draws (``/viz/*``).
POSE_SCHEMA = """{"title": "foxglove.PoseInFrame", "type": "object", "properties": {
 "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
   "nsec": {"type": "integer"}}},
 "frame_id": {"type": "string"},
 "pose": {"type": "object", "properties": {
   "position": {"type": "object", "properties": {"x": {"type": "number"},
     "y": {"type": "number"}, "z": {"type": "number"}}},
   "orientation": {"type": "object", "properties": {"x": {"type": "number"},
     "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}}}}}}}"""


def pose_json(time_ns: int, position: Iterable[float] | np.ndarray,
              orientation: Iterable[float] | np.ndarray = (1.0, 0.0, 0.0, 0.0)) -> bytes:
    """A foxglove.PoseInFrame in the base frame ``world``; orientation (w, x, y, z)."""
    sec, nsec = divmod(int(time_ns), 1_000_000_000)
    w, x, y, z = (float(v) for v in orientation)
    p = [float(v) for v in position]
    return json.dumps({"timestamp": {"sec": sec, "nsec": nsec}, "frame_id": "world",
                       "pose": {"position": {"x": p[0], "y": p[1], "z": p[2]},
                                "orientation": {"x": x, "y": y, "z": z, "w": w}}}).encode()


def quaternion_wxyz(r: np.ndarray) -> tuple[float, float, float, float]:
    """The unit quaternion (w, x, y, z), w ≥ 0, of a rotation matrix (3, 3) (Shepperd)."""
    m = [[float(v) for v in row] for row in r]
    trace = m[0][0] + m[1][1] + m[2][2]
    if trace > 0:
        s = math.sqrt(trace + 1.0) * 2
        q = (0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s)
    elif m[0][0] > m[1][1] and m[0][0] > m[2][2]:
        s = math.sqrt(1.0 + m[0][0] - m[1][1] - m[2][2]) * 2
        q = ((m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s)
    elif m[1][1] > m[2][2]:
        s = math.sqrt(1.0 + m[1][1] - m[0][0] - m[2][2]) * 2
        q = ((m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s)
    else:
        s = math.sqrt(1.0 + m[2][2] - m[0][0] - m[1][1]) * 2
        q = ((m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s)
    return q if q[0] >= 0 else (-q[0], -q[1], -q[2], -q[3])


def cdr(record: np.void | np.ndarray) -> bytes:
    """The CDR message of a record (or of a one-element array) of a ``MessageType.dtype``."""
    return CDR_HEADER + record.tobytes()
