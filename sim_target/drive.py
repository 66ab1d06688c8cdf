"""A virtual CiA 402 servo drive: NMT slave, SDO server, PDOs on SYNC, EMCY, heartbeat, 402.

The drive is a pure protocol machine: :meth:`VirtualDrive.receive` takes each frame addressed to
the bus, ``send`` (injected) puts frames on it, and the cabinet calls :meth:`begin_step` /
:meth:`end_step` around one plant step per SYNC and :meth:`tick` with the time (ns).

Per SYNC (CiA 301 §7.2.5, timing contract of DESIGN.md): the RPDOs buffered since the last SYNC
take effect, the 402 state machine advances one step, the motor command for this step is formed;
after the plant step the actual values are sampled, following error and software limits are
checked, and the synchronous TPDOs are sent.

Wire units: position counts (0x608F increments per motor revolution), velocity counts/s, torque
per mille of 0x6076 (mN·m). Faults send an EMCY with the CiA 301/402 code; a fault reset (rising
edge of controlword bit 7) clears the latched fault and sends EMCY 0x0000.

Cost per SYNC: the objects a step reads that only a write through the object store changes
(units 0x608F, rated torque 0x6076, mode 0x6060, gains 0x2010, gear 0x6091, max torque 0x6072,
software limits 0x607D, the cycle period, the following-error window, quick stop option, STO,
heartbeat objects) are read into one :class:`_Parameters` when
:attr:`~sim_target.object_store.ObjectStore.generation` has moved (an SDO write, an RPDO mapping
one of them, a reset), not at every step. The per-cycle values (actual values, statusword, the
RPDO setpoints) go straight to the store's dictionary. ``cia402.drive_step`` is pure: a step
whose inputs are those of the last one (a drive holding its state) reuses its result. The
frames sent are :class:`_Frame`, which python-can's ``virtual`` bus copies cheaply.
"""

from __future__ import annotations

import copy
import math
import operator
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any

import can

from drivers.cabinet import CYCLIC_MODES
from drivers.canopen import cia402, cob, emcy, nmt
from drivers.canopen.bus import frame
from drivers.canopen.cia402 import Mode, State
from drivers.canopen.eds import Dictionary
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
from drivers.canopen.pdo import FrameCodec, PdoMap, compile_frame
from drivers.canopen.sdo_codec import ABORT_INVALID_VALUE, SdoAbort
from sim_target.object_store import ObjectStore, is_pdo_comm, is_pdo_map
from sim_target.plant import AxisCommand, AxisState
from sim_target.sdo_server import SdoServer
from sim_target.servo import AxisServo, ServoGains

SAFE_TORQUE_OFF: ObjectKey = (0x2100, 0)  # manufacturer object of our EDS

EMCY_FOLLOWING_ERROR = 0x8611
EMCY_SOFTWARE_LIMIT = 0x8612
EMCY_HEARTBEAT = 0x8130
EMCY_COMMUNICATION = 0x8100
EMCY_PDO_LENGTH = 0x8210
EMCY_PDO_TOO_LONG = 0x8220
EMCY_SYNC = 0x8700
EMCY_EXCESS_TORQUE = 0x8311

_REGISTER_FOR = {0x8: 0x10, 0x2: 0x02, 0x3: 0x04, 0x4: 0x08}  # code class -> error register bit

#: Objects an RPDO may write straight into the store's dictionary: setpoints, no parameter of
#: :class:`_Parameters`. An RPDO mapping anything else writes through the store.
_SETPOINTS = frozenset({CONTROLWORD, TARGET_POSITION, TARGET_VELOCITY, TARGET_TORQUE,
                        VELOCITY_OFFSET, TORQUE_OFFSET})

_SW_REMOTE = int(cia402.StatusBit.REMOTE)
_SW_VOLTAGE_ENABLED = int(cia402.StatusBit.VOLTAGE_ENABLED)
_SW_INTERNAL_LIMIT = int(cia402.StatusBit.INTERNAL_LIMIT_ACTIVE)
_SW_FOLLOWS = int(cia402.StatusBit.MODE_SPECIFIC_12)  # the drive follows the command value
_SW_FOLLOWING_ERROR = int(cia402.StatusBit.MODE_SPECIFIC_13)  # following error (CSP)

