"""What a session is before it runs: its options, and the session checked and ready.

:func:`prepare_session` checks everything a session needs (the cabinet's robot, the trial plan,
the path and its joint reference, the ILC and the table it starts from, the placement's bus
budget) before anything starts; the :class:`PreparedSession` it returns is run once on a rig
built for its cabinet (``hil.session.run_session``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path as FilePath

import numpy as np

from drivers.cabinet import CabinetConfig
from drivers.cabinet_checks import cabinet_budget
from drivers.canopen.busload import check_budget
from drivers.canopen.cia402 import Mode
from drivers.canopen.objects import (
    CONTROLWORD,
    TARGET_POSITION,
    TARGET_TORQUE,
    TORQUE_OFFSET,
    VELOCITY_OFFSET,
    ObjectKey,
)
from drivers.errors import ConfigError
from hil.cycle import PLACEMENTS
from hil.experiment import Experiment, Trial, load_experiment
from hil.ilc import IlcConfig, PathIlc
from hil.model.description import RobotDescription, load_robot
from hil.motion import BOUND
from hil.nominal import NominalModel
from hil.path import Path, load_path
from hil.reference import JointReference, load_reference
from hil.registration_file import RegistrationFile, read_registration
from hil.table_store import TableStore

#: A registration older than this is warned about (s): a week.
REGISTRATION_MAX_AGE_S = 7 * 86400.0
#: The quick check before the first trial stops a session whose tracker sees the TCP farther
#: than this (m) from where the registration puts it, or than 3 × the registration's largest
#: residual if that is more.
REGISTRATION_CHECK_M = 1e-3


@dataclass(frozen=True)
class SessionOptions:
    """What a user changes about a session (see ``hil run --help``); what the rig is (embedded
    or a real cabinet, the plant, the faults) is the rig's.

    Attributes:
        experiment: the trial plan.
        table_in: start from this learned table (.npz, or the last table of a session .mcap).
        table_out: write the table here at the end of every learning trial (atomically).
        trials: run only the first N trials (0: all).
        placement: where the cascade is closed, ``controller`` (CST) or ``drive`` (CSP).
        log: write the session log (MCAP, ``hil/log``) to this file.
        live: also serve the log's topics on Foxglove's WebSocket protocol at (host, port).
        recover: after a stop by the supervisor, recommission and re-enable the drives, move
            back to the path's start and go on with the next trial (at most this many times;
            0: a stop ends the session). A Ctrl-C stop is never recovered from.
        registration: the tracker's registration file (``hil tracker register``); a session
            needs one.
        registration_max_age_s: warn when the registration is older (s).
        registration_check_m: the quick check's bound (m), see ``REGISTRATION_CHECK_M``.
    """

    experiment: Experiment
    table_in: FilePath | None = None
    table_out: FilePath | None = None
    trials: int = 0
    placement: str = "controller"
    log: FilePath | None = None
    live: tuple[str, int] | None = None
    recover: int = 0
    registration: FilePath | None = None
    registration_max_age_s: float = REGISTRATION_MAX_AGE_S
    registration_check_m: float = REGISTRATION_CHECK_M


@dataclass(frozen=True)
class PreparedSession:
    """A session checked and ready to run on a rig built for ``cabinet`` (the cabinet of the
    placement) whose arm is at rest at :attr:`start`."""

    options: SessionOptions
    trials: tuple[Trial, ...]
    robot: RobotDescription
    model: NominalModel
    path: Path
    reference: JointReference
    ilc: PathIlc
    tables: TableStore
    cabinet: CabinetConfig
    say: Callable[[str], None]
    registration: RegistrationFile
    #: the sender id the registration is for: the session's tracker stream must carry it
    tracker_id: int

    @property
    def start(self) -> np.ndarray:
        """The joint angles (rad) at the path's start, ``(n,)``."""
        return self.reference.q_of(0.0)

    def motion(self) -> list[str]:
        """What the session moves, in words, before anything is known of the arm: the move to
        the path's start, the calibration and the trials with their speeds (the confirmation
        of an external cabinet)."""
        exp, trials, path = self.options.experiment, self.trials, self.path
        mode = "CST, the cascade closed in the controller" if self.options.placement == \
            "controller" else "CSP, the cascade closed in the drives"
        lines = [f"drives in {mode}", f"1. to the path's start: {BOUND}"]
        cal = exp.calibration
        if cal.enabled:
            lines.append(f"2. the calibration at λ = {cal.lam:g}: held at rest, "
                         f"{cal.iterations + 1} holds of {cal.settle_s + cal.average_s:g} s, "
                         "the main axes offset by what the tracker sees")
        groups: list[list[int]] = []
        for k, t in enumerate(trials):
            if groups and trials[groups[-1][0]].speed == t.speed:
                groups[-1].append(k)
            else:
                groups.append([k])
        speeds = ", ".join(
            (f"trial {g[0]}" if len(g) == 1 else f"trials {g[0]}-{g[-1]}")
            + f" at λ̇ = {trials[g[0]].speed:g} trials/s (a lap in {1 / trials[g[0]].speed:.3g} s)"
            for g in groups)
        fastest = max(t.speed for t in trials)
        lam = np.linspace(0.0, 1.0, 2001)
        tcp = float(np.linalg.norm(path.derivative(lam), axis=1).max()) * fastest
        joints = self.reference.max_speed_factor() * fastest
        j = int(np.argmax(joints))
        off = [str(k) for k, t in enumerate(trials) if not t.output]
        lines.append(f"{3 if cal.enabled else 2}. {len(trials)} trials back to back on path "
                     f"{path.name!r} ({path.length():.2f} m a lap): {speeds}; at "
                     f"{fastest:g} trials/s the TCP up to {tcp:.3f} m/s, the joints up to "
                     f"{joints[j]:.3f} rad/s ({self.cabinet.axes[j].name})"
                     + (f"; the ILC output off in trial {', '.join(off)}" if off else ""))
        return lines


