"""The embedded rig: the virtual cabinet and the virtual tracker in this process, behind the
same :class:`~hil.rig.Rig` interface as a real cabinet.

This module and the command line are the composition root: the only places that import both
the control code (``hil``) and the simulator (``sim_target``). The virtual cabinet sits on a
in-process link of two buses (``sim_target.bus_pair``), served on the controller's thread
whenever the master waits for a frame: one thread, deterministic, lock-step by default.
The virtual tracker streams its datagrams over loopback UDP to the rig's own receiver; the
plant's true TCP pose is the rig's ground truth; faults are injected through the rig's cycle
hook and the cabinet's tap.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from drivers.cabinet import CabinetConfig
from drivers.canopen.master import Master
from drivers.errors import ConfigError
from drivers.tracker.receiver import TrackerSource, UdpTrackerSource
from drivers.tracker.resampler import ResamplerConfig
from hil.cycle_record import TcpPose
from hil.experiment import Experiment, load_experiment
from hil.model.description import default_path
from hil.registration_cache import cached_registration, cell_key
from hil.registration_file import read_registration
from hil.rig import MAX_DATAGRAMS_PER_CYCLE, Rig, RigNote
from hil.session import SessionResult, run_session
from hil.session_setup import (
    REGISTRATION_MAX_AGE_S,
    PreparedSession,
    SessionOptions,
    prepare_session,
)
from hil.tracker_register import (
    PreparedRegistration,
    RegisterOptions,
    prepare_registration,
    run_registration,
)
from sim_target.bus_pair import BusPairEnd, bus_pair
from sim_target.cabinet import PLANTS, VirtualCabinet, plant_kind, tracker_placement
from sim_target.fault_spec import FaultSpec, parse_fault
from sim_target.faults import FaultInjector, Injection
from sim_target.profile import PlantProfile, load_profile, profile_path
from sim_target.tracker import TrackerConfig, UdpSender, VirtualTracker

#: Where the embedded tracker's receiver binds by default (loopback, any free port).
LOOPBACK = ("127.0.0.1", 0)
#: Bumped when the registration's procedure or solve changes: cached ones are measured again.
REGISTRATION_VERSION = 1
#: The pose set and the tracker seed of an embedded cell's registration.
REGISTRATION_POSES, REGISTRATION_SEED = "compact", 1


def embedded_channel(cabinet: CabinetConfig) -> CabinetConfig:
    """The cabinet on a fresh in-process channel (``virtual``: no other process can see it),
    whose link is :func:`embedded_link`'s."""
    bus = replace(cabinet.bus, interface="virtual", channel=f"hil-{uuid.uuid4().hex[:8]}")
    return replace(cabinet, bus=bus)


def embedded_link(cabinet: CabinetConfig) -> tuple[BusPairEnd, BusPairEnd]:
    """The in-process link of ``cabinet``'s embedded cabinet: (the master's end, the virtual
    cabinet's end), named after its channel."""
    return bus_pair(cabinet.bus.channel, fd=cabinet.bus.fd)


def with_plant(cabinet: CabinetConfig, profile: str | None) -> CabinetConfig:
    """The cabinet with plant ``profile`` on every axis (None: as the file says)."""
    if profile is None:
        return cabinet
    return replace(cabinet, axes=tuple(replace(a, plant=profile) for a in cabinet.axes))


def session_tracker(seed: int) -> TrackerConfig:
    """The virtual tracker of an embedded session: time-synchronised with the controller (as a
    tracker triggered by it, or synchronised by PTP), one sample per datagram."""
    return TrackerConfig(samples_per_datagram=1, clock_offset_s=0.0, clock_drift=0.0, seed=seed)


def cell_tracker(cabinet: CabinetConfig, seed: int) -> TrackerConfig:
    """The virtual tracker of ``cabinet``'s cell: the session's (:func:`session_tracker`),
    placed where the cabinet's plant profile puts it and its reflector (``[tracker]``)."""
    return replace(session_tracker(seed), placement=tracker_placement(cabinet))


def robot_profile(cabinet: CabinetConfig, n_joints: int, what: str, why: str) -> PlantProfile:
    """The cabinet's plant profile, refused (ConfigError saying ``what`` needs it and ``why``)
    unless it is a MuJoCo robot."""
    kind = plant_kind(cabinet)
    profile = None if kind in PLANTS else load_profile(kind, n_joints)
    if profile is None or profile.is_ideal:
        raise ConfigError(f"plant {kind!r}: {what} needs a MuJoCo plant profile ('paper' or "
                          f"'rigid'): {why}")
    return profile


