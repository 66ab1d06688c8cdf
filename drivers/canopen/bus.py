"""Open a python-can bus from a cabinet's [bus] table.

The bit timing keys become a ``can.BitTiming`` / ``can.BitTimingFd`` passed the way the interface
takes it; before anything is opened the rates are checked against what the interface can do
and, on socketcan, against the link itself (docs/bus-bit-timing.md).
"""

from __future__ import annotations

import logging
from typing import Any

import can

from drivers.cabinet import BusConfig
from drivers.canopen.bit_timing import Timing, bit_timing
from drivers.canopen.interfaces import INTERFACES, check_interface
from drivers.canopen.socketcan_link import check_link, read_link
from drivers.errors import BusError

log = logging.getLogger(__name__)


def bus_kwargs(config: BusConfig, timing: Timing | None) -> dict[str, Any]:
    """python-can keyword arguments for ``config`` and its ``timing`` (:func:`bit_timing`):
    ``timing=`` where the interface takes one, else ``bitrate`` / ``data_bitrate`` (bit/s);
    none on socketcan (the link has its own) and on the virtual buses (no wire). Interface-specific
    extras from ``options``."""
    kwargs: dict[str, Any] = {
        "interface": config.interface, "channel": config.channel, "fd": config.fd,
    }
    spec = INTERFACES.get(config.interface)
    takes = spec.takes if spec is not None else "timing"  # not in the table: as python-can
    if takes == "timing" and timing is not None:
        kwargs["timing"] = timing
    elif takes in ("timing", "rates"):
        kwargs["bitrate"] = config.bitrate
        if config.fd and config.data_bitrate:
            kwargs[spec.data_bitrate_kwarg if spec else "data_bitrate"] = config.data_bitrate
    if config.interface == "virtual":
        kwargs.setdefault("receive_own_messages", False)
    kwargs.update(config.options)
    return kwargs


def open_bus(config: BusConfig, **overrides: Any) -> can.BusABC:
    """A python-can bus for ``config``. ConfigError, before anything is opened, if the timing
    keys, the interface or the socketcan link cannot give the file's rates; BusError names the
    interface and channel on failure.

    The cabinet file is the whole configuration: python-can's own config files (~/.canrc,
    can.ini) and ``CAN_*`` environment variables are not merged in."""
    timing = bit_timing(config)
    check_interface(config, timing)
    if config.interface == "socketcan":
        link = read_link(config.channel)
        for warning in check_link(link, config) if link is not None else ():
            log.warning("%s", warning)
    if timing is not None:
        log.info("CAN bus %s:%s: %s", config.interface, config.channel, timing)
    kwargs = {**bus_kwargs(config, timing), **overrides}
    try:
        return can.Bus(ignore_config=True, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as exc:
        raise BusError(
            f"cannot open CAN bus {config.interface}:{config.channel}: {exc}") from exc


def frame(can_id: int, data: bytes, fd: bool = False, *,
          kind: type[can.Message] = can.Message) -> can.Message:
    """A base-format data frame; FD frames use bit-rate switching. ``kind``: a subclass of
    ``can.Message`` to build (the virtual drive's is cheap to deep-copy)."""
    return kind(arbitration_id=can_id, data=data, is_extended_id=False, is_fd=fd,
                bitrate_switch=fd)
