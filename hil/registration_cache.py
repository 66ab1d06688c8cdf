"""Registrations kept between sessions, by the cell they were measured in.

An embedded cell (its cabinet, plant profile and robot description) never moves: its
registration is measured once by ``hil tracker register`` and reused, as a rig's file is,
until it is older than the sessions' age limit or the cell's files change (the key says).
The folder is ``$HIL_CACHE_DIR``, else ``$XDG_CACHE_HOME/hil-bridge``, else
``~/.cache/hil-bridge``; its ``registrations/`` holds one ``KEY.toml`` per cell.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Iterable
from pathlib import Path

from drivers.errors import ConfigError
from hil.registration_file import read_registration


def cache_dir() -> Path:
    """Where the cached registrations are (the folder may not exist yet)."""
    root = os.environ.get("HIL_CACHE_DIR")
    if root:
        return Path(root) / "registrations"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "hil-bridge" / "registrations"


def cell_key(parts: Iterable[bytes]) -> str:
    """A key for the cell made of ``parts`` (file contents, settings): 16 hex digits of their
    SHA-256."""
    digest = hashlib.sha256()
    for part in parts:
        digest.update(len(part).to_bytes(8, "little"))
        digest.update(part)
    return digest.hexdigest()[:16]


def cached_registration(key: str, measure: Callable[[Path], None], *, max_age_s: float,
                        say: Callable[[str], None]) -> Path:
    """The cached registration of cell ``key``, or ``measure(path)`` writes a new one there
    (written aside and renamed, so that an interrupted measurement leaves no file). A cached
    file that no longer reads, or is older than ``max_age_s``, is measured again."""
    folder = cache_dir()
    path = folder / f"{key}.toml"
    if path.is_file():
        try:
            record = read_registration(path)
        except ConfigError as exc:
            say(f"registration cache: {path} is unreadable ({exc}); measuring it again")
        else:
            if record.age_s() <= max_age_s:
                return path
            say(f"registration cache: {path} is {record.age_s() / 86400:.1f} days old; "
                "measuring it again")
    folder.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f"{key}.{os.getpid()}.partial")
    try:
        measure(partial)
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)
    return path
