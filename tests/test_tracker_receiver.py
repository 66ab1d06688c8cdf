"""UdpTrackerSource over real UDP sockets on 127.0.0.1 (ephemeral ports only)."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator

import pytest

from drivers.errors import TrackerError
from drivers.tracker.codec import MAX_DATAGRAM, Datagram, Sample, Status, pack
from drivers.tracker.receiver import Address, Counters, Received, UdpTrackerSource

LOOPBACK = "127.0.0.1"
WRAP = 1 << 32


class FakeClock:
    """An injected host clock, ns."""

    def __init__(self) -> None:
        self.now = 1_000_000_000

    def __call__(self) -> int:
        return self.now


def datagram(seq: int, sender: int = 7, n: int = 2) -> bytes:
    """A valid datagram whose samples' t_ns encode the sequence number."""
    return pack(Datagram(sender, seq % WRAP, tuple(
        Sample(seq * 100 + i, Status.VALID, (0.1 * i, 0.2, 0.3), (1e-5, 1e-5, 1e-5))
        for i in range(n))))


class Probe(UdpTrackerSource):
    """Counts the raw datagrams the backend hands to the policy."""

    received = 0

    def _recv_datagram(self, timeout: float) -> tuple[bytes, Address] | None:
        got = super()._recv_datagram(timeout)
        if got is not None:
            self.received += 1
        return got


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def rx(tx: socket.socket, clock: FakeClock) -> Iterator[UdpTrackerSource]:
    with Probe(source=tx.getsockname(), sender_id=7, clock=clock) as source:
        yield source


def send(tx: socket.socket, rx: UdpTrackerSource, *payloads: bytes) -> None:
    for p in payloads:
        tx.sendto(p, rx.address)


def drain(rx: UdpTrackerSource, expect_recv: int | None = None) -> list[Received]:
    """Read until the socket is empty (and ``expect_recv`` datagrams arrived in total)."""
    out: list[Received] = []
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        got = rx.read_datagrams(0.05)
        out += got
        seen = rx.received if isinstance(rx, Probe) else 0
        if not got and (expect_recv is None or seen >= expect_recv):
            break
    return out


def seqs(received: list[Received]) -> list[int]:
    return [r.datagram.sequence for r in received]


def test_defaults_are_loopback() -> None:
    with UdpTrackerSource() as source:
        assert source.address[0] == LOOPBACK
        assert source.source == (LOOPBACK, None)


def test_accepts_from_configured_source(tx: socket.socket, rx: UdpTrackerSource,
                                        clock: FakeClock) -> None:
    send(tx, rx, datagram(0), datagram(1), datagram(2))
    got = drain(rx, 3)
    assert seqs(got) == [0, 1, 2]
    assert all(r.recv_ns == clock.now for r in got)
    assert rx.counters.datagrams == 3 and rx.counters.samples == 6 and rx.counters.rejected == 0
    send(tx, rx, datagram(3))
    samples = rx.read(1.0)
    assert [s.t_ns for s in samples] == [300, 301]


def test_read_times_out_empty(rx: UdpTrackerSource) -> None:
    t0 = time.monotonic()
    assert rx.read(0.02) == []
    assert 0.015 <= time.monotonic() - t0 < 1.0
    assert rx.read(0.0) == []


def test_receive_time_is_monotonic_host_time(tx: socket.socket) -> None:
    with Probe(source=tx.getsockname()) as source:
        t0 = time.monotonic_ns()
        send(tx, source, datagram(0))
        (r,) = drain(source, 1)
        assert t0 <= r.recv_ns <= time.monotonic_ns()


def test_rejects_spoofed_source(tx: socket.socket, rx: UdpTrackerSource) -> None:
    spoof = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        spoof.bind((LOOPBACK, 0))
        for i in range(5):
            spoof.sendto(datagram(i), rx.address)
        send(tx, rx, datagram(100))
        got = drain(rx, 6)
    finally:
        spoof.close()
    assert seqs(got) == [100]
    assert rx.counters.foreign_source == 5


def test_any_port_of_the_source_host(tx: socket.socket) -> None:
    with Probe(source=(LOOPBACK, None)) as source:
        send(tx, source, datagram(0))
        assert seqs(drain(source, 1)) == [0]


def test_rejects_wrong_sender_id(tx: socket.socket, rx: UdpTrackerSource) -> None:
    send(tx, rx, datagram(0, sender=8), datagram(0), datagram(1, sender=9))
    assert seqs(drain(rx, 3)) == [0]
    assert rx.counters.foreign_sender == 2


def test_duplicates_dropped(tx: socket.socket, rx: UdpTrackerSource) -> None:
    send(tx, rx, datagram(0), datagram(1), datagram(1), datagram(0), datagram(2))
    assert seqs(drain(rx, 5)) == [0, 1, 2]
    send(tx, rx, datagram(4), datagram(4), datagram(2))  # held duplicate, delivered duplicate
    drain(rx, 8)
    assert rx.counters.duplicate == 4
    assert rx.buffered == 1


def test_reordering_restored(tx: socket.socket, rx: UdpTrackerSource) -> None:
    send(tx, rx, datagram(0), datagram(3), datagram(1), datagram(4), datagram(2))
    assert seqs(drain(rx, 5)) == [0, 1, 2, 3, 4]
    assert rx.counters.lost == 0 and rx.counters.late == 0


def test_reordering_across_reads(tx: socket.socket, rx: UdpTrackerSource) -> None:
    send(tx, rx, datagram(0), datagram(2), datagram(3))
    assert seqs(drain(rx, 3)) == [0]
    assert rx.buffered == 2
    send(tx, rx, datagram(1))
    assert seqs(drain(rx, 4)) == [1, 2, 3]
    assert rx.buffered == 0 and rx.counters.lost == 0


