"""The virtual laser tracker (sim_target/tracker.py): clock, noise, batching, network, wire."""

from __future__ import annotations

import dataclasses
import socket
from collections.abc import Callable

import numpy as np
import pytest

from drivers.errors import ConfigError, TrackerError
from drivers.tracker import codec
from drivers.tracker.codec import Sample, Status
from sim_target.tracker import Delivery, TrackerConfig, UdpSender, VirtualTracker

MS = 1_000_000
#: Clock at zero offset and drift: tracker time == sim time, sample k at k ms.
IDEAL = TrackerConfig(clock_offset_s=0.0, clock_drift=0.0)
P = np.array([1.0, 0.5, 0.8])


def run(tracker: VirtualTracker, seconds: float, step_ns: int = MS,
        position: Callable[[int], np.ndarray] = lambda t: P) -> list[Delivery]:
    """Observe ``position(t)`` from t = 0 every ``step_ns`` for ``seconds``; all deliveries."""
    out: list[Delivery] = []
    end = round(seconds * 1e9)
    for t in range(0, end, step_ns):
        tracker.observe(t, position(t))
        out += tracker.due_deliveries(t)
    out += tracker.due_deliveries(end + 10**9)  # drain the network
    return out


def samples(deliveries: list[Delivery]) -> list[Sample]:
    return [s for d in deliveries for s in codec.unpack(d.payload).samples]


def test_same_seed_same_bytes_other_seed_other_bytes() -> None:
    cfg = TrackerConfig(drop_probability=0.05, outlier_probability=0.01, beam_break_rate_hz=1.0,
                        orientation_every=10, seed=7)
    a = [d.payload for d in run(VirtualTracker(cfg), 1.0)]
    b = [d.payload for d in run(VirtualTracker(cfg), 1.0)]
    c = [d.payload for d in run(VirtualTracker(dataclasses.replace(cfg, seed=8)), 1.0)]
    assert a == b
    assert a != c


