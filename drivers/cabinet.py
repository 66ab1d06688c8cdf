"""Cabinet description: one TOML file for a virtual or a real drive cabinet.

The file describes the bus and every axis; it is read once (``load_cabinet``), validated, and
checked against the bus budget. Units in the file are SI on the link side (rad, rad/s, s, N·m);
the wire units of each drive (encoder counts, counts/s, per mille of rated torque) follow from
``counts_per_rev``, ``gear_ratio``, ``direction``, ``zero_offset`` and ``rated_torque``.

Example (see ``hil/cabinets/sim.toml`` for a full one)::

    [bus]
    interface = "virtual"      # any python-can interface: socketcan, virtual, udp_multicast, ...
    channel = "hil"
    bitrate = 1_000_000        # bit/s, arbitration phase
    fd = true
    data_bitrate = 5_000_000   # bit/s, CAN FD data phase
    cycle_time = 0.001         # s, SYNC period
    rpdo_layout = "shared"     # "shared": RPDO n of all axes on one frame; "per-axis"

    [defaults]                 # applied to every [[axis]] that does not set the key
    mode = "csp"               # csp | csv | cst

    [[axis]]
    name = "J1"
    node_id = 1
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, cast

from drivers.canopen import cob
from drivers.canopen.busload import BusBudget, BusSpec, FrameSpec, check_budget, compute_budget
from drivers.canopen.cia402 import Mode
from drivers.canopen.objects import ObjectKey, name_of, parse_object
from drivers.errors import ConfigError
from drivers.tomlfile import only_keys, read_toml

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


_RPDO_BY_MODE: dict[Mode, tuple[str, ...]] = {
    Mode.CSP: ("controlword", "target_position"),
    Mode.CSV: ("controlword", "target_velocity"),
    Mode.CST: ("controlword", "target_torque"),
}
_TPDO_FD = (("statusword", "position_actual", "velocity_actual", "torque_actual"),)
_TPDO_CLASSIC = (("statusword", "position_actual"), ("velocity_actual", "torque_actual"))


@dataclass(frozen=True)
class BusConfig:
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
class AxisConfig:
    """One drive and its axis. Angles on the link side (rad); torques motor side (N·m)."""

    name: str
    node_id: int
    eds: str = BUILTIN_EDS
    counts_per_rev: int = 1 << 20
    gear_ratio: float = 100.0
    rated_torque: float = 1.0  # N·m, motor side (0x6076 in mN·m)
    max_torque: float = 3.0  # multiple of rated torque (0x6072 in per mille)
    direction: int = 1
    zero_offset: int = 0  # counts at link angle 0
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
    tpdos: tuple[tuple[ObjectKey, ...], ...] = ()

    @property
    def counts_per_rad(self) -> float:
        """Motor encoder counts per radian of the link (sign of ``direction`` included)."""
        return self.direction * self.counts_per_rev * self.gear_ratio / (2.0 * math.pi)

    def to_counts(self, angle: float) -> int:
        """Link angle (rad) -> position in counts (0x607A/0x6064)."""
        return round(angle * self.counts_per_rad) + self.zero_offset

    def from_counts(self, counts: int) -> float:
        """Position in counts -> link angle (rad)."""
        return (counts - self.zero_offset) / self.counts_per_rad

    def torque_to_permille(self, torque: float) -> int:
        """Link torque (N·m) -> motor torque in per mille of rated torque (0x6071/0x6077)."""
        return round(1000.0 * torque / (self.gear_ratio * self.rated_torque)) * self.direction

    def permille_to_torque(self, permille: int) -> float:
        """Per mille of rated motor torque -> link torque (N·m)."""
        return permille * self.direction * self.gear_ratio * self.rated_torque / 1000.0


@dataclass(frozen=True)
class CabinetConfig:
    source: Path | None
    bus: BusConfig
    axes: tuple[AxisConfig, ...]
    timeouts: TimeoutConfig = TimeoutConfig()
    master: MasterConfig = MasterConfig()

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

    def budget(self) -> BusBudget:
        """The bus budget per cycle of this cabinet's cyclic frames."""
        from drivers.canopen.layout import cyclic_frames  # the layout needs the EDS types

        spec = BusSpec(self.bus.bitrate, self.bus.data_bitrate, self.bus.fd,
                       self.bus.cycle_time, self.bus.load_limit)
        frames = [FrameSpec("SYNC", cob.SYNC, 0, False)]
        frames += cyclic_frames(self)
        hb_share = self.bus.cycle_time / self.timeouts.heartbeat_producer
        frames += [FrameSpec(f"heartbeat {a.name}", cob.heartbeat(a.node_id), 1, False, hb_share)
                   for a in self.axes]
        frames.append(FrameSpec("heartbeat master", cob.heartbeat(self.master.node_id), 1, False,
                                self.bus.cycle_time / self.master.heartbeat_period))
        return compute_budget(spec, frames)


