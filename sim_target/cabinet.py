"""A virtual drive cabinet: N virtual CiA 402 drives and their plant on one python-can bus,
stepped once per SYNC."""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Sequence

import can

from drivers.cabinet import AxisConfig, CabinetConfig
from drivers.canopen import cob
from drivers.canopen.bus import open_bus
from drivers.canopen.eds import Dictionary, load_dictionary
from drivers.errors import ConfigError, PlantDivergedError
from sim_target.drive import VirtualDrive
from sim_target.factory import factory_for, machine_gear, served_dictionary, where
from sim_target.plant import AxisCommand, AxisState, IdealPlant, Plant, RobotPlant
from sim_target.tap import Tap
from sim_target.tracker import VirtualTracker
from sim_target.tracker_placement import TrackerPlacement

log = logging.getLogger(__name__)

PLANTS = ("ideal", "inertia")  # without a robot; any other name is a plant profile

#: EMCY code of a drive whose plant diverged: "internal software" (CiA 301), the simulator.
EMCY_PLANT = 0x6100


def dictionaries(config: CabinetConfig) -> list[Dictionary]:
    """The EDS of every axis' drive (as loaded: shared, not to be changed)."""
    return [load_dictionary(config.eds_path(a), a.node_id) for a in config.axes]


def machine_gears(config: CabinetConfig) -> list[float]:
    """Each axis' gear ratio (motor per link revolutions): the cabinet file's, else its
    drive's 0x6091 default; ConfigError naming the axis if neither gives one."""
    return [machine_gear(config, a, d) for a, d in zip(config.axes, dictionaries(config),
                                                        strict=True)]


def ideal_plant(config: CabinetConfig) -> IdealPlant:
    """The ``ideal`` plant (torque driven for ``inertia``): link inertia and speed limit
    reflected to the motor side."""
    gears = machine_gears(config)
    return IdealPlant([a.inertia / g**2 for a, g in zip(config.axes, gears, strict=True)],
                      [a.velocity_limit * abs(g) for a, g in zip(config.axes, gears,
                                                                 strict=True)],
                      torque_driven=plant_kind(config) == "inertia")


def plant_kind(config: CabinetConfig) -> str:
    """The cabinet's plant: ``ideal``, ``inertia`` or a plant profile, one for all axes."""
    kinds = {a.plant for a in config.axes}
    if len(kinds) > 1:
        raise ConfigError(f"all axes of a cabinet share one plant, got {sorted(kinds)}")
    return kinds.pop()


def make_robot(config: CabinetConfig, start: Sequence[float] | None = None) -> RobotPlant | None:
    """The cabinet's plant if it is a robot: a plant profile (``rigid``, ``paper`` or a profile
    file) for the robot of ``hil/model/racer7_14.toml``, at rest at ``start`` (link angles,
    rad). None for ``ideal`` and ``inertia`` and for a profile of kind ``ideal``."""
    kind = plant_kind(config)
    if kind in PLANTS:
        return None
    from hil.model.description import load_robot  # the robot description only
    from sim_target.mujoco_plant import MujocoPlant
    from sim_target.profile import load_profile

    robot = load_robot()
    profile = load_profile(kind, robot.n_joints)
    if profile.is_ideal:
        return None
    return MujocoPlant(robot, profile, directions=[a.direction for a in config.axes],
                       gear_ratios=machine_gears(config),
                       cycle_time=config.bus.cycle_time, start=start)


def tracker_placement(config: CabinetConfig) -> TrackerPlacement:
    """Where the cabinet's plant profile puts the virtual tracker and its reflector (its
    ``[tracker]`` table); the default placement for a plant without a robot or a profile
    without the table."""
    kind = plant_kind(config)
    if kind in PLANTS:
        return TrackerPlacement()
    from hil.model.description import load_robot  # the robot description only
    from sim_target.profile import load_profile

    return load_profile(kind, load_robot().n_joints).tracker


def make_plant(config: CabinetConfig, start: Sequence[float] | None = None) -> Plant:
    """The cabinet's plant: its robot (:func:`make_robot`), else ``ideal`` / ``inertia`` per
    axis."""
    robot = make_robot(config, start)
    return robot if robot is not None else ideal_plant(config)


