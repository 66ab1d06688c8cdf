"""Node guarding as the fallback supervision of a drive without a heartbeat consumer
(docs/node-guarding-fallback.md): the commissioning plan, the master's guarding against the
virtual drive in-process (lock-step, the 'virtual' interface), and the virtual drive's life
guarding. Times are cycles of the virtual clock, never the wall's."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import pytest

from drivers.cabinet import CabinetConfig
from drivers.cabinet_file import load_cabinet
from drivers.canopen import cob
from drivers.canopen.bus import open_bus
from drivers.canopen.cia402 import State
from drivers.canopen.commissioning import commissioning_writes
from drivers.canopen.datatypes import DataType, encode
from drivers.canopen.doctor import doctor, format_doctor
from drivers.canopen.eds import load_dictionary
from drivers.canopen.guarding import GuardTimes, NodeGuarding
from drivers.canopen.layout import axis_layouts
from drivers.canopen.master import CycleReport, Master
from drivers.canopen.nmt import NmtCommand, encode_command
from drivers.canopen.sdo_codec import download_initiate_expedited
from hil.demo import run_demo
from sim_target.cabinet import VirtualCabinet
from sim_target.drive import VirtualDrive
from sim_target.emcy_producer import EMCY_HEARTBEAT
from sim_target.fault_spec import parse_fault_arg
from sim_target.faults import FaultInjector
from tests.eds_fixtures import cabinet, eds

NODE = 1
#: The guard time and life time factor objects of a Technosoft iPOS (../shared/eds), which has
#: them but no heartbeat consumer 0x1016.
GUARD_OBJECTS = """
[100C]
ParameterName=Guard time
ObjectType=0x7
DataType=0x0006
AccessType=rw
DefaultValue=0
PDOMapping=0

