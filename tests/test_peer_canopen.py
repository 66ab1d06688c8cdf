"""Interoperability with an independent CANopen implementation: python ``canopen`` 2.4.1.

Both directions run on python-can's in-process ``virtual`` interface, every party on its own
``can.Bus`` of a channel unique to the test.

1. canopen as the master: a ``canopen.Network`` with a ``canopen.BaseNode402`` built from our EDS,
   against our :class:`~sim_target.cabinet.VirtualCabinet` (``clock="wall"``, since canopen's
   master is wall-clock based): SDO expedited, segmented and aborted transfers through
   ``node.sdo``; NMT through ``node.nmt.state`` and the heartbeat seen by canopen's NMT master;
   our PDO configuration read (``node.tpdo.read()``) and rewritten (``PdoMap.save()``) with
   canopen's PDO API; the CiA 402 state machine driven by canopen's ``p402`` (statusword from our
   TPDO1, controlword in our RPDO1); CSP motion; EMCY and fault reset.
2. Our :class:`~drivers.canopen.master.Master` against a drive built on canopen's ``LocalNode``
   (:mod:`tests.peers.canopen_local_drive`): reset and boot-up, identification, commissioning into
   canopen's SDO server and object dictionary, NMT, cyclic CSP over PDOs, EMCY, fault reset and
   heartbeats in both directions.

Gaps of canopen 2.4.1 found on the way, and what is tested instead:

- **No CAN FD.** ``Network.send_message`` and ``PdoMap.transmit`` build classic frames only
  (``can.Message`` without ``is_fd``), so canopen cannot be the master of our default cabinet
  (``hil/cabinets/sim.toml``: CAN FD, one shared 96-bit RPDO). The classic cabinets here use
  ``rpdo_layout = "per-axis"``. The closest real thing is tested: canopen reads the FD cabinet's
  PDO configuration over SDO (96-bit maps, the shared RPDO's dummy entries from ``[DummyUsage]``)
  and decodes the FD frames of a running session as a passive monitor.
- **No boot-up after a received NMT reset.** ``NmtSlave.on_command`` only sets the state to
  INITIALISING (0); it neither sends the boot-up nor enters PRE-OPERATIONAL, and a running
  heartbeat keeps sending 0x00. Our master waits for boot-ups after reset communication, so a bare
  ``LocalNode`` cannot be commissioned (tested); the peer drive sends the boot-up itself.
- ``LocalNode`` answers SDO in every NMT state (INITIALISING and STOPPED included; tested in
  INITIALISING) and only checks the length of numeric writes (no PDO rules, no value ranges;
  its length abort is 0x06070010 where ours says 0x06070012/13). The peer drive adds the PDO
  rules it needs.
- ``p402``: with a synchronous RPDO (transmission type 1, our default) the ``controlword`` setter
  only updates the RPDO buffer; nothing reaches the drive unless ``rpdo.start(period)`` runs.
  ``setup_pdos`` asserts ``self.nmt.state in 'PRE-OPERATIONAL', 'OPERATIONAL'`` (a substring test
  with a message; it fails while canopen has seen no heartbeat, state INITIALISING), and before
  the first TPDO ``node.state`` reads 'NOT READY TO SWITCH ON' from a zero cache.
- ``EmcyConsumer.wait`` only returns EMCYs that arrive after it is called; the tests poll
  ``node.emcy.log``. Likewise ``NmtMaster.wait_for_bootup``: the tests record heartbeats with
  ``add_heartbeat_callback``.
- ``SdoClient.MAX_RETRIES`` counts attempts: 0 makes ``request_response`` retry forever.
- Block transfer: our SDO server does not support it; canopen's client gets abort 0x05040001.

Time: our master in lock-step (the default) supervises heartbeats in virtual time (cycles x
period), while the canopen peer produces them on the wall clock. Lock-step cycles run many times
faster than real time, so the master would report the peer's heartbeat lost after
``heartbeat_consumer / cycle_time`` cycles; the lock-step test raises that timeout, the paced
test (``lockstep=False``, as against a real cabinet) supervises heartbeats for real.
"""

from __future__ import annotations

import math
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from dataclasses import dataclass
from typing import Any

import can
import canopen
import pytest

from drivers.cabinet import CabinetConfig
from drivers.cabinet_file import parse_cabinet
from drivers.canopen.cia402 import State
from drivers.canopen.commissioning import commissioning_writes
from drivers.canopen.datatypes import DataType
from drivers.canopen.layout import axis_layouts
from drivers.canopen.master import Master
from drivers.canopen.nmt import NmtState
from drivers.canopen.objects import POSITION_ACTUAL, TARGET_POSITION, VELOCITY_ACTUAL
from drivers.canopen.sdo import SdoAbortError
from drivers.errors import DriveError, DriveTimeoutError
from sim_target.cabinet import VirtualCabinet
from sim_target.drive import VirtualDrive
from tests.peers.canopen_local_drive import CanopenLocalDrive

DEVICE_NAME = "hil-bridge virtual CiA 402 drive"
DEVICE_TYPE = 0x00020192
VENDOR_ID = 0x48494C00
MASTER_NODE = 0x7F


# -- helpers ------------------------------------------------------------------------------------


