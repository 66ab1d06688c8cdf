"""The cycle ring's slots: what the recorder copies, the records the logger makes of it, bit for
bit the records the recorder packed itself before the logger made them (``hil/log/cycle_slot.py``).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from mcap.reader import make_reader

from hil.cycle_record import CycleRecord, Phase, TcpPose
from hil.log.cycle_slot import SCALARS, SCALARS_AT, SLOT, cycle_records, path_index
from hil.log.logger import SessionLog
from hil.log.records import CDR_HEADER, CYCLE, TCP_TRUTH, quaternion_wxyz
from hil.log.ring import Ring
from hil.log.session_log import CycleRecorder


def packed_before(record: CycleRecord, n: int, dropped: int) -> bytes:
    """The ``/hil/cycle`` body as the recorder packed it on the cycle before the logger made
    the records (the code of commit 4ce6d73, hil/log/session_log.py, transcribed): the floats
    with one ``np.concatenate``, the rest with two ``struct.pack_into``, the gap byte zero."""
    fields = CYCLE.dtype.fields
    assert fields is not None
    body = bytearray(CYCLE.dtype.itemsize)
    first, last = fields["lam"][1], fields["e"][1]
    floats = np.ndarray(((last - first) // 8 + 3,), "<f8", body, first)
    xs = np.full(3, math.nan) if record.x is None else record.x
    np.concatenate((np.array([record.lam, record.lam_dot]), record.q_r, record.q, record.qd,
                    record.command, record.u, record.e_q, record.x_r, xs, record.x_r - xs),
                   out=floats)
    struct.pack_into("<QdiI", body, 0, record.cycle, record.time_ns * 1e-9, record.trial,
                     int(record.lam * n + 0.5) % n)
    struct.pack_into("<???BIII", body, fields["tracker_valid"][1], record.x is not None,
                     record.learning, record.output, 0, record.overruns, record.missing,
                     dropped)
    return bytes(body)


def truth_before(record: CycleRecord) -> bytes:
    """The ``/sim/tcp_truth`` body as the logger made it before."""
    assert record.truth is not None
    truth = np.zeros((), TCP_TRUTH.dtype)
    truth["cycle"], truth["position"] = record.cycle, record.truth.position
    truth["orientation"] = quaternion_wxyz(record.truth.rotation.reshape(3, 3))
    return truth.tobytes()


class _RingOnly:
    """What the recorder needs of a ``SessionLog``: its cycle ring."""

    def __init__(self, capacity: int) -> None:
        self.cycle_ring = Ring.create(SLOT, capacity)


@contextmanager
def recording(capacity: int, n_intervals: int) -> Iterator[tuple[CycleRecorder, Ring]]:
    """A recorder on a ring of ``capacity`` slots of its own, and the ring (released after)."""
    log = _RingOnly(capacity)
    try:
        yield CycleRecorder(log, n_intervals), log.cycle_ring  # type: ignore[arg-type]
    finally:
        log.cycle_ring.release()


def varied(count: int, seed: int) -> list[CycleRecord]:
    """Records over the corners: no estimate, no truth, an invalid reference, λ < 0, λ ≥ 1 and
    on rounding edges, phases, times past 2^53 ns and negative, numpy scalars for flags."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        arrays = [rng.normal(size=6) * 10.0 ** rng.integers(-12, 4) for _ in range(6)]
        x_r = np.full(3, math.nan) if i % 13 == 4 else rng.normal(size=3)
        x = None if i % 5 == 2 else x_r + rng.normal(size=3) * 1e-4
        truth = None if i % 4 == 1 else TcpPose(rng.normal(size=3),
                                                pin.exp3(rng.normal(size=3)))
        lam = [rng.uniform(0, 1), rng.uniform(-3, 4), 0.0, 1.0, 0.5 / 997, 2.5 / 997,
               -0.5 / 997, np.float64(0.25)][i % 8]
        trial = [0, 7, Phase.ENABLING, Phase.QUICK_STOP, Phase.TO_START, Phase.CHECK][i % 6]
        time_ns = [i * 1_000_000, 2**53 + 2 * i + 1, 2**62 + 12_345 * i, -i * 999_999][i % 4]
        out.append(CycleRecord(
            10 * i + 3, time_ns, trial, float(lam), float(rng.normal()), *arrays, x_r, x,
            bool(i % 3), np.bool_(i % 7 == 0), i // 3, i // 5, truth))
    return out


def test_a_record_made_by_the_logger_is_the_one_the_cycle_packed() -> None:
    records = varied(400, 1)
    with recording(512, 997) as (recorder, ring):
        for record in records:
            recorder.cycle(record)
        slots = ring.take()
        made = cycle_records(slots)
        assert made.dtype == CYCLE.dtype and made.size == len(records)
        for record, got in zip(records, made, strict=True):
            assert got.tobytes() == packed_before(record, 997, 0)
        has = slots["has_truth"] != 0
        assert has.tolist() == [r.truth is not None for r in records]
        for record, slot in zip(records, slots, strict=True):
            if record.truth is not None:
                assert slot["truth_position"].tobytes() == record.truth.position.tobytes()
                assert slot["truth_rotation"].tobytes() == record.truth.rotation.tobytes()


def test_other_array_types_are_converted_as_numpy_converts_them() -> None:
    """Not float64 or not contiguous: the copy falls back to ``np.concatenate`` (the same
    conversion as the recorder made before); lists for the joint arrays too."""
    rng = np.random.default_rng(2)
    wide = rng.normal(size=(6, 2))
    cases = [
        dict(q=np.arange(6)),  # int64
        dict(qd=rng.normal(size=6).astype(np.float32)),
        dict(command=wide[:, 0]),  # a strided view
        dict(u=[0.1, 0.2, 0.3, 0.4, 0.5, 0.6]),
        dict(e_q=rng.normal(size=6).astype(">f8")),  # big endian
    ]
    base = varied(1, 3)[0]
    with recording(16, 100) as (recorder, ring):
        expected = []
        for change in cases:
            recorder.cycle(replace(base, **change))
            converted = replace(base, **{k: np.asarray(v, np.float64) for k, v in change.items()})
            expected.append(packed_before(converted, 100, 0))
        made = cycle_records(ring.take())
        assert [r.tobytes() for r in made] == expected


def test_a_wrong_shape_is_refused_on_the_cycle_as_before() -> None:
    base = varied(1, 4)[0]
    with recording(4, 100) as (recorder, _), pytest.raises(ValueError):
        recorder.cycle(replace(base, q=np.zeros(5)))


def test_slots_a_caller_filled_are_written_as_they_are() -> None:
    """``SessionLog.claim`` slots between the recorder's, in slots the recorder used a lap
    before: their record byte for byte (its gap byte too), the recorder's made."""
    records = varied(24, 5)
    fields = CYCLE.dtype.fields
    assert fields is not None
    gap = fields["output"][1] + 1  # the alignment byte before `overruns`
    assert fields["overruns"][1] == gap + 1
    with recording(8, 50) as (recorder, ring):
        expected = []
        for lap in range(3):
            for i, record in enumerate(records[8 * lap:8 * lap + 8]):
                if i % 3 == 1:
                    slot = ring.claim()
                    assert slot is not None
                    slot["encode"] = 0  # as SessionLog.claim does
                    own = np.frombuffer(bytes((7 * b + lap) % 256
                                              for b in range(CYCLE.dtype.itemsize)),
                                        CYCLE.dtype)[0]
                    slot["cycle"] = own  # field by field: the gap byte stays as it was
                    ring.buffer[ring.slot_offset(ring.counters[0] % 8) + gap] = 0xAB
                    ring.publish()
                    body = bytearray(own.tobytes())
                    body[gap] = 0xAB
                    expected.append(bytes(body))
                else:
                    recorder.cycle(record)
                    expected.append(packed_before(record, 50, 0))
            made = cycle_records(ring.take())
            assert [r.tobytes() for r in made] == expected[8 * lap:]


def test_a_full_ring_drops_the_recorders_records_and_counts_them() -> None:
    records = varied(7, 6)
    with recording(4, 100) as (recorder, ring):
        for record in records[:6]:
            recorder.cycle(record)
        assert ring.dropped == 2 and ring.backlog == 4
        assert [r.tobytes() for r in cycle_records(ring.take())] == [
            packed_before(r, 100, 0) for r in records[:4]]
        recorder.cycle(records[6])  # room again; the record says what was lost before it
        assert cycle_records(ring.take())[0].tobytes() == packed_before(records[6], 100, 2)


def test_the_path_index_is_pythons_int_and_modulo() -> None:
    rng = np.random.default_rng(7)
    lam = np.concatenate([rng.uniform(-5, 5, 5000), np.arange(-40, 41) / 20 + 0.5 / 997,
                          np.arange(-40, 41) / 20, [0.0, -0.0, 1.0, 1 - 1e-16]])
    n = rng.integers(1, 20_000, lam.size).astype(np.uint32)
    n[-100:] = 997
    expected = [int(v * int(k) + 0.5) % int(k) for v, k in zip(lam.tolist(), n, strict=True)]
    assert path_index(lam, n).tolist() == expected
    assert path_index(np.array([math.nan, math.inf, -math.inf]),
                      np.array([10, 10, 10], np.uint32)).tolist() == [0, 0, 0]


def test_the_scalars_struct_is_the_slots_layout() -> None:
    slot = np.zeros(1, SLOT)
    values = (True, True, False, True, False, 2**64 - 1, -2**63, 0.5, -1.25, -5, 10_000,
              2**32 - 1, 7, 8)
    SCALARS.pack_into(slot.view(np.uint8), SCALARS_AT, *values)
    names = ("has_truth", "encode", "tracker_valid", "learning", "output", "number", "time_ns",
             "lam", "lam_dot", "trial", "intervals", "overruns", "missing", "dropped")
    assert tuple(slot[0][name].item() for name in names) == tuple(
        int(v) if isinstance(v, bool) else v for v in values)
    assert SCALARS_AT + SCALARS.size <= SLOT.itemsize and SLOT.itemsize % 8 == 0


def test_the_logs_messages_are_the_bytes_of_before(tmp_path: Path) -> None:
    """Through the logger process and the file: every /hil/cycle and /sim/tcp_truth message is
    the CDR header and the body of before."""
    path = tmp_path / "slots.mcap"
    log = SessionLog(path)
    recorder = CycleRecorder(log, 997)
    records = [r for r in varied(300, 8) if r.time_ns >= 0]  # a log time is a uint64
    for record in records:
        recorder.cycle(record)
    summary = log.close()
    assert summary.error is None and summary.dropped == 0
    got: dict[str, list[tuple[int, bytes]]] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            got.setdefault(channel.topic, []).append((message.log_time, message.data))
    assert got["/hil/cycle"] == [(round(r.time_ns * 1e-9 * 1e9),
                                  CDR_HEADER + packed_before(r, 997, 0)) for r in records]
    assert [data for _, data in got["/sim/tcp_truth"]] == [
        CDR_HEADER + truth_before(r) for r in records if r.truth is not None]
