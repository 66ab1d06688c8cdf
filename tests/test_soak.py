"""The soak in its short form (the long one: ``tools/soak.py``, 30 simulated minutes): trials
back to back with a random fault in each, recoveries from the stops, then the books."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.cabinet_file import load_cabinet
from hil.cli import builtin_cabinet
from tools.soak import expected, format_soak, run_soak, soak_faults


def test_soak_faults_are_seeded_recoverable_and_leave_the_last_trial_clean() -> None:
    a, b = soak_faults(40, [1, 2, 3], seed=5), soak_faults(40, [1, 2, 3], seed=5)
    assert [f.describe() for f in a] == [f.describe() for f in b]
    assert {f.kind for f in a}.isdisjoint({"node_death", "divergence"})
    assert all(1 <= (f.trial or 0) <= 38 for f in a)
    assert 20 <= len(a) <= 36  # 70 % of 38 trials
    assert expected("tpdo_loss", {"cycles": 5}) == ("fault", 0.01)
    assert expected("tpdo_loss", {"cycles": 1}) == ("bus", 0.01)


@pytest.mark.timeout(360)  # 40 simulated s: 50-75 s of wall time, more on a loaded machine
def test_a_short_soak_balances_its_books(tmp_path: Path) -> None:
    lines: list[str] = []
    # seed 10: a collision to recover from, a clock jump of the tracker, a flood of datagrams
    report = run_soak(load_cabinet(builtin_cabinet()), 40.0, tmp_path / "soak.mcap", seed=10,
                      rate=1.0, say=lines.append)
    text = format_soak(report, 64.0)
    assert report.ok(64.0), text
    assert report.recoveries >= 1 and report.stopped is None, text
    assert report.complete == report.trials - report.recoveries  # the stopped ones are partial
    assert len(report.matches) == report.trials - 2  # one fault in each trial but the ends
    assert report.cycles_logged > 40_000 and report.cycles_missing == 0
