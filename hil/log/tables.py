"""Learned ILC tables out of a session log: the attachments ``ilc_table_trialN.npz``."""

from __future__ import annotations

import re
from pathlib import Path

from drivers.errors import ConfigError

_NAME = re.compile(r"ilc_table_trial(\d+)\.npz")


def last_table(path: str | Path) -> tuple[str, bytes]:
    """(name, .npz bytes) of the table after the last trial of the session in ``path``.

    Raises:
        ConfigError: not a readable MCAP file, or a session log without any table.
    """
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    best: tuple[int, str, bytes] | None = None
    try:
        with open(path, "rb") as f:
            for attachment in make_reader(f).iter_attachments():
                match = _NAME.fullmatch(attachment.name)
                if match and (best is None or int(match[1]) >= best[0]):
                    best = (int(match[1]), attachment.name, bytes(attachment.data))
    except (OSError, McapError, ValueError) as exc:
        raise ConfigError(f"{path}: not a readable session log: {exc}") from exc
    if best is None:
        raise ConfigError(f"{path}: the session log holds no ILC table (no attachment "
                          "ilc_table_trialN.npz)")
    return best[1], best[2]
