"""Benchmark: cost of the embedded virtual cabinet per 1 ms SYNC, part by part.

Run: ``.venv/bin/python tools/bench_cabinet.py`` (``--cycles N``, ``--warmup N``, ``--block N``,
``--json``, ``--check``). Default: 3000 measured cycles per pass after 300 warm-up cycles, about
5 s on a 2-core VM (most of it the master and the plant). Nothing leaves the process: python-can's
``virtual`` interface, and the tracker's datagrams go to a sink. On a shared machine compare
medians, over repeated runs (they drift by ±20 % with the machine's load); the p99 is scheduling.

Setup
-----
The embedded cabinet of a session: ``hil/cabinets/sim.toml`` as ``hil run`` uses it (placement
``controller``: every axis in CST, one shared CAN FD RPDO with the six controlwords and target
torques, one TPDO per axis), the MuJoCo plant ``paper``, and the virtual tracker configured as
the session configures it (one sample per datagram, no clock offset or drift), on a fresh
in-process link (``hil.embedded.embedded_channel``, ``embedded_link``). The cabinet is served
lock-step on the master's thread (``VirtualCabinet(..., clock="sync").start(threaded=False)`` and
``hil.embedded.embedded_master``): a real ``drivers.canopen.master.Master`` resets, identifies and
commissions the drives over NMT and SDO and brings them to OPERATION ENABLED over PDOs. Then
every cycle the master sends a moving torque command: gravity compensation from the nominal
model, a joint PD holding the start pose and a 0.5 Hz sine of 40 N·m on J1..J3 (link side),
computed outside the timed region.

What is timed
-------------
Per SYNC, ``time.perf_counter_ns``, the cabinet's work only (the master's is not timed):

``serve``          ``VirtualCabinet.serve_pending``: all the cabinet does in a cycle (every
                   frame served: RPDO, SYNC, heartbeats; the drives' timers), ``on_sync`` in it.
``on_sync``        ``VirtualCabinet._on_sync`` whole: RPDOs latched, state machines, commands,
                   plant step, actual values, supervision, TPDOs sent, tracker fed and sent.
``excl. plant``    ``on_sync`` minus the plant step inside it: the goal figure (<= 120 µs).
``begin_step``     ``VirtualDrive.begin_step``, summed over the 6 drives.
``plant step``     ``MujocoPlant.step`` (MuJoCo, 4 substeps, checks).
``end_step``       ``VirtualDrive.end_step``, summed over the 6 drives (the TPDO sends in it).
``tracker``        ``VirtualTracker.observe`` + ``due`` (interpolation, noise, packing).

Variants: two passes, run interleaved in blocks (``--block`` cycles each, order alternated) so
that drift of a shared machine hits both alike; the garbage collector stays on. ``whole`` wraps
only ``_on_sync`` and the plant step (its figures: ``serve``, ``on_sync``, ``excl. plant``);
``parts`` wraps every part (its figures: the four parts; a wrapper adds about 0.2 µs per call,
so its own ``on_sync`` is not reported). A cycle counts only if exactly one SYNC was served in
it.

Output: median and p99 (µs) per figure, the goal line; ``--json`` prints the same as one JSON
object; ``--check`` exits 1 if the median ``excl. plant`` is above the goal.
"""

from __future__ import annotations

import argparse
import math
import platform
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.cabinet import CabinetConfig
from drivers.cabinet_file import load_cabinet
from drivers.canopen.cia402 import Mode
from drivers.canopen.master import Master
from drivers.canopen.objects import CONTROLWORD, TARGET_TORQUE
from hil.cli import builtin_cabinet
from hil.embedded import embedded_channel, embedded_link, embedded_master
from hil.model.description import load_robot
from hil.nominal import NominalModel
from sim_target.cabinet import VirtualCabinet
from sim_target.tracker import TrackerConfig, VirtualTracker
from tools.benchkit import add_options, finish, percentile

