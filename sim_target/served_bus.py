"""A python-can bus whose peer is served on the caller's thread: the embedded cabinet in lock-step.

The controller and the virtual cabinet sit on one in-process ``virtual`` channel, each with its
own bus instance (the frames are python-can messages, copied on send as for any two nodes).
Served on a thread of its own, the cabinet costs two thread hand-offs per frame exchange, and on
a 2-core machine the GIL turns them into most of a lock-step cycle (measured: the session's main
thread waited 7.9 s of 19 s on locks). ``ServedBus`` wraps the controller's bus instead: whenever
the controller would wait for a frame, the cabinet first serves every frame queued for it
(``serve``, e.g. :meth:`sim_target.cabinet.VirtualCabinet.serve_pending`), so its answers are
queued by the time the controller reads. One thread, the same frames in the same order, and a
session is deterministic for its seed.

Only the waiting is cooperative: what the controller sends, receives, filters and times out on
is the wrapped bus's. A timeout still elapses on the wall clock when nothing comes (a drive that
does not answer) — unless ``sole_peer``: the served cabinet is the only other node on the
channel, so once it has been served nothing more can come, and a wait ends at once (in the
lock-step's virtual time a timeout takes no time; a dead drive then costs no wall time per
cycle, where it cost the TPDO timeout).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import can


class ServedBus(can.BusABC):
    """``bus`` (python-can) with ``serve()`` called before every wait for a frame."""

    def __init__(self, bus: can.BusABC, serve: Callable[[], object], *, sole_peer: bool = False,
                 **kwargs: Any) -> None:
        self._inner = bus
        self._serve = serve
        self._sole_peer = sole_peer
        super().__init__(channel=bus.channel_info, **kwargs)
        self.channel_info = f"served {bus.channel_info}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._inner.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        # python-can's recv calls _recv_internal again until the timeout has elapsed
        return super().recv(0.0 if self._sole_peer else timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._inner.recv(0.0)
        if msg is None:
            self._serve()
            msg = self._inner.recv(0.0)
            if msg is None and (timeout is None or timeout > 0):
                msg = self._inner.recv(timeout)
        return msg, True  # the wrapped bus has applied its filters

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        self._inner.set_filters(filters)

    @property
    def protocol(self) -> can.CanProtocol:
        return self._inner.protocol

    def shutdown(self) -> None:
        super().shutdown()
        self._inner.shutdown()
