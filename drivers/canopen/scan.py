"""``hil scan``: which nodes are on a bus, in which NMT state, what they are. Read-only.

Every candidate node gets one SDO upload request of 0x1000 (device type) at once; the nodes that
answer are then read for 0x1018 (identity) and 0x1008 (device name, if present). The NMT state
comes from heartbeats heard during the scan or, for nodes without a heartbeat, from one node
guarding request (a remote frame on 0x700 + node). Nothing is written to any node.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass

import can

from drivers.canopen import cob, nmt
from drivers.canopen import sdo_codec as s
from drivers.canopen.datatypes import DataType
from drivers.canopen.network import Network
from drivers.canopen.sdo import SdoClient
from drivers.errors import DriveError


@dataclass
class NodeInfo:
    node_id: int
    device_type: int | None = None
    nmt_state: nmt.NmtState | None = None
    vendor_id: int | None = None
    product_code: int | None = None
    revision: int | None = None
    serial: int | None = None
    name: str | None = None
    error: str | None = None

    @property
    def profile(self) -> str:
        if self.device_type is None:
            return "?"
        profile = self.device_type & 0xFFFF
        return f"CiA {profile}" if profile else "no profile"


def scan(bus: can.BusABC, nodes: Iterable[int] = range(1, 128), *, timeout: float = 0.3,
         listen: float = 0.3) -> list[NodeInfo]:
    """Find the nodes among ``nodes`` on ``bus``. ``timeout``: per SDO answer; ``listen``: how
    long to collect heartbeats (s)."""
    candidates = sorted(set(nodes))
    network = Network(bus, candidates, heartbeat_timeout=3600.0)
    for n in candidates:
        network.send(cob.sdo_rx(n), s.upload_initiate_request(0x1000, 0))
    found: dict[int, NodeInfo] = {}
    deadline = time.monotonic() + max(timeout, listen)
    while time.monotonic() < deadline:
        msg = bus.recv(max(0.0, deadline - time.monotonic()))
        if msg is None:
            break
        node = cob.node_of(msg.arbitration_id, cob.SDO_TX_BASE)
        answer = _device_type_answer(msg) if node in candidates else None
        if answer is None:
            network.route(msg)  # heartbeats, and SDO traffic of other clients
            continue
        info = found.setdefault(node, NodeInfo(node))  # type: ignore[arg-type]
        if answer.command == s.Command.ABORT:
            info.error = f"0x1000: SDO abort 0x{answer.abort_code or 0:08X} " \
                         f"({s.describe_abort(answer.abort_code or 0)})"
        elif answer.expedited and len(answer.data) == 4:
            info.device_type = int.from_bytes(answer.data, "little")
        else:
            info.error = "0x1000: answer is not a 4-byte expedited upload"
    for n in candidates:
        state = network.heartbeats.state(n)
        if state is not None:
            # after its boot-up message a node is PRE-OPERATIONAL (CiA 301 §7.3.2.2)
            found.setdefault(n, NodeInfo(n)).nmt_state = (
                nmt.NmtState.PRE_OPERATIONAL if state == nmt.NmtState.BOOTUP else state)
    for info in found.values():
        _read_identity(network, info, timeout)
        if info.nmt_state is None and _guarding_off(network, info, timeout):
            info.nmt_state = _guard(network, info.node_id, timeout)
    return [found[n] for n in sorted(found)]


def _device_type_answer(msg: can.Message) -> s.SdoFrame | None:
    """The frame if it answers an upload of 0x1000:00 (response or abort), else None."""
    if msg.is_remote_frame or msg.is_error_frame or msg.is_extended_id:
        return None
    try:
        frame = s.decode_response(bytes(msg.data))
    except DriveError:
        return None
    if frame.command not in (s.Command.INITIATE_UPLOAD_RESPONSE, s.Command.ABORT):
        return None
    return frame if (frame.index, frame.subindex) == (0x1000, 0) else None


def _read_identity(network: Network, info: NodeInfo, timeout: float) -> None:
    client = SdoClient(info.node_id, network, timeout=timeout)
    fields = ("vendor_id", "product_code", "revision", "serial")
    try:
        for sub, name in enumerate(fields, start=1):
            setattr(info, name, client.read(0x1018, sub, DataType.UNSIGNED32))
    except DriveError as exc:
        info.error = info.error or f"0x1018: {exc}"
    try:
        info.name = str(client.read(0x1008, 0, DataType.VISIBLE_STRING))
    except s.SdoAbortError:
        pass  # 0x1008 is optional
    except DriveError as exc:
        info.error = info.error or f"0x1008: {exc}"


def _guarding_off(network: Network, info: NodeInfo, timeout: float) -> bool:
    """True if a node-guarding request may be sent: under CiA 301 the first request starts
    life guarding on a node whose guard time (0x100C) and life time factor (0x100D) are both
    set, and that node faults (life guard error, 0x1029) once the scan stops guarding it."""
    client = SdoClient(info.node_id, network, timeout=timeout)
    try:
        guard_ms = client.read(0x100C, 0, DataType.UNSIGNED16)
        factor = client.read(0x100D, 0, DataType.UNSIGNED8)
    except DriveError:
        return True  # no such objects: the node does no life guarding
    if isinstance(guard_ms, int) and isinstance(factor, int) and guard_ms and factor:
        info.error = info.error or (f"node guarding configured (0x100C = {guard_ms} ms, 0x100D "
                                    f"= {factor}): not guarded by a scan, NMT state unknown")
        return False
    return True


def _guard(network: Network, node_id: int, timeout: float) -> nmt.NmtState | None:
    network.bus.send(can.Message(arbitration_id=cob.heartbeat(node_id), is_remote_frame=True,
                                 dlc=1, is_extended_id=False))
    data = network.recv_for(cob.heartbeat(node_id), timeout)
    if data is None or len(data) != 1:
        return None
    try:
        return nmt.NmtState(data[0] & 0x7F)
    except ValueError:
        return None


def format_scan(nodes: list[NodeInfo]) -> str:
    if not nodes:
        return "no node answered"
    lines = [f"{'node':>4}  {'NMT state':<16} {'device type':<12} {'profile':<9} "
             f"{'vendor':<10} {'product':<10} {'revision':<10} {'serial':<10} name"]
    for n in nodes:
        def hx(v: int | None) -> str:
            return f"0x{v:08X}" if v is not None else "?"
        state = n.nmt_state.name if n.nmt_state is not None else "unknown"
        lines.append(f"{n.node_id:>4}  {state:<16} {hx(n.device_type):<12} {n.profile:<9} "
                     f"{hx(n.vendor_id):<10} {hx(n.product_code):<10} {hx(n.revision):<10} "
                     f"{hx(n.serial):<10} {n.name or ''}")
        if n.error:
            lines.append(f"      ! {n.error}")
    return "\n".join(lines)
