"""The [bus] bit timing keys, python-can's timing built from them, the table of what each
interface can do, and the kwargs each interface is opened with (docs/bus-bit-timing.md)."""

from __future__ import annotations

import logging
from dataclasses import replace
from typing import Any

import can
import pytest

from drivers.cabinet import BusConfig
from drivers.cabinet_file import parse_cabinet
from drivers.canopen import bus as bus_module
from drivers.canopen.bit_timing import bit_timing
from drivers.canopen.bus import bus_kwargs, open_bus
from drivers.canopen.interfaces import INTERFACES, check_interface
from drivers.errors import BusError, ConfigError
from tests.conftest import unique_channel

FD_80 = {"fd": True, "data_bitrate": 5_000_000, "f_clock": 80_000_000, "sample_point": 80.0,
         "data_sample_point": 75.0}


def _bus(**keys: Any) -> BusConfig:
    """[bus] of a one-axis cabinet, parsed as a file's."""
    raw = {"interface": "pcan", "channel": "PCAN_USBBUS1", **keys}
    return parse_cabinet({"bus": raw, "axis": [{"name": "J1", "node_id": 1}]}).bus


def _refused(**keys: Any) -> str:
    with pytest.raises(ConfigError) as info:
        _bus(**keys)
    text = str(info.value)
    assert "\n" not in text
    return text


# -- the keys ------------------------------------------------------------------------------------

@pytest.mark.parametrize(("keys", "message"), [
    ({"f_clock": 80_000_000, "sample_point": 0.875}, "sample_point = 0.875 must be in [50, 100)"),
    ({"f_clock": 80_000_000, "sample_point": 100}, "sample_point = 100 must be in [50, 100)"),
    ({"f_clock": 80, "sample_point": 87.5}, "f_clock = 80 must be >= 1000000"),
    ({"f_clock": 8e7, "sample_point": 87.5}, "f_clock must be an integer"),
    ({"f_clock": 80_000_000, "sample_point": "87.5"}, "sample_point must be a number"),
    ({"sample_point": 87.5}, "sample_point needs f_clock"),
    ({"brp": 1, "tseg1": 13}, "brp needs f_clock"),
    ({"f_clock": 80_000_000}, "f_clock needs sample_point (%, e.g. 87.5) or brp, tseg1, tseg2, "
                              "sjw"),
    ({"f_clock": 80_000_000, "brp": 5, "tseg1": 13}, "brp, tseg1 without tseg2, sjw"),
    ({"f_clock": 80_000_000, "brp": 0, "tseg1": 13, "tseg2": 2, "sjw": 2}, "brp = 0 must be >= 1"),
    ({"f_clock": 80_000_000, "brp": 1.5, "tseg1": 13, "tseg2": 2, "sjw": 2},
     "brp must be an integer"),
    ({"f_clock": 80_000_000, "sample_point": 87.5, "tseg1": 13}, "sample_point and tseg1 are "
                                                                 "both set"),
    ({"f_clock": 80_000_000, "sample_point": 87.5, "data_sample_point": 75},
     "data_sample_point is set but fd = false"),
    ({"fd": True, "f_clock": 80_000_000, "sample_point": 80},
     "f_clock needs data_sample_point (%, e.g. 87.5) or data_brp, data_tseg1"),
    ({"fd": True, "f_clock": 80_000_000, "sample_point": 80, "data_sample_point": 75,
      "data_brp": 1}, "data_sample_point and data_brp are both set"),
    ({"fd": True, "f_clock": 80_000_000, "sample_point": 80, "data_brp": 1, "data_tseg1": 11,
      "data_tseg2": 4, "data_sjw": 4}, "the data phase needs data_sample_point, as the "
                                       "arbitration phase is given by its sample point"),
    ({"fd": True, "f_clock": 80_000_000, "brp": 1, "tseg1": 63, "tseg2": 16, "sjw": 16,
      "data_sample_point": 75}, "the data phase needs data_brp, data_tseg1, data_tseg2, "
                                "data_sjw"),
    ({"samplepoint": 87.5}, "unknown key 'samplepoint'; allowed: bitrate, brp"),
    ({"options": {"f_clock": 80_000_000}}, "options.f_clock is not allowed: the bit timing is "
                                           "set by [bus] itself"),
    ({"options": {"nom_brp": 1}}, "options.nom_brp is not allowed"),
])
def test_timing_keys_are_refused_naming_the_key(keys: dict[str, Any], message: str) -> None:
    text = _refused(**keys)
    assert message in text and "[bus]" in text


