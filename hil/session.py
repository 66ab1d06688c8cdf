"""A learning session on a rig: bring-up, the move to the start, calibration, trials, the stop.

:func:`run_session` drives the rig it is handed (``hil/rig.py``) through the phases of a
session prepared by ``hil.session_setup.prepare_session``: enabling, the joint move to the
path's start (``hil/motion.py``; none if the arm is there), the calibration of Sec. V, the
trials (``hil/trials.py``), quick stops and recoveries (``hil/recovery.py``). The session never
knows whether its rig is simulated.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path as FilePath

import numpy as np

from drivers.canopen.master import CycleReport
from drivers.tracker.resampler import Resampler
from hil.calibration import CalibrationResult, calibrate
from hil.collector import Collector, managed_collector
from hil.cycle import ControlCycle, Measured, master_dt
from hil.cycle_record import Phase
from hil.interrupt import Interrupt
from hil.log.logger import LogSummary, SessionLog
from hil.log.session_log import describe_session
from hil.metrics import TrialResult
from hil.model.urdf import to_urdf
from hil.motion import move_to_start
from hil.path import default_path_file
from hil.recovery import Recoveries, Recovery, RecoveryRefused
from hil.registration_check import check_tracker_id, judge_registration, measure_registration
from hil.rig import Rig, RigNote
from hil.session_setup import PreparedSession
from hil.supervisor import Event, SafetyStop, Supervisor, SupervisorLimits
from hil.tracker_frame import TrackerFrame
from hil.trials import TrialSequencer


@dataclass
class SessionResult:
    """What a session did: per-trial figures, calibration, events, and why it ended."""

    trials: list[TrialResult]
    calibration: CalibrationResult | None = None
    events: list[Event] = field(default_factory=list)
    stopped: str | None = None  #: the cause, if the supervisor stopped the robot
    interrupted: bool = False  #: Ctrl-C / SIGTERM ended it early (ramped down)
    cycles: int = 0
    wall_s: float = 0.0
    overruns: int = 0
    log: LogSummary | None = None
    #: what the rig reported (the embedded rig: every fault it injected, and their ends)
    notes: list[RigNote] = field(default_factory=list)
    #: the tracker chain's counters: receiver (``rx_*``) and resampler (``kf_*``)
    tracker: dict[str, int] = field(default_factory=dict)
    recoveries: list[Recovery] = field(default_factory=list)
    stopped_s: float | None = None  #: when the supervisor stopped the robot (s)
    halted_s: float | None = None  #: when every drive had come to rest after that (s)
    #: the quick check: how far (m) the tracker saw the TCP from where the registration puts it
    registration_check: float | None = None
    #: the garbage collections that ran from the drives' start on (``hil/collector.py``)
    collector: Collector | None = None
    #: a session paced on the wall clock: its cycles' work and wake-up lateness (µs,
    #: ``drivers.canopen.pacing.CycleTiming.summary``); None in lock-step
    timing: dict[str, float] | None = None
    late_tpdos: int = 0  #: TPDOs that came after their cycle's collect
    missing_tpdos: int = 0  #: TPDOs of a cycle that never came in it
    cpu_s: float = 0.0  #: the process's CPU time (s, every thread) over the session


def timing_line(result: SessionResult) -> str:
    """The cycle timing of a session paced on the wall clock, in one line."""
    t = result.timing
    assert t is not None, "a lock-step session has no cycle timing"
    cycles = max(int(t["cycles"]), 1)
    return (f"cycle timing: work median {t['work_median_us']:.0f} µs, p99 "
            f"{t['work_p99_us']:.0f} µs, max {t['work_max_us']:.0f} µs; waiting for the "
            f"TPDOs median {t['wait_median_us']:.0f} µs, p99 {t['wait_p99_us']:.0f} µs; "
            f"wake-up late median "
            f"{t['late_median_us']:.0f} µs, p99 {t['late_p99_us']:.0f} µs, max "
            f"{t['late_max_us']:.0f} µs; {result.overruns} overruns "
            f"({100 * result.overruns / cycles:.2f} % of {cycles} cycles); TPDOs late "
            f"{result.late_tpdos}, missing {result.missing_tpdos}; CPU {result.cpu_s:.1f} s of "
            f"{result.wall_s:.1f} s wall ({100 * result.cpu_s / max(result.wall_s, 1e-9):.0f} %)")


def run_session(session: PreparedSession, rig: Rig) -> SessionResult:
    """Run ``session`` on ``rig`` (built for ``session.cabinet``); returns its figures."""
    options, say = session.options, session.say
    with rig:
        log = None
        if options.log is not None:  # the logger boots while the drives come up
            log = SessionLog(options.log, live=options.live)
            if options.live is not None:
                say(f"live view: ws://{options.live[0]}:{options.live[1]} (open it in Foxglove)")
            _describe(log, session, rig)
        try:
            result = _Session(session, rig, log).run()
        finally:
            if log is not None:
                summary = log.close()
                if summary.error:
                    say(f"session log {summary.path}: {summary.error}")
        result.log = summary if log is not None else None
        return result


def _describe(log: SessionLog, session: PreparedSession, rig: Rig) -> None:
    """The log's ``session`` metadata and attachments: what it takes to rerun the session."""
    exp, cabinet = session.options.experiment, session.cabinet
    files: dict[str, tuple[str, bytes]] = {
        "robot.urdf": ("application/xml", to_urdf(session.robot).encode())}
    path_file = default_path_file() if exp.path == "default" else FilePath(exp.path)
    for name, source in (("plan.toml", exp.source), ("path.toml", path_file),
                         ("cabinet.toml", cabinet.source),
                         ("registration.toml", session.options.registration)):
        if source is not None and FilePath(source).is_file():
            files[name] = ("application/toml", FilePath(source).read_bytes())
    files.update(rig.attachments())
    describe_session(log, {
        "plan": exp.name, "path_digest": session.path.digest, **rig.describe(),
        "robot": session.robot.name, "cycle_time_s": repr(cabinet.bus.cycle_time),
        "placement": session.options.placement, "realtime": str(rig.master.clock.realtime),
        "table_in": str(session.options.table_in or ""),
        "registration": str(session.options.registration or ""),
        "registration_date": session.registration.date.isoformat(),
        "tracker": session.registration.tracker}, files)


