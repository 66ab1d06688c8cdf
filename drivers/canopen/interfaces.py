"""What the common python-can interfaces can do with a bus's rates, checked before one is opened.

The figures and their sources: docs/bus-bit-timing.md. An interface missing from the table is
passed through as python-can takes it, with a logged note.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Literal

import can

from drivers.cabinet import BusConfig
from drivers.canopen.bit_timing import Timing, timing_keys
from drivers.errors import ConfigError

log = logging.getLogger(__name__)

#: Highest nominal (arbitration phase) bit rate of ISO 11898-1 CAN, bit/s.
MAX_NOMINAL_BITRATE = 1_000_000

#: How an interface takes the rates: "none": no wire (virtual, udp_multicast); "link": set by
#: ``ip link`` and read back (socketcan); "timing": python-can's ``timing=``; "rates": only
#: ``bitrate`` / ``data_bitrate``.
Takes = Literal["none", "link", "timing", "rates"]


@dataclass(frozen=True)
class Interface:
    """One python-can interface (4.6.1). Rates in bit/s, clocks in Hz; an empty tuple or None:
    not restricted.

    ``clocks`` / ``fd_clocks``: the ``f_clock`` of a ``can.BitTiming`` / ``can.BitTimingFd``
    python-can passes on unchanged (for another clock it re-derives the timing, with a warning).
    ``bitrates`` / ``fd_bitrates`` / ``data_bitrates``: what it takes without timing keys
    (classical; FD arbitration phase; FD data phase). ``fd_needs_timing``: CAN FD rates reach
    the adapter only in a ``can.BitTimingFd``."""

    fd: bool
    takes: Takes
    clocks: tuple[int, ...] = ()
    fd_clocks: tuple[int, ...] = ()
    bitrates: tuple[int, ...] | None = None
    fd_bitrates: tuple[int, ...] | None = None
    data_bitrates: tuple[int, ...] | None = None
    fd_needs_timing: bool = False
    max_data_bitrate: int | None = None
    data_bitrate_kwarg: str = "data_bitrate"


_K = 1_000
_M = 1_000_000
_CLASSIC_ONLY = Interface(fd=False, takes="rates")

INTERFACES: Mapping[str, Interface] = MappingProxyType({
    "virtual": Interface(fd=True, takes="none"),
    "udp_multicast": Interface(fd=True, takes="none"),
    "socketcan": Interface(fd=True, takes="link"),
    "pcan": Interface(
        fd=True, takes="timing", clocks=(8 * _M,),
        fd_clocks=(20 * _M, 24 * _M, 30 * _M, 40 * _M, 60 * _M, 80 * _M),
        bitrates=(5 * _K, 10 * _K, 20 * _K, 33 * _K, 47 * _K, 50 * _K, 83 * _K, 95 * _K,
                  100 * _K, 125 * _K, 250 * _K, 500 * _K, 800 * _K, _M),
        fd_needs_timing=True, max_data_bitrate=12 * _M),
    "kvaser": Interface(
        fd=True, takes="timing", clocks=(16 * _M,), fd_clocks=(80 * _M,),
        bitrates=(10 * _K, 50 * _K, 62 * _K, 83 * _K, 100 * _K, 125 * _K, 250 * _K, 500 * _K,
                  _M),
        fd_bitrates=(500 * _K, _M), data_bitrates=(500 * _K, _M, 2 * _M, 4 * _M, 8 * _M),
        max_data_bitrate=8 * _M),
    "vector": Interface(fd=True, takes="timing", clocks=(16 * _M, 8 * _M), fd_clocks=(80 * _M,)),
    "ixxat": Interface(fd=True, takes="rates"),
    "nixnet": Interface(fd=True, takes="timing", clocks=(40 * _M,), fd_clocks=(40 * _M,),
                        data_bitrate_kwarg="fd_bitrate"),
    "slcan": Interface(
        fd=False, takes="timing", clocks=(8 * _M,),
        bitrates=(10 * _K, 20 * _K, 50 * _K, 83_300, 100 * _K, 125 * _K, 250 * _K, 500 * _K,
                  750 * _K, _M)),
    "canalystii": Interface(fd=False, takes="timing", clocks=(8 * _M,)),
    "cantact": Interface(fd=False, takes="timing", clocks=(24 * _M,)),
    "usb2can": Interface(fd=False, takes="timing", clocks=(32 * _M,)),
    **{name: _CLASSIC_ONLY for name in ("gs_usb", "seeedstudio", "robotell", "systec", "iscan",
                                         "nican", "neousys", "serial", "socketcand")},
})


def check_interface(bus: BusConfig, timing: Timing | None,
                    where: str = "[bus]") -> Interface | None:
    """The table's entry for ``bus.interface`` (None: not in the table, logged); ConfigError
    naming the key if the interface cannot do what ``bus`` and its ``timing`` ask."""
    spec = INTERFACES.get(bus.interface)
    if spec is None:
        log.info("interface %r is not in hil-bridge's table (docs/bus-bit-timing.md): its rates "
                 "go to python-can unchecked", bus.interface)
        return None
    if spec.takes == "none":
        return spec
    name = bus.interface
    if bus.fd and not spec.fd:
        raise ConfigError(f"{where}: fd = true, but python-can's {name} interface is classical "
                          "CAN only")
    if bus.bitrate > MAX_NOMINAL_BITRATE:
        raise ConfigError(f"{where}: bitrate = {bus.bitrate} bit/s is above the "
                          f"{MAX_NOMINAL_BITRATE} bit/s of the CAN arbitration phase")
    data = bus.data_bitrate if bus.fd else None
    if data is not None and spec.max_data_bitrate is not None and data > spec.max_data_bitrate:
        raise ConfigError(f"{where}: data_bitrate = {data} bit/s is above the "
                          f"{spec.max_data_bitrate} bit/s {name} can do")
    if spec.takes == "link":
        return spec  # the link's own rates are compared once it is read
    if timing is None:
        _check_presets(bus, spec, where)
    elif spec.takes == "rates":
        raise ConfigError(f"{where}: {', '.join(timing_keys(bus))}: python-can's {name} "
                          "interface takes no bit timing, only bitrate and data_bitrate")
    else:
        fd_timing = isinstance(timing, can.BitTimingFd)
        clocks = spec.fd_clocks if fd_timing else spec.clocks
        if clocks and timing.f_clock not in clocks:
            raise ConfigError(f"{where}: f_clock = {timing.f_clock} Hz: {name} takes a "
                              f"{'CAN FD' if fd_timing else 'classical'} bit timing at "
                              f"{', '.join(map(str, clocks))} Hz")
    return spec


def _check_presets(bus: BusConfig, spec: Interface, where: str) -> None:
    """Without timing keys the interface must know the rates itself."""
    name = bus.interface
    clocks = spec.fd_clocks if bus.fd else spec.clocks
    how = (f"give f_clock ({', '.join(map(str, clocks))} Hz) and sample points or segments"
           if clocks else "give f_clock and sample points or segments")
    if bus.fd and spec.fd_needs_timing:
        raise ConfigError(f"{where}: fd = true: {name} takes CAN FD rates only as a bit timing, "
                          f"not as bitrate / data_bitrate: {how}")
    for key, value, allowed in (
            ("bitrate", bus.bitrate, spec.fd_bitrates if bus.fd else spec.bitrates),
            ("data_bitrate", bus.data_bitrate if bus.fd else None, spec.data_bitrates)):
        if value is not None and allowed is not None and value not in allowed:
            raise ConfigError(f"{where}: {key} = {value} bit/s is not one of the rates {name} "
                              f"knows without a bit timing ({', '.join(map(str, allowed))}): "
                              f"{how}")
