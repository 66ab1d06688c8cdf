"""A virtual AT960-like laser tracker: samples the plant's TCP and sends it as tracker
datagrams (the bytes of :mod:`drivers.tracker.codec`, nothing else), seeded and in lock-step.
Model: docs/virtual-tracker-model.md.
"""

from __future__ import annotations

import heapq
import ipaddress
import math
import socket
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from types import TracebackType

import numpy as np

from drivers.errors import ConfigError, TrackerError
from drivers.tracker import codec
from drivers.tracker.codec import Datagram, Sample, Status
from sim_target.tracker_placement import Placer, TrackerPlacement, matrix_to_quat

#: Sequence numbers wrap at this modulus (the codec's field width).
SEQUENCE_MODULUS: int = 2**32  # the codec's u32 sequence field
_VALID, _BEAM_BROKEN = int(Status.VALID), int(Status.BEAM_BROKEN)
_ORIENTATION_VALID = int(Status.ORIENTATION_VALID)
_IDENTITY_Q = (1.0, 0.0, 0.0, 0.0)

Vec3 = tuple[float, float, float]


def _require(ok: bool, key: str, allowed: str, value: object) -> None:
    if not ok:
        raise ConfigError(f"tracker: {key} = {value!r} is out of range; allowed: {allowed}")