def test_gap_lost_after_max_hold_then_late(tx: socket.socket, rx: UdpTrackerSource,
                                           clock: FakeClock) -> None:
    send(tx, rx, datagram(0), datagram(2))
    assert seqs(drain(rx, 2)) == [0]
    clock.now += 11_000_000  # > max_hold = 10 ms
    assert seqs(rx.read_datagrams(0.0)) == [2]
    assert rx.counters.lost == 1
    send(tx, rx, datagram(1))
    assert drain(rx, 3) == []
    assert rx.counters.late == 1


def test_gap_lost_when_window_moves_past(tx: socket.socket, rx: UdpTrackerSource) -> None:
    send(tx, rx, datagram(0), *(datagram(i) for i in range(3, 12)))  # 1, 2 never sent
    got = drain(rx, 10)
    assert seqs(got) == [0, *range(3, 12)]
    assert rx.counters.lost == 2
    assert rx.buffered == 0


def test_sequence_wraps_at_2_32(tx: socket.socket, rx: UdpTrackerSource) -> None:
    order = [WRAP - 3, WRAP - 1, 0, WRAP - 2, 1, 2]
    send(tx, rx, *(datagram(s) for s in order))
    assert seqs(drain(rx, 6)) == [WRAP - 3, WRAP - 2, WRAP - 1, 0, 1, 2]
    send(tx, rx, datagram(WRAP - 1), datagram(4))  # duplicate from before the wrap; 3 missing
    drain(rx, 8)
    assert rx.counters.duplicate == 1 and rx.counters.resync == 0 and rx.buffered == 1


def test_restarted_sender_resyncs(tx: socket.socket, rx: UdpTrackerSource) -> None:
    send(tx, rx, *(datagram(s) for s in range(5000, 5003)), datagram(0), datagram(1))
    assert seqs(drain(rx, 5)) == [5000, 5001, 5002, 0, 1]
    assert rx.counters.resync == 1 and rx.counters.lost == 0


def test_every_rejection_counted(tx: socket.socket, rx: UdpTrackerSource) -> None:
    good = datagram(0)
    bad = [
        b"", good[:40], b"XXXX" + good[4:], good[:4] + b"\x02\x00" + good[6:],
        good + b"\0", good[:-4] + b"\0\0\0\0", b"\0" * (MAX_DATAGRAM + 1),
    ]
    send(tx, rx, *bad, good)
    assert seqs(drain(rx, len(bad) + 1)) == [0]
    c = rx.counters
    assert (c.short, c.magic, c.version, c.length, c.crc, c.oversize) == (2, 1, 1, 1, 1, 1)
    assert c.rejected == len(bad)


def test_flood_is_bounded(tx: socket.socket, clock: FakeClock) -> None:
    calls: list[int] = []

    class Counting(UdpTrackerSource):
        def _recv_datagram(self, timeout: float) -> tuple[bytes, Address] | None:
            got = super()._recv_datagram(timeout)
            if got is not None:
                calls[-1] += 1
            return got

    spoof = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    spoof.bind((LOOPBACK, 0))
    with Counting(source=tx.getsockname(), sender_id=7, max_per_read=64,
                  clock=clock) as source:
        received = 0
        delivered: list[int] = []
        seq = 0

        def read_all() -> None:
            nonlocal received
            while True:
                calls.append(0)
                got = source.read_datagrams(0.0)
                assert calls[-1] <= source.max_per_read
                assert source.buffered < source.reorder_window
                received += calls[-1]
                delivered.extend(seqs(got))
                if calls[-1] == 0:
                    return

        for i in range(10_000):
            kind = i % 10
            if kind == 0:
                tx.sendto(b"garbage" * (i % 7), source.address)
            elif kind == 1 and seq > 0:
                tx.sendto(datagram(seq - 1), source.address)  # duplicate
            elif kind == 2:
                spoof.sendto(datagram(seq), source.address)
            elif kind == 3:
                tx.sendto(datagram(seq, sender=99), source.address)
            elif kind == 4 and i % 20 == 4:
                tx.sendto(datagram(seq + 1), source.address)  # swapped pair
                tx.sendto(datagram(seq), source.address)
                seq += 2
            else:
                tx.sendto(datagram(seq), source.address)
                seq += 1
            if i % 100 == 99:
                read_all()
        clock.now += 1_000_000_000
        read_all()
        spoof.close()
        c = source.counters
        assert max(calls) <= source.max_per_read
        assert any(n == source.max_per_read for n in calls)  # the cap did bite
        assert c.datagrams + c.rejected == received  # every datagram accounted for
        assert delivered == sorted(delivered) and len(set(delivered)) == len(delivered)
        assert c.datagrams + c.lost == seq  # every sent sequence delivered or counted lost
        assert c.foreign_source > 0 and c.foreign_sender > 0 and c.duplicate > 0
        assert c.short > 0 or c.magic > 0
        assert isinstance(c, Counters) and set(c.as_dict()) >= {"lost", "late", "oversize"}


def test_close_is_idempotent(tx: socket.socket) -> None:
    source = UdpTrackerSource(source=tx.getsockname())
    source.close()
    source.close()
    assert source.closed
    with pytest.raises(TrackerError):
        source.read(0.0)


def test_bind_failure_is_tracker_error() -> None:
    with UdpTrackerSource() as first, pytest.raises(TrackerError):
        UdpTrackerSource(bind=first.address)


def test_bad_options_rejected() -> None:
    with pytest.raises(ValueError):
        UdpTrackerSource(max_per_read=0)