# -- loading --------------------------------------------------------------------------------

_AXIS_KEYS = {f for f in AxisConfig.__dataclass_fields__}


def load_cabinet(path: str | Path, *, check_bus_load: bool = True) -> CabinetConfig:
    """Read and validate a cabinet file; ConfigError names the file and the key.

    ``check_bus_load``: also the checks that need the drives' EDS files: the PDO layout against
    the bus budget, and every commissioning value against its object's data type and limits
    (``hil scan`` and ``hil bus-load`` skip them)."""
    path = Path(path)
    cabinet = parse_cabinet(read_toml(path, "cabinet file"), source=path)
    if check_bus_load:
        from drivers.canopen.commissioning import commissioning_plan  # needs the EDS
        from drivers.canopen.layout import axis_layouts

        try:
            check_budget(cabinet.budget())
            commissioning_plan(cabinet, axis_layouts(cabinet))
        except ConfigError as exc:
            if str(path) in str(exc):
                raise
            raise ConfigError(f"{path}: {exc}") from None  # the file the user gave
    return cabinet


def parse_cabinet(raw: Mapping[str, Any], *, source: Path | None = None) -> CabinetConfig:
    where = str(source) if source else "cabinet"
    only_keys(raw, {"bus", "defaults", "axis", "timeouts", "master"}, where)
    bus = _parse_bus(_table(raw, "bus", where), f"{where}: [bus]")
    timeouts = _parse_simple(TimeoutConfig, raw.get("timeouts", {}), f"{where}: [timeouts]")
    master = _parse_simple(MasterConfig, raw.get("master", {}), f"{where}: [master]")
    defaults = raw.get("defaults", {})
    only_keys(defaults, _AXIS_KEYS - {"name", "node_id"}, f"{where}: [defaults]")
    axes_raw = raw.get("axis")
    if not isinstance(axes_raw, list) or not axes_raw:
        raise ConfigError(f"{where}: needs at least one [[axis]] table")
    axes = tuple(_parse_axis({**defaults, **a}, bus, f"{where}: axis {i + 1}")
                 for i, a in enumerate(axes_raw))
    _check_unique(axes, master, where)
    cabinet = CabinetConfig(source, bus, axes, timeouts, master)
    for axis in axes:
        eds = cabinet.eds_path(axis)
        if not eds.is_file():
            raise ConfigError(f"{where}: axis {axis.name}: eds file {eds} not found")
    return cabinet


def _table(raw: Mapping[str, Any], key: str, where: str) -> Mapping[str, Any]:
    value = raw.get(key)
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: missing table [{key}]")
    return value



def _number(raw: Mapping[str, Any], key: str, where: str, default: Any, *, low: float | None = None,
            high: float | None = None, integer: bool = False, exclusive_low: bool = False) -> Any:
    value = raw.get(key, default)
    kinds: tuple[type, ...] = (int,) if integer else (int, float)
    if isinstance(value, bool) or not isinstance(value, kinds):
        raise ConfigError(f"{where}: {key} must be {'an integer' if integer else 'a number'}, "
                          f"got {value!r}")
    number = float(cast(float, value))
    if not math.isfinite(number):  # TOML has inf and nan; no key of a cabinet takes them
        raise ConfigError(f"{where}: {key} must be finite, got {value!r}")
    if low is not None and (number <= low if exclusive_low else number < low):
        relation = ">" if exclusive_low else ">="
        raise ConfigError(f"{where}: {key} = {value} must be {relation} {low}")
    if high is not None and number > high:
        raise ConfigError(f"{where}: {key} = {value} must be <= {high}")
    return value


#: python-can keyword arguments that [bus] options may not set: the bus's own keys, and the
#: ones that would read a python-can configuration file instead of this one.
_BUS_OWN_OPTIONS = frozenset({"interface", "bustype", "channel", "fd", "bitrate",
                              "data_bitrate", "context", "config_context", "ignore_config"})


