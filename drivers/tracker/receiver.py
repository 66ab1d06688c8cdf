"""Tracker sources: validated, de-duplicated, ordered samples from a tracker stream.

:class:`TrackerSource` owns the policy (STYLE §2): host receive timestamps, the source and
sender filters, decoding via :func:`drivers.tracker.codec.unpack`, duplicate removal, the
reorder window and the rejection :class:`Counters`. A backend only implements
:meth:`TrackerSource._recv_datagram`. :class:`UdpTrackerSource` is the UDP backend, with the
kernel's receive timestamps where the platform gives them.

Nothing here raises for a bad datagram (STYLE §6): each one is counted and dropped.

Design notes: docs/receiver-reorder-window.md, docs/receiver-bounded-work.md,
docs/receiver-kernel-timestamps.md.
"""

from __future__ import annotations

import contextlib
import socket
import struct
import sys
import time
import warnings
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from types import TracebackType
from typing import Any, Literal, NamedTuple, Self

from drivers.errors import TrackerError
from drivers.tracker.codec import HEADER, MAGIC, MAX_DATAGRAM, Datagram, PacketError, Sample, unpack

Address = tuple[Any, ...]
"""A socket address as returned by ``recvfrom``; (host, port) for IPv4."""

_MOD = 1 << 32
_HALF = 1 << 31
_SENDER = slice(8, 12)  # the header's sender_id field (u32, little-endian)
_SO_MEMINFO = 55  # Linux: getsockopt(SOL_SOCKET, SO_MEMINFO) -> u32[SK_MEMINFO_VARS]
_MEMINFO = struct.Struct("<9I")  # ... of which index 8 is SK_MEMINFO_DROPS
#: SOL_SOCKET option and control message (SCM_TIMESTAMPNS == SO_TIMESTAMPNS): the kernel's
#: receive time; Python < 3.14 has no constant for it, Linux's value is 35
_SO_TIMESTAMPNS: int | None = getattr(socket, "SO_TIMESTAMPNS",
                                      35 if sys.platform == "linux" else None)
_TIMESPEC = struct.Struct("@ll")  # struct timespec: tv_sec, tv_nsec (CLOCK_REALTIME)

Timestamps = Literal["auto", "kernel", "user"]
"""Receive timestamps of :class:`UdpTrackerSource`: the kernel's where the platform gives them
(``auto``), the kernel's or refuse (``kernel``), the source's clock when a datagram is taken
(``user``)."""


@dataclass
class Counters:
    """Datagram counts since the source was opened (mutable state, not configuration).

    The codec reasons (``short`` … ``reserved``) count datagrams that failed to decode;
    ``lost`` counts sequence numbers never received; ``overflow`` counts datagrams the operating
    system dropped because the socket buffer was full (a flood; Linux only, else 0), whoever
    sent them; ``user_stamped`` counts datagrams that came without the kernel's receive
    timestamp although it was on (stamped in user space instead; not a drop); ``samples``
    counts delivered samples, every other field counts datagrams.
    """

    short: int = 0
    magic: int = 0
    version: int = 0
    length: int = 0
    crc: int = 0
    count: int = 0
    nonfinite: int = 0
    reserved: int = 0
    foreign_source: int = 0
    foreign_sender: int = 0
    duplicate: int = 0
    late: int = 0
    lost: int = 0
    oversize: int = 0
    resync: int = 0
    overflow: int = 0
    user_stamped: int = 0
    datagrams: int = 0
    samples: int = 0

    @property
    def rejected(self) -> int:
        """Datagrams received but dropped, for any reason (``lost`` and ``overflow``, never
        received, not included)."""
        return sum(v for k, v in self.drops().items() if k not in ("lost", "overflow"))

    def as_dict(self) -> dict[str, int]:
        """The counters by name."""
        return asdict(self)

    def drops(self) -> dict[str, int]:
        """The counters of datagrams not delivered, by reason (all but :data:`DELIVERIES`;
        ``lost`` and ``overflow`` included)."""
        return {k: v for k, v in asdict(self).items() if k not in DELIVERIES}