class _Session:
    """One session's phases on its rig."""

    def __init__(self, session: PreparedSession, rig: Rig, log: SessionLog | None) -> None:
        self.session, self.rig, self.say = session, rig, session.say
        robot = session.robot
        master = rig.master
        self.dt = master_dt(master)
        self.supervisor = Supervisor(robot.lower, robot.upper, self.dt, say=session.say,
                                     limits=SupervisorLimits(
                                         missing_limit=master.cabinet.timeouts.missing_tpdo_cycles))
        self.result = SessionResult([])
        self.log = log
        if log is not None:
            self.supervisor.listeners.append(
                lambda ev: log.event(round(ev.time_s * 1e9), ev.kind, ev.text))
        rig.listen(self._note)
        self.frame = TrackerFrame(session.registration.registration, session.model)
        self.cycle = ControlCycle(rig, session.model, self.supervisor,
                                  Resampler(rig.resampler_config), session.options.placement,
                                  log, session.ilc.config.n_intervals, self.frame)
        self.offsets = np.zeros(robot.n_joints)
        self.recoveries = Recoveries(self.cycle, session.options.recover, self._enabling,
                                     self.say)

    def _note(self, note: RigNote) -> None:
        """What the rig did (a fault injected): kept, shown and logged."""
        self.result.notes.append(note)
        self.say(f"  [{note.time_s:8.3f} s] {note.label or note.name}: {note.text}")
        if self.log is not None:
            self.log.event(round(note.time_s * 1e9), note.name, note.text, note.topic)

    def run(self) -> SessionResult:
        s, master, result = self.session, self.rig.master, self.result
        started, cpu = time.perf_counter(), time.process_time()
        interrupt = Interrupt()
        try:
            with interrupt.installed():
                master.configure()
                # frozen before anything is cyclic: the one full collection takes ~0.1 s
                with managed_collector() as result.collector:
                    master.activate()
                    master.enable_all(each_cycle=self._enabling)
                    check_tracker_id(self.session, self.cycle.senders)
                    self.say(f"session {s.options.experiment.name}: {len(s.trials)} trials on "
                             f"path {s.path.name!r} ({s.reference.intervals} intervals), drives "
                             f"enabled in {master.axes[0].mode.name} (cascade closed in the "
                             f"{s.options.placement})")
                    self._move(interrupt, started)
        except RecoveryRefused as exc:  # its quick stop is done, and was not confirmed
            result.stopped, result.stopped_s = str(exc), exc.stopped_s
        except SafetyStop as exc:
            result.stopped = str(exc)
            result.stopped_s = master.clock.now_ns() * 1e-9
            if self.recoveries.quick_stop():
                result.halted_s = master.clock.now_ns() * 1e-9
        finally:
            result.events = self.supervisor.events
            result.recoveries = self.recoveries.done
            counters = self.cycle.resampler.counters
            result.tracker = {
                **{f"rx_{k}": v for k, v in self.rig.tracker.counters.as_dict().items()},
                **{f"kf_{k}": v for k, v in vars(counters).items()}}
            result.cycles = master.clock.cycle
            result.overruns = master.clock.overruns
            timing = getattr(master.clock, "timing", None)
            result.timing = timing.summary() if timing is not None else None
            if master.exchange is not None:
                result.late_tpdos = master.exchange.late_total
                result.missing_tpdos = master.exchange.missing_total
            master.shutdown()
            result.wall_s = time.perf_counter() - started
            result.cpu_s = time.process_time() - cpu
        return result

    def _move(self, interrupt: Interrupt, started: float) -> None:
        """Everything after the bring-up: to the start, the check, the calibration, the trials
        and the recoveries between them."""
        s, result = self.session, self.result
        collector = result.collector
        move_to_start(self.cycle, self._start(), self.say, interrupt)
        self._check_registration()
        self._calibrate()
        first = 0
        while True:
            trials = TrialSequencer(self.cycle, s, first, self.offsets, result.trials,
                                    collector)
            try:
                trials.run(interrupt, started)
                break
            except SafetyStop as exc:
                # the trial under way ends here: its figures so far, incomplete
                result.trials.append(trials.cut_short())
                first = trials.trial + 1
                self.recoveries.recover_or_raise(exc, interrupt, first < len(s.trials),
                                                 self._start)
            finally:
                result.interrupted |= trials.interrupted

    def _start(self) -> np.ndarray:
        """Where the arm moves to before the calibration and after a recovery: the path's start
        with the calibration offsets (none yet before it), rad ``(n,)``."""
        return self.session.start + self.offsets

    def _enabling(self, report: CycleReport) -> None:
        self.cycle.hold_enabled(report, np.asarray(self.session.path.position(0.0)))

    def _check_registration(self) -> None:
        """The quick check at rest at the calibration pose (``hil/registration_check.py``)."""
        cal = self.session.options.experiment.calibration
        q_point = self.session.reference.q_of(cal.lam) + self.offsets
        distance = self.result.registration_check = measure_registration(
            self.session, self.cycle, self.frame,
            lambda: self._hold_measured(q_point, Phase.CHECK), self.dt)
        judge_registration(self.session, distance)

    def _calibrate(self) -> None:
        s = self.session
        cal = s.options.experiment.calibration
        if not cal.enabled:
            return
        q_point, x_point = s.reference.q_of(cal.lam), s.path.position(cal.lam)
        res = calibrate(self._hold, s.model, q_point, np.asarray(x_point), cal, self.dt)
        self.offsets = res.offsets
        self.result.calibration = res
        before, after = (1e3 * float(np.linalg.norm(e)) for e in (res.error_before,
                                                                  res.error_after))
        offsets = ", ".join(f"{math.degrees(v) * 1e3:.1f}" for v in res.offsets[:3])
        self.say(f"calibration at λ = {cal.lam:g}: TCP error {before:.3f} mm → {after:.3f} mm;"
                 f" main-axis offsets {offsets} (1e-3°)")

    def _hold(self, q_ref: np.ndarray) -> np.ndarray | None:
        """One cycle at rest at ``q_ref`` (the calibration): the tracker's estimate (m) or
        None."""
        return self._hold_measured(q_ref).x

    def _hold_measured(self, q_ref: np.ndarray, phase: Phase = Phase.CALIBRATION) -> Measured:
        """One cycle at rest at ``q_ref`` (rad), logged as ``phase``."""
        cycle = self.cycle
        m = cycle.measure()
        zero = np.zeros_like(q_ref)
        command = cycle.send(m, q_ref, zero, zero, None)
        if cycle.recorder is not None:
            lam = self.session.options.experiment.calibration.lam
            cycle.record(m, phase, lam=lam, q_ref=q_ref, command=command,
                         e_q=q_ref - m.q, x_r=np.asarray(self.session.path.position(lam)), x=m.x)
        return m