# The cycle's enum members as module constants: a lookup such as ``Mode.CSP`` costs about as
# much as a function call in Python 3.11, and a step makes dozens. The CiA 402 and NMT
# predicates stay cia402's and nmt's own (one table for master and drive).
_CSP, _CSV, _CST = Mode.CSP, Mode.CSV, Mode.CST
_ENABLED, _FAULT = State.OPERATION_ENABLED, State.FAULT
_STOPPING = frozenset({State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE})

_MODES = {int(m): m for m in Mode}


@dataclass
class _Rpdo:
    codec: FrameCodec
    keys: tuple[ObjectKey, ...]
    synchronous: bool
    setpoints_only: bool  # all of keys in _SETPOINTS
    latched: tuple[int, ...] | None = None


@dataclass
class _Tpdo:
    codec: FrameCodec
    read: Callable[[Mapping[ObjectKey, object]], tuple[int, ...]]  # the mapped values, in order
    every: int  # send on every n-th SYNC


@dataclass(frozen=True, slots=True)
class _Parameters:
    """What a step reads from the objects that only a write through the store changes; read
    at store generation ``generation`` (motor side, SI)."""

    generation: int
    counts_per_rad: float  # encoder counts per motor radian, 0x608F
    rated_torque: float  # N·m, 0x6076
    torque_limit: float  # N·m, 0x6072 (per mille of rated)
    mode: int  # 0x6060
    gains: ServoGains  # 0x2010, link side
    gear_ratio: float  # motor revolutions per shaft revolution, 0x6091
    cycle_time: float  # s, 0x1006 (µs), else 0x60C2
    position_min: int  # counts, 0x607D
    position_max: int
    following_window: int  # counts, 0x6065
    following_timeout_ns: int  # 0x6066 (ms)
    quick_stop_option: int  # 0x605A
    safe_torque_off: int  # 0x2100
    heartbeat_ms: int  # producer period, 0x1017
    consumer: int  # heartbeat consumer, 0x1016 sub 1: node << 16 | timeout (ms)

    @classmethod
    def read(cls, store: ObjectStore) -> _Parameters:
        get = store.get_int
        increments, revs = get((0x608F, 1)), get((0x608F, 2)) or 1
        cpr = increments / revs / (2.0 * math.pi)
        rated = get((0x6076, 0)) / 1000.0
        period = get((0x1006, 0))
        default = ServoGains()
        return cls(
            generation=store.generation, counts_per_rad=cpr, rated_torque=rated,
            torque_limit=get((0x6072, 0)) * rated / 1000.0, mode=get(MODES_OF_OPERATION),
            gains=ServoGains(*(_real(store.values, (0x2010, sub), fallback) for sub, fallback
                               in enumerate((default.kp, default.kv, default.ki), start=1))),
            gear_ratio=get((0x6091, 1)) / (get((0x6091, 2)) or 1),
            cycle_time=(period * 1e-6 if period
                        else get((0x60C2, 1)) * 10.0 ** get((0x60C2, 2))),
            position_min=get((0x607D, 1)), position_max=get((0x607D, 2)),
            following_window=get((0x6065, 0)),
            following_timeout_ns=get((0x6066, 0)) * 1_000_000,
            quick_stop_option=get((0x605A, 0)), safe_torque_off=get(SAFE_TORQUE_OFF),
            heartbeat_ms=get((0x1017, 0)), consumer=get((0x1016, 1)))


class _Frame(can.Message):
    """A frame of the drive (``drivers.canopen.bus.frame``), cheap to deep-copy.

    python-can's ``virtual`` bus deep-copies every frame for every receiver, and
    ``can.Message.__deepcopy__`` copies the ``bytearray`` data through ``copy.deepcopy``'s
    generic ``__reduce_ex__`` path: half the cost of a send, and a drive sends a TPDO on every
    SYNC. The copy is the same: a ``can.Message`` with the same fields and data of its own.
    """

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any] | None) -> can.Message:
        channel = self.channel if self.channel is None else copy.deepcopy(self.channel, memo)
        return can.Message(
            timestamp=self.timestamp, arbitration_id=self.arbitration_id,
            is_extended_id=self.is_extended_id, is_remote_frame=self.is_remote_frame,
            is_error_frame=self.is_error_frame, channel=channel,
            dlc=self.dlc, data=bytearray(self.data), is_fd=self.is_fd, is_rx=self.is_rx,
            bitrate_switch=self.bitrate_switch, error_state_indicator=self.error_state_indicator)


