"""The soak: trial after trial on the embedded rig with random faults and recoveries, then the
books: memory, every cycle in the log, every injected fault matched by its logged reaction.

Run: ``.venv/bin/python tools/soak.py`` (30 simulated minutes, about as long on the wall;
``--minutes M``, ``--seed S``, ``--rate P`` the chance of a fault per trial, ``--log FILE`` to
keep the session log, ``--growth MB`` the memory bound, default 64). Exit status 1 if the
books do not balance. ``tests/test_soak.py`` runs a short one.
The faults are drawn (seeded) from the kinds a session recovers from: every kind of
``sim_target/fault_spec.py`` but a dead node and a diverged plant, which need a person (a node
does not come back by itself, a simulation that diverged has no state left to go on from).

A fault's logged reaction is the first ``/hil/events`` message of the expected kind after its
``/sim/faults`` message, within the kind's bound:

| fault                                           | expected event              | within   |
|-------------------------------------------------|-----------------------------|----------|
| drive_fault, nmt_change, tpdo_loss / sync_loss  | ``fault`` (a stop)          | 10 ms    |
| of 3 or more cycles                             |                             |          |
| collision                                       | ``fault`` (following error) | 100 ms   |
| tpdo_loss / sync_loss of fewer, tpdo_late,      | ``bus`` (bridged, counted)  | 10 ms    |
| corrupt_frame                                   |                             |          |
| beam_break, frozen, noise_burst, clock_jump     | ``tracker`` (learning       | 200 ms   |
|                                                 | paused)                     |          |
| outliers, malformed, foreign, flood             | ``tracker`` (dropped,       | 200 ms   |
|                                                 | counted)                    |          |
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import re
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcap.reader import make_reader

from drivers.cabinet import CabinetConfig
from drivers.cabinet_file import load_cabinet
from hil.cli import builtin_cabinet
from hil.embedded import run_embedded
from hil.experiment import Calibration, Experiment, Trial
from hil.log.records import CYCLE
from hil.log.report import missing_cycles, read_log
from hil.session import SessionResult
from hil.session_setup import SessionOptions
from sim_target.fault_spec import FaultSpec, parse_fault

#: kind → (the event kind of its reaction, seconds it may take) — see the module docstring
STOP_S, BUS_S, TRACKER_S, COLLISION_S = 0.01, 0.01, 0.2, 0.1


def expected(kind: str, values: dict[str, float]) -> tuple[str, float]:
    """The reaction a fault must get: (event kind, bound in s)."""
    if kind in ("drive_fault", "nmt_change") or (
            kind in ("tpdo_loss", "sync_loss") and values.get("cycles", 1) >= 3):
        return "fault", STOP_S
    if kind == "collision":
        return "fault", COLLISION_S
    if kind in ("tpdo_loss", "sync_loss", "tpdo_late", "corrupt_frame"):
        return "bus", BUS_S
    return "tracker", TRACKER_S


def _draw(rng: random.Random, nodes: list[int]) -> tuple[str, dict[str, float | str]]:
    """One recoverable fault with its values."""
    kind = rng.choice(["tpdo_loss", "tpdo_late", "sync_loss", "corrupt_frame", "drive_fault",
                       "nmt_change", "collision", "beam_break", "frozen", "noise_burst",
                       "clock_jump", "outliers", "malformed", "foreign", "flood"])
    node = rng.choice(nodes)
    table: dict[str, dict[str, float | str]] = {
        "tpdo_loss": {"node": node, "cycles": rng.choice([1, 2, 5])},
        "tpdo_late": {"node": node, "delay": rng.choice([1, 2])},
        "sync_loss": {"cycles": rng.choice([1, 2, 10])},
        "corrupt_frame": {"node": node},
        "drive_fault": {"node": node, "code": rng.choice([0x2310, 0x8611, 0x3210, 0x4310])},
        # (not "stopped": a node in NMT STOPPED answers no SDO, so it cannot confirm rest, and a
        # node not confirmed at rest is never reset)
        "nmt_change": {"node": node, "state": rng.choice(["pre-operational", "reset"])},
        "collision": {"joint": rng.choice([1, 2, 3]), "torque_nm": rng.choice([-3000, 3000]),
                      "duration_s": 0.1},
        "beam_break": {"duration_s": round(rng.uniform(0.05, 1.0), 3)},
        "frozen": {"duration_s": round(rng.uniform(0.05, 0.5), 3)},
        "noise_burst": {"duration_s": round(rng.uniform(0.05, 0.5), 3), "sigma_m": 5e-4},
        "clock_jump": {"offset_s": rng.choice([-0.5, 0.5])},
        "outliers": {"count": rng.randint(3, 10), "magnitude_m": 0.003},
        "malformed": {"count": rng.randint(1, 50)},
        "foreign": {"count": rng.randint(1, 50)},
        "flood": {"count": rng.choice([500, 2000])},
    }
    return kind, table[kind]


def soak_faults(trials: int, nodes: list[int], seed: int, rate: float = 0.7) -> list[FaultSpec]:
    """Random faults: in each trial from 1 on, with probability ``rate``, one at λ drawn in
    [0.15, 0.85]."""
    rng = random.Random(seed)
    out: list[FaultSpec] = []
    for k in range(1, trials - 1):  # the last trial has no next one to recover into
        if rng.random() >= rate:
            continue
        kind, values = _draw(rng, nodes)
        raw = {"kind": kind, "trial": k, "lam": round(rng.uniform(0.15, 0.85), 4), **values}
        out.append(parse_fault(raw, f"soak fault {len(out)}"))
    return out


def soak_plan(simulated_s: float, speed: float = 0.12) -> Experiment:
    """Trials at λ̇ = ``speed`` back to back for about ``simulated_s``, after the
    calibration."""
    n = max(2, math.ceil(simulated_s * speed))
    return Experiment("soak", "default", (Trial(speed),) * n, {"t_d": 0.05},
                      Calibration(iterations=2))


@dataclass
class Match:
    """An injected fault (its /sim/faults message) and its reaction (None: none in time)."""

    kind: str
    time_s: float
    text: str
    expect: str
    within_s: float
    reaction: str | None = None
    after_s: float | None = None


@dataclass
class SoakReport:
    simulated_s: float = 0.0
    wall_s: float = 0.0
    trials: int = 0
    complete: int = 0
    recoveries: int = 0
    stopped: str | None = None
    matches: list[Match] = field(default_factory=list)
    cycles_logged: int = 0
    cycles_missing: int = 0
    dropped: int = 0
    rss_mb: list[float] = field(default_factory=list)  #: after each trial

    @property
    def unmatched(self) -> list[Match]:
        return [m for m in self.matches if m.reaction is None]

    @property
    def growth_mb(self) -> float:
        """RSS growth from the end of the second trial (the first ones allocate the tables
        and the caches) to the end."""
        return self.rss_mb[-1] - self.rss_mb[min(1, len(self.rss_mb) - 1)] if self.rss_mb \
            else 0.0

    def ok(self, growth_bound_mb: float) -> bool:
        return (self.stopped is None and not self.unmatched and self.cycles_missing == 0
                and self.dropped == 0 and self.growth_mb <= growth_bound_mb)


def rss_mb() -> float:
    """This process's resident set size (MB), from /proc."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def run_soak(cabinet: CabinetConfig, simulated_s: float, log: Path, *, seed: int = 1,
             rate: float = 0.7, say: Callable[[str], None] = print) -> SoakReport:
    plan = soak_plan(simulated_s)
    faults = soak_faults(len(plan.trials), [a.node_id for a in cabinet.axes], seed, rate)
    report = SoakReport()

    def watch(line: str) -> None:
        if re.match(r"\s+trial \d+:", line):
            report.rss_mb.append(rss_mb())
        say(line)

    # a stop each, and as many stopped recoveries (a recovery is stopped too if the arm was
    # knocked too hard to hold)
    stops = sum(expected(f.kind, dict(f.values))[0] == "fault" for f in faults)
    result = run_embedded(cabinet, SessionOptions(plan, log=log, recover=2 * stops),
                          faults=faults, seed=seed, say=watch)
    _books(report, result, log, cabinet.bus.cycle_time, faults)
    return report


