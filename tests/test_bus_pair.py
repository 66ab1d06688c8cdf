"""The embedded cabinet's in-process link, served on the controller's thread
(sim_target/bus_pair.py)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import replace

import can
import pytest

from drivers.cabinet import CabinetConfig
from drivers.canopen.datatypes import DataType
from drivers.canopen.master import Master
from drivers.canopen.objects import POSITION_ACTUAL
from drivers.canopen.sdo import SdoClient
from drivers.errors import HilError
from sim_target.bus_pair import BusPairEnd, bus_pair
from sim_target.cabinet import VirtualCabinet
from tests.conftest import make_cabinet, unique_channel


def _cabinet(cabinet: CabinetConfig) -> tuple[VirtualCabinet, BusPairEnd]:
    """A virtual cabinet on one end of a new link, started to be served on the caller's
    thread, and the link's other end."""
    master_end, end = bus_pair(cabinet.bus.channel)
    return VirtualCabinet(cabinet, end, clock="sync").start(threaded=False), master_end


def _master(cabinet: CabinetConfig, sim: VirtualCabinet, end: BusPairEnd) -> Master:
    """The embedded cabinet's master on ``end``: its TPDO timeout 0 s, since the cabinet served
    on its thread has answered before it reads."""
    cabinet = replace(cabinet, timeouts=replace(cabinet.timeouts, tpdo=0.0))
    end.serve_with(sim.serve_pending)
    return Master(cabinet, end, lockstep=True, owns_bus=True)


def _frame(can_id: int) -> can.Message:
    return can.Message(arbitration_id=can_id, data=b"\x01", is_extended_id=False)


Pair = tuple[can.BusABC, can.BusABC, list[int]]


@pytest.fixture
def pair() -> Iterator[Pair]:
    """A served end, its peer, and the times it was served."""
    bus, peer = bus_pair(unique_channel())
    served: list[int] = []
    bus.serve_with(lambda: served.append(1))
    yield bus, peer, served
    bus.shutdown()
    peer.shutdown()


def test_python_can_owns_recv() -> None:
    assert BusPairEnd.recv is can.BusABC.recv
    assert "_recv_internal" in vars(BusPairEnd)


def test_a_queued_frame_is_read_without_serving(pair: Pair) -> None:
    bus, peer, served = pair
    peer.send(_frame(0x181))
    msg = bus.recv(0.0)
    assert msg is not None and msg.arbitration_id == 0x181
    assert served == []


def test_serving_happens_inside_a_wait() -> None:
    """The peer is served when the read finds nothing queued, and what it sends is read."""
    bus, peer = bus_pair(unique_channel())
    served: list[int] = []

    def serve() -> None:
        served.append(1)
        peer.send(_frame(0x180 + len(served)))

    bus.serve_with(serve)
    try:
        msg = bus.recv(60.0)  # answered by the serving: no wait
        assert msg is not None and msg.arbitration_id == 0x181 and served == [1]
        msg = bus.recv(0.0)  # a read that would not wait serves too
        assert msg is not None and msg.arbitration_id == 0x182 and served == [1, 1]
    finally:
        bus.shutdown()
        peer.shutdown()


def test_a_frame_that_comes_during_the_wait_is_read(pair: Pair) -> None:
    bus, peer, served = pair
    later = threading.Timer(0.05, lambda: peer.send(_frame(0x181)))
    later.start()
    try:
        msg = bus.recv(60.0)  # an honest wait, woken by the send
    finally:
        later.join()
    assert msg is not None and msg.arbitration_id == 0x181
    assert served  # served before the wait


def test_nothing_comes_none_once_the_timeout_has_passed(pair: Pair) -> None:
    bus, _, served = pair
    t0 = time.perf_counter()
    assert bus.recv(0.05) is None
    assert time.perf_counter() - t0 >= 0.04  # it waited (a bound below the timeout)
    assert served
    assert bus.recv(0.0) is None


def test_filters_still_apply(pair: Pair) -> None:
    bus, peer, _ = pair
    bus.set_filters([{"can_id": 0x181, "can_mask": 0x7FF, "extended": False}])
    peer.send(_frame(0x182))
    peer.send(_frame(0x181))
    msg = bus.recv(60.0)
    assert msg is not None and msg.arbitration_id == 0x181
    peer.send(_frame(0x183))
    assert bus.recv(0.05) is None


