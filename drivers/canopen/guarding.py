"""Node guarding, the master's side (CiA 301 §7.2.8.3.2.1): the supervision of a drive that has
no heartbeat consumer (0x1016), or sends no heartbeat (0x1017), but has a guard time (0x100C)
and a life time factor (0x100D). See docs/node-guarding-fallback.md.

Every guard time the master sends each guarded node a remote frame on its error-control COB-ID
(0x700 + node, DLC 1); the node answers with one byte, its NMT state with a toggle (bit 7) that
alternates from one answer to the next. A node is *lost* when no valid answer has come for its
node life time (guard time × life time factor), or when an answer's toggle does not alternate (an
answer went missing); it is reported once, and again only after a valid answer. Time is integer
nanoseconds from the injected clock (virtual in lock-step, monotonic in real time).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import can

from drivers.canopen import cob
from drivers.canopen.objects import ObjectKey

GUARD_TIME: ObjectKey = (0x100C, 0)  # UNSIGNED16, ms
LIFE_TIME_FACTOR: ObjectKey = (0x100D, 0)  # UNSIGNED8
#: The life time factor commissioning writes: a node is lost after three guard times without
#: an answer (docs/node-guarding-fallback.md).
DEFAULT_LIFE_TIME_FACTOR = 3
TOGGLE = 0x80

Clock = Callable[[], int]  # integer nanoseconds


@dataclass(frozen=True)
class GuardTimes:
    """One node's guarding: ``guard_ms`` (0x100C) between requests, ``factor`` (0x100D)."""

    guard_ms: int
    factor: int

    def __post_init__(self) -> None:
        if not (0 < self.guard_ms <= 0xFFFF and 0 < self.factor <= 0xFF):
            raise ValueError(f"guard time {self.guard_ms} ms (1..65535), life time factor "
                             f"{self.factor} (1..255)")

    @property
    def guard_ns(self) -> int:
        return self.guard_ms * 1_000_000

    @property
    def life_ns(self) -> int:
        """The node life time: guard time × life time factor (ns)."""
        return self.guard_ns * self.factor


def request(node_id: int) -> can.Message:
    """A node-guarding request: a classical remote frame on 0x700 + node, DLC 1."""
    return can.Message(arbitration_id=cob.heartbeat(node_id), is_remote_frame=True, dlc=1,
                       is_extended_id=False)


@dataclass
class _Node:
    times: GuardTimes
    due_ns: int = 0
    last_ns: int | None = None  # last valid answer, or the start
    toggle: int | None = None  # bit 7 the next answer must carry (None: either)
    lost: bool = False
    answers: int = 0


class NodeGuarding:
    """The master's guarding of ``nodes`` (node → its :class:`GuardTimes`); requests go out
    through ``send``. Nothing is sent and nothing is lost before :meth:`start`."""

    def __init__(self, nodes: Mapping[int, GuardTimes], clock: Clock,
                 send: Callable[[can.Message], None]) -> None:
        self._nodes = {n: _Node(t) for n, t in nodes.items()}
        self._clock = clock
        self._send = send
        self._started = False
        self._pending: list[tuple[int, str]] = []  # lost by a wrong toggle, not yet reported
        #: requests that could not be sent (the bus refused them); a node then goes lost
        self.send_errors = 0

    @property
    def nodes(self) -> frozenset[int]:
        return frozenset(self._nodes)

    def answers(self, node_id: int) -> int:
        """Valid answers from ``node_id`` so far."""
        return self._nodes[node_id].answers

    def start(self) -> None:
        """Guarding on: every node's first request is due now, its life time counts from now."""
        now = self._clock()
        for node in self._nodes.values():
            node.due_ns, node.last_ns, node.toggle, node.lost = now, now, None, False
        self._started = True

    def send_due(self) -> None:
        """Send the requests that are due (once per cycle, after SYNC); the next of each node is
        due one guard time later (or now, if the cycle came late)."""
        if not self._started or not self._nodes:
            return
        now = self._clock()
        for node_id, node in self._nodes.items():
            if now < node.due_ns:
                continue
            node.due_ns = max(node.due_ns + node.times.guard_ns, now)
            try:
                self._send(request(node_id))
            except can.CanError:
                self.send_errors += 1

    def answer(self, node_id: int, data: bytes) -> None:
        """A frame on ``node_id``'s error-control COB-ID (``Network.on_error_control``). One
        byte is an answer: its toggle must be the one expected (either, for the first answer
        since :meth:`start` or since the node was lost). Anything else is no answer."""
        node = self._nodes.get(node_id)
        if node is None or not self._started or len(data) != 1:
            return
        toggle = data[0] & TOGGLE
        if node.toggle is not None and toggle != node.toggle:
            node.toggle = None  # the next answer starts the sequence again
            if not node.lost:
                node.lost = True
                self._pending.append((node_id, "the toggle bit of its answer did not "
                                      f"alternate (0x{data[0]:02X}): an answer went missing"))
            return
        node.toggle = toggle ^ TOGGLE
        node.last_ns, node.lost = self._clock(), False
        node.answers += 1

    def check(self) -> list[tuple[int, str]]:
        """Nodes lost since the last check, with the reason (each once, until it answers
        again)."""
        if not self._nodes:  # nothing guarded (every cycle of a cabinet with heartbeats)
            return []
        lost, self._pending = self._pending, []
        if not self._started:
            return lost
        now = self._clock()
        for node_id, node in self._nodes.items():
            if not node.lost and node.last_ns is not None \
                    and now - node.last_ns > node.times.life_ns:
                node.lost = True
                t = node.times
                lost.append((node_id, f"no answer within its life time ({t.guard_ms} ms × "
                                      f"{t.factor})"))
        return lost

    def lost(self) -> list[int]:
        """Nodes lost now."""
        return [n for n, node in self._nodes.items() if node.lost]
