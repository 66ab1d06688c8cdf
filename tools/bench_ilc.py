"""Benchmark: the online path ILC step (Algorithm 1) against a plain baseline and the batch law.

Run: ``.venv/bin/python tools/bench_ilc.py`` (``--part compare|sweep|all``, ``--joints n``,
``--seed s``, ``--trials t``, ``--repeat r``, ``--check``). About 25 s.

``compare`` (the goal of issue 17): ``PathIlc.step`` and ``tools/ilc_baseline.py`` (a plain
NumPy transcription of Algorithm 1, written from the paper) run on the same samples, interleaved
cycle by cycle in one run (which goes first alternates), at N = 10 000, n = 6, λ̇ = 0.12 trials/s
(1.2 intervals per cycle), T_s = 1 ms, over ``--trials`` closed-path trials with a smooth error
and 3 % invalid samples, ``--repeat`` times from fresh instances; the garbage collector is off
while timing. Printed per implementation, of each cycle's least time over the repeats (the
cycle's work without the machine's interruptions): median, p99, p99.9 and max of the step (µs);
the cost of the seam cycles (those that update index N − 1, where the filters across the seam
are finished) and its ratio to the median; the largest single sample (``max raw``); then the
ratio of the medians, and whether both tables and outputs agree. Goal: ``PathIlc.step`` median
≤ 20 µs and ≤ 1.5 × the baseline's, the seam cycle no dearer than a few typical steps.

``sweep``: for N = 1e3, 1e4, 1e5 one trial replayed through ``PathIlc.step`` alone (median and
p99 µs, µs per interval updated) and through ``batch_trial`` (ms), at λ̇ = 0.12 (0.12, 1.2, 12
intervals per cycle) and at 1.2 intervals per cycle for every N; the last line compares the
fixed-crossing medians across N (the online cost is O(N_q·n) per interval, independent of N) and
checks that the online and batch tables agree.

Timings are only comparable within one run (shared machine): compare the ratios.
"""

from __future__ import annotations

import argparse
import gc
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.ilc import IlcConfig, PathIlc, batch_trial
from tools.benchkit import percentile
from tools.ilc_baseline import BaselineIlc

TS = 1e-3
LAM_DOT = 0.12
CROSS = 1.2  # intervals per cycle of the fixed-crossing run
GOAL_MEDIAN_US = 20.0
GOAL_RATIO = 1.5


class Stepper(Protocol):
    """What the comparison runs: ``PathIlc`` or the baseline (same call)."""

    @property
    def alpha(self) -> NDArray[np.float64]: ...

    @property
    def u(self) -> NDArray[np.float64]: ...

    def step(self, lam_k: float, lam_dot: float, e_q: ArrayLike, ed_q: ArrayLike, valid: bool,
             t_s: float) -> NDArray[np.float64]: ...


Floats = NDArray[np.floating[Any]]
Recording = tuple[Floats, Floats, Floats, NDArray[np.bool_], Floats]


def recording(n: int, joints: int, lam_dot: float, cycles: int, rng: np.random.Generator,
              ) -> Recording:
    """λ (wrapping at 1), e_q (rad), ė_q (rad/s) and validity per cycle, and the unwrapped index."""
    lam_u = np.arange(cycles) * (lam_dot * TS)
    lam = lam_u % 1.0
    e = 1e-3 * np.sin(2 * np.pi * lam[:, None] * np.arange(1, joints + 1))
    e += rng.normal(0, 2e-5, e.shape)
    ed = rng.normal(0, 1e-3, e.shape)
    valid = rng.random(cycles) > 0.03
    return lam, e, ed, valid, np.floor(lam_u * n + 0.5)


def seam_cycles(l_unwrapped: Floats, n: int) -> NDArray[np.bool_]:
    """The cycles that update index N − 1 (an index ≡ N − 1 mod N in (l_{k−1}, l_k])."""
    past = np.floor((l_unwrapped + 1) / n)
    return np.diff(past, prepend=0) > 0


def stats(us: Floats) -> dict[str, float]:
    """median, p99, p99.9, max (µs) of one implementation's step times."""
    ordered = us.tolist()
    return {"median": percentile(ordered, 50), "p99": percentile(ordered, 99),
            "p99.9": percentile(ordered, 99.9), "max": float(us.max())}


