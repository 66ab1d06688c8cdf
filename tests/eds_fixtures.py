"""Small EDS fixtures, each the shipped virtual drive's EDS with one quirk of a real drive's
(the public files themselves stay in ../shared/eds and are never copied here)."""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from pathlib import Path

SHIPPED = Path(__file__).resolve().parents[1] / "drivers" / "canopen" / "eds" / \
    "hil_virtual_drive.eds"

_SECTION = re.compile(r"^\[([^\]]+)\]\s*$", re.M)


def _sections(text: str) -> list[tuple[str, str]]:
    """(name, body) of every section, in order; the text before the first is named ''."""
    out, last, name = [], 0, ""
    for match in _SECTION.finditer(text):
        out.append((name, text[last:match.start()]))
        name, last = match.group(1), match.end()
    out.append((name, text[last:]))
    return out


def eds(*, drop: Iterable[int] = (), edit: Mapping[str, Mapping[str, str]] | None = None,
        dummies: bool = True, base: str | None = None) -> str:
    """The shipped EDS without the objects ``drop`` (indices), with the keys of ``edit``
    (section name, e.g. ``"1A00sub0"`` → {key: value}) set, and without [DummyUsage] dummies
    if not ``dummies``."""
    dropped = {f"{i:04X}" for i in drop}
    edit = {k.upper(): v for k, v in (edit or {}).items()}
    parts = []
    for name, body in _sections(base if base is not None else SHIPPED.read_text()):
        if name[:4].upper() in dropped and (len(name) == 4 or name[4:7].lower() == "sub"):
            continue
        if name.upper() in edit:
            lines = body.strip("\n").splitlines()
            keys = {line.split("=", 1)[0]: i for i, line in enumerate(lines) if "=" in line}
            for key, value in edit[name.upper()].items():
                if key in keys:
                    lines[keys[key]] = f"{key}={value}"
                else:
                    lines.append(f"{key}={value}")
            body = "\n" + "\n".join(lines) + "\n\n"
        if name == "DummyUsage" and not dummies:
            body = "\n" + "\n".join(f"Dummy000{i}=0" for i in range(1, 8)) + "\n\n"
        if name in ("OptionalObjects", "MandatoryObjects", "ManufacturerObjects"):
            body = "".join(line + "\n" for line in body.splitlines()
                           if not any(line.upper().endswith(f"=0X{d}") for d in dropped))
        parts.append(body if name == "" else f"[{name}]{body}")
    return "".join(parts)


def cabinet(folder: Path, eds_text: str, *, axis: str = "", bus: str = "",
            top: str = "") -> Path:
    """A one-axis cabinet file in ``folder`` whose drive's EDS is ``eds_text``: the shipped
    virtual drive's units written by the master, CSP; ``axis``/``bus`` add keys."""
    (folder / "drive.eds").write_text(eds_text)
    path = folder / "cabinet.toml"
    path.write_text(f'{top}\n[bus]\ninterface = "virtual"\nchannel = "fixture"\nfd = true\n'
                    f'data_bitrate = 5_000_000\nrpdo_layout = "per-axis"\n{bus}\n'
                    f'[[axis]]\nname = "J1"\nnode_id = 1\neds = "drive.eds"\n'
                    f'gear_ratio = 100.0\nwrite_units = true\n{axis}\n')
    return path
