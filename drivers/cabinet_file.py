"""The cabinet file: one TOML file for a virtual or a real drive cabinet, read and validated.

``load_cabinet`` reads the file (``parse_cabinet``: every key, range, node id and PDO list,
ConfigError naming the file and the key) and then runs the checks that need the drives' EDS
files (:mod:`drivers.cabinet_checks`: the bus budget and every commissioning value), so that a
bad file is refused before anything is sent. An example: docs/cabinet-file-one-toml.md (a full
file: ``hil/cabinets/sim.toml``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, cast

from drivers.cabinet import (
    BUILTIN_EDS,
    CYCLIC_MODES,
    AxisConfig,
    BusConfig,
    CabinetConfig,
    Identity,
    MasterConfig,
    TimeoutConfig,
    builtin_eds,
)
from drivers.cabinet_checks import check_cabinet
from drivers.canopen.cia402 import Mode
from drivers.canopen.objects import ObjectKey, name_of, parse_object
from drivers.errors import ConfigError
from drivers.tomlfile import only_keys, read_toml

_RPDO_BY_MODE: dict[Mode, tuple[str, ...]] = {
    Mode.CSP: ("controlword", "target_position"),
    Mode.CSV: ("controlword", "target_velocity"),
    Mode.CST: ("controlword", "target_torque"),
}



_AXIS_KEYS = {f for f in AxisConfig.__dataclass_fields__}


def load_cabinet(path: str | Path, *, check_bus_load: bool = True) -> CabinetConfig:
    """Read and validate a cabinet file; ConfigError names the file and the key.

    ``check_bus_load``: also the checks that need the drives' EDS files: the PDO layout against
    the bus budget, and every commissioning value against its object's data type and limits
    (``hil scan`` and ``hil bus-load`` skip them)."""
    path = Path(path)
    cabinet = parse_cabinet(read_toml(path, "cabinet file"), source=path)
    if check_bus_load:
        try:
            check_cabinet(cabinet)
        except ConfigError as exc:
            if str(path) in str(exc):
                raise
            raise ConfigError(f"{path}: {exc}") from None  # the file the user gave
    return cabinet


def parse_cabinet(raw: Mapping[str, Any], *, source: Path | None = None) -> CabinetConfig:
    where = str(source) if source else "cabinet"
    only_keys(raw, {"robot", "bus", "defaults", "axis", "timeouts", "master"}, where)
    robot = raw.get("robot")
    if robot is not None and (not isinstance(robot, str) or not robot):
        raise ConfigError(f"{where}: robot must be the name of a robot description, e.g. "
                          f"'comau-racer-7-14', got {robot!r}")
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
    cabinet = CabinetConfig(source, bus, axes, timeouts, master, robot)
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


def _optional(raw: Mapping[str, Any], key: str, where: str, **limits: Any) -> Any:
    """A number the file may leave out (None), checked as :func:`_number` checks it."""
    return None if key not in raw else _number(raw, key, where, None, **limits)


def _identity(raw: Any, where: str) -> Identity | None:
    """``identity = { vendor_id = 0x..., product_code = 0x... }``: what 0x1018 must say."""
    if raw is None:
        return None
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{where}: identity must be a table, e.g. "
                          "{ vendor_id = 0x0000026C, product_code = 0x11 }")
    only_keys(raw, {"vendor_id", "product_code"}, f"{where}: identity")
    values = {k: _number(raw, k, f"{where}: identity", None, low=0, high=0xFFFFFFFF,
                         integer=True) for k in raw}
    return Identity(**values)


#: python-can keyword arguments that [bus] options may not set: the bus's own keys, and the
#: ones that would read a python-can configuration file instead of this one.
_BUS_OWN_OPTIONS = frozenset({"interface", "bustype", "channel", "fd", "bitrate",
                              "data_bitrate", "context", "config_context", "ignore_config"})
#: [bus] bit timing: a sample point (%) or the prescaler and segments (time quanta) per phase.
_SEGMENTS = ("brp", "tseg1", "tseg2", "sjw")
_DATA_SEGMENTS = ("data_brp", "data_tseg1", "data_tseg2", "data_sjw")
_TIMING_KEYS = ("f_clock", "sample_point", "data_sample_point", *_SEGMENTS, *_DATA_SEGMENTS)
#: python-can keyword arguments that carry a bit timing past the [bus] timing keys (and past the
#: check of what the interface can do): pcan's FD keys, slcan's BTR register, ``timing`` itself.
_TIMING_OPTIONS = frozenset({*_TIMING_KEYS, "timing", "f_clock_mhz", "nom_brp", "nom_tseg1",
                             "nom_tseg2", "nom_sjw", "btr"})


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
    timed = sorted(set(options) & _TIMING_OPTIONS)
    if timed:
        raise ConfigError(f"{where}: options.{timed[0]} is not allowed: the bit timing is set by "
                          f"[bus] itself ({', '.join(_TIMING_KEYS)}; docs/bus-bit-timing.md)")
    return BusConfig(
        interface=raw["interface"], channel=raw["channel"], bitrate=bitrate, fd=fd,
        data_bitrate=data_bitrate,
        cycle_time=_number(raw, "cycle_time", where, 0.001, low=0, exclusive_low=True, high=1.0),
        load_limit=_number(raw, "load_limit", where, 0.60, low=0, exclusive_low=True, high=1.0),
        rpdo_layout=layout, filter=filter_, options=dict(options),
        **_bus_timing(raw, fd, where))


def _bus_timing(raw: Mapping[str, Any], fd: bool, where: str) -> dict[str, Any]:
    """The [bus] bit timing keys, each checked and then as a set (None: not given): f_clock (Hz)
    with, per phase, its sample point (%) or all four of its prescaler and segments."""
    values: dict[str, Any] = {k: None for k in _TIMING_KEYS}
    for key in (k for k in _TIMING_KEYS if k in raw):
        if key == "f_clock":
            values[key] = _number(raw, key, where, None, low=1_000_000, high=1_000_000_000,
                                  integer=True)
        elif key.endswith("sample_point"):
            values[key] = _percent(raw, key, where)
        else:
            values[key] = _number(raw, key, where, None, low=1, integer=True)
    given = [k for k in _TIMING_KEYS if values[k] is not None]
    if not given:
        return values
    data = [k for k in given if k.startswith("data_")]
    if data and not fd:
        raise ConfigError(f"{where}: {data[0]} is set but fd = false")
    if values["f_clock"] is None:
        raise ConfigError(f"{where}: {given[0]} needs f_clock (Hz, the CAN controller's clock, "
                          "e.g. 80_000_000)")
    nominal = _timing_phase(values, "sample_point", _SEGMENTS, where)
    if fd and _timing_phase(values, "data_sample_point", _DATA_SEGMENTS, where) != nominal:
        wanted = "data_sample_point" if nominal == "sample point" else ", ".join(_DATA_SEGMENTS)
        raise ConfigError(f"{where}: the data phase needs {wanted}, as the arbitration phase is "
                          f"given by its {nominal} (python-can builds a CAN FD timing from both "
                          "sample points or from all eight segments)")
    return values


def _timing_phase(values: Mapping[str, Any], point: str, segments: tuple[str, ...],
                  where: str) -> str:
    """How one phase's timing is given: "sample point" or "segments"; ConfigError if neither,
    both, or only some of the segments."""
    set_segments = [k for k in segments if values[k] is not None]
    if values[point] is not None:
        if set_segments:
            raise ConfigError(f"{where}: {point} and {set_segments[0]} are both set: give the "
                              f"sample point or the segments {', '.join(segments)}, not both")
        return "sample point"
    missing = [k for k in segments if values[k] is None]
    if not missing:
        return "segments"
    if set_segments:
        raise ConfigError(f"{where}: {', '.join(set_segments)} without {', '.join(missing)}: "
                          "a phase's prescaler and segments go together")
    raise ConfigError(f"{where}: f_clock needs {point} (%, e.g. 87.5) or {', '.join(segments)} "
                      "(time quanta)")


def _percent(raw: Mapping[str, Any], key: str, where: str) -> float | None:
    """A sample point in % of the bit, 50 <= value < 100 (None: not given)."""
    if key not in raw:
        return None
    value = float(_number(raw, key, where, None))
    if not 50.0 <= value < 100.0:
        raise ConfigError(f"{where}: {key} = {raw[key]} must be in [50, 100) (% of the bit, "
                          "e.g. 87.5)")
    return value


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
    gear = _optional(raw, "gear_ratio", where, low=0, exclusive_low=True)
    write_units = raw.get("write_units", False)
    if not isinstance(write_units, bool):
        raise ConfigError(f"{where}: write_units must be true or false")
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
        counts_per_rev=_optional(raw, "counts_per_rev", where, low=1, integer=True),
        gear_ratio=None if gear is None else float(gear),
        rated_torque=_optional(raw, "rated_torque", where, low=0, exclusive_low=True),
        max_torque=_optional(raw, "max_torque", where, low=0, exclusive_low=True, high=65.535),
        write_units=write_units, identity=_identity(raw.get("identity"), where),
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
        if not rx:
            return ()  # the default TPDOs: what the drive's EDS has (drivers.canopen.layout)
        assert default_rx is not None
        raw = [list(default_rx)]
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
