"""The fieldbus on Linux SocketCAN: vcan0 (CAN FD, mtu 72) and vcan1 (classical CAN).

These tests carry the ``vcan`` marker. They run where the kernel has vcan and both interfaces
exist (on this project's CI machine: inside the virtual machine that ``tools/vcan_tests.py``
boots) and skip with the reason elsewhere. Protocol timeouts come from the file named by
``HIL_CABINET_TIMEOUTS`` (``tools/vcan_guest.toml`` in the guest, where code runs many times
slower), never from changed defaults; nothing here measures time.

socketcan options the code offers and where they are exercised:
- CAN FD with bit-rate switching: the FD session and the frame check on vcan0;
- kernel receive timestamps (SO_TIMESTAMPNS) reaching the cyclic exchange: ``stamps``;
- kernel filters (``[bus] filter = true``): only the cabinet's frames reach the master;
- error frames (python-can's ``ignore_rx_error_frames``, off by default, so error frames are
  received and counted in ``BusCounters.error_frames``): untested here, since vcan has no CAN
  controller and cannot produce them; ``local_loopback`` / ``receive_own_messages`` keep
  python-can's defaults (on / off) and are not configured by the project.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import can
import pytest

from drivers.cabinet import CabinetConfig
from drivers.canopen.cia402 import State
from drivers.canopen.datatypes import DataType
from tests.conftest import close_session, env_timeouts, make_cabinet, open_session

pytestmark = pytest.mark.vcan

FD_CHANNEL, CLASSIC_CHANNEL = "vcan0", "vcan1"
ROOT = Path(__file__).resolve().parents[1]


def _mtu(name: str) -> int | None:
    path = Path("/sys/class/net") / name / "mtu"
    if not hasattr(socket, "AF_CAN") or not path.exists():
        return None
    return int(path.read_text())


def _require(name: str, fd: bool) -> None:
    mtu = _mtu(name)
    if mtu is None:
        pytest.skip(f"no SocketCAN interface {name} (kernel without CAN or interface not "
                    "created; see tools/vcan_tests.py)")
    if fd and mtu < 72:
        pytest.skip(f"{name} has mtu {mtu}; CAN FD needs mtu 72")


def _cabinet(fd: bool, n_axes: int = 2, **kwargs: Any) -> CabinetConfig:
    name = FD_CHANNEL if fd else CLASSIC_CHANNEL
    _require(name, fd)
    extra = {"timeouts": env_timeouts(), **kwargs.pop("extra", {})}
    cabinet = make_cabinet(n_axes, fd=fd, cycle_time=0.001 if fd else 0.004, extra=extra,
                           **kwargs)
    return replace(cabinet, bus=replace(cabinet.bus, interface="socketcan", channel=name))


def test_sdo_expedited_and_segmented_over_socketcan() -> None:
    s = open_session(_cabinet(False), activate=False)
    try:
        s.master.configure()  # reset, boot-up, identify, commission: all over SDO
        client = s.master.sdo[1]
        assert client.read(0x1008, 0, DataType.VISIBLE_STRING) == \
            "hil-bridge virtual CiA 402 drive"  # segmented upload (32 bytes)
        client.write(0x6060, 0, DataType.INTEGER8, 9)  # expedited download
        assert client.read(0x6060, 0, DataType.INTEGER8) == 9
        assert client.read(0x1018, 4, DataType.UNSIGNED32) == 0x5E000001
    finally:
        close_session(s)


def test_cia402_enable_disable_fault_reset_over_socketcan() -> None:
    s = open_session(_cabinet(False))
    try:
        m = s.master
        m.enable_all()
        assert [d.state for d in s.sim.drives] == [State.OPERATION_ENABLED] * 2
        s.sim.inject(lambda c: c.drives[0].raise_fault(0x2310, "over-current"))
        faults = []
        for _ in range(200):
            faults += m.collect().faults
            m.send()
            if faults and s.sim.drives[0].state == State.FAULT:
                break
        assert faults and "0x2310" in str(faults[0]) and faults[0].node_id == 1
        m.proxies[0].fault_reset()
        m.run_until(lambda: m.proxies[0].state == State.SWITCH_ON_DISABLED, 200, "reset")
        m.enable_all()
        m.disable_all()
        assert [d.state for d in s.sim.drives] == [State.SWITCH_ON_DISABLED] * 2
    finally:
        close_session(s)


def test_heartbeat_loss_detected_over_socketcan() -> None:
    s = open_session(_cabinet(False))
    try:
        m = s.master
        m.enable_all()
        m.sdo[2].write(0x1017, 0, DataType.UNSIGNED16, 0)  # node 2 stops its heartbeat
        period = s.cabinet.bus.cycle_time
        limit = round((s.cabinet.timeouts.heartbeat_consumer + 2 *
                       s.cabinet.timeouts.heartbeat_producer) / period) + 10
        lost = []
        for _ in range(limit):
            lost += m.collect().lost_nodes
            if lost:
                break
            m.send()
        assert lost == [2]
    finally:
        close_session(s)


def test_fd_session_frames_and_kernel_timestamps_on_vcan0() -> None:
    s = open_session(_cabinet(True))
    try:
        m = s.master
        m.enable_all()
        q0 = m.positions()
        before = time.time()
        for _ in range(30):
            m.collect()
            m.set_targets([q0[0] + 0.02, q0[1] - 0.02])
            m.send()
        m.collect()
        assert m.positions() == pytest.approx([q0[0] + 0.02, q0[1] - 0.02], abs=1e-5)
        assert m.exchange is not None and m.exchange.missing_total == 0
        # the kernel stamped each TPDO on reception (wall clock), before python read it
        stamps = m.exchange.stamps
        assert set(stamps) == {0x181, 0x182}
        assert all(before < t <= time.time() for t in stamps.values())
        probe = can.Bus(interface="socketcan", channel=FD_CHANNEL, fd=True)
        try:
            sender = can.Bus(interface="socketcan", channel=FD_CHANNEL, fd=True)
            sender.send(can.Message(arbitration_id=0x7E4, data=bytes(range(48)), is_fd=True,
                                    bitrate_switch=True, is_extended_id=False))
            sender.shutdown()
            time.sleep(0.05)
            called = time.time()
            msg = probe.recv(5.0)
            assert msg is not None and msg.is_fd and msg.bitrate_switch and len(msg.data) == 48
            assert msg.timestamp < called  # stamped by the kernel, not when recv() ran
        finally:
            probe.shutdown()
    finally:
        close_session(s)


def test_kernel_filters_pass_only_the_cabinet() -> None:
    for use_filter in (False, True):
        cabinet = _cabinet(False, n_axes=1)
        cabinet = replace(cabinet, bus=replace(cabinet.bus, filter=use_filter))
        s = open_session(cabinet)
        try:
            m = s.master
            m.enable_all()
            stranger = can.Bus(interface="socketcan", channel=CLASSIC_CHANNEL)
            try:
                stranger.send(can.Message(arbitration_id=0x72A, data=b"\x05",
                                          is_extended_id=False))  # heartbeat of node 42
            finally:
                stranger.shutdown()
            for _ in range(20):
                m.collect()
                m.send()
            assert m.network is not None
            assert m.network.counters.unknown_node == (0 if use_filter else 1)
            assert m.exchange is not None and m.exchange.missing_total == 0
        finally:
            close_session(s)


def test_sim_target_and_master_in_two_processes_on_vcan1(tmp_path: Path) -> None:
    """`hil sim-target` and `hil demo --external` as separate processes on vcan1, both on SYNC
    time (lock-step across processes), so the guest's speed does not matter."""
    _require(CLASSIC_CHANNEL, False)
    timeouts = env_timeouts()
    lines = ['[bus]', 'interface = "socketcan"', f'channel = "{CLASSIC_CHANNEL}"',
             "cycle_time = 0.004", "[timeouts]"]
    lines += [f"{k} = {v}" for k, v in timeouts.items()]
    lines += ['[defaults]', 'velocity_limit = 5.0']
    lines += [f'[[axis]]\nname = "J{i}"\nnode_id = {i}' for i in (1, 2, 3)]
    config = tmp_path / "vcan1.toml"
    config.write_text("\n".join(lines) + "\n")
    first, demo = _demo_against_sim_target(config)
    assert "hil sim-target:" in first, first
    assert demo.returncode == 0, demo.stdout + demo.stderr
    assert "OPERATION ENABLED after 3 cycles" in demo.stdout
    assert "moved: 50 cycles, missing TPDOs 0, malformed frames 0" in demo.stdout


