"""Learning sessions on the paper plant over the fieldbus: calibration, learning, table reuse."""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from drivers.cabinet_file import load_cabinet
from drivers.errors import ConfigError
from hil.cli import builtin_cabinet
from hil.embedded import run_embedded
from hil.experiment import load_experiment
from hil.ilc import IlcConfig, PathIlc
from hil.ilc_table import load_table, save_table
from hil.metrics import format_table
from hil.path import load_path
from hil.registration_file import read_registration
from hil.session import SessionResult
from hil.session_setup import SessionOptions
from sim_target.tracker_placement import CELL
from tests.conftest import registration_of
from tests.test_session_log import read as read_log

PLAN = """
name = "two-fast"
[ilc]
t_d = 0.05
[calibration]
settle_s = 1.0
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
    options = SessionOptions(load_experiment(folder / "plan.toml"), table_out=table,
                             log=folder / "session.mcap")
    result = run_embedded(load_cabinet(builtin_cabinet()), options, say=lines.append)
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
    # the registration's quick check passed, well within its bound (1 mm)
    assert res.registration_check is not None and res.registration_check < 0.8e-3
    assert any(line.startswith("registration check at λ = 0: the tracker sees the TCP")
               for line in learned.lines)
    assert "trial 1" in learned.lines[-1]
    # the garbage collector never scanned the whole heap once the drives were started
    assert res.collector is not None and res.collector.count[2] == 0


def test_the_session_log_holds_every_cycle_trial_and_table(learned: Learned) -> None:
    res = learned.result
    assert res.log is not None and res.log.error is None and res.log.dropped == 0
    topics, _ = read_log(res.log.path)
    every, truth = topics["/hil/cycle"], topics["/sim/tcp_truth"]
    assert len(every) == len(truth)
    # from the registration's check on (trial −5, then the calibration −1) every cycle is
    # logged, once, in order; while the drives enable (−2) every cycle but the one that finds
    # them all enabled (the master's run_until sends nothing in it)
    numbers = np.array([c.cycle for c in every])
    first = next(i for i, c in enumerate(every) if c.trial == -5)
    assert np.all(np.diff(numbers[first:]) == 1) and np.all(np.diff(numbers[:first]) >= 1)
    assert np.all(np.diff([c.t for c in every]) > 0)
    enabling = [c for c in every if c.trial == -2]
    check = [c for c in every if c.trial == -5]
    calibration = [c for c in every if c.trial == -1]
    assert enabling and check and calibration
    assert all(c.lam_dot == 0 and not c.output for c in enabling + check + calibration)
    assert every[0].trial == -2 and every[len(enabling)].trial == -5
    assert every[len(enabling) + len(check)].trial == -1
    cycles = [c for c in every if c.trial >= 0]
    truth = [p for c, p in zip(every, truth, strict=True) if c.trial >= 0]
    assert len(cycles) == sum(r.position.size for r in res.trials)
    # the logged reference and truth give back the trial figures
    x_r = np.array([c.x_r for c in cycles])
    x = np.array([p.position for p in truth])
    trial_of = np.array([c.trial for c in cycles])
    for r, logged in zip(res.trials, topics["/hil/trial"], strict=True):
        worst = 1e3 * np.linalg.norm(x_r[trial_of == r.index] - x[trial_of == r.index],
                                     axis=1).max()
        assert worst == pytest.approx(r.max_mm, rel=1e-9)
        assert logged.max_mm == r.max_mm and logged.rms_mdeg == r.rms_mdeg
    assert any(c.learning for c in cycles) and all(c.output for c in cycles)
    with open(res.log.path, "rb") as f:
        reader = make_reader(f)
        names = [a.name for a in reader.iter_attachments()]
        session = next(m for m in reader.iter_metadata() if m.name == "session").metadata
    assert {"robot.urdf", "path.toml", "plan.toml", "plant_profile.toml",
            "ilc_table_trial0.npz", "ilc_table_trial1.npz"} <= set(names)
    assert session["plan"] == "two-fast" and session["path_digest"] == load_path().digest
    raw = topics["/tracker/raw"]  # one sample per datagram, one datagram per ms
    assert len(raw) >= len(cycles) and res.log.tracker_dropped == 0
    assert all(a.t_arrival <= b.t_arrival for a, b in itertools.pairwise(raw))
    assert sum(r.status & 1 for r in raw) > 0.9 * len(raw)  # VALID
    states: dict[int, list[str]] = {}
    for msg in topics["/drives/status"]:
        states.setdefault(msg["node"], []).append(msg["state"])
    assert sorted(states) == [1, 2, 3, 4, 5, 6]
    for seen in states.values():  # the enable sequence, each change once
        assert seen[-1] == "OPERATION_ENABLED" and len(seen) >= 2
        assert all(a != b for a, b in itertools.pairwise(seen))


def test_a_session_log_is_a_table_source(learned: Learned, tmp_path: Path) -> None:
    """--ilc-table SESSION.mcap takes the table after that session's last trial: the same as
    the table file written after it; a log without tables is refused, naming the cause."""
    assert learned.result.log is not None
    from hil.log.tables import last_table

    name, content = last_table(learned.result.log.path)
    assert name == "ilc_table_trial1.npz"
    keys = {"path_hash": load_path().digest, "n_intervals": 10_000}
    from_log = load_table("log", keys, content=content)
    from_file = load_table(learned.table, keys)
    np.testing.assert_array_equal(from_log.u, from_file.u)
    np.testing.assert_array_equal(from_log.alpha, from_file.alpha)
    empty = tmp_path / "empty.mcap"
    from hil.log.logger import SessionLog

    SessionLog(empty).close()
    with pytest.raises(ConfigError, match="holds no ILC table"):
        last_table(empty)
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file")
    with pytest.raises(ConfigError, match="not a readable session log"):
        last_table(tmp_path / "junk.mcap")


def test_the_report_reads_the_figures_back_from_the_log(learned: Learned,
                                                        tmp_path: Path) -> None:
    from hil.cli import main
    from hil.log.report import format_report, read_report

    assert learned.result.log is not None
    report = read_report(learned.result.log.path)
    assert [(t.index, t.max_mm, t.rms_mdeg) for t in report.trials] == [
        (r.index, r.max_mm, r.rms_mdeg) for r in learned.result.trials]
    assert report.metadata["plan"] == "two-fast"
    # the tracker sees the truth to within its noise and lag, and the registration's error of
    # the reflector offset (the TCP it maps the reflector to is off by that much)
    offset = read_registration(registration_of(load_cabinet(builtin_cabinet()))).registration
    slack = 1e3 * float(np.linalg.norm(offset.offset - np.array(CELL.reflector_offset_m)))
    for t, r in zip(report.trials, learned.result.trials, strict=True):
        assert abs(t.tracker_max_mm - r.max_mm) < 0.3 * r.max_mm + slack
        assert abs(t.tracker_rms_mm - r.rms_mm) < 0.3 * r.rms_mm + slack
    text = format_report(report)
    assert "figures on the plant's true TCP" in text and "the tracker's view" in text
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n garbage")
    assert main(["report", str(bad)]) == 2
    # the plots of a real session: the calibration's band first, the time from trial 0 on
    from hil.log.plots import session_series

    series = session_series(learned.result.log.path)
    assert [b.index for b in series.trials] == [-2, -5, -1, 0, 1]
    assert series.trials[3].start_s == 0.0
    assert series.trials[2].end_s == pytest.approx(0.0, abs=1e-9)  # ends where trial 0 starts
    for band, r in zip(series.trials[3:], learned.result.trials, strict=True):
        assert band.max_mm == pytest.approx(r.max_mm, rel=1e-9)
    out = tmp_path / "session.png"
    assert main(["report", str(learned.result.log.path), "--plot", str(out)]) == 0
    assert out.stat().st_size > 10_000 and (tmp_path / "session_3d.png").is_file()


def test_the_learned_table_is_written_and_matches_the_path(learned: Learned) -> None:
    tables = load_table(learned.table, {"path_hash": load_path().digest, "n_intervals": 10_000})
    assert tables.metadata["speed"] == 0.12 and tables.metadata["experiment"] == "two-fast"
    assert np.abs(tables.u).max() > 1e-5  # something was learned


def test_the_table_as_pure_feedforward(learned: Learned, tmp_path: Path) -> None:
    """Experiment 2 in small, from the first session's log: no learning, the table applied;
    the log is not touched."""
    plan = tmp_path / "ff.toml"
    plan.write_text('ilc_table = "required"\n[ilc]\nt_d = 0.05\n[calibration]\nsettle_s = 1.0\n'
                    'iterations = 2\n[[trial]]\nspeed = 0.12\nlearning = false\n')
    assert learned.result.log is not None
    source = learned.result.log.path
    before = source.read_bytes()
    res = run_embedded(load_cabinet(builtin_cabinet()),
                      SessionOptions(load_experiment(plan), table_in=source),
                      say=lambda s: None)
    (ff,) = res.trials
    first = learned.result.trials[0]
    assert ff.rms_mm < 0.6 * first.rms_mm, format_table([first, ff])
    assert source.read_bytes() == before


def test_bad_tables_are_refused_before_anything_moves(tmp_path: Path) -> None:
    other = tmp_path / "other.npz"
    save_table(other, PathIlc(IlcConfig(n_intervals=2000)), {"path_hash": load_path().digest})
    cabinet = load_cabinet(builtin_cabinet())
    with pytest.raises(ConfigError, match="N"):
        run_embedded(cabinet, SessionOptions(load_experiment("experiment1"), table_in=other),
                    say=lambda s: None)
    with pytest.raises(ConfigError, match="needs a learned table"):
        run_embedded(cabinet, SessionOptions(load_experiment("experiment2")), say=lambda s: None)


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
    res = run_embedded(load_cabinet(builtin_cabinet()), options, say=lines.append)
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


#: calibration, then one fast trial
MOVE_PLAN = PLAN.replace('"two-fast"', '"from-elsewhere"').replace(
    "[[trial]]\nspeed = 0.12\n[[trial]]\nspeed = 0.12\n", "[[trial]]\nspeed = 0.2\n")


def test_the_session_moves_an_arm_that_is_elsewhere_to_the_start_then_calibrates(
        tmp_path: Path) -> None:
    """The arm starts 0.2 rad away on J1 (and less on the others): a joint move at most 0.25
    rad/s to the path's start, logged as phase −4 between the enabling and the calibration;
    then the calibration and a whole trial, as from the start. The embedded rig of a session
    starts the arm at the path's start: no move, and a line saying so."""
    from hil.cycle_record import Phase
    from hil.embedded import EmbeddedRig, cell_tracker
    from hil.motion import AT_START_RAD, MOVE_RAD_S
    from hil.session import run_session
    from hil.session_setup import prepare_session

    (tmp_path / "plan.toml").write_text(MOVE_PLAN)
    log = tmp_path / "s.mcap"
    lines: list[str] = []
    cabinet = load_cabinet(builtin_cabinet())
    session = prepare_session(cabinet, SessionOptions(
        load_experiment(tmp_path / "plan.toml"), log=log,
        registration=registration_of(cabinet)), say=lines.append)
    away = np.array([0.2, -0.1, 0.08, 0.15, -0.1, 0.12])
    rig = EmbeddedRig(session.cabinet, start=list(session.start + away),
                      tracker=cell_tracker(session.cabinet, 1))
    res = run_session(session, rig)
    assert res.stopped is None and res.calibration is not None, (res.stopped, lines)
    (trial,) = res.trials
    assert trial.complete and trial.max_mm < 20.0, format_table(res.trials)
    move = next(line for line in lines if line.startswith("move to the path's start"))
    assert re.match(r"move to the path's start: 11\.\d\d° on J1 at most, peak 0\.250 rad/s",
                    move), move
    assert lines.index(move) < next(i for i, line in enumerate(lines)
                                    if line.startswith("calibration at"))
    topics, _ = read_log(log)
    every = topics["/hil/cycle"]
    phases = list(dict.fromkeys(c.trial for c in every))
    assert phases == [Phase.ENABLING, Phase.TO_START, Phase.CHECK, Phase.CALIBRATION, 0]
    moving = [c for c in every if c.trial == Phase.TO_START]
    assert len(moving) == pytest.approx((1.875 * 0.2 / MOVE_RAD_S + 2 * 0.5) / 1e-3, abs=20)
    assert max(np.abs(c.qd).max() for c in moving) < 1.2 * MOVE_RAD_S
    assert np.abs(np.asarray(moving[0].q) - (session.start + away)).max() < 0.01
    assert np.abs(np.asarray(moving[-1].q) - session.start).max() < AT_START_RAD
    numbers = np.array([c.cycle for c in every if c.trial != Phase.ENABLING])
    assert np.all(np.diff(numbers) == 1)


def test_an_arm_at_the_start_is_not_moved(learned: Learned) -> None:
    from hil.motion import AT_START_RAD

    (line,) = [s for s in learned.lines if s.startswith("move to the path's start")]
    assert line.startswith("move to the path's start: none, the arm is there (every joint "
                           f"within {AT_START_RAD * 1e3:g} mrad")
    assert learned.result.log is not None
    topics, _ = read_log(learned.result.log.path)
    assert not any(c.trial == -4 for c in topics["/hil/cycle"])
