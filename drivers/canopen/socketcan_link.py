"""A SocketCAN link as iproute2 reports it, and its check against the cabinet's [bus].

python-can does not set a socketcan link's bit timing (``ip link set … type can`` does), so
``open_bus`` reads the link (``ip -details -json link show``) and refuses one whose rates or
CAN FD mode are not the file's (docs/bus-bit-timing.md).
"""

from __future__ import annotations

import json
import logging
import math
import subprocess
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from drivers.cabinet import BusConfig
from drivers.canopen.busload import frame_bits_classic
from drivers.errors import BusError, ConfigError

log = logging.getLogger(__name__)

CANFD_MTU = 72  # bytes of a struct canfd_frame: a link with this mtu (or CAN XL's) carries FD
VIRTUAL_KINDS = ("vcan", "vxcan")

#: Runs a command, as ``subprocess.run`` (passed in so that tests need no ``ip``).
Runner = Callable[..., "subprocess.CompletedProcess[str]"]


@dataclass(frozen=True)
class Link:
    """One CAN network interface. Rates in bit/s, sample points in %, ``clock`` in Hz, ``mtu`` in
    bytes (16: classical CAN only, 72: CAN FD), ``txqlen`` in frames; None: not reported (a vcan
    reports no timing). ``segments``: (tseg1, tseg2, sjw) in time quanta."""

    name: str
    kind: str  # "can" (a CAN controller), "vcan", "vxcan", ...
    mtu: int
    txqlen: int
    fd_mode: bool  # the controller runs CAN FD ("FD" in its ctrlmode)
    up: bool = True  # "UP" in its flags
    bitrate: int | None = None
    data_bitrate: int | None = None
    sample_point: float | None = None
    data_sample_point: float | None = None
    clock: int | None = None
    segments: tuple[int, int, int] | None = None
    data_segments: tuple[int, int, int] | None = None

    @property
    def virtual(self) -> bool:
        return self.kind in VIRTUAL_KINDS

    @property
    def carries_fd(self) -> bool:
        return self.mtu >= CANFD_MTU


def parse_link(text: str) -> Link:
    """The link in the output of ``ip -details -json link show DEV``; ValueError if the text is
    not that."""
    entries = json.loads(text)
    if not isinstance(entries, list) or len(entries) != 1 or not isinstance(entries[0], dict):
        raise ValueError("expected a JSON list of one link")
    entry = entries[0]
    info = entry.get("linkinfo", {})
    data = info.get("info_data", {}) if isinstance(info, dict) else {}
    timing, data_timing = data.get("bittiming"), data.get("data_bittiming")
    return Link(
        name=str(entry["ifname"]), kind=str(info.get("info_kind", "")), mtu=int(entry["mtu"]),
        txqlen=int(entry.get("txqlen", 0)), fd_mode="FD" in data.get("ctrlmode", ()),
        up="UP" in entry.get("flags", ()),
        bitrate=_rate(timing, data.get("bittiming_bitrate")),
        data_bitrate=_rate(data_timing, data.get("data_bittiming_bitrate")),
        sample_point=_point(timing), data_sample_point=_point(data_timing),
        clock=int(data["clock"]) if "clock" in data else None,
        segments=_segments(timing), data_segments=_segments(data_timing))


def _rate(timing: Any, fixed: Any) -> int | None:
    if isinstance(timing, Mapping) and timing.get("bitrate"):
        return int(timing["bitrate"])
    return int(fixed) if fixed else None  # a controller with fixed rates reports only the rate


def _point(timing: Any) -> float | None:  # iproute2 prints it as a fraction, 3 decimals
    if not isinstance(timing, Mapping) or "sample_point" not in timing:
        return None
    return round(100.0 * float(timing["sample_point"]), 1)


def _segments(timing: Any) -> tuple[int, int, int] | None:
    if not isinstance(timing, Mapping) or "phase_seg2" not in timing:
        return None
    return (int(timing.get("prop_seg", 0)) + int(timing["phase_seg1"]),
            int(timing["phase_seg2"]), int(timing["sjw"]))