def embedded_master(cabinet: CabinetConfig, sim: VirtualCabinet, end: BusPairEnd, *,
                    lockstep: bool) -> Master:
    """The master of ``sim`` (a cabinet started with ``threaded=False`` on the other end of
    ``end``'s link, :func:`embedded_link`), on ``end``, which serves the cabinet whenever the
    master waits for a frame. A peer served on this thread has answered before the master
    reads: the TPDOs of a cycle, an SDO answer, the boot-ups after a reset are there, or they
    will not come. So the master waits 0 s for them (its TPDO, SDO and boot-up timeouts; its
    timeout paths run as on a rig) and never spends wall time on a frame that cannot come."""
    cabinet = replace(cabinet, timeouts=replace(cabinet.timeouts, tpdo=0.0, sdo=0.0,
                                                boot=0.0))
    end.serve_with(sim.serve_pending)
    return Master(cabinet, end, lockstep=lockstep, owns_bus=True)


def plan_faults(experiment: Experiment) -> tuple[FaultSpec, ...]:
    """The faults of a plan's ``[[fault]]`` tables; ConfigError naming the file and table."""
    return tuple(parse_fault(table.raw, table.where) for table in experiment.faults)


class EmbeddedRig(Rig):
    """The virtual cabinet of ``cabinet`` with its plant (its arm at rest at ``start``, rad,
    where the plant allows it), optionally the virtual ``tracker`` on the plant's true TCP
    (streaming to this rig's own receiver bound at ``listen``, or to ``send_to``), ``faults``
    injected (``seed`` for their random choices). ``realtime``: the master paces SYNC on the
    wall clock; the cabinet still steps on SYNC.

    Everything is built and checked here (a fault for a node the cabinet lacks, a plant that
    cannot take it, is refused before anything starts); entering the rig binds the sockets and
    powers the drives on.
    """

    def __init__(self, cabinet: CabinetConfig, *, start: Sequence[float] | None = None,
                 tracker: TrackerConfig | None = None, listen: tuple[str, int] = LOOPBACK,
                 send_to: tuple[str, int] | None = None, faults: Sequence[FaultSpec] = (),
                 seed: int = 1, realtime: bool = False) -> None:
        super().__init__()
        self.cabinet = embedded_channel(cabinet)
        self.plant = plant_kind(self.cabinet)
        self.seed = seed
        self._tracker_config = tracker
        placement = tracker.placement if tracker is not None else None
        self._placement = None if placement is None or placement.is_identity else placement
        #: tracker ← base of the placement (R, t), for the truth of every cycle
        self._to_tracker = self._placement.tracker_from_base() if self._placement else None
        self._listen, self._send_to = listen, send_to
        self._lockstep = not realtime
        self._source: UdpTrackerSource | None = None
        self._sender: UdpSender | None = None
        self._master: Master | None = None
        self._link = embedded_link(self.cabinet)
        self.sim = VirtualCabinet(self.cabinet, self._link[1], clock="sync",
                                  start_positions=start,
                                  tracker=VirtualTracker(tracker) if tracker else None,
                                  tracker_send=self._send_datagrams)
        self.injector: FaultInjector | None = None
        if faults:
            try:
                self.injector = FaultInjector(faults, self.sim, seed=seed)
            except ConfigError:
                self.sim.shutdown()
                for end in self._link:
                    end.shutdown()
                raise
            self.sim.tap = self.injector
            self.injector.listeners.append(self._injected)

    @classmethod
    def for_session(cls, session: PreparedSession, *, profile: str | None = None,
                    faults: Sequence[FaultSpec] = (), seed: int = 1, realtime: bool = False,
                    listen: tuple[str, int] = LOOPBACK) -> EmbeddedRig:
        """The rig of an embedded session: the plant ``profile`` (None: the cabinet file's),
        the arm at the path's start, the session's virtual tracker where the profile's
        ``[tracker]`` places it (``seed`` also seeds its noise), the plan's faults and then
        ``faults``. The figures are measured on the plant's true TCP pose: a plant without a
        robot is refused."""
        cabinet = with_plant(session.cabinet, profile)
        robot_profile(cabinet, session.robot.n_joints, "a session on the embedded cabinet",
                      "its true TCP pose is what the figures measure")
        faults = plan_faults(session.options.experiment) + tuple(faults)
        return cls(cabinet, start=list(session.start), tracker=cell_tracker(cabinet, seed),
                   listen=listen, faults=faults, seed=seed, realtime=realtime)

    @classmethod
    def for_registration(cls, prepared: PreparedRegistration, *, profile: str | None = None,
                         faults: Sequence[FaultSpec] = (), seed: int = 1,
                         realtime: bool = False,
                         listen: tuple[str, int] = LOOPBACK) -> EmbeddedRig:
        """The rig of ``hil tracker register`` on the embedded cabinet: the plant ``profile``
        (None: the cabinet file's) with its arm at rest at the robot's home (so that the first
        pose, too, is reached by a move and held still before it is measured), the virtual
        tracker where the profile's ``[tracker]`` places it (``seed`` seeds its noise), with
        ``faults`` (timed ones: ``beam_break@12.5s``)."""
        cabinet = with_plant(prepared.cabinet, profile)
        robot_profile(cabinet, prepared.robot.n_joints, "a registration on the embedded "
                      "cabinet", "the virtual tracker measures its arm")
        return cls(cabinet, start=list(prepared.robot.home), tracker=cell_tracker(cabinet, seed),
                   listen=listen, faults=faults, seed=seed, realtime=realtime)

    # -- lifecycle ------------------------------------------------------------------------------
    def _open(self) -> None:
        self.sim.start(threaded=False)
        master = self._master = embedded_master(self.cabinet, self.sim, self._link[0],
                                                lockstep=self._lockstep)
        config = self._tracker_config
        if config is not None and self._send_to is None:
            # the receiver takes this tracker's datagrams only: its sender id, from its socket;
            # stamped on the master's clock in user space: the rig runs on simulated (lock-step
            # SYNC) time, and the kernel's stamps are wall-clock time, which says nothing of it
            self._source = UdpTrackerSource(self._listen, max_per_read=MAX_DATAGRAMS_PER_CYCLE,
                                            sender_id=config.sender_id, timestamps="user",
                                            clock=master.clock.now_ns)
            self._sender = UdpSender(self._source.address, source=("127.0.0.1", 0))
            self._source.source = self._sender.local_address
        elif config is not None and self._send_to is not None:
            self._sender = UdpSender(self._send_to)

    def _close(self) -> None:
        if self._master is not None:
            self._master.shutdown()
        self.sim.shutdown()
        for end in self._link:  # the master has shut its own down, if it was made
            end.shutdown()
        for closable in (self._sender, self._source):
            if closable is not None:
                closable.close()

    # -- what the session uses ----------------------------------------------------------------
    @property
    def master(self) -> Master:
        assert self._master is not None, "enter the rig first"
        return self._master

    @property
    def tracker(self) -> TrackerSource:
        if self._source is None:
            raise ConfigError("this embedded rig streams no tracker to itself (tracker=None or "
                              "send_to set)")
        return self._source

    @property
    def resampler_config(self) -> ResamplerConfig:
        config = self._tracker_config or TrackerConfig()
        # a tracker synchronised with the controller: its timestamps are controller time
        return ResamplerConfig(nominal_latency_s=config.latency_s - config.jitter_s,
                               clock="synchronized")

    def truth(self) -> TcpPose | None:
        """The plant's true TCP pose in the virtual tracker's frame (base frame without one)."""
        robot = self.sim.robot
        if robot is None:
            return None
        pose = robot.tcp_truth()
        if self._to_tracker is None:
            return TcpPose(pose.position, pose.rotation)
        r, t = self._to_tracker
        return TcpPose(r @ pose.position + t, r @ pose.rotation)

    def attachments(self) -> Mapping[str, tuple[str, bytes]]:
        if self.plant in PLANTS:
            return {}
        return {"plant_profile.toml": ("application/toml",
                                       profile_path(self.plant).read_bytes())}

    def describe(self) -> Mapping[str, str]:
        return {"plant": self.plant, "seed": str(self.seed), "embedded": "True"}

    def on_cycle(self, trial: int, lam: float) -> None:
        if self.injector is not None:
            self.injector.progress(trial, lam)

    @property
    def injected(self) -> list[Injection]:
        """Every fault injected so far, and the ends of those with a duration."""
        return self.injector.injected if self.injector is not None else []

    @property
    def datagrams_sent(self) -> int:
        """Datagrams the virtual tracker sent so far."""
        tracker = self.sim.tracker
        return tracker.counters.datagrams if tracker is not None else 0

    def _send_datagrams(self, payloads: list[bytes]) -> None:
        if self._sender is not None:
            self._sender.send_all(payloads)

    def _injected(self, injection: Injection) -> None:
        word = "ended" if injection.ended else "inject"
        self.note(RigNote(injection.time_s, "ended" if injection.ended else injection.kind,
                          injection.text, "/sim/faults", word))