def unique_channel() -> str:
    return f"peer-{uuid.uuid4().hex[:10]}"


def open_bus(channel: str) -> can.BusABC:
    return can.Bus(interface="virtual", channel=channel, receive_own_messages=False)


def canopen_network(channel: str) -> canopen.Network:
    """A canopen network on its own bus; its notifier wakes every 0.1 s (prompt disconnect)."""
    network = canopen.Network(open_bus(channel))
    network.NOTIFIER_CYCLE = 0.1
    return network


def classic_cabinet(channel: str, node_id: int, *, cycle_time: float,
                    timeouts: dict[str, Any] | None = None) -> CabinetConfig:
    """One CSP axis on a classic CAN bus (8-byte PDOs, one RPDO per axis)."""
    return parse_cabinet({
        "bus": {"interface": "virtual", "channel": channel, "fd": False,
                "rpdo_layout": "per-axis", "cycle_time": cycle_time},
        "timeouts": timeouts or {},
        "axis": [{"name": "J1", "node_id": node_id, "gear_ratio": 100.0,
                  "position_limits": [-3.0, 3.0], "velocity_limit": 5.0}],
    })


def wait_until(condition: Callable[[], bool], what: str, timeout: float = 2.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout} s: {what}")
        time.sleep(0.002)


def mapping(pdo: canopen.pdo.PdoMap) -> list[tuple[int, int, int]]:
    return [(v.index, v.subindex, v.length) for v in pdo.map]


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    """Every notifier, cyclic-send and cabinet thread a test starts has ended after it."""
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 3.0
    while True:
        leaked = [t for t in threading.enumerate() if t not in before and t.is_alive()]
        if not leaked or time.monotonic() > deadline:
            break
        time.sleep(0.01)
    assert not leaked, f"threads left running: {[t.name for t in leaked]}"


# -- 1. canopen as the master, our virtual drive as the slave -----------------------------------

NODE = 5
PERIOD = 0.01  # s, canopen's SYNC and RPDO period


@dataclass
class CanopenMaster:
    network: canopen.Network
    node: canopen.BaseNode402
    cabinet: VirtualCabinet

    @property
    def drive(self) -> VirtualDrive:
        return self.cabinet.drives[0]

    def start_cyclic(self) -> None:
        """NMT start, RPDO1 every period, SYNC every period; wait for the first TPDO1."""
        self.node.nmt.state = "OPERATIONAL"
        self.node.rpdo[1].start(PERIOD)
        self.network.sync.start(PERIOD)
        assert self.node.tpdo[1].wait_for_reception(1.0) is not None, "no TPDO1 after SYNC"

    def stop_sync(self) -> None:
        """Stop SYNC and wait until the drive has stepped its last one."""
        self.network.sync.stop()
        time.sleep(3 * PERIOD)
        last = self.drive.counters.syncs
        time.sleep(3 * PERIOD)
        assert self.drive.counters.syncs == last, "SYNC still arriving after sync.stop()"


@pytest.fixture
def canopen_master() -> Iterator[CanopenMaster]:
    channel = unique_channel()
    config = classic_cabinet(channel, NODE, cycle_time=PERIOD)
    with ExitStack() as stack:
        network = canopen_network(channel)
        node = canopen.BaseNode402(NODE, str(config.eds_path(config.axes[0])))
        # p402 polls for at most 0.4 s per transition, 0.2 s per TPDO: room for a loaded host
        node.TIMEOUT_SWITCH_STATE_SINGLE, node.TIMEOUT_SWITCH_STATE_FINAL = 2.0, 4.0
        node.TIMEOUT_CHECK_TPDO = 1.0
        network.add_node(node)
        network.connect()
        stack.callback(network.disconnect)
        stack.callback(network.sync.stop)
        cabinet_bus = open_bus(channel)
        stack.callback(cabinet_bus.shutdown)
        cabinet = VirtualCabinet(config, cabinet_bus, clock="wall")
        stack.callback(cabinet.shutdown)
        cabinet.start()
        # canopen saw our boot-up: its NMT master moves from INITIALISING to PRE-OPERATIONAL.
        wait_until(lambda: node.nmt.state == "PRE-OPERATIONAL", "canopen sees the boot-up")
        yield CanopenMaster(network, node, cabinet)
        assert cabinet.error is None, f"cabinet thread failed: {cabinet.error!r}"


