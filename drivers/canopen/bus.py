"""Open a python-can bus from a cabinet's [bus] table."""

from __future__ import annotations

from typing import Any

import can

from drivers.cabinet import BusConfig
from drivers.errors import BusError


def bus_kwargs(config: BusConfig) -> dict[str, Any]:
    """python-can keyword arguments for ``config`` (interface-specific extras from ``options``)."""
    kwargs: dict[str, Any] = {
        "interface": config.interface, "channel": config.channel, "fd": config.fd,
    }
    if config.interface not in ("virtual", "udp_multicast"):
        # virtual and udp_multicast have no bit timing; real adapters need it.
        kwargs["bitrate"] = config.bitrate
        if config.fd and config.data_bitrate:
            kwargs["data_bitrate"] = config.data_bitrate
    if config.interface == "virtual":
        kwargs.setdefault("receive_own_messages", False)
    kwargs.update(config.options)
    return kwargs


def open_bus(config: BusConfig, **overrides: Any) -> can.BusABC:
    """A python-can bus for ``config``; BusError names the interface and channel on failure.

    The cabinet file is the whole configuration: python-can's own config files (~/.canrc,
    can.ini) and ``CAN_*`` environment variables are not merged in."""
    kwargs = {**bus_kwargs(config), **overrides}
    try:
        return can.Bus(ignore_config=True, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise BusError(
            f"cannot open CAN bus {config.interface}:{config.channel}: {exc}") from exc


def frame(can_id: int, data: bytes, fd: bool = False, *,
          kind: type[can.Message] = can.Message) -> can.Message:
    """A base-format data frame; FD frames use bit-rate switching. ``kind``: a subclass of
    ``can.Message`` to build (the virtual drive's is cheap to deep-copy)."""
    return kind(arbitration_id=can_id, data=data, is_extended_id=False, is_fd=fd,
                bitrate_switch=fd)
