"""Receive timestamps of the tracker source: the kernel's (SO_TIMESTAMPNS) or user space.

Real UDP sockets on 127.0.0.1 (ephemeral ports only). Time is asserted by order, never by a
wall-clock duration a loaded machine could stretch: a sleep lasts at least its time.
"""

from __future__ import annotations

import errno
import socket
import sys
import time
import warnings
from collections import deque
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import pytest

from drivers.cabinet_file import load_cabinet
from drivers.errors import TrackerError
from drivers.tracker import receiver
from drivers.tracker.codec import MAX_DATAGRAM
from drivers.tracker.receiver import Raw, Received, TrackerSource, UdpTrackerSource
from hil.cli import builtin_cabinet
from hil.embedded import EmbeddedRig
from hil.rig import ExternalRig
from hil.tracker_listen import listen
from sim_target.tracker import TrackerConfig
from tests.conftest import unique_channel
from tests.test_tracker_receiver import FakeClock, datagram, seqs

LOOPBACK = "127.0.0.1"
HELD_S = 0.050  # how long a datagram waits in the socket buffer before it is read
linux_only = pytest.mark.skipif(sys.platform != "linux", reason="SO_TIMESTAMPNS is Linux's")
stamping = pytest.mark.usefixtures("kernel_stamping")


@pytest.fixture(scope="module")
def kernel_stamping() -> Iterator[None]:
    """Kernel receive timestamps in effect for the module's tests. Linux turns them on for the
    first socket that asks through a deferred work item: until it has run, a datagram is
    stamped when it is read. A socket that keeps them asked for, once one of its datagrams was
    stamped on arrival, makes every later socket's stamps immediate."""
    if sys.platform != "linux":
        yield
        return
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx, \
            UdpTrackerSource() as rx:
        tx.bind((LOOPBACK, 0))
        for seq in range(200):
            tx.sendto(datagram(seq), rx.address)
            time.sleep(0.005)
            read_ns = time.monotonic_ns()
            got = read_all(rx, 1)
            if got and got[0].recv_ns < read_ns - 4_000_000:
                break
        else:
            pytest.fail("the kernel never stamped a datagram on arrival")
        yield


def read_all(rx: TrackerSource, n: int) -> list[Received]:
    """Read until ``n`` datagrams were delivered (or 2 s passed)."""
    out: list[Received] = []
    deadline = time.monotonic() + 2.0
    while len(out) < n and time.monotonic() < deadline:
        out += rx.read_datagrams(0.05)
    return out


