"""``hil tracker register``: move the arm through a pose set, average the tracker at rest at each
pose, and solve for the tracker ← base transform and the reflector offset.

:func:`prepare_registration` checks everything before anything moves (the cabinet's robot, the
pose set against the joint limits and its condition number, the bus budget, the output's
folder); :func:`run_registration` drives the rig it is handed (embedded or external, it never
knows which) through the poses with the session's slow joint move (``hil/motion.py``), waits at
each pose until every joint is at rest, averages the raw tracker samples there (not the
resampled estimate), brings the arm to rest and disables it, solves (``hil/registration.py``)
and writes the registration file. Design notes: docs/tracker-registration.md.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from drivers.cabinet import CabinetConfig
from drivers.cabinet_checks import cabinet_budget
from drivers.canopen.busload import check_budget
from drivers.errors import ConfigError
from drivers.tomlfile import numbers, only_keys, read_toml
from drivers.tracker.codec import Sample, Status
from drivers.tracker.resampler import Resampler
from hil.collector import managed_collector
from hil.cycle import ControlCycle, Measured, master_dt
from hil.interrupt import Interrupt
from hil.model.description import RobotDescription, load_robot
from hil.motion import JointMove, bound, move_to_start
from hil.nominal import NominalModel
from hil.recovery import Recoveries
from hil.registration import (
    MAX_CONDITION,
    POSE_SETS,
    Registration,
    RegistrationError,
    check_pose_set,
    compact_poses,
    default_poses,
    register,
)
from hil.registration_file import RegistrationFile, write_registration
from hil.rig import Rig
from hil.session_setup import check_robot, placed_cabinet
from hil.supervisor import SafetyStop, Supervisor, SupervisorLimits

#: A joint slower than this (rad/s, the drives' velocity actual) is at rest for the averaging.
REST_RAD_S = 5e-4
#: How long every joint must have been at rest, in a row, before the averaging starts (s).
REST_S = 0.2
#: How long the arm may take to come to rest at a pose (s) before the pose is refused.
REST_TIMEOUT_S = 5.0
#: How long the tracker's samples are averaged at each pose (s).
AVERAGE_S = 0.5
#: Fewer valid samples than this at a pose: the tracker did not see the reflector there.
MIN_SAMPLES = 10
#: A sample farther than this many of its a-priori σ from the pose's median, on any axis, is
#: an outlier and left out of the mean.
OUTLIER_SIGMAS = 6.0


@dataclass(frozen=True)
class RegisterOptions:
    """What a user changes about a registration (``hil tracker register --help``).

    Attributes:
        poses: a built-in pose set (``POSE_SETS``: ``default``, ``compact``) or a TOML file of
            joint poses (:func:`load_poses`).
        out: where the registration file is written.
        max_residual: refuse when a pose's residual norm exceeds this (m); None: no bound.
        max_condition: refuse a pose set whose condition number is larger.
        rest_rad_s, rest_s, rest_timeout_s: at rest is every joint slower than ``rest_rad_s``
            for ``rest_s`` in a row, within ``rest_timeout_s`` of reaching the pose.
        average_s: how long the tracker's samples are averaged at a pose (s).
    """

    poses: str = "default"
    out: Path = Path("registration.toml")
    max_residual: float | None = None
    max_condition: float = MAX_CONDITION
    rest_rad_s: float = REST_RAD_S
    rest_s: float = REST_S
    rest_timeout_s: float = REST_TIMEOUT_S
    average_s: float = AVERAGE_S


@dataclass(frozen=True)
class PreparedRegistration:
    """A registration checked and ready to run on a rig built for ``cabinet`` (the cabinet in
    CST, the cascade closed in the controller)."""

    options: RegisterOptions
    robot: RobotDescription
    model: NominalModel
    poses: np.ndarray  #: (n, n_joints) rad
    source: str  #: where the poses come from, in words
    condition: float  #: of the pose set (column-scaled Jacobian)
    cabinet: CabinetConfig
    say: Callable[[str], None]

    def motion(self) -> list[str]:
        """What the registration moves, in words (the confirmation of an external cabinet)."""
        o = self.options
        between = sum(JointMove.between(a, b).duration
                      for a, b in zip(self.poses[:-1], self.poses[1:], strict=True))
        return ["drives in CST, the cascade closed in the controller",
                f"{len(self.poses)} joint poses ({self.source}), one after another, each with "
                f"{bound(0.0)}; from the first pose on about {between:.0f} s of moves",
                f"at each pose: held until every joint is slower than {o.rest_rad_s:g} rad/s "
                f"for {o.rest_s:g} s (at most {o.rest_timeout_s:g} s), then the tracker's "
                f"samples averaged for {o.average_s:g} s",
                "at the end: quick stop to rest, then disabled"]


@dataclass(frozen=True)
class PoseMeasurement:
    """What was measured at rest at one pose: the mean encoder angles ``q`` (rad, ``(n,)``),
    the mean reflector position (m, ``(3,)``, tracker frame; None: not seen), the valid,
    beam-broken and outlier sample counts, and the valid samples' spread (m, RMS distance from
    their mean)."""

    q: np.ndarray
    reflector: np.ndarray | None
    valid: int
    broken: int
    outliers: int
    spread: float


@dataclass
class RegistrationResult:
    """A registration done: the file written, what was measured per pose, the cycles run, the
    time they stand for and the wall time (s)."""

    record: RegistrationFile
    measured: list[PoseMeasurement] = field(default_factory=list)
    cycles: int = 0
    sim_s: float = 0.0
    wall_s: float = 0.0


def load_poses(path: str | Path, robot: RobotDescription) -> np.ndarray:
    """A pose file: ``unit = "deg"`` or ``"rad"`` and ``poses = [[j1, ..., jn], ...]``, one
    list of joint angles per pose, in the order they are visited. Returns (n, n_joints) rad;
    ConfigError naming the file, the pose and the key."""
    where = str(path)
    raw = read_toml(path, "pose file")
    only_keys(raw, {"unit", "poses"}, where)
    unit = raw.get("unit")
    if unit not in ("deg", "rad"):
        raise ConfigError(f"{where}: unit = {unit!r}; allowed: 'deg', 'rad'")
    rows = raw.get("poses")
    if not isinstance(rows, list) or not rows:
        raise ConfigError(f"{where}: poses must be a list of poses, each a list of "
                          f"{robot.n_joints} joint angles ({unit})")
    poses = np.array([numbers(row, robot.n_joints, f"{where}: poses[{i}]")
                      for i, row in enumerate(rows)])
    return np.radians(poses) if unit == "deg" else poses


def check_limits(poses: np.ndarray, robot: RobotDescription, source: str) -> None:
    """Refuse a pose outside the robot's joint limits (ConfigError naming the pose, joint,
    value and limits)."""
    for i, q in enumerate(poses):
        for j, (v, lo, hi) in enumerate(zip(q, robot.lower, robot.upper, strict=True)):
            if not lo <= v <= hi:
                raise ConfigError(f"{source}: pose {i}: {robot.joint_names[j]} = "
                                  f"{math.degrees(v):.3f}° is outside its limits "
                                  f"[{math.degrees(lo):.1f}, {math.degrees(hi):.1f}]°")


def prepare_registration(cabinet: CabinetConfig, options: RegisterOptions | None = None, *,
                         say: Callable[[str], None] = print) -> PreparedRegistration:
    """Check the registration of ``options`` on ``cabinet`` before anything starts:
    ConfigError (a file, the robot, the bus budget, a pose out of its limits) or
    RegistrationError (too few poses, a badly conditioned set)."""
    options = options or RegisterOptions()
    robot = load_robot()
    check_robot(cabinet, robot)
    model = NominalModel(robot)
    if options.poses in POSE_SETS:
        poses = default_poses() if options.poses == "default" else compact_poses()
        source = f"the {options.poses} set"
    else:
        poses, source = load_poses(options.poses, robot), options.poses
    check_limits(poses, robot, source)
    condition = check_pose_set(model, poses, max_condition=options.max_condition)
    if not options.out.resolve().parent.is_dir():
        raise ConfigError(f"{options.out}: its folder does not exist")
    placed = placed_cabinet(cabinet, "controller")
    check_budget(cabinet_budget(placed))  # the registration's PDOs, before anything is sent
    return PreparedRegistration(options, robot, model, poses, source, condition, placed, say)


def run_registration(prepared: PreparedRegistration, rig: Rig) -> RegistrationResult:
    """Measure every pose on ``rig`` (built for ``prepared.cabinet``), solve, write the file.

    Raises:
        RegistrationError: a pose not at rest in time, a beam break, two trackers on the
            stream, or a solve the set's numbers refuse (each naming the pose and the number);
            the arm is at rest and disabled first.
        SafetyStop: the supervisor stopped the arm, or Ctrl-C (it was quick-stopped).
    """
    started = time.perf_counter()
    measured, senders, cycles = _Measurement(prepared, rig).run()
    if len(senders) != 1:
        ids = ", ".join(str(s) for s in sorted(senders)) or "none"
        raise RegistrationError(f"the tracker stream carried sender ids {ids}: one tracker "
                                "must stream to the receiver (filter it by source or sender "
                                "id)")
    options = prepared.options
    reg = register(prepared.model, np.array([m.q for m in measured]),
                   [m.reflector for m in measured], max_residual=options.max_residual,
                   max_condition=options.max_condition)
    record = RegistrationFile(reg, f"sender_id {senders.pop()}", datetime.now(UTC),
                              prepared.robot.name)
    write_registration(options.out, record)
    return RegistrationResult(record, measured, cycles, cycles * prepared.cabinet.bus.cycle_time,
                              time.perf_counter() - started)


class _Measurement:
    """The motion and the data of one registration on its rig."""

    def __init__(self, prepared: PreparedRegistration, rig: Rig) -> None:
        self.prepared, self.rig, self.say = prepared, rig, prepared.say
        self.options = prepared.options
        self.senders: set[int] = set()

    def run(self) -> tuple[list[PoseMeasurement], set[int], int]:
        p, rig = self.prepared, self.rig
        measured: list[PoseMeasurement] = []
        with rig:
            master = rig.master
            self.dt = master_dt(master)
            supervisor = Supervisor(p.robot.lower, p.robot.upper, self.dt, say=self.say,
                                    limits=SupervisorLimits(
                                        missing_limit=master.cabinet.timeouts.missing_tpdo_cycles))
            cycle = self.cycle = ControlCycle(rig, p.model, supervisor,
                                              Resampler(rig.resampler_config), "controller",
                                              None, 1)
            x0 = np.asarray(p.model.fk(p.poses[0])[0])
            interrupt = self.interrupt = Interrupt()
            try:
                with interrupt.installed():
                    master.configure()
                    with managed_collector() as collector:  # hil/collector.py
                        master.activate()
                        master.enable_all(each_cycle=lambda r: cycle.hold_enabled(r, x0))
                        for i, q in enumerate(p.poses):
                            # no holds around the move: the arm is at rest before it (the
                            # averaging) and the measurement waits for rest after it
                            move_to_start(cycle, q, self.say, interrupt,
                                          goal=f"pose {i + 1} of {len(p.poses)}", settle_s=0.0)
                            measured.append(self._measure(i, q))
                            collector.between_trials()
            except SafetyStop:
                Recoveries(cycle, 0, cycle.hold_enabled, self.say).quick_stop()
                raise
            finally:
                cycles = master.clock.cycle
                master.shutdown()  # a quick stop to rest of enabled drives, then disabled
        return measured, self.senders, cycles

    def _hold(self, q: np.ndarray) -> Measured:
        """One cycle holding ``q`` (rad) at rest."""
        if self.interrupt.count:
            raise SafetyStop("interrupted during the registration: quick stop")
        cycle = self.cycle
        m = cycle.measure()
        zero = np.zeros_like(q)
        cycle.send(m, q, zero, zero, None)
        return m

    def _measure(self, i: int, q: np.ndarray) -> PoseMeasurement:
        """Wait at pose ``i`` until every joint has been at rest for ``rest_s``, then average
        the tracker's samples for ``average_s`` while every joint stays at rest (a joint that
        moves meanwhile, a slip out of stiction, starts the wait again)."""
        o, names, cycle = self.options, self.prepared.robot.joint_names, self.cycle
        need, window = max(1, round(o.rest_s / self.dt)), max(1, round(o.average_s / self.dt))
        still, worst = 0, np.zeros_like(q)
        angles: list[np.ndarray] = []
        for _ in range(round(o.rest_timeout_s / self.dt) + window):
            m = self._hold(q)
            speeds = np.abs(m.qd)
            if float(speeds.max()) >= o.rest_rad_s:
                still, worst, cycle.samples = 0, speeds, None
                angles = []
                continue
            still += 1
            if still > need:
                angles.append(m.q)
                if len(angles) == window:
                    break
            elif still == need:
                cycle.samples = []  # what the tracker sends from the next cycle on
        else:
            cycle.samples = None
            j = int(np.argmax(worst))
            raise RegistrationError(f"pose {i}: the arm was not at rest for "
                                    f"{o.rest_s + o.average_s:g} s in a row within "
                                    f"{o.rest_timeout_s + o.average_s:g} s: {names[j]} moved at "
                                    f"{worst[j]:.3g} rad/s (at rest: every joint slower than "
                                    f"{o.rest_rad_s:g} rad/s)", pose=i)
        samples, cycle.samples = cycle.samples or [], None
        result = average(np.mean(angles, axis=0), samples)
        self.senders.update(s for s, _ in samples)
        if result.reflector is None:
            raise RegistrationError(f"pose {i}: the tracker did not see the reflector: "
                                    f"{result.valid} valid samples in {o.average_s:g} s at "
                                    f"rest (at least {MIN_SAMPLES}), {result.broken} "
                                    "beam-broken: a beam break?", pose=i)
        self.say(f"  pose {i}: at rest, {result.valid} tracker samples averaged (spread "
                 f"{result.spread * 1e6:.1f} µm" + (f", {result.outliers} outlier(s) left out"
                                                    if result.outliers else "") + ")")
        return result


def average(q: np.ndarray, samples: list[tuple[int, Sample]]) -> PoseMeasurement:
    """The mean reflector position of the valid ``samples`` (sender id, sample) at rest, the
    outliers (farther than ``OUTLIER_SIGMAS`` σ from the median on any axis) left out; no
    position with fewer than ``MIN_SAMPLES`` valid samples."""
    valid = [s for _, s in samples
             if s.status & Status.VALID and not s.status & Status.BEAM_BROKEN]
    broken = sum(1 for _, s in samples if s.status & Status.BEAM_BROKEN)
    if len(valid) < MIN_SAMPLES:
        return PoseMeasurement(q, None, len(valid), broken, 0, math.nan)
    points = np.array([s.position for s in valid])
    sigma = np.maximum(np.array([s.sigma for s in valid]), 1e-9)
    keep = np.all(np.abs(points - np.median(points, axis=0)) <= OUTLIER_SIGMAS * sigma, axis=1)
    inliers = points[keep]
    if len(inliers) < MIN_SAMPLES:
        return PoseMeasurement(q, None, len(inliers), broken, int((~keep).sum()), math.nan)
    mean = inliers.mean(axis=0)
    spread = float(np.sqrt(np.mean(np.sum((inliers - mean) ** 2, axis=1))))
    return PoseMeasurement(q, mean, len(inliers), broken, int((~keep).sum()), spread)


def report_lines(result: RegistrationResult, names: tuple[str, ...]) -> list[str]:
    """The registration in words: residual per pose (µm), RMS and max, the condition number,
    the 1-σ of each parameter, and where the tracker stands in the base frame."""
    reg: Registration = result.record.registration
    lines = [f"{'pose':>4}  " + " ".join(f"{n:>7}" for n in names) + "  samples"
             "   residual x/y/z (µm)        |r| (µm)"]
    for i, (m, r) in enumerate(zip(result.measured, reg.residuals, strict=True)):
        angles = " ".join(f"{math.degrees(v):7.2f}" for v in m.q)
        lines.append(f"{i:>4}  {angles}  {m.valid:>7}   " +
                     " ".join(f"{v * 1e6:8.1f}" for v in r) +
                     f"   {np.linalg.norm(r) * 1e6:8.1f}")
    worst = int(np.argmax(reg.residual_norms))
    rot = np.asarray(reg.rotation)
    origin = -rot.T @ reg.translation  # the tracker's origin in the base frame
    ypr = _ypr_deg(rot.T)
    lines += [
        f"residual RMS {reg.rms * 1e6:.1f} µm, max {reg.max * 1e6:.1f} µm (pose {worst}); "
        f"condition number {reg.condition:.2f}",
        "σ rotation " + _vector(reg.sigma_rotation * 1e6, "µrad") + ", translation "
        + _vector(reg.sigma_translation * 1e6, "µm") + ", offset "
        + _vector(reg.sigma_offset * 1e6, "µm"),
        "tracker in the base frame: at " + _vector(origin, "m", ".4f") + ", rpy "
        + _vector(ypr, "°", ".3f") + "; reflector offset from the TCP "
        + _vector(reg.offset * 1e3, "mm", ".3f"),
        f"tracker {result.record.tracker}; {result.cycles} cycles ({result.sim_s:.1f} s) in "
        f"{result.wall_s:.1f} s wall",
    ]
    return lines


def _vector(v: np.ndarray, unit: str, fmt: str = ".1f") -> str:
    return "[" + ", ".join(f"{x:{fmt}}" for x in v) + f"] {unit}"


def _ypr_deg(r: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (deg) of R = Rz(yaw)·Ry(pitch)·Rx(roll)."""
    pitch = math.asin(max(-1.0, min(1.0, -float(r[2, 0]))))
    return np.degrees([math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])])
