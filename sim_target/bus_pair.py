"""An in-process CAN link of two python-can buses, the embedded cabinet's: what one end sends,
the other end receives, in order.

python-can's ``virtual`` interface is a shared channel: every send deep-copies the frame for
every receiver and passes it through a ``queue.Queue`` (a lock and a condition per frame), about
half of what the embedded cabinet's frames cost. A link of two ends needs neither:

- :meth:`BusPairEnd.send` copies the frame once, as a ``can.Message`` of its own (its data a
  ``bytearray`` of its own, stamped with the send's ``time.time()``, ``is_rx`` set, the
  channel's name), and appends it to the peer's deque. The sender may reuse its message: the
  master replaces a PDO's data every cycle.
- A read takes from its own deque; a waiting reader (a timeout > 0, a cabinet on its own thread)
  is woken by the send. The frames, their order and their fields are those of the ``virtual``
  bus, as :class:`can.BusABC` delivers them: filters, ``recv`` and ``shutdown`` are python-can's.
- An end may be *served*: a read that finds nothing queued first calls ``serve()`` (the peer
  answering on the reader's thread, e.g. :meth:`sim_target.cabinet.VirtualCabinet.
  serve_pending`), and what that sends is read before the read waits. The embedded rig runs in
  lock-step on one thread this way.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import can

_names = itertools.count(1)


class BusPairEnd(can.BusABC):
    """One end of a link made by :func:`bus_pair`."""

    def __init__(self, channel: str, *, fd: bool = False,
                 serve: Callable[[], object] | None = None, **kwargs: Any) -> None:
        self.channel_id = channel
        self._queue: deque[can.Message] = deque()
        self._arrived = threading.Event()
        self._waiting = False
        self._peer: BusPairEnd | None = None
        self._open = True
        self._serve = serve
        self._can_protocol = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"in-process link {channel}"

    def serve_with(self, serve: Callable[[], object] | None) -> None:
        """From now on, a read that finds nothing queued first calls ``serve()`` (None: not)."""
        self._serve = serve

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Copy ``msg`` to the peer's queue (dropped if the peer has shut down).
        CanOperationError on an end that has shut down."""
        if not self._open:
            raise can.CanOperationError("Cannot operate on a closed bus")
        peer = self._peer
        if peer is None or not peer._open:
            return
        copy = can.Message.__new__(can.Message)  # the fields as they are: no validation again
        copy.timestamp = time.time()
        copy.arbitration_id = msg.arbitration_id
        copy.is_extended_id = msg.is_extended_id
        copy.is_remote_frame = msg.is_remote_frame
        copy.is_error_frame = msg.is_error_frame
        copy.channel = self.channel_id
        copy.dlc = msg.dlc
        copy.data = bytearray(msg.data)
        copy.is_fd = msg.is_fd
        copy.is_rx = True
        copy.bitrate_switch = msg.bitrate_switch
        copy.error_state_indicator = msg.error_state_indicator
        peer._queue.append(copy)
        if peer._waiting:
            peer._arrived.set()

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not self._open:
            raise can.CanOperationError("Cannot operate on a closed bus")
        queue = self._queue
        if queue:
            return queue.popleft(), False
        if self._serve is not None:
            deadline = time.monotonic() + timeout if timeout else None
            self._serve()
            if queue:
                return queue.popleft(), False
            if deadline is not None:  # the time spent serving is part of the wait
                timeout = max(0.0, deadline - time.monotonic())
        if timeout == 0.0:
            return None, False
        self._waiting = True
        try:
            self._arrived.clear()
            if not queue:
                self._arrived.wait(timeout)
        finally:
            self._waiting = False
        return (queue.popleft(), False) if queue else (None, False)

    def shutdown(self) -> None:
        super().shutdown()
        self._open = False
        self._queue.clear()


def bus_pair(name: str | None = None, *, fd: bool = False) -> tuple[BusPairEnd, BusPairEnd]:
    """Two ends of a new in-process link (``name``: its channel name, else a fresh one);
    ``fd``: the ends' protocol is CAN FD."""
    channel = name if name is not None else f"link-{next(_names)}"
    a, b = BusPairEnd(channel, fd=fd), BusPairEnd(channel, fd=fd)
    a._peer, b._peer = b, a
    return a, b
