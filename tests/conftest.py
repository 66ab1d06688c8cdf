"""Shared fixtures: cabinets built in code, an embedded lock-step session, bus sniffers."""

from __future__ import annotations

import os
import shutil
import socket
import tempfile
import tomllib
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import pytest

from drivers.cabinet import CabinetConfig
from drivers.cabinet_file import parse_cabinet
from drivers.canopen.master import Master
from sim_target.cabinet import VirtualCabinet


def pytest_configure(config: pytest.Config) -> None:
    """The run's own registration cache (HIL_CACHE_DIR, also for the subprocesses the tests
    start): every embedded cell is registered once per run, as on a fresh machine, unless the
    caller points HIL_CACHE_DIR somewhere already."""
    if not os.environ.get("HIL_CACHE_DIR"):
        folder = tempfile.mkdtemp(prefix="hil-test-cache-")
        os.environ["HIL_CACHE_DIR"] = folder
        config.add_cleanup(lambda: shutil.rmtree(folder, ignore_errors=True))


def registration_of(cabinet: CabinetConfig, profile: str | None = None) -> Path:
    """The registration of ``cabinet``'s embedded cell (plant ``profile``), from the run's
    cache (measured there first)."""
    from hil.embedded import embedded_registration

    return embedded_registration(cabinet, profile=profile, say=lambda _: None)


def synthetic_registration(folder: Path, *, sender_id: int = 1, days_old: float = 0.0) -> Path:
    """A registration file solved from noiseless synthetic measurements of a tracker 3 m from
    the base (turned 30°) on the nominal kinematics: a valid file for tests that only need one
    (the command line's checks), without measuring a cell."""
    from datetime import UTC, datetime, timedelta

    import numpy as np

    from hil.model.description import load_robot
    from hil.nominal import NominalModel
    from hil.registration import default_poses, register
    from hil.registration_file import RegistrationFile, write_registration

    robot = load_robot()
    model = NominalModel(robot)
    c, s = np.cos(np.radians(30.0)), np.sin(np.radians(30.0))
    rotation, translation = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]), \
        np.array([-2.5, 0.2, -0.5])
    poses = default_poses()
    measured = [rotation @ model.fk(q)[0] + translation for q in poses]
    reg = register(model, poses, measured)
    path = folder / f"registration-{sender_id}.toml"
    write_registration(path, RegistrationFile(reg, f"sender_id {sender_id}",
                                              datetime.now(UTC) - timedelta(days=days_old),
                                              robot.name))
    return path


def env_timeouts() -> dict[str, Any]:
    """A [timeouts] table from the file named by HIL_CABINET_TIMEOUTS (the vcan guest's
    generous protocol timeouts, tools/vcan_guest.toml), else none."""
    path = os.environ.get("HIL_CABINET_TIMEOUTS")
    if not path:
        return {}
    with open(path, "rb") as fh:
        return dict(tomllib.load(fh).get("timeouts", {}))


def unique_channel() -> str:
    return f"test-{uuid.uuid4().hex[:10]}"


def make_cabinet(n_axes: int = 2, *, mode: str = "csp", fd: bool = True,
                 cycle_time: float = 0.001, layout: str | None = None,
                 axis: dict[str, Any] | None = None, extra: dict[str, Any] | None = None,
                 channel: str | None = None) -> CabinetConfig:
    """A cabinet on a fresh in-process virtual channel, validated like a file."""
    bus: dict[str, Any] = {"interface": "virtual", "channel": channel or unique_channel(),
                           "bitrate": 1_000_000, "fd": fd, "cycle_time": cycle_time}
    if fd:
        bus["data_bitrate"] = 5_000_000
    bus["rpdo_layout"] = layout or ("shared" if fd else "per-axis")
    axes = [{"name": f"J{i + 1}", "node_id": i + 1, "gear_ratio": 100.0, "inertia": 1.0,
             "position_limits": [-3.0, 3.0], "velocity_limit": 5.0, **(axis or {})}
            for i in range(n_axes)]
    # the virtual drive is parameterised by the master (its EDS defaults are one gear for all)
    raw: dict[str, Any] = {"bus": bus, "defaults": {"mode": mode, "write_units": True},
                           "axis": axes, **(extra or {})}
    return parse_cabinet(raw)


@dataclass
class Session:
    cabinet: CabinetConfig
    sim: VirtualCabinet
    master: Master
    sniffer: can.BusABC  # sees every frame on the channel

    def sniffed(self) -> list[can.Message]:
        out = []
        while (msg := self.sniffer.recv(0)) is not None:
            out.append(msg)
        return out


def open_session(cabinet: CabinetConfig, *, activate: bool = True,
                 start_positions: list[float] | None = None) -> Session:
    sniffer = can.Bus(interface="virtual", channel=cabinet.bus.channel,
                      receive_own_messages=False)
    sim = VirtualCabinet(cabinet, clock="sync", start_positions=start_positions).start()
    master = Master(cabinet)
    if activate:
        master.configure()
        master.activate()
    return Session(cabinet, sim, master, sniffer)


def close_session(session: Session) -> None:
    session.master.shutdown()
    session.sim.shutdown()
    session.sniffer.shutdown()
    assert session.sim.error is None, f"cabinet thread failed: {session.sim.error!r}"


@pytest.fixture
def tx() -> Iterator[socket.socket]:
    """A UDP socket bound to loopback (any port): the sender of a receiver test."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    yield sock
    sock.close()


@pytest.fixture
def session() -> Iterator[Session]:
    s = open_session(make_cabinet(2))
    yield s
    close_session(s)
