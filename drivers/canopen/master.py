"""The CANopen master of a cabinet: bring-up, commissioning, cycles, shutdown.

Lifecycle (as ros2_control's hardware interface): :meth:`Master.configure` (bus up, nodes reset
and identified, commissioned over SDO; nothing moves) -> :meth:`Master.activate` (NMT start,
cyclic exchange, drive proxies) -> cycles -> :meth:`Master.shutdown` (drives disabled, nodes back
to PRE-OPERATIONAL, bus closed; safe to call twice). Setup raises; a cycle returns a
:class:`CycleReport` and never raises for an expected condition.

One cycle, as in the timing contract::

    report = master.collect()       # TPDOs of SYNC k, proxies ticked, supervision
    master.set_targets(...)          # SI units, link side
    master.send()                    # RPDOs, then SYNC k+1 (and the master heartbeat when due)
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import can
from can.typechecking import CanFilter

from drivers.cabinet import AxisConfig, CabinetConfig, Mode
from drivers.canopen import cob, nmt
from drivers.canopen.bring_up import (
    check_lockstep,
    check_static_mappings,
    read_profiles,
    unconfirmed_modes,
)
from drivers.canopen.bus import open_bus
from drivers.canopen.cia402 import Command, State, apply_command, decode_state
from drivers.canopen.commissioning import commissioning_writes
from drivers.canopen.cyclic import CycleStatus, CyclicExchange
from drivers.canopen.datatypes import DataType
from drivers.canopen.doctor import error_lines
from drivers.canopen.drive_profile import DriveProfile
from drivers.canopen.drive_proxy import DriveProxy, ProxyStatus
from drivers.canopen.emcy import Emcy
from drivers.canopen.emcy import describe as describe_emcy
from drivers.canopen.guarding import GUARD_TIME, NodeGuarding
from drivers.canopen.layout import axis_layouts, master_codecs
from drivers.canopen.network import BusEvent, Network
from drivers.canopen.objects import (
    CONTROLWORD,
    ERROR_CODE,
    POSITION_ACTUAL,
    STATUSWORD,
    TARGET_POSITION,
    TARGET_TORQUE,
    TARGET_VELOCITY,
    TORQUE_ACTUAL,
    TORQUE_OFFSET,
    VELOCITY_ACTUAL,
    VELOCITY_OFFSET,
)
from drivers.canopen.pacing import LockstepClock, PacedClock
from drivers.canopen.sdo import SdoClient
from drivers.canopen.units import AxisUnits
from drivers.errors import ConfigError, DriveError, DriveTimeoutError, HilError

log = logging.getLogger(__name__)

CIA402_PROFILE = 0x0192  # device type 0x1000, low word: device profile 402
#: A joint slower than this (rad/s, link side) is at rest (the end of a quick stop).
REST_RAD_S = 2e-3


@dataclass
class CycleReport:
    """What one collect saw. ``faults`` holds new drive errors (proxy faults, lost nodes)."""

    cycle: int
    time_ns: int
    status: CycleStatus
    events: list[BusEvent] = field(default_factory=list)
    faults: list[DriveError] = field(default_factory=list)
    lost_nodes: list[int] = field(default_factory=list)


def receive_filters(cabinet: CabinetConfig) -> list[CanFilter]:
    """python-can filters that pass only what the master consumes from this cabinet's nodes:
    EMCY, SDO answers, heartbeats and the TPDOs of the layout (kernel filters on socketcan;
    frames from other nodes are then not even counted)."""
    ids = [base + n for n in cabinet.node_ids
           for base in (cob.EMCY_BASE, cob.SDO_TX_BASE, cob.HEARTBEAT_BASE)]
    ids += [codec.cob_id for codec in master_codecs(cabinet)[1]]
    return [CanFilter(can_id=i, can_mask=0x7FF, extended=False) for i in sorted(set(ids))]


class Master:
    """Drives one cabinet over one python-can bus."""

    def __init__(self, cabinet: CabinetConfig, bus: can.BusABC | None = None, *,
                 lockstep: bool = True, owns_bus: bool | None = None) -> None:
        """``bus``: None opens the cabinet's [bus] at :meth:`configure`; a given bus is closed
        by :meth:`shutdown` only with ``owns_bus=True``."""
        self.cabinet = cabinet
        self.axes: tuple[AxisConfig, ...] = cabinet.axes
        self._bus = bus
        self._owns_bus = bus is None if owns_bus is None else owns_bus
        period = cabinet.bus.cycle_time_ns
        self.clock: LockstepClock | PacedClock = (LockstepClock(period) if lockstep
                                                   else PacedClock(period))
        self.network: Network | None = None
        self.exchange: CyclicExchange | None = None
        self.proxies: list[DriveProxy] = []
        self.sdo: dict[int, SdoClient] = {}
        self._hb_every = max(1, round(cabinet.master.heartbeat_period / cabinet.bus.cycle_time))
        self._hb_next = 0  # cycle at which the master's next heartbeat is due
        self._active = False
        self._closed = False
        self._reported: set[int] = set()
        self.initial_faults: dict[int, str] = {}
        #: each axis' drive as it reported itself, its units, and what commissioning noted
        #: (set by :meth:`configure`)
        self.profiles: list[DriveProfile] = []
        self.units: list[AxisUnits] = []
        self.notes: list[str] = []
        #: the drives supervised by node guarding instead of heartbeats (set by configure)
        self.guarding: NodeGuarding | None = None

    # -- lifecycle ------------------------------------------------------------------------------
    def configure(self, *, reset: bool = True) -> None:
        """Open the bus, reset and identify every node, commission it. Raises on any failure.

        The commissioning writes are built (and their values checked) from the drives' EDS files
        before the bus is opened: a bad configuration is refused with nothing sent. They are
        built again from what each drive reports of itself (identity, modes, units: refused
        before anything is written if it is not what the file says), and written."""
        layouts = axis_layouts(self.cabinet)
        commissioning_writes(self.cabinet, layouts)
        if self._bus is None:
            self._bus = open_bus(self.cabinet.bus)
        if self.cabinet.bus.filter:
            self._bus.set_filters(receive_filters(self.cabinet))
        t = self.cabinet.timeouts
        self.network = Network(self._bus, self.cabinet.node_ids, clock=self.clock.now_ns,
                               heartbeat_timeout=t.heartbeat_consumer)
        self.sdo = {n: SdoClient(n, self.network, timeout=t.sdo) for n in self.cabinet.node_ids}
        if reset:
            self.reset_nodes()
        for axis in self.axes:
            self._identify(axis)
        if isinstance(self.clock, LockstepClock):
            check_lockstep(self.cabinet, self.sdo)
        self.profiles = read_profiles(self.cabinet, self.sdo)
        self.initial_faults = self._read_faults()
        commissioning = commissioning_writes(self.cabinet, layouts, self.profiles)
        self.notes = commissioning.notes
        net = self.network
        self.guarding = NodeGuarding(commissioning.guarded(), self.clock.now_ns, net.bus.send)
        net.heartbeat_nodes = commissioning.heartbeat_producers() - self.guarding.nodes
        for write in commissioning.writes:
            self.sdo[write.node_id].write(write.index, write.subindex, write.data_type,
                                          write.value)
        check_static_mappings(layouts, self.sdo)
        self.units = [p.units for p in self.profiles]
        log.info("commissioned %d drives", len(self.axes))

    def reset_nodes(self) -> None:
        """NMT reset communication of every configured node; wait for all boot-ups."""
        assert self.network is not None
        net = self.network
        before = {n: net.heartbeats.bootups(n) for n in self.cabinet.node_ids}
        for n in self.cabinet.node_ids:
            net.send_nmt(nmt.NmtCommand.RESET_COMMUNICATION, n)
        timeout = self.cabinet.timeouts.boot

        def waiting() -> list[int]:
            return [n for n in self.cabinet.node_ids if net.heartbeats.bootups(n) == before[n]]

        if not net.poll_until(lambda: not waiting(), timeout):
            silent = waiting()
            names = ", ".join(f"{self._axis(n).name} (node {n})" for n in silent)
            raise DriveTimeoutError(f"no boot-up within {timeout} s after NMT reset "
                                    f"communication from: {names}", node_id=silent[0])

    def _identify(self, axis: AxisConfig) -> None:
        device_type = self.sdo[axis.node_id].read(0x1000, 0, DataType.UNSIGNED32)
        assert isinstance(device_type, int)
        if device_type & 0xFFFF != CIA402_PROFILE:
            raise DriveError(f"axis {axis.name} (node {axis.node_id}) is not a CiA 402 drive: "
                             f"device type 0x{device_type:08X}", node_id=axis.node_id)

    def _read_faults(self) -> dict[int, str]:
        """Drives that are in FAULT already (statusword 0x6041, error code 0x603F), in words."""
        faults = {}
        for axis in self.axes:
            client = self.sdo[axis.node_id]
            word = client.read(*STATUSWORD, DataType.UNSIGNED16)
            assert isinstance(word, int)
            if decode_state(word) in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                code = client.read(*ERROR_CODE, DataType.UNSIGNED16)
                assert isinstance(code, int)
                faults[axis.node_id] = (f"axis {axis.name} (node {axis.node_id}) is in FAULT "
                                        f"before enabling: error code 0x{code:04X} "
                                        f"({describe_emcy(code)})")
                log.warning(faults[axis.node_id])
        return faults

    def activate(self) -> None:
        """NMT start, cyclic exchange on, targets at the actual positions, first SYNC sent."""
        assert self.network is not None, "configure() first"
        net = self.network
        tx, rx = master_codecs(self.cabinet)
        self.exchange = CyclicExchange(net, tx, rx, len(self.axes))
        start = [self.sdo[a.node_id].read(*POSITION_ACTUAL, DataType.INTEGER32) for a in self.axes]
        t = self.cabinet.timeouts
        self.proxies = [DriveProxy(a.node_id, transition_timeout_cycles=t.transition_cycles)
                        for a in self.axes]
        net.on_emcy(self._on_emcy)
        if self.guarding is not None:
            for n in self.guarding.nodes:
                net.on_error_control(n, self.guarding.answer)
        out = self.exchange.outputs
        for i, counts in enumerate(start):
            assert isinstance(counts, int)
            if TARGET_POSITION in out:
                out[TARGET_POSITION][i] = counts
            self.exchange.inputs[POSITION_ACTUAL][i] = counts
        for n in self.cabinet.node_ids:
            net.send_nmt(nmt.NmtCommand.START, n)
        net.heartbeats.arm(self.clock.now_ns())
        if self.guarding is not None:
            self.guarding.start()
        self._active = True
        self.send()

    def shutdown(self, *, disable_cycles: int = 200, silent_cycles: int = 5) -> None:
        """Stop the drives, disable them, return the nodes to PRE-OPERATIONAL, close the bus.
        Idempotent.

        A drive that is enabled is quick-stopped first (its 0x605A/0x6085 ramp) and waited for
        until it is at rest (:meth:`quick_stop`): Disable voltage on a moving arm would let it
        coast. A drive in FAULT is left in FAULT (its reason stays visible; nothing resets it).
        The disable phase ends after ``disable_cycles``, or after ``silent_cycles`` cycles in a
        row in which no TPDO arrived (the cabinet is gone).
        """
        if self._closed:
            return
        self._closed = True
        gone = self.network is None
        try:
            if self._active and self.exchange is not None and any(
                    p.state == State.OPERATION_ENABLED for p in self.proxies):
                gone = self.quick_stop(silent_cycles=silent_cycles) is None
            if self._active and self.exchange is not None and not gone:
                for proxy in self.proxies:
                    if not proxy.fault_active:
                        proxy.disable()
                silent = 0
                for _ in range(disable_cycles):
                    status = self.collect().status
                    silent = silent + 1 if len(status.missing) == len(self.exchange.rx_ids) \
                        else 0
                    gone = silent >= silent_cycles
                    if gone or all(
                            p.state in (State.SWITCH_ON_DISABLED, State.FAULT, None)
                            for p in self.proxies):
                        break
                    self.send()
            watching = {p.axis.node_id for p in self.profiles if p.writable((0x1016, 1))}
            guarded = self.guarding.nodes if self.guarding is not None else frozenset()
            if self.network is not None and not gone:
                for n in self.cabinet.node_ids:
                    # a clean end: the drives stop watching the master's heartbeat (0x1016:1,
                    # written by commissioning), so its silence now is no fault
                    # (and a guarded drive stops its life guarding: 0x100C = 0)
                    if self._active and (n in watching or n in guarded):
                        try:
                            if n in watching:
                                self.sdo[n].write(0x1016, 1, DataType.UNSIGNED32, 0)
                            if n in guarded:
                                self.sdo[n].write(*GUARD_TIME, DataType.UNSIGNED16, 0)
                        except HilError as exc:
                            log.warning("shutdown: node %d: %s", n, exc)
                    self.network.send_nmt(nmt.NmtCommand.ENTER_PRE_OPERATIONAL, n)
        except (HilError, can.CanError) as exc:
            log.warning("shutdown: %s", exc)
        finally:
            self._active = False
            if self._owns_bus and self._bus is not None:
                self._bus.shutdown()

    def quick_stop(self, *, max_cycles: int | None = None, rest: float = REST_RAD_S,
                   silent_cycles: int | None = None) -> bool | None:
        """Quick stop of every enabled drive, then cycles until each has taken it and every axis
        that still reports is slower than ``rest`` (rad/s), at most ``max_cycles`` (default:
        2 s). True when all are at rest; nothing is commanded meanwhile. A drive that does not
        answer is not confirmed (False); None: ``silent_cycles`` cycles in a row without any
        TPDO (the cabinet is gone)."""
        assert self.exchange is not None
        for proxy in self.proxies:
            if proxy.state == State.OPERATION_ENABLED:
                proxy.quick_stop()
        limit = max_cycles if max_cycles is not None else round(2.0 / self.cabinet.bus.cycle_time)
        silent = 0
        for _ in range(limit):
            status = self.collect().status
            silent = silent + 1 if len(status.missing) == len(self.exchange.rx_ids) else 0
            if silent_cycles is not None and silent >= silent_cycles:
                return None
            taken = all(p.status != ProxyStatus.IN_PROGRESS for p in self.proxies)
            speeds = [abs(v) for v, ok in zip(self.velocities(), self.exchange.fresh,
                                              strict=True) if ok]
            if taken and all(self.exchange.fresh) and max(speeds, default=0.0) < rest:
                return True
            self.send()
        return False

    def __enter__(self) -> Master:
        self.configure()
        self.activate()
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    # -- cycle ------------------------------------------------------------------------------
    def collect(self) -> CycleReport:
        """Receive this cycle's TPDOs, tick the drive proxies, check heartbeats and node
        guarding."""
        assert self.exchange is not None and self.network is not None
        started = time.monotonic_ns()
        status = self.exchange.collect(self.cabinet.timeouts.tpdo)
        self.clock.waited(time.monotonic_ns() - started)
        ex, net = self.exchange, self.network
        statuswords = ex.inputs[STATUSWORD]
        controlwords = ex.outputs[CONTROLWORD]
        report = CycleReport(self.clock.cycle, self.clock.now_ns(), status)
        for i, proxy in enumerate(self.proxies):
            controlwords[i] = proxy.tick(statuswords[i] if ex.fresh[i] else None)
            if proxy.error is not None and id(proxy.error) not in self._reported:
                self._reported.add(id(proxy.error))
                report.faults.append(proxy.error)
            if not proxy.follows_setpoint:
                self._hold_setpoint(i)
        net.poll(0.0)  # heartbeats and EMCY queued behind this cycle's TPDOs
        lost = [(n, "heartbeat lost") for n in net.check_heartbeats()]
        if self.guarding is not None:
            lost += [(n, f"node guarding lost: {why}") for n, why in self.guarding.check()]
        report.lost_nodes = [n for n, _ in lost]
        report.events = net.drain_events()
        for node, what in lost:
            axis = self._axis(node)
            report.faults.append(DriveTimeoutError(
                f"axis {axis.name} (node {node}): {what} (0x8130: life guard error or "
                "heartbeat error)", node_id=node, code=0x8130,
                meaning="life guard error or heartbeat error"))
            if what != "heartbeat lost":
                report.events.append(BusEvent(report.time_ns, "guarding-lost", node,
                                              f"node {node}: {what}"))
        return report

    def send(self) -> None:
        """Wait for the cycle's deadline (real time), then RPDOs + SYNC, and the heartbeat and
        the node-guarding requests when due."""
        assert self.exchange is not None and self.network is not None
        self.clock.wait_next()
        self.exchange.send()
        if self.clock.cycle >= self._hb_next:  # >=: a paced clock may skip overrun cycles
            self._hb_next = self.clock.cycle + self._hb_every
            self.network.send(cob.heartbeat(self.cabinet.master.node_id),
                              nmt.encode_heartbeat(nmt.NmtState.OPERATIONAL))
        if self.guarding is not None:
            self.guarding.send_due()

    def _hold_setpoint(self, i: int) -> None:
        """While an axis does not follow, its setpoint tracks the actual value (no jump later)."""
        assert self.exchange is not None
        out, inp = self.exchange.outputs, self.exchange.inputs
        if TARGET_POSITION in out:
            out[TARGET_POSITION][i] = inp[POSITION_ACTUAL][i]
        if TARGET_VELOCITY in out:
            out[TARGET_VELOCITY][i] = 0
        for key in (TARGET_TORQUE, VELOCITY_OFFSET, TORQUE_OFFSET):
            if key in out:
                out[key][i] = 0

    def _on_emcy(self, message: Emcy) -> None:
        for proxy in self.proxies:
            if proxy.node_id == message.node_id:
                proxy.note_emcy(message.code, message.meaning)

    def _axis(self, node_id: int) -> AxisConfig:
        return next(a for a in self.axes if a.node_id == node_id)

    # -- state in SI units ----------------------------------------------------------------------
    def positions(self) -> list[float]:
        """Link angles (rad) from 0x6064."""
        assert self.exchange is not None
        raw = self.exchange.inputs[POSITION_ACTUAL]
        return [u.angle(raw[i]) for i, u in enumerate(self.units)]

    def velocities(self) -> list[float]:
        """Link velocities (rad/s) from 0x606C (counts/s)."""
        assert self.exchange is not None
        if VELOCITY_ACTUAL not in self.exchange.inputs:
            return [0.0] * len(self.axes)
        raw = self.exchange.inputs[VELOCITY_ACTUAL]
        return [u.rate(raw[i]) for i, u in enumerate(self.units)]

    def torques(self) -> list[float]:
        """Link torques (N·m) from 0x6077 (per mille of rated motor torque)."""
        assert self.exchange is not None
        if TORQUE_ACTUAL not in self.exchange.inputs:
            return [0.0] * len(self.axes)
        raw = self.exchange.inputs[TORQUE_ACTUAL]
        return [u.torque(raw[i]) for i, u in enumerate(self.units)]

    def set_targets(self, values: Sequence[float]) -> None:
        """Setpoints (SI, link side) per axis in each axis' mode: rad, rad/s or N·m.

        Ignored for axes that do not follow the setpoint (not OPERATION_ENABLED).
        """
        assert self.exchange is not None
        out = self.exchange.outputs
        for i, (axis, value) in enumerate(zip(self.axes, values, strict=True)):
            if not self.proxies[i].follows_setpoint:
                continue
            units = self.units[i]
            if axis.mode == Mode.CSP:
                out[TARGET_POSITION][i] = units.position(value)
            elif axis.mode == Mode.CSV:
                out[TARGET_VELOCITY][i] = units.velocity(value)
            else:
                out[TARGET_TORQUE][i] = units.permille(value)

    def set_feedforward(self, velocities: Sequence[float] | None = None,
                        torques: Sequence[float] | None = None) -> None:
        """Velocity (rad/s) and torque (N·m) offsets, link side, into 0x60B1 / 0x60B2.

        The drive adds them to its own loops (CSP/CSV) or to the target torque (CST). The
        objects must be mapped in an RPDO (cabinet ``rpdos``); a ConfigError says so otherwise.
        """
        assert self.exchange is not None
        out = self.exchange.outputs
        for values, key, what in ((velocities, VELOCITY_OFFSET, "velocity_offset"),
                                  (torques, TORQUE_OFFSET, "torque_offset")):
            if values is None:
                continue
            if key not in out:
                raise ConfigError(f"{what} is not mapped in any RPDO of the cabinet")
            for i, (units, value) in enumerate(zip(self.units, values, strict=True)):
                if not self.proxies[i].follows_setpoint:
                    out[key][i] = 0
                elif key == VELOCITY_OFFSET:
                    out[key][i] = units.velocity(value)
                else:
                    out[key][i] = units.permille(value)

    # -- blocking helpers for setup -------------------------------------------------------------
    def run_until(self, done: Callable[[], bool], max_cycles: int, what: str,
                  each_cycle: Callable[[CycleReport], None] | None = None) -> int:
        """Cycle until ``done()`` or a fault; raises with the reason. Returns cycles used.

        ``each_cycle(report)`` runs after every collect, before the send (e.g. to keep a
        gravity feedforward going while the drives enable). The cycle that finds ``done()`` is
        sent too, so the bus never skips a cycle between this and whatever cycles next.
        """
        for k in range(max_cycles):
            report = self.collect()
            if report.faults:
                raise report.faults[0]
            finished = done()
            if each_cycle is not None:
                each_cycle(report)
            self.send()
            if finished:
                return k
        states = ", ".join(f"{a.name}: {p.state.name if p.state else 'no statusword'}"
                           for a, p in zip(self.axes, self.proxies, strict=True))
        raise DriveTimeoutError(f"{what} not done within {max_cycles} cycles ({states})")

    def enable_all(self, max_cycles: int = 1000, *, reset_faults: bool = False,
                   each_cycle: Callable[[CycleReport], None] | None = None) -> int:
        """Bring every drive to OPERATION ENABLED; raises naming the state a drive is stuck in.

        A drive that was in FAULT before enabling is not reset unless ``reset_faults``: the
        fault is reported with its error code instead, since its cause is unknown here.
        """
        pending = [text for node, text in self.initial_faults.items()
                   if self._fault_still_there(node)]
        if pending and not reset_faults:
            raise DriveError("; ".join(pending) + ". Reset the fault (e.g. hil demo "
                             "--reset-faults) once its cause is cleared.",
                             node_id=next(iter(self.initial_faults)))
        self._confirm_modes()
        for proxy in self.proxies:
            proxy.enable()
        return self.run_until(lambda: all(p.status == ProxyStatus.DONE for p in self.proxies),
                              max_cycles, "enable", each_cycle)

    def _confirm_modes(self) -> None:
        """The mode handshake before enabling: every drive shows (0x6061) the mode it was
        commissioned to (0x6060), within the transition timeout; DriveTimeoutError naming the
        drives that do not."""
        waiting = unconfirmed_modes(self.cabinet, self.sdo)
        for _ in range(self.cabinet.timeouts.transition_cycles):
            if not waiting:
                return
            report = self.collect()
            if report.faults:
                raise report.faults[0]
            self.send()
            waiting = unconfirmed_modes(self.cabinet, self.sdo)
        if waiting:
            raise DriveTimeoutError("the mode handshake did not complete within "
                                    f"{self.cabinet.timeouts.transition_cycles} cycles: "
                                    f"{'; '.join(waiting)}")

    def rest_over_sdo(self, i: int, rest: float = REST_RAD_S) -> bool | None:
        """Whether axis ``i``'s drive is at rest, read over SDO (for a drive whose TPDOs do not
        come: one that left NMT OPERATIONAL): its velocity (0x606C) slower than ``rest``
        (rad/s) and its power stage not following a setpoint. A drive still in OPERATION
        ENABLED is sent Quick stop by SDO (controlword 0x6040) and is not at rest yet. None:
        the drive does not answer (a dead node, NMT STOPPED)."""
        client = self.sdo[self.axes[i].node_id]
        try:
            word = client.read(*STATUSWORD, DataType.UNSIGNED16)
            velocity = client.read(*VELOCITY_ACTUAL, DataType.INTEGER32)
            assert isinstance(word, int) and isinstance(velocity, int)
            if decode_state(word) == State.OPERATION_ENABLED:
                word = apply_command(self.proxies[i].controlword, Command.QUICK_STOP)
                client.write(*CONTROLWORD, DataType.UNSIGNED16, word)
                return False
        except HilError:
            return None
        return abs(self.units[i].rate(velocity)) < rest

    def fault_details(self) -> list[str]:
        """For every drive in FAULT: its error register and history (0x1001, 0x1003) read over
        SDO, one line each (after a stop, to show what the drive itself says)."""
        out = []
        for axis, proxy in zip(self.axes, self.proxies, strict=True):
            if proxy.fault_active and axis.node_id in self.sdo:
                try:
                    lines = error_lines(self.sdo[axis.node_id])
                except HilError as exc:
                    lines = [f"not readable: {exc}"]
                out += [f"{axis.name} (node {axis.node_id}) {line}" for line in lines]
        return out

    def _fault_still_there(self, node_id: int) -> bool:
        proxy = next(p for p in self.proxies if p.node_id == node_id)
        return proxy.state is None or proxy.fault_active

    def disable_all(self, max_cycles: int = 1000) -> int:
        for proxy in self.proxies:
            proxy.disable()
        return self.run_until(lambda: all(p.status == ProxyStatus.DONE for p in self.proxies),
                              max_cycles, "disable")