def test_canopen_sdo_client_against_our_sdo_server(canopen_master: CanopenMaster) -> None:
    node, drive = canopen_master.node, canopen_master.drive
    # expedited uploads
    assert node.sdo[0x1000].raw == DEVICE_TYPE
    assert node.sdo[0x1018][1].raw == VENDOR_ID
    assert node.sdo[0x1018][4].raw == 0x5E000000 + NODE  # $NODEID resolved by both sides
    # segmented upload: 32 bytes in 5 segments
    assert node.sdo[0x1008].raw == DEVICE_NAME
    assert node.sdo[0x100A].raw == "0.1.0"
    # expedited downloads of 1, 2 and 4 bytes, signed and unsigned, read back both ways
    node.sdo[0x6060].raw = 9
    node.sdo[0x1017].raw = 250
    node.sdo[0x607D][1].raw = -123_456
    node.sdo[0x60C2][2].raw = -4
    assert (node.sdo[0x6060].raw, node.sdo[0x1017].raw) == (9, 250)
    assert (node.sdo[0x607D][1].raw, node.sdo[0x60C2][2].raw) == (-123_456, -4)
    assert drive.store[(0x6060, 0)] == 9 and drive.store[(0x607D, 1)] == -123_456
    # aborts, with our codes, raised by canopen's client
    refused: list[tuple[int, Callable[[], object]]] = [
        (0x06090030, lambda: setattr(node.sdo[0x6060], "raw", 1)),  # profile position: no
        (0x06010002, lambda: node.sdo.download(0x1000, 0, bytes(4))),  # read-only
        (0x06020000, lambda: node.sdo.upload(0x2000, 0)),
        (0x06090011, lambda: node.sdo.upload(0x1018, 9)),
        (0x06070012, lambda: node.sdo.download(0x6040, 0, bytes(4))),  # 4 bytes, UNSIGNED16
        (0x06090031, lambda: setattr(node.sdo[0x605A], "raw", 9)),  # above HighLimit=8
    ]
    for code, action in refused:
        with pytest.raises(canopen.SdoAbortedError) as err:
            action()
        assert err.value.code == code
    # segmented download: all segments accepted, refused at the end (0x1008 is const)
    with pytest.raises(canopen.SdoAbortedError) as err:
        node.sdo.download(0x1008, 0, b"a new device name", force_segment=True)
    assert err.value.code == 0x06010002
    assert drive.store[(0x1008, 0)] == DEVICE_NAME
    # block upload: not supported by our server, which says so (command specifier invalid)
    with pytest.raises(canopen.SdoAbortedError) as err, \
            node.sdo[0x1008].open("rb", block_transfer=True) as stream:
        stream.read()
    assert err.value.code == 0x05040001
    # the server is not left in a half transfer
    assert node.sdo[0x1008].raw == DEVICE_NAME


def test_canopen_nmt_commands_and_our_heartbeat(canopen_master: CanopenMaster) -> None:
    node, drive = canopen_master.node, canopen_master.drive
    heard: list[int] = []
    node.nmt.add_heartbeat_callback(heard.append)

    def heartbeat_shows(state: str) -> None:
        deadline = time.monotonic() + 1.0
        while node.nmt.wait_for_heartbeat(1.0) != state:
            assert time.monotonic() < deadline, f"heartbeat never showed {state}"

    node.sdo[0x1017].raw = 20  # producer heartbeat, ms
    heartbeat_shows("PRE-OPERATIONAL")
    node.nmt.state = "OPERATIONAL"
    heartbeat_shows("OPERATIONAL")
    assert drive.nmt_state == NmtState.OPERATIONAL
    node.nmt.state = "STOPPED"
    heartbeat_shows("STOPPED")
    node.sdo.RESPONSE_TIMEOUT = 0.1  # MAX_RETRIES stays 1: it counts attempts, 0 never ends
    with pytest.raises(canopen.SdoCommunicationError):  # no SDO in STOPPED
        _ = node.sdo[0x1000].raw
    node.nmt.state = "PRE-OPERATIONAL"
    heartbeat_shows("PRE-OPERATIONAL")
    node.sdo.RESPONSE_TIMEOUT = 0.3
    assert node.sdo[0x1000].raw == DEVICE_TYPE
    # reset communication: boot-up, communication area back to defaults, the rest kept
    node.sdo[0x6060].raw = 9
    mark = len(heard)
    node.nmt.state = "RESET COMMUNICATION"
    wait_until(lambda: 0 in heard[mark:], "boot-up after reset communication")
    assert node.nmt.state == "PRE-OPERATIONAL"
    assert node.sdo[0x1017].raw == 0 and node.sdo[0x6060].raw == 9
    # reset node: boot-up, everything back to defaults
    mark = len(heard)
    node.nmt.state = "RESET"
    wait_until(lambda: 0 in heard[mark:], "boot-up after reset node")
    assert node.sdo[0x6060].raw == 8
    assert drive.state == State.SWITCH_ON_DISABLED


