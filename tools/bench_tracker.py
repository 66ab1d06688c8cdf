"""Benchmark: tracker resampler accuracy at the controller ticks and its cost per tick.

Run: ``.venv/bin/python tools/bench_tracker.py`` (``--seconds S``, ``--seed N``, ``--model
cv|ca``, ``--process-noise Q``, ``--json``, ``--check``). About 5 s on a 2-core VM.

One recorded stream (``tests/test_tracker_resampler.make_stream``): a 3-D Lissajous TCP path
with speeds up to 1.3 m/s, 1 kHz in a tracker clock with offset and 20 µs/s drift, 10 µm noise
per axis, 3 ms latency plus exponential jitter (mean 0.2 ms), 2 % drops, 0.5 % outliers of 2 mm.
It is replayed against 1 kHz controller ticks (0.37 ms off the sample grid): at each tick every
arrived measurement is ingested and ``estimate(tick)`` is scored against the truth; the smoothed
estimate is scored ``lag + 10 ms`` in the past. Errors are the 3-D norm, after 0.5 s settling.

``hold-last`` the last arrived valid measurement (no latency compensation).
``causal``    ``Resampler.estimate`` at the tick.
``smoothed``  ``Resampler.smoothed`` (fixed lag, RTS over the lag).
``cost``      wall time of ingest (all arrived samples) + estimate per tick, median and p99, µs,
              in a second replay that does only that (as the cycle would); the same figure
              taken inside the scoring loop, where truth and smoothed queries between the ticks
              evict caches, is printed next to it. The smoothed query is timed apart (it is
              for learning, not for the cycle).

Goals: causal ≤ 30 µm RMS, smoothed ≤ 10 µm (issue 5); cost ≤ 40 µs per tick median (issue 17).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.tracker.resampler import Resampler, ResamplerConfig
from tests.test_tracker_resampler import HOST0_NS, Scores, Stream, make_stream, run

GOALS = {"causal_rms_um": 30.0, "smoothed_rms_um": 10.0, "cost_median_us": 40.0}


def _scores(s: Scores) -> dict[str, float]:
    return {"rms_um": s.rms * 1e6, "p95_um": s.p95 * 1e6, "max_um": s.max * 1e6,
            "valid_fraction": s.valid_fraction}


def time_ticks(stream: Stream, config: ResamplerConfig) -> np.ndarray:
    """Replay ``stream`` on the ticks of :func:`run` doing only what the cycle does (ingest
    the arrived samples, ``estimate(tick)``); the wall time of each tick, µs ``(n_ticks,)``."""
    res = Resampler(config)
    ms = stream.measurements
    duration_ns = ms[-1].arrival_ns - HOST0_NS
    ticks = (HOST0_NS + 370_000 + np.arange(0, duration_ns, 1_000_000)).tolist()
    cost = np.zeros(len(ticks))
    i = 0
    clock = time.perf_counter_ns
    for j, tick in enumerate(ticks):
        t0 = clock()
        while i < len(ms) and ms[i].arrival_ns <= tick:
            res.ingest(ms[i])
            i += 1
        res.estimate(tick)
        cost[j] = clock() - t0
    return cost / 1e3


def bench(seconds: float, seed: int, config: ResamplerConfig) -> dict[str, Any]:
    """Run the benchmark; returns the figures (µm, µs)."""
    stream = make_stream(seconds, seed=seed)
    result = run(stream, config, time_it=True)
    res = result.resampler
    cost_us = time_ticks(stream, config)
    loop_us = result.cost_ns / 1e3
    # the smoothed query alone, on the final window
    last = res.clock.to_controller(stream.measurements[-1].t_ns)
    back = round((config.lag_s + 0.005) * 1e9)
    sm_cost = []
    for _ in range(300):
        t0 = time.perf_counter_ns()
        res.smoothed(last - back)
        sm_cost.append((time.perf_counter_ns() - t0) / 1e3)
    c = res.counters
    return {
        "stream": {"seconds": seconds, "seed": seed, "samples": stream.samples,
                   "outliers": stream.outliers, "t0_ns": HOST0_NS},
        "config": {"model": config.model, "process_noise": config.process_noise,
                   "lag_s": config.lag_s, "max_gap_s": config.max_gap_s},
        "hold_last": _scores(result.hold),
        "causal": _scores(result.causal),
        "smoothed": _scores(result.smoothed),
        "cost_us": {"median": float(np.median(cost_us)),
                    "p99": float(np.percentile(cost_us, 99)),
                    "in_scoring_loop_median": float(np.median(loop_us)),
                    "smoothed_median": float(np.median(sm_cost))},
        "mean_nis": res.mean_nis,
        "clock_drift_us_per_s": res.clock.drift * 1e6,
        "counters": {"accepted": c.accepted, "gated": c.gated, "reopened": c.reopened,
                     "gaps": c.gaps, "invalid": c.invalid, "stale": c.stale},
        "machine": platform.platform(),
    }


def _goals_met(r: dict[str, Any]) -> dict[str, bool]:
    return {
        "causal_rms_um": r["causal"]["rms_um"] <= GOALS["causal_rms_um"],
        "smoothed_rms_um": r["smoothed"]["rms_um"] <= GOALS["smoothed_rms_um"],
        "cost_median_us": r["cost_us"]["median"] <= GOALS["cost_median_us"],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--model", choices=["cv", "ca"], default="ca")
    ap.add_argument("--process-noise", type=float, default=None,
                    help="m²/s³ (cv) or m²/s⁵ (ca); default: the config default")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    ap.add_argument("--check", action="store_true", help="exit 1 if a goal is missed")
    args = ap.parse_args(argv)
    kw: dict[str, Any] = {"model": args.model}
    if args.process_noise is not None:
        kw["process_noise"] = args.process_noise
    r = bench(args.seconds, args.seed, ResamplerConfig(**kw))
    met = _goals_met(r)
    r["goals_met"] = met
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        s = r["stream"]
        print(f"stream: {s['seconds']:.0f} s, {s['samples']} samples, {s['outliers']} outliers, "
              f"model {r['config']['model']} q={r['config']['process_noise']:g}")
        print(f"{'':10s} {'rms µm':>9s} {'p95 µm':>9s} {'max µm':>9s} {'valid':>7s}")
        for name in ("hold_last", "causal", "smoothed"):
            e = r[name]
            print(f"{name:10s} {e['rms_um']:9.1f} {e['p95_um']:9.1f} {e['max_um']:9.1f} "
                  f"{e['valid_fraction']:7.3f}")
        cst = r["cost_us"]
        print(f"cost per tick (ingest+estimate): median {cst['median']:.1f} µs, "
              f"p99 {cst['p99']:.1f} µs (interleaved with the scoring: median "
              f"{cst['in_scoring_loop_median']:.1f} µs); smoothed query median "
              f"{cst['smoothed_median']:.0f} µs")
        print(f"mean NIS {r['mean_nis']:.2f} (3-D: 3), clock drift "
              f"{r['clock_drift_us_per_s']:.2f} µs/s, counters {r['counters']}")
        print("goals: " + ", ".join(f"{k} {'met' if v else 'MISSED'}" for k, v in met.items()))
    return 1 if args.check and not all(met.values()) else 0


if __name__ == "__main__":
    raise SystemExit(main())
