"""The cyclic layout of a cabinet: every axis' PDO maps, and the frames the master exchanges.

The drive's EDS says which PDOs it has, how many entries each mapping takes, whether a mapping is
read-only (then it is used as the drive has it), which dummy entries it allows ([DummyUsage])
and whether its COB-IDs carry bit 30 (no RTR).

RPDOs are per axis or, on CAN FD, shared by every axis on one frame (``rpdo_layout``); TPDOs are
per axis; all cyclic PDOs are synchronous (transmission type 1). COB-IDs and the shared layout:
docs/pdo-layout-shared-rpdo.md.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.cabinet import AxisConfig, CabinetConfig, shared_rpdo_cob_id
from drivers.canopen import cob, datatypes
from drivers.canopen.busload import FrameSpec
from drivers.canopen.eds import Dictionary, load_dictionary, lookup
from drivers.canopen.objects import (
    POSITION_ACTUAL,
    STATUSWORD,
    TORQUE_ACTUAL,
    VELOCITY_ACTUAL,
    ObjectKey,
    name_of,
)
from drivers.canopen.pdo import (
    COB_ID_NO_RTR,
    FrameCodec,
    MappedObject,
    PdoMap,
    compile_frame,
    unpack_mapping_value,
)
from drivers.errors import ConfigError

_UNSIGNED_BY_SIZE = {1: datatypes.DataType.UNSIGNED8, 2: datatypes.DataType.UNSIGNED16,
                     4: datatypes.DataType.UNSIGNED32}


@dataclass(frozen=True)
class AxisLayout:
    axis: AxisConfig
    rpdos: tuple[PdoMap, ...]
    tpdos: tuple[PdoMap, ...]


def _entries(cabinet: CabinetConfig, axis: AxisConfig, pdo: tuple, rx: bool) -> list[MappedObject]:
    od = load_dictionary(cabinet.eds_path(axis), axis.node_id)
    where = f"axis {axis.name} {'RPDO' if rx else 'TPDO'}"
    out = []
    for key in pdo:
        info = lookup(od, key, where)  # names the EDS if the object is not in it
        where_eds = f"{where} (EDS {getattr(od, 'source', '') or cabinet.eds_path(axis)})"
        if not info.pdo_mappable:
            raise ConfigError(f"{where_eds}: {name_of(key)} is not PDO-mappable in the EDS")
        if rx and not info.writable:
            raise ConfigError(f"{where_eds}: {name_of(key)} is read-only; an RPDO can only carry "
                              "writable objects")
        if not rx and not info.readable:
            raise ConfigError(f"{where_eds}: {name_of(key)} is not readable")
        if not datatypes.is_fixed_size(info.data_type):
            raise ConfigError(f"{where_eds}: {name_of(key)} has no fixed size")
        out.append(MappedObject(key, info.data_type))
    return out


@dataclass(frozen=True)
class PdoSlot:
    """What a drive's EDS says of one of its PDOs: the number of entries its mapping takes,
    whether the mapping is read-only (and then what it maps), its default COB-ID's bit 30."""

    number: int
    rx: bool
    capacity: int
    static: tuple[MappedObject, ...] | None
    no_rtr: bool


def pdo_slots(od: Dictionary, rx: bool) -> list[PdoSlot]:
    """The RPDOs (``rx``) or TPDOs 1..4 the drive has, as its EDS describes them."""
    slots = []
    for number in range(1, 5):
        comm = (0x1400 if rx else 0x1800) + number - 1
        mapping = comm + 0x200
        if (comm, 1) not in od or (mapping, 0) not in od:
            break
        capacity = max(sub for index, sub in od if index == mapping)
        count = od[(mapping, 0)]
        static = None
        if not count.writable:
            n = count.default if isinstance(count.default, int) else 0
            static = tuple(_static_entry(od, od[(mapping, sub)].default, mapping, sub)
                           for sub in range(1, n + 1) if (mapping, sub) in od)
        cob = od[(comm, 1)].default
        slots.append(PdoSlot(number, rx, capacity, static,
                             isinstance(cob, int) and bool(cob & COB_ID_NO_RTR)))
    return slots


def _static_entry(od: Dictionary, value: object, mapping: int, sub: int) -> MappedObject:
    if not isinstance(value, int):
        raise ConfigError(f"{od.source}: 0x{mapping:04X}:{sub:02X} is a read-only mapping entry "
                          "without a value")
    key, bits = unpack_mapping_value(value)
    info = od.get(key)
    where = f"{od.source}: the read-only mapping 0x{mapping:04X}:{sub:02X}"
    if info is None:
        raise ConfigError(f"{where} maps 0x{key[0]:04X}:{key[1]:02X}, which is not in the EDS")
    entry = MappedObject(key, info.data_type)
    if not datatypes.is_fixed_size(info.data_type) or entry.size * 8 != bits:
        raise ConfigError(f"{where} maps {bits} bits of {name_of(key)}, whose data type "
                          f"0x{info.data_type:04X} does not have that size")
    return entry


def _dummies(entries: list[MappedObject], od: Dictionary, where: str) -> list[MappedObject]:
    out = [MappedObject.dummy(_UNSIGNED_BY_SIZE[e.size]) for e in entries]
    refused = sorted({d.key[0] for d in out if d.key not in od})
    if refused:
        raise ConfigError(f"{where}: a shared RPDO maps the other axes' bytes as dummy entries, "
                          f"and the drive's EDS allows no dummy of type 0x{refused[0]:04X} "
                          f"([DummyUsage] Dummy{refused[0]:04X}=0 in {od.source}): use "
                          "rpdo_layout = 'per-axis'")
    return out