def _parse_bus(raw: Mapping[str, Any], where: str) -> BusConfig:
    only_keys(raw, set(BusConfig.__dataclass_fields__), where)
    for key in ("interface", "channel"):
        if not isinstance(raw.get(key), str) or not raw[key]:
            raise ConfigError(f"{where}: {key} must be a non-empty string")
    fd = raw.get("fd", False)
    if not isinstance(fd, bool):
        raise ConfigError(f"{where}: fd must be true or false")
    bitrate = _number(raw, "bitrate", where, 1_000_000, low=0, integer=True, exclusive_low=True)
    data_bitrate = raw.get("data_bitrate")
    if fd:
        data_bitrate = _number(raw, "data_bitrate", where, bitrate, low=bitrate, integer=True)
    elif data_bitrate is not None:
        raise ConfigError(f"{where}: data_bitrate is set but fd = false")
    layout = raw.get("rpdo_layout", "per-axis")
    if layout not in ("per-axis", "shared"):
        raise ConfigError(f"{where}: rpdo_layout = {layout!r}; allowed: 'per-axis', 'shared'")
    if layout == "shared" and not fd:
        raise ConfigError(f"{where}: rpdo_layout = 'shared' needs fd = true (a shared frame of "
                          "all axes does not fit 8 bytes)")
    filter_ = raw.get("filter", False)
    if not isinstance(filter_, bool):
        raise ConfigError(f"{where}: filter must be true or false")
    options = raw.get("options", {})
    if not isinstance(options, Mapping):
        raise ConfigError(f"{where}: options must be a table of python-can keyword arguments")
    taken = sorted(set(options) & _BUS_OWN_OPTIONS)
    if taken:  # an option would silently replace what [bus] (or --interface/--channel) says
        raise ConfigError(f"{where}: options.{taken[0]} is not allowed: set it in [bus] itself "
                          f"(options may not set {', '.join(sorted(_BUS_OWN_OPTIONS))})")
    return BusConfig(
        interface=raw["interface"], channel=raw["channel"], bitrate=bitrate, fd=fd,
        data_bitrate=data_bitrate,
        cycle_time=_number(raw, "cycle_time", where, 0.001, low=0, exclusive_low=True, high=1.0),
        load_limit=_number(raw, "load_limit", where, 0.60, low=0, exclusive_low=True, high=1.0),
        rpdo_layout=layout, filter=filter_, options=dict(options))


def _parse_simple(cls: Any, raw: Any, where: str) -> Any:
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{where}: must be a table")
    only_keys(raw, set(cls.__dataclass_fields__), where)
    defaults = cls()
    values = {}
    for key in cls.__dataclass_fields__:
        default = getattr(defaults, key)
        integer = isinstance(default, int)
        high = 127 if key == "node_id" else None
        values[key] = _number(raw, key, where, default, low=0, exclusive_low=True,
                              integer=integer, high=high)
    return cls(**values)


