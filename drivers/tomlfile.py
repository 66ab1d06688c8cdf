"""Reading configuration files: TOML once at the edge, errors that name the file."""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from drivers.errors import ConfigError


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """The parsed file; ConfigError "<path>: <what> not found" or "<path>: not valid TOML"."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: {what} not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: {what} is a directory, not a file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def numbers(value: Any, count: int, where: str) -> tuple[float, ...]:
    """A list of ``count`` finite numbers from a file; ConfigError naming ``where`` otherwise."""
    if (not isinstance(value, list) or len(value) != count
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)):
        raise ConfigError(f"{where} must be a list of {count} numbers, got {value!r}")
    out = tuple(float(v) for v in value)
    if not all(math.isfinite(v) for v in out):
        raise ConfigError(f"{where} must be finite, got {value!r}")
    return out


def only_keys(raw: Mapping[str, Any], allowed: Iterable[str], where: str) -> None:
    """ConfigError "<where>: unknown key 'k'; allowed: ..." if ``raw`` has a key not allowed."""
    allowed = set(allowed)
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}; allowed: "
                          f"{', '.join(sorted(allowed))}")