#: the counters that count what was delivered and how, not what was dropped
DELIVERIES = ("datagrams", "samples", "resync", "user_stamped")


class Raw(NamedTuple):
    """One datagram as a backend takes it.

    Attributes:
        data: its bytes (a backend reads at most ``max_datagram + 1``: one more tells oversize).
        address: its source address.
        realtime_ns: when it was received, on the realtime clock (``time.time_ns()``: the
            kernel's stamp), ns; ``None``: not stamped (the policy takes its clock instead).
    """

    data: bytes
    address: Address
    realtime_ns: int | None = None


@dataclass(frozen=True)
class Received:
    """A datagram as delivered: its decoded content and the host receive time.

    Attributes:
        recv_ns: host receive time on the source's ``clock`` (monotonic by default), ns: the
            backend's stamp where it gives one (the kernel's), else when the read took it.
        datagram: the decoded datagram.
    """

    recv_ns: int
    datagram: Datagram


@dataclass
class _Held:
    recv_ns: int
    datagram: Datagram
    held_since_ns: int = field(default=0)


class TrackerSource(ABC):
    """Base of tracker sources; subclasses implement only :meth:`_recv_datagram`.

    Args:
        source: accepted sender address ``(host, port)``; ``port=None`` accepts any port of
            ``host``; ``None`` accepts any address (for non-network backends).
        sender_id: accepted sender id, or ``None`` for any.
        max_datagram: larger datagrams are counted as ``oversize``, bytes.
        max_per_read: at most this many datagrams are taken per :meth:`read`.
        reorder_window: held datagrams span at most this many sequence numbers (>= 1).
        max_hold: a gap is declared lost after the next datagram waited this long, s.
        resync_threshold: a jump larger than this (sequence numbers) resynchronises.
        clock: host clock, ns (monotonic by default); receive times are on it.
    """

    #: set by a backend that stamps every datagram: one that comes without a stamp is counted
    #: in ``user_stamped``
    _stamps_expected = False

    def __init__(
        self, *, source: tuple[str, int | None] | None = None, sender_id: int | None = None,
        max_datagram: int = MAX_DATAGRAM, max_per_read: int = 64, reorder_window: int = 8,
        max_hold: float = 0.010, resync_threshold: int = 1024,
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        if max_per_read < 1 or reorder_window < 1 or max_datagram < 1:
            raise ValueError("max_per_read, reorder_window and max_datagram must be >= 1")
        if max_hold < 0 or resync_threshold < reorder_window:
            raise ValueError("max_hold must be >= 0 and resync_threshold >= reorder_window")
        self.source = source
        self.sender_id = sender_id
        self.max_datagram = max_datagram
        self.max_per_read = max_per_read
        self.reorder_window = reorder_window
        self.max_hold_ns = round(max_hold * 1e9)
        self.resync_threshold = resync_threshold
        self.counters = Counters()
        self._clock = clock
        self._next: int | None = None  # next sequence number to release
        self._held: dict[int, _Held] = {}  # at most reorder_window - 1 entries
        self._recent: deque[int] = deque(maxlen=4 * reorder_window)  # delivered sequences
        self._recent_set: set[int] = set()
        self._last_raw: bytes | None = None  # the last datagram taken (held or delivered)
        self._last_recv_ns = clock()  # receive times never go back, nor before the opening
        self._closed = False

    # -- the backend hook -------------------------------------------------------------------
    @abstractmethod
    def _recv_datagram(self, timeout: float) -> Raw | tuple[bytes, Address] | None:
        """Take one datagram; the only thing a backend implements (as python-can's
        ``_recv_internal``): :meth:`read_datagrams` owns the time stamps, filters and order.

        Args:
            timeout: seconds to wait for a datagram; 0 = do not wait.

        Returns:
            the datagram, its source address and, if the backend has one, its receive time on
            the realtime clock (a :class:`Raw`; a plain ``(data, address)`` pair has none), or
            ``None`` if there is none within ``timeout``.
        """

    def _close(self) -> None:  # noqa: B027 - optional hook
        """Release the backend's resources; called once by :meth:`close`."""

    def _dropped(self) -> int | None:
        """Datagrams the backend dropped since it was opened (a full buffer), or ``None`` if it
        cannot tell; asked after each read that took a datagram."""
        return None

    # -- public policy ----------------------------------------------------------------------
    @property
    def timestamping(self) -> str:
        """Where the receive times come from, in words (e.g. ``"kernel (SO_TIMESTAMPNS)"``,
        or ``"user space"`` and why); a backend that stamps says so."""
        return "user space"

    @property
    def buffered(self) -> int:
        """Datagrams held in the reorder window (never more than ``reorder_window - 1``)."""
        return len(self._held)

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    def read(self, timeout: float) -> list[Sample]:
        """Samples of the datagrams released by this call, in order; waits up to ``timeout``
        s for the first datagram, then takes at most ``max_per_read - 1`` more without
        waiting. Returns ``[]`` on timeout. Use :meth:`read_datagrams` for receive times."""
        return [s for r in self.read_datagrams(timeout) for s in r.datagram.samples]

    def read_datagrams(self, timeout: float) -> list[Received]:
        """Like :meth:`read` but per datagram, each with its host receive time (ns)."""
        if self._closed:
            raise TrackerError("tracker source is closed")
        out: list[Received] = []
        wait = max(0.0, timeout)
        taken = 0
        for _ in range(self.max_per_read):
            got = self._recv_datagram(wait)
            if got is None:
                break
            wait = 0.0
            taken += 1
            raw = Raw(*got)
            recv_ns, now = self._stamp(raw.realtime_ns)
            self._accept(raw.data, raw.address, recv_ns, now, out)
        if taken:
            dropped = self._dropped()
            if dropped is not None:
                self.counters.overflow = dropped
        self._expire(self._clock(), out)
        return out

    def close(self) -> None:
        """Release the backend; safe to call more than once."""
        if not self._closed:
            self._closed = True
            self._close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __del__(self) -> None:
        if not getattr(self, "_closed", True):
            warnings.warn(f"{type(self).__name__} was not closed", ResourceWarning,
                          stacklevel=2)
            with contextlib.suppress(Exception):
                self.close()

    # -- internals --------------------------------------------------------------------------
    def _source_ok(self, address: Address) -> bool:
        if self.source is None:
            return True
        host, port = self.source
        return bool(address[0] == host and (port is None or address[1] == port))

    def _stamp(self, realtime_ns: int | None) -> tuple[int, int]:
        """A datagram's receive time and the time it is taken, on the source's clock, ns: for
        one with a realtime stamp, its age on the realtime clock taken from now, kept between
        the previous receive time and now (a stepped realtime clock goes no further)."""
        if realtime_ns is None:
            now_ns = recv_ns = self._clock()
            if self._stamps_expected:
                self.counters.user_stamped += 1
        else:
            # the realtime clock first: a delay before the source's clock is read makes the
            # stamp late, never early (the resampler's lower envelope takes early for truth)
            age_ns = max(0, time.time_ns() - realtime_ns)
            now_ns = self._clock()
            recv_ns = min(now_ns, max(self._last_recv_ns, now_ns - age_ns))
        self._last_recv_ns = recv_ns
        return recv_ns, now_ns

    def _accept(self, data: bytes, address: Address, recv_ns: int, taken_ns: int,
                out: list[Received]) -> None:
        """Filter, decode and sequence one datagram received at ``recv_ns`` and taken at
        ``taken_ns`` (the reorder window's hold runs from when it was taken), ns."""
        c = self.counters
        if not self._source_ok(address):
            c.foreign_source += 1
            return
        if len(data) > self.max_datagram:
            c.oversize += 1
            return
        if data == self._last_raw:  # its sequence number is held or was just delivered
            c.duplicate += 1
            return
        sender = self.sender_id
        if (sender is not None and len(data) >= HEADER.size and data[:4] == MAGIC
                and int.from_bytes(data[_SENDER], "little") != sender):
            c.foreign_sender += 1
            return
        try:
            d = unpack(data)
        except PacketError as exc:
            setattr(c, exc.reason, getattr(c, exc.reason) + 1)
            return
        if self._sequence(_Held(recv_ns, d, taken_ns), out):
            self._last_raw = data

    def _sequence(self, item: _Held, out: list[Received]) -> bool:
        """Hold or deliver ``item`` in sequence order; False if it is dropped (counted)."""
        c = self.counters
        seq = item.datagram.sequence
        if self._next is None:
            self._next = seq
        ahead = self._offset(seq)
        if ahead >= _HALF:  # behind the next expected sequence
            behind = _MOD - ahead
            if seq in self._recent_set:
                c.duplicate += 1
            elif behind > self.resync_threshold:
                c.resync += 1
                self._flush(out)
                self._next = seq
                self._recent.clear()
                self._recent_set.clear()
                self._held[seq] = item
                self._release(out)
                return True
            else:
                c.late += 1
            return False
        if seq in self._held:
            c.duplicate += 1
            return False
        if ahead > self.resync_threshold:
            c.resync += 1
            self._flush(out)
            self._next = seq
            self._held[seq] = item
            self._release(out)
            return True
        if ahead >= self.reorder_window:  # move the window so that seq is its last slot
            self._skip_to((seq - self.reorder_window + 1) % _MOD, out)
        self._held[seq] = item
        self._release(out)
        return True

    def _release(self, out: list[Received]) -> None:
        """Deliver held datagrams from the next expected sequence on, while contiguous."""
        assert self._next is not None
        while self._next in self._held:
            item = self._held.pop(self._next)
            self._deliver(item, out)
            self._next = (self._next + 1) % _MOD

    def _offset(self, seq: int) -> int:
        """Distance of ``seq`` ahead of the next expected sequence, mod 2**32."""
        assert self._next is not None
        return (seq - self._next) % _MOD

    def _skip_to(self, new_next: int, out: list[Received]) -> None:
        """Advance the next expected sequence to ``new_next``, delivering held datagrams in
        order and counting the sequence numbers never received as lost."""
        span = self._offset(new_next)
        delivered = 0
        for seq in sorted(self._held, key=self._offset):
            if self._offset(seq) < span:
                self._deliver(self._held.pop(seq), out)
                delivered += 1
        self.counters.lost += span - delivered
        self._next = new_next
        self._release(out)

    def _deliver(self, item: _Held, out: list[Received]) -> None:
        seq = item.datagram.sequence
        if len(self._recent) == self._recent.maxlen:
            self._recent_set.discard(self._recent[0])
        self._recent.append(seq)
        self._recent_set.add(seq)
        self.counters.datagrams += 1
        self.counters.samples += len(item.datagram.samples)
        out.append(Received(item.recv_ns, item.datagram))

    def _flush(self, out: list[Received]) -> None:
        """Deliver everything held, in order, counting the gaps as lost."""
        if self._held and self._next is not None:
            last = max(self._held, key=self._offset)
            self._skip_to((last + 1) % _MOD, out)

    def _expire(self, now_ns: int, out: list[Received]) -> None:
        """Give up on a gap once the oldest held datagram waited ``max_hold``."""
        while self._held and self._next is not None:
            first = min(self._held, key=self._offset)
            if now_ns - self._held[first].held_since_ns < self.max_hold_ns:
                return
            self._skip_to(first, out)


class UdpTrackerSource(TrackerSource):
    """Tracker datagrams from a UDP socket.

    Args:
        bind: local address to bind, ``(host, port)``; loopback by default, port 0 picks a free
            port (see :attr:`address`). Binding to all interfaces must be asked for explicitly.
        source: accepted sender ``(host, port)``; ``port=None`` accepts any port of ``host``.
        sender_id: accepted sender id, or ``None`` for any.
        max_datagram: larger datagrams are counted as ``oversize``, bytes.
        max_per_read: at most this many datagrams are taken per :meth:`read`.
        timestamps: receive times from the kernel (``SO_TIMESTAMPNS``: when the datagram
            arrived) or from ``clock`` when a read takes it (up to a read interval late): see
            :data:`Timestamps`; ``auto`` warns when it falls back to user space.
        **kwargs: the other :class:`TrackerSource` options (``reorder_window``, ``max_hold``,
            ``resync_threshold``, ``clock``).

    Raises:
        TrackerError: the socket cannot be bound (wraps the ``OSError``), or ``kernel``
            timestamps were asked for and the platform cannot give them.
    """

    def __init__(
        self, bind: tuple[str, int] = ("127.0.0.1", 0),
        source: tuple[str, int | None] = ("127.0.0.1", None), sender_id: int | None = None,
        max_datagram: int = MAX_DATAGRAM, max_per_read: int = 64,
        timestamps: Timestamps = "auto", **kwargs: Any,
    ) -> None:
        if timestamps not in ("auto", "kernel", "user"):
            raise ValueError(f"timestamps must be 'auto', 'kernel' or 'user', not {timestamps!r}")
        super().__init__(source=source, sender_id=sender_id, max_datagram=max_datagram,
                         max_per_read=max_per_read, **kwargs)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(bind)
        except OSError as exc:
            sock.close()
            self._closed = True
            raise TrackerError(f"cannot bind tracker socket to {bind}: {exc}") from exc
        self._sock = sock
        self._timeout: float | None = None
        self._bufsize = max_datagram + 1  # one more byte tells an oversize datagram
        self._ancbufsize = 0  # > 0: kernel timestamps on, received with recvmsg
        self._timestamping = "user space"
        if timestamps == "user":
            return
        why = _kernel_timestamps(sock)
        if why is None:
            self._ancbufsize = socket.CMSG_SPACE(_TIMESPEC.size)
            self._stamps_expected = True
            self._timestamping = "kernel (SO_TIMESTAMPNS)"
        elif timestamps == "kernel":
            sock.close()
            self._closed = True
            raise TrackerError(f"kernel receive timestamps asked for, but {why}")
        else:
            self._timestamping = f"user space: {why}"
            warnings.warn(f"tracker receive times are taken in user space ({why}): when the "
                          "control cycle reads the socket, up to a cycle after the datagram "
                          "arrived, which the resampler sees as latency jitter", RuntimeWarning,
                          stacklevel=2)

    @property
    def address(self) -> tuple[str, int]:
        """The bound local address ``(host, port)``."""
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    @property
    def timestamping(self) -> str:
        return self._timestamping

    def _recv_datagram(self, timeout: float) -> Raw | None:
        if timeout != self._timeout:
            self._sock.settimeout(timeout if timeout > 0 else 0.0)
            self._timeout = timeout
        try:
            if not self._ancbufsize:
                return Raw(*self._sock.recvfrom(self._bufsize))
            # a datagram longer than the buffer comes truncated (MSG_TRUNC) to max_datagram + 1
            # bytes, which the policy counts as oversize, as from recvfrom
            data, ancdata, _flags, address = self._sock.recvmsg(self._bufsize, self._ancbufsize)
        except (BlockingIOError, TimeoutError, ConnectionError):
            return None
        return Raw(data, address, _kernel_ns(ancdata))

    def _dropped(self) -> int | None:
        """The kernel's drop count of the socket (``SK_MEMINFO_DROPS``), Linux only."""
        if sys.platform != "linux":
            return None
        try:
            info = self._sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, _MEMINFO.size)
        except OSError:
            return None
        return int(_MEMINFO.unpack_from(info)[8]) if len(info) >= _MEMINFO.size else None

    def _close(self) -> None:
        self._sock.close()


def _kernel_timestamps(sock: socket.socket) -> str | None:
    """Turn the kernel's receive timestamps on for ``sock``; None if on, else why not."""
    if _SO_TIMESTAMPNS is None:
        return f"SO_TIMESTAMPNS is not available on {sys.platform}"
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError as exc:
        return f"setsockopt(SO_TIMESTAMPNS) failed: {exc}"
    return None


def _kernel_ns(ancdata: list[tuple[int, int, bytes]]) -> int | None:
    """The kernel's receive time in the control messages of ``recvmsg``, CLOCK_REALTIME ns;
    None if there is none (or it was truncated)."""
    for level, kind, payload in ancdata:
        if (level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS
                and len(payload) >= _TIMESPEC.size):
            sec, nsec = _TIMESPEC.unpack_from(payload)
            return int(sec) * 1_000_000_000 + int(nsec)
    return None