def test_a_master_runs_the_cabinet_on_its_own_thread() -> None:
    cabinet = make_cabinet(2)
    threads = threading.active_count()
    sim, end = _cabinet(cabinet)
    master = _master(cabinet, sim, end)
    try:
        master.configure()
        master.activate()
        assert threading.active_count() == threads  # nobody else serves the bus
        master.enable_all()
        positions = []
        for _ in range(50):
            master.collect()
            master.set_targets([p + 0.01 for p in master.positions()])
            master.send()
            positions.append(master.positions())
        assert sim.syncs >= 50
        assert positions[-1][0] > positions[0][0]  # CSP targets followed
    finally:
        master.shutdown()
        sim.shutdown()
        sim.bus.shutdown()
    assert sim.error is None


def test_no_answer_still_times_out() -> None:
    """A node that is not there: the SDO wait ends on its timeout."""
    cabinet = make_cabinet(2)
    sim, bus = _cabinet(cabinet)
    served: list[int] = []
    bus.serve_with(lambda: served.append(1) or sim.serve_pending())
    master = Master(cabinet, bus, owns_bus=True)
    try:
        master.configure()
        assert master.network is not None
        client = SdoClient(42, master.network, timeout=0.05)
        with pytest.raises(HilError, match="42"):
            client.read(*POSITION_ACTUAL, DataType.INTEGER32)
        assert served  # the cabinet was served while the master waited
    finally:
        master.shutdown()
        sim.shutdown()
        sim.bus.shutdown()


def test_an_error_in_the_served_cabinet_is_kept_not_raised() -> None:
    cabinet = make_cabinet(2)
    sim, end = _cabinet(cabinet)

    def broken(_: VirtualCabinet) -> None:
        raise RuntimeError("injected")

    sim.inject(broken)
    sim.serve_pending()  # does not raise: the owner finds the reason in .error
    assert isinstance(sim.error, RuntimeError)
    sim.serve_pending()  # and serves nothing more
    sim.shutdown()
    sim.bus.shutdown()
    end.shutdown()


def _fields(msg: can.Message) -> tuple[object, ...]:
    return (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame,
            msg.dlc, bytes(msg.data), msg.is_fd, msg.is_rx, msg.bitrate_switch,
            msg.error_state_indicator, type(msg.data))


FRAMES = [
    can.Message(arbitration_id=0x080, data=b"", is_extended_id=False),  # SYNC
    can.Message(arbitration_id=0x201, data=bytes(range(8)), is_extended_id=False),
    can.Message(arbitration_id=0x1ABCDE, data=b"\x01\x02", is_extended_id=True),
    can.Message(arbitration_id=0x601, is_remote_frame=True, dlc=8, is_extended_id=False),
    can.Message(arbitration_id=0x181, data=bytes(range(12)), is_fd=True, bitrate_switch=True,
                error_state_indicator=True, is_extended_id=False),
]


def test_the_link_delivers_what_the_virtual_bus_delivers_in_order() -> None:
    channel = unique_channel()
    tx, rx = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual",
                                                                   channel=channel)
    a, b = bus_pair(channel)
    try:
        for msg in FRAMES:
            tx.send(msg)
            a.send(msg)
        virtual = [rx.recv(0.0) for _ in FRAMES]
        linked = [b.recv(0.0) for _ in FRAMES]
        assert b.recv(0.0) is None and a.recv(0.0) is None  # nothing comes back to the sender
        assert [_fields(m) for m in linked] == [_fields(m) for m in virtual if m is not None]
        assert all(m is not None and m.channel == channel for m in linked)
    finally:
        for bus in (tx, rx, a, b):
            bus.shutdown()


def test_a_sender_that_reuses_its_message_does_not_change_what_was_sent() -> None:
    a, b = bus_pair(unique_channel())
    msg = can.Message(arbitration_id=0x201, data=b"\x01\x02", is_extended_id=False)
    a.send(msg)
    msg.data = bytearray(b"\x09\x09")  # the master replaces a PDO's data every cycle
    a.send(msg)
    first, second = b.recv(0.0), b.recv(0.0)
    assert first is not None and second is not None and first is not msg
    assert bytes(first.data) == b"\x01\x02" and bytes(second.data) == b"\x09\x09"
    first.data[0] = 0x55  # nor does a receiver that changes its copy
    assert bytes(msg.data) == b"\x09\x09"
    a.shutdown()
    b.shutdown()


def test_a_closed_end_refuses_and_a_closed_peer_receives_nothing() -> None:
    a, b = bus_pair(unique_channel(), fd=True)
    assert a.protocol is can.CanProtocol.CAN_FD
    b.shutdown()
    a.send(_frame(0x181))  # to nobody: dropped, as on a channel nobody listens to
    a.shutdown()
    with pytest.raises(can.CanOperationError):
        a.send(_frame(0x181))
    with pytest.raises(can.CanOperationError):
        a.recv(0.0)
