"""The embedded cabinet served on the controller's thread (sim_target/served_bus.py)."""

from __future__ import annotations

import threading

import can
import pytest

from drivers.canopen.datatypes import DataType
from drivers.canopen.master import Master
from drivers.canopen.objects import POSITION_ACTUAL
from drivers.canopen.sdo import SdoClient
from drivers.errors import HilError
from hil.demo import embedded_channel, embedded_master
from sim_target.cabinet import VirtualCabinet
from sim_target.served_bus import ServedBus
from tests.conftest import make_cabinet


def test_a_master_runs_the_cabinet_on_its_own_thread() -> None:
    cabinet = embedded_channel(make_cabinet(2))
    threads = threading.active_count()
    sim = VirtualCabinet(cabinet, clock="sync").start(threaded=False)
    master = embedded_master(cabinet, sim, lockstep=True)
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
    assert sim.error is None


def test_no_answer_still_times_out() -> None:
    """A node that is not there: the SDO wait ends on its timeout, the wrapped bus's."""
    cabinet = embedded_channel(make_cabinet(2))
    sim = VirtualCabinet(cabinet, clock="sync").start(threaded=False)
    served: list[int] = []
    bus = ServedBus(can.Bus(interface="virtual", channel=cabinet.bus.channel),
                    lambda: served.append(1) or sim.serve_pending())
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


def test_an_error_in_the_served_cabinet_is_kept_not_raised() -> None:
    cabinet = embedded_channel(make_cabinet(2))
    sim = VirtualCabinet(cabinet, clock="sync").start(threaded=False)

    def broken(_: VirtualCabinet) -> None:
        raise RuntimeError("injected")

    sim.inject(broken)
    sim.serve_pending()  # does not raise: the owner finds the reason in .error
    assert isinstance(sim.error, RuntimeError)
    sim.serve_pending()  # and serves nothing more
    sim.shutdown()
