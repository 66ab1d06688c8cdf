"""What the block-interleaved benchmarks of tools/ share: options, percentiles, the report exit."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from typing import Any


def percentile(values: list[int], q: float) -> float:
    """Nearest-rank percentile (q in 0..100)."""
    ordered = sorted(values)
    rank = max(1, min(len(ordered), round(q / 100.0 * len(ordered) + 0.5)))
    return float(ordered[rank - 1])


def add_options(ap: argparse.ArgumentParser, cycles: int) -> None:
    """--cycles, --warmup, --block, --json and --check."""
    ap.add_argument("--cycles", type=int, default=cycles, help="measured cycles per variant")
    ap.add_argument("--warmup", type=int, default=300)
    ap.add_argument("--block", type=int, default=250)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--check", action="store_true", help="exit 1 if the goal is missed")


def finish(report: dict[str, Any], args: argparse.Namespace,
           print_report: Callable[[dict[str, Any]], None], goal_met: bool) -> int:
    """Print the report (as JSON with --json); the exit status (1: goal missed with --check)."""
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print_report(report)
    return 0 if goal_met or not args.check else 1
