"""The virtual drive's CiA 402 device control: the state machine, one step per SYNC (or per
controlword write), the motor command of the mode of operation, and the actual values and
statusword it reports."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

from drivers.canopen import cia402
from drivers.canopen.cia402 import Mode, State
from drivers.canopen.objects import (
    CONTROLWORD,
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
from sim_target.drive_parameters import Parameters
from sim_target.emcy_producer import EmcyProducer
from sim_target.object_store import ObjectStore
from sim_target.plant import AxisCommand, AxisState
from sim_target.servo import AxisServo

_SW_REMOTE = int(cia402.StatusBit.REMOTE)
_SW_VOLTAGE_ENABLED = int(cia402.StatusBit.VOLTAGE_ENABLED)
_SW_INTERNAL_LIMIT = int(cia402.StatusBit.INTERNAL_LIMIT_ACTIVE)
_SW_FOLLOWS = int(cia402.StatusBit.MODE_SPECIFIC_12)  # the drive follows the command value
_SW_FOLLOWING_ERROR = int(cia402.StatusBit.MODE_SPECIFIC_13)  # following error (CSP)

# The cycle's enum members as module constants: a lookup such as ``Mode.CSP`` costs about as
# much as a function call in Python 3.11, and a step makes dozens. The CiA 402 predicates stay
# cia402's own (one table for master and drive).
_CSP, _CSV, _CST = Mode.CSP, Mode.CSV, Mode.CST
_ENABLED, _FAULT = State.OPERATION_ENABLED, State.FAULT
_STOPPING = frozenset({State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE})


class DeviceControl:
    """The CiA 402 side of one drive over its ``store``; ``actual`` is the motor's state as
    last sampled (shared with the drive), ``params`` the drive's current parameters.

    ``torque_driven``: the plant takes torque only, so the drive's own loops (``servo``) turn
    CSP and CSV setpoints into a CST torque command. ``following_error`` is statusword bit 13,
    set by the drive's supervision.
    """

    def __init__(self, store: ObjectStore, actual: AxisState, emcy: EmcyProducer,
                 params: Callable[[], Parameters]) -> None:
        self.state = State.NOT_READY_TO_SWITCH_ON
        self.fault: tuple[int, str] | None = None
        self.following_error = False
        self.last_target: float | None = None  # rad motor, the CSP target of the last step
        self.torque_driven = False
        self.servo = AxisServo()
        self._store = store
        self._values = store.values
        self._actual = actual
        self._emcy = emcy
        self._params = params
        self._fault_unpowered = False
        self._prev_cw = 0
        self._step_inputs: tuple[object, ...] | None = None  # of the last cia402.drive_step
        self._step_output = cia402.Step(self.state, None)
        self._stop_velocity: float | None = None  # rad/s motor, ramp during quick stop / fault
        self._hold: float | None = None  # rad motor, held position when stopped in quick stop

    @property
    def stopped(self) -> bool:
        """A quick stop or fault reaction has ramped the motor to rest and holds it."""
        return self._hold is not None

    def power_on(self) -> None:
        """Transition 0 and the state machine's first step."""
        self.state = cia402.power_on().state
        self.step(0, self._params())

    # -- state machine and faults ---------------------------------------------------------------
    def step(self, controlword: int, p: Parameters) -> None:
        """One step of the state machine under ``controlword``; the statusword follows."""
        edge = controlword & 0x80 and not self._prev_cw & 0x80
        if self.state is _FAULT and edge and self.fault is not None:
            # Rising edge of fault reset: the latched fault is cleared, and the drive leaves FAULT
            # in this same step (transition 15). A cause still present faults it again.
            self.fault = None
            self._emcy.reset()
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
            self.last_target = None
        self.state = step.state
        self._values[STATUSWORD] = self.statusword(p)

    def raise_fault(self, code: int, reason: str) -> None:
        """Latch a fault (if none is latched), send its EMCY, start the fault reaction."""
        if self.fault is not None:
            return
        self.fault = (code, reason)
        self._fault_unpowered = not cia402.produces_torque(self.state)
        self._emcy.error(code, reason)
        cw = self._store.get_int(CONTROLWORD)
        self.step(cw, self._params())  # 13: fault reaction active
        if self._fault_unpowered:
            self.step(cw, self._params())  # 14: nothing to stop, straight to FAULT

    # -- motor command --------------------------------------------------------------------------
    def command(self, p: Parameters) -> AxisCommand:
        """This step's motor command (motor side); through the drive's own loops if
        ``torque_driven``."""
        command = self._setpoint(p)
        if not self.torque_driven or not command.powered:
            self.servo.reset()
            return command
        mode = command.mode
        a = self._actual
        command.torque = self.servo.torque(
            mode, p.gains, p.gear_ratio, target=command.position
            if mode == _CSP else command.velocity if mode == _CSV
            else command.torque, velocity_offset=command.velocity if mode == _CSP
            else 0.0, torque_offset=command.torque if mode != _CST else 0.0,
            position=a.position, velocity=a.velocity,
            torque_limit=p.torque_limit, dt=p.cycle_time)
        command.mode = _CST  # the plant is driven by the loops' torque
        return command

    def _setpoint(self, p: Parameters) -> AxisCommand:
        """This step's command in the mode's own terms (motor side)."""
        a = self._actual
        state = self.state
        if state in _STOPPING:
            return self._stopping_command(p)
        self._stop_velocity, self._hold = None, None
        mode = p.run_mode
        if mode is None:  # a mode the drive does not run (0: none yet): its brake holds it
            return AxisCommand(_CSP, False, a.position, 0.0, 0.0)
        if not cia402.follows_setpoint(state):
            return AxisCommand(mode, False, a.position, 0.0, 0.0)
        cpr, vpr, rated = p.position_per_rad, p.velocity_per_rad_s, p.rated_torque
        store = self._values
        vel_offset = _get(store, VELOCITY_OFFSET) / vpr
        torque_offset = _get(store, TORQUE_OFFSET) * rated / 1000.0
        if mode == _CSP:
            target = min(max(self._store.get_int(TARGET_POSITION), p.position_min),
                         p.position_max)
            self.last_target = target / cpr
            return AxisCommand(mode, True, target / cpr, vel_offset, torque_offset)
        if mode == _CSV:
            return AxisCommand(mode, True, a.position,
                               _get(store, TARGET_VELOCITY) / vpr + vel_offset, torque_offset)
        torque = (_get(store, TARGET_TORQUE) * rated / 1000.0) + torque_offset
        limit = p.torque_limit
        return AxisCommand(mode, True, a.position, 0.0, max(-limit, min(limit, torque)))

    def _stopping_command(self, p: Parameters) -> AxisCommand:
        """Quick stop / fault reaction: ramp the velocity to zero at 0x6085, then hold."""
        decel = p.quick_stop_deceleration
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

    # -- what the drive reports -----------------------------------------------------------------
    def sample(self, p: Parameters) -> None:
        """The actual values into the store in wire units (the drive's position and velocity
        units, torque per mille of the rated torque), with the statusword and the mode
        display."""
        a = self._actual
        values = self._values
        values[POSITION_ACTUAL] = _i32(round(a.position * p.position_per_rad))
        values[VELOCITY_ACTUAL] = _i32(round(a.velocity * p.velocity_per_rad_s))
        values[TORQUE_ACTUAL] = _i16(round(a.torque / p.rated_torque * 1000.0))
        values[STATUSWORD] = self.statusword(p)
        values[MODES_OF_OPERATION_DISPLAY] = p.mode

    def statusword(self, p: Parameters) -> int:
        state = self.state
        bits = _SW_REMOTE
        if cia402.produces_torque(state):
            bits |= _SW_VOLTAGE_ENABLED
        if p.mode == _CSP \
                and not p.position_min <= self._store.get_int(TARGET_POSITION) <= p.position_max:
            bits |= _SW_INTERNAL_LIMIT
        if cia402.follows_setpoint(state):
            bits |= _SW_FOLLOWS
        if self.following_error:
            bits |= _SW_FOLLOWING_ERROR
        return cia402.encode_state(state, bits)


def _get(store: Mapping[ObjectKey, object], key: ObjectKey) -> int:
    value = store.get(key, 0)
    return value if isinstance(value, int) else 0


def _i32(value: int) -> int:
    return value if -(2**31) <= value < 2**31 else max(-(2**31), min(2**31 - 1, value))


def _i16(value: int) -> int:
    return value if -(2**15) <= value < 2**15 else max(-(2**15), min(2**15 - 1, value))
