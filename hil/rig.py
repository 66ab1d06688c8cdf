"""What a session is handed: a drive cabinet behind its master and a tracker behind its source.

A session drives whatever rig it is given through :class:`Rig` alone, as python-can's
``BusABC`` drives every interface: the base class owns the lifecycle, an implementation fills
the abstract members and overrides the hooks it has. Two implementations: the embedded rig
(``hil/embedded.py``: the virtual cabinet and tracker in this process, with a ground truth and
fault injection) and :class:`ExternalRig` (a cabinet on its bus, a tracker on the network).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Self

from drivers.cabinet import CabinetConfig
from drivers.canopen.master import Master
from drivers.tracker.receiver import TrackerSource, UdpTrackerSource
from drivers.tracker.resampler import ResamplerConfig
from hil.cycle_record import TcpPose

#: Datagrams a tracker source decodes per cycle at most (a decode costs ~10 µs): a flood is
#: taken over many cycles, and the kernel drops what does not fit its buffer (counted).
MAX_DATAGRAMS_PER_CYCLE = 50


@dataclass(frozen=True)
class RigNote:
    """Something the rig did of its own accord that the session shows and logs (a fault the
    embedded rig injected, say): at ``time_s`` (s, the session's clock), an event ``name`` with
    ``text`` on the log's ``topic``; shown as ``label: text``."""

    time_s: float
    name: str
    text: str
    topic: str = "/hil/events"
    label: str = ""


class Rig(ABC):
    """A cabinet and a tracker, for a session. A context manager: entering brings the
    transports up (a simulated cabinet is powered on, the tracker's socket bound; nothing moves:
    the session configures and enables the drives through :attr:`master`), leaving closes them.
    Leaving is safe to repeat.

    Implementations fill :meth:`_open`, :meth:`_close`, :attr:`master`, :attr:`tracker` and
    :attr:`resampler_config`; the hooks :meth:`truth`, :meth:`attachments`, :meth:`describe` and
    :meth:`on_cycle` default to a rig with no ground truth, nothing to attach and nothing to do
    per cycle.
    """

    def __init__(self) -> None:
        self._listeners: list[Callable[[RigNote], None]] = []
        self._closed = False

    # -- lifecycle ------------------------------------------------------------------------------
    def __enter__(self) -> Self:
        try:
            self._open()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Shut the master down and close the transports; safe to repeat, and also for a rig
        that was built and never entered."""
        if not self._closed:
            self._closed = True
            self._close()

    @abstractmethod
    def _open(self) -> None:
        """Bring the transports up (called once, by ``__enter__``)."""

    @abstractmethod
    def _close(self) -> None:
        """Shut the master down and close whatever is open (of a rig opened in part, or not
        at all)."""

    # -- what the session uses ----------------------------------------------------------------
    @property
    @abstractmethod
    def master(self) -> Master:
        """The CANopen master of the cabinet (not yet configured)."""

    @property
    @abstractmethod
    def tracker(self) -> TrackerSource:
        """The tracker's datagrams (read once per cycle, without waiting)."""

    @property
    @abstractmethod
    def resampler_config(self) -> ResamplerConfig:
        """How the tracker's stream is put on the control clock (its clock and latency)."""

    # -- hooks ----------------------------------------------------------------------------------
    def truth(self) -> TcpPose | None:
        """The true TCP pose of this cycle as a perfect tracker standing where the tracker
        stands would measure it, in the tracker's frame (a simulation knows it); the session
        maps it into the base through the registration, as it does the tracker. None: no
        ground truth."""
        return None

    def attachments(self) -> Mapping[str, tuple[str, bytes]]:
        """Files the session log attaches, beyond the session's own: name → (type, bytes)."""
        return {}

    def describe(self) -> Mapping[str, str]:
        """The rig's part of the log's ``session`` metadata (``plant``, ``embedded``, ...)."""
        return {"plant": "real", "embedded": "False"}

    def on_cycle(self, trial: int, lam: float) -> None:  # noqa: B027 - an optional hook
        """Once per cycle of a trial, after the cycle's TPDOs are in and before its command is
        computed: the session's reference is at path position ``lam`` of ``trial``."""

    def listen(self, listener: Callable[[RigNote], None]) -> None:
        """Call ``listener`` with every note the rig makes (see :meth:`note`)."""
        self._listeners.append(listener)

    def note(self, note: RigNote) -> None:
        """For implementations: tell the listeners."""
        for listener in self._listeners:
            listener(note)


class ExternalRig(Rig):
    """A cabinet on the bus of its file and a tracker streaming to ``listen`` (host, port):
    no ground truth, nothing simulated. ``realtime``: the master paces SYNC on the wall clock
    (what a real cabinet needs); False: lock-step, only for a cabinet that is SYNC-clocked."""

    def __init__(self, cabinet: CabinetConfig, listen: tuple[str, int], *,
                 realtime: bool = True) -> None:
        super().__init__()
        self._master = Master(cabinet, lockstep=not realtime)
        self._listen = listen
        self._source: UdpTrackerSource | None = None

    def _open(self) -> None:
        # receive times on the control clock: from the kernel's stamps where the platform has
        # them and the clock is the wall's; a lock-step clock is not, stamped when read
        clock = self._master.clock
        self._source = UdpTrackerSource(self._listen, max_per_read=MAX_DATAGRAMS_PER_CYCLE,
                                        timestamps="auto" if clock.realtime else "user",
                                        clock=clock.now_ns)

    def _close(self) -> None:
        self._master.shutdown()
        if self._source is not None:
            self._source.close()

    @property
    def master(self) -> Master:
        return self._master

    @property
    def tracker(self) -> TrackerSource:
        assert self._source is not None, "enter the rig first"
        return self._source

    @property
    def resampler_config(self) -> ResamplerConfig:
        return ResamplerConfig()  # a free-running tracker: its clock estimated from arrivals