def interleave(pair: tuple[Stepper, Stepper], rec: Recording, lam_dot: float,
               ) -> tuple[NDArray[np.int64], float]:
    """Both on every cycle of ``rec``, the order alternating: step times (ns) ``(2, K)`` and the
    largest difference of their outputs (rad)."""
    lam, e, ed, valid, _ = rec
    times = np.empty((2, lam.size), dtype=np.int64)
    outs = np.empty((2, e.shape[1]))
    worst_out = 0.0
    clock = time.perf_counter_ns
    gc.collect()
    gc.disable()
    try:
        for k in range(lam.size):
            lam_k, e_k, ed_k, ok = float(lam[k]), e[k], ed[k], bool(valid[k])
            for i in ((0, 1) if k % 2 else (1, 0)):
                t0 = clock()
                out = pair[i].step(lam_k, lam_dot, e_k, ed_k, ok, TS)
                times[i, k] = clock() - t0
                outs[i] = out
            worst_out = max(worst_out, float(np.abs(outs[0] - outs[1]).max()))
    finally:
        gc.enable()
    return times, worst_out


def compare(cfg: IlcConfig, trials: float, rng: np.random.Generator,
            candidate: Callable[[IlcConfig], Stepper] = PathIlc, repeat: int = 3,
            ) -> dict[str, Any]:
    """``candidate`` and the baseline interleaved on one recording, ``repeat`` times from fresh
    instances; their timings and agreement.

    The statistics are of each cycle's least time over the repeats (a cycle's work is the same
    in every repeat; the least drops the machine's interruptions), ``max_raw`` of every sample.
    """
    n = cfg.n_intervals
    lam_dot = CROSS / (n * TS)
    rec = recording(n, cfg.n_joints, lam_dot, int(trials / (lam_dot * TS)), rng)
    seam = seam_cycles(rec[4], n)
    runs, worst_out = [], 0.0
    for _ in range(repeat):
        pair: tuple[Stepper, Stepper] = (candidate(cfg), BaselineIlc(cfg))
        times, worst = interleave(pair, rec, lam_dot)
        runs.append(times)
        worst_out = max(worst_out, worst)
    us = np.stack(runs) / 1e3  # (repeat, 2, K)
    work = us.min(axis=0)
    a, b = pair
    table = float(max(np.abs(a.alpha - b.alpha).max(), np.abs(a.u - b.u).max()))
    report: dict[str, Any] = {"n": n, "joints": cfg.n_joints, "lam_dot": lam_dot,
                              "cycles": rec[0].size, "seams": int(seam.sum()), "repeat": repeat,
                              "table_diff": table, "output_diff": worst_out}
    for i, name in enumerate(("pathilc", "baseline")):
        row = work[i]
        report[name] = stats(row)
        report[name]["max_raw"] = float(us[:, i].max())
        report[name]["seam_median"] = float(np.median(row[seam]))
        report[name]["seam_max"] = float(row[seam].max())
    report["ratio"] = report["pathilc"]["median"] / report["baseline"]["median"]
    return report


def print_compare(r: dict[str, Any]) -> None:
    print(f"interleaved: N = {r['n']}, n = {r['joints']}, λ̇ = {r['lam_dot']:.4g} trials/s, "
          f"{r['cycles']} cycles, {r['seams']} seam cycles; per cycle the least of "
          f"{r['repeat']} repeats (µs); max raw: the largest single sample")
    print(f"{'':>10} {'median':>8} {'p99':>8} {'p99.9':>8} {'max':>8} {'seam med':>9} "
          f"{'seam max':>9} {'seam/med':>9} {'max/med':>8} {'max raw':>8}")
    for name in ("pathilc", "baseline"):
        s = r[name]
        print(f"{name:>10} {s['median']:>8.1f} {s['p99']:>8.1f} {s['p99.9']:>8.1f} "
              f"{s['max']:>8.1f} {s['seam_median']:>9.1f} {s['seam_max']:>9.1f} "
              f"{s['seam_median'] / s['median']:>9.2f} {s['max'] / s['median']:>8.2f} "
              f"{s['max_raw']:>8.1f}")
    p = r["pathilc"]
    print(f"PathIlc/baseline median = {r['ratio']:.2f} (goal ≤ {GOAL_RATIO}); PathIlc median "
          f"{p['median']:.1f} µs (goal ≤ {GOAL_MEDIAN_US:.0f}); tables agree to "
          f"{r['table_diff']:.1e} rad, outputs to {r['output_diff']:.1e} rad")