GOAL_US = 120.0  # the cabinet's cost per SYNC without the plant step, median
FIGURES = ("serve", "on_sync", "excl. plant", "begin_step", "plant step", "end_step",
           "tracker")
#: joint PD around the start pose (link side): 60 rad/s, damping 0.7 on a rough inertia
_INERTIA = np.array([10.0, 10.0, 3.0, 0.3, 0.2, 0.05])
_KP, _KD = 60.0**2 * _INERTIA, 2 * 0.7 * 60.0 * _INERTIA
_SINE = np.array([40.0, 40.0, 40.0, 0.0, 0.0, 0.0])  # N·m, link side
_SINE_HZ = 0.5


def session_cabinet() -> CabinetConfig:
    """``sim.toml`` as a session of placement ``controller`` runs it: CST, the shared RPDO
    carrying controlword and target torque of every axis."""
    cabinet = load_cabinet(builtin_cabinet())
    return replace(cabinet, axes=tuple(
        replace(a, mode=Mode.CST, rpdos=((CONTROLWORD, TARGET_TORQUE),)) for a in cabinet.axes))


class Timer:
    """Accumulates the time (ns) spent in the callables it wraps."""

    def __init__(self) -> None:
        self.ns = 0

    def wrap(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        clock = time.perf_counter_ns

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                self.ns += clock() - t0

        return timed


class Bench:
    """The embedded cabinet and its master, enabled in CST, cycling a moving torque."""

    def __init__(self) -> None:
        cabinet = embedded_channel(session_cabinet())
        self.datagrams = 0
        tracker = VirtualTracker(TrackerConfig(samples_per_datagram=1, clock_offset_s=0.0,
                                               clock_drift=0.0, seed=0))
        master_end, cabinet_end = embedded_link(cabinet)
        self.sim = VirtualCabinet(cabinet, cabinet_end, clock="sync", tracker=tracker,
                                  tracker_send=self._sink).start(threaded=False)
        self.timers = {name: Timer() for name in FIGURES}
        # wrapped for good, before the master's bus takes it: every frame served, per cycle
        self.sim.serve_pending = self.timers["serve"].wrap(  # type: ignore[method-assign]
            self.sim.serve_pending)
        self.master: Master = embedded_master(cabinet, self.sim, master_end, lockstep=True)
        self.master.configure()
        self.master.activate()
        self.nominal = NominalModel(load_robot())
        self.master.enable_all(each_cycle=lambda _: self._hold_gravity())
        self.q0 = np.array(self.master.positions())
        self.cycle = 0
        self.ns: dict[str, dict[str, list[int]]] = {"whole": {}, "parts": {}}

    def _sink(self, payloads: list[bytes]) -> None:
        self.datagrams += len(payloads)

    def _hold_gravity(self) -> None:
        self.master.set_targets(list(self.nominal.gravity(np.asarray(self.master.positions()))))

    def _command(self) -> None:
        m = self.master
        q, qd = np.array(m.positions()), np.array(m.velocities())
        t = self.cycle * self.sim.config.bus.cycle_time
        tau = self.nominal.gravity(q) + _KP * (self.q0 - q) - _KD * qd \
            + _SINE * math.sin(2 * math.pi * _SINE_HZ * t)
        m.set_targets(list(tau))

    # -- instrumentation ------------------------------------------------------------------
    def _install(self, variant: str) -> None:
        sim, t = self.sim, self.timers
        sim._on_sync = t["on_sync"].wrap(sim._on_sync)  # type: ignore[method-assign]
        sim.plant.step = t["plant step"].wrap(sim.plant.step)  # type: ignore[method-assign]
        if variant == "parts":
            for d in sim.drives:
                d.begin_step = t["begin_step"].wrap(d.begin_step)  # type: ignore[method-assign]
                d.end_step = t["end_step"].wrap(d.end_step)  # type: ignore[method-assign]
            assert sim.tracker is not None
            sim.tracker.observe = t["tracker"].wrap(  # type: ignore[method-assign]
                sim.tracker.observe)
            sim.tracker.due = t["tracker"].wrap(sim.tracker.due)  # type: ignore[method-assign]

    def _uninstall(self) -> None:
        sim = self.sim
        for obj, names in ((sim, ("_on_sync",)), (sim.plant, ("step",)),
                           (sim.tracker, ("observe", "due")),
                           *((d, ("begin_step", "end_step")) for d in sim.drives)):
            for name in names:
                vars(obj).pop(name, None)

    def run(self, n: int, variant: str | None) -> None:
        """``n`` cycles; timed and recorded under ``variant`` unless it is None (warm-up)."""
        m, sim, timers = self.master, self.sim, self.timers
        if variant is not None:
            self._install(variant)
        try:
            for _ in range(n):
                for timer in timers.values():
                    timer.ns = 0
                syncs = sim.syncs
                report = m.collect()
                if report.faults:
                    raise report.faults[0]
                if sim.error is not None:
                    raise sim.error
                if variant is not None and sim.syncs == syncs + 1:
                    self._record(variant)
                self._command()
                m.send()
                self.cycle += 1
        finally:
            self._uninstall()

    def _record(self, variant: str) -> None:
        t = {name: timer.ns for name, timer in self.timers.items()}
        out = self.ns[variant]
        if variant == "whole":
            figures = {"serve": t["serve"], "on_sync": t["on_sync"],
                       "excl. plant": t["on_sync"] - t["plant step"]}
        else:
            figures = {k: t[k] for k in ("begin_step", "plant step", "end_step", "tracker")}
        for name, ns in figures.items():
            out.setdefault(name, []).append(ns)

    def close(self) -> None:
        self.master.shutdown()
        self.sim.shutdown()
        self.sim.bus.shutdown()


def measure(cycles: int, warmup: int, block: int) -> dict[str, Any]:
    bench = Bench()
    try:
        bench.run(warmup, None)
        done = rounds = 0
        while done < cycles:
            n = min(block, cycles - done)
            order = ("whole", "parts") if rounds % 2 == 0 else ("parts", "whole")
            for variant in order:
                bench.run(n, variant)
            done, rounds = done + n, rounds + 1
        figures: dict[str, Any] = {}
        for variant in ("whole", "parts"):
            for name, ns in bench.ns[variant].items():
                figures[name] = {"median_us": statistics.median(ns) / 1e3,
                                 "p99_us": percentile(ns, 99) / 1e3, "cycles": len(ns)}
        return {"figures": {k: figures[k] for k in FIGURES},
                "datagrams": bench.datagrams,
                "goal_met": figures["excl. plant"]["median_us"] <= GOAL_US}
    finally:
        bench.close()


def print_report(r: dict[str, Any]) -> None:
    print(f"bench_cabinet: 6 drives, MuJoCo 'paper', CST, 1 ms SYNC; python {r['python']}, "
          f"mujoco {r['mujoco']}; {r['cycles']} cycles per pass, blocks of {r['block']}, "
          f"{r['elapsed_s']} s")
    print("per SYNC, us                median      p99")
    for name, s in r["figures"].items():
        print(f"  {name:22s} {s['median_us']:9.1f} {s['p99_us']:8.1f}")
    print(f"goal excl. plant median <= {GOAL_US:g} us: {'met' if r['goal_met'] else 'MISSED'}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_options(ap, 3000)
    args = ap.parse_args(argv)
    started = time.perf_counter()
    report: dict[str, Any] = {"python": platform.python_version(),
                              "mujoco": mujoco.__version__, "cycles": args.cycles,
                              "block": args.block}
    report.update(measure(args.cycles, args.warmup, args.block))
    report["elapsed_s"] = round(time.perf_counter() - started, 1)
    return finish(report, args, print_report, report["goal_met"])


if __name__ == "__main__":
    sys.exit(main())