def embedded_registration(cabinet: CabinetConfig, *, profile: str | None = None,
                          max_age_s: float = REGISTRATION_MAX_AGE_S,
                          say: Callable[[str], None] = print) -> Path:
    """The registration file of the embedded cell of ``cabinet`` with plant ``profile`` (None:
    the cabinet file's): from the cache (``hil.registration_cache``), or measured there with
    ``hil tracker register`` (the compact pose set, tracker seed 1) and kept. The cell is its
    files: the cabinet's axes, the plant profile and the robot description."""
    cabinet = with_plant(cabinet, profile)
    kind = plant_kind(cabinet)
    profile_file = profile_path(kind)
    key = cell_key([
        f"registration {REGISTRATION_VERSION} {REGISTRATION_POSES} {REGISTRATION_SEED}".encode(),
        repr((cabinet.robot, cabinet.bus.cycle_time, cabinet.axes)).encode(),
        profile_file.read_bytes() if profile_file.is_file() else kind.encode(),
        default_path().read_bytes()])

    def measure(out: Path) -> None:
        say(f"registration of the embedded cell (plant {kind!r}): not cached, measuring it "
            f"with the {REGISTRATION_POSES} pose set")
        prepared = prepare_registration(cabinet, RegisterOptions(poses=REGISTRATION_POSES,
                                                                 out=out), say=lambda _: None)
        result = run_registration(prepared, EmbeddedRig.for_registration(
            prepared, seed=REGISTRATION_SEED))
        reg = result.record.registration
        say(f"registration measured: residual RMS {reg.rms * 1e6:.1f} µm, max "
            f"{reg.max * 1e6:.1f} µm, compliance scale {reg.compliance:.3f} "
            f"({result.sim_s:.0f} s simulated in {result.wall_s:.0f} s)")

    return cached_registration(key, measure, max_age_s=max_age_s, say=say)


