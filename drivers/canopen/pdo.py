"""PDO mappings and the codecs compiled from them (CiA 301 §7.2.2), classic and CAN FD.

A mapping lists objects in wire order; each entry's mapping value is
``index << 16 | subindex << 8 | bit_length`` (0x1600+n / 0x1A00+n sub 1..). Dummy entries
(indices 0x0001..0x0007) reserve bytes a node ignores: a multi-axis RPDO shared by several drives
on one COB-ID maps the other drives' bytes as dummies.

A :class:`FrameCodec` is compiled once from the mappings of every node that uses one COB-ID and
turns a frame into the tuple of its values (and back) with one precompiled ``struct``. CAN FD
frames are padded to the next valid FD length (12, 16, 20, 24, 32, 48, 64); a frame whose length
is not exactly the expected wire length is malformed.
"""

from __future__ import annotations

import itertools
import struct
from collections.abc import Sequence
from dataclasses import dataclass

from drivers.canopen import datatypes
from drivers.canopen.busload import fd_dlc_length
from drivers.canopen.objects import ObjectKey, name_of
from drivers.errors import ConfigError

#: COB-ID bit 30 of a PDO's communication parameter: no RTR allowed (CiA 301 §7.5.2.35).
COB_ID_NO_RTR = 1 << 30
#: Transmission types (0x1400/0x1800 sub 2): 1..240 synchronous every n-th SYNC, 254/255 event.
SYNCHRONOUS_EVERY_SYNC = 1
EVENT_DRIVEN = 255


@dataclass(frozen=True)
class MappedObject:
    """One mapping entry: an object (or a dummy) and its data type."""

    key: ObjectKey
    data_type: int

    @property
    def is_dummy(self) -> bool:
        return self.key[0] in datatypes.DUMMY_INDICES

    @property
    def size(self) -> int:
        """Size on the wire in bytes."""
        return datatypes.size_of(self.data_type)

    @property
    def mapping_value(self) -> int:
        """The UNSIGNED32 written to the mapping parameter."""
        return (self.key[0] << 16) | (self.key[1] << 8) | (self.size * 8)

    @classmethod
    def dummy(cls, data_type: int) -> MappedObject:
        """A dummy entry of a basic type (its index is the type code)."""
        return cls((data_type, 0), data_type)


def unpack_mapping_value(value: int) -> tuple[ObjectKey, int]:
    """(index, subindex), bit length of a mapping parameter value."""
    return ((value >> 16) & 0xFFFF, (value >> 8) & 0xFF), value & 0xFF


@dataclass(frozen=True)
class PdoMap:
    """One PDO of one node as commissioned: COB-ID, transmission type and mapping."""

    number: int  # 1..4
    is_rpdo: bool  # True: master -> drive
    cob_id: int
    entries: tuple[MappedObject, ...]
    fd: bool
    transmission_type: int = SYNCHRONOUS_EVERY_SYNC
    #: COB-ID bit 30 (CiA 301: no RTR allowed on this PDO), as the drive's default COB-ID has
    #: it: kept when the PDO is disabled and enabled
    no_rtr: bool = False
    #: the drive's mapping is read-only (its EDS): it is used as the drive has it, never written
    static: bool = False

    def __post_init__(self) -> None:
        kind = "RPDO" if self.is_rpdo else "TPDO"
        if not 1 <= self.number <= 4:
            raise ConfigError(f"{kind} number {self.number} is outside 1..4")
        if not 0 < self.cob_id <= 0x7FF:
            raise ConfigError(f"{kind}{self.number} COB-ID 0x{self.cob_id:X} is not an 11-bit id")
        limit = 64 if self.fd else 8
        if self.payload_len > limit:
            raise ConfigError(
                f"{kind}{self.number} maps {self.payload_len} bytes "
                f"({', '.join(name_of(e.key) for e in self.entries)}); "
                f"a {'CAN FD' if self.fd else 'classical CAN'} frame carries at most {limit}")

    @property
    def payload_len(self) -> int:
        return sum(e.size for e in self.entries)

    @property
    def wire_len(self) -> int:
        """Length of the frame on the bus (FD frames padded to a valid FD length)."""
        return fd_dlc_length(self.payload_len) if self.fd else self.payload_len

    @property
    def cob_id_value(self) -> int:
        """The UNSIGNED32 of the communication parameter's sub 1, PDO enabled."""
        return self.cob_id | (COB_ID_NO_RTR if self.no_rtr else 0)

    @property
    def comm_index(self) -> int:
        return (0x1400 if self.is_rpdo else 0x1800) + self.number - 1

    @property
    def map_index(self) -> int:
        return (0x1600 if self.is_rpdo else 0x1A00) + self.number - 1


