"""Learning sessions on the paper plant over the fieldbus: calibration, learning, table reuse."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from drivers.cabinet import load_cabinet
from drivers.errors import ConfigError
from hil.cli import builtin_cabinet
from hil.experiment import load_experiment
from hil.ilc import IlcConfig, PathIlc, load_table, save_table
from hil.metrics import format_table
from hil.path import load_path
from hil.session import SessionOptions, SessionResult, run_session

PLAN = """
name = "two-fast"
[ilc]
t_d = 0.05
[calibration]
settle_s = 0.4
iterations = 2
[[trial]]
speed = 0.12
[[trial]]
speed = 0.12
"""


@dataclass
class Learned:
    result: SessionResult
    lines: list[str]
    table: Path


@pytest.fixture(scope="module")
def learned(tmp_path_factory: pytest.TempPathFactory) -> Learned:
    folder = tmp_path_factory.mktemp("session")
    (folder / "plan.toml").write_text(PLAN)
    table = folder / "table.npz"
    lines: list[str] = []
    options = SessionOptions(load_experiment(folder / "plan.toml"), table_out=table)
    result = run_session(load_cabinet(builtin_cabinet()), options, say=lines.append)
    return Learned(result, lines, table)


def test_calibration_then_learning_lowers_the_true_error(learned: Learned) -> None:
    res = learned.result
    first, second = res.trials
    text = format_table(res.trials)
    assert res.stopped is None and not res.interrupted, res.events
    cal = res.calibration
    assert cal is not None
    assert np.linalg.norm(cal.error_after) < 0.5 * np.linalg.norm(cal.error_before)
    assert 0.3 < first.max_mm < 20.0, text  # millimetres without learning
    assert second.rms_mm < 0.6 * first.rms_mm, text  # one trial of ILC
    assert second.max_mm < first.max_mm, text
    assert np.isfinite(first.max_mdeg) and first.position.size > 8000
    assert any(line.startswith("calibration at λ = 0") for line in learned.lines)
    assert "trial 1" in learned.lines[-1]


def test_the_learned_table_is_written_and_matches_the_path(learned: Learned) -> None:
    tables = load_table(learned.table, {"path_hash": load_path().digest, "n_intervals": 10_000})
    assert tables.metadata["speed"] == 0.12 and tables.metadata["experiment"] == "two-fast"
    assert np.abs(tables.u).max() > 1e-5  # something was learned


def test_the_table_as_pure_feedforward(learned: Learned, tmp_path: Path) -> None:
    """Experiment 2 in small: no learning, the table applied; the file is not touched."""
    plan = tmp_path / "ff.toml"
    plan.write_text('ilc_table = "required"\n[ilc]\nt_d = 0.05\n[calibration]\nsettle_s = 0.4\n'
                    'iterations = 2\n[[trial]]\nspeed = 0.12\nlearning = false\n')
    before = learned.table.read_bytes()
    res = run_session(load_cabinet(builtin_cabinet()),
                      SessionOptions(load_experiment(plan), table_in=learned.table),
                      say=lambda s: None)
    (ff,) = res.trials
    first = learned.result.trials[0]
    assert ff.rms_mm < 0.6 * first.rms_mm, format_table([first, ff])
    assert learned.table.read_bytes() == before


def test_bad_tables_are_refused_before_anything_moves(tmp_path: Path) -> None:
    other = tmp_path / "other.npz"
    save_table(other, PathIlc(IlcConfig(n_intervals=2000)), {"path_hash": load_path().digest})
    cabinet = load_cabinet(builtin_cabinet())
    with pytest.raises(ConfigError, match="N"):
        run_session(cabinet, SessionOptions(load_experiment("experiment1"), table_in=other),
                    say=lambda s: None)
    with pytest.raises(ConfigError, match="needs a learned table"):
        run_session(cabinet, SessionOptions(load_experiment("experiment2")), say=lambda s: None)


#: two trials as PLAN, the second one on the table of the first (no learning)
DRIVE_PLAN = PLAN.replace('"two-fast"', '"drive-placement"') + "learning = false\n"


def test_drive_placement_end_to_end(tmp_path: Path) -> None:
    """Drives in CSP close the cascade; the ILC shifts their setpoint. Trial 0 learns (not
    during its start from rest), trial 1 runs the table as feedforward."""
    (tmp_path / "plan.toml").write_text(DRIVE_PLAN)
    table = tmp_path / "table.npz"
    lines: list[str] = []
    options = SessionOptions(load_experiment(tmp_path / "plan.toml"), table_out=table,
                             placement="drive")
    res = run_session(load_cabinet(builtin_cabinet()), options, say=lines.append)
    text = format_table(res.trials)
    assert res.stopped is None, res.events
    assert "drives enabled in CSP (cascade closed in the drive)" in lines[0]
    first, second = res.trials
    assert 0.3 < first.max_mm < 20.0, text
    assert second.rms_mm < 0.5 * first.rms_mm and second.max_mm < 0.8 * first.max_mm, text
    u = load_table(table, {"n_intervals": 10_000}).u
    # the start ramp from rest covers λ < 0.06 at 0.12 trials/s: nothing learned there, the
    # Q-filter (45 intervals) reaches in from both sides only
    assert np.all(u[50:550] == 0.0)
    assert np.abs(u[1000:]).max() > 1e-5