def test_canopen_reads_and_rewrites_our_pdo_configuration(canopen_master: CanopenMaster) -> None:
    node, drive = canopen_master.node, canopen_master.drive
    node.tpdo.read()
    node.rpdo.read()
    t1, t2, r1 = node.tpdo[1], node.tpdo[2], node.rpdo[1]
    assert (t1.cob_id, t1.enabled, t1.trans_type) == (0x180 + NODE, True, 1)
    assert mapping(t1) == [(0x6041, 0, 16), (0x6064, 0, 32)]
    assert (t2.cob_id, t2.enabled) == (0x280 + NODE, False)
    assert mapping(t2) == [(0x606C, 0, 32), (0x6077, 0, 16)]
    assert (r1.cob_id, r1.enabled, r1.trans_type) == (0x200 + NODE, True, 1)
    assert mapping(r1) == [(0x6040, 0, 16), (0x607A, 0, 32)]
    assert not node.rpdo[2].enabled and mapping(node.rpdo[2]) == []

    # canopen's save(): disable, transmission type, count 0, entries, count, enable
    t2.clear()
    t2.add_variable(0x6061)
    t2.add_variable(0x60F4)
    t2.trans_type, t2.enabled = 2, True
    t2.save()
    store = drive.store
    assert store[(0x1801, 1)] == 0x280 + NODE and store[(0x1801, 2)] == 2
    assert [store[(0x1A01, s)] for s in range(3)] == [2, 0x60610008, 0x60F40020]
    t2.clear()
    t2.read()
    assert mapping(t2) == [(0x6061, 0, 8), (0x60F4, 0, 32)] and t2.trans_type == 2

    # our PDO rules, seen through canopen's save()
    t3 = node.tpdo[3]
    t3.clear()
    t3.add_variable(0x6065)  # following error window: PDOMapping=0
    t3.trans_type, t3.enabled = 1, True
    with pytest.raises(canopen.SdoAbortedError) as err:
        t3.save()
    assert err.value.code == 0x06040041
    t4 = node.tpdo[4]
    t4.clear()
    for index in (0x6064, 0x606C, 0x60F4):  # 96 bits on a classic bus
        t4.add_variable(index)
    t4.trans_type, t4.enabled = 1, True
    with pytest.raises(canopen.SdoAbortedError) as err:
        t4.save()
    assert err.value.code == 0x06040042
    with pytest.raises(canopen.SdoAbortedError) as err:  # mapping of an enabled PDO
        node.sdo[0x1A00][1].raw = 0x60770010
    assert err.value.code == 0x08000022
    assert not drive.store.pdo_enabled(0x1802) and not drive.store.pdo_enabled(0x1803)

    # the new TPDO2 runs: every second SYNC, with the mode display
    counts = {1: 0, 2: 0}
    t1.add_callback(lambda pdo: counts.__setitem__(1, counts[1] + 1))
    t2.add_callback(lambda pdo: counts.__setitem__(2, counts[2] + 1))
    canopen_master.start_cyclic()
    assert t2.wait_for_reception(1.0) is not None
    assert t2["Modes of operation display"].raw == 8
    time.sleep(0.2)
    canopen_master.stop_sync()
    time.sleep(0.02)
    assert counts[2] >= 5 and abs(counts[1] - 2 * counts[2]) <= 2, counts


def test_canopen_p402_state_machine_and_csp_motion(canopen_master: CanopenMaster) -> None:
    node, drive = canopen_master.node, canopen_master.drive
    node.sdo[0x1006].raw = round(PERIOD * 1e6)  # the drive steps by canopen's SYNC period
    node.setup_402_state_machine()  # reads the PDO configuration, statusword from TPDO1
    assert 0x6041 in node.tpdo_pointers and 0x6040 in node.rpdo_pointers
    canopen_master.start_cyclic()
    assert node.state == "SWITCH ON DISABLED"

    node.state = "OPERATION ENABLED"  # 2, 3, 4: Shutdown, Switch on, Enable operation
    assert drive.state == State.OPERATION_ENABLED
    assert node.statusword & 0x1000  # CSP: the drive follows the command value
    assert node.op_mode == "CYCLIC SYNCHRONOUS POSITION"  # 0x6061 by SDO (not mapped)
    with pytest.raises(TypeError):  # canopen checks 0x6502 first: CSP, CSV, CST only
        node.op_mode = "PROFILED POSITION"

    start = node.tpdo[1]["Position actual value"].raw
    target = start + 50_000
    node.rpdo[1]["Target position"].raw = target
    wait_until(lambda: node.tpdo[1]["Position actual value"].raw == target, "CSP follows")
    assert drive.store[POSITION_ACTUAL] == target

    node.sdo[0x605A].raw = 6  # quick stop ramp, stay in QUICK STOP ACTIVE
    node.state = "QUICK STOP ACTIVE"  # 11
    assert drive.state == State.QUICK_STOP_ACTIVE
    node.state = "OPERATION ENABLED"  # 16
    assert drive.state == State.OPERATION_ENABLED
    node.state = "SWITCH ON DISABLED"  # 9
    assert drive.state == State.SWITCH_ON_DISABLED
    assert not node.statusword & 0x0010  # voltage off
    assert drive.fault is None


def test_canopen_pauses_sync_and_the_drive_faults_only_if_0x1006_is_set(
        canopen_master: CanopenMaster) -> None:
    """CiA 301 reads 0x1006 = 0 as "not used", and the drive's SYNC watchdog with it (as
    CANopenNode supervises SYNC only then): canopen's p402, which never writes 0x1006, may pause
    SYNC with the drive enabled. With 0x1006 set, the pause faults the drive after
    ``sync_timeout_cycles`` (50) periods of 0x1006."""
    node, drive = canopen_master.node, canopen_master.drive
    assert node.sdo[0x1006].raw == 0
    node.setup_402_state_machine()
    canopen_master.start_cyclic()
    node.state = "OPERATION ENABLED"
    assert drive.state == State.OPERATION_ENABLED
    canopen_master.stop_sync()  # the RPDO keeps flowing: the cabinet ticks its drives
    time.sleep(50 * PERIOD + 0.3)
    assert drive.fault is None and drive.state == State.OPERATION_ENABLED
    assert drive.sync_timeout_ns is None

    node.sdo[0x1006].raw = round(PERIOD * 1e6)
    assert drive.sync_timeout_ns == 50 * round(PERIOD * 1e9)
    canopen_master.network.sync.start(PERIOD)
    assert node.tpdo[1].wait_for_reception(1.0) is not None
    logged = len(node.emcy.log)
    canopen_master.network.sync.stop()
    wait_until(lambda: any(e.code == 0x8700 for e in node.emcy.log[logged:]), "EMCY 0x8700",
               timeout=3.0)
    assert drive.fault is not None and drive.fault[1] == "SYNC lost"


