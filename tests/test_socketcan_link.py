"""A socketcan link read from ``ip -details -json link show`` and checked against [bus].

The samples are written in the shapes iproute2's ``ip/iplink_can.c`` prints (its JSON keys,
the sample point as a fraction with three decimals, the segments in time quanta, ``clock`` in
Hz), for a PCAN-USB FD at 80 MHz, a classical controller at 8 MHz and a vcan; this machine has
no CAN in its kernel. The vcan tests (tests/test_socketcan.py) run the real path in the guest.
"""

from __future__ import annotations

import json
import logging
import subprocess
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from drivers.cabinet import BusConfig
from drivers.cabinet_file import parse_cabinet
from drivers.canopen import bus as bus_module
from drivers.canopen.bit_timing import bit_timing
from drivers.canopen.socketcan_link import (
    Link,
    check_link,
    most_frames_per_cycle,
    parse_link,
    read_link,
)
from drivers.errors import BusError, ConfigError

#: ip -details -json link show can0: PCAN-USB FD (peak_usb, 80 MHz), fd on, 1 / 5 Mbit/s
#: at 80 % / 75 %, the kernel's default txqueuelen of a CAN device (10)
CAN0_FD = """[{"ifindex":5,"ifname":"can0","flags":["NOARP","UP","LOWER_UP","ECHO"],"mtu":72,
"qdisc":"pfifo_fast","operstate":"UP","linkmode":"DEFAULT","group":"default","txqlen":10,
"link_type":"can","promiscuity":0,"allmulti":0,"min_mtu":0,"max_mtu":0,
"linkinfo":{"info_kind":"can","info_data":{"ctrlmode":["FD"],"state":"ERROR-ACTIVE",
"berr_counter":{"tx":0,"rx":0},"restart_ms":0,
"bittiming":{"bitrate":1000000,"sample_point":0.800,"tq":12,"prop_seg":31,"phase_seg1":32,
"phase_seg2":16,"sjw":1,"brp":1},
"bittiming_const":{"name":"pcan_usb_fd","tseg1":{"min":1,"max":256},"tseg2":{"min":1,"max":128},
"sjw":{"min":1,"max":128},"brp":{"min":1,"max":1024},"brp_inc":1},
"data_bittiming":{"bitrate":5000000,"sample_point":0.750,"tq":12,"prop_seg":5,"phase_seg1":6,
"phase_seg2":4,"sjw":1,"brp":1},
"data_bittiming_const":{"name":"pcan_usb_fd","tseg1":{"min":1,"max":32},
"tseg2":{"min":1,"max":16},"sjw":{"min":1,"max":16},"brp":{"min":1,"max":1024},"brp_inc":1},
"clock":80000000}},"num_tx_queues":1,"num_rx_queues":1,"gso_max_size":65536,
"gso_max_segs":65535,"parentbus":"usb","parentdev":"1-1:1.0"}]"""

#: can1: a classical controller (SJA1000-like, 8 MHz) at 500 kbit/s, 87.5 %, txqueuelen 128
CAN1_CLASSIC = """[{"ifindex":6,"ifname":"can1","flags":["NOARP","UP","LOWER_UP","ECHO"],
"mtu":16,"qdisc":"pfifo_fast","operstate":"UP","linkmode":"DEFAULT","group":"default",
"txqlen":128,"link_type":"can","promiscuity":0,"allmulti":0,"min_mtu":0,"max_mtu":0,
"linkinfo":{"info_kind":"can","info_data":{"state":"ERROR-ACTIVE","restart_ms":100,
"bittiming":{"bitrate":500000,"sample_point":0.875,"tq":125,"prop_seg":6,"phase_seg1":7,
"phase_seg2":2,"sjw":1,"brp":1},
"bittiming_const":{"name":"sja1000","tseg1":{"min":1,"max":16},"tseg2":{"min":1,"max":8},
"sjw":{"min":1,"max":4},"brp":{"min":1,"max":64},"brp_inc":1},"clock":8000000}},
"num_tx_queues":1,"num_rx_queues":1,"gso_max_size":65536,"gso_max_segs":65535}]"""

