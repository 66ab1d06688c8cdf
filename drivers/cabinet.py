"""A drive cabinet as plain data: its bus, its axes, its protocol timeouts, the master's heartbeat.

Read from a TOML file by :mod:`drivers.cabinet_file` (which validates it and composes the checks
of :mod:`drivers.cabinet_checks`). Units are SI on the link side (rad, rad/s, s, N·m); the wire
units of each drive (encoder counts, counts/s, per mille of rated torque) follow from
``counts_per_rev``, ``gear_ratio``, ``direction``, ``zero_offset`` and ``rated_torque``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from drivers.canopen import cob
from drivers.canopen.cia402 import Mode
from drivers.canopen.objects import ObjectKey

BUILTIN_EDS = "builtin:hil_virtual_drive"


def builtin_eds() -> tuple[str, ...]:
    """Names of the EDS files shipped with hil-bridge (``eds = "builtin:NAME"``)."""
    folder = resources.files("drivers.canopen") / "eds"
    return tuple(sorted(p.name.removesuffix(".eds") for p in folder.iterdir()
                        if p.name.endswith(".eds")))


def shared_rpdo_cob_id(number: int) -> int:
    """COB-ID of shared RPDO ``number`` (1..4): 0x200, 0x300, 0x400, 0x500, RPDOn "of node 0"."""
    return cob.rpdo(number, 0)


#: The cyclic synchronous modes a cabinet axis may run in (0x6060).
CYCLIC_MODES = (Mode.CSP, Mode.CSV, Mode.CST)


@dataclass(frozen=True)
class BusConfig:
    """The fieldbus: rates in bit/s, times in s. The bit timing keys (``f_clock`` … ``data_sjw``,
    all None unless the file gives them) say how a bit is cut into time quanta; ``open_bus``
    turns them into python-can's ``can.BitTiming`` / ``can.BitTimingFd``
    (docs/bus-bit-timing.md)."""

    interface: str
    channel: str
    bitrate: int = 1_000_000
    fd: bool = False
    data_bitrate: int | None = None
    cycle_time: float = 0.001
    load_limit: float = 0.60
    rpdo_layout: str = "per-axis"
    filter: bool = False  # master: accept only the cabinet's frames (kernel filters on socketcan)
    options: Mapping[str, Any] = field(default_factory=dict)  # extra python-can kwargs
    f_clock: int | None = None  # Hz, the CAN controller's clock
    sample_point: float | None = None  # %, arbitration phase (or classical CAN)
    data_sample_point: float | None = None  # %, CAN FD data phase
    brp: int | None = None  # bit rate prescaler: time quanta of 1 / f_clock each
    tseg1: int | None = None  # time quanta from the sync segment to the sample point
    tseg2: int | None = None  # time quanta from the sample point to the end of the bit
    sjw: int | None = None  # synchronisation jump width, time quanta
    data_brp: int | None = None  # the same four for the CAN FD data phase
    data_tseg1: int | None = None
    data_tseg2: int | None = None
    data_sjw: int | None = None

    @property
    def cycle_time_ns(self) -> int:
        return round(self.cycle_time * 1e9)


@dataclass(frozen=True)
class TimeoutConfig:
    """Protocol timeouts (s). Raise them for slow hosts (e.g. the vcan guest), not the defaults."""

    sdo: float = 0.5
    boot: float = 2.0
    tpdo: float = 0.05
    heartbeat_producer: float = 0.1
    heartbeat_consumer: float = 0.35
    transition_cycles: int = 500
    #: a session stops the robot when a drive's TPDOs are missing this many cycles in a row
    #: (fewer are bridged with the last values)
    missing_tpdo_cycles: int = 3


@dataclass(frozen=True)
class MasterConfig:
    """The master's own heartbeat, which the drives consume (0x1016) to detect a dead master."""

    node_id: int = 0x7F
    heartbeat_period: float = 0.1  # s
    drive_heartbeat_timeout: float = 0.5  # s, written to each drive's 0x1016


@dataclass(frozen=True)
class Identity:
    """What 0x1018 of an axis' drive must say (None: not checked)."""

    vendor_id: int | None = None
    product_code: int | None = None


@dataclass(frozen=True)
class AxisConfig:
    """One drive and its axis. Angles on the link side (rad); torques motor side (N·m).

    The drive's units come from its own factor group (``drivers/canopen/units.py``).
    ``counts_per_rev``, ``gear_ratio``, ``rated_torque`` and ``max_torque`` say what the file
    expects of it (None: whatever the drive reports): a drive that reports otherwise is refused.
    With ``write_units`` they are written into the drive instead (0x608F, 0x6091, 0x6076,
    0x6072), for a drive the master parameterises (the virtual drive)."""

    name: str
    node_id: int
    eds: str = BUILTIN_EDS
    counts_per_rev: int | None = None  # encoder increments per motor revolution (0x608F)
    gear_ratio: float | None = None  # motor revolutions per link revolution (0x6091)
    rated_torque: float | None = None  # N·m, motor side (0x6076 in mN·m)
    max_torque: float | None = None  # multiple of rated torque (0x6072 in per mille)
    write_units: bool = False
    identity: Identity | None = None
    direction: int = 1
    zero_offset: int = 0  # position units at link angle 0
    position_limits: tuple[float, float] = (-math.pi, math.pi)  # rad, link side
    velocity_limit: float = 10.0  # rad/s, link side
    mode: Mode = Mode.CSP
    following_error_window: float = 0.05  # rad, link side
    following_error_timeout: float = 0.01  # s
    quick_stop_option: int = 2
    quick_stop_deceleration: float = 50.0  # rad/s², link side
    inertia: float = 0.05  # kg·m², link side: the `ideal` plant's load in CST
    plant: str = "ideal"
    #: the drive's own loop gains (K_p 1/s, K_p,v N·m·s/rad, K_i,v N·m/rad, link side), written
    #: to the manufacturer object 0x2010 of the virtual drive; None: not written
    servo_gains: tuple[float, float, float] | None = None
    rpdos: tuple[tuple[ObjectKey, ...], ...] = ()
    #: () : the default TPDOs, statusword, position and (what the drive's EDS has of them)
    #: velocity and torque actual values (``drivers.canopen.layout.tpdo_contents``)
    tpdos: tuple[tuple[ObjectKey, ...], ...] = ()


@dataclass(frozen=True)
class CabinetConfig:
    """``robot``: the name of the robot description the cabinet's axes drive (None: not said;
    the nominal model's feedforward is sent only to a cabinet that names its robot)."""

    source: Path | None
    bus: BusConfig
    axes: tuple[AxisConfig, ...]
    timeouts: TimeoutConfig = TimeoutConfig()
    master: MasterConfig = MasterConfig()
    robot: str | None = None

    @property
    def node_ids(self) -> tuple[int, ...]:
        return tuple(a.node_id for a in self.axes)

    def eds_path(self, axis: AxisConfig) -> Path:
        """Resolve an axis' EDS: ``builtin:NAME`` or a path relative to the cabinet file."""
        if axis.eds.startswith("builtin:"):
            name = axis.eds.removeprefix("builtin:")
            return Path(str(resources.files("drivers.canopen") / "eds" / f"{name}.eds"))
        path = Path(axis.eds)
        if not path.is_absolute() and self.source is not None:
            path = self.source.parent / path
        return path