def test_a_stalled_cabinet_handles_the_syncs_it_missed_before_its_watchdog(
        canopen_master: CanopenMaster) -> None:
    """The sim-target process descheduled for longer than the SYNC timeout while the master
    keeps SYNC going: on waking, the cabinet handles what queued (the SYNCs in it) before it
    checks its drives' timers, as a real drive has handled them as they came: no fault."""
    node, drive, cabinet = canopen_master.node, canopen_master.drive, canopen_master.cabinet
    node.sdo[0x1006].raw = round(PERIOD * 1e6)  # the SYNC watchdog on: 50 periods
    node.setup_402_state_machine()
    canopen_master.start_cyclic()
    node.state = "OPERATION ENABLED"
    assert drive.state == State.OPERATION_ENABLED and drive.sync_timeout_ns is not None
    receive, stalls = cabinet.bus.recv, []

    def stalled(timeout: float | None = None) -> can.Message | None:
        msg = receive(timeout)
        if not stalls and msg is not None and msg.arbitration_id != 0x80:
            # received, then descheduled before handling it: SYNCs queue meanwhile
            stalls.append(drive.counters.syncs)
            time.sleep(drive.sync_timeout_ns / 1e9 + 0.3)
        return msg

    cabinet.bus.recv = stalled  # type: ignore[method-assign]
    wait_until(lambda: bool(stalls) and drive.counters.syncs > stalls[0] + 60,
               "the cabinet serving again", timeout=5.0)
    assert drive.fault is None and drive.state == State.OPERATION_ENABLED, drive.fault


def test_canopen_receives_emcy_and_resets_the_fault(canopen_master: CanopenMaster) -> None:
    node, drive = canopen_master.node, canopen_master.drive
    node.setup_402_state_machine()
    canopen_master.start_cyclic()
    assert node.state == "SWITCH ON DISABLED"
    # Latch the fault from this thread only while the cabinet thread steps nothing (no SYNC; the
    # drive is unpowered, so neither the SYNC watchdog nor the heartbeat consumer can act).
    canopen_master.stop_sync()
    logged = len(node.emcy.log)
    drive.raise_fault(0x2310, "test")
    wait_until(lambda: len(node.emcy.log) > logged, "EMCY received by canopen")
    emcy = node.emcy.log[-1]
    assert (emcy.code, emcy.register, emcy.data) == (0x2310, 0x03, b"test\x00")
    assert emcy.get_desc() == "Current" and node.emcy.active == [emcy]

    canopen_master.network.sync.start(PERIOD)
    wait_until(lambda: node.state == "FAULT", "canopen sees FAULT in TPDO1")
    assert node.sdo[0x603F].raw == 0x2310 and node.sdo[0x1001].raw == 0x03
    node.state = "SWITCH ON DISABLED"  # 15: canopen sends bit 7, our drive sees its edge
    assert drive.state == State.SWITCH_ON_DISABLED and drive.fault is None
    wait_until(lambda: node.emcy.active == [], "EMCY 0x0000 clears canopen's active list")
    assert node.emcy.log[-1].code == 0x0000
    assert node.sdo[0x603F].raw == 0 and node.sdo[0x1001].raw == 0


def test_canopen_sees_a_heartbeat_consumer_fault_and_recovers(
        canopen_master: CanopenMaster) -> None:
    """A fault the drive raises itself, while enabled: canopen's master heartbeat stops."""
    node, drive = canopen_master.node, canopen_master.drive
    network = canopen_master.network
    node.sdo[0x1016][1].raw = (MASTER_NODE << 16) | 250  # consume node 0x7F, 250 ms
    heartbeat = network.send_periodic(0x700 + MASTER_NODE, [0x05], 0.02)
    try:
        node.setup_402_state_machine()
        canopen_master.start_cyclic()
        node.state = "OPERATION ENABLED"
        assert drive.state == State.OPERATION_ENABLED
        time.sleep(0.5)  # two consumer timeouts with heartbeats: no fault
        assert drive.fault is None
    finally:
        heartbeat.stop()
    wait_until(lambda: any(e.code == 0x8130 for e in node.emcy.log), "EMCY 0x8130")
    emcy = next(e for e in node.emcy.log if e.code == 0x8130)
    assert emcy.register & 0x11 == 0x11  # generic + communication
    wait_until(lambda: node.state == "FAULT", "canopen sees FAULT")
    node.reset_from_fault()  # canopen's own recovery: back to OPERATION ENABLED
    assert node.state == "OPERATION ENABLED" and drive.state == State.OPERATION_ENABLED
    assert node.emcy.active == []
    node.state = "SWITCH ON DISABLED"
    assert drive.state == State.SWITCH_ON_DISABLED