def _parse_axis(raw: Mapping[str, Any], bus: BusConfig, where: str) -> AxisConfig:
    only_keys(raw, _AXIS_KEYS, where)
    name = raw.get("name")
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{where}: name must be a non-empty string")
    where = f"{where} ({name})"
    node_id = _number(raw, "node_id", where, None, low=1, high=127, integer=True) \
        if "node_id" in raw else None
    if node_id is None:
        raise ConfigError(f"{where}: node_id is required (1..127)")
    mode_text = raw.get("mode", "csp")
    mode = next((m for m in CYCLIC_MODES if m.name == str(mode_text).upper()), None)
    if mode is None:
        raise ConfigError(f"{where}: mode = {mode_text!r}; allowed: csp, csv, cst")
    direction = raw.get("direction", 1)
    if direction not in (1, -1) or isinstance(direction, bool):
        raise ConfigError(f"{where}: direction = {direction!r}; allowed: 1, -1")
    limits = raw.get("position_limits", [-math.pi, math.pi])
    if (not isinstance(limits, list) or len(limits) != 2
            or not all(isinstance(v, int | float) and not isinstance(v, bool)
                       and math.isfinite(v) for v in limits)
            or float(limits[0]) >= float(limits[1])):
        raise ConfigError(f"{where}: position_limits must be [min, max] in rad, finite, with "
                          f"min < max, got {limits!r}")
    gear = _number(raw, "gear_ratio", where, 100.0)
    if gear == 0:
        raise ConfigError(f"{where}: gear_ratio must not be 0")
    qso = _number(raw, "quick_stop_option", where, 2, low=0, high=8, integer=True)
    plant = raw.get("plant", "ideal")
    if not isinstance(plant, str):
        raise ConfigError(f"{where}: plant must be a string")
    eds = raw.get("eds", BUILTIN_EDS)
    if not isinstance(eds, str) or not eds:
        raise ConfigError(f"{where}: eds must be a path or 'builtin:NAME'")
    if eds.startswith("builtin:") and eds.removeprefix("builtin:") not in builtin_eds():
        raise ConfigError(f"{where}: eds = {eds!r}; allowed: a path to an EDS file, or "
                          f"{', '.join(f'builtin:{n}' for n in builtin_eds())}")
    gains = raw.get("servo_gains")
    if gains is not None and (not isinstance(gains, list) or len(gains) != 3 or not all(
            isinstance(g, int | float) and not isinstance(g, bool) and 0 <= g < math.inf
            for g in gains)):
        raise ConfigError(f"{where}: servo_gains must be [K_p (1/s), K_pv (N·m·s/rad), "
                          f"K_iv (N·m/rad)], each finite and >= 0, got {gains!r}")
    rpdos = _parse_pdos(raw.get("rpdos"), _RPDO_BY_MODE[mode], bus, f"{where}: rpdos", rx=True)
    tpdos = _parse_pdos(raw.get("tpdos"), None, bus, f"{where}: tpdos", rx=False)
    return AxisConfig(
        name=name, node_id=node_id, eds=eds,
        counts_per_rev=_number(raw, "counts_per_rev", where, 1 << 20, low=1, integer=True),
        gear_ratio=float(gear),
        rated_torque=_number(raw, "rated_torque", where, 1.0, low=0, exclusive_low=True),
        max_torque=_number(raw, "max_torque", where, 3.0, low=0, exclusive_low=True, high=65.535),
        direction=direction,
        zero_offset=_number(raw, "zero_offset", where, 0, integer=True),
        position_limits=(float(limits[0]), float(limits[1])),
        velocity_limit=_number(raw, "velocity_limit", where, 10.0, low=0, exclusive_low=True),
        mode=mode,
        following_error_window=_number(raw, "following_error_window", where, 0.05, low=0,
                                       exclusive_low=True),
        following_error_timeout=_number(raw, "following_error_timeout", where, 0.01, low=0,
                                        high=65.535),
        quick_stop_option=qso,
        quick_stop_deceleration=_number(raw, "quick_stop_deceleration", where, 50.0, low=0,
                                        exclusive_low=True),
        inertia=_number(raw, "inertia", where, 0.05, low=0, exclusive_low=True),
        plant=plant, rpdos=rpdos, tpdos=tpdos,
        servo_gains=None if gains is None else (float(gains[0]), float(gains[1]),
                                                float(gains[2])))


def _parse_pdos(raw: Any, default_rx: tuple[str, ...] | None, bus: BusConfig, where: str, *,
                rx: bool) -> tuple[tuple[ObjectKey, ...], ...]:
    if raw is None:
        if rx:
            assert default_rx is not None
            raw = [list(default_rx)]
        else:
            raw = [list(p) for p in (_TPDO_FD if bus.fd else _TPDO_CLASSIC)]
    if not isinstance(raw, list) or not 1 <= len(raw) <= 4 or not all(
            isinstance(p, list) and p and all(isinstance(o, str) for o in p) for p in raw):
        raise ConfigError(f"{where}: must be a list of 1..4 PDOs, each a non-empty list of object "
                          "names or '0xIIII:SS'")
    pdos = tuple(tuple(parse_object(o, f"{where}[{i}]") for o in p) for i, p in enumerate(raw))
    seen: set[ObjectKey] = set()
    for p in pdos:
        for key in p:
            if key in seen:
                raise ConfigError(f"{where}: {name_of(key)} is mapped twice")
            seen.add(key)
    return pdos


def _check_unique(axes: tuple[AxisConfig, ...], master: MasterConfig, where: str) -> None:
    seen: dict[int, str] = {}
    names: set[str] = set()
    for a in axes:
        if a.node_id in seen:
            raise ConfigError(f"{where}: axes {seen[a.node_id]} and {a.name} share node_id "
                              f"{a.node_id}")
        if a.name in names:
            raise ConfigError(f"{where}: two axes are named {a.name!r}")
        seen[a.node_id] = a.name
        names.add(a.name)
    if master.node_id in seen:
        raise ConfigError(f"{where}: [master] node_id {master.node_id} is also the node id of "
                          f"axis {seen[master.node_id]}")