def read_link(name: str, run: Runner = subprocess.run) -> Link | None:
    """The link ``name`` as ``ip`` reports it; None (with a logged warning) where ``ip`` is
    missing or prints no JSON; BusError if the link does not exist."""
    command = ["ip", "-details", "-json", "link", "show", "dev", name]
    try:
        done = run(command, capture_output=True, text=True, timeout=5.0, check=False)
    except (OSError, subprocess.SubprocessError) as exc:
        log.warning("socketcan %s: cannot run %r (%s): the link's bit rate, CAN FD mode and "
                    "txqueuelen are not checked against the cabinet file", name, command[0], exc)
        return None
    if done.returncode != 0:
        raise BusError(f"cannot open CAN bus socketcan:{name}: ip link: {done.stderr.strip()}")
    try:
        return parse_link(done.stdout)
    except (ValueError, KeyError, TypeError) as exc:
        log.warning("socketcan %s: ip printed no link JSON (%s): the link is not checked against "
                    "the cabinet file", name, exc)
        return None


def most_frames_per_cycle(bus: BusConfig) -> int:
    """The most frames one cycle can carry within the load limit: all of the shortest frame (no
    data, no stuff bits, at the nominal rate) — an upper bound for any cabinet that passed its
    bus budget."""
    bits = frame_bits_classic(0, worst_case_stuffing=False)
    return math.floor(bus.load_limit * bus.cycle_time * bus.bitrate / bits)


def check_link(link: Link, bus: BusConfig, where: str = "[bus]") -> tuple[str, ...]:
    """ConfigError naming both values if the link is not the file's (CAN FD, bit rates, and the
    timing keys the file gives), BusError if it is down; the warnings (a tx queue too short for
    a cycle, a link that reports no timing)."""
    name = link.name
    if not link.up:
        raise BusError(f"cannot open CAN bus socketcan:{name}: the link is down "
                       f"(ip link set {name} up)")
    if bus.fd and not link.carries_fd:
        raise ConfigError(f"{where}: fd = true, but {name} has mtu {link.mtu}: it carries no "
                          f"CAN FD frames (mtu {CANFD_MTU} does)")
    if link.virtual:  # no wire, no rate, no queue: frames go straight to the other sockets
        return ()
    if link.kind != "can":  # e.g. an slcan of an old kernel: its rates are the adapter's own
        return (f"socketcan {name}: a link of kind {link.kind or 'unknown'!r} reports no bit "
                "timing: its rates are not checked against the cabinet file",)
    if bus.fd != link.fd_mode:
        raise ConfigError(f"{where}: fd = {str(bus.fd).lower()}, but {name} runs with fd "
                          f"{'on' if link.fd_mode else 'off'}")
    _same(where, "bitrate", bus.bitrate, link.bitrate, name, "bit/s")
    if bus.fd:
        _same(where, "data_bitrate", bus.data_bitrate, link.data_bitrate, name, "bit/s")
    if bus.f_clock is not None:
        _same_timing(link, bus, where)
    frames = most_frames_per_cycle(bus)
    if link.txqlen < frames:
        limit = 100 * bus.load_limit
        return (f"socketcan {name}: txqueuelen {link.txqlen} is below the {frames} frames a "
                f"{bus.cycle_time * 1e3:g} ms cycle can carry within its {limit:g} % load "
                f"limit: a burst beyond the queue fails to send (ENOBUFS); "
                f"ip link set {name} txqueuelen {frames}",)
    return ()


def _same_timing(link: Link, bus: BusConfig, where: str) -> None:
    """The file's f_clock and, per phase, its sample point (at iproute2's 0.1 %) or segments,
    where the link reports them."""
    if link.clock is not None:
        _same(where, "f_clock", bus.f_clock, link.clock, link.name, "Hz")
    phases = [(bus.sample_point, link.sample_point, "sample_point",
               (bus.tseg1, bus.tseg2, bus.sjw), link.segments, "tseg1, tseg2, sjw")]
    if bus.fd:
        phases.append((bus.data_sample_point, link.data_sample_point, "data_sample_point",
                       (bus.data_tseg1, bus.data_tseg2, bus.data_sjw), link.data_segments,
                       "data_tseg1, data_tseg2, data_sjw"))
    for point, link_point, point_key, segments, link_segments, segment_keys in phases:
        if point is not None and link_point is not None:  # a fixed-rate controller has none
            _same(where, point_key, round(point, 1), link_point, link.name, "%")
        elif point is None and link_segments is not None:
            _same(where, segment_keys, segments, link_segments, link.name, "time quanta")


def _same(where: str, key: str, ours: Any, theirs: Any, name: str, unit: str) -> None:
    if theirs is None:
        raise ConfigError(f"{where}: {key} = {ours} {unit}, but {name} reports none (is its "
                          f"bit timing set? ip link set {name} type can bitrate ...)")
    if ours != theirs:
        raise ConfigError(f"{where}: {key} = {ours} {unit}, but {name} has {theirs} {unit}")
