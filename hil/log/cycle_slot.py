"""A slot of the session log's cycle ring, and the records the logger makes of it.

A slot is filled one of two ways:

- by the control cycle (``hil.log.session_log.CycleRecorder``), which only copies the cycle's
  values: its float64 arrays into ``values`` and the truth into ``truth_position`` and
  ``truth_rotation`` (:data:`COPIED` float64 in a row), its integers and flags with one
  ``struct.pack_into`` (:data:`SCALARS`, ``encode`` set). The logger makes the ``/hil/cycle``
  record of them (:func:`cycle_records`): t from the time in ns, l_k from λ and N, e = x_r − x;
- or by a caller that fills the ``cycle`` record itself (``SessionLog.claim``; ``encode``
  clear), which the logger writes as it is, byte for byte.

``truth_position`` (m), ``truth_rotation`` (3 × 3, row-major) and ``has_truth`` are the same
fields either way: the logger makes the quaternion of ``/sim/tcp_truth`` of them.
Why the cycle does no encoding: docs/log-nothing-written-on-the-cycle.md.
"""

from __future__ import annotations

import struct

import numpy as np

from hil.log.records import CYCLE, Field, MessageType, struct_format

#: The arrays of a ``/hil/cycle`` record the cycle copies into ``values``, in order (all of
#: ``CYCLE``'s arrays but e, which the logger computes).
VALUES = ("q_r", "q", "qd", "command", "u", "e_q", "x_r", "x")

#: The slot's scalars, after its arrays, packed by the cycle with one ``struct``
#: (:data:`SCALARS`). Laid out as a message body (each field aligned to its size).
SCALAR_FIELDS = MessageType("hil/slot/CycleScalars", "The cycle's scalars, as given.", (
    Field("has_truth", "bool", doc="truth_position and truth_rotation hold this cycle's pose"),
    Field("encode", "bool", doc="the logger makes `cycle` of these fields and `values`"),
    Field("tracker_valid", "bool"),
    Field("learning", "bool"),
    Field("output", "bool"),
    Field("number", "uint64", doc="the cycle count"),
    Field("time_ns", "int64", doc="the controller's time of the cycle, ns"),
    Field("lam", "float64"),
    Field("lam_dot", "float64"),
    Field("trial", "int32"),
    Field("intervals", "uint32", doc="N, the path's intervals: l_k = round(λ·N) mod N"),
    Field("overruns", "uint32"),
    Field("missing", "uint32"),
    Field("dropped", "uint32", doc="records the ring dropped before this one"),
))
#: Packs the scalars in :data:`SCALAR_FIELDS` order at ``slot offset + SCALARS_AT``.
SCALARS = struct.Struct("<" + struct_format(SCALAR_FIELDS))


def _slot_dtype() -> tuple[np.dtype, int, int]:
    cycle = CYCLE.dtype
    fields = cycle.fields
    assert fields is not None
    count = sum(fields[name][0].itemsize // 8 for name in VALUES)
    values_at = cycle.itemsize  # a multiple of 8, as every CDR body with a float64 in it
    truth_at = values_at + 8 * count
    scalars_at = truth_at + 8 * 12
    scalars = SCALAR_FIELDS.dtype
    scalar_fields = scalars.fields
    assert scalar_fields is not None
    names = ["cycle", "values", "truth_position", "truth_rotation", *scalar_fields]
    formats = [cycle, ("<f8", (count,)), ("<f8", (3,)), ("<f8", (9,)),
               *(scalar_fields[name][0] for name in scalar_fields)]
    offsets = [0, values_at, truth_at, truth_at + 24,
               *(scalars_at + scalar_fields[name][1] for name in scalar_fields)]
    itemsize = -(-(scalars_at + scalars.itemsize) // 8) * 8
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets,
                      "itemsize": itemsize})
    return dtype, values_at, scalars_at


#: One slot: the ``cycle`` record (as a caller fills it), the cycle's float64 ``values``
#: (:data:`VALUES`), the truth right after them, then the scalars (:data:`SCALAR_FIELDS`).
#: ``VALUES_AT`` and ``SCALARS_AT``: byte offsets in a slot.
SLOT, VALUES_AT, SCALARS_AT = _slot_dtype()
#: float64 the cycle copies per slot: :data:`VALUES`, the truth's position (3) and rotation (9).
COPIED = (SCALARS_AT - VALUES_AT) // 8


def cycle_records(slots: np.ndarray) -> np.ndarray:
    """The ``/hil/cycle`` records (n,) of ``slots`` (n,) :data:`SLOT`: for a slot the cycle
    filled, the record it makes (alignment gaps zero, as the cycle once wrote them), for one
    filled by its caller, its ``cycle`` bytes as they are."""
    slots = np.ascontiguousarray(slots)
    n, size = slots.size, CYCLE.dtype.itemsize
    out = np.empty((n, size), np.uint8)
    out[:] = slots.view(np.uint8).reshape(n, SLOT.itemsize)[:, :size]
    made = slots["encode"] != 0
    if made.any():
        out[made] = _make(slots[made]).view(np.uint8).reshape(-1, size)
    return out.view(CYCLE.dtype).reshape(n)


def _make(slots: np.ndarray) -> np.ndarray:
    """The records of slots the cycle filled, each field as the cycle used to compute it."""
    rec = np.zeros(slots.size, CYCLE.dtype)
    rec["cycle"] = slots["number"]
    rec["t"] = slots["time_ns"] * 1e-9  # int64 → float64, then × 1e-9: Python's int * float
    rec["trial"] = slots["trial"]
    rec["path_index"] = path_index(slots["lam"], slots["intervals"])
    rec["lam"], rec["lam_dot"] = slots["lam"], slots["lam_dot"]
    values = slots["values"]
    at = 0
    for name in VALUES:
        count = rec[name].shape[1]
        rec[name] = values[:, at:at + count]
        at += count
    rec["e"] = rec["x_r"] - rec["x"]  # NaN where the estimate is (x is NaN)
    for name in ("tracker_valid", "learning", "output", "overruns", "dropped"):
        rec[name] = slots[name]
    rec["missing_tpdos"] = slots["missing"]
    return rec


def path_index(lam: np.ndarray, intervals: np.ndarray) -> np.ndarray:
    """l_k = int(λ·N + 0.5) mod N (Python's int and %: truncated, then in 0..N−1), elementwise;
    0 where λ is not finite."""
    n = intervals.astype(np.int64)
    with np.errstate(invalid="ignore"):
        scaled = lam * n + 0.5
        index = np.where(np.isfinite(scaled), scaled, 0.0).astype(np.int64)
    return np.remainder(index, np.maximum(n, 1))
