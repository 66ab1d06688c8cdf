"""The virtual drive's NMT slave (CiA 301 §7.2.8): its state, boot-up, heartbeat producer and
node guarding."""

from __future__ import annotations

from collections.abc import Callable

import can

from drivers.canopen import cob, nmt
from drivers.canopen.bus import frame
from drivers.canopen.nmt import NmtCommand, NmtState
from sim_target.drive_frame import DriveFrame


class NmtSlave:
    """The NMT state of node ``node_id``; its frames go out through ``send``.

    The resets are the node's to carry out (:meth:`command` returns them); :meth:`boot` is the
    end of either: the boot-up frame, then PRE-OPERATIONAL.
    """

    def __init__(self, node_id: int, send: Callable[[can.Message], None]) -> None:
        self.node_id = node_id
        self.state = NmtState.BOOTUP
        #: when the next heartbeat is due (ns); None before the first boot-up
        self.heartbeat_due_ns: int | None = None
        self._send = send
        self._cob = cob.heartbeat(node_id)
        self._guard_toggle = 0

    def boot(self, now_ns: int) -> None:
        """The boot-up frame, PRE-OPERATIONAL, and a heartbeat due at once; the guarding
        toggle starts again at 0."""
        self.state = NmtState.BOOTUP
        self._guard_toggle = 0
        self._send_state()
        self.state = NmtState.PRE_OPERATIONAL
        self.heartbeat_due_ns = now_ns

    def command(self, data: bytes) -> NmtCommand | None:
        """An NMT command frame's data: the command if it is addressed to this node (None
        otherwise, and for a malformed frame). Start, stop and enter pre-operational change
        :attr:`state` here; a reset is left to the caller."""
        try:
            command, target = nmt.decode_command(data)
        except ValueError:
            return None
        if not nmt.addressed_to(target, self.node_id):
            return None
        if command not in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
            self.state = nmt.STATE_AFTER[command]
        return command

    def guard(self) -> None:
        """Answer a node-guarding request (a remote frame on the heartbeat COB-ID, CiA 301
        §7.2.8.3.2.1): the state with the toggle bit."""
        self._send(frame(self._cob, bytes((self._guard_toggle | int(self.state),)),
                         kind=DriveFrame))
        self._guard_toggle ^= 0x80

    def restart_heartbeat(self, now_ns: int) -> None:
        """The producer period was written: the next heartbeat is due at once."""
        self.heartbeat_due_ns = now_ns

    def send_heartbeat(self, now_ns: int, period_ms: int) -> None:
        """The heartbeat that was due (at :attr:`heartbeat_due_ns`); the next is due one
        period of ``period_ms`` later, or now if that has passed already."""
        self._send_state()
        assert self.heartbeat_due_ns is not None
        self.heartbeat_due_ns = max(self.heartbeat_due_ns + period_ms * 1_000_000, now_ns)

    def _send_state(self) -> None:
        self._send(frame(self._cob, nmt.encode_heartbeat(self.state), kind=DriveFrame))