def _fit(slots: list[PdoSlot], n: int, entries: list[MappedObject], axis: AxisConfig,
         rx: bool) -> PdoSlot:
    """The drive's PDO ``n`` for ``entries``: it must exist, take that many entries, and be
    mapped so if its mapping is read-only."""
    kind = "RPDO" if rx else "TPDO"
    where = f"axis {axis.name} (node {axis.node_id}) {kind}{n}"
    if n > len(slots):
        raise ConfigError(f"{where}: the drive has {len(slots)} {kind}s (its EDS): map what "
                          f"the axis needs into {kind}1..{len(slots)}")
    slot = slots[n - 1]
    if len(entries) > slot.capacity:
        raise ConfigError(f"{where}: maps {len(entries)} objects, the drive's mapping takes "
                          f"{slot.capacity}")
    if slot.static is not None and tuple(entries) != slot.static:
        has = ", ".join(name_of(e.key) for e in slot.static) or "nothing"
        raise ConfigError(f"{where}: the drive's mapping is read-only ({has}): map it as the "
                          f"drive has it ({'rpdos' if rx else 'tpdos'} = "
                          f"[[{', '.join(repr(name_of(e.key)) for e in slot.static)}]])")
    return slot


def tpdo_contents(axis: AxisConfig, od: Dictionary,
                  fd: bool) -> tuple[tuple[ObjectKey, ...], ...]:
    """What the axis' TPDOs carry: the cabinet file's ``tpdos``, else statusword and position
    actual value, and the velocity and torque actual values where the drive has them, on one
    TPDO (CAN FD) or two (classical CAN: 8 bytes each)."""
    if axis.tpdos:
        return axis.tpdos
    first = (STATUSWORD, POSITION_ACTUAL)
    rest = tuple(key for key in (VELOCITY_ACTUAL, TORQUE_ACTUAL)
                 if key in od and od[key].usable and od[key].pdo_mappable)
    if fd:
        return (first + rest,)
    return (first, rest) if rest else (first,)


def axis_layouts(cabinet: CabinetConfig) -> tuple[AxisLayout, ...]:
    """Every axis' RPDO and TPDO maps, validated against its EDS (which PDOs the drive has, how
    many entries each takes, read-only mappings, dummy entries, COB-ID bit 30)."""
    fd = cabinet.bus.fd
    rx_entries = [[_entries(cabinet, a, p, True) for p in a.rpdos] for a in cabinet.axes]
    layouts = []
    for i, axis in enumerate(cabinet.axes):
        od = load_dictionary(cabinet.eds_path(axis), axis.node_id)
        rx_slots, tx_slots = pdo_slots(od, True), pdo_slots(od, False)
        rpdos = []
        for n, entries in enumerate(rx_entries[i], start=1):
            if cabinet.bus.rpdo_layout == "shared":
                mapped: list[MappedObject] = []
                for j in range(len(cabinet.axes)):
                    if len(rx_entries[j]) < n:
                        raise ConfigError(f"axis {cabinet.axes[j].name}: a shared RPDO layout "
                                          f"needs the same number of RPDOs on every axis "
                                          f"({axis.name} has {len(rx_entries[i])})")
                    own = rx_entries[j][n - 1]
                    mapped += own if j == i else _dummies(own, od, f"axis {axis.name}")
                slot = _fit(rx_slots, n, mapped, axis, True)
                rpdos.append(PdoMap(n, True, shared_rpdo_cob_id(n), tuple(mapped), fd,
                                    no_rtr=slot.no_rtr, static=slot.static is not None))
            else:
                slot = _fit(rx_slots, n, entries, axis, True)
                rpdos.append(PdoMap(n, True, cob.rpdo(n, axis.node_id), tuple(entries), fd,
                                    no_rtr=slot.no_rtr, static=slot.static is not None))
        tpdos = []
        for n, p in enumerate(tpdo_contents(axis, od, fd), start=1):
            entries = _entries(cabinet, axis, p, False)
            slot = _fit(tx_slots, n, entries, axis, False)
            tpdos.append(PdoMap(n, False, cob.tpdo(n, axis.node_id), tuple(entries), fd,
                                no_rtr=slot.no_rtr, static=slot.static is not None))
        layouts.append(AxisLayout(axis, tuple(rpdos), tuple(tpdos)))
    return tuple(layouts)


def master_codecs(cabinet: CabinetConfig) -> tuple[list[FrameCodec], list[FrameCodec]]:
    """(frames the master sends, frames it receives), each compiled once; axis = list index."""
    layouts = axis_layouts(cabinet)
    by_cob: dict[int, list[tuple[int, PdoMap]]] = {}
    for i, lay in enumerate(layouts):
        for pdo in lay.rpdos:
            by_cob.setdefault(pdo.cob_id, []).append((i, pdo))
    tx = [compile_frame(maps) for maps in by_cob.values()]
    rx = [compile_frame([(i, pdo)]) for i, lay in enumerate(layouts) for pdo in lay.tpdos]
    ids = [c.cob_id for c in tx + rx]
    if len(ids) != len(set(ids)):
        raise ConfigError("two PDOs of the cabinet use the same COB-ID")
    return tx, rx


def cyclic_frames(cabinet: CabinetConfig) -> list[FrameSpec]:
    """Frame descriptions of one cycle for the bus-load calculator (SYNC excluded)."""
    tx, rx = master_codecs(cabinet)
    names = [a.name for a in cabinet.axes]
    out = []
    for codec, kind in [(c, "RPDO") for c in tx] + [(c, "TPDO") for c in rx]:
        axes = sorted({names[f.axis] for f in codec.fields})
        label = f"{kind} 0x{codec.cob_id:03X} " + ("all axes" if len(axes) > 1 else axes[0])
        out.append(FrameSpec(label, codec.cob_id, codec.wire_len, codec.fd))
    return out
