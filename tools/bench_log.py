"""Benchmark: what session logging costs the control cycle, file size, and reading a log back.

Run: ``.venv/bin/python tools/bench_log.py`` (``--seconds S`` of cycles per variant, default 10;
``--rounds R``, default 4; ``--block B`` cycles, default 250; ``--minutes M`` for the read-back
log, default 10; ``--json``). About 3·S + 60 s.

Paced cycles (1 kHz, absolute deadlines, ``drivers.canopen.pacing.PacedClock`` as ``hil run
--realtime`` uses it: ``time.sleep`` to 150 µs before the deadline, then a spin), each with the
same stand-in for the controller's work (a nominal-model ``rnea`` and an ILC-sized numpy filter,
~60 µs), then one of three variants:

- ``off``: nothing, and no log at all (as ``hil run --no-log``);
- ``on``: the logging call as ``hil/cycle.py`` makes it: a ``CycleRecord`` with the true pose
  (made before, as the cycle's measurement has it), written through
  ``hil.log.session_log.CycleRecorder`` into a running ``SessionLog``;
- ``record``: only that call's ``CycleRecord`` built, the log running (what the call's
  interface costs).

R rounds, each S/R s of ``off``, then a fresh log with ``on`` and ``record`` in turns of B
cycles, so that the variants see the same machine (a shared machine's load changes from one
second to the next). Printed per variant: the time of the timed call (median, p99, max, µs; the
goal is the logging call's p99 ≤ 20 µs), the cycle's whole work time (median, p99) and late
cycles (work finished after the cycle's deadline); then the cycle's work p99 with logging on
against off, the records dropped, and the logger process's share of a core while it ran (less
what an idle logger's start and end cost).

File size: bytes per minute of cycles of the ``on`` logs. Read-back: a log of ``--minutes`` of
cycles (written as fast as the logger takes them), then the time ``hil report`` needs for it
(``hil.log.report.read_report``) and the time the public reader needs to iterate every message
(``mcap.reader.make_reader(...).iter_messages()``). Its trials are 10 s long, as the paper's.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.canopen.pacing import PacedClock
from hil.cycle_record import CycleRecord, TcpPose
from hil.log.logger import SessionLog
from hil.log.records import TRIAL
from hil.log.report import read_report
from hil.log.session_log import CycleRecorder
from hil.model.description import load_robot
from hil.nominal import NominalModel
from tools.benchkit import percentile

PERIOD_NS = 1_000_000
VARIANTS = ("off", "on", "record")


def _inputs(k: int) -> dict[str, Any]:
    s = math.sin(k * 1e-3)
    q = np.full(6, 0.3 * s)
    return {"q_r": q + 1e-4, "q": q, "qd": np.full(6, 0.1), "command": np.full(6, 5.0),
            "u": np.full(6, 1e-4), "e_q": np.full(6, 1e-5), "x_r": np.array([0.9, 0.1, 1.2]),
            "x": np.array([0.9, 0.1, 1.2]) + 1e-5}


def _record(k: int, v: dict[str, Any], truth: TcpPose) -> CycleRecord:
    """The cycle's record, built as ``hil/cycle.py``'s ``ControlCycle.record`` builds it (of
    the cycle's measurement, whose true pose is made before)."""
    return CycleRecord(k, k * PERIOD_NS, 0, (k % 10_000) / 1e4, 0.12, v["q_r"], v["q"], v["qd"],
                       v["command"], v["u"], v["e_q"], v["x_r"], v["x"], True, True, 0, 0,
                       truth)


class Samples:
    """Per variant: the timed call's and the cycle's work times (ns), and the late cycles."""

    def __init__(self) -> None:
        self.call_ns: dict[str, list[int]] = {name: [] for name in VARIANTS}
        self.work_ns: dict[str, list[int]] = {name: [] for name in VARIANTS}
        self.late = dict.fromkeys(VARIANTS, 0)

    def summary(self) -> dict[str, Any]:
        return {name: {"cycles": len(self.call_ns[name]), "late": self.late[name],
                       "call_us": _stats(self.call_ns[name]),
                       "work_us": _stats(self.work_ns[name])} for name in VARIANTS}


def paced(first: int, n: int, kinds: tuple[str, ...], block: int,
          recorder: CycleRecorder | None, model: NominalModel, samples: Samples) -> None:
    """Paced cycles ``first`` … ``first + n − 1``, the variants ``kinds`` in turns of ``block``
    cycles (``on`` needs the ``recorder``)."""
    taps = np.ones(91) / 91
    table = np.zeros((10_000, 6))
    rotation = np.eye(3)
    clock = PacedClock(PERIOD_NS)  # as hil run --realtime paces: sleep, then spin the last 150 µs
    for k in range(first, first + n):
        variant = kinds[((k - first) // block) % len(kinds)]
        clock.wait_next()
        deadline = clock.cycle * PERIOD_NS  # in the clock's time
        t0 = time.perf_counter_ns()
        v = _inputs(k)
        model.rnea(v["q"], v["qd"], v["qd"])  # the controller's stand-in work
        l_k = (k * 12 // 10) % 9_000
        table[l_k + 45] = taps @ table[l_k:l_k + 91]
        truth = TcpPose(v["x"], rotation)  # the measurement's (ControlCycle.state)
        t1 = time.perf_counter_ns()
        if variant == "on":
            assert recorder is not None
            recorder.cycle(_record(k, v, truth))
        elif variant == "record":
            _record(k, v, truth)
        t2 = time.perf_counter_ns()
        samples.call_ns[variant].append(t2 - t1)
        samples.work_ns[variant].append(t2 - t0)
        if clock.now_ns() > deadline + PERIOD_NS:
            samples.late[variant] += 1


def _stats(values: list[int]) -> dict[str, float]:
    return {"median": percentile(values, 50) / 1e3, "p99": percentile(values, 99) / 1e3,
            "max": max(values) / 1e3}


def logged_rounds(seconds: float, rounds: int, block: int, model: NominalModel,
                  folder: Path) -> dict[str, Any]:
    """``rounds`` pairs of paced runs: ``off`` (no log at all), then ``on`` and ``record`` in
    turns of ``block`` cycles into a fresh ``SessionLog`` (started, and closed, outside the
    timed cycles); ``seconds`` of cycles of each variant over all rounds."""
    per_round = round(seconds * 1e9 / PERIOD_NS / rounds)
    samples = Samples()
    cpu0 = _children_cpu_s()
    SessionLog(folder / "idle.mcap").close()  # what a logger's start and end cost
    idle = _children_cpu_s() - cpu0
    busy = wall = 0.0
    size = dropped = 0
    for r in range(rounds):
        first = 3 * r * per_round
        paced(first, per_round, ("off",), block, None, model, samples)
        cpu0 = _children_cpu_s()
        log = SessionLog(folder / f"paced{r}.mcap")
        time.sleep(0.5)  # the logger is up, as it is after a session's bring-up
        t0 = time.perf_counter()
        paced(first + per_round, 2 * per_round, ("on", "record"), block,
              CycleRecorder(log, 10_000), model, samples)
        summary = log.close()
        wall += time.perf_counter() - t0
        busy += _children_cpu_s() - cpu0 - idle
        assert summary.error is None, summary
        dropped += summary.dropped
        size += (folder / f"paced{r}.mcap").stat().st_size
    out = samples.summary()
    out["on"]["dropped"] = dropped
    out["logger_cpu"] = max(busy, 0.0) / wall
    out["mb_per_minute"] = size / 1e6 / (out["on"]["cycles"] * PERIOD_NS / 60e9)
    return out


def long_log(path: Path, minutes: float) -> tuple[int, float]:
    """A log of ``minutes`` of cycles, written as fast as the logger takes them."""
    log = SessionLog(path)
    recorder = CycleRecorder(log, 10_000)
    v = _inputs(0)
    rotation = np.eye(3)
    n = round(minutes * 60_000)
    t0 = time.perf_counter()
    k = 0
    while k < n:
        if log.free < 64:  # let the logger catch up
            time.sleep(0.001)
            continue
        recorder.cycle(CycleRecord(
            k, k * PERIOD_NS, k // 10_000, (k % 10_000) / 1e4, 0.1, v["q_r"], v["q"], v["qd"],
            v["command"], v["u"], v["e_q"], v["x_r"], v["x"], True, True, 0, 0,
            TcpPose(v["x"], rotation)))
        k += 1
        if k % 10_000 == 0:  # a trial of 10 s ends
            trial = np.zeros((), TRIAL.dtype)
            trial["index"], trial["speed"], trial["cycles"] = k // 10_000 - 1, 0.1, 10_000
            log.trial(trial, k * PERIOD_NS)
    summary = log.close()
    assert summary.error is None and summary.dropped == 0, summary
    return n, time.perf_counter() - t0


def _children_cpu_s() -> float:
    """CPU time (s) of the child processes that have ended (the loggers, once closed)."""
    t = os.times()
    return t.children_user + t.children_system


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--block", type=int, default=250)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    model = NominalModel(load_robot())
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        out.update(logged_rounds(args.seconds, args.rounds, args.block, model, folder))
        n, write_s = long_log(folder / "long.mcap", args.minutes)
        t0 = time.perf_counter()
        report = read_report(folder / "long.mcap")
        out["report_s"] = time.perf_counter() - t0
        from mcap.reader import make_reader

        t0 = time.perf_counter()
        with open(folder / "long.mcap", "rb") as f:
            count = sum(1 for _ in make_reader(f).iter_messages())
        out["iterate_s"] = time.perf_counter() - t0
        out["long"] = {"minutes": args.minutes, "cycles": n, "messages": count,
                       "write_s": write_s, "mb": (folder / "long.mcap").stat().st_size / 1e6,
                       "report_cycles": report.cycles}
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    _print(out, args)
    return 0


def _print(out: dict[str, Any], args: argparse.Namespace) -> None:
    print(f"bench_log: paced 1 kHz cycles, {args.seconds:g} s of each variant in {args.rounds} "
          f"rounds (on and record in turns of {args.block} cycles)")
    print(f"{'variant':8s} {'call median':>11s} {'p99':>7s} {'max':>8s}   "
          f"{'work median':>11s} {'p99':>7s}  late cycles")
    for name in VARIANTS:
        r = out[name]
        print(f"{name:8s} {r['call_us']['median']:11.1f} {r['call_us']['p99']:7.1f} "
              f"{r['call_us']['max']:8.1f}   {r['work_us']['median']:11.1f} "
              f"{r['work_us']['p99']:7.1f}  {r['late']} of {r['cycles']}")
    on, off = out["on"], out["off"]
    print(f"logging call: {on['call_us']['median']:.1f} µs median, {on['call_us']['p99']:.1f} "
          f"µs p99 (goal <= 20), {on['call_us']['max']:.1f} µs max; of it, building the "
          f"CycleRecord {out['record']['call_us']['median']:.1f} µs median")
    print(f"cycle work p99: {off['work_us']['p99']:.1f} µs logging off, "
          f"{on['work_us']['p99']:.1f} µs on ({on['work_us']['p99'] - off['work_us']['p99']:+.1f}"
          f" µs); records dropped: {on['dropped']}; the logger process: "
          f"{100 * out['logger_cpu']:.1f} % of a core")
    print(f"file size: {out['mb_per_minute']:.1f} MB per minute")
    lg = out["long"]
    print(f"read-back of a {lg['minutes']:g}-minute log ({lg['cycles']} cycles, "
          f"{lg['messages']} messages, {lg['mb']:.0f} MB): hil report {out['report_s']:.1f} s, "
          f"iterating every message with the public reader {out['iterate_s']:.1f} s")


if __name__ == "__main__":
    sys.exit(main())