[100D]
ParameterName=Life time factor
ObjectType=0x7
DataType=0x0005
AccessType=rw
DefaultValue=0
PDOMapping=0
"""


def guarded_eds(*, drop: tuple[int, ...] = (0x1016,)) -> str:
    """The shipped EDS without ``drop`` (by default the heartbeat consumer), with 0x100C and
    0x100D."""
    return eds(drop=drop) + GUARD_OBJECTS


def fixture_cabinet(folder: Path, eds_text: str) -> CabinetConfig:
    """A one-axis cabinet (CSP, 1 ms cycle, heartbeat period 100 ms) on a channel of its own."""
    path = cabinet(folder, eds_text, axis="rated_torque = 1.0\ninertia = 1.0\n"
                   "position_limits = [-3.0, 3.0]\nvelocity_limit = 5.0")
    path.write_text(path.read_text().replace('channel = "fixture"',
                                             f'channel = "guard-{uuid.uuid4().hex[:10]}"'))
    return load_cabinet(path, check_bus_load=False)


def _plan(cab: CabinetConfig) -> tuple[dict[tuple[int, int], int | float], list[str]]:
    done = commissioning_writes(cab, axis_layouts(cab))
    return {(w.index, w.subindex): w.value for w in done.writes}, done.notes


# -- (a) the plan ----------------------------------------------------------------------------


def test_a_drive_without_a_heartbeat_consumer_is_life_guarded(tmp_path: Path) -> None:
    cab = fixture_cabinet(tmp_path, guarded_eds())
    writes, notes = _plan(cab)
    assert (0x1016, 1) not in writes
    # guard time: the heartbeat period of the cabinet ([timeouts] heartbeat_producer, 100 ms);
    # life time factor 3; the heartbeat off (one error-control protocol per node)
    assert writes[(0x100C, 0)] == 100 and writes[(0x100D, 0)] == 3 and writes[(0x1017, 0)] == 0
    text = "\n".join(notes)
    assert "life-guarded instead" in text and "every 100 ms" in text, text
    assert "after 300 ms" in text and "no node guarding either" not in text, text
    done = commissioning_writes(cab, axis_layouts(cab))
    assert done.guarded() == {NODE: GuardTimes(100, 3)}
    assert done.heartbeat_producers() == frozenset()


def test_a_drive_without_a_heartbeat_producer_is_guarded_and_still_watches_the_master(
        tmp_path: Path) -> None:
    cab = fixture_cabinet(tmp_path, guarded_eds(drop=(0x1017,)))
    writes, notes = _plan(cab)
    assert writes[(0x1016, 1)] == (0x7F << 16) | 500  # the master's heartbeat, 500 ms
    assert writes[(0x100C, 0)] == 100 and writes[(0x100D, 0)] == 3
    assert "sends no heartbeat (no writable 0x1017): node guarding instead" in "\n".join(notes)
    assert commissioning_writes(cab, axis_layouts(cab)).guarded() == {NODE: GuardTimes(100, 3)}


def test_a_drive_with_both_heartbeat_objects_is_not_guarded(tmp_path: Path) -> None:
    writes, _ = _plan(fixture_cabinet(tmp_path, eds() + GUARD_OBJECTS))
    assert writes[(0x1017, 0)] == 100 and (0x1016, 1) in writes
    assert (0x100C, 0) not in writes and (0x100D, 0) not in writes


def test_a_drive_without_consumer_and_guard_time_keeps_the_note(tmp_path: Path) -> None:
    cab = fixture_cabinet(tmp_path, eds(drop=(0x1016,)))
    writes, notes = _plan(cab)
    assert (0x100C, 0) not in writes and writes[(0x1017, 0)] == 100
    assert "a lost master does not stop it (no node guarding either)" in "\n".join(notes)
    assert commissioning_writes(cab, axis_layouts(cab)).guarded() == {}


def test_the_doctor_shows_guarding_off_and_the_plan_that_sets_it(tmp_path: Path) -> None:
    cab = fixture_cabinet(tmp_path, guarded_eds())
    with VirtualCabinet(cab, clock="wall"):
        bus = open_bus(cab.bus)
        try:
            (report,) = doctor(cab, bus)
        finally:
            bus.shutdown()
    text = format_doctor([report])
    assert report.error is None, text
    assert "node guarding: off (guard time 0 ms, life time factor 0)" in text, text
    assert "noted: the drive has no writable 0x1016" in text, text
    assert "0x100C:00 = 100 (guard time, ms" in text and "0x100D:00 = 3" in text, text


# -- (b) master and virtual drive in-process ----------------------------------------------------


@dataclass
class Guarded:
    cabinet: CabinetConfig
    sim: VirtualCabinet
    master: Master
    sniffer: can.BusABC

    def remote_frames(self) -> list[can.Message]:
        out = []
        while (msg := self.sniffer.recv(0)) is not None:
            if msg.is_remote_frame:
                out.append(msg)
        return out


def _open(cab: CabinetConfig, fault: str | None = None) -> Guarded:
    sniffer = can.Bus(interface="virtual", channel=cab.bus.channel, receive_own_messages=False)
    sim = VirtualCabinet(cab, clock="sync")
    if fault is not None:
        sim.tap = FaultInjector([parse_fault_arg(fault)], sim)
    sim.start()
    master = Master(cab)
    master.configure()
    master.activate()
    return Guarded(cab, sim, master, sniffer)


@pytest.fixture
def guarded(tmp_path: Path) -> Iterator[Guarded]:
    g = _open(fixture_cabinet(tmp_path, guarded_eds()))
    yield g
    g.master.shutdown()
    g.sim.shutdown()
    g.sniffer.shutdown()
    assert g.sim.error is None, repr(g.sim.error)


def _cycles(m: Master, n: int) -> list[CycleReport]:
    reports = []
    for _ in range(n):
        reports.append(m.collect())
        m.send()
    return reports


def _until_lost(m: Master, max_cycles: int) -> tuple[int, CycleReport]:
    for k in range(max_cycles):
        report = m.collect()
        if report.lost_nodes:
            return k, report
        m.send()
    raise AssertionError(f"no node lost within {max_cycles} cycles")


def test_the_master_guards_the_drive_and_the_drive_answers(guarded: Guarded) -> None:
    m, drive = guarded.master, guarded.sim.drives[0]
    assert m.guarding is not None and m.guarding.nodes == {NODE}
    m.enable_all()
    reports = _cycles(m, 1000)  # 1 s of the virtual clock: ten guard times
    assert not [f for r in reports for f in r.faults], [f for r in reports for f in r.faults]
    assert not [r.lost_nodes for r in reports if r.lost_nodes]
    assert m.guarding.answers(NODE) >= 9
    frames = guarded.remote_frames()
    assert len(frames) >= 10 and all(
        f.arbitration_id == cob.heartbeat(NODE) and f.dlc == 1 and not f.is_extended_id
        for f in frames), frames
    # the drive's life guarding has started, and it has not tripped
    assert drive.supervision.guard_last_ns is not None and drive.fault is None
    assert drive.state == State.OPERATION_ENABLED


def test_a_silent_node_is_lost_with_the_reason(tmp_path: Path) -> None:
    # heartbeat_loss drops the drive's frames on 0x700 + node: its guarding answers; its
    # TPDOs keep coming, so the loss is the guarding's to find
    g = _open(fixture_cabinet(tmp_path, guarded_eds()), "heartbeat_loss@0.5s,node=1")
    try:
        m = g.master
        m.enable_all()
        k, report = _until_lost(m, 2000)
        assert report.lost_nodes == [NODE]
        assert 100 <= k <= 1000  # the fault comes at 0.5 s; then at most 300 ms + a guard time
        (fault,) = [f for f in report.faults if f.node_id == NODE]
        text = str(fault)
        assert "axis J1 (node 1): node guarding lost: no answer within its life time " \
               "(100 ms × 3)" in text, text
        assert "0x8130" in text and "life guard error" in text, text
        assert any(e.kind == "guarding-lost" for e in report.events)
        assert not [e for e in report.events if e.kind == "heartbeat-lost"]
        # reported once: the next cycles do not lose it again
        assert not [r.lost_nodes for r in _cycles(m, 50) if r.lost_nodes]
    finally:
        m.shutdown()
        g.sim.shutdown()
        g.sniffer.shutdown()


def test_the_demo_runs_on_a_guarded_drive(tmp_path: Path) -> None:
    cab = fixture_cabinet(tmp_path, guarded_eds())
    said: list[str] = []
    with VirtualCabinet(cab, clock="sync") as sim:
        master = Master(cab)
        result = run_demo(master, seconds=0.6, amplitude=0.05, say=said.append)
        drive = sim.drives[0]
        assert drive.fault is None and drive.supervision.guard_last_ns is not None
        # a clean end: the drive's life guarding is switched off before the master goes
        assert drive.store[(0x100C, 0)] == 0
    assert master.guarding is not None and master.guarding.answers(NODE) >= 6
    assert result.cycles >= 600 and result.missing_tpdos == 0, said


def test_a_drive_that_watches_the_master_but_sends_no_heartbeat_is_guarded(
        tmp_path: Path) -> None:
    g = _open(fixture_cabinet(tmp_path, guarded_eds(drop=(0x1017,))))
    try:
        m = g.master
        m.enable_all()
        reports = _cycles(m, 800)
        assert not [f for r in reports for f in r.faults]
        assert m.guarding is not None and m.guarding.answers(NODE) >= 7
    finally:
        m.shutdown()
        g.sim.shutdown()
        g.sniffer.shutdown()


def test_a_drive_that_sends_no_heartbeat_and_has_no_guarding_is_not_reported_lost(
        tmp_path: Path) -> None:
    # before, the master's heartbeat consumer reported it lost 350 ms after its boot-up
    g = _open(fixture_cabinet(tmp_path, eds(drop=(0x1017,))))
    try:
        m = g.master
        assert m.guarding is not None and m.guarding.nodes == frozenset()
        m.enable_all()
        reports = _cycles(m, 800)
        assert not [f for r in reports for f in r.faults]
        assert not g.remote_frames()  # nothing is guarded
    finally:
        m.shutdown()
        g.sim.shutdown()
        g.sniffer.shutdown()


# -- (c) the virtual drive's life guarding ------------------------------------------------------


def test_the_drive_faults_when_guarding_stops_after_it_started(guarded: Guarded) -> None:
    m, drive = guarded.master, guarded.sim.drives[0]
    m.enable_all()
    _cycles(m, 300)
    assert m.guarding is not None
    m.guarding.send_due = lambda: None  # type: ignore[method-assign]  # the master stops guarding
    emcy = []
    for _ in range(1000):
        report = m.collect()
        emcy += [e for e in report.events if e.kind == "emcy" and e.code == EMCY_HEARTBEAT]
        if emcy:
            break
        m.send()
    assert emcy, "no EMCY 0x8130 from the drive"
    assert drive.fault is not None and drive.fault[0] == EMCY_HEARTBEAT
    assert "life guarding" in drive.fault[1], drive.fault


def _drive(tmp_path: Path) -> tuple[VirtualDrive, list[can.Message]]:
    path = tmp_path / "drive.eds"
    path.write_text(guarded_eds())
    sent: list[can.Message] = []
    drive = VirtualDrive(NODE, load_dictionary(path, NODE), sent.append, fd=False)
    drive.power_on(0)
    return drive, sent


def _sdo_write(drive: VirtualDrive, key: tuple[int, int], data_type: int, value: int,
               now_ns: int) -> None:
    request = download_initiate_expedited(*key, encode(data_type, value))
    drive.receive(can.Message(arbitration_id=cob.sdo_rx(NODE), data=request,
                              is_extended_id=False), now_ns)


def _rtr(drive: VirtualDrive, now_ns: int) -> None:
    drive.receive(can.Message(arbitration_id=cob.heartbeat(NODE), is_remote_frame=True, dlc=1,
                              is_extended_id=False), now_ns)


def _emcy(sent: list[can.Message]) -> list[int]:
    return [int.from_bytes(bytes(m.data[:2]), "little") for m in sent
            if m.arbitration_id == cob.emcy(NODE)]


MS = 1_000_000


@pytest.mark.parametrize(("guard_ms", "factor", "faults"), [
    (100, 3, True), (0, 3, False), (100, 0, False)])
def test_life_guarding_needs_guard_time_and_factor_and_a_first_request(
        tmp_path: Path, guard_ms: int, factor: int, faults: bool) -> None:
    drive, sent = _drive(tmp_path)
    _sdo_write(drive, (0x100C, 0), DataType.UNSIGNED16, guard_ms, 0)
    _sdo_write(drive, (0x100D, 0), DataType.UNSIGNED8, factor, 0)
    assert drive.parameters.life_time_ns == guard_ms * factor * MS
    drive.tick(10_000 * MS)  # no request yet: life guarding has not started
    assert drive.fault is None
    t = 10_000 * MS
    for _ in range(5):  # requests every guard time: no fault
        _rtr(drive, t)
        t += 100 * MS
        drive.tick(t)
    assert drive.fault is None
    answers = [m for m in sent if m.arbitration_id == cob.heartbeat(NODE) and len(m.data) == 1]
    toggles = [m.data[0] & 0x80 for m in answers[-5:]]
    assert toggles == [0, 0x80, 0, 0x80, 0]  # the toggle alternates from 0 (CiA 301)
    drive.tick(t + 150 * MS)  # within the life time of the last request (at t - 100 ms)
    assert drive.fault is None
    drive.tick(t + 1000 * MS)  # the requests stopped
    if faults:
        assert drive.fault is not None and drive.fault[0] == EMCY_HEARTBEAT
        assert _emcy(sent)[-1] == EMCY_HEARTBEAT
    else:
        assert drive.fault is None and EMCY_HEARTBEAT not in _emcy(sent)


def test_reset_communication_stops_life_guarding_and_restarts_the_toggle(
        tmp_path: Path) -> None:
    drive, sent = _drive(tmp_path)
    _sdo_write(drive, (0x100C, 0), DataType.UNSIGNED16, 100, 0)
    _sdo_write(drive, (0x100D, 0), DataType.UNSIGNED8, 3, 0)
    _rtr(drive, 0)
    drive.receive(can.Message(arbitration_id=cob.NMT, is_extended_id=False,
                              data=encode_command(NmtCommand.RESET_COMMUNICATION, NODE)), 1)
    assert drive.parameters.life_time_ns == 0  # 0x100C, 0x100D back to their defaults
    assert drive.supervision.guard_last_ns is None
    drive.tick(10_000 * MS)
    assert drive.fault is None
    _rtr(drive, 10_000 * MS)
    assert sent[-1].data[0] == 0x7F  # PRE-OPERATIONAL, toggle 0 again


# -- (d) the toggle bit -------------------------------------------------------------------------


class _Clock:
    def __init__(self) -> None:
        self.ns = 0

    def __call__(self) -> int:
        return self.ns


def test_a_toggle_that_does_not_alternate_loses_the_node() -> None:
    clock, sent = _Clock(), []
    g = NodeGuarding({NODE: GuardTimes(100, 3)}, clock, sent.append)
    g.answer(NODE, b"\x05")  # before start: ignored
    g.start()
    g.send_due()
    assert len(sent) == 1 and sent[0].is_remote_frame and sent[0].dlc == 1
    g.send_due()  # not due again within the guard time
    assert len(sent) == 1
    g.answer(NODE, b"\x85")  # the first answer may carry either toggle
    g.answer(NODE, b"\x05")
    assert g.check() == [] and g.answers(NODE) == 2
    g.answer(NODE, b"\x05")  # the same toggle twice: an answer went missing
    ((node, why),) = g.check()
    assert node == NODE and "toggle bit of its answer did not alternate (0x05)" in why
    assert g.lost() == [NODE] and g.check() == []  # reported once
    g.answer(NODE, b"\x85")  # answers again: the sequence starts afresh
    assert g.lost() == [] and g.check() == []


def test_no_answer_within_the_life_time_loses_the_node_once() -> None:
    clock, sent = _Clock(), []
    g = NodeGuarding({NODE: GuardTimes(100, 3), 2: GuardTimes(50, 2)}, clock, sent.append)
    g.start()
    for _ in range(6):
        g.send_due()
        g.answer(NODE, bytes((0x05 | (0x80 if g.answers(NODE) % 2 else 0),)))
        clock.ns += 50 * MS
    # node 2 never answered: lost 100 ms after the start; node 1 answered every 100 ms
    assert [n for n, _ in g.check()] == [2]
    assert len([m for m in sent if m.arbitration_id == cob.heartbeat(NODE)]) == 3
    assert len([m for m in sent if m.arbitration_id == cob.heartbeat(2)]) == 6
    clock.ns += 300 * MS + 1
    ((node, why),) = g.check()
    assert node == NODE and "no answer within its life time (100 ms × 3)" in why
    assert g.check() == []


def test_a_missed_toggle_end_to_end_is_a_lost_node(guarded: Guarded) -> None:
    m = guarded.master
    m.enable_all()
    _cycles(m, 250)

    def skip_toggle(sim: VirtualCabinet) -> None:
        sim.drives[0].nmt._guard_toggle ^= 0x80  # the drive repeats its last toggle

    guarded.sim.inject(skip_toggle)
    _, report = _until_lost(m, 400)
    assert report.lost_nodes == [NODE]
    assert any("toggle bit of its answer did not alternate" in str(f) for f in report.faults)