def _books(report: SoakReport, result: SessionResult, log: Path, dt: float,
           faults: list[FaultSpec]) -> None:
    report.simulated_s = result.cycles * dt
    report.wall_s = result.wall_s
    report.trials = len(result.trials)
    report.complete = sum(t.complete for t in result.trials)
    report.recoveries = len(result.recoveries)
    report.stopped = result.stopped
    if result.log is not None:
        report.dropped = result.log.dropped + result.log.tracker_dropped
    cycles = read_log(log, {"/hil/cycle": CYCLE})[0]["/hil/cycle"]["cycle"].astype(np.int64)
    report.cycles_logged = int(cycles.size)
    report.cycles_missing = missing_cycles(cycles)
    specs = {f.describe(): f for f in faults}  # what /sim/faults says of each
    logged: list[tuple[float, str, str]] = []
    events: list[tuple[float, str, str]] = []
    with open(log, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(
                topics=["/sim/faults", "/hil/events"]):
            body = json.loads(message.data)
            row = (message.log_time * 1e-9, body["name"], body["message"])
            (logged if channel.topic == "/sim/faults" else events).append(row)
    for t, kind, text in logged:
        if kind == "ended":
            continue
        spec = specs.get(text)
        expect, within = expected(kind, dict(spec.values) if spec is not None else {})
        match = Match(kind, t, text, expect, within)
        for te, ek, etext in events:
            if ek == expect and t - dt / 2 <= te <= t + within + dt / 2:
                match.reaction, match.after_s = etext, te - t
                break
        report.matches.append(match)


def format_soak(r: SoakReport, growth_bound_mb: float) -> str:
    lines = [f"soak: {r.simulated_s / 60:.1f} simulated minutes in {r.wall_s / 60:.1f} wall "
             f"minutes; {r.trials} trials ({r.complete} complete), {len(r.matches)} faults "
             f"injected, {r.recoveries} recoveries" + (f"; STOPPED: {r.stopped}" if r.stopped
                                                       else "")]
    by_kind: dict[tuple[str, str], list[Match]] = {}
    for m in r.matches:
        by_kind.setdefault((m.kind, m.expect), []).append(m)
    for (kind, expect), ms in sorted(by_kind.items()):
        got = [m for m in ms if m.reaction is not None]
        worst = max((m.after_s or 0.0 for m in got), default=0.0)
        lines.append(f"  {kind:14s} {len(ms):3d} injected, {len(got):3d} matched by a "
                     f"'{expect}' event (slowest after {1e3 * worst:.0f} ms, bound "
                     f"{1e3 * ms[0].within_s:.0f} ms)")
    for m in r.unmatched:
        lines.append(f"  UNMATCHED at {m.time_s:.3f} s: {m.text} (expected a '{m.expect}' "
                     f"event within {1e3 * m.within_s:.0f} ms)")
    rss = r.rss_mb
    lines.append(f"  log: {r.cycles_logged} cycle records, {r.cycles_missing} cycles missing, "
                 f"{r.dropped} records dropped")
    if rss:
        lines.append(f"  memory (RSS): {rss[0]:.0f} MB after trial 0, {rss[-1]:.0f} MB at the "
                     f"end; growth from trial 1 on {r.growth_mb:+.1f} MB (bound "
                     f"{growth_bound_mb:.0f} MB)")
    lines.append("soak: " + ("passed" if r.ok(growth_bound_mb) else "FAILED"))
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="simulated minutes (30)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rate", type=float, default=0.7, help="chance of a fault per trial")
    ap.add_argument("--log", metavar="FILE", help="keep the session log here")
    ap.add_argument("--growth", type=float, default=64.0, metavar="MB",
                    help="allowed RSS growth after the second trial (MB)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(args.log) if args.log else Path(tmp) / "soak.mcap"
        report = run_soak(load_cabinet(builtin_cabinet()), args.minutes * 60, log,
                          seed=args.seed, rate=args.rate, say=lambda s: print(s, flush=True))
        print(format_soak(report, args.growth))
    return 0 if report.ok(args.growth) else 1


if __name__ == "__main__":
    sys.exit(main())
