"""The [bus] bit timing keys as python-can's ``can.BitTiming`` / ``can.BitTimingFd``.

python-can computes and validates the timing; this module only picks its constructor and checks
that the timing gives the file's ``bitrate`` / ``data_bitrate`` (docs/bus-bit-timing.md).
"""

from __future__ import annotations

import can

from drivers.cabinet import BusConfig
from drivers.errors import ConfigError

#: A bit timing as python-can's interfaces take it (``timing=``).
Timing = can.BitTiming | can.BitTimingFd

SEGMENTS = ("brp", "tseg1", "tseg2", "sjw")
DATA_SEGMENTS = ("data_brp", "data_tseg1", "data_tseg2", "data_sjw")


def timing_keys(bus: BusConfig) -> tuple[str, ...]:
    """The bit timing keys ``bus`` gives, in the order of the docs (empty: no timing)."""
    keys = ("f_clock", "sample_point", "data_sample_point", *SEGMENTS, *DATA_SEGMENTS)
    return tuple(k for k in keys if getattr(bus, k) is not None)


def bit_timing(bus: BusConfig, where: str = "[bus]") -> Timing | None:
    """python-can's timing for ``bus``: None without ``f_clock``; a ``can.BitTimingFd`` if
    ``bus.fd``. ConfigError names the keys when python-can refuses them, when some are missing,
    or when the timing's bit rate is not exactly ``bitrate`` (``data_bitrate``), bit/s."""
    keys = timing_keys(bus)
    if bus.f_clock is None:
        if keys:
            raise ConfigError(f"{where}: {keys[0]} needs f_clock (Hz)")
        return None
    try:
        timing = _build(bus, where)
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{where}: {', '.join(keys)}: python-can refuses this bit timing: "
                          f"{exc}") from None
    nominal = timing.nom_bitrate if isinstance(timing, can.BitTimingFd) else timing.bitrate
    _agree("bitrate", bus.bitrate, nominal, keys, bus.f_clock, where)
    if isinstance(timing, can.BitTimingFd):
        _agree("data_bitrate", _data_bitrate(bus), timing.data_bitrate, keys, bus.f_clock, where)
    return timing


def _build(bus: BusConfig, where: str) -> Timing:
    f_clock = bus.f_clock
    assert f_clock is not None
    if not bus.fd:
        if bus.sample_point is not None:
            return can.BitTiming.from_sample_point(f_clock, bus.bitrate, bus.sample_point)
        brp, tseg1, tseg2, sjw = _ints(bus, SEGMENTS, where)
        return can.BitTiming(f_clock, brp, tseg1, tseg2, sjw)
    if bus.sample_point is not None:
        if bus.data_sample_point is None:
            raise ConfigError(f"{where}: sample_point needs data_sample_point with fd = true")
        return can.BitTimingFd.from_sample_point(
            f_clock, bus.bitrate, bus.sample_point, _data_bitrate(bus), bus.data_sample_point)
    nom_brp, nom_tseg1, nom_tseg2, nom_sjw = _ints(bus, SEGMENTS, where)
    data_brp, data_tseg1, data_tseg2, data_sjw = _ints(bus, DATA_SEGMENTS, where)
    return can.BitTimingFd(f_clock, nom_brp, nom_tseg1, nom_tseg2, nom_sjw,
                           data_brp, data_tseg1, data_tseg2, data_sjw)


def _ints(bus: BusConfig, names: tuple[str, ...], where: str) -> tuple[int, ...]:
    values = tuple(getattr(bus, n) for n in names)
    missing = [n for n, v in zip(names, values, strict=True) if v is None]
    if missing:
        raise ConfigError(f"{where}: f_clock needs a sample point or {', '.join(names)} "
                          f"({', '.join(missing)} missing)")
    return values


def _data_bitrate(bus: BusConfig) -> int:
    return bus.data_bitrate if bus.data_bitrate is not None else bus.bitrate


def _agree(key: str, wanted: int, got: int, keys: tuple[str, ...], f_clock: int,
           where: str) -> None:
    if got != wanted:
        raise ConfigError(f"{where}: {', '.join(keys)} give {got} bit/s at f_clock = {f_clock} "
                          f"Hz, but {key} = {wanted}")