@dataclass(frozen=True)
class TrackerConfig:
    """Constant configuration of a :class:`VirtualTracker`; validated on construction.

    Attributes:
        rate_hz: measurement rate in the tracker's clock (Hz), 1–100 000.
        clock_offset_s: tracker clock minus sim clock at sim time 0 (s).
        clock_drift: tracker clock rate error (s/s; 15e-6 = 15 µs/s), |drift| < 1e-3.
        noise_floor_m: position noise std at zero distance, per axis (m).
        noise_per_m: growth of the noise std with distance to the tracker (m/m).
        placement: where the tracker stands in the cell (its origin and axes in the robot's
            base frame) and the reflector's offset from the TCP; it measures and sends the
            reflector's position and the probe's orientation in its own frame. Default: at the
            base's origin, with its axes, the reflector at the TCP.
        latency_s: mean delay from the last sample of a datagram to its delivery (s).
        jitter_s: std of the delay (s); one-sided: the delay is at least
            ``latency_s − jitter_s`` (and never negative), mean ``latency_s``.
        allow_reorder: let jitter reorder datagrams (default FIFO, like loopback).
        samples_per_datagram: samples per datagram, 1..``codec.MAX_SAMPLES``.
        drop_probability: probability that a datagram is lost, [0, 1).
        beam_break_rate_hz: mean number of random beam breaks per second of sim time.
        beam_break_mean_s: mean duration of a random beam break (s).
        beam_breaks: scheduled breaks ``((start_s, duration_s), ...)`` in sim time.
        outlier_probability: probability that a sample is an outlier, [0, 1].
        outlier_magnitude_m: displacement of an outlier (m).
        orientation_every: every n-th sample carries orientation; 0 = 3-DoF reflector only.
        orientation_sigma_rad: orientation noise std per axis (rad).
        sender_id: sender id written to every datagram, u32.
        first_sequence: sequence number of the first datagram.
        seed: seed of ``numpy.random.default_rng``.
    """

    rate_hz: float = 1000.0
    clock_offset_s: float = 0.5
    clock_drift: float = 15e-6
    noise_floor_m: float = 7.5e-6
    noise_per_m: float = 3e-6
    placement: TrackerPlacement = field(default_factory=TrackerPlacement)
    latency_s: float = 3e-3
    jitter_s: float = 0.3e-3
    allow_reorder: bool = False
    samples_per_datagram: int = 20
    drop_probability: float = 0.0
    beam_break_rate_hz: float = 0.0
    beam_break_mean_s: float = 0.2
    beam_breaks: tuple[tuple[float, float], ...] = ()
    outlier_probability: float = 0.0
    outlier_magnitude_m: float = 2e-3
    orientation_every: int = 0
    orientation_sigma_rad: float = 1e-4
    sender_id: int = 1
    first_sequence: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        finite = all(math.isfinite(float(v)) for v in (
            self.rate_hz, self.clock_offset_s, self.clock_drift, self.noise_floor_m,
            self.noise_per_m, self.latency_s, self.jitter_s, self.drop_probability,
            self.beam_break_rate_hz, self.beam_break_mean_s, self.outlier_probability,
            self.outlier_magnitude_m, self.orientation_sigma_rad))
        _require(finite, "all numbers", "finite", self)
        _require(1.0 <= self.rate_hz <= 1e5, "rate_hz", "1..100000 Hz", self.rate_hz)
        _require(abs(self.clock_drift) < 1e-3, "clock_drift", "|drift| < 1e-3 s/s",
                 self.clock_drift)
        _require(self.noise_floor_m >= 0, "noise_floor_m", ">= 0 m", self.noise_floor_m)
        _require(self.noise_per_m >= 0, "noise_per_m", ">= 0 m/m", self.noise_per_m)
        _require(isinstance(self.placement, TrackerPlacement), "placement",
                 "a TrackerPlacement", self.placement)
        _require(self.latency_s >= 0, "latency_s", ">= 0 s", self.latency_s)
        _require(self.jitter_s >= 0, "jitter_s", ">= 0 s", self.jitter_s)
        _require(1 <= self.samples_per_datagram <= codec.MAX_SAMPLES, "samples_per_datagram",
                 f"1..{codec.MAX_SAMPLES}", self.samples_per_datagram)
        _require(0 <= self.drop_probability < 1, "drop_probability", "[0, 1)",
                 self.drop_probability)
        _require(self.beam_break_rate_hz >= 0, "beam_break_rate_hz", ">= 0 /s",
                 self.beam_break_rate_hz)
        _require(self.beam_break_mean_s > 0, "beam_break_mean_s", "> 0 s",
                 self.beam_break_mean_s)
        for start, duration in self.beam_breaks:
            _require(start >= 0 and duration > 0, "beam_breaks",
                     "(start_s >= 0, duration_s > 0) pairs", (start, duration))
        _require(0 <= self.outlier_probability <= 1, "outlier_probability", "[0, 1]",
                 self.outlier_probability)
        _require(self.outlier_magnitude_m >= 0, "outlier_magnitude_m", ">= 0 m",
                 self.outlier_magnitude_m)
        _require(self.orientation_every >= 0, "orientation_every", ">= 0 (0 = off)",
                 self.orientation_every)
        _require(self.orientation_sigma_rad >= 0, "orientation_sigma_rad", ">= 0 rad",
                 self.orientation_sigma_rad)
        _require(0 <= self.sender_id < 2**32, "sender_id", "0..2**32-1", self.sender_id)
        _require(0 <= self.first_sequence < SEQUENCE_MODULUS, "first_sequence",
                 f"0..{SEQUENCE_MODULUS - 1}", self.first_sequence)


@dataclass(frozen=True)
class Delivery:
    """One datagram handed to the network.

    Attributes:
        deliver_ns: sim time at which it arrives (ns).
        measured_ns: sim time of its last sample (ns).
        sequence: its sequence number.
        payload: the packed datagram (codec bytes).
    """

    deliver_ns: int
    measured_ns: int
    sequence: int
    payload: bytes


@dataclass
class TrackerCounters:
    """What the virtual tracker has produced so far (counts)."""

    samples: int = 0
    datagrams: int = 0
    dropped: int = 0
    outliers: int = 0
    beam_broken_samples: int = 0