#: vcan0 as tools/vcan_tests.py makes it (mtu 72): no timing, no queue
VCAN0 = """[{"ifindex":3,"ifname":"vcan0","flags":["NOARP","UP","LOWER_UP"],"mtu":72,
"qdisc":"noqueue","operstate":"UNKNOWN","linkmode":"DEFAULT","group":"default","txqlen":0,
"link_type":"can","promiscuity":0,"allmulti":0,"min_mtu":0,"max_mtu":0,
"linkinfo":{"info_kind":"vcan"},"num_tx_queues":1,"num_rx_queues":1,"gso_max_size":65536,
"gso_max_segs":65535}]"""


def _bus(channel: str, **keys: Any) -> BusConfig:
    raw = {"interface": "socketcan", "channel": channel, **keys}
    return parse_cabinet({"bus": raw, "axis": [{"name": "J1", "node_id": 1}]}).bus


def _check(sample: str, bus: BusConfig) -> tuple[str, ...]:
    bit_timing(bus)  # as open_bus: the keys make a timing python-can takes
    return check_link(parse_link(sample), bus)


def _refusal(sample: str, bus: BusConfig) -> str:
    with pytest.raises(ConfigError) as info:
        _check(sample, bus)
    assert "\n" not in str(info.value)
    return str(info.value)


def test_the_samples_parse_into_links() -> None:
    fd = parse_link(CAN0_FD)
    assert (fd.name, fd.kind, fd.mtu, fd.txqlen, fd.fd_mode, fd.up) == \
        ("can0", "can", 72, 10, True, True)
    assert (fd.bitrate, fd.data_bitrate, fd.clock) == (1_000_000, 5_000_000, 80_000_000)
    assert (fd.sample_point, fd.data_sample_point) == (80.0, 75.0)
    assert (fd.segments, fd.data_segments) == ((63, 16, 1), (11, 4, 1))
    classic = parse_link(CAN1_CLASSIC)
    assert (classic.fd_mode, classic.carries_fd, classic.bitrate, classic.sample_point) == \
        (False, False, 500_000, 87.5)
    vcan = parse_link(VCAN0)
    assert (vcan.virtual, vcan.carries_fd, vcan.bitrate, vcan.clock) == (True, True, None, None)


def test_a_link_that_matches_the_file_passes() -> None:
    assert _check(CAN1_CLASSIC, _bus("can1", bitrate=500_000, cycle_time=0.004)) == ()
    warnings = _check(CAN0_FD, _bus("can0", fd=True, data_bitrate=5_000_000))
    # the kernel's default queue of 10 frames is below the 12 one 1 ms cycle can carry
    assert len(warnings) == 1
    assert "txqueuelen 10 is below the 12 frames a 1 ms cycle can carry within its 60 % load " \
           "limit" in warnings[0] and "ip link set can0 txqueuelen 12" in warnings[0]


def test_a_bitrate_mismatch_names_both_values() -> None:
    text = _refusal(CAN1_CLASSIC, _bus("can1", bitrate=1_000_000, cycle_time=0.004))
    assert "bitrate = 1000000 bit/s, but can1 has 500000 bit/s" in text
    text = _refusal(CAN0_FD, _bus("can0", fd=True, data_bitrate=2_000_000))
    assert "data_bitrate = 2000000 bit/s, but can0 has 5000000 bit/s" in text


def test_an_fd_mismatch_is_refused_both_ways() -> None:
    text = _refusal(CAN1_CLASSIC, _bus("can1", bitrate=500_000, fd=True,
                                       data_bitrate=2_000_000))
    assert "fd = true, but can1 has mtu 16: it carries no CAN FD frames" in text
    text = _refusal(CAN0_FD, _bus("can0", cycle_time=0.004))
    assert "fd = false, but can0 runs with fd on" in text


