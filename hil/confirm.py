"""Nothing external moves unconfirmed: say what will move, and ask (or take ``--yes``).

The command line calls :func:`confirm` for an external cabinet after every check and before the
master is built: a refusal leaves nothing sent. The embedded cabinet moves nothing real and is
never asked about. Design notes: docs/external-confirmation.md.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from drivers.cabinet import CabinetConfig
from drivers.errors import ConfigError


class NotConfirmed(ConfigError):
    """The motion was not confirmed; nothing was sent to the cabinet."""


def cabinet_line(cabinet: CabinetConfig, *, realtime: bool) -> str:
    """The cabinet in words: its file, bus, nodes and how SYNC is paced."""
    bus = cabinet.bus
    nodes = ", ".join(f"{a.node_id} ({a.name})" for a in cabinet.axes)
    clock = (f"SYNC every {bus.cycle_time * 1e3:g} ms on the wall clock" if realtime else
             "lock-step (SYNC only when the drives answered: for 'hil sim-target --clock sync')")
    return (f"cabinet {cabinet.source or '(built in code)'} on {bus.interface}:{bus.channel}, "
            f"nodes {nodes}; {clock}")


def confirm(command: str, cabinet: CabinetConfig, motion: Sequence[str], *, realtime: bool,
            yes: bool, interactive: bool, ask: Callable[[str], str] | None = None,
            say: Callable[[str], None] = print) -> None:
    """Confirm that ``command`` may move ``cabinet`` as ``motion`` (lines) says.

    ``yes``: confirmed beforehand (``--yes``; the motion is still said). Else the user is asked
    on the terminal (``interactive``: stdin is one; ``ask``, default :func:`input`, asks) and
    must answer y or yes.

    Raises:
        NotConfirmed: not confirmed, or no terminal to ask on and no ``--yes`` (one line).
    """
    if not yes and not interactive:
        where = f"{cabinet.source} " if cabinet.source else ""
        raise NotConfirmed(f"not confirmed: {command} moves the external cabinet {where}"
                           f"({cabinet.bus.interface}:{cabinet.bus.channel}) and stdin is not "
                           "a terminal to ask on: pass --yes to confirm (nothing was sent)")
    say(f"{command} will move an external cabinet:")
    say(f"  {cabinet_line(cabinet, realtime=realtime)}")
    for line in motion:
        say(f"  {line}")
    if yes:
        say("confirmed by --yes")
        return
    try:
        answer = (ask or input)("Move it? [y/N] ")
    except EOFError:
        answer = ""
    if answer.strip().lower() not in ("y", "yes"):
        raise NotConfirmed("not confirmed: nothing was sent to the cabinet")