class VirtualTracker:
    """A seeded, lock-step virtual laser tracker.

    Every delay runs in simulated time: call :meth:`observe` or :meth:`observe_pose` (or let
    :meth:`due` read ``truth``) once per plant step, then send what :meth:`due` returns, e.g.
    with :class:`UdpSender` (loopback only by default). Observations are the TCP's true pose in
    the robot's base frame; what the tracker measures and sends is the reflector in its own
    frame (``config.placement``).

    Args:
        config: the tracker's constant configuration.
        truth: optional callable returning the true TCP position (m, ``(3,)``); when given,
            :meth:`due` reads it at every call. Otherwise push positions with :meth:`observe`.
        truth_orientation: optional callable returning the true TCP orientation as a unit
            quaternion ``(w, x, y, z)``; identity if absent. Read at each observation.
        record_truth: keep ``(sim_ns, tracker_ns, true position)`` of every sample for
            :meth:`take_truth` (the reflector, tracker frame; grows until taken; for tests and
            benchmarks).
    """

    def __init__(
        self, config: TrackerConfig, truth: Callable[[], np.ndarray] | None = None, *,
        truth_orientation: Callable[[], np.ndarray] | None = None, record_truth: bool = False,
    ) -> None:
        self.config = config
        self.counters = TrackerCounters()
        self._truth = truth
        self._truth_q = truth_orientation
        (self._rng_noise, self._rng_outlier, self._rng_beam, self._rng_orient,
         self._rng_net) = np.random.default_rng(config.seed).spawn(5)
        k = config.samples_per_datagram
        self._k = k
        self._period_ns = round(1e9 / config.rate_hz)
        self._offset_ns = round(config.clock_offset_s * 1e9)
        self._scale = 1.0 + config.clock_drift
        placer = Placer(config.placement)
        self._placer = None if placer.identity else placer
        #: the TCP's orientation is needed: for the reflector offset or a 6-DoF probe
        self._wants_orientation = placer.has_offset or config.orientation_every > 0
        self._latency_ns = config.latency_s * 1e9
        self._jitter_ns = config.jitter_s * 1e9
        # Batch buffers, filled one row per sample: sim ns, tracker ns, truth (m), quaternion.
        self._buf_sim = [0.0] * k
        self._buf_tau = [0] * k
        self._buf_pos: list[Vec3] = [(0.0, 0.0, 0.0)] * k
        self._buf_q: list[tuple[float, ...]] = [_IDENTITY_Q] * k
        self._n = 0
        self._next_tau: int | None = None
        self._prev: tuple[int, Vec3, tuple[float, ...]] | None = None
        self._sample_index = 0
        self._sequence = config.first_sequence
        self._last_deliver_ns = -(2**62)
        self._fifo: deque[Delivery] = deque()
        self._heap: list[tuple[int, int, Delivery]] = []
        self._pushed = 0
        self._breaks = sorted((s * 1e9, (s + d) * 1e9) for s, d in config.beam_breaks)
        self._random_break_next = (self._rng_beam.exponential(1e9 / config.beam_break_rate_hz)
                                   if config.beam_break_rate_hz > 0 else math.inf)
        self._last_q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
        self._record = record_truth
        self._truth_log: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    # ---------------------------------------------------------------- clock
    def tracker_time_ns(self, sim_ns: float) -> int:
        """The tracker clock (ns) at sim time ``sim_ns`` (ns)."""
        return round(sim_ns * self._scale) + self._offset_ns

    def sim_time_ns(self, tracker_ns: int) -> float:
        """The sim time (ns, float) at which the tracker clock reads ``tracker_ns`` (ns)."""
        return (tracker_ns - self._offset_ns) / self._scale

    # ---------------------------------------------------------------- input
    def observe(self, sim_ns: int, position: np.ndarray,
                orientation: np.ndarray | None = None) -> None:
        """Push the true TCP position (m, ``(3,)``, base frame) at sim time ``sim_ns`` (ns),
        with its orientation (a unit quaternion ``(w, x, y, z)``, base ← TCP; None: the base's
        axes), which places the reflector (``placement.reflector_offset_m``) and is what a
        6-DoF probe reports.

        Generates every tracker sample measured in ``(previous observation, sim_ns]``, the truth
        (the reflector in the tracker's frame) interpolated linearly between the two
        observations. Observations must not go back.
        """
        x, y, z = np.asarray(position, dtype=float).tolist()
        p: Vec3 = (x, y, z)
        q: tuple[float, ...]
        if self._placer is not None:
            p, q = self._placer.to_tracker(
                p, None if orientation is None
                else np.asarray(orientation, dtype=float).tolist())
            x, y, z = p
        else:
            q = (_IDENTITY_Q if orientation is None
                 else tuple(np.asarray(orientation, dtype=float).tolist()))
        prev = self._prev
        if prev is None:
            # First sample: the first tick of the tracker grid at or after this instant.
            tau0 = self.tracker_time_ns(sim_ns)
            self._next_tau = -(-tau0 // self._period_ns) * self._period_ns
            prev = (sim_ns, p, q)
        elif sim_ns < prev[0]:
            raise TrackerError(f"observation at {sim_ns} ns is before the previous one "
                               f"({prev[0]} ns)")
        t0, (x0, y0, z0), _ = prev
        span = sim_ns - t0
        if span > 0:  # m/ns, once per observation
            sx, sy, sz = (x - x0) / span, (y - y0) / span, (z - z0) / span
        tau = self._next_tau
        assert tau is not None
        t = self.sim_time_ns(tau)
        while t <= sim_ns:
            row = self._n
            self._buf_sim[row] = t
            self._buf_tau[row] = tau
            if span > 0:
                dt = t - t0
                self._buf_pos[row] = (x0 + sx * dt, y0 + sy * dt, z0 + sz * dt)
            else:
                self._buf_pos[row] = p
            self._buf_q[row] = q
            self._n = row + 1
            if self._n == self._k:
                self._emit()
            tau += self._period_ns
            t = self.sim_time_ns(tau)
        self._next_tau = tau
        self._prev = (sim_ns, p, q)

    def observe_pose(self, sim_ns: int, position: np.ndarray, rotation: np.ndarray) -> None:
        """:meth:`observe` of the TCP at ``position`` (m, ``(3,)``) with ``rotation``
        (``(3, 3)``, base ← TCP), both in the base frame: the rotation is used (converted to a
        quaternion) only when the reflector has an offset or the probe reports orientation."""
        if self._wants_orientation:
            self.observe(sim_ns, position, np.array(matrix_to_quat(rotation)))
        else:
            self.observe(sim_ns, position)

    def due_deliveries(self, sim_ns: int) -> list[Delivery]:
        """Deliveries whose arrival time is at or before ``sim_ns`` (ns), in arrival order.

        If a ``truth`` callable was given, it is observed at ``sim_ns`` first.
        """
        if self._truth is not None:
            self.observe(sim_ns, self._truth(),
                         None if self._truth_q is None else self._truth_q())
        out: list[Delivery] = []
        fifo, heap = self._fifo, self._heap
        while fifo and fifo[0].deliver_ns <= sim_ns:
            out.append(fifo.popleft())
        while heap and heap[0][0] <= sim_ns:
            out.append(heapq.heappop(heap)[2])
        return out

    def due(self, sim_ns: int) -> list[bytes]:
        """Packed datagrams whose delivery time has come at sim time ``sim_ns`` (ns)."""
        return [d.payload for d in self.due_deliveries(sim_ns)]

    def take_truth(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Recorded truth since the last call: sim ns ``(n,)``, tracker ns ``(n,)``, m ``(n, 3)``.

        Only with ``record_truth=True``; samples of datagrams still being filled are not in it.
        """
        log, self._truth_log = self._truth_log, []
        if not log:
            return np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros((0, 3))
        sims, taus, poss = zip(*log, strict=True)
        return np.concatenate(sims), np.concatenate(taus), np.concatenate(poss)

    # ---------------------------------------------------------------- batch
    def _beam_broken(self, t: list[float]) -> list[bool]:
        """Which of the sample sim times ``t`` (ns, ``k``) fall inside a beam break."""
        cfg = self.config
        end = t[-1]
        while self._random_break_next <= end:
            start = self._random_break_next
            stop = start + self._rng_beam.exponential(cfg.beam_break_mean_s * 1e9)
            self._breaks.append((start, stop))
            self._random_break_next = stop + self._rng_beam.exponential(
                1e9 / cfg.beam_break_rate_hz)
        mask = [False] * len(t)
        first = t[0]
        keep: list[tuple[float, float]] = []
        for start, stop in self._breaks:
            if stop > first:
                keep.append((start, stop))
                mask = [m or start <= ti < stop for m, ti in zip(mask, t, strict=True)]
        self._breaks = keep
        return mask

    def _emit(self) -> None:
        cfg, k = self.config, self._k
        self._n = 0
        floor, per_m, magnitude = cfg.noise_floor_m, cfg.noise_per_m, cfg.outlier_magnitude_m
        # the draws of shape (k, 3), flat: the same numbers, a cheaper call
        noise = _triples(self._rng_noise.standard_normal(3 * k).tolist())
        if cfg.outlier_probability > 0:
            outlier = [r < cfg.outlier_probability
                       for r in self._rng_outlier.random(k).tolist()]
            direction = _triples(self._rng_outlier.standard_normal(3 * k).tolist())
        else:  # never an outlier: the outlier stream is never seen, no need to draw it
            outlier, direction = [False] * k, _triples([0.0] * (3 * k))
        broken = self._beam_broken(self._buf_sim)
        meas: list[Vec3] = []
        sigmas: list[float] = []
        status: list[int] = []
        outliers = 0
        for (x, y, z), (nx, ny, nz), is_outlier, (ox, oy, oz), is_broken in zip(
                self._buf_pos, noise, outlier, direction, broken, strict=True):
            if is_broken:
                meas.append((0.0, 0.0, 0.0))
                sigmas.append(0.0)
                status.append(_BEAM_BROKEN)
                continue
            # in the tracker's frame: the distance to the tracker is the norm
            sigma = floor + per_m * math.sqrt(x * x + y * y + z * z)
            mx, my, mz = x + nx * sigma, y + ny * sigma, z + nz * sigma
            if is_outlier:
                norm = math.sqrt(ox * ox + oy * oy + oz * oz)
                mx += magnitude * ox / norm
                my += magnitude * oy / norm
                mz += magnitude * oz / norm
                outliers += 1
            meas.append((mx, my, mz))
            sigmas.append(sigma)
            status.append(_VALID)
        index = self._sample_index
        self._sample_index += k
        quats: list[tuple[float, float, float, float] | None] = [None] * k
        q_sigma: list[float | None] = [None] * k
        if cfg.orientation_every:
            # Every sample carries a quaternion (the codec's rule); only fresh ones are valid,
            # the others repeat the last fresh one (the unit one before the first).
            noise_q = self._rng_orient.standard_normal((k, 3)) * cfg.orientation_sigma_rad
            q_sigma = [cfg.orientation_sigma_rad] * k
            last = self._last_q
            for r in range(k):
                if (index + r) % cfg.orientation_every == 0 and not broken[r]:
                    last = _perturb(self._buf_q[r], noise_q[r])
                    status[r] |= _ORIENTATION_VALID
                quats[r] = last
            self._last_q = last
        c = self.counters
        c.samples += k
        c.outliers += outliers
        c.beam_broken_samples += sum(broken)
        if self._record:
            self._truth_log.append((np.array(self._buf_sim), np.array(self._buf_tau, np.int64),
                                    np.array(self._buf_pos)))
        taus = self._buf_tau
        samples = tuple(Sample(taus[i], status[i], meas[i], (sigmas[i],) * 3, quats[i],
                               q_sigma[i]) for i in range(k))
        sequence = self._sequence
        self._sequence = (sequence + 1) % SEQUENCE_MODULUS
        c.datagrams += 1
        jitter = (min(float(self._rng_net.exponential()), 6.0) - 1.0) * self._jitter_ns
        lost = bool(self._rng_net.random() < cfg.drop_probability)
        if lost:
            c.dropped += 1
            return
        measured = math.ceil(self._buf_sim[-1])
        deliver = max(measured + round(self._latency_ns + jitter), measured)
        payload = codec.pack(Datagram(cfg.sender_id, sequence, samples))
        if cfg.allow_reorder:
            self._pushed += 1
            heapq.heappush(self._heap, (deliver, self._pushed,
                                        Delivery(deliver, measured, sequence, payload)))
        else:
            deliver = max(deliver, self._last_deliver_ns)
            self._last_deliver_ns = deliver
            self._fifo.append(Delivery(deliver, measured, sequence, payload))


def _triples(flat: list[float]) -> Iterator[Vec3]:
    """``(x, y, z)`` rows of a flat list (an array of shape ``(n, 3)`` in C order)."""
    it = iter(flat)
    return zip(it, it, it, strict=True)


def _perturb(q: Sequence[float], rotvec: np.ndarray) -> tuple[float, float, float, float]:
    """``q ⊗ exp(rotvec/2)``: unit quaternion ``(w, x, y, z)`` turned by a small rotation (rad)."""
    angle = float(np.linalg.norm(rotvec))
    half = 0.5 * angle
    v = rotvec * (math.sin(half) / angle) if angle > 0 else np.zeros(3)
    w1, x1, y1, z1 = (float(x) for x in q)
    w2, x2, y2, z2 = math.cos(half), float(v[0]), float(v[1]), float(v[2])
    out = np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])
    out /= np.linalg.norm(out)
    return (float(out[0]), float(out[1]), float(out[2]), float(out[3]))


class UdpSender:
    """Sends packed datagrams to one address; loopback only unless explicitly allowed.

    Args:
        address: ``(host, port)`` destination; host a literal IP or ``"localhost"``.
        source: optional ``(host, port)`` to bind, so a receiver can filter on the source.
        allow_non_loopback: permit a destination outside 127.0.0.0/8 and ::1.

    Raises:
        ConfigError: a non-loopback or unparsable address without the flag.
    """

    def __init__(self, address: tuple[str, int], *,
                 source: tuple[str, int] | None = None,
                 allow_non_loopback: bool = False) -> None:
        host, port = address
        host = "127.0.0.1" if host == "localhost" else host
        try:
            ip = ipaddress.ip_address(host)
        except ValueError as exc:
            raise ConfigError(f"tracker sender: address {host!r} is not a literal IP") from exc
        if not ip.is_loopback and not allow_non_loopback:
            raise ConfigError(f"tracker sender: {host} is not a loopback address; pass "
                              f"allow_non_loopback=True to send elsewhere")
        _require(0 < port <= 0xFFFF, "sender port", "1..65535", port)
        self.address = (host, int(port))
        self.errors = 0
        self.sent = 0
        family = socket.AF_INET6 if ip.version == 6 else socket.AF_INET
        self._sock: socket.socket | None = socket.socket(family, socket.SOCK_DGRAM)
        if source is not None:
            try:
                self._sock.bind(source)
            except OSError as exc:
                self._sock.close()
                raise ConfigError(f"tracker sender: cannot bind {source}: {exc}") from exc

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The socket's own ``(host, port)`` (the source a receiver sees), ``None`` if closed."""
        if self._sock is None:
            return None
        host, port = self._sock.getsockname()[:2]
        return (str(host), int(port))

    def send(self, payload: bytes) -> bool:
        """Send one datagram; ``False`` (counted in ``errors``) if the OS refused it."""
        if self._sock is None:
            self.errors += 1
            return False
        try:
            self._sock.sendto(payload, self.address)
        except OSError:
            self.errors += 1
            return False
        self.sent += 1
        return True

    def send_all(self, payloads: Sequence[bytes]) -> int:
        """Send every datagram in order; returns how many were sent."""
        return sum(self.send(p) for p in payloads)

    def close(self) -> None:
        """Close the socket; safe to call again."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> UdpSender:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