def test_a_vcan_has_no_rate_but_its_mtu_must_carry_fd() -> None:
    assert _check(VCAN0, _bus("vcan0", fd=True, data_bitrate=5_000_000, f_clock=80_000_000,
                              sample_point=80, data_sample_point=75)) == ()
    assert _check(VCAN0, _bus("vcan0", bitrate=125_000)) == ()  # classical frames fit any mtu
    classic = VCAN0.replace('"mtu":72', '"mtu":16')
    text = _refusal(classic, _bus("vcan0", fd=True, data_bitrate=5_000_000))
    assert "fd = true, but vcan0 has mtu 16" in text


def test_the_file_timing_is_compared_with_the_link() -> None:
    fd = {"fd": True, "data_bitrate": 5_000_000, "f_clock": 80_000_000}
    assert len(_check(CAN0_FD, _bus("can0", **fd, sample_point=80, data_sample_point=75))) == 1
    segments = {"brp": 1, "tseg1": 63, "tseg2": 16, "sjw": 1, "data_brp": 1, "data_tseg1": 11,
                "data_tseg2": 4, "data_sjw": 1}
    assert len(_check(CAN0_FD, _bus("can0", **fd, **segments))) == 1
    text = _refusal(CAN0_FD, _bus("can0", **fd, sample_point=87.5, data_sample_point=75))
    assert "sample_point = 87.5 %, but can0 has 80.0 %" in text
    text = _refusal(CAN0_FD, _bus("can0", **fd, **{**segments, "data_sjw": 4}))
    assert "data_tseg1, data_tseg2, data_sjw = (11, 4, 4) time quanta, but can0 has (11, 4, 1)" \
        in text
    text = _refusal(CAN0_FD, _bus("can0", fd=True, data_bitrate=5_000_000, f_clock=40_000_000,
                                  sample_point=80, data_sample_point=75))
    assert "f_clock = 40000000 Hz, but can0 has 80000000 Hz" in text


def test_a_link_without_timing_or_down_is_refused() -> None:
    entry = json.loads(CAN1_CLASSIC)
    del entry[0]["linkinfo"]["info_data"]["bittiming"]
    text = _refusal(json.dumps(entry), _bus("can1", bitrate=500_000, cycle_time=0.004))
    assert "bitrate = 500000 bit/s, but can1 reports none" in text
    down = replace(parse_link(CAN1_CLASSIC), up=False)
    with pytest.raises(BusError, match=r"the link is down \(ip link set can1 up\)"):
        check_link(down, _bus("can1", bitrate=500_000))


def test_a_controller_with_fixed_rates_reports_only_the_rate() -> None:
    entry = json.loads(CAN1_CLASSIC)
    data = entry[0]["linkinfo"]["info_data"]
    del data["bittiming"], data["bittiming_const"]
    data.update({"bittiming_bitrate": 500000, "bitrate_const": [125000, 250000, 500000]})
    link = parse_link(json.dumps(entry))
    assert (link.bitrate, link.sample_point, link.segments) == (500_000, None, None)


def test_the_queue_bound_is_the_shortest_frame_over_the_budget() -> None:
    # 60 % of 1 ms at 1 Mbit/s = 600 bit times; the shortest frame is 47 (44 + 3 of IFS)
    assert most_frames_per_cycle(_bus("can0")) == 12
    assert most_frames_per_cycle(_bus("can0", cycle_time=0.004)) == 51
    assert most_frames_per_cycle(_bus("can0", bitrate=500_000, load_limit=0.5)) == 5


class _Ran:
    def __init__(self, returncode: int = 0, stdout: str = "", stderr: str = "",
                 raises: BaseException | None = None) -> None:
        self.result = subprocess.CompletedProcess(["ip"], returncode, stdout, stderr)
        self.raises = raises
        self.argv: list[str] = []

    def __call__(self, argv: list[str], **kwargs: Any) -> subprocess.CompletedProcess[str]:
        self.argv = argv
        if self.raises is not None:
            raise self.raises
        return self.result