def test_a_file_without_timing_keys_gives_no_timing() -> None:
    bus = _bus(interface="virtual", channel="x")
    assert bit_timing(bus) is None
    assert (bus.f_clock, bus.sample_point, bus.brp, bus.data_sjw) == (None, None, None, None)


# -- python-can's timing ----------------------------------------------------------------------

def test_classical_1_mbit_at_80_mhz_and_87_5_percent() -> None:
    timing = bit_timing(_bus(f_clock=80_000_000, sample_point=87.5))
    assert isinstance(timing, can.BitTiming)
    assert (timing.f_clock, timing.bitrate, timing.sample_point) == (80_000_000, 1_000_000, 87.5)
    # python-can's choice: 16 quanta of 62.5 ns; 1 + tseg1 = 14 of them before the sample point
    assert (timing.brp, timing.tseg1, timing.tseg2, timing.sjw) == (5, 13, 2, 2)


def test_classical_500_kbit_at_8_mhz_by_its_segments() -> None:
    timing = bit_timing(_bus(bitrate=500_000, f_clock=8_000_000, brp=1, tseg1=13, tseg2=2,
                             sjw=1))
    assert isinstance(timing, can.BitTiming)
    assert (timing.bitrate, timing.sample_point, timing.btr0, timing.btr1) == \
        (500_000, 87.5, 0x00, 0x1C)  # the SJA1000 registers of 500 kbit/s at 8 MHz


def test_fd_1_and_5_mbit_at_80_mhz() -> None:
    timing = bit_timing(_bus(**FD_80))
    assert isinstance(timing, can.BitTimingFd)
    assert (timing.nom_bitrate, timing.data_bitrate) == (1_000_000, 5_000_000)
    assert (timing.nom_sample_point, timing.data_sample_point) == (80.0, 75.0)
    assert (timing.nom_brp, timing.nom_tseg1, timing.nom_tseg2) == (1, 63, 16)  # 80 quanta
    assert (timing.data_brp, timing.data_tseg1, timing.data_tseg2) == (1, 11, 4)  # 16 quanta


def test_fd_by_its_eight_segments() -> None:
    timing = bit_timing(_bus(fd=True, data_bitrate=8_000_000, f_clock=80_000_000, brp=1,
                             tseg1=59, tseg2=20, sjw=10, data_brp=1, data_tseg1=6, data_tseg2=3,
                             data_sjw=2))
    assert isinstance(timing, can.BitTimingFd)
    assert (timing.nom_bitrate, timing.data_bitrate) == (1_000_000, 8_000_000)
    assert (timing.nom_sample_point, timing.data_sample_point) == (75.0, 70.0)


@pytest.mark.parametrize(("keys", "message"), [
    ({"bitrate": 1_000_000, "f_clock": 8_000_000, "brp": 1, "tseg1": 13, "tseg2": 2, "sjw": 1},
     "f_clock, brp, tseg1, tseg2, sjw give 500000 bit/s at f_clock = 8000000 Hz, but bitrate = "
     "1000000"),
    ({**FD_80, "data_bitrate": 4_000_000, "sample_point": None, "data_sample_point": None,
      "brp": 1, "tseg1": 63, "tseg2": 16, "sjw": 16, "data_brp": 1, "data_tseg1": 11,
      "data_tseg2": 4, "data_sjw": 4},
     "give 5000000 bit/s at f_clock = 80000000 Hz, but data_bitrate = 4000000"),
    ({"f_clock": 8_000_000, "brp": 1, "tseg1": 20, "tseg2": 2, "sjw": 1},
     "f_clock, brp, tseg1, tseg2, sjw: python-can refuses this bit timing: tseg1 (=20) must be "
     "in [1...16]."),
    ({"f_clock": 1_000_000, "sample_point": 87.5},
     "f_clock, sample_point: python-can refuses this bit timing: No suitable bit timings found."),
])
def test_a_timing_python_can_refuses_or_of_another_rate_names_the_keys(
        keys: dict[str, Any], message: str) -> None:
    bus = _bus(**{k: v for k, v in keys.items() if v is not None})
    with pytest.raises(ConfigError) as info:
        bit_timing(bus)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_a_timing_built_in_code_without_its_segments_is_refused() -> None:
    bus = BusConfig("pcan", "PCAN_USBBUS1", f_clock=80_000_000, brp=5)
    with pytest.raises(ConfigError, match="f_clock needs a sample point or brp, tseg1, tseg2, "
                                          r"sjw \(tseg1, tseg2, sjw missing\)"):
        bit_timing(bus)
    with pytest.raises(ConfigError, match="sample_point needs f_clock"):
        bit_timing(BusConfig("pcan", "PCAN_USBBUS1", sample_point=87.5))