def sweep_one(n: int, joints: int, lam_dot: float, rng: np.random.Generator,
              ) -> tuple[float, float, float, float, float]:
    """(step median µs, step p99 µs, µs per interval, batch ms, max |online − batch| rad)."""
    cfg = IlcConfig(n_intervals=n, n_joints=joints)
    lam = np.append(np.arange(0.0, 1 - 1 / n, lam_dot * TS), 1 - 1 / n)
    e = 1e-3 * np.sin(2 * np.pi * lam[:, None] * np.arange(1, joints + 1))
    ed = rng.normal(0, 1e-3, e.shape)
    valid = rng.random(lam.size) > 0.03
    ilc = PathIlc(cfg)
    times = np.empty(lam.size)
    clock = time.perf_counter_ns
    for k in range(lam.size):
        t0 = clock()
        ilc.step(float(lam[k]), lam_dot, e[k], ed[k], bool(valid[k]), TS)
        times[k] = clock() - t0
    t0 = clock()
    a_b, u_b = batch_trial(cfg, np.zeros((n, joints)), np.zeros((n, joints)), lam, e, ed, valid)
    batch_ms = (clock() - t0) / 1e6
    diff = float(max(np.abs(a_b - ilc.alpha).max(), np.abs(u_b - ilc.u).max()))
    us = times / 1e3
    per_interval = float(us.sum() / ilc.updates)
    return float(np.median(us)), float(np.percentile(us, 99)), per_interval, batch_ms, diff


def sweep(joints: int, rng: np.random.Generator) -> None:
    print(f"{'N':>8} {'λ̇':>8} {'int/cycle':>9} {'median µs':>10} {'p99 µs':>8} "
          f"{'µs/interval':>11} {'batch ms':>9} {'|online-batch|':>15}")
    medians = []
    worst = 0.0
    for n in (1_000, 10_000, 100_000):
        for lam_dot in (LAM_DOT, CROSS / (n * TS)):
            med, p99, per_int, batch_ms, diff = sweep_one(n, joints, lam_dot, rng)
            worst = max(worst, diff)
            if lam_dot != LAM_DOT:
                medians.append(med)
            print(f"{n:>8} {lam_dot:>8.4g} {lam_dot * n * TS:>9.2f} {med:>10.1f} {p99:>8.1f} "
                  f"{per_int:>11.2f} {batch_ms:>9.1f} {diff:>15.1e}")
    ratio = max(medians) / min(medians)
    print(f"independence of N: at {CROSS} intervals/cycle the step median is {min(medians):.1f}–"
          f"{max(medians):.1f} µs over N = 1e3…1e5 (max/min = {ratio:.2f}); online == batch to "
          f"{worst:.1e} rad")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("compare", "sweep", "all"), default="all")
    parser.add_argument("--joints", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--trials", type=float, default=6.0, help="trials of the comparison")
    parser.add_argument("--repeat", type=int, default=3, help="repeats of the comparison")
    parser.add_argument("--check", action="store_true", help="exit 1 if the goal is missed")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    print(f"# {platform.python_implementation()} {platform.python_version()}, numpy "
          f"{np.__version__}, N_q = 45, n = {args.joints}, T_s = 1 ms")
    goal_met = True
    if args.part in ("compare", "all"):
        r = compare(IlcConfig(n_intervals=10_000, n_joints=args.joints), args.trials, rng,
                    repeat=args.repeat)
        print_compare(r)
        goal_met = (r["pathilc"]["median"] <= GOAL_MEDIAN_US and r["ratio"] <= GOAL_RATIO
                    and r["table_diff"] < 1e-12)
    if args.part in ("sweep", "all"):
        sweep(args.joints, rng)
    return 0 if goal_met or not args.check else 1


if __name__ == "__main__":
    raise SystemExit(main())
