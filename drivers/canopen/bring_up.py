"""The checks of a cabinet's drives over SDO while the master brings them up: what each drive
reports of itself, whether it is what the master may drive lock-step, its read-only PDO
mappings read back, and the mode handshake (0x6060 written, 0x6061 confirmed)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

from drivers.cabinet import CabinetConfig
from drivers.canopen.datatypes import DataType
from drivers.canopen.drive_profile import DriveProfile, read_profile
from drivers.canopen.layout import AxisLayout
from drivers.canopen.objects import MODES_OF_OPERATION_DISPLAY, ObjectKey, name_of
from drivers.canopen.pdo import unpack_mapping_value
from drivers.canopen.sdo import SdoClient
from drivers.canopen.sdo_codec import SdoAbortError
from drivers.errors import ConfigError

#: Manufacturer object of hil-bridge's virtual drives: 1 = SYNC-clocked (lock-step), 0 = wall
#: clock. A master runs lock-step only against drives that say 1.
VIRTUAL_CLOCK: ObjectKey = (0x5FF0, 0)


def read_profiles(cabinet: CabinetConfig, sdo: Mapping[int, SdoClient], *,
                  check: bool = True) -> list[DriveProfile]:
    """Every axis' drive as it reports itself (identity, modes, factor group): an object its
    EDS has and the drive aborts counts as absent (``check``: see :func:`read_profile`)."""
    def reader(client: SdoClient) -> Callable[[ObjectKey, int], int | None]:
        def read(key: ObjectKey, data_type: int) -> int | None:
            try:
                value = client.read(key[0], key[1], data_type)
            except SdoAbortError:
                return None
            return value if isinstance(value, int) else None
        return read

    return [read_profile(cabinet, axis, reader(sdo[axis.node_id]), check=check)
            for axis in cabinet.axes]


def check_lockstep(cabinet: CabinetConfig, sdo: Mapping[int, SdoClient]) -> None:
    """Lock-step (SYNC as fast as the master computes, no wall clock) is only for drives that
    declare themselves SYNC-clocked virtual drives (0x5FF0 = 1): ConfigError otherwise."""
    for axis in cabinet.axes:
        try:
            value = sdo[axis.node_id].read(*VIRTUAL_CLOCK, DataType.UNSIGNED8)
        except SdoAbortError:
            value = None
        if value != 1:
            said = "has no 0x5FF0" if value is None else f"says 0x5FF0 = {value!r} (wall clock)"
            raise ConfigError(f"axis {axis.name} (node {axis.node_id}) {said}: lock-step is only "
                              "for a virtual cabinet on SYNC time ('hil sim-target --clock "
                              "sync'); pace on the wall clock (--clock realtime)")


def check_static_mappings(layouts: Sequence[AxisLayout], sdo: Mapping[int, SdoClient]) -> None:
    """Read-only PDO mappings, read back from the drives: what each maps must be what its EDS
    says (the layout is built from the EDS)."""
    for layout in layouts:
        client = sdo[layout.axis.node_id]
        for pdo in (*layout.rpdos, *layout.tpdos):
            if not pdo.static:
                continue
            count = client.read(pdo.map_index, 0, DataType.UNSIGNED8)
            assert isinstance(count, int)
            mapped = []
            for sub in range(1, count + 1):
                value = client.read(pdo.map_index, sub, DataType.UNSIGNED32)
                assert isinstance(value, int)
                mapped.append(unpack_mapping_value(value)[0])
            expected = [e.key for e in pdo.entries]
            if mapped != expected:
                kind = "RPDO" if pdo.is_rpdo else "TPDO"
                raise ConfigError(
                    f"axis {layout.axis.name} (node {layout.axis.node_id}): {kind}{pdo.number}'s "
                    f"read-only mapping is {', '.join(map(name_of, mapped)) or 'empty'}, its "
                    f"EDS says {', '.join(map(name_of, expected))}: the EDS is not this drive's")


def unconfirmed_modes(cabinet: CabinetConfig, sdo: Mapping[int, SdoClient]) -> list[str]:
    """The axes whose drive does not show the mode it was commissioned to (0x6061), with what it
    shows; empty when every drive has taken its mode."""
    out = []
    for axis in cabinet.axes:
        shown = sdo[axis.node_id].read(*MODES_OF_OPERATION_DISPLAY, DataType.INTEGER8)
        if shown != int(axis.mode):
            out.append(f"{axis.name} (node {axis.node_id}) shows mode {shown!r}, not "
                       f"{int(axis.mode)} ({axis.mode.name})")
    return out