def test_read_link_runs_ip_and_parses_its_json() -> None:
    ran = _Ran(stdout=CAN0_FD)
    link = read_link("can0", run=ran)
    assert ran.argv == ["ip", "-details", "-json", "link", "show", "dev", "can0"]
    assert isinstance(link, Link) and link.data_bitrate == 5_000_000


def test_without_ip_the_check_is_skipped_with_a_warning(
        caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="drivers.canopen.socketcan_link"):
        assert read_link("can0", run=_Ran(raises=FileNotFoundError(2, "No such file"))) is None
        assert read_link("can0", run=_Ran(stdout="can0: <NOARP,UP> mtu 16 ...")) is None
    assert "cannot run 'ip'" in caplog.text and "not checked" in caplog.text
    assert "ip printed no link JSON" in caplog.text


def test_a_missing_link_is_a_bus_error() -> None:
    ran = _Ran(returncode=1, stderr='Device "can7" does not exist.\n')
    with pytest.raises(BusError, match=r'socketcan:can7: ip link: Device "can7" does not exist\.'):
        read_link("can7", run=ran)


def test_open_bus_refuses_a_mismatched_link_before_opening_it(
        monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    opened: list[dict[str, Any]] = []
    monkeypatch.setattr(bus_module.can, "Bus", lambda **kw: opened.append(kw))
    monkeypatch.setattr(bus_module, "read_link", lambda name: parse_link(CAN0_FD))
    with pytest.raises(ConfigError, match="bitrate = 500000 bit/s, but can0 has 1000000"):
        bus_module.open_bus(_bus("can0", bitrate=500_000, fd=True, data_bitrate=5_000_000))
    assert opened == []
    with caplog.at_level(logging.WARNING, logger="drivers.canopen.bus"):
        bus_module.open_bus(_bus("can0", fd=True, data_bitrate=5_000_000))
    assert opened == [{"ignore_config": True, "interface": "socketcan", "channel": "can0",
                       "fd": True}]
    assert "txqueuelen 10" in caplog.text
    monkeypatch.setattr(bus_module, "read_link", lambda name: None)  # no ip: opened unchecked
    bus_module.open_bus(_bus("can0", bitrate=250_000))
    assert len(opened) == 2


def test_a_link_of_another_kind_is_checked_for_fd_only() -> None:
    entry = json.loads(CAN1_CLASSIC)
    entry[0]["linkinfo"] = {"info_kind": "slcan"}
    warnings = _check(json.dumps(entry), _bus("can1", bitrate=500_000, cycle_time=0.004))
    assert len(warnings) == 1 and "kind 'slcan' reports no bit timing" in warnings[0]
    with pytest.raises(ConfigError, match="fd = true, but can1 has mtu 16"):
        _check(json.dumps(entry), _bus("can1", fd=True, data_bitrate=2_000_000))


@pytest.mark.vcan
def test_the_real_vcan_links_read_back() -> None:
    """Where vcan0 (mtu 72) and vcan1 exist (the guest of tools/vcan_tests.py): the links as the
    real ``ip`` prints them, and the checks ``open_bus`` makes on them."""
    for name in ("vcan0", "vcan1"):
        if not Path("/sys/class/net", name).exists():
            pytest.skip(f"no SocketCAN interface {name} (kernel without CAN or interface not "
                        "created; see tools/vcan_tests.py)")
    fd, other = read_link("vcan0"), read_link("vcan1")
    if fd is None or other is None:
        pytest.skip("ip is missing or prints no JSON here")
    assert (fd.name, fd.kind, fd.mtu, fd.up, fd.bitrate) == ("vcan0", "vcan", 72, True, None)
    assert check_link(fd, _bus("vcan0", fd=True, data_bitrate=5_000_000)) == ()
    assert other.virtual and check_link(other, _bus("vcan1", cycle_time=0.004)) == ()
    if not other.carries_fd:  # mtu 16, as the guest's kernel makes a vcan by default
        with pytest.raises(ConfigError, match="fd = true, but vcan1 has mtu 16"):
            check_link(other, _bus("vcan1", fd=True, data_bitrate=5_000_000))