@dataclass(frozen=True)
class Field:
    """One value of a compiled frame: which axis (position in the node list) and object."""

    axis: int
    key: ObjectKey
    offset: int
    data_type: int


class FrameCodec:
    """Precompiled codec of one COB-ID: ``pack(values)`` and ``unpack(data)``.

    ``fields`` gives the meaning of each value in order. Packing pads to the wire length;
    unpacking accepts exactly the wire length and raises ``ValueError`` otherwise.
    """

    __slots__ = ("_struct", "cob_id", "fd", "fields", "wire_len")
    # ``_struct`` is read directly by the cyclic path (one call per frame, no wrapper)

    def __init__(self, cob_id: int, fd: bool, fields: Sequence[Field], payload_len: int) -> None:
        self.cob_id = cob_id
        self.fd = fd
        self.fields = tuple(fields)
        self.wire_len = fd_dlc_length(payload_len) if fd else payload_len
        fmt, pos = ["<"], 0
        for f in self.fields:
            if f.offset > pos:
                fmt.append(f"{f.offset - pos}x")
            fmt.append(datatypes.STRUCT_CODES[datatypes.DataType(f.data_type)])
            pos = f.offset + datatypes.size_of(f.data_type)
        if self.wire_len > pos:
            fmt.append(f"{self.wire_len - pos}x")
        self._struct = struct.Struct("".join(fmt))

    def pack(self, values: Sequence[int | float]) -> bytes:
        return self._struct.pack(*values)

    def unpack(self, data: bytes | bytearray) -> tuple[int, ...]:
        if len(data) != self.wire_len:
            raise ValueError(
                f"PDO 0x{self.cob_id:03X} has {len(data)} bytes, expected {self.wire_len}")
        return self._struct.unpack(data)


def compile_frame(maps: Sequence[tuple[int, PdoMap]]) -> FrameCodec:
    """Compile the codec of one COB-ID from the PDO maps of the axes that share it.

    ``maps`` is a list of (axis, PdoMap) with one COB-ID. The non-dummy entries of all maps are
    merged by byte offset; two axes mapping the same bytes is a ConfigError.
    """
    if not maps:
        raise ConfigError("a frame needs at least one PDO map")
    cob_id, fd = maps[0][1].cob_id, maps[0][1].fd
    fields: list[Field] = []
    length = 0
    for axis, pdo in maps:
        if pdo.cob_id != cob_id or pdo.fd != fd:
            raise ConfigError(f"PDOs merged into frame 0x{cob_id:03X} differ in COB-ID or FD")
        offset = 0
        for entry in pdo.entries:
            if not entry.is_dummy:
                fields.append(Field(axis, entry.key, offset, entry.data_type))
            offset += entry.size
        length = max(length, offset)
    fields.sort(key=lambda f: f.offset)
    for a, b in itertools.pairwise(fields):
        if a.offset + datatypes.size_of(a.data_type) > b.offset:
            raise ConfigError(
                f"frame 0x{cob_id:03X}: {name_of(a.key)} of axis {a.axis} and {name_of(b.key)} "
                f"of axis {b.axis} overlap at byte {b.offset}")
    return FrameCodec(cob_id, fd, fields, length)