def without_control_messages(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every ``recvmsg`` gets no room for control messages: the kernel drops the stamp."""
    recvmsg = socket.socket.recvmsg

    def bare(self: socket.socket, bufsize: int, ancbufsize: int = 0,
             flags: int = 0) -> tuple[bytes, list[Any], int, Any]:
        return recvmsg(self, bufsize, 0, flags)

    monkeypatch.setattr(socket.socket, "recvmsg", bare)


# ------------------------------------------------------------------------------ kernel stamps
@linux_only
@stamping
def test_kernel_stamps_by_default_on_linux(tx: socket.socket) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no fallback warning
        rx = UdpTrackerSource(source=tx.getsockname())
    with rx:
        assert rx.timestamping == "kernel (SO_TIMESTAMPNS)"
        t0 = time.monotonic_ns()
        tx.sendto(datagram(0), rx.address)
        time.sleep(HELD_S)
        read_ns = time.monotonic_ns()
        (r,) = read_all(rx, 1)
    # stamped when it arrived, not when it was read
    assert t0 <= r.recv_ns <= read_ns - 30_000_000
    assert rx.counters.user_stamped == 0


@linux_only
@stamping
def test_kernel_stamps_on_the_sources_clock(tx: socket.socket) -> None:
    clock = FakeClock()  # any clock in ns: the stamp is its age taken from this clock's now
    with UdpTrackerSource(source=tx.getsockname(), clock=clock) as rx:
        before = time.monotonic_ns()
        tx.sendto(datagram(0), rx.address)
        time.sleep(HELD_S)
        clock.now += 10_000_000_000
        (r,) = read_all(rx, 1)
        waited_ns = time.monotonic_ns() - before
    assert clock.now - waited_ns <= r.recv_ns <= clock.now - 30_000_000


@linux_only
@stamping
def test_kernel_stamps_keep_the_arrival_order_and_spacing(tx: socket.socket) -> None:
    with UdpTrackerSource(source=tx.getsockname()) as rx:
        for seq in range(3):
            tx.sendto(datagram(seq), rx.address)
            time.sleep(0.010)
        got = rx.read_datagrams(1.0)  # all three in one read
    stamps = [r.recv_ns for r in got]
    assert seqs(got) == [0, 1, 2]
    assert stamps == sorted(stamps) and stamps[2] - stamps[0] >= 20_000_000


@linux_only
@stamping
def test_a_held_datagram_still_waits_max_hold_for_its_gap(tx: socket.socket) -> None:
    """The reorder window's hold runs from when the datagram was read, not from its stamp."""
    clock = FakeClock()
    with UdpTrackerSource(source=tx.getsockname(), clock=clock, max_hold=0.010) as rx:
        tx.sendto(datagram(0), rx.address)
        tx.sendto(datagram(2), rx.address)
        time.sleep(HELD_S)  # far longer than max_hold in the socket buffer
        clock.now += 1_000_000_000
        assert seqs(read_all(rx, 1)) == [0]
        tx.sendto(datagram(1), rx.address)
        assert seqs(read_all(rx, 2)) == [1, 2]
        assert rx.counters.lost == 0 and rx.counters.late == 0


@linux_only
def test_a_datagram_without_the_stamp_is_stamped_in_user_space_and_counted(
        tx: socket.socket, monkeypatch: pytest.MonkeyPatch) -> None:
    clock = FakeClock()
    with UdpTrackerSource(source=tx.getsockname(), clock=clock) as rx:
        without_control_messages(monkeypatch)
        tx.sendto(datagram(0), rx.address)
        clock.now += 1_000_000
        (r,) = read_all(rx, 1)
        c = rx.counters
    assert rx.timestamping.startswith("kernel")
    assert r.recv_ns == clock.now and c.user_stamped == 1
    assert c.datagrams == 1 and c.rejected == 0 and "user_stamped" not in c.drops()


@pytest.mark.parametrize("timestamps", ["auto", "user"])
def test_oversize_datagrams_still_counted(tx: socket.socket, timestamps: str) -> None:
    with UdpTrackerSource(source=tx.getsockname(), timestamps=timestamps) as rx:  # type: ignore[arg-type]
        for payload in (b"\0" * (MAX_DATAGRAM + 1), b"\0" * (MAX_DATAGRAM + 100), datagram(0)):
            tx.sendto(payload, rx.address)
        assert seqs(read_all(rx, 1)) == [0]
        rx.read_datagrams(0.0)
        c = rx.counters
    assert c.oversize == 2 and c.rejected == 2 and c.user_stamped == 0


# ------------------------------------------------------------------------------ user space
def test_user_stamps_as_before(tx: socket.socket) -> None:
    clock = FakeClock()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # asked for: no warning
        rx = UdpTrackerSource(source=tx.getsockname(), clock=clock, timestamps="user")
    with rx:
        tx.sendto(datagram(0), rx.address)
        time.sleep(HELD_S)
        clock.now += 1_000_000
        (r,) = read_all(rx, 1)
    assert rx.timestamping == "user space"
    assert r.recv_ns == clock.now and rx.counters.user_stamped == 0


def _no_timestamping(monkeypatch: pytest.MonkeyPatch) -> None:
    """A kernel that refuses SO_TIMESTAMPNS (the option of every other call passes)."""
    setsockopt = socket.socket.setsockopt

    def refuse(self: socket.socket, level: int, option: int, *value: Any) -> None:
        if level == socket.SOL_SOCKET and option == receiver._SO_TIMESTAMPNS:
            raise OSError(errno.ENOPROTOOPT, "Protocol not available")
        setsockopt(self, level, option, *value)

    monkeypatch.setattr(socket.socket, "setsockopt", refuse)


def test_kernel_refused_when_the_platform_cannot(monkeypatch: pytest.MonkeyPatch) -> None:
    _no_timestamping(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the socket is closed: no ResourceWarning either
        with pytest.raises(TrackerError, match=r"kernel receive timestamps.*SO_TIMESTAMPNS"
                           r".*Protocol not available"):
            UdpTrackerSource(timestamps="kernel")


def test_kernel_refused_without_the_option(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(receiver, "_SO_TIMESTAMPNS", None)  # as on darwin or windows
    with pytest.raises(TrackerError, match=f"SO_TIMESTAMPNS is not available on {sys.platform}"):
        UdpTrackerSource(timestamps="kernel")


def test_auto_falls_back_to_user_space_and_says_why(tx: socket.socket,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    _no_timestamping(monkeypatch)
    clock = FakeClock()
    with pytest.warns(RuntimeWarning, match="user space .*Protocol not available.*cycle"):
        rx = UdpTrackerSource(source=tx.getsockname(), clock=clock)
    with rx:
        assert rx.timestamping.startswith("user space: setsockopt(SO_TIMESTAMPNS) failed")
        tx.sendto(datagram(0), rx.address)
        clock.now += 1_000_000
        (r,) = read_all(rx, 1)
    assert r.recv_ns == clock.now and rx.counters.user_stamped == 0  # none expected


def test_bad_option_refused() -> None:
    with pytest.raises(ValueError, match="timestamps must be 'auto', 'kernel' or 'user'"):
        UdpTrackerSource(timestamps="kernal")  # type: ignore[arg-type]


# ------------------------------------------------------------------------------ the policy
class Stamped(TrackerSource):
    """The policy fed with raw datagrams and their realtime stamps, no socket."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.queue: deque[Raw] = deque()

    def _recv_datagram(self, timeout: float) -> Raw | None:
        return self.queue.popleft() if self.queue else None


def test_a_stamp_never_in_the_future_nor_going_back() -> None:
    clock = FakeClock()
    source = Stamped(source=None, clock=clock)
    clock.now += 1_000_000_000
    wall = time.time_ns()
    source.queue += [
        Raw(datagram(0), ("x",), wall - 500_000_000),  # 0.5 s old
        Raw(datagram(1), ("x",), wall + 60_000_000_000),  # from the future: a stepped clock
        Raw(datagram(2), ("x",), wall - 900_000_000),  # older than the one before it
        Raw(datagram(3), ("x",)),  # no stamp: now, and not counted (none expected)
    ]
    got = source.read_datagrams(0.0)
    stamps = [r.recv_ns for r in got]
    assert seqs(got) == [0, 1, 2, 3]
    assert stamps[0] <= clock.now - 500_000_000 and stamps[1:] == [clock.now] * 3
    assert source.counters.user_stamped == 0
    source.queue.append(Raw(datagram(4), ("x",), wall - 3_600_000_000_000))  # an hour
    (r,) = source.read_datagrams(0.0)
    assert r.recv_ns == clock.now  # never before the last stamp
    source.close()


def test_a_stamp_never_before_the_source_was_opened() -> None:
    clock = FakeClock()
    source = Stamped(source=None, clock=clock)
    source.queue.append(Raw(datagram(0), ("x",), time.time_ns() - 3_600_000_000_000))
    clock.now += 1_000_000
    (r,) = source.read_datagrams(0.0)
    assert r.recv_ns == clock.now - 1_000_000
    source.close()


# ------------------------------------------------------------------------------ rigs and listen
def _cabinet() -> Any:
    cabinet = load_cabinet(builtin_cabinet())
    return replace(cabinet, bus=replace(cabinet.bus, channel=unique_channel()))


@linux_only
def test_the_external_rig_stamps_on_the_control_clock(tx: socket.socket) -> None:
    with ExternalRig(_cabinet(), (LOOPBACK, 0)) as rig:
        source = rig.tracker
        assert source.timestamping.startswith("kernel")
        tx.sendto(datagram(0), source.address)  # type: ignore[attr-defined]
        (r,) = read_all(source, 1)
        # the master's paced clock starts at 0 when the master is made (monotonic: ~uptime)
        assert 0 <= r.recv_ns <= rig.master.clock.now_ns()


def test_the_embedded_rig_stamps_in_user_space() -> None:
    with EmbeddedRig(_cabinet(), tracker=TrackerConfig(seed=1)) as rig:
        assert rig.tracker.timestamping == "user space"


def test_listen_says_which_stamps() -> None:
    lines: list[str] = []
    with UdpTrackerSource(timestamps="user") as source:
        listen(source, seconds=0.0, say=lines.append)
    assert lines == ["  receive times: user space"]