def test_canopen_decodes_the_fd_frames_of_our_fd_cabinet() -> None:
    """canopen cannot send CAN FD, but it reads an FD cabinet's PDO maps and decodes its frames.

    Our master runs a two-axis FD cabinet (shared RPDO, 12-byte TPDOs) in lock-step; canopen is a
    passive monitor of node 2 after reading its PDO configuration over SDO.
    """
    channel = unique_channel()
    config = parse_cabinet({
        "bus": {"interface": "virtual", "channel": channel, "fd": True,
                "data_bitrate": 5_000_000, "rpdo_layout": "shared", "cycle_time": 0.001},
        "axis": [{"name": "J1", "node_id": 1}, {"name": "J2", "node_id": 2}],
    })
    with ExitStack() as stack:
        cabinet_bus = open_bus(channel)
        stack.callback(cabinet_bus.shutdown)
        cabinet = VirtualCabinet(config, cabinet_bus)
        stack.callback(cabinet.shutdown)
        cabinet.start()
        master_bus = open_bus(channel)
        stack.callback(master_bus.shutdown)
        master = Master(config, master_bus)
        stack.callback(master.shutdown)
        master.configure()
        network = canopen_network(channel)
        node = canopen.BaseNode402(2, str(config.eds_path(config.axes[1])))
        network.add_node(node)
        network.connect()
        stack.callback(network.disconnect)

        node.tpdo.read()
        node.rpdo.read()
        t1, r1 = node.tpdo[1], node.rpdo[1]
        assert (t1.cob_id, t1.length, len(t1.data)) == (0x182, 96, 12)
        assert mapping(t1) == [(0x6041, 0, 16), (0x6064, 0, 32), (0x606C, 0, 32),
                               (0x6077, 0, 16)]
        # the shared RPDO: dummies over axis 1's bytes (UNSIGNED16, UNSIGNED32), then node 2's
        assert (r1.cob_id, r1.length) == (0x200, 96)
        assert mapping(r1) == [(0x0006, 0, 16), (0x0007, 0, 32), (0x6040, 0, 16),
                               (0x607A, 0, 32)]
        assert [v.offset for v in r1.map] == [0, 16, 48, 64]

        master.activate()
        master.enable_all()
        q0 = master.positions()
        for k in range(50):
            assert not master.collect().faults
            master.set_targets([q + 0.002 * k for q in q0])
            master.send()
        master.collect()
        ex = master.exchange
        assert ex is not None
        wait_until(lambda: t1["Position actual value"].raw == ex.inputs[POSITION_ACTUAL][1],
                   "canopen decodes node 2's FD TPDO")
        assert t1["Statusword"].raw & 0x6F == 0x27  # OPERATION ENABLED
        wait_until(lambda: r1["Target position"].raw == ex.outputs[TARGET_POSITION][1],
                   "canopen decodes node 2's slice of the shared FD RPDO")
        assert r1["Controlword"].raw == 0x000F
        assert cabinet.error is None


# -- 2. our master, a drive on canopen's LocalNode as the slave ---------------------------------

PEER = 3
CYCLE = 0.004  # s
START_COUNTS = 123_457


@dataclass
class PeerSession:
    cabinet: CabinetConfig
    network: canopen.Network
    peer: CanopenLocalDrive
    master: Master

    def cycle(self, n: int) -> list[DriveError]:
        """Run ``n`` cycles holding the targets; the faults reported on the way."""
        faults: list[DriveError] = []
        for _ in range(n):
            faults += self.master.collect().faults
            self.master.send()
        return faults


@pytest.fixture
def peer_session() -> Iterator[Callable[..., PeerSession]]:
    with ExitStack() as stack:

        def open_session(*, lockstep: bool, timeouts: dict[str, Any] | None = None
                         ) -> PeerSession:
            channel = unique_channel()
            cabinet = classic_cabinet(channel, PEER, cycle_time=CYCLE, timeouts=timeouts)
            network = canopen_network(channel)
            network.connect()
            stack.callback(network.disconnect)
            peer = CanopenLocalDrive(network, PEER, cabinet.eds_path(cabinet.axes[0]),
                                     start_position=START_COUNTS)
            if lockstep:
                # The peer steps on SYNC: it declares itself SYNC-clocked, as a virtual drive of
                # a "sync" cabinet does (0x5FF0 = 1), which the master asks before lock-step.
                peer.node.add_read_callback(
                    lambda index, subindex, od: 1 if index == 0x5FF0 else None)
            peer.power_on()
            stack.callback(lambda: assert_no_errors(peer))
            master_bus = open_bus(channel)
            stack.callback(master_bus.shutdown)
            master = Master(cabinet, master_bus, lockstep=lockstep)
            stack.callback(master.shutdown)
            return PeerSession(cabinet, network, peer, master)

        yield open_session


def drive_faults(faults: list[DriveError]) -> list[DriveError]:
    """The faults the drive proxies reported (not the master's own heartbeat supervision)."""
    return [f for f in faults if not isinstance(f, DriveTimeoutError)]


def assert_no_errors(peer: CanopenLocalDrive) -> None:
    assert peer.errors == [], f"peer drive handlers failed: {peer.errors!r}"