@dataclass
class DriveCounters:
    rpdo_wrong_length: int = 0
    rpdo_ignored: int = 0  # PDOs received outside OPERATIONAL
    syncs: int = 0
    emcy_sent: int = 0


class VirtualDrive:
    """One CiA 402 drive on the bus. Frames in by :meth:`receive`, out through ``send``."""

    def __init__(self, node_id: int, dictionary: Dictionary, send: Callable[[can.Message], None],
                 *, fd: bool) -> None:
        self.node_id = node_id
        self.fd = fd
        self._send = send
        self.store = ObjectStore(dictionary, fd=fd)
        self.store.on_write = self._on_sdo_write
        self.store.before_write = self._check_sdo_write
        self.sdo = SdoServer(node_id, self.store)
        self.counters = DriveCounters()
        self.nmt_state = nmt.NmtState.BOOTUP
        self.state = State.NOT_READY_TO_SWITCH_ON
        self.fault: tuple[int, str] | None = None
        self._fault_unpowered = False
        self._guard_toggle = 0
        self._prev_cw = 0
        self._rpdos: dict[int, _Rpdo] = {}
        self._tpdos: list[_Tpdo] = []
        self._pdo_dirty = True
        self._params_read: _Parameters | None = None
        self._step_inputs: tuple[object, ...] | None = None  # of the last cia402.drive_step
        self._step_output = cia402.Step(self.state, None)
        self._stop_velocity: float | None = None  # rad/s motor, ramp during quick stop / fault
        self._hold: float | None = None  # rad motor, held position when stopped in quick stop
        self._fe_since_ns: int | None = None
        self._last_target: float | None = None
        self._now_ns = 0
        self._hb_next_ns: int | None = None
        self._consumer_last_ns: int | None = None
        self._last_sync_ns: int | None = None
        self.sync_timeout_ns: int | None = None  # set by a wall-clock cabinet
        self._actual = AxisState()
        self.torque_driven = False  # the plant takes torque only: run the drive's own loops
        self.servo = AxisServo()
        self._cob_heartbeat = cob.heartbeat(node_id)
        self._cob_sdo_rx = cob.sdo_rx(node_id)

    # -- units ------------------------------------------------------------------------------
    def _params(self) -> _Parameters:
        """The parameters, read again if anything was written through the store since."""
        p = self._params_read
        if p is None or p.generation != self.store.generation:
            p = self._params_read = _Parameters.read(self.store)
        return p

    @property
    def counts_per_rad(self) -> float:
        """Encoder counts per motor radian from 0x608F."""
        return self._params().counts_per_rad

    @property
    def rated_torque(self) -> float:
        """Motor rated torque 0x6076 in N·m."""
        return self._params().rated_torque

    @property
    def mode(self) -> int:
        return self._params().mode

    def set_actual(self, state: AxisState) -> None:
        """Place the motor (start pose); updates the actual-value objects."""
        self._actual = AxisState(state.position, state.velocity, state.torque)
        self._sample(self._params())

    # -- lifecycle ------------------------------------------------------------------------------
    def power_on(self, now_ns: int = 0) -> None:
        """Boot: defaults from the EDS, boot-up message, PRE-OPERATIONAL, 402 initialised."""
        self.store.reset()
        self._reset_communication(now_ns)
        self.state = cia402.power_on().state
        self._step_402(0, self._params())
        self._sample(self._params())

    def _reset_communication(self, now_ns: int) -> None:
        self.nmt_state = nmt.NmtState.BOOTUP
        self._pdo_dirty = True
        self._consumer_last_ns = None
        self._send_frame(cob.heartbeat(self.node_id), nmt.encode_heartbeat(nmt.NmtState.BOOTUP))
        self.nmt_state = nmt.NmtState.PRE_OPERATIONAL
        self._hb_next_ns = now_ns

    # -- frames in ------------------------------------------------------------------------------
    def receive(self, msg: can.Message, now_ns: int) -> None:
        """Handle one frame from the bus (the cabinet passes every frame to every drive)."""
        self._now_ns = now_ns
        can_id = msg.arbitration_id
        if msg.is_error_frame or msg.is_extended_id:
            return
        if msg.is_remote_frame:
            if can_id == self._cob_heartbeat:  # node guarding (CiA 301 §7.2.8.3.2.1)
                self._send_frame(can_id, bytes((self._guard_toggle | int(self.nmt_state),)))
                self._guard_toggle ^= 0x80
            return
        if can_id == cob.NMT:
            self._on_nmt(bytes(msg.data), now_ns)
        elif can_id == self._cob_sdo_rx:
            if nmt.sdo_allowed(self.nmt_state):
                reply = self.sdo.handle(bytes(msg.data))
                if reply is not None:
                    self._send_frame(cob.sdo_tx(self.node_id), reply)
        elif can_id == cob.heartbeat(self._consumed_node()):
            self._consumer_last_ns = now_ns
        elif can_id in self._rpdos_compiled():
            self._on_rpdo(can_id, msg)

    def _on_nmt(self, data: bytes, now_ns: int) -> None:
        try:
            command, target = nmt.decode_command(data)
        except ValueError:
            return
        if not nmt.addressed_to(target, self.node_id):
            return
        before = self.nmt_state
        if command == nmt.NmtCommand.RESET_NODE:
            self.power_on(now_ns)
        elif command == nmt.NmtCommand.RESET_COMMUNICATION:
            self.store.reset(communication_only=True)
            self._reset_communication(now_ns)
        else:
            self.nmt_state = nmt.STATE_AFTER[command]
            if self.nmt_state == nmt.NmtState.OPERATIONAL:
                self._rpdos_compiled()
        if before == nmt.NmtState.OPERATIONAL and self.nmt_state != before \
                and cia402.produces_torque(self.state):
            self.raise_fault(EMCY_COMMUNICATION, f"left OPERATIONAL ({command.name}) while powered")

    def _on_rpdo(self, can_id: int, msg: can.Message) -> None:
        if not nmt.pdo_allowed(self.nmt_state):
            self.counters.rpdo_ignored += 1
            return
        rpdo = self._rpdos[can_id]
        try:
            values = rpdo.codec.unpack(msg.data)
        except ValueError:
            self.counters.rpdo_wrong_length += 1
            code = EMCY_PDO_TOO_LONG if len(msg.data) > rpdo.codec.wire_len else EMCY_PDO_LENGTH
            self.send_emcy(code)
            return
        if rpdo.synchronous:
            rpdo.latched = values
            return
        self._apply(rpdo, values)  # event-driven RPDO: takes effect at once
        if CONTROLWORD in rpdo.keys:
            self._step_402(self.store.get_int(CONTROLWORD), self._params())

    def _apply(self, rpdo: _Rpdo, values: tuple[int, ...]) -> None:
        store = self.store.values if rpdo.setpoints_only else self.store  # else: counted
        for key, value in zip(rpdo.keys, values, strict=True):
            store[key] = value

    def _on_sdo_write(self, key: ObjectKey) -> None:
        if is_pdo_comm(key[0]) or is_pdo_map(key[0]):
            self._pdo_dirty = True
        elif key == CONTROLWORD:
            self._step_402(self.store.get_int(CONTROLWORD), self._params())
        elif key == (0x1017, 0):
            self._hb_next_ns = self._now_ns

    def _check_sdo_write(self, key: ObjectKey, value: object) -> None:
        if key == MODES_OF_OPERATION and value not in CYCLIC_MODES:
            raise SdoAbort(ABORT_INVALID_VALUE)  # this drive implements CSP, CSV and CST only

    def _consumed_node(self) -> int:
        return (self._params().consumer >> 16) & 0x7F

    # -- PDO configuration ------------------------------------------------------------------
    def _rpdos_compiled(self) -> dict[int, _Rpdo]:
        if self._pdo_dirty:
            self._compile_pdos()
        return self._rpdos

    def _compile_pdos(self) -> None:
        self._rpdos, self._tpdos = {}, []
        for n in range(4):
            for is_rx in (True, False):
                comm = (0x1400 if is_rx else 0x1800) + n
                if (comm, 1) not in self.store.values or not self.store.pdo_enabled(comm):
                    continue
                entries = tuple(self.store.mapping(comm + 0x200))
                if not entries:
                    continue
                cob_id = self.store.get_int((comm, 1)) & cob.COB_ID_MASK
                ttype = self.store.get_int((comm, 2))
                codec = compile_frame([(0, PdoMap(n + 1, is_rx, cob_id, entries, self.fd, ttype))])
                keys = tuple(f.key for f in codec.fields)
                if is_rx:
                    self._rpdos[cob_id] = _Rpdo(codec, keys, ttype <= 240,
                                                _SETPOINTS.issuperset(keys))
                else:
                    self._tpdos.append(_Tpdo(codec, _reader(keys),
                                             max(1, ttype) if ttype <= 240 else 1))
        self._pdo_dirty = False

    # -- cycle ------------------------------------------------------------------------------
    def begin_step(self, now_ns: int) -> AxisCommand:
        """On SYNC: latch RPDOs, advance the state machine, and form this step's motor command."""
        self._now_ns = self._last_sync_ns = now_ns
        self.counters.syncs += 1
        if self._pdo_dirty:
            self._compile_pdos()
        for rpdo in self._rpdos.values():
            if rpdo.latched is not None:
                self._apply(rpdo, rpdo.latched)
                rpdo.latched = None
        p = self._params()
        self._step_402(self.store.get_int(CONTROLWORD), p)
        return self._command(p)

    def end_step(self, actual: AxisState, dt: float) -> None:
        """After the plant step: sample actual values, supervise, send synchronous TPDOs.

        ``actual`` is copied (a plant may hand out its own state object), as Python floats (a
        numpy scalar costs several times more in every operation that follows)."""
        a = self._actual
        a.position, a.velocity = float(actual.position), float(actual.velocity)
        a.torque = float(actual.torque)
        p = self._params()
        self._supervise(p)
        self._sample(p)
        if nmt.pdo_allowed(self.nmt_state):
            syncs, values = self.counters.syncs, self.store.values
            for tpdo in self._tpdos:
                if syncs % tpdo.every == 0:
                    data = tpdo.codec.pack(tpdo.read(values))
                    self._send(frame(tpdo.codec.cob_id, data, self.fd, kind=_Frame))

    def _command(self, p: _Parameters) -> AxisCommand:
        command = self._setpoint(p)
        if not self.torque_driven or not command.powered:
            self.servo.reset()
            return command
        mode = command.mode
        command.torque = self.servo.torque(
            mode, p.gains, p.gear_ratio, target=command.position
            if mode == _CSP else command.velocity if mode == _CSV
            else command.torque, velocity_offset=command.velocity if mode == _CSP
            else 0.0, torque_offset=command.torque if mode != _CST else 0.0,
            position=self._actual.position, velocity=self._actual.velocity,
            torque_limit=p.torque_limit, dt=p.cycle_time)
        command.mode = _CST  # the plant is driven by the loops' torque
        return command

    @property
    def gains(self) -> ServoGains:
        """Servo loop gains from 0x2010 (link side)."""
        return replace(self._params().gains)

    @property
    def gear_ratio(self) -> float:
        """Motor revolutions per shaft revolution, 0x6091."""
        return self._params().gear_ratio

    def _setpoint(self, p: _Parameters) -> AxisCommand:
        """This step's command in the mode's own terms (motor side)."""
        a = self._actual
        state = self.state
        if state in _STOPPING:
            return self._stopping_command(p)
        self._stop_velocity, self._hold = None, None
        mode = _mode(p.mode)
        if not cia402.follows_setpoint(state):
            return AxisCommand(mode, False, a.position, 0.0, 0.0)
        cpr, rated = p.counts_per_rad, p.rated_torque
        store = self.store.values
        vel_offset = _get(store, VELOCITY_OFFSET) / cpr
        torque_offset = _get(store, TORQUE_OFFSET) * rated / 1000.0
        if mode == _CSP:
            target = self._clamp(self.store.get_int(TARGET_POSITION), p)
            self._last_target = target / cpr
            return AxisCommand(mode, True, target / cpr, vel_offset, torque_offset)
        if mode == _CSV:
            return AxisCommand(mode, True, a.position,
                               _get(store, TARGET_VELOCITY) / cpr + vel_offset, torque_offset)
        torque = (_get(store, TARGET_TORQUE) * rated / 1000.0) + torque_offset
        limit = p.torque_limit
        return AxisCommand(mode, True, a.position, 0.0, max(-limit, min(limit, torque)))

    def _stopping_command(self, p: _Parameters) -> AxisCommand:
        """Quick stop / fault reaction: ramp the velocity to zero at 0x6085, then hold."""
        decel = self.store.get_int((0x6085, 0)) / p.counts_per_rad
        dt = p.cycle_time
        if self._hold is not None:
            return AxisCommand(Mode.CSP, True, self._hold, 0.0, 0.0)
        if self._stop_velocity is None:
            self._stop_velocity = self._actual.velocity
        v = self._stop_velocity
        v = math.copysign(max(0.0, abs(v) - decel * dt), v)
        self._stop_velocity = v
        if v == 0.0:
            self._hold = self._actual.position
        return AxisCommand(Mode.CSV, True, self._actual.position, v, 0.0)

    @property
    def cycle_time(self) -> float:
        """SYNC period from 0x1006 (µs), else 0x60C2; s."""
        return self._params().cycle_time

    @property
    def stopped(self) -> bool:
        return self._hold is not None

    @staticmethod
    def _clamp(target: int, p: _Parameters) -> int:
        return min(max(target, p.position_min), p.position_max)

    def _supervise(self, p: _Parameters) -> None:
        if not cia402.follows_setpoint(self.state):
            self._fe_since_ns = None
            return
        cpr = p.counts_per_rad
        actual = self._actual.position * cpr
        if p.mode == _CSP and self._last_target is not None:
            error = self._last_target * cpr - actual
            self.store.values[FOLLOWING_ERROR_ACTUAL] = round(error)
            window = p.following_window
            if abs(error) > window:
                if self._fe_since_ns is None:
                    self._fe_since_ns = self._now_ns
                if self._now_ns - self._fe_since_ns >= p.following_timeout_ns:
                    self.raise_fault(EMCY_FOLLOWING_ERROR,
                                     f"following error {error:.0f} counts > window {window}")
            else:
                self._fe_since_ns = None
        lo, hi = p.position_min, p.position_max
        if not lo <= actual <= hi:
            self.raise_fault(EMCY_SOFTWARE_LIMIT,
                             f"position {actual:.0f} counts outside software limits [{lo}, {hi}]")

    def _sample(self, p: _Parameters) -> None:
        cpr = p.counts_per_rad
        a = self._actual
        values = self.store.values
        values[POSITION_ACTUAL] = _i32(round(a.position * cpr))
        values[VELOCITY_ACTUAL] = _i32(round(a.velocity * cpr))
        values[TORQUE_ACTUAL] = _i16(round(a.torque / p.rated_torque * 1000.0))
        values[STATUSWORD] = self._statusword(p)
        values[MODES_OF_OPERATION_DISPLAY] = p.mode

    def _statusword(self, p: _Parameters) -> int:
        state = self.state
        bits = _SW_REMOTE
        if cia402.produces_torque(state):
            bits |= _SW_VOLTAGE_ENABLED
        if p.mode == _CSP \
                and not p.position_min <= self.store.get_int(TARGET_POSITION) <= p.position_max:
            bits |= _SW_INTERNAL_LIMIT
        if cia402.follows_setpoint(state):
            bits |= _SW_FOLLOWS
        if self._fe_since_ns is not None:
            bits |= _SW_FOLLOWING_ERROR
        return cia402.encode_state(state, bits)

    # -- state machine and faults ---------------------------------------------------------------
    def _step_402(self, controlword: int, p: _Parameters) -> None:
        edge = controlword & 0x80 and not self._prev_cw & 0x80
        if self.state is _FAULT and edge and self.fault is not None:
            # Rising edge of fault reset: the latched fault is cleared, and the drive leaves FAULT
            # in this same step (transition 15). A cause still present faults it again.
            self.fault = None
            self.store[ERROR_CODE] = 0
            self.store[(0x1001, 0)] = 0
            self.send_emcy(0x0000)
        stopped = self._hold is not None
        inputs = (self.state, controlword, self._prev_cw, self.fault is not None,
                  p.quick_stop_option, stopped, stopped or self._fault_unpowered)
        if inputs == self._step_inputs:
            step = self._step_output  # the same inputs as last time: the same (pure) step
        else:
            step = cia402.drive_step(
                self.state, controlword, self._prev_cw, fault=self.fault is not None,
                quick_stop_option=p.quick_stop_option, quick_stop_done=stopped,
                fault_reaction_done=stopped or self._fault_unpowered)
            self._step_inputs, self._step_output = inputs, step
        self._prev_cw = controlword
        if p.safe_torque_off and step.transition in (3, 4):
            step = cia402.Step(self.state, None)  # STO asserted: power stage may not switch on
        if step.state is not self.state and step.state is _ENABLED:
            # Enabling in CSP: supervise from the first new target, not from a stale one.
            self._last_target = None
        self.state = step.state
        self.store.values[STATUSWORD] = self._statusword(p)

    def raise_fault(self, code: int, reason: str) -> None:
        """Latch a fault (if none is latched) and send its EMCY."""
        if self.fault is not None:
            return
        self.fault = (code, reason)
        self._fault_unpowered = not cia402.produces_torque(self.state)
        register = 0x01 | _REGISTER_FOR.get(code >> 12, 0)
        self.store[ERROR_CODE] = code
        self.store[(0x1001, 0)] = register
        self.send_emcy(code, reason.encode("ascii", "replace")[:5])
        cw = self.store.get_int(CONTROLWORD)
        self._step_402(cw, self._params())  # 13: fault reaction active
        if self._fault_unpowered:
            self._step_402(cw, self._params())  # 14: nothing to stop, straight to FAULT

    def send_emcy(self, code: int, vendor: bytes = b"") -> None:
        register = self.store.get_int((0x1001, 0))
        self.counters.emcy_sent += 1
        self._send_frame(cob.emcy(self.node_id), emcy.encode(code, register, vendor))

    def _send_frame(self, can_id: int, data: bytes) -> None:
        self._send(frame(can_id, data, kind=_Frame))

    # -- time -----------------------------------------------------------------------------
    def tick(self, now_ns: int) -> None:
        """Time-driven duties: heartbeat producer, heartbeat consumer, SYNC watchdog."""
        self._now_ns = now_ns
        p = self._params()
        period_ms = p.heartbeat_ms
        if period_ms and self._hb_next_ns is not None and now_ns >= self._hb_next_ns:
            self._send_frame(self._cob_heartbeat, nmt.encode_heartbeat(self.nmt_state))
            self._hb_next_ns = max(self._hb_next_ns + period_ms * 1_000_000, now_ns)
        consumer = p.consumer
        timeout_ms = consumer & 0xFFFF
        if timeout_ms and self._consumer_last_ns is not None \
                and now_ns - self._consumer_last_ns > timeout_ms * 1_000_000:
            self._consumer_last_ns = None
            self.raise_fault(EMCY_HEARTBEAT,
                             f"heartbeat of node {self._consumed_node()} lost")
        if self.sync_timeout_ns is not None and self._last_sync_ns is not None \
                and cia402.produces_torque(self.state) \
                and now_ns - self._last_sync_ns > self.sync_timeout_ns:
            self._last_sync_ns = None
            self.raise_fault(EMCY_SYNC, "SYNC lost")

    def next_deadline_ns(self) -> int | None:
        """When :meth:`tick` has something to do next (heartbeat producer)."""
        return self._hb_next_ns if self._params().heartbeat_ms else None


def _mode(value: int) -> Mode:
    """``Mode(value)`` (ValueError for a value that is no mode), without an enum call."""
    mode = _MODES.get(value)
    return mode if mode is not None else Mode(value)


def _reader(keys: tuple[ObjectKey, ...]) -> Callable[[Mapping[ObjectKey, object]],
                                                      tuple[int, ...]]:
    """A function of the store's values: the values of ``keys``, as a tuple."""
    if len(keys) == 1:
        key = keys[0]
        return lambda values: (values[key],)  # type: ignore[return-value]
    return operator.itemgetter(*keys)


def _get(store: Mapping[ObjectKey, object], key: ObjectKey) -> int:
    value = store.get(key, 0)
    return value if isinstance(value, int) else 0


def _real(store: Mapping[ObjectKey, object], key: ObjectKey, default: float) -> float:
    value = store.get(key, default)
    return float(value) if isinstance(value, int | float) else default


def _i32(value: int) -> int:
    return value if -(2**31) <= value < 2**31 else max(-(2**31), min(2**31 - 1, value))


def _i16(value: int) -> int:
    return value if -(2**15) <= value < 2**15 else max(-(2**15), min(2**15 - 1, value))
