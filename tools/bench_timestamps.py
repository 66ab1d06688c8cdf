"""Benchmark: kernel (SO_TIMESTAMPNS) against user-space receive times of tracker datagrams.

Run: ``.venv/bin/python tools/bench_timestamps.py`` (``--seconds S``, default 10;
``--sender-period-us P``, default 999; ``--json``). Linux only. About S + 1 s.

A free-running sender (a process of its own, 1 datagram per ``P`` µs on its own absolute
deadlines, paced as the reader is, each sample stamped ``time.monotonic_ns()`` when it is sent;
0.1 % faster than the reader by default, so that the phase between the two sweeps the whole
cycle once a second, as a tracker's clock drifting against the controller's does) streams to a
``UdpTrackerSource`` on 127.0.0.1 with kernel stamps, read once per 1 ms cycle with
``read_datagrams(0.0)`` paced by ``drivers.canopen.pacing.PacedClock`` as the external rig's
master paces it. Per datagram: the
user-space stamp (the source's clock when the read took it, what ``timestamps="user"`` gives)
and the kernel stamp on the same clock (what ``recv_ns`` is). Printed, µs, median / p99 / max:
``user - kernel`` and the apparent latency ``stamp - t_ns`` of both (sender and receiver share
the monotonic clock here, so it is the latency itself; its spread is what the resampler's clock
estimation sees as jitter).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import platform
import socket
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.canopen.pacing import PacedClock
from drivers.tracker.codec import Datagram, Sample, Status, pack
from drivers.tracker.receiver import UdpTrackerSource
from tools.benchkit import percentile

PERIOD_NS = 1_000_000


class _Stamps(UdpTrackerSource):
    """Keeps, per datagram taken, the user-space stamp and the kernel stamp (ns)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.pairs: list[tuple[int, int]] = []

    def _stamp(self, realtime_ns: int | None) -> tuple[int, int]:
        recv_ns, now_ns = super()._stamp(realtime_ns)
        self.pairs.append((now_ns, recv_ns))
        return recv_ns, now_ns


def _send(address: tuple[str, int], seconds: float, period_ns: int) -> None:
    """Datagrams to ``address`` for ``seconds``, one per ``period_ns`` on absolute deadlines
    (a deadline missed is skipped)."""
    pacer = PacedClock(period_ns)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for seq in range(round(seconds * 1e9 / period_ns)):
            sample = Sample(time.monotonic_ns(), Status.VALID, (1.0, 0.0, 1.0), (1e-5,) * 3)
            sock.sendto(pack(Datagram(1, seq, (sample,))), address)
            pacer.wait_next()
            if pacer.cycle * period_ns >= seconds * 1e9:
                return


def _figures(values_ns: list[int]) -> dict[str, float]:
    return {"median_us": percentile(values_ns, 50) / 1e3, "p99_us": percentile(values_ns, 99) / 1e3,
            "max_us": max(values_ns) / 1e3}


def bench(seconds: float, sender_period_ns: int) -> dict[str, Any]:
    pacer = PacedClock(PERIOD_NS)
    with _Stamps(timestamps="kernel", max_per_read=50) as source:
        sender = multiprocessing.Process(target=_send,
                                         args=(source.address, seconds, sender_period_ns))
        sender.start()
        t_ns: list[int] = []
        while True:
            sending = sender.is_alive()
            got = source.read_datagrams(0.0)
            t_ns += [r.datagram.samples[0].t_ns for r in got]
            if not (sending or got):
                break
            pacer.wait_next()
        sender.join(timeout=5.0)
        pairs = source.pairs[:len(t_ns)]  # loopback: taken in order, none held
        counters = source.counters
    return {
        "datagrams": len(t_ns), "user_stamped": counters.user_stamped,
        "overruns": pacer.overruns, "timestamping": source.timestamping,
        "user_minus_kernel": _figures([u - k for u, k in pairs]),
        "latency_kernel": _figures([k - t for (_, k), t in zip(pairs, t_ns, strict=True)]),
        "latency_user": _figures([u - t for (u, _), t in zip(pairs, t_ns, strict=True)]),
        "machine": f"{platform.machine()} {platform.release()}, {multiprocessing.cpu_count()} CPUs",
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--sender-period-us", type=float, default=999.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    report = bench(args.seconds, round(args.sender_period_us * 1e3))
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"{report['datagrams']} datagrams, {report['timestamping']}, "
          f"{report['user_stamped']} user-stamped, {report['overruns']} late cycles "
          f"({report['machine']})")
    for name in ("user_minus_kernel", "latency_kernel", "latency_user"):
        f = report[name]
        print(f"  {name:18s} median {f['median_us']:7.1f} µs  p99 {f['p99_us']:7.1f} µs  "
              f"max {f['max_us']:8.1f} µs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