def test_our_master_commissions_and_drives_a_canopen_local_node(
        peer_session: Callable[..., PeerSession]) -> None:
    # Lock-step against a wall-clock peer: heartbeats are supervised in the paced test. Waiting
    # for a TPDO costs nothing in lock-step, so a loaded host gets 0.5 s, not 50 ms.
    s = peer_session(lockstep=True, timeouts={"heartbeat_consumer": 60.0, "tpdo": 0.5})
    master, peer, cabinet = s.master, s.peer, s.cabinet
    master.configure()  # reset communication + boot-up, 0x1000, every commissioning write

    # canopen's SDO server stored exactly what the plan wrote (the last write of each object)
    final: dict[tuple[int, int], int] = {}
    for write in commissioning_writes(cabinet, axis_layouts(cabinet)).writes:
        final[(write.index, write.subindex)] = write.value
    for (index, sub), value in final.items():
        assert peer.node.sdo.get_variable(index, sub).raw == value, f"0x{index:04X}:{sub:02X}"
    assert final[(0x60C2, 2)] == -3 and final[(0x1017, 0)] == 100

    master.activate()
    wait_until(lambda: peer.nmt_state == "OPERATIONAL", "NMT start reaches the peer")
    # canopen's PDO parser, on the peer side, reads back the maps our master wrote
    t1, t2, r1 = peer.node.tpdo[1], peer.node.tpdo[2], peer.node.rpdo[1]
    assert (t1.cob_id, t1.trans_type, mapping(t1)) == (0x180 + PEER, 1,
                                                      [(0x6041, 0, 16), (0x6064, 0, 32)])
    assert (t2.cob_id, mapping(t2)) == (0x280 + PEER, [(0x606C, 0, 32), (0x6077, 0, 16)])
    assert (r1.cob_id, r1.trans_type, mapping(r1)) == (0x200 + PEER, 1,
                                                      [(0x6040, 0, 16), (0x607A, 0, 32)])
    assert not any(p.enabled for n, p in peer.node.tpdo.map.items() if n > 2)

    master.enable_all()
    assert master.proxies[0].state == State.OPERATION_ENABLED
    assert peer.state == State.OPERATION_ENABLED
    ex = master.exchange
    assert ex is not None
    assert ex.inputs[POSITION_ACTUAL][0] == START_COUNTS
    q0 = master.positions()[0]

    sent: list[int] = []
    for k in range(200):
        report = master.collect()
        assert report.status.complete and not report.faults, (k, report)
        if sent:  # the TPDOs of SYNC k carry the target sent before SYNC k (ideal CSP)
            assert ex.inputs[POSITION_ACTUAL][0] == sent[-1], k
        if len(sent) >= 2:
            assert ex.inputs[VELOCITY_ACTUAL][0] == round((sent[-1] - sent[-2]) / CYCLE), k
        target = q0 + 0.3 * math.sin(2 * math.pi * k / 200)
        master.set_targets([target])
        sent.append(master.units[0].position(target))
        master.send()
    master.collect()
    assert ex.inputs[POSITION_ACTUAL][0] == sent[-1] == peer.position
    assert peer.rpdos_applied >= 200 and peer.tpdos_sent >= 400

    master.shutdown()
    wait_until(lambda: peer.nmt_state == "PRE-OPERATIONAL", "NMT pre-operational at shutdown")
    assert peer.state == State.SWITCH_ON_DISABLED and peer.fault is None


def test_our_master_paced_against_a_canopen_local_node(
        peer_session: Callable[..., PeerSession]) -> None:
    """Wall-clock cycles: heartbeats both ways, EMCY and fault reset, heartbeat loss both ways."""
    s = peer_session(lockstep=False)
    master, peer = s.master, s.peer
    master.configure()
    master.activate()
    net = master.network
    assert net is not None
    master.enable_all()
    assert not s.cycle(100)  # 0.4 s: several heartbeats each way, nothing lost
    assert net.heartbeats.state(PEER) == NmtState.OPERATIONAL

    # a fault of the peer: EMCY then FAULT in TPDO1; the master reports it with the EMCY code
    peer.raise_fault(0x2310, b"test")
    faults = drive_faults(s.cycle(10))
    assert len(faults) == 1 and faults[0].code == 0x2310 and faults[0].node_id == PEER
    assert net.last_emcy[PEER].register == 0x03
    assert peer.state == State.FAULT
    master.enable_all()  # resets the fault (rising edge of bit 7), then enables
    assert peer.state == State.OPERATION_ENABLED and peer.fault is None
    assert net.last_emcy[PEER].code == 0x0000

    # the master falls silent longer than 0x1016 (500 ms): the peer faults on the next SYNC
    time.sleep(0.6)
    faults = s.cycle(10)
    assert [f.code for f in drive_faults(faults)] == [0x8130], faults
    assert "FAULT" in str(drive_faults(faults)[0]) and peer.state == State.FAULT
    master.enable_all()
    assert peer.state == State.OPERATION_ENABLED

    # the peer's heartbeat stops: the master reports the node lost after heartbeat_consumer
    s.cycle(30)  # heartbeats flowing again after the stall
    peer.node.nmt.stop_heartbeat()
    stopped = time.monotonic()
    while not (report := master.collect()).lost_nodes:
        assert time.monotonic() - stopped < 2.0, "peer's heartbeat loss not detected"
        master.send()
    lost_after = time.monotonic() - stopped
    assert report.lost_nodes == [PEER]
    lost = [f for f in report.faults if isinstance(f, DriveTimeoutError)]
    assert len(lost) == 1 and lost[0].code == 0x8130 and lost[0].node_id == PEER
    assert lost_after >= 0.35 - 0.1  # not before the timeout (less the last heartbeat's age)