# -- what each interface can do --------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(n for n, i in INTERFACES.items() if not i.fd))
def test_classical_only_interfaces_refuse_fd(name: str) -> None:
    bus = _bus(interface=name, channel="0", fd=True, data_bitrate=2_000_000)
    with pytest.raises(ConfigError, match=f"fd = true, but python-can's {name} interface is "
                                          "classical CAN only"):
        check_interface(bus, None)


@pytest.mark.parametrize(("keys", "message"), [
    ({"interface": "kvaser", "channel": "0", "fd": True, "data_bitrate": 5_000_000},
     "data_bitrate = 5000000 bit/s is not one of the rates kvaser knows without a bit timing "
     "(500000, 1000000, 2000000, 4000000, 8000000): give f_clock (80000000 Hz)"),
    ({"interface": "kvaser", "channel": "0", "fd": True, "data_bitrate": 10_000_000},
     "data_bitrate = 10000000 bit/s is above the 8000000 bit/s kvaser can do"),
    ({"interface": "kvaser", "channel": "0", **FD_80, "f_clock": 40_000_000},
     "f_clock = 40000000 Hz: kvaser takes a CAN FD bit timing at 80000000 Hz"),
    ({"interface": "kvaser", "channel": "0", "bitrate": 800_000},
     "bitrate = 800000 bit/s is not one of the rates kvaser knows without a bit timing"),
    ({"fd": True, "data_bitrate": 5_000_000},
     "fd = true: pcan takes CAN FD rates only as a bit timing, not as bitrate / data_bitrate: "
     "give f_clock (20000000, 24000000, 30000000, 40000000, 60000000, 80000000 Hz)"),
    ({**FD_80, "f_clock": 100_000_000},
     "f_clock = 100000000 Hz: pcan takes a CAN FD bit timing at 20000000, 24000000"),
    ({"f_clock": 16_000_000, "sample_point": 87.5},
     "f_clock = 16000000 Hz: pcan takes a classical bit timing at 8000000 Hz"),
    ({**FD_80, "data_bitrate": 16_000_000},
     "data_bitrate = 16000000 bit/s is above the 12000000 bit/s pcan can do"),
    ({"bitrate": 400_000}, "bitrate = 400000 bit/s is not one of the rates pcan knows"),
    ({"bitrate": 2_000_000}, "bitrate = 2000000 bit/s is above the 1000000 bit/s of the CAN "
                             "arbitration phase"),
    ({"interface": "ixxat", "channel": "0", "f_clock": 80_000_000, "sample_point": 87.5},
     "f_clock, sample_point: python-can's ixxat interface takes no bit timing"),
    ({"interface": "slcan", "channel": "/dev/ttyACM0", "fd": True, "data_bitrate": 2_000_000},
     "python-can's slcan interface is classical CAN only"),
])
def test_rates_an_interface_cannot_do_are_refused(keys: dict[str, Any], message: str) -> None:
    bus = _bus(**keys)
    with pytest.raises(ConfigError) as info:
        check_interface(bus, bit_timing(bus))
    assert message in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("keys", [
    {"interface": "kvaser", "channel": "0", "fd": True, "data_bitrate": 4_000_000},
    {"interface": "kvaser", "channel": "0", **FD_80},  # 5 Mbit/s: by a timing at 80 MHz
    {**FD_80},
    {"f_clock": 8_000_000, "sample_point": 87.5},
    {"bitrate": 500_000},
    {"interface": "vector", "channel": "0", "fd": True, "data_bitrate": 5_000_000},
    {"interface": "virtual", "channel": "x", "fd": True, "data_bitrate": 20_000_000},
])
def test_rates_an_interface_can_do_pass(keys: dict[str, Any]) -> None:
    bus = _bus(**keys)
    assert check_interface(bus, bit_timing(bus)) is INTERFACES[bus.interface]


