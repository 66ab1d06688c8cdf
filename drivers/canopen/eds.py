"""Object dictionaries from EDS files (CiA 306), read with the ``canopen`` package.

Only the import is borrowed: the result is flattened to :class:`ObjectInfo` entries keyed by
(index, subindex) that both the master (data types for PDO codecs, commissioning) and the virtual
drive (its object store) use.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import canopen.objectdictionary as cod

from drivers.canopen.objects import ObjectKey
from drivers.errors import ConfigError


@dataclass(frozen=True)
class ObjectInfo:
    key: ObjectKey
    name: str
    data_type: int
    access: str  # ro, wo, rw, rwr, rww, const
    pdo_mappable: bool
    default: int | float | str | bytes | None
    low: int | float | None = None
    high: int | float | None = None

    @property
    def readable(self) -> bool:
        return "r" in self.access or self.access == "const"

    @property
    def writable(self) -> bool:
        return "w" in self.access


class Dictionary(dict[ObjectKey, ObjectInfo]):
    """Flattened object dictionary; ``source`` is the EDS file it was read from (for messages)."""

    def __init__(self, source: str = "") -> None:
        super().__init__()
        self.source = source


@functools.lru_cache(maxsize=32)
def _load(path: str, node_id: int) -> Dictionary:
    try:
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
                raise ConfigError(f"{where} has no DataType")
            _check_default(var, where)
            default = var.default
            if isinstance(default, bytes) and var.data_type == 0x09:
                default = default.decode("ascii", errors="replace")
            result[(var.index, var.subindex)] = ObjectInfo(
                (var.index, var.subindex), var.qualname, var.data_type, var.access_type,
                bool(var.pdo_mappable), default, var.min, var.max)
    return result


def _check_default(var: cod.ODVariable, where: str) -> None:
    """The importer drops a DefaultValue it cannot parse (the drive would start from 0): refuse
    it, and a numeric default outside the object's LowLimit..HighLimit."""
    raw = getattr(var, "default_raw", None)
    if var.default is None and isinstance(raw, str) and raw.strip():
        hint = " (an unknown DataType is read as DOMAIN)" if var.data_type == 0x0F else ""
        raise ConfigError(f"{where}: DefaultValue = {raw!r} is not a value of DataType "
                          f"0x{var.data_type:04X}{hint}")
    value = var.default
    if isinstance(value, int | float) and not isinstance(value, bool):
        low, high = var.min, var.max
        if (low is not None and value < low) or (high is not None and value > high):
            raise ConfigError(f"{where}: DefaultValue = {raw} is outside LowLimit..HighLimit "
                              f"= {low}..{high}")


def load_dictionary(path: str | Path, node_id: int) -> Dictionary:
    """Flattened object dictionary of ``path`` for ``node_id`` ($NODEID resolved). Cached."""
    return _load(str(path), node_id)


def lookup(dictionary: Dictionary, key: ObjectKey, where: str) -> ObjectInfo:
    try:
        return dictionary[key]
    except KeyError:
        source = getattr(dictionary, "source", "")
        raise ConfigError(f"{where}: object 0x{key[0]:04X}:{key[1]:02X} is not in the drive's "
                          f"EDS{f' {source}' if source else ''}") from None
