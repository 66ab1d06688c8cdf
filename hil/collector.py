"""Python's garbage collector around a session's cycles: nothing long-lived is scanned on a cycle.

CPython's cyclic collector runs whenever enough objects were allocated, on whatever cycle that
happens to be. Its older generations scan every tracked object of the process: the robot model,
MuJoCo's and Pinocchio's bindings, numpy's and the project's modules, the session's tables. In a
default ``hil run`` trial (bench: one trial, 9 839 cycles) that was 11 collections of the middle
generation at 1.5 ms median and one full collection of 51 ms, each inside one 1 ms cycle.

:func:`managed_collector`, entered once the drives are configured and before anything on the
bus is cyclic (the session's objects are all made by then; its one full collection takes ~0.1 s):

- collects once, then freezes every object there is (``gc.freeze``): the collector never scans
  them again;
- leaves the youngest generations collecting as they do (what a cycle makes and drops costs
  tens of µs to find), and switches the automatic full collection off;
- :meth:`Collector.between_trials` collects the objects made since the freeze, at a trial's
  end (or a recovery's), where the work of a trial's end is done anyway;
- on exit, restores the thresholds and unfreezes.

It counts every collection that ran inside it, and their time, by generation.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

#: The full collection's threshold inside: never reached in a session.
NEVER = 1 << 30


@dataclass
class Collector:
    """The collections that ran inside :func:`managed_collector`: count and total time (s) per
    generation, and the longest (s)."""

    count: list[int] = field(default_factory=lambda: [0, 0, 0])
    time_s: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    longest_s: float = 0.0
    _started: float = 0.0

    def _callback(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._started = time.perf_counter()
            return
        spent = time.perf_counter() - self._started
        generation = info["generation"]
        self.count[generation] += 1
        self.time_s[generation] += spent
        self.longest_s = max(self.longest_s, spent)

    def between_trials(self) -> None:
        """Collect what was made since the freeze and survived (the middle generation's
        collection; the frozen objects are not scanned)."""
        gc.collect(1)


@contextmanager
def managed_collector() -> Iterator[Collector]:
    """The collector managed for a session's cycles (the module docstring); yields its
    counts."""
    stats = Collector()
    thresholds = gc.get_threshold()
    gc.collect()
    gc.freeze()
    gc.set_threshold(thresholds[0], thresholds[1], NEVER)
    gc.callbacks.append(stats._callback)
    try:
        yield stats
    finally:
        gc.callbacks.remove(stats._callback)
        gc.set_threshold(*thresholds)
        gc.unfreeze()
