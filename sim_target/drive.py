"""A virtual CiA 402 servo drive: its parts composed into one node, and the frames routed to
them. ``receive`` takes every frame on the bus, ``send`` (injected) puts the drive's frames on
it; the cabinet calls ``begin_step`` / ``end_step`` around each plant step and ``tick`` with the
time."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace

import can

from drivers.canopen import cia402, cob, nmt
from drivers.canopen.bus import frame
from drivers.canopen.cia402 import State
from drivers.canopen.eds import Dictionary
from drivers.canopen.nmt import NmtCommand, NmtState
from drivers.canopen.objects import (
    CONTROLWORD,
    ERROR_CODE,
    FOLLOWING_ERROR_ACTUAL,
    MODES_OF_OPERATION,
    MODES_OF_OPERATION_DISPLAY,
    POSITION_ACTUAL,
    STATUSWORD,
    TARGET_POSITION,
    TARGET_TORQUE,
    TARGET_VELOCITY,
    TORQUE_ACTUAL,
    TORQUE_OFFSET,
    VELOCITY_ACTUAL,
    VELOCITY_OFFSET,
    ObjectKey,
)
from drivers.canopen.units import MotorUnits
from sim_target.device_control import DeviceControl
from sim_target.drive_frame import DriveFrame
from sim_target.drive_parameters import ParameterCache, Parameters
from sim_target.emcy_producer import EMCY_COMMUNICATION, ERROR_REGISTER, EmcyProducer
from sim_target.factory import Factory, served_dictionary
from sim_target.nmt_slave import NmtSlave
from sim_target.object_store import ObjectStore, is_pdo_comm, is_pdo_map
from sim_target.pdo_image import PdoImage
from sim_target.plant import AxisCommand, AxisState
from sim_target.sdo_server import SdoServer
from sim_target.servo import AxisServo, ServoGains
from sim_target.supervision import Supervision

log = logging.getLogger(__name__)

_HEARTBEAT_PERIOD: ObjectKey = (0x1017, 0)
_CYCLE_PERIOD: ObjectKey = (0x1006, 0)
#: The process values the drive's logic reads and writes every step: kept inside the drive
#: where its EDS lacks them (invisible over SDO and PDO).
PROCESS_VALUES = (CONTROLWORD, STATUSWORD, MODES_OF_OPERATION, MODES_OF_OPERATION_DISPLAY,
                  TARGET_POSITION, TARGET_VELOCITY, TARGET_TORQUE, VELOCITY_OFFSET,
                  TORQUE_OFFSET, POSITION_ACTUAL, VELOCITY_ACTUAL, TORQUE_ACTUAL,
                  FOLLOWING_ERROR_ACTUAL, ERROR_CODE, ERROR_REGISTER)


@dataclass
class DriveCounters:
    """What one drive has counted (a snapshot, :attr:`VirtualDrive.counters`)."""

    rpdo_wrong_length: int = 0
    rpdo_ignored: int = 0  # PDOs received outside OPERATIONAL
    syncs: int = 0
    emcy_sent: int = 0
    rpdo_refused: int = 0  # RPDO values of parameters the drive refused (kept what it had)


class VirtualDrive:
    """One CiA 402 drive on the bus. Frames in by :meth:`receive`, out through ``send``.

    Composed as python canopen composes a node: the object ``store`` and its ``sdo`` server,
    the ``nmt`` slave, the ``pdos``, the ``emcy`` producer, the CiA 402 ``control`` and the
    ``supervision``; the parameters they read come from one cache over the store
    (docs/virtual-drive-parameter-cache.md).

    ``dictionary``: the drive's EDS, the virtual drive's own or any vendor's; the drive serves
    it with its clock object 0x5FF0. ``factory``: what it was set up with for its machine and
    its defaults for the objects its EDS lacks (docs/virtual-drive-any-vendor-eds.md); ``where``
    names it in messages. ConfigError if the drive cannot work (no unit for its positions, no
    rated torque).

    Per SYNC (CiA 301 §7.2.5): :meth:`begin_step` applies the RPDOs buffered since the last
    SYNC, advances the state machine one step and forms the motor command; after the plant step
    :meth:`end_step` samples the actual values, checks following error and software limits,
    and sends the synchronous TPDOs. Wire units: those of the drive's factor group
    (:func:`drivers.canopen.units.motor_units`: for the virtual drive's own EDS, position counts
    of 0x608F increments per motor revolution, velocity counts/s), torque per mille of the rated
    torque 0x6076 (mN·m).
    """

    def __init__(self, node_id: int, dictionary: Dictionary, send: Callable[[can.Message], None],
                 *, fd: bool, factory: Factory | None = None, where: str | None = None) -> None:
        self.node_id = node_id
        self.fd = fd
        self._send = send
        factory = factory or Factory()
        where = where or f"node {node_id}"
        self.store = ObjectStore(served_dictionary(dictionary), fd=fd, factory=factory.values,
                                 internal=PROCESS_VALUES)
        if self.store.zero_defaults:
            keys = self.store.zero_defaults
            log.info("%s: %d objects of %s have no usable DefaultValue and start as zero: %s%s",
                     where, len(keys), dictionary.source or "its EDS",
                     ", ".join(f"0x{i:04X}:{s:02X}" for i, s in keys[:8]),
                     ", ..." if len(keys) > 8 else "")
        self._parameters = ParameterCache(self.store, factory, where)
        self._parameters.current()  # ConfigError here, before the drive is on a bus
        self.store.before_write = self._parameters.check_write
        self.store.on_write = self._on_sdo_write
        self.sdo = SdoServer(node_id, self.store)
        self._actual = AxisState()  # the motor as last sampled, shared with control/supervision
        self.nmt = NmtSlave(node_id, send)
        self.emcy = EmcyProducer(node_id, self.store, send)
        self.pdos = PdoImage(self.store, self.nmt, self.emcy, send, fd=fd)
        self.control = DeviceControl(self.store, self._actual, self.emcy,
                                     self._parameters.current)
        self.supervision = Supervision(self.store, self._actual, self.control)
        self._now_ns = 0
        self._cob_heartbeat = cob.heartbeat(node_id)
        self._cob_sdo_rx = cob.sdo_rx(node_id)
        self._cob_sdo_tx = cob.sdo_tx(node_id)

    # -- what the parts hold ------------------------------------------------------------------
    @property
    def state(self) -> State:
        """The CiA 402 state."""
        return self.control.state

    @property
    def fault(self) -> tuple[int, str] | None:
        """The latched fault: its EMCY code and reason."""
        return self.control.fault

    @property
    def nmt_state(self) -> NmtState:
        return self.nmt.state

    @property
    def torque_driven(self) -> bool:
        """The plant takes torque only: the drive runs its own loops (:attr:`servo`)."""
        return self.control.torque_driven

    @torque_driven.setter
    def torque_driven(self, value: bool) -> None:
        self.control.torque_driven = value

    @property
    def servo(self) -> AxisServo:
        return self.control.servo

    @property
    def stopped(self) -> bool:
        return self.control.stopped

    @property
    def sync_timeout_cycles(self) -> int | None:
        """SYNC watchdog in periods of 0x1006 (None: none), set by a wall-clock cabinet; it
        supervises only while 0x1006 ≠ 0."""
        return self.supervision.sync_timeout_cycles

    @sync_timeout_cycles.setter
    def sync_timeout_cycles(self, value: int | None) -> None:
        self.supervision.sync_timeout_cycles = value

    @property
    def sync_timeout_ns(self) -> int | None:
        """The SYNC watchdog's timeout now (ns; None: not supervised)."""
        cycles, period = self.sync_timeout_cycles, self._parameters.current().sync_period_ns
        return None if cycles is None or not period else cycles * period

    @property
    def counters(self) -> DriveCounters:
        """What the drive has counted so far."""
        pdos = self.pdos
        return DriveCounters(pdos.wrong_length, pdos.ignored, pdos.syncs, self.emcy.sent,
                             pdos.refused)

    # -- units ------------------------------------------------------------------------------
    @property
    def units(self) -> MotorUnits:
        """The drive's wire units per motor radian (its factor group) and its rated torque."""
        p = self._parameters.current()
        return MotorUnits(p.position_per_rad, p.velocity_per_rad_s, p.rated_torque)

    @property
    def rated_torque(self) -> float:
        """Motor rated torque in N·m: 0x6076, else the factory's."""
        return self._parameters.current().rated_torque

    @property
    def parameters(self) -> Parameters:
        """What a step reads from the drive's objects now (or the factory's defaults)."""
        return self._parameters.current()

    @property
    def mode(self) -> int:
        return self._parameters.current().mode

    @property
    def gains(self) -> ServoGains:
        """Servo loop gains from 0x2010 (link side)."""
        return replace(self._parameters.current().gains)

    @property
    def gear_ratio(self) -> float:
        """Motor revolutions per shaft revolution, 0x6091, else the factory's."""
        return self._parameters.current().gear_ratio

    @property
    def cycle_time(self) -> float:
        """SYNC period from 0x1006 (µs), else 0x60C2, else the factory's; s."""
        return self._parameters.current().cycle_time

    def set_actual(self, state: AxisState) -> None:
        """Place the motor (start pose); updates the actual-value objects."""
        a = self._actual
        a.position, a.velocity, a.torque = state.position, state.velocity, state.torque
        self.control.sample(self._parameters.current())

    # -- lifecycle ------------------------------------------------------------------------------
    def power_on(self, now_ns: int = 0) -> None:
        """Boot: defaults from the EDS, boot-up message, PRE-OPERATIONAL, 402 initialised."""
        self.store.reset()
        self._reset_communication(now_ns)
        self.control.power_on()
        self.control.sample(self._parameters.current())

    def _reset_communication(self, now_ns: int) -> None:
        self.pdos.invalidate()
        self.supervision.consumer_last_ns = self.supervision.guard_last_ns = None
        self.nmt.boot(now_ns)

    # -- frames in ------------------------------------------------------------------------------
    def receive(self, msg: can.Message, now_ns: int) -> None:
        """Handle one frame from the bus (the cabinet passes every frame to every drive)."""
        self._now_ns = now_ns
        can_id = msg.arbitration_id
        if msg.is_error_frame or msg.is_extended_id:
            return
        if msg.is_remote_frame:
            if can_id == self._cob_heartbeat:
                self.nmt.guard()
                self.supervision.guarded(now_ns)
            return
        if can_id == cob.NMT:
            self._on_nmt(bytes(msg.data), now_ns)
        elif can_id == self._cob_sdo_rx:
            if nmt.sdo_allowed(self.nmt.state):
                reply = self.sdo.handle(bytes(msg.data))
                if reply is not None:
                    self._send(frame(self._cob_sdo_tx, reply, kind=DriveFrame))
        elif can_id == self._parameters.current().consumed_heartbeat:
            self.supervision.consumer_last_ns = now_ns
        elif can_id in self.pdos.rpdos() and self.pdos.receive(can_id, msg.data):
            # an event-driven RPDO wrote the controlword: the state machine steps at once
            self.control.step(self.store.get_int(CONTROLWORD), self._parameters.current())

    def _on_nmt(self, data: bytes, now_ns: int) -> None:
        before = self.nmt.state
        command = self.nmt.command(data)
        if command is None:
            return
        if command == NmtCommand.RESET_NODE:
            self.power_on(now_ns)
        elif command == NmtCommand.RESET_COMMUNICATION:
            self.store.reset(communication_only=True)
            self._reset_communication(now_ns)
        elif self.nmt.state == NmtState.OPERATIONAL:
            self.pdos.rpdos()
        if before == NmtState.OPERATIONAL and self.nmt.state != before \
                and cia402.produces_torque(self.control.state):
            self.raise_fault(EMCY_COMMUNICATION, f"left OPERATIONAL ({command.name}) while powered")

    def _on_sdo_write(self, key: ObjectKey) -> None:
        if is_pdo_comm(key[0]) or is_pdo_map(key[0]):
            self.pdos.invalidate()
        elif key == CONTROLWORD:
            self.control.step(self.store.get_int(CONTROLWORD), self._parameters.current())
        elif key == _HEARTBEAT_PERIOD:
            self.nmt.restart_heartbeat(self._now_ns)
        elif key == _CYCLE_PERIOD:
            self.supervision.restart_sync_watchdog(self._now_ns)

    # -- cycle ------------------------------------------------------------------------------
    def begin_step(self, now_ns: int) -> AxisCommand:
        """On SYNC: latch RPDOs, advance the state machine, and form this step's motor command."""
        self._now_ns = self.supervision.last_sync_ns = now_ns
        self.pdos.on_sync()
        p = self._parameters.current()
        control = self.control
        control.step(self.store.get_int(CONTROLWORD), p)
        return control.command(p)

    def end_step(self, actual: AxisState, dt: float) -> None:
        """After the plant step: sample actual values, supervise, send synchronous TPDOs.

        ``actual`` is copied (a plant may hand out its own state object), as Python floats (a
        numpy scalar costs several times more in every operation that follows)."""
        a = self._actual
        a.position, a.velocity = float(actual.position), float(actual.velocity)
        a.torque = float(actual.torque)
        p = self._parameters.current()
        self.supervision.after_step(p, self._now_ns)
        self.control.sample(p)
        self.pdos.send_tpdos()

    # -- faults -----------------------------------------------------------------------------
    def raise_fault(self, code: int, reason: str) -> None:
        """Latch a fault (if none is latched) and send its EMCY."""
        self.control.raise_fault(code, reason)

    def send_emcy(self, code: int, vendor: bytes = b"") -> None:
        self.emcy.send(code, vendor)

    # -- time -----------------------------------------------------------------------------
    def tick(self, now_ns: int) -> None:
        """Time-driven duties: heartbeat producer, heartbeat consumer, life guarding, SYNC
        watchdog."""
        self._now_ns = now_ns
        p = self._parameters.current()
        nmt = self.nmt
        due = nmt.heartbeat_due_ns
        if p.heartbeat_ms and due is not None and now_ns >= due:
            nmt.send_heartbeat(now_ns, p.heartbeat_ms)
        self.supervision.tick(p, now_ns)

    def next_deadline_ns(self) -> int | None:
        """When :meth:`tick` has something to do next (heartbeat producer)."""
        return self.nmt.heartbeat_due_ns if self._parameters.current().heartbeat_ms else None
