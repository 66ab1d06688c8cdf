"""The garbage collector around a session's cycles (hil/collector.py)."""

from __future__ import annotations

import gc

from hil.collector import managed_collector


class _Node:
    def __init__(self) -> None:
        self.me = self  # a reference cycle: only the cyclic collector frees it


def test_inside_nothing_old_is_scanned_and_no_full_collection_runs() -> None:
    thresholds = gc.get_threshold()
    old = [_Node() for _ in range(1000)]  # long-lived: made before, frozen inside
    with managed_collector() as collector:
        assert gc.get_freeze_count() >= len(old)
        # kept, so that they reach the oldest generation: far more than its default trigger
        kept = [_Node() for _ in range(300_000)]
        assert collector.count[0] > 0  # the young generation collects as before
        assert collector.count[2] == 0  # never the full collection
        assert gc.get_threshold()[:2] == thresholds[:2]
        del kept
    assert gc.get_threshold() == thresholds
    assert gc.get_freeze_count() == 0
    assert collector.longest_s > 0 and collector.time_s[0] > 0


def test_between_trials_frees_what_the_trial_left_and_the_stats_stop_at_exit() -> None:
    with managed_collector() as collector:
        gc.disable()  # nothing collects on its own here: between_trials must
        try:
            before = len(gc.get_objects(generation=0)) + len(gc.get_objects(generation=1))
            for _ in range(500):
                _Node()
            collector.between_trials()
            after = len(gc.get_objects(generation=0)) + len(gc.get_objects(generation=1))
        finally:
            gc.enable()
        assert collector.count[1] >= 1
        assert after < before + 500  # the cycles were freed, not kept
    counted = list(collector.count)
    gc.collect()
    assert collector.count == counted  # the callback is gone