def test_a_stalled_master_does_not_report_a_live_peer_lost(
        peer_session: Callable[..., PeerSession]) -> None:
    """After a stall of the master (a slow host, a GC pause), the peer's heartbeats that arrived
    meanwhile are in the receive queue; the node has not been lost."""
    s = peer_session(lockstep=False, timeouts={"heartbeat_consumer": 0.35})
    s.master.configure()
    s.master.activate()
    s.master.enable_all()
    assert not s.cycle(50)
    time.sleep(0.45)  # > heartbeat_consumer; < 0x1016 of the peer (500 ms): the peer stays up
    report = s.master.collect()
    assert report.lost_nodes == [], report.faults


def test_our_sdo_client_against_canopen_sdo_server(
        peer_session: Callable[..., PeerSession]) -> None:
    s = peer_session(lockstep=True)
    s.master.configure()
    sdo = s.master.sdo[PEER]
    assert sdo.read(0x1000, 0, DataType.UNSIGNED32) == DEVICE_TYPE
    assert sdo.read(0x1008, 0, DataType.VISIBLE_STRING) == DEVICE_NAME  # segmented upload
    assert sdo.read(0x1018, 4, DataType.UNSIGNED32) == 0x5E000000 + PEER
    assert sdo.read(0x6064, 0, DataType.INTEGER32) == START_COUNTS  # a live value
    sdo.write(0x607D, 1, DataType.INTEGER32, -5)
    assert sdo.read(0x607D, 1, DataType.INTEGER32) == -5
    refused: list[tuple[int, Callable[[], object]]] = [
        (0x06010002, lambda: sdo.write(0x1000, 0, DataType.UNSIGNED32, 0)),  # read-only
        (0x06020000, lambda: sdo.read(0x2000, 0, DataType.UNSIGNED8)),
        (0x06090011, lambda: sdo.read(0x1018, 9, DataType.UNSIGNED32)),
        (0x06070010, lambda: sdo.download(0x6040, 0, bytes(4))),  # canopen: length mismatch
        (0x06090030, lambda: sdo.write(0x6060, 0, DataType.INTEGER8, 9)),  # peer: CSP only
        (0x08000022, lambda: sdo.write(0x1A00, 1, DataType.UNSIGNED32, 0x60770010)),  # enabled
        # segmented download, refused by canopen's server after the last segment (const)
        (0x06010002, lambda: sdo.download(0x1008, 0, b"a new device name")),
    ]
    for code, action in refused:
        with pytest.raises(SdoAbortError) as err:
            action()
        assert err.value.code == code and err.value.node_id == PEER
    assert sdo.read(0x1008, 0, DataType.VISIBLE_STRING) == DEVICE_NAME


def test_reset_communication_boot_up(peer_session: Callable[..., PeerSession]) -> None:
    s = peer_session(lockstep=True)
    master, peer = s.master, s.peer
    master.configure()
    sdo = peer.node.sdo
    window, limit = sdo[0x6065].raw, sdo[0x607D][1].raw
    assert window != 0xFFFFFFFF and limit != -(2**31)  # commissioned, not the EDS defaults
    assert (sdo[0x1017].raw, sdo[0x1016][1].raw) == (100, (MASTER_NODE << 16) | 500)
    network = master.network
    assert network is not None
    before = network.heartbeats.bootups(PEER)
    master.reset_nodes()  # raises unless every node boots up again
    assert network.heartbeats.bootups(PEER) > before
    assert peer.nmt_state == "PRE-OPERATIONAL"
    # the communication area is back to the EDS defaults, the application area is kept
    assert (sdo[0x1017].raw, sdo[0x1016][1].raw) == (0, 0)
    assert (sdo[0x6065].raw, sdo[0x607D][1].raw) == (window, limit)


def test_a_bare_canopen_local_node_sends_no_boot_up_after_reset() -> None:
    """canopen 2.4.1's NmtSlave ignores the boot-up on a received reset (the gap the peer fills)."""
    channel = unique_channel()
    cabinet = classic_cabinet(channel, PEER, cycle_time=CYCLE, timeouts={"boot": 0.3})
    with ExitStack() as stack:
        network = canopen_network(channel)
        network.connect()
        stack.callback(network.disconnect)
        node = network.create_node(PEER, str(cabinet.eds_path(cabinet.axes[0])))
        node.nmt.state = "PRE-OPERATIONAL"  # a local start-up; canopen sends nothing
        master_bus = open_bus(channel)
        stack.callback(master_bus.shutdown)
        master = Master(cabinet, master_bus)
        stack.callback(master.shutdown)
        with pytest.raises(DriveTimeoutError, match="no boot-up"):
            master.configure()
        assert node.nmt.state == "INITIALISING"  # where the received reset left it
        # SDO is served all the same: the node is there, only the boot-up is missing
        assert master.sdo[PEER].read(0x1000, 0, DataType.UNSIGNED32) == DEVICE_TYPE