def placed_cabinet(cabinet: CabinetConfig, placement: str) -> CabinetConfig:
    """The cabinet for a placement: every axis in CST with RPDO1 carrying target torques
    (``controller``), or in CSP with RPDO1 = controlword, target position and torque offset and
    RPDO2 = velocity offset (``drive``: 12 bytes per axis do not fit one 64-byte FD frame)."""
    rpdos: tuple[tuple[ObjectKey, ...], ...]
    if placement == "controller":
        mode, rpdos = Mode.CST, ((CONTROLWORD, TARGET_TORQUE),)
    elif placement == "drive":
        mode, rpdos = Mode.CSP, ((CONTROLWORD, TARGET_POSITION, TORQUE_OFFSET),
                                 (VELOCITY_OFFSET,))
    else:
        raise ConfigError(f"placement {placement!r}; allowed: {', '.join(PLACEMENTS)}")
    return replace(cabinet, axes=tuple(replace(a, mode=mode, rpdos=rpdos)
                                       for a in cabinet.axes))


def check_robot(cabinet: CabinetConfig, robot: RobotDescription) -> None:
    """Refuse a cabinet that does not say it drives ``robot``: a session's whole control law
    (reference, cascade, feedforward, the ILC's mapping) is that robot's nominal model."""
    if cabinet.robot == robot.name:
        return
    said = ("does not say which robot its axes drive" if cabinet.robot is None
            else f"says robot = {cabinet.robot!r}")
    raise ConfigError(f"{cabinet.source or 'cabinet'}: robot: the cabinet {said}, and a "
                      f"session's control law is the nominal model of {robot.name!r}: set "
                      f"robot = {robot.name!r} only if the axes drive that robot")


def prepare_session(cabinet: CabinetConfig, options: SessionOptions | None = None, *,
                    say: Callable[[str], None] = print,
                    registration: Callable[[], FilePath] | None = None) -> PreparedSession:
    """Check the session of ``options`` on ``cabinet``: ConfigError before anything starts.
    ``registration``: where the tracker's registration comes from when ``options`` names none
    (an embedded cell's, which may have to be measured first): called last, once everything
    else has passed."""
    options = options or SessionOptions(load_experiment("experiment1"))
    exp = options.experiment
    trials = exp.trials[:options.trials] if options.trials else exp.trials
    if exp.calibration.enabled and exp.calibration.lam != 0.0:
        raise ConfigError(f"{exp.source or exp.name}: [calibration] lam other than 0 needs a "
                          "move to the point: only the start point (lam = 0) is supported")
    robot = load_robot()
    check_robot(cabinet, robot)
    model = NominalModel(robot)
    try:
        path = load_path(None if exp.path == "default" else exp.path)
    except ConfigError as exc:
        raise ConfigError(f"{exp.source or exp.name}: path = {exp.path!r}: {exc}") from None
    reference = load_reference(path, model, max(t.speed for t in trials))
    try:
        ilc = PathIlc(IlcConfig(n_joints=robot.n_joints, closed=path.closed, **exp.ilc))
    except (TypeError, ConfigError) as exc:  # a value of the wrong kind or size
        raise ConfigError(f"{exp.source or exp.name}: [ilc]: {exc}") from None
    tables = TableStore(ilc, exp, path, robot.joint_names, options.table_out)
    tables.load(options.table_in, say)
    cabinet = placed_cabinet(cabinet, options.placement)
    check_budget(cabinet_budget(cabinet))  # the placement's PDOs, before anything is sent
    if options.live is not None and options.log is None:
        raise ConfigError("the live view is served by the session logger: it needs a log "
                          "(drop --no-log)")
    if options.registration is None and registration is not None:
        options = replace(options, registration=registration())
    record, tracker_id = load_session_registration(options, robot, say)
    return PreparedSession(options, trials, robot, model, path, reference, ilc, tables,
                           cabinet, say, record, tracker_id)


def load_session_registration(options: SessionOptions, robot: RobotDescription,
                              say: Callable[[str], None]) -> tuple[RegistrationFile, int]:
    """The session's registration and the sender id it is for: ConfigError when there is
    none, it is corrupt, or it is for another robot or a tracker the stream cannot name; a
    warning when it is older than ``options.registration_max_age_s``."""
    path = options.registration
    if path is None:
        raise ConfigError("no registration of the tracker: a session maps what the tracker "
                          "measures into the robot's base through one. Measure it with 'hil "
                          "tracker register --out FILE' (add --external for a real cabinet) "
                          "and pass --registration FILE")
    record = read_registration(path)
    where = f"{path}"
    if record.robot != robot.name:
        raise ConfigError(f"{where}: robot = {record.robot!r}, this session's robot is "
                          f"{robot.name!r}: register the tracker with this robot")
    if record.registration.poses.shape[1] != robot.n_joints:
        raise ConfigError(f"{where}: its poses have {record.registration.poses.shape[1]} "
                          f"joints, the robot {robot.n_joints}")
    kind, _, number = record.tracker.partition(" ")
    if kind != "sender_id" or not number.isdigit():
        raise ConfigError(f"{where}: tracker = {record.tracker!r}: a session checks the "
                          "stream's sender id against it: 'sender_id N'")
    age = record.age_s()
    if age > options.registration_max_age_s:
        say(f"warning: the registration {where} is {age / 86400:.1f} days old (more than "
            f"{options.registration_max_age_s / 86400:g}): if anything in the cell moved, "
            "register the tracker again")
    return record, int(number)
