"""The virtual drive's object dictionary at run time: typed values and the SDO access rules."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping

from drivers.canopen import cob, datatypes
from drivers.canopen import sdo_codec as s
from drivers.canopen.datatypes import DataType
from drivers.canopen.eds import Dictionary, ObjectInfo
from drivers.canopen.objects import ObjectKey
from drivers.canopen.pdo import MappedObject, unpack_mapping_value

Value = int | float | str | bytes | bool

#: The data types the store can serve: the fixed-size ones and the strings and domains.
_SERVED = frozenset(DataType)


def type_zero(data_type: int) -> Value:
    """The zero of a data type: 0, 0.0, False, an empty string or an empty domain."""
    if data_type in (DataType.REAL32, DataType.REAL64):
        return 0.0
    if data_type == DataType.BOOLEAN:
        return False
    if data_type == DataType.VISIBLE_STRING:
        return ""
    if data_type in (DataType.OCTET_STRING, DataType.DOMAIN):
        return b""
    return 0


def is_pdo_comm(index: int) -> bool:
    return 0x1400 <= index <= 0x15FF or 0x1800 <= index <= 0x19FF


def is_pdo_map(index: int) -> bool:
    return 0x1600 <= index <= 0x17FF or 0x1A00 <= index <= 0x1BFF


class ObjectStore:
    """Typed values of one node's objects, served over SDO (implements the ``ObjectStore``
    protocol of :mod:`sim_target.sdo_server`).

    Values start from the EDS defaults, with ``factory`` over them (what the drive was set up
    with: :mod:`sim_target.factory`); an object whose default the EDS does not give (or the
    loader could not use) starts as its type's zero (:attr:`zero_defaults` lists them).
    ``internal``: process values the drive's logic keeps even where the EDS lacks the object
    (setpoints, actual values): they start as 0 and are invisible over SDO and PDO. Writes are
    checked as a drive checks them (CiA 301):
    access type, exact size, the EDS value range, and the PDO rules of §7.5.2.35/36: a PDO's
    mapping may only change while the PDO is disabled (COB-ID bit 31 set) and its count is 0,
    every entry must exist and be mappable, and the mapped length must fit the frame (8 bytes
    classic, 64 CAN FD).

    :attr:`generation` counts the writes made through the store (SDO, item assignment, reset);
    :attr:`values` is the raw dictionary, for the drive's per-cycle values (actual values,
    statusword, RPDO setpoints), written without counting. See
    docs/virtual-drive-parameter-cache.md.
    """

    def __init__(self, dictionary: Dictionary, *, fd: bool,
                 factory: Mapping[ObjectKey, Value] | None = None,
                 internal: Iterable[ObjectKey] = ()) -> None:
        self.dictionary = dictionary
        self.fd = fd
        factory = factory or {}
        defaults: dict[ObjectKey, Value] = {}
        zeros = []
        for key, info in dictionary.items():
            if key in factory:
                defaults[key] = factory[key]
            elif info.default is not None:
                defaults[key] = info.default
            else:
                defaults[key] = type_zero(info.data_type)
                zeros.append(key)
        defaults.update((key, 0) for key in internal if key not in dictionary)
        self._defaults = defaults
        self._communication = {k: v for k, v in defaults.items() if 0x1000 <= k[0] <= 0x1FFF}
        #: the objects that start as their type's zero: the EDS gives no usable DefaultValue
        self.zero_defaults = tuple(zeros)
        self.values: dict[ObjectKey, Value] = {}
        #: writes through the store so far; compare to keep values derived from the objects
        self.generation = 0
        #: hooks of the drive: a check before a write (raises SdoAbort) and a notice after it
        self.before_write: Callable[[ObjectKey, Value], None] = lambda key, value: None
        self.on_write: Callable[[ObjectKey], None] = lambda key: None
        self.reset()

    def reset(self, communication_only: bool = False) -> None:
        """Restore the defaults (all, or only the communication area 0x1000..0x1FFF)."""
        self.values.update(self._communication if communication_only else self._defaults)
        self.generation += 1

    def __getitem__(self, key: ObjectKey) -> Value:
        return self.values[key]

    def __setitem__(self, key: ObjectKey, value: Value) -> None:
        """Set a value without access checks (the drive's own: error code, error register)."""
        self.values[key] = value
        self.generation += 1

    def get_int(self, key: ObjectKey) -> int:
        value = self.values[key]
        assert isinstance(value, int)
        return value

    # -- SDO --------------------------------------------------------------------------------
    def _info(self, index: int, subindex: int) -> ObjectInfo:
        info = self.dictionary.get((index, subindex))
        if info is None:
            exists = any(k[0] == index for k in self.dictionary)
            raise s.SdoAbort(s.ABORT_SUBINDEX_DOES_NOT_EXIST if exists
                             else s.ABORT_OBJECT_DOES_NOT_EXIST)
        if info.data_type not in _SERVED:  # a type the drive cannot encode (e.g. INTEGER24)
            raise s.SdoAbort(s.ABORT_UNSUPPORTED_ACCESS)
        return info

    def sdo_read(self, index: int, subindex: int) -> bytes:
        info = self._info(index, subindex)
        if not info.readable:
            raise s.SdoAbort(s.ABORT_WRITE_ONLY)
        return datatypes.encode(info.data_type, self.values[(index, subindex)])

    def sdo_write(self, index: int, subindex: int, data: bytes) -> None:
        info = self._info(index, subindex)
        if not info.writable:
            raise s.SdoAbort(s.ABORT_READ_ONLY)
        if datatypes.is_fixed_size(info.data_type):
            size = datatypes.size_of(info.data_type)
            if len(data) != size:
                raise s.SdoAbort(s.ABORT_LENGTH_TOO_HIGH if len(data) > size
                                 else s.ABORT_LENGTH_TOO_LOW)
        value = datatypes.decode(info.data_type, data)
        if isinstance(value, int | float) and not isinstance(value, bool):
            if info.low is not None and value < info.low:
                raise s.SdoAbort(s.ABORT_VALUE_TOO_LOW)
            if info.high is not None and value > info.high:
                raise s.SdoAbort(s.ABORT_VALUE_TOO_HIGH)
        key = (index, subindex)
        if is_pdo_comm(index):
            self._check_pdo_comm(key, value)
        elif is_pdo_map(index):
            self._check_pdo_map(key, value)
        self.before_write(key, value)
        self.values[key] = value
        self.generation += 1
        self.on_write(key)

    # -- PDO rules ----------------------------------------------------------------------------
    def pdo_enabled(self, comm_index: int) -> bool:
        return not self.get_int((comm_index, 1)) & cob.COB_ID_INVALID

    def _check_pdo_comm(self, key: ObjectKey, value: Value) -> None:
        assert isinstance(value, int)
        if key[1] == 1:
            valid_now = self.pdo_enabled(key[0])
            if valid_now and not value & cob.COB_ID_INVALID \
                    and (value & cob.COB_ID_MASK) != (self.get_int(key) & cob.COB_ID_MASK):
                # CiA 301: the COB-ID of a valid PDO cannot be changed; disable it first.
                raise s.SdoAbort(s.ABORT_INVALID_VALUE)
            if value & (1 << 29):  # 29-bit ids are not supported by this drive
                raise s.SdoAbort(s.ABORT_INVALID_VALUE)
            if not value & cob.COB_ID_INVALID:
                self._check_mapping_fits(key[0] + 0x200, self.get_int((key[0] + 0x200, 0)))
        elif key[1] == 2 and not (value <= 240 or value >= 254):
            raise s.SdoAbort(s.ABORT_INVALID_VALUE)

    def _check_pdo_map(self, key: ObjectKey, value: Value) -> None:
        assert isinstance(value, int)
        comm = key[0] - 0x200
        if self.pdo_enabled(comm):
            raise s.SdoAbort(s.ABORT_DEVICE_STATE)
        if key[1] == 0:
            self._check_mapping_fits(key[0], value)
        elif self.get_int((key[0], 0)) != 0:
            raise s.SdoAbort(s.ABORT_DEVICE_STATE)

    def static_mapping(self, map_index: int) -> bool:
        """The mapping is the drive's own: its count (sub 0) is read-only in the EDS."""
        info = self.dictionary.get((map_index, 0))
        return info is not None and not info.writable

    def mapping(self, map_index: int, count: int | None = None) -> list[MappedObject]:
        """The mapped objects of a mapping parameter (0x1600.. / 0x1A00..). A static mapping
        maps what it says: its objects' PDOMapping and access flags are not asked."""
        if count is None:
            count = self.get_int((map_index, 0))
        static = self.static_mapping(map_index)
        out = []
        for sub in range(1, count + 1):
            raw = self.values.get((map_index, sub))
            if not isinstance(raw, int):
                raise s.SdoAbort(s.ABORT_SUBINDEX_DOES_NOT_EXIST)
            key, bits = unpack_mapping_value(raw)
            out.append(self._mapped(key, bits, is_rx=map_index < 0x1A00, static=static))
        return out

    def _mapped(self, key: ObjectKey, bits: int, *, is_rx: bool,
                static: bool = False) -> MappedObject:
        if key[0] in datatypes.DUMMY_INDICES:
            if not is_rx:
                raise s.SdoAbort(s.ABORT_CANNOT_MAP)
            dummy = MappedObject.dummy(key[0])
            if dummy.size * 8 != bits:
                raise s.SdoAbort(s.ABORT_CANNOT_MAP)
            return dummy
        info = self.dictionary.get(key)
        if info is None:
            raise s.SdoAbort(s.ABORT_OBJECT_DOES_NOT_EXIST)
        ok_access = static or (info.pdo_mappable and (info.writable if is_rx else info.readable))
        if not ok_access or not datatypes.is_fixed_size(info.data_type):
            raise s.SdoAbort(s.ABORT_CANNOT_MAP)
        entry = MappedObject(key, info.data_type)
        if entry.size * 8 != bits:
            raise s.SdoAbort(s.ABORT_CANNOT_MAP)
        return entry

    def _check_mapping_fits(self, map_index: int, count: int) -> None:
        capacity = sum(1 for k in self.dictionary if k[0] == map_index and k[1] > 0)
        if count > capacity:
            raise s.SdoAbort(s.ABORT_VALUE_TOO_HIGH)
        length = sum(e.size for e in self.mapping(map_index, count))
        if length > (64 if self.fd else 8):
            raise s.SdoAbort(s.ABORT_MAP_LENGTH)