def motor_angle(axis: AxisConfig, link_angle: float, gear_ratio: float,
                position_per_rad: float | None = None) -> float:
    """Motor angle (rad) of a link angle (rad) through ``gear_ratio`` and the axis' direction,
    as the drive's encoder counts it: in the cabinet file's counts_per_rev increments per motor
    revolution, else in the drive's own position units (``position_per_rad`` per motor
    radian; None: not quantised)."""
    if axis.counts_per_rev is not None:
        counts_per_rad = axis.direction * axis.counts_per_rev * gear_ratio / (2.0 * math.pi)
        return round(link_angle * counts_per_rad) / axis.counts_per_rev * 2.0 * math.pi
    motor = axis.direction * gear_ratio * link_angle
    if position_per_rad is None:
        return motor
    return round(motor * position_per_rad) / position_per_rad


class VirtualCabinet:
    """Drives + plant on a bus. A context manager; :meth:`shutdown` is idempotent.

    ``plant``: None makes it from the cabinet file (:func:`make_robot`, else the ``ideal`` or
    ``inertia`` plant); a plant given here is no robot (:attr:`robot` is None).

    ``clock``: the drives' supervision clock (heartbeats, heartbeat consumer, SYNC watchdog),
    ``"sync"`` (virtual time, SYNC count x cycle period: it stands still while no SYNC flows)
    or ``"wall"`` (the monotonic clock, as a real cabinet; a powered drive whose 0x1006 is
    not 0 faults when SYNC stops for ``sync_timeout_cycles`` periods of 0x1006); see
    docs/cabinet-clocks.md. Every drive says which in its object 0x5FF0 (1: "sync").

    Each axis' drive serves the EDS the cabinet file names (the virtual drive's own or any
    vendor's) and powers on set up for the file's machine (its factor group); see
    docs/virtual-drive-any-vendor-eds.md. ConfigError naming the axis if a drive cannot work.

    ``tracker``: the virtual laser tracker (it needs a robot), fed the true TCP after every
    plant step, its due datagrams handed to ``tracker_send`` (e.g. ``UdpSender.send_all``).
    Its time is the drives' clock: the SYNC count on ``"sync"``; on ``"wall"`` the time each
    SYNC arrived, so that a late SYNC does not show as a tracker clock that lags the wall.
    """

    def __init__(self, config: CabinetConfig, bus: can.BusABC | None = None, *,
                 plant: Plant | None = None, clock: str = "sync",
                 sync_timeout_cycles: int = 50, start_positions: Sequence[float] | None = None,
                 tracker: VirtualTracker | None = None,
                 tracker_send: Callable[[list[bytes]], object] | None = None) -> None:
        if clock not in ("sync", "wall"):
            raise ConfigError(f"cabinet clock {clock!r}; allowed: 'sync', 'wall'")
        self.config = config
        self.clock = clock
        self._owns_bus = bus is None
        self._robot: RobotPlant | None = None
        if plant is None:
            self._robot = make_robot(config, start_positions)
            plant = self._robot if self._robot is not None else ideal_plant(config)
        self.plant: Plant = plant
        if self.plant.n_axes != len(config.axes):
            raise ConfigError(f"plant has {self.plant.n_axes} axes, cabinet {len(config.axes)}")
        robot = self._robot
        self.drives = []
        for i, (axis, eds) in enumerate(zip(config.axes, dictionaries(config), strict=True)):
            served = served_dictionary(eds)
            peak = None if robot is None else float(robot.peak_torque[i])
            factory = factory_for(config, axis, served, clock=clock, peak_torque=peak)
            self.drives.append(VirtualDrive(axis.node_id, served, self._send, fd=config.bus.fd,
                                            factory=factory, where=where(config, axis)))
        self._gears = machine_gears(config)
        self._sync_timeout_cycles = sync_timeout_cycles
        self._start_positions = start_positions
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._powered = False
        self._t0 = 0
        self._virtual_ns = 0
        self.syncs = 0
        self.send_errors = 0
        self.error: BaseException | None = None
        self.tracker = tracker
        self._tracker_send = tracker_send
        if tracker is not None and self._robot is None:
            raise ConfigError("a virtual tracker needs a plant with a robot (a MuJoCo profile)")
        self.plant_error: PlantDivergedError | None = None
        self._injections: queue.SimpleQueue[Callable[[VirtualCabinet], None]] = \
            queue.SimpleQueue()
        self._tap: Tap | None = None
        self._commands: list[AxisCommand] = []
        # last: nothing above leaves a bus open when it refuses the configuration
        self.bus = bus if bus is not None else open_bus(config.bus)

    @property
    def robot(self) -> RobotPlant | None:
        """The plant as a robot (its true TCP, external torques); None for a plant without
        one (``ideal``, ``inertia``, a plant given to the constructor)."""
        return self._robot

    @property
    def tap(self) -> Tap | None:
        """What stands between the devices and their bus and socket (fault injection:
        ``sim_target.faults.FaultInjector``), or None. Whoever composes the cabinet attaches
        it, ``cabinet.tap = injector``, before :meth:`start` (afterwards: RuntimeError)."""
        return self._tap

    @tap.setter
    def tap(self, tap: Tap | None) -> None:
        if self._powered:
            raise RuntimeError("a tap is attached before the cabinet starts")
        self._tap = tap

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self, *, threaded: bool = True) -> VirtualCabinet:
        """Power on every drive (boot-up frames) and start serving the bus: on a thread of its
        own, or (``threaded=False``) whenever :meth:`serve_pending` is called — by the served
        end of a ``sim_target.bus_pair`` link on the controller's thread, for instance."""
        if self._thread is not None or self._powered:
            return self
        self._powered = True
        self._t0 = time.monotonic_ns()
        for i, drive in enumerate(self.drives):
            if self._start_positions is not None and isinstance(self.plant, IdealPlant):
                axis = self.config.axes[i]
                self.plant.set_position(i, motor_angle(axis, self._start_positions[i],
                                                       self._gears[i],
                                                       drive.units.position_per_rad))
            drive.torque_driven = self.plant.torque_driven
            drive.power_on(self.now_ns())
            drive.set_actual(self.plant.state(i))
            if self.clock == "wall":
                drive.sync_timeout_cycles = self._sync_timeout_cycles
        if threaded:
            self._thread = threading.Thread(target=self._run, name="virtual-cabinet",
                                            daemon=True)
            self._thread.start()
        return self

    def shutdown(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.warning("virtual cabinet thread did not stop within %.1f s", timeout)
            self._thread = None
        if self._owns_bus:
            self.bus.shutdown()
            self._owns_bus = False

    def __enter__(self) -> VirtualCabinet:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    def inject(self, action: Callable[[VirtualCabinet], None]) -> None:
        """Run ``action(cabinet)`` on the cabinet's thread before it serves the next frame
        (fault injection: the drives are only touched from that thread)."""
        self._injections.put(action)

    # -- time -----------------------------------------------------------------------------
    def now_ns(self) -> int:
        if self.clock == "sync":
            return self._virtual_ns
        return time.monotonic_ns() - self._t0

    # -- serving ----------------------------------------------------------------------------
    def _send(self, msg: can.Message) -> None:
        if self._tap is not None:
            passed = self._tap.outgoing(msg)
            if passed is None:
                return
            msg = passed
        self.send_raw(msg)

    def send_raw(self, msg: can.Message) -> None:
        """Put a frame on the bus as it is (the tap's late frames)."""
        try:
            self.bus.send(msg)
        except can.CanError:
            self.send_errors += 1

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                msg = self.bus.recv(self._recv_timeout())
                if self.clock == "wall":
                    # what queued while this process was not running (descheduled, or a burst)
                    # is handled first, in order, and the timers are checked after it: a real
                    # drive has handled those frames as they came, SYNCs included
                    while msg is not None and not self._stop.is_set():
                        self._serve(msg, tick=False)
                        msg = self.bus.recv(0.0)
                self._serve(msg)
        except Exception as exc:  # keep the reason for the owner; the cabinet stops serving
            self.error = exc
            log.exception("virtual cabinet stopped")

    def serve_pending(self) -> None:
        """Serve every frame queued on the cabinet's bus, on the caller's thread (a cabinet
        started with ``threaded=False``). After an internal error it serves nothing more and
        keeps the reason in :attr:`error`, as the threaded cabinet does."""
        if self.error is not None or self._stop.is_set():
            return
        try:
            while (msg := self.bus.recv(0.0)) is not None:
                self._serve(msg)
            self._serve(None)
        except Exception as exc:
            self.error = exc
            log.exception("virtual cabinet stopped")

    def _serve(self, msg: can.Message | None, *, tick: bool = True) -> None:
        """Pending injections, then the frame (if any), then (``tick``) every drive's timers
        (at the time after the frame: a SYNC advances the virtual clock)."""
        while not self._injections.empty():
            self._injections.get()(self)
        if msg is not None:
            self.handle(msg, self.now_ns())
        if not tick:
            return
        now = self.now_ns()
        for drive in self.drives:
            drive.tick(now)

    def _recv_timeout(self) -> float:
        if self.clock == "sync":
            return 0.005
        deadlines = [d.next_deadline_ns() for d in self.drives]
        pending = [t for t in deadlines if t is not None]
        if not pending:
            return 0.01
        return max(0.0, min(0.01, (min(pending) - self.now_ns()) / 1e9))

    def handle(self, msg: can.Message, now_ns: int) -> None:
        """Serve one frame (public for single-threaded use in tests and benchmarks)."""
        if msg.arbitration_id == cob.SYNC and not msg.is_extended_id \
                and not msg.is_remote_frame and not msg.is_error_frame:
            self._on_sync(now_ns)
            return
        tap = self._tap
        for drive in self.drives:
            if tap is None or not tap.dead(drive.node_id):
                drive.receive(msg, now_ns)

    def _on_sync(self, now_ns: int) -> None:
        dt = self.drives[0].cycle_time
        tap = self._tap
        seen = tap is None or tap.on_sync(self.syncs, now_ns)
        if seen or not self._commands:  # a missed SYNC: the drives hold their last command
            self._commands = [d.begin_step(now_ns) for d in self.drives]
        commands = self._commands
        if tap is not None:  # a dead drive's power stage is off, its brake on
            commands = [AxisCommand() if tap.dead(d.node_id) else c
                        for d, c in zip(self.drives, commands, strict=True)]
        if self.plant_error is None:
            try:
                self.plant.step(commands, dt)
            except PlantDivergedError as exc:
                # The physics is unusable from here: every drive faults with the reason, the
                # plant is not stepped again, the actual values stay where they were.
                self.plant_error = exc
                log.error("plant diverged: %s", exc)
                for drive in self.drives:
                    drive.raise_fault(EMCY_PLANT, f"plant diverged: {exc}")
        self.syncs += 1
        period_ns = round(dt * 1e9)
        if self.clock == "sync":
            self._virtual_ns += period_ns
        state: Callable[[int], AxisState] = self.plant.state
        if seen:
            for i, drive in enumerate(self.drives):
                drive.end_step(state(i), dt)  # the drive copies the values
        robot = self._robot
        if self.tracker is not None and robot is not None and self.plant_error is None:
            # The stepped state stands for the end of the step. On the wall clock that is a
            # SYNC's arrival plus a period, the tracker sampling the arm on its own free-running
            # grid as a real one does, whenever the SYNCs come; on the sync clock, the SYNC count.
            sim_ns = self.syncs * period_ns if self.clock == "sync" else now_ns + period_ns
            truth = robot.tcp_truth()
            self.tracker.observe_pose(sim_ns, truth.position, truth.rotation)
            due = self.tracker.due(sim_ns if self.clock == "sync" else now_ns)
            if tap is not None:
                due = tap.datagrams(due)
            if due and self._tracker_send is not None:
                self._tracker_send(due)
