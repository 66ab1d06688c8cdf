"""Object dictionaries from EDS files (CiA 306), read with the ``canopen`` package.

Only the import is borrowed: the result is flattened to :class:`ObjectInfo` entries keyed by
(index, subindex) that both the master (data types for PDO codecs, commissioning) and the virtual
drive (its object store) use. What real files get wrong is a warning, not a refusal, unless the
session relies on the object (docs/eds-tolerant-loading.md).
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass
from pathlib import Path

import canopen.objectdictionary as cod

from drivers.canopen.objects import ObjectKey
from drivers.errors import ConfigError


@dataclass(frozen=True)
class ObjectInfo:
    """One object of an EDS. ``quirk``: what is wrong with its entry, if anything (read as a
    warning: it matters only where the session relies on it); ``usable``: False when the entry
    cannot be used at all (its DataType), in which case :func:`lookup` refuses it."""

    key: ObjectKey
    name: str
    data_type: int
    access: str  # ro, wo, rw, rwr, rww, const
    pdo_mappable: bool
    default: int | float | str | bytes | None
    low: int | float | None = None
    high: int | float | None = None
    quirk: str | None = None
    usable: bool = True

    @property
    def readable(self) -> bool:
        return "r" in self.access or self.access == "const"

    @property
    def writable(self) -> bool:
        return "w" in self.access


class Dictionary(dict[ObjectKey, ObjectInfo]):
    """Flattened object dictionary; ``source`` is the EDS file it was read from (for messages),
    ``warnings`` what is odd in it (one line each, naming the object and the file)."""

    def __init__(self, source: str = "") -> None:
        super().__init__()
        self.source = source
        self.warnings: list[str] = []


#: Sizes in bits of the signed integer types (a hex DefaultValue above the signed range is the
#: two's complement its writer meant: 0xFFFF of an INTEGER16 is −1).
_SIGNED_BITS = {0x02: 8, 0x03: 16, 0x04: 32, 0x15: 64}


@functools.lru_cache(maxsize=32)
def _load(path: str, node_id: int, version: tuple[int, int]) -> Dictionary:
    try:
        with warnings.catch_warnings():  # the importer's own warnings: ours say more
            warnings.simplefilter("ignore")
            od = cod.import_od(path, node_id)
    except FileNotFoundError:
        raise ConfigError(f"{path}: EDS file not found") from None
    except Exception as exc:  # the importer raises many kinds; name the file and cause
        raise ConfigError(f"{path}: cannot read EDS: {exc}") from exc
    result = Dictionary(path)
    for obj in od.values():
        members = [obj] if isinstance(obj, cod.ODVariable) else list(obj.values())
        for var in members:
            where = f"{path}: object 0x{var.index:04X}:{var.subindex:02X} ({var.qualname})"
            if var.data_type is None:
                result.warnings.append(f"{where} has no DataType: it cannot be used")
                continue
            default, quirk = _default(var)
            usable = not (var.data_type == 0x0F and quirk is not None)
            if quirk is not None:
                result.warnings.append(f"{where}: {quirk}")
            if isinstance(default, bytes) and var.data_type == 0x09:
                default = default.decode("ascii", errors="replace")
            result[(var.index, var.subindex)] = ObjectInfo(
                (var.index, var.subindex), var.qualname, var.data_type, var.access_type,
                bool(var.pdo_mappable), default, var.min, var.max,
                None if quirk is None else f"{where}: {quirk}", usable)
    return result


def _default(var: cod.ODVariable) -> tuple[int | float | str | bytes | None, str | None]:
    """The DefaultValue, and what is wrong with it: one the importer could not parse (the
    drive would start from something else) or outside the object's LowLimit..HighLimit is
    None; a signed one written as its two's complement is taken as such (and noted)."""
    raw = getattr(var, "default_raw", None)
    value = var.default
    if value is None and isinstance(raw, str) and raw.strip():
        hint = " (an unknown DataType is read as DOMAIN)" if var.data_type == 0x0F else ""
        return None, (f"DefaultValue = {raw!r} is not a value of DataType "
                      f"0x{var.data_type:04X}{hint}")
    note = None
    bits = _SIGNED_BITS.get(var.data_type or 0)
    if bits is not None and isinstance(value, int) and 2**(bits - 1) <= value < 2**bits:
        value -= 2**bits
        note = f"DefaultValue = {raw} read as {value} (two's complement of a signed type)"
    if isinstance(value, int | float) and not isinstance(value, bool):
        low, high = var.min, var.max
        if (low is not None and value < low) or (high is not None and value > high):
            return None, (f"DefaultValue = {raw} is outside LowLimit..HighLimit = "
                          f"{low}..{high}")
    return value, note


def load_dictionary(path: str | Path, node_id: int) -> Dictionary:
    """Flattened object dictionary of ``path`` for ``node_id`` ($NODEID resolved). Cached for
    as long as the file stays as it is (its modification time and size)."""
    try:
        stat = Path(path).stat()
    except OSError:
        raise ConfigError(f"{path}: EDS file not found") from None
    return _load(str(path), node_id, (stat.st_mtime_ns, stat.st_size))


def lookup(dictionary: Dictionary, key: ObjectKey, where: str) -> ObjectInfo:
    """The object a session relies on: ConfigError naming the object, the file and the reason
    if the EDS has not got it or its entry cannot be used."""
    try:
        info = dictionary[key]
    except KeyError:
        source = getattr(dictionary, "source", "")
        raise ConfigError(f"{where}: object 0x{key[0]:04X}:{key[1]:02X} is not in the drive's "
                          f"EDS{f' {source}' if source else ''}") from None
    if not info.usable:
        raise ConfigError(f"{where}: {info.quirk}")
    return info