def test_bytes_do_not_depend_on_how_observations_are_chunked() -> None:
    def payloads(step_ns: int) -> list[bytes]:
        tracker = VirtualTracker(TrackerConfig(outlier_probability=0.1, drop_probability=0.1))
        for t in range(0, 500 * MS + 1, step_ns):  # both end with an observation at 500 ms
            tracker.observe(t, P)
        return [d.payload for d in tracker.due_deliveries(10**10)]

    coarse, fine = payloads(4 * MS), payloads(MS // 4)
    assert len(coarse) >= 20
    assert coarse == fine


def test_1000_samples_per_second_in_50_datagrams_of_20() -> None:
    deliveries = run(VirtualTracker(IDEAL), 1.0)
    assert len(deliveries) == 50
    assert [d.sequence for d in deliveries] == list(range(50))
    decoded = [codec.unpack(d.payload) for d in deliveries]
    assert all(len(d.samples) == 20 and d.sender_id == IDEAL.sender_id for d in decoded)
    t = np.array([s.t_ns for d in decoded for s in d.samples])
    np.testing.assert_array_equal(t, np.arange(1000) * MS)


def test_sequence_numbers_wrap() -> None:
    cfg = dataclasses.replace(IDEAL, first_sequence=2**32 - 2)
    seqs = [d.sequence for d in run(VirtualTracker(cfg), 0.1)]
    assert seqs == [2**32 - 2, 2**32 - 1, 0, 1, 2]


def test_tracker_timestamps_follow_offset_and_drift() -> None:
    cfg = TrackerConfig(clock_offset_s=0.5, clock_drift=15e-6, noise_floor_m=0.0,
                        noise_per_m=0.0, jitter_s=0.0)
    # The truth moves 1 m per second along x, so x reads back the sim time of each sample.
    got = samples(run(VirtualTracker(cfg), 2.0, position=lambda t: np.array([t * 1e-9, 0, 0])))
    t_ns = np.array([s.t_ns for s in got])
    sim_ns = np.array([s.position[0] for s in got]) * 1e9
    np.testing.assert_array_equal(np.diff(t_ns), MS)  # the tracker's own 1 kHz grid
    expected = sim_ns * (1 + 15e-6) + 0.5e9
    assert np.max(np.abs(t_ns - expected)) <= 1.0  # ns
    assert len(got) == 2000  # 2 s of sim time are 2.00003 s of tracker time


def test_noise_std_and_sigma_at_a_known_distance() -> None:
    cfg = TrackerConfig()  # the tracker at the base's origin
    truth = np.array([3.0, 0.0, 0.0])  # 3 m: σ = 7.5 µm + 3 µm/m · 3 m = 16.5 µm
    got = samples(run(VirtualTracker(cfg), 20.0, step_ns=10 * MS, position=lambda t: truth))
    err = np.array([s.position for s in got]) - truth
    assert err.shape[0] > 19_000
    std = err.std(axis=0)
    np.testing.assert_allclose(std, 16.5e-6, rtol=0.05)
    assert np.all(np.abs(err.mean(axis=0)) < 1e-6)
    np.testing.assert_allclose([s.sigma for s in got], 16.5e-6, rtol=1e-6)  # float32 on wire


@pytest.mark.parametrize("batch", [1, 20])
def test_latency_fifo_delivery_never_reorders(batch: int) -> None:
    cfg = dataclasses.replace(IDEAL, samples_per_datagram=batch, latency_s=3e-3, jitter_s=0.3e-3)
    tracker = VirtualTracker(cfg)
    deliveries: list[Delivery] = []
    for t in range(0, 2000 * MS, MS):
        tracker.observe(t, P)
        now = tracker.due_deliveries(t)
        assert all(d.deliver_ns <= t for d in now)
        deliveries += now
    deliver = np.array([d.deliver_ns for d in deliveries])
    measured = np.array([d.measured_ns for d in deliveries])
    delay = deliver - measured
    assert np.all(delay >= 3e6 - 0.3e6)  # the floor: latency - jitter
    assert np.all(np.diff(deliver) >= 0)
    assert [d.sequence for d in deliveries] == sorted(d.sequence for d in deliveries)
    assert abs(np.median(delay) - 3e6) < 0.1e6


def test_latency_with_reordering_allowed_stays_within_jitter() -> None:
    cfg = dataclasses.replace(IDEAL, samples_per_datagram=1, jitter_s=0.3e-3, allow_reorder=True)
    deliveries = run(VirtualTracker(cfg), 2.0)
    delay = np.array([d.deliver_ns - d.measured_ns for d in deliveries])
    assert np.all(delay >= 3e6 - 0.3e6) and np.all(delay <= 3e6 + 1.5e6)
    assert np.std(delay) == pytest.approx(0.3e6, rel=0.1)
    seq = np.array([d.sequence for d in deliveries])
    assert np.any(np.diff(seq) < 0)  # jitter of 0.3 ms at 1 ms spacing does reorder
    # ...but only by jitter: a datagram overtakes others measured at most 6σ earlier.
    assert np.mean(delay) == pytest.approx(3e6, abs=0.05e6)
    measured = np.array([d.measured_ns for d in deliveries])
    assert np.all(np.maximum.accumulate(measured) - measured <= 6 * 0.3e6)


def test_drops_at_the_configured_rate() -> None:
    cfg = dataclasses.replace(IDEAL, samples_per_datagram=1, drop_probability=0.1)
    tracker = VirtualTracker(cfg)
    deliveries = run(tracker, 5.0)
    n = tracker.counters.datagrams
    assert n == 5000
    lost = n - len(deliveries)
    assert lost == tracker.counters.dropped
    sd = np.sqrt(n * 0.1 * 0.9)
    assert abs(lost - 0.1 * n) < 4 * sd
    # A lost datagram still consumed its sequence number: the receiver sees the gap.
    assert max(d.sequence for d in deliveries) == n - 1


def test_scheduled_beam_break() -> None:
    cfg = dataclasses.replace(IDEAL, beam_breaks=((0.3, 0.1),))
    got = samples(run(VirtualTracker(cfg), 1.0))
    t = np.array([s.t_ns for s in got])
    broken = np.array([bool(s.status & Status.BEAM_BROKEN) for s in got])
    valid = np.array([bool(s.status & Status.VALID) for s in got])
    inside = (t >= 300 * MS) & (t < 400 * MS)
    np.testing.assert_array_equal(broken, inside)
    np.testing.assert_array_equal(valid, ~inside)
    assert broken.sum() == 100
    assert all(s.position == (0.0, 0.0, 0.0) and s.sigma == (0.0, 0.0, 0.0)
               for s, b in zip(got, broken, strict=True) if b)


def test_random_beam_breaks_have_their_rate_and_duration() -> None:
    cfg = dataclasses.replace(IDEAL, beam_break_rate_hz=2.0, beam_break_mean_s=0.05)
    tracker = VirtualTracker(cfg)
    got = samples(run(tracker, 20.0, step_ns=5 * MS))
    broken = np.array([bool(s.status & Status.BEAM_BROKEN) for s in got], dtype=int)
    starts = int(np.sum(np.diff(broken) == 1))
    assert 20 <= starts <= 65  # Poisson, mean ≈ 2/s · 20 s · (1 − 0.1 broken fraction)
    fraction = broken.mean()  # ≈ 0.1/(1 + 0.1)
    assert 0.04 < fraction < 0.16
    assert tracker.counters.beam_broken_samples == broken.sum()


def test_outliers_at_their_rate_with_their_magnitude() -> None:
    cfg = dataclasses.replace(IDEAL, noise_floor_m=1e-7, noise_per_m=0.0,
                              outlier_probability=0.05, outlier_magnitude_m=2e-3)
    tracker = VirtualTracker(cfg)
    got = samples(run(tracker, 5.0, step_ns=5 * MS))
    err = np.linalg.norm(np.array([s.position for s in got]) - P, axis=1)
    out = err > 1e-3
    n = len(got)
    assert abs(out.sum() - 0.05 * n) < 4 * np.sqrt(n * 0.05 * 0.95)
    assert out.sum() == tracker.counters.outliers
    np.testing.assert_allclose(err[out], 2e-3, atol=1e-6)
    assert np.all(err[~out] < 1e-6)
    assert all(s.status == Status.VALID for s in got)  # the tracker does not know


def test_orientation_every_10th_sample_from_a_truth_callable() -> None:
    q_true = np.array([np.cos(0.3), 0.0, 0.0, np.sin(0.3)])
    cfg = dataclasses.replace(IDEAL, orientation_every=10, orientation_sigma_rad=1e-4)
    tracker = VirtualTracker(cfg, truth=lambda: P, truth_orientation=lambda: q_true)
    payloads: list[bytes] = []
    for t in range(0, 1000 * MS, MS):
        payloads += tracker.due(t)
    payloads += tracker.due(2000 * MS)
    got = [s for p in payloads for s in codec.unpack(p).samples]
    assert len(got) >= 980
    fresh = [i for i, s in enumerate(got) if s.status & Status.ORIENTATION_VALID]
    assert fresh == list(range(0, len(got), 10))
    for s in got:
        assert s.orientation is not None and s.orientation_sigma == pytest.approx(1e-4)
        q = np.array(s.orientation)
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
        assert abs(float(q @ q_true)) > 1 - 1e-6
    # Between fresh samples the quaternion is held (not valid), identical to the last fresh one.
    assert got[1].orientation == got[0].orientation
    np.testing.assert_allclose([s.position for s in got], np.tile(P, (len(got), 1)), atol=2e-4)


def test_observations_must_not_go_back() -> None:
    tracker = VirtualTracker(IDEAL)
    tracker.observe(5 * MS, P)
    with pytest.raises(TrackerError):
        tracker.observe(4 * MS, P)


@pytest.mark.parametrize("change", [
    {"rate_hz": 0.0}, {"jitter_s": -1e-4}, {"latency_s": -1e-3}, {"samples_per_datagram": 0},
    {"samples_per_datagram": 51}, {"drop_probability": 1.0}, {"outlier_probability": -0.1},
    {"beam_breaks": ((0.1, 0.0),)}, {"noise_floor_m": float("nan")}, {"clock_drift": 0.01},
    {"orientation_every": -1}, {"sender_id": -1},
])
def test_bad_config_is_a_config_error(change: dict[str, object]) -> None:
    with pytest.raises(ConfigError):
        TrackerConfig(**change)  # type: ignore[arg-type]


@pytest.mark.parametrize("host", ["192.0.2.1", "0.0.0.0", "10.0.0.1", "::", "example.invalid"])
def test_udp_sender_refuses_non_loopback(host: str) -> None:
    with pytest.raises(ConfigError):
        UdpSender((host, 40000))


def test_udp_sender_non_loopback_needs_the_flag() -> None:
    with UdpSender(("192.0.2.1", 40000), allow_non_loopback=True) as sender:  # nothing sent
        assert sender.address == ("192.0.2.1", 40000)
    sender.close()  # idempotent


def test_end_to_end_over_udp_on_loopback() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(2.0)
        cfg = TrackerConfig(orientation_every=10, outlier_probability=0.01, seed=3)
        tracker = VirtualTracker(cfg, truth=lambda: P)
        sent: list[bytes] = []
        with UdpSender(rx.getsockname(), source=("127.0.0.1", 0)) as sender:
            source = sender.local_address
            for t in range(0, 300 * MS, MS):
                due = tracker.due(t)
                assert sender.send_all(due) == len(due)
                sent += due
            assert sender.errors == 0
        assert len(sent) >= 14
        received = []
        for _ in sent:
            data, addr = rx.recvfrom(65536)
            assert addr == source
            received.append(codec.unpack(data))
    assert received == [codec.unpack(p) for p in sent]
    assert [d.sequence for d in received] == list(range(len(sent)))
    assert all(s.status & Status.VALID for d in received for s in d.samples)