def _demo_against_sim_target(config: Path) -> tuple[str, subprocess.CompletedProcess[str]]:
    """``hil sim-target --clock sync`` serving ``config``, and ``hil demo --external`` lock-step
    against it (0.2 s) in another process; sim-target must then stop cleanly on SIGTERM.
    Returns sim-target's first line and the demo's result."""
    hil = [sys.executable, "-m", "hil.cli"]
    sim = subprocess.Popen([*hil, "sim-target", "--cabinet", str(config), "--clock", "sync"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                           cwd=ROOT, start_new_session=True)
    try:
        assert sim.stdout is not None
        first = sim.stdout.readline()
        demo = subprocess.run([*hil, "demo", "--external", "--yes", "--clock", "lockstep",
                               "--cabinet", str(config), "--seconds", "0.2"], capture_output=True,
                              text=True, cwd=ROOT, timeout=600)
        os.kill(sim.pid, signal.SIGTERM)
        rest, _ = sim.communicate(timeout=120)
        assert sim.returncode == 0, rest
        assert "stopped cleanly" in rest, rest
    finally:
        if sim.poll() is None:
            os.killpg(sim.pid, signal.SIGKILL)
            sim.wait()
    return first, demo


# The public vendor EDS files beside the repository (../shared/eds, as CI has it); never copied
# into the repository.
NANOTEC_EDS = ROOT.parent / "shared" / "eds" / "nanotec_C5-E-2-09.eds"


def test_nanotec_personality_moved_by_a_master_in_another_process_on_vcan1(
        tmp_path: Path) -> None:
    """`hil sim-target` serving the Nanotec C5-E-2-09 EDS (its static PDOs, its 0.1° position
    unit) on vcan1, and `hil demo --external` in another process: the axis is commissioned from
    what the drive has, moved and disabled; lock-step across the processes, as above."""
    _require(CLASSIC_CHANNEL, False)
    if not NANOTEC_EDS.is_file():
        pytest.skip(f"{NANOTEC_EDS} not found: the public vendor EDS files (../shared/eds "
                    "beside the repository, as CI has it) are not on this machine")
    lines = ['[bus]', 'interface = "socketcan"', f'channel = "{CLASSIC_CHANNEL}"',
             "bitrate = 1_000_000", "cycle_time = 0.004", "[timeouts]"]
    lines += [f"{k} = {v}" for k, v in env_timeouts().items()]
    lines += ['[[axis]]', 'name = "A1"', 'node_id = 1', f'eds = "{NANOTEC_EDS}"',
              'mode = "csp"', 'gear_ratio = 1.0', 'counts_per_rev = 4096', 'rated_torque = 0.5',
              'plant = "ideal"']
    config = tmp_path / "nanotec-vcan1.toml"
    config.write_text("\n".join(lines) + "\n")
    first, demo = _demo_against_sim_target(config)
    assert "hil sim-target: 1 virtual CiA 402 drives (nodes 1) on socketcan:vcan1" in first, first
    out = demo.stdout + demo.stderr
    assert demo.returncode == 0, out
    assert "nodes 1 (A1)" in out and "by ±0.1 rad and back" in out, out
    assert "OPERATION ENABLED after 3 cycles" in demo.stdout, out
    m = re.search(r"moved: 50 cycles, missing TPDOs 0, malformed frames 0, worst tracking "
                  r"error ([0-9.]+) mdeg", demo.stdout)
    assert m, out
    # the axis moved 0.1 rad and back: the drive reports each setpoint rounded to its 0.1°
    # unit (0x60A8), so the error is nonzero and at most half a unit (50 mdeg)
    assert 0.0 < float(m.group(1)) <= 50.0 + 1e-3, out
    assert "disabled: all drives SWITCH ON DISABLED" in demo.stdout, out
