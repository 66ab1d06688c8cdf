"""The trial sequencer: trial after trial from rest at the path's start, with the online ILC.

Per cycle of a trial: λ(t) from the timing, the joint reference q_r(λ) plus the calibration
offsets, the tracker's error mapped to the joints (:func:`hil.joint_error.joint_error`), one
step of Algorithm 1, the cascade's command; at each trial's end its figures (on the rig's
ground truth, where it has one) and its table.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from drivers.tracker.resampler import EstimateStatus
from hil.collector import Collector
from hil.cycle import ControlCycle, Measured, master_dt
from hil.interrupt import Interrupt
from hil.joint_error import joint_error
from hil.log.session_log import trial_record
from hil.metrics import Source, TrialResult, orientation_errors, progress_line
from hil.nominal import NominalModel
from hil.path import Path
from hil.session_setup import PreparedSession
from hil.supervisor import SafetyStop
from hil.timing import make_timing

#: Why a tracker estimate is invalid, in words (the resampler's EstimateStatus).
WHY_INVALID = {EstimateStatus.NO_TRACK: "no track: a beam break, a gap or a re-lock",
               EstimateStatus.WARMING_UP: "the filter is warming up",
               EstimateStatus.TOO_OLD: "no fresh measurement: the stream stopped or froze",
               EstimateStatus.DEGRADED: "the stream scatters beyond its sigma",
               EstimateStatus.FROZEN: "the stream repeats one position",
               EstimateStatus.CLOCK: "the timestamps are off the clock"}
#: Cycles between two looks at the tracker chain's drop counters.
DROPS_EVERY = 100


@dataclass
class TrialTrace:
    """The pose of each cycle of a trial, with the reference λ it is compared with: the true
    pose where the rig knows it, else the tracker's position (cycles with a valid estimate)
    with the encoders' orientation (the paper's: FK of the measured joints, (17))."""

    lams: list[float] = field(default_factory=list)
    positions: list[np.ndarray] = field(default_factory=list)
    rotations: list[np.ndarray] = field(default_factory=list)
    source: Source = Source.TRUTH

    def add(self, lam: float, m: Measured, model: NominalModel) -> None:
        """The pose of the cycle measured in ``m`` (none: no truth and no valid estimate)."""
        if m.truth is not None:
            position, rotation = m.truth.position, m.truth.rotation
        else:
            if m.x is None:
                return
            position, rotation = m.x, np.asarray(model.fk(m.q)[1])
            self.source = Source.TRACKER
        self.lams.append(lam)
        self.positions.append(position)
        self.rotations.append(rotation)

    def figures(self, result: TrialResult, path: Path) -> TrialResult:
        """``result`` with its position (m) and orientation (rad) errors per cycle."""
        result.source = self.source
        if self.lams:
            lam, x, r = (np.asarray(self.lams), np.asarray(self.positions),
                         np.asarray(self.rotations))
            result.position = np.linalg.norm(np.asarray(path.position(lam)) - x, axis=1)
            result.orientation = orientation_errors(np.asarray(path.rotation(lam)), r)
        return result


class TrialSequencer:
    """Runs the trials of ``session`` from index ``first`` on (after a recovery: from rest at
    the path's start) on ``cycle``, with the calibration ``offsets`` (rad) added to the joint
    reference; appends each trial's figures to ``results``; ``collector``: the session's
    garbage collector, collected at each trial's end."""

    def __init__(self, cycle: ControlCycle, session: PreparedSession, first: int,
                 offsets: np.ndarray, results: list[TrialResult],
                 collector: Collector | None = None) -> None:
        self.cycle, self.first, self.offsets, self.results = cycle, first, offsets, results
        self.collector = collector  #: collects what the trial left, at its end
        self.trials, self.reference, self.path = session.trials, session.reference, session.path
        self.ilc, self.tables, self.say = session.ilc, session.tables, session.say
        self.trial = first  #: the trial under way
        self.trace = TrialTrace()  #: its truth so far
        self.interrupted = False  #: Ctrl-C ramped λ̇ down

    def run(self, interrupt: Interrupt, started: float) -> None:
        """Every trial to the end; raises SafetyStop from the supervisor (the trial under way
        is then :meth:`cut_short`)."""
        cycle, trials, ilc, first = self.cycle, self.trials, self.ilc, self.first
        master, supervisor, model = cycle.master, cycle.supervisor, cycle.model
        dt = master_dt(master)
        timing = make_timing([t.speed for t in trials[first:]])
        ilc.learning = trials[first].learning
        if first:
            ilc.begin_trial()
        lead = ilc.config.t_d
        stopping = False
        while True:
            if interrupt.count and not stopping:
                stopping = self.interrupted = True
                timing.stop()
                supervisor.note(master.clock.now_ns() * 1e-9, "stop",
                                "interrupted: ramping λ̇ down (again to quick-stop)")
            if interrupt.count > 1:
                raise SafetyStop("interrupted twice: quick stop")
            m = cycle.measure()
            sample = timing.step()
            if sample.done or first + sample.trial != self.trial:
                trial = self.trial
                self.results.append(self._finish(complete=not stopping
                                                 or first + sample.trial != trial))
                self.say(progress_line(self.results[-1], time.perf_counter() - started))
                self.tables.save(trials[trial])
                if sample.done:
                    return
                if self.collector is not None:
                    self.collector.between_trials()
                self.trial, self.trace = first + sample.trial, TrialTrace()
                ilc.learning = trials[self.trial].learning
            trial = self.trial
            cycle.rig.on_cycle(trial, sample.lam)
            q_r, qd_r, qdd_r = self.reference.reference(sample.lam, sample.lam_d,
                                                        sample.lam_dd)
            q_ref = q_r + self.offsets
            self.trace.add(sample.lam, m, model)  # this cycle's pose against its reference
            estimate = m.estimate
            assert estimate is not None
            now_s = m.time_ns * 1e-9  # the session's clock, as every other event
            supervisor.check_tracker(estimate.valid, now_s, WHY_INVALID.get(estimate.status, ""))
            if m.cycle % DROPS_EVERY == 0:
                supervisor.check_drops(cycle.drops(), now_s)
            x_r = np.asarray(self.path.position(sample.lam))
            e_q = joint_error(model, q_ref, m.q, x_r, m.x)
            # no learning while the robot starts from or comes to rest: later trials pass
            # these intervals at speed, where the error of a start (stiction, the ramp's
            # accelerations) does not repeat
            learn = estimate.valid and not sample.from_rest
            # the output is read t_d ahead (Algorithm 1's lead): so is its on/off, so that a
            # trial that switches it on starts with its correction in place
            ahead = trial + 1 < len(trials) and sample.lam + sample.lam_d * lead >= 1.0
            ilc.output = trials[trial + 1 if ahead else trial].output
            u = ilc.step(sample.lam, sample.lam_d, e_q, qd_r - m.qd, learn, dt)
            command = cycle.send(m, q_ref, qd_r, qdd_r, u)
            cycle.record(m, trial, lam=sample.lam, lam_dot=sample.lam_d, q_ref=q_ref,
                         command=command, u=u, e_q=e_q, x_r=x_r, x=m.x,
                         learning=learn and ilc.learning, output=ilc.output)

    def cut_short(self) -> TrialResult:
        """The figures of the trial under way so far, marked incomplete."""
        return self._finish(complete=False)

    def _finish(self, *, complete: bool) -> TrialResult:
        t = self.trials[self.trial]
        result = self.trace.figures(
            TrialResult(self.trial, t.speed, t.learning, t.output, complete=complete), self.path)
        log = self.cycle.log
        if log is not None:
            now = self.cycle.master.clock.now_ns()
            log.trial(trial_record(result), now)
            self.tables.attach(self.trial, t, log, now)
        return result
