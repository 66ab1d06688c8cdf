"""``hil tracker listen``: what a live tracker stream looks like, before anything moves.

Per report interval: the sample rate measured on the tracker's own timestamps (not on arrival
times, which the network bunches), datagrams per second, the share of valid and of beam-broken
samples, the arrival-minus-timestamp spread (latency jitter plus clock drift; the absolute latency
is not observable without a common clock, so its median includes the clock offset), and every
loss and rejection the receiver counted.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivers.tracker.codec import Status
from drivers.tracker.receiver import Counters, TrackerSource


@dataclass
class ListenStats:
    """Figures over the datagrams seen in one interval."""

    samples: int = 0
    datagrams: int = 0
    valid: int = 0
    beam_broken: int = 0
    first_t_ns: int | None = None
    last_t_ns: int | None = None
    delays_ns: list[int] = field(default_factory=list)  # arrival - last timestamp, per datagram
    spacings_ns: list[float] = field(default_factory=list)  # mean sample spacing, per datagram

    @property
    def rate_hz(self) -> float:
        """The tracker's sample rate on its own clock: 1 / the median sample spacing within
        datagrams (drops between datagrams do not lower it); 0 if nothing to measure."""
        if not self.spacings_ns:
            return 0.0
        return 1e9 / float(np.median(self.spacings_ns))

    def line(self, counters: Counters, seconds: float) -> str:
        rate = f"{self.rate_hz:8.1f} samples/s"
        if not self.samples:
            return f"  no samples  (lost {counters.lost}, rejected {counters.rejected})"
        d = np.asarray(self.delays_ns, dtype=float) / 1e6
        spread = float(d.max() - d.min()) if d.size else 0.0
        rejected = {k: v for k, v in counters.as_dict().items()
                    if v and k not in ("datagrams", "samples", "lost", "user_stamped")}
        return (f"  {rate}  {self.datagrams / seconds:6.1f} datagrams/s  valid "
                f"{100.0 * self.valid / self.samples:5.1f} %  beam broken "
                f"{100.0 * self.beam_broken / self.samples:5.1f} %  arrival-timestamp median "
                f"{float(np.median(d)):.3f} ms spread {spread:.3f} ms  lost {counters.lost}"
                + (f"  rejected {rejected}" if rejected else "")
                + (f"  user-stamped {counters.user_stamped}" if counters.user_stamped else ""))


def collect(source: TrackerSource, stats: ListenStats, timeout: float) -> None:
    """Read what arrives within ``timeout`` s into ``stats``."""
    for received in source.read_datagrams(timeout):
        samples = received.datagram.samples
        stats.datagrams += 1
        stats.samples += len(samples)
        for s in samples:
            status = Status(s.status)
            stats.valid += bool(status & Status.VALID)
            stats.beam_broken += bool(status & Status.BEAM_BROKEN)
            if stats.first_t_ns is None:
                stats.first_t_ns = s.t_ns
            stats.last_t_ns = s.t_ns
        stats.delays_ns.append(received.recv_ns - samples[-1].t_ns)
        if len(samples) > 1 and samples[-1].t_ns > samples[0].t_ns:
            stats.spacings_ns.append((samples[-1].t_ns - samples[0].t_ns) / (len(samples) - 1))


def listen(source: TrackerSource, *, seconds: float, interval: float = 1.0,
           say: Callable[[str], None] = print,
           clock: Callable[[], float] = time.monotonic) -> ListenStats:
    """Report every ``interval`` s for ``seconds`` s; returns the figures of the whole run."""
    say(f"  receive times: {source.timestamping}")
    total = ListenStats()
    end = clock() + seconds
    while clock() < end:
        stats = ListenStats()
        stop = min(end, clock() + interval)
        started = clock()
        while (now := clock()) < stop:
            collect(source, stats, min(0.05, stop - now))
        for name in ("samples", "datagrams", "valid", "beam_broken"):
            setattr(total, name, getattr(total, name) + getattr(stats, name))
        total.delays_ns += stats.delays_ns
        total.spacings_ns += stats.spacings_ns
        total.first_t_ns = total.first_t_ns if total.first_t_ns is not None \
            else stats.first_t_ns
        total.last_t_ns = stats.last_t_ns if stats.last_t_ns is not None else total.last_t_ns
        say(stats.line(source.counters, max(1e-9, clock() - started)))
    return total