def registration_against_truth(cabinet: CabinetConfig, path: Path, *,
                               profile: str | None = None) -> str:
    """How far the registration in ``path`` is from the truth of the embedded cell (the virtual
    tracker's placement), in words: what only a simulation can say."""
    from scipy.spatial.transform import Rotation

    reg = read_registration(path).registration
    placement = tracker_placement(with_plant(cabinet, profile))
    r, t = placement.tracker_from_base()
    rotation = float(np.linalg.norm(Rotation.from_matrix(r.T @ reg.rotation).as_rotvec()))
    offset = float(np.linalg.norm(reg.offset - np.array(placement.reflector_offset_m)))
    return (f"registration {path}: against the embedded cell's truth off by "
            f"{rotation * 1e6:.1f} µrad, {np.linalg.norm(reg.translation - t) * 1e6:.1f} µm "
            f"(tracker ← base) and {offset * 1e6:.1f} µm (the reflector's offset: in the "
            "figures, which are on the true TCP)")


def run_embedded(cabinet: CabinetConfig, options: SessionOptions | None = None, *,
                 profile: str | None = None, faults: Sequence[FaultSpec] = (), seed: int = 1,
                 realtime: bool = False,
                 say: Callable[[str], None] = print) -> SessionResult:
    """A whole session on the embedded rig of ``cabinet`` (tests, tools, the soak), with the
    cell's registration (:func:`embedded_registration`) unless ``options`` names one."""
    options = options or SessionOptions(load_experiment("experiment1"))
    session = prepare_session(cabinet, options, say=say, registration=lambda: (
        embedded_registration(cabinet, profile=profile,
                              max_age_s=options.registration_max_age_s, say=say)))
    rig = EmbeddedRig.for_session(session, profile=profile, faults=faults, seed=seed,
                                  realtime=realtime)
    return run_session(session, rig)