def test_an_interface_not_in_the_table_is_passed_through_with_a_note(
        caplog: pytest.LogCaptureFixture) -> None:
    bus = _bus(interface="etas", channel="0", fd=True, data_bitrate=5_000_000, f_clock=80_000_000,
               sample_point=80.0, data_sample_point=75.0)
    with caplog.at_level(logging.INFO, logger="drivers.canopen.interfaces"):
        assert check_interface(bus, bit_timing(bus)) is None
    assert "'etas' is not in hil-bridge's table" in caplog.text
    assert isinstance(bus_kwargs(bus, bit_timing(bus))["timing"], can.BitTimingFd)


# -- how each interface is opened ------------------------------------------------------------

def test_virtual_and_udp_multicast_get_exactly_the_kwargs_they_got_before() -> None:
    virtual = _bus(interface="virtual", channel="hil-sim", fd=True, data_bitrate=5_000_000,
                   f_clock=80_000_000, sample_point=80.0, data_sample_point=75.0)
    assert bus_kwargs(virtual, bit_timing(virtual)) == {
        "interface": "virtual", "channel": "hil-sim", "fd": True, "receive_own_messages": False}
    udp = _bus(interface="udp_multicast", channel="239.74.163.2", fd=True,
               data_bitrate=5_000_000, options={"hop_limit": 1})
    assert bus_kwargs(udp, bit_timing(udp)) == {
        "interface": "udp_multicast", "channel": "239.74.163.2", "fd": True, "hop_limit": 1}


def test_each_interface_gets_the_rates_as_it_takes_them() -> None:
    pcan = _bus(**FD_80)
    kwargs = bus_kwargs(pcan, bit_timing(pcan))
    assert set(kwargs) == {"interface", "channel", "fd", "timing"}
    assert kwargs["timing"] == bit_timing(pcan)
    kvaser = _bus(interface="kvaser", channel="0", fd=True, data_bitrate=4_000_000)
    assert bus_kwargs(kvaser, None) == {"interface": "kvaser", "channel": "0", "fd": True,
                                        "bitrate": 1_000_000, "data_bitrate": 4_000_000}
    nixnet = _bus(interface="nixnet", channel="CAN1", fd=True, data_bitrate=2_000_000)
    assert bus_kwargs(nixnet, None)["fd_bitrate"] == 2_000_000  # nixnet's name for it
    socketcan = _bus(interface="socketcan", channel="can0", f_clock=80_000_000, sample_point=80)
    assert bus_kwargs(socketcan, bit_timing(socketcan)) == {
        "interface": "socketcan", "channel": "can0", "fd": False}  # the link has the rates


def test_open_bus_opens_the_virtual_bus_as_before() -> None:
    channel = unique_channel()
    bus = open_bus(_bus(interface="virtual", channel=channel, fd=True, data_bitrate=5_000_000))
    try:
        assert isinstance(bus, can.BusABC)
        assert bus.channel_info == f"Virtual bus channel {channel}"
    finally:
        bus.shutdown()


def test_open_bus_refuses_before_anything_is_opened(monkeypatch: pytest.MonkeyPatch) -> None:
    opened: list[dict[str, Any]] = []
    monkeypatch.setattr(bus_module.can, "Bus", lambda **kw: opened.append(kw))
    with pytest.raises(ConfigError, match="kvaser knows without a bit timing"):
        open_bus(_bus(interface="kvaser", channel="0", fd=True, data_bitrate=5_000_000))
    open_bus(_bus(**FD_80))
    assert len(opened) == 1 and isinstance(opened[0]["timing"], can.BitTimingFd)
    assert opened[0]["ignore_config"] is True


def test_open_bus_wraps_what_python_can_raises() -> None:
    bus = replace(_bus(interface="virtual", channel="x"), interface="no-such-interface")
    with pytest.raises(BusError, match="cannot open CAN bus no-such-interface:x"):
        open_bus(bus)
