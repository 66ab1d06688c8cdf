"""The master's side of the bus: one reader that routes every received frame.

There is no receive thread: whoever waits for a frame (an SDO transfer, the cyclic exchange)
reads the bus, and every frame that is not the one awaited is routed here: heartbeats to the
heartbeat consumer, EMCY to the event list, TPDOs to the cyclic exchange if one is attached.
Frames from node ids that are not in the cabinet, unknown COB-IDs, malformed frames and error
frames are counted and dropped; nothing on this path raises for bad input.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import can

from drivers.canopen import cob, emcy, nmt
from drivers.canopen.bus import frame
from drivers.canopen.heartbeat import HeartbeatConsumer
from drivers.errors import BusError, ConfigError

Clock = Callable[[], int]  # integer nanoseconds


def monotonic_clock() -> int:
    return time.monotonic_ns()


@dataclass
class BusCounters:
    """Frames received that were not used, by reason."""

    unknown_cob_id: int = 0
    unknown_node: int = 0
    malformed: int = 0
    error_frames: int = 0
    remote_frames: int = 0
    stray_sdo: int = 0
    stray_pdo: int = 0
    by_cob_id: dict[int, int] = field(default_factory=dict)  # malformed frames per COB-ID

    def count_malformed(self, can_id: int) -> None:
        self.malformed += 1
        self.by_cob_id[can_id] = self.by_cob_id.get(can_id, 0) + 1


@dataclass(frozen=True)
class BusEvent:
    """Something a user should see: an EMCY, a boot-up, a lost node, a malformed frame."""

    time_ns: int
    #: "emcy" | "bootup" | "heartbeat-lost" | "guarding-lost" | "malformed" | "nmt-state"
    kind: str
    node_id: int | None
    text: str
    code: int | None = None


PdoHandler = Callable[[can.Message], None]


class Network:
    """Frame port of the master: send, await one COB-ID, route everything else."""

    def __init__(self, bus: can.BusABC, node_ids: Iterable[int], *, clock: Clock = monotonic_clock,
                 heartbeat_timeout: float = 0.35, max_events: int = 10_000) -> None:
        self.bus = bus
        self.clock = clock
        self.node_ids = frozenset(node_ids)
        self.heartbeats = HeartbeatConsumer({n: heartbeat_timeout for n in self.node_ids})
        #: the nodes whose heartbeat timeout is a loss (the master leaves out those that send
        #: none and those it guards instead: :mod:`drivers.canopen.guarding`)
        self.heartbeat_nodes: frozenset[int] = self.node_ids
        self._error_control: dict[int, Callable[[int, bytes], None]] = {}
        self.counters = BusCounters()
        self.events: deque[BusEvent] = deque(maxlen=max_events)
        self.last_emcy: dict[int, emcy.Emcy] = {}
        self._pdo_handlers: dict[int, PdoHandler] = {}
        self._emcy_listeners: list[Callable[[emcy.Emcy], None]] = []

    # -- sending ----------------------------------------------------------------------------
    def send(self, can_id: int, data: bytes, fd: bool = False) -> None:
        try:
            self.bus.send(frame(can_id, data, fd))
        except can.CanError as exc:
            raise BusError(f"cannot send frame 0x{can_id:03X}: {exc}") from exc

    def send_nmt(self, command: nmt.NmtCommand, node_id: int) -> None:
        """An NMT command to one of this network's nodes. Never broadcast: a command to node
        0 would also reach drives that the cabinet does not list."""
        if node_id not in self.node_ids:
            raise ConfigError(f"NMT {command.name} to node {node_id}: not a node of this "
                              f"network (nodes {', '.join(map(str, sorted(self.node_ids)))})")
        self.send(cob.NMT, nmt.encode_command(command, node_id))

    # -- receiving ----------------------------------------------------------------------------
    def recv_for(self, can_id: int, timeout: float) -> bytes | None:
        """Data of the next frame with ``can_id`` within ``timeout`` s (0: only if it is
        queued); other frames are routed."""
        deadline = time.monotonic() + timeout
        while True:
            msg = self.bus.recv(max(0.0, deadline - time.monotonic()))
            if msg is None:
                return None
            if msg.arbitration_id == can_id and not msg.is_error_frame \
                    and not msg.is_remote_frame:
                return bytes(msg.data)
            self.route(msg)

    def poll_until(self, done: Callable[[], bool], timeout: float) -> bool:
        """Route frames until ``done()`` holds (checked after every frame) or ``timeout`` s have
        passed (0: only what is queued); returns ``done()``."""
        deadline = time.monotonic() + timeout
        while not done():
            msg = self.bus.recv(max(0.0, deadline - time.monotonic()))
            if msg is None:
                return done()
            self.route(msg)
        return True

    def poll(self, timeout: float = 0.0) -> int:
        """Route every frame that arrives within ``timeout`` s (0: only what is queued)."""
        count = 0
        deadline = time.monotonic() + timeout
        while True:
            msg = self.bus.recv(max(0.0, deadline - time.monotonic()))
            if msg is None:
                return count
            self.route(msg)
            count += 1

    def attach_pdo(self, cob_id: int, handler: PdoHandler) -> None:
        self._pdo_handlers[cob_id] = handler

    def detach_pdos(self) -> None:
        self._pdo_handlers.clear()

    def on_emcy(self, listener: Callable[[emcy.Emcy], None]) -> None:
        self._emcy_listeners.append(listener)

    def on_error_control(self, node_id: int, listener: Callable[[int, bytes], None]) -> None:
        """``listener(node_id, data)`` for every data frame on ``node_id``'s 0x700 + node (a
        node-guarding answer), before it is routed as a heartbeat."""
        self._error_control[node_id] = listener

    def route(self, msg: can.Message) -> None:
        """Handle one received frame that nobody is waiting for."""
        if msg.is_error_frame:
            self.counters.error_frames += 1
            return
        if msg.is_remote_frame:
            self.counters.remote_frames += 1
            return
        can_id = msg.arbitration_id
        if msg.is_extended_id:
            self.counters.unknown_cob_id += 1
            return
        handler = self._pdo_handlers.get(can_id)
        if handler is not None:
            handler(msg)
            return
        if can_id == cob.SYNC or can_id == cob.NMT:
            self.counters.unknown_cob_id += 1
            return
        function, node = can_id & 0x780, can_id & 0x7F
        if node == 0 or function not in _FUNCTIONS:
            self.counters.unknown_cob_id += 1
            return
        if node not in self.node_ids:
            self.counters.unknown_node += 1
            return
        _FUNCTIONS[function](self, node, msg)

    def _on_emcy(self, node: int, msg: can.Message) -> None:
        try:
            message = emcy.decode(node, bytes(msg.data))
        except ValueError as exc:
            self.report_malformed(msg, str(exc), node)
            return
        self.last_emcy[node] = message
        self._event("emcy", node, str(message), message.code)
        for listener in self._emcy_listeners:
            listener(message)

    def _on_heartbeat(self, node: int, msg: can.Message) -> None:
        listener = self._error_control.get(node)
        if listener is not None:
            listener(node, bytes(msg.data))
        try:
            state = nmt.decode_heartbeat(bytes(msg.data))
        except ValueError as exc:
            self.report_malformed(msg, str(exc), node)
            return
        previous = self.heartbeats.state(node)
        self.heartbeats.heard(node, state, self.clock())
        if state == nmt.NmtState.BOOTUP:
            self._event("bootup", node, f"node {node} booted")
        elif previous is not None and previous != state:
            self._event("nmt-state", node,
                        f"node {node} changed NMT state {previous.name} -> {state.name}")

    def _on_sdo(self, node: int, msg: can.Message) -> None:
        self.counters.stray_sdo += 1

    def _on_pdo(self, node: int, msg: can.Message) -> None:
        self.counters.stray_pdo += 1

    def report_malformed(self, msg: can.Message, why: str, node: int | None) -> None:
        self.counters.count_malformed(msg.arbitration_id)
        self._event("malformed", node, f"dropped frame 0x{msg.arbitration_id:03X}: {why}")

    def _event(self, kind: str, node: int | None, text: str, code: int | None = None) -> None:
        self.events.append(BusEvent(self.clock(), kind, node, text, code))

    def check_heartbeats(self) -> list[int]:
        """Nodes whose heartbeat just timed out; each also becomes an event."""
        lost = [n for n in self.heartbeats.check(self.clock()) if n in self.heartbeat_nodes]
        for node in lost:
            self._event("heartbeat-lost", node,
                        f"node {node}: heartbeat lost (no heartbeat within its timeout)")
        return lost

    def drain_events(self) -> list[BusEvent]:
        out = list(self.events)
        self.events.clear()
        return out


_FUNCTIONS: dict[int, Callable[[Network, int, can.Message], None]] = {
    cob.EMCY_BASE: Network._on_emcy,
    cob.HEARTBEAT_BASE: Network._on_heartbeat,
    cob.SDO_TX_BASE: Network._on_sdo,
    **{base: Network._on_pdo for base in cob.TPDO_BASE},
}
