"""One control cycle on a rig: collect the TPDOs and the tracker, check, command, send, record.

Within cycle k (the timing contract of DESIGN.md): :meth:`ControlCycle.measure` gives the state
at t_k (the drives sampled it on SYNC k) and the tracker estimate for t_k; the command computed
from them goes out with :meth:`ControlCycle.send` and acts from SYNC k+1 on. Every cycle from
enabling to the end is logged once (:meth:`ControlCycle.record`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.canopen.master import CycleReport, Master
from drivers.tracker.codec import Sample, Status
from drivers.tracker.resampler import Estimate, Measurement, Resampler
from hil.control import ComputedTorque
from hil.cycle_record import CycleRecord, Phase, TcpPose
from hil.log.logger import SessionLog
from hil.log.session_log import CycleRecorder
from hil.nominal import NominalModel
from hil.rig import Rig
from hil.supervisor import Supervisor
from hil.tracker_frame import TrackerFrame

#: Where the cascade (4)–(9) is closed: ``controller`` (drives in CST, Fig. 2 of the paper) or
#: ``drive`` (drives in CSP with velocity and torque offsets; the setpoint is q_r + u).
PLACEMENTS = ("controller", "drive")


@dataclass(slots=True)
class Measured:
    """A cycle's inputs: its cycle count and time (ns) at the collect, joint angles (rad) and
    speeds (rad/s) ``(n,)``, the tracker estimate for that time (None: not asked for), the
    true pose (if the rig knows it), and the TCP the tracker sees."""

    cycle: int
    time_ns: int
    q: np.ndarray
    qd: np.ndarray
    #: the resampler's estimate of the reflector (tracker frame): its validity and status
    estimate: Estimate | None
    truth: TcpPose | None
    #: the tracker's TCP position (3,) m, base frame (through the registration), None when
    #: the estimate is invalid
    x: np.ndarray | None = None


class ControlCycle:
    """The cycle's steps on ``rig``, shared by every phase of a session. ``frame``: the
    registration that maps the tracker into the base frame (None: the tracker's frame is taken
    as it is, for a registration that measures it)."""

    def __init__(self, rig: Rig, model: NominalModel, supervisor: Supervisor,
                 resampler: Resampler, placement: str, log: SessionLog | None,
                 n_intervals: int, frame: TrackerFrame | None = None) -> None:
        self.rig = rig
        self.master: Master = rig.master
        self.model = model
        self.supervisor = supervisor
        self.resampler = resampler
        self.placement = placement
        self.controller = ComputedTorque(model, master_dt(self.master))
        self.log = log
        self.recorder = CycleRecorder(log, n_intervals) if log is not None else None
        self.names = model.robot.joint_names
        #: the report of the cycle collected by :meth:`measure` whose commands are not sent yet
        self.current: CycleReport | None = None
        self._states: dict[int, object] = {}  # node id → last logged CiA 402 state
        #: when a list: every raw tracker sample :meth:`read_tracker` reads is also appended
        #: to it, with its datagram's sender id (``hil tracker register`` averages them)
        self.samples: list[tuple[int, Sample]] | None = None
        self.frame = frame
        self._zero = np.zeros(model.robot.n_joints)
        #: the sender ids of every datagram read so far (a registration is for one tracker)
        self.senders: set[int] = set()

    # -- in --------------------------------------------------------------------------------------
    def measure(self) -> Measured:
        """Collect this cycle (TPDOs, supervision, the tracker); raises SafetyStop on a finding
        that stops the robot."""
        report = self.current = self.master.collect()
        now = report.time_ns
        if self.log is not None:
            self.log_drive_states(now)
        self.supervisor.check_report(report, now * 1e-9)
        self.read_tracker()
        return self.state(report, self.resampler.estimate(now))

    def state(self, report: CycleReport, estimate: Estimate | None = None) -> Measured:
        """The joint state of the cycle ``report`` collected, with the tracker's ``estimate``
        and the rig's truth, both through the registration into the base frame."""
        master, frame = self.master, self.frame
        q = np.asarray(master.positions())
        truth = self.rig.truth()
        x = estimate.position if estimate is not None and estimate.valid else None
        if frame is not None:
            x = frame.tcp(x, q) if x is not None else None
            truth = frame.pose(truth) if truth is not None else None
        return Measured(report.cycle, report.time_ns, q, np.asarray(master.velocities()),
                        estimate, truth, x)

    def read_tracker(self) -> None:
        """What the tracker sent since the last cycle, into the resampler (and the log), each
        sample with its datagram's receive time (the source's stamp, on the control clock)."""
        log, sink = self.log, self.samples
        for received in self.rig.tracker.read_datagrams(0.0):
            datagram = received.datagram
            self.senders.add(datagram.sender_id)
            if sink is not None:
                sink.extend((datagram.sender_id, s) for s in datagram.samples)
            for s in datagram.samples:
                valid = bool(Status(s.status) & Status.VALID)
                self.resampler.ingest(Measurement(s.t_ns, np.asarray(s.position),
                                                  np.asarray(s.sigma), valid, received.recv_ns))
                if log is not None:
                    log.tracker_sample(s.t_ns, received.recv_ns, datagram.sender_id,
                                       datagram.sequence, s.position, s.sigma, int(s.status))

    def log_drive_states(self, now: int) -> None:
        """``/drives/status``: every change of a drive's CiA 402 state."""
        assert self.log is not None
        for axis, proxy in zip(self.master.axes, self.master.proxies, strict=True):
            state = proxy.state
            if self._states.get(axis.node_id, "") is not state:
                self._states[axis.node_id] = state
                self.log.drive_status(now, axis.node_id, axis.name,
                                      state.name if state is not None else "UNKNOWN",
                                      proxy.fault_active)

    def drops(self) -> dict[str, int]:
        """What the tracker source and the resampler dropped so far, by reason."""
        drops = self.rig.tracker.counters.drops()
        drops["gated"] = self.resampler.counters.gated
        return drops

    # -- out -------------------------------------------------------------------------------------
    def send(self, m: Measured, q_ref: np.ndarray, qd_r: np.ndarray, qdd_r: np.ndarray,
             u: np.ndarray | None) -> np.ndarray:
        """Check (following error, limits), command, send; returns the command: torques (N·m)
        or, with the cascade in the drive, setpoints (rad). ``u`` the ILC output (rad)."""
        master = self.master
        self.supervisor.check_state(m.q, q_ref, master.clock.now_ns() * 1e-9, self.names)
        if self.placement == "drive":
            command = q_ref if u is None else q_ref + u
            master.set_targets(list(command))
            master.set_feedforward(
                velocities=list(qd_r),
                torques=list(self.controller.feedforward(m.q, m.qd, qd_r, qdd_r)))
        else:
            command = self.controller.torque(m.q, m.qd, q_ref, qd_r, qdd_r, u)
            master.set_targets(list(command))
        self.finish()
        return command

    def finish(self) -> None:
        """Send the open cycle's RPDOs and SYNC (with whatever the outputs hold)."""
        self.master.send()
        self.current = None

    def hold_enabled(self, report: CycleReport, x_r: np.ndarray) -> None:
        """A cycle while the drives enable (run by the master between collect and send): hold
        each axis where it is against gravity; logged as :attr:`Phase.ENABLING` with the
        reference TCP position ``x_r`` (3,) m."""
        now = report.time_ns
        self.read_tracker()
        if self.log is not None:
            self.log_drive_states(now)
        master = self.master
        q = np.asarray(master.positions())
        gravity = self.model.gravity(q)
        if self.placement == "drive":
            command = q
            master.set_targets(list(q))
            master.set_feedforward(torques=list(gravity))
        else:
            command = gravity
            master.set_targets(list(gravity))
        if self.recorder is not None:
            self.record(self.state(report), Phase.ENABLING, q_ref=q, command=command, x_r=x_r)

    def stopping(self, report: CycleReport) -> None:
        """A cycle of the quick stop (:attr:`Phase.QUICK_STOP`), collected in ``report``: the
        drives brake on their own, nothing is commanded. The tracker is read on, so that its
        stream does not pile up."""
        self.read_tracker()
        if self.recorder is None:
            return
        m = self.state(report)
        self.record(m, Phase.QUICK_STOP, q_ref=m.q, command=np.full_like(m.q, math.nan),
                    x_r=np.full(3, math.nan))

    def record(self, m: Measured, trial: int, *, q_ref: np.ndarray, command: np.ndarray,
               x_r: np.ndarray, lam: float = 0.0, lam_dot: float = 0.0,
               u: np.ndarray | None = None, e_q: np.ndarray | None = None,
               x: np.ndarray | None = None, learning: bool = False,
               output: bool = False) -> None:
        """The ``/hil/cycle`` record (and the truth) of the cycle measured in ``m``, if the
        session is logged: ``trial`` (an index or a :class:`Phase`), the reference ``q_ref``
        (rad), the command sent, the reference TCP ``x_r`` (m), λ and λ̇, the ILC's output
        ``u`` and error ``e_q`` (rad; None: zeros), the tracker's estimate ``x`` (m; None:
        invalid) and whether the ILC learned and was applied."""
        if self.recorder is None:
            return
        master = self.master
        exchange = master.exchange
        assert exchange is not None
        if u is None or e_q is None:
            zero = self._zero  # the recorder copies what it is given
            u, e_q = (zero if u is None else u), (zero if e_q is None else e_q)
        self.recorder.cycle(CycleRecord(
            m.cycle, m.time_ns, trial, lam, lam_dot, q_ref, m.q, m.qd, command, u, e_q, x_r, x,
            learning, output, master.clock.overruns, exchange.missing_total, m.truth))


def master_dt(master: Master) -> float:
    """The cycle time (s) of the master's cabinet."""
    return master.cabinet.bus.cycle_time
