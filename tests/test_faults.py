"""Fault injection (sim_target/faults.py) and the whole system's reaction to each fault.

The injector's own effects are checked on the bus against a master (what is lost, late, short,
missed); the reactions end to end in short sessions on the embedded cabinet: a stop that names
the node, the code and its meaning within a bounded number of cycles, bridged losses that are
counted, tracker trouble that pauses learning and is learned past, and a log with every cycle.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from drivers.cabinet_file import load_cabinet
from drivers.canopen.master import Master
from drivers.errors import ConfigError
from hil.cli import builtin_cabinet, main
from hil.embedded import plan_faults, run_embedded
from hil.experiment import load_experiment, parse_experiment
from hil.log.records import CYCLE
from hil.log.report import read_log
from hil.session_setup import SessionOptions
from sim_target.cabinet import VirtualCabinet
from sim_target.fault_spec import KINDS, parse_fault, parse_fault_arg
from sim_target.faults import FaultInjector
from tests.conftest import make_cabinet
from tools.fault_matrix import BRIDGED, DROPPED, PAUSED, STOP, Case, Outcome, outcome, plan

# -- the fault specs ----------------------------------------------------------------------------


def test_a_fault_argument_names_kind_trigger_and_values() -> None:
    spec = parse_fault_arg("drive_fault@1:0.5,node=3,code=0x8611")
    assert (spec.kind, spec.trial, spec.lam, spec.at_s) == ("drive_fault", 1, 0.5, None)
    assert spec.node == 3 and spec["code"] == 0x8611
    assert spec.describe() == "drive_fault in trial 1 at λ = 0.5 (node=3, code=0x8611)"
    timed = parse_fault_arg("beam_break@2.5s")
    assert timed.at_s == 2.5 and timed["duration_s"] == KINDS["beam_break"][1]["duration_s"].default
    assert parse_fault_arg("nmt_change@0:0.1,node=2,state=reset").state == "reset"


@pytest.mark.parametrize(("text", "words"), [
    ("overheat@1s", ["kind = 'overheat'", "allowed:", "tpdo_loss"]),
    ("drive_fault@1s", ["needs node"]),
    ("tpdo_loss@1s,node=200", ["node = 200", "[1, 127]"]),
    ("tpdo_loss@1s,node=2,cycles=0.5", ["cycles = 0.5", "an integer"]),
    ("beam_break@1s,duration_s=-1", ["duration_s = -1", "s"]),
    ("beam_break@1s,sigma_m=1", ["unknown key 'sigma_m'", "duration_s"]),
    ("beam_break@soon", ["WHEN 'soon'", "TRIAL:LAM"]),
    ("beam_break@1:1.5", ["lam = 1.5", "[0, 1)"]),
    ("beam_break", ["KIND@WHEN"]),
    ("nmt_change@1s,node=2,state=sleeping", ["state = 'sleeping'", "pre-operational"]),
])
def test_a_bad_fault_argument_is_refused_with_the_key_and_what_is_allowed(
        text: str, words: list[str]) -> None:
    with pytest.raises(ConfigError) as info:
        parse_fault_arg(text)
    for word in words:
        assert word in str(info.value), str(info.value)


def test_a_plan_carries_faults_and_refuses_a_bad_one_naming_the_file(tmp_path: Path) -> None:
    good = {"trial": [{"speed": 0.1}], "fault": [
        {"kind": "beam_break", "trial": 0, "lam": 0.4, "duration_s": 0.5},
        {"kind": "tpdo_loss", "at_s": 3.0, "node": 2}]}
    exp = parse_experiment(good, source=tmp_path / "p.toml")
    assert [f.kind for f in plan_faults(exp)] == ["beam_break", "tpdo_loss"]
    with pytest.raises(ConfigError, match=r"p\.toml: fault 0: give either at_s"):
        plan_faults(parse_experiment({"trial": [{"speed": 0.1}], "fault": [
            {"kind": "beam_break", "at_s": 1.0, "trial": 0, "lam": 0.2}]},
            source=tmp_path / "p.toml"))
    bad = tmp_path / "bad.toml"
    bad.write_text('[[trial]]\nspeed = 0.1\n[[fault]]\nkind = "tpdo_loss"\nat_s = 1.0\n')
    assert main(["run", "--plan", str(bad), "--no-log"]) == 2  # refused before anything starts


def test_faults_for_nodes_or_a_plant_the_cabinet_lacks_are_refused() -> None:
    cabinet = make_cabinet(2)
    sim = VirtualCabinet(cabinet, clock="sync")
    try:
        with pytest.raises(ConfigError, match="node 7 is not in the cabinet"):
            FaultInjector([parse_fault_arg("node_death@1s,node=7")], sim)
        with pytest.raises(ConfigError, match="takes no external torque"):
            FaultInjector([parse_fault({"kind": "collision", "at_s": 1.0}, "x")], sim)
    finally:
        sim.shutdown()


# -- what the injector does on the bus ----------------------------------------------------------


def _bus_run(fault: str, cycles: int = 60) -> tuple[list[tuple[int, ...]], list[int], Master,
                                                   VirtualCabinet]:
    """A master and two drives with ``fault``; per cycle the COB-IDs that were missing, and
    the malformed count."""
    cabinet = make_cabinet(2)
    sim = VirtualCabinet(cabinet, clock="sync")
    sim.tap = FaultInjector([parse_fault_arg(fault)], sim)
    sim.start()
    master = Master(cabinet)
    missing, malformed = [], []
    try:
        master.configure()
        master.activate()
        for _ in range(cycles):
            report = master.collect()
            missing.append(report.status.missing)
            malformed.append(report.status.malformed)
            master.send()
        return missing, malformed, master, sim
    finally:
        master.shutdown()
        sim.shutdown()


def test_tpdo_loss_loses_exactly_the_given_syncs_of_one_node() -> None:
    missing, *_ = _bus_run("tpdo_loss@0.02s,node=2,cycles=4")
    lost = [k for k, m in enumerate(missing) if m]
    assert len(lost) == 4 and lost == list(range(lost[0], lost[0] + 4))
    assert all(missing[k] == (0x182,) for k in lost)


def test_late_tpdos_arrive_the_given_syncs_later_and_the_fresh_ones_win() -> None:
    missing, *_ = _bus_run("tpdo_late@0.02s,node=1,cycles=1,delay=2")
    lost = [k for k, m in enumerate(missing) if m]
    assert len(lost) == 1 and missing[lost[0]] == (0x181,)


def test_a_corrupt_frame_is_counted_as_malformed_and_bridged() -> None:
    missing, malformed, master, _ = _bus_run("corrupt_frame@0.02s,node=1")
    assert sum(malformed) == 1
    k = malformed.index(1)
    assert missing[k] == (0x181,) and not any(missing[k + 1:])
    assert master.network is not None and master.network.counters.malformed >= 1


def test_sync_loss_stops_the_drives_but_not_the_physics() -> None:
    missing, _, _, sim = _bus_run("sync_loss@0.02s,cycles=3")
    lost = [k for k, m in enumerate(missing) if m]
    assert len(lost) == 3 and all(len(missing[k]) == 2 for k in lost)
    assert all(d.counters.syncs == sim.syncs - 3 for d in sim.drives)


def test_a_dead_node_sends_nothing_more() -> None:
    missing, *_ = _bus_run("node_death@0.02s,node=2", cycles=80)
    first = next(k for k, m in enumerate(missing) if m)
    assert all(m == (0x182,) for m in missing[first:])


# -- reactions, end to end ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def cabinet():  # type: ignore[no-untyped-def]
    return load_cabinet(builtin_cabinet())


def _session(cabinet, faults: str | list[str], trials: int, folder: Path,  # type: ignore[no-untyped-def]
             case: Case) -> Outcome:
    texts = [faults] if isinstance(faults, str) else faults
    log, table = folder / "s.mcap", folder / "t.npz"
    result = run_embedded(cabinet, SessionOptions(plan(trials), log=log, table_out=table),
                          faults=tuple(parse_fault_arg(t) for t in texts), say=lambda _: None)
    return outcome(case, result, log, table, cabinet.bus.cycle_time)


def test_a_drive_fault_stops_every_axis_naming_node_code_and_meaning(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "s.mcap"
    code = main(["run", "--plan", str(_plan_file(tmp_path)), "--log", str(log),
                 "--fault", "drive_fault@0:0.1,node=3,code=0x2310"])
    err = capsys.readouterr().err
    assert code == 1, err
    assert "node 3" in err and "0x2310" in err and "over-current" in err
    assert "every drive at rest" in err
    from mcap.reader import make_reader

    with open(log, "rb") as f:
        messages = {(ch.topic, msg.log_time) for _, ch, msg in make_reader(f).iter_messages(
            topics=["/sim/faults", "/hil/events"])}
    injected = min(t for topic, t in messages if topic == "/sim/faults")
    stopped = min(t for topic, t in messages if topic == "/hil/events" and t >= injected)
    assert 0 < stopped - injected <= 3_000_000  # within 3 cycles
    cycles = read_log(log, {"/hil/cycle": CYCLE})[0]["/hil/cycle"]
    assert (np.diff(cycles["cycle"].astype(np.int64)) == 1).all()  # every cycle is logged
    stop = cycles[cycles["trial"] == -3]
    assert stop.size >= 1 and np.abs(stop["qd"][-1]).max() < 1e-3  # came to rest


def _plan_file(folder: Path) -> Path:
    path = folder / "short.toml"
    path.write_text('name = "short"\n[ilc]\nt_d = 0.05\n[calibration]\nenabled = false\n'
                    '[[trial]]\nspeed = 0.12\n')
    return path


# cycles from the injection to the stop: an EMCY is seen in the next cycle or the one after; a
# silent node after missing_limit (3) cycles without its TPDOs, plus that first one
@pytest.mark.parametrize(("fault", "limit"), [
    ("node_death@0:0.1,node=4", 4), ("tpdo_loss@0:0.1,node=2,cycles=10", 4),
    ("nmt_change@0:0.1,node=5", 2), ("divergence@0:0.1", 2),
    # the master's heartbeat consumer: 0.35 s (sim.toml) after the last heartbeat heard
    ("heartbeat_loss@0:0.1,node=4", 350),
    ("collision@0:0.1,joint=2,torque_nm=3000,duration_s=0.1", 60)])
def test_a_stop_worthy_fault_stops_the_robot_within_a_bounded_number_of_cycles(
        cabinet, tmp_path: Path, fault: str, limit: int) -> None:  # type: ignore[no-untyped-def]
    out = _session(cabinet, fault, 1, tmp_path, Case(fault, STOP))
    assert out.ok, out
    assert out.cycles is not None and out.cycles <= limit, out


def test_bridged_and_dropped_faults_are_counted_and_the_session_completes(
        cabinet, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    faults = ["tpdo_loss@0:0.15,node=2", "corrupt_frame@0:0.25,node=1",
              "tpdo_late@0:0.35,node=3", "sync_loss@0:0.45,cycles=2",
              "malformed@0:0.55,count=12", "foreign@0:0.6,count=5", "outliers@0:0.7,count=3"]
    log = tmp_path / "s.mcap"
    result = run_embedded(cabinet, SessionOptions(plan(1), log=log),
                          faults=tuple(parse_fault_arg(f) for f in faults), say=lambda _: None)
    assert result.stopped is None and result.trials[0].complete
    injected = [n.name for n in result.notes if n.name != "ended"]
    assert injected == [f.partition("@")[0] for f in faults]
    bridged = [e for e in result.events if e.kind == "bus" and "bridged" in e.text]
    assert len(bridged) == 4  # a run of losses per bus fault, each bridged once
    assert any("PDO 0x181 has" in e.text for e in result.events)  # the malformed frame
    rx = result.tracker
    assert rx["rx_short"] + rx["rx_magic"] + rx["rx_crc"] == 12
    assert rx["rx_foreign_sender"] == 5 and rx["kf_gated"] >= 3
    tracker = [e.text for e in result.events if e.kind == "tracker"]
    assert tracker and all(t.startswith("dropped (counted): ") for t in tracker), tracker
    assert any("foreign_sender 5" in t for t in tracker)  # learning never paused for them
    assert result.log is not None and result.log.dropped == 0
    cycles = read_log(log, {"/hil/cycle": CYCLE})[0]["/hil/cycle"]
    assert (np.diff(cycles["cycle"].astype(np.int64)) == 1).all()


def test_tracker_trouble_pauses_learning_there_and_the_next_trial_still_converges(
        cabinet, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    out = _session(cabinet, ["beam_break@0:0.3,duration_s=0.4", "frozen@0:0.6,duration_s=0.3",
                             "noise_burst@0:0.8,duration_s=0.2,sigma_m=0.0005"],
                   2, tmp_path, Case("beam_break", PAUSED, 2))
    assert out.ok, out
    cycles = read_log(tmp_path / "s.mcap", {"/hil/cycle": CYCLE})[0]["/hil/cycle"]
    trial0 = cycles[cycles["trial"] == 0]
    invalid = trial0["tracker_valid"] == 0
    assert invalid.any() and not trial0["learning"][invalid].any()  # no update from bad data
    # the three faults: 0.4, 0.3 and 0.2 s of no valid estimate (and a bounded recovery each)
    assert 900 <= invalid.sum() <= 1050, invalid.sum()
    # learned on with the rest of the path: trial 1 away from the paused intervals is at what
    # a clean trial 1 reaches (2.09 mm without the faults; trial 0: 3.41 mm)
    assert out.next_mm is not None and out.next_mm < 0.7 * out.trial_mm[0], out


def test_outcome_ok_needs_the_expected_reaction() -> None:
    case = Case("x@1s", STOP)
    assert not Outcome(case, cycles=2, stopped=False).ok
    assert Outcome(case, cycles=2, stopped=True).ok
    assert not Outcome(Case("x@1s", BRIDGED), cycles=2, stopped=True).ok
    assert not Outcome(Case("x@1s", DROPPED), stopped=False).ok
    assert not Outcome(case, cycles=2, stopped=True, lost="log: 3 cycles missing").ok
    assert not Outcome(Case("x@1s", PAUSED, 2), cycles=1, paused=5, trial_mm=(3.0, 2.0),
                       clean_mm=(3.0, 1.5), next_mm=2.0).ok  # learned worse than clean
    assert Outcome(Case("x@1s", PAUSED, 2), cycles=1, paused=5, trial_mm=(3.0, 2.0),
                   clean_mm=(3.0, 1.8), next_mm=2.0).ok


def test_a_short_frame_is_one_the_format_can_carry() -> None:
    from sim_target.faults import _shorter

    assert _shorter(12, True) == 8 and _shorter(64, True) == 48 and _shorter(8, False) == 7


def test_the_shipped_plans_inject_nothing() -> None:
    assert load_experiment("experiment1").faults == ()


def test_the_tpdo_loss_a_session_bridges_is_the_cabinet_files(
        cabinet, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    import dataclasses

    tolerant = dataclasses.replace(cabinet, timeouts=dataclasses.replace(
        cabinet.timeouts, missing_tpdo_cycles=6))
    result = run_embedded(tolerant, SessionOptions(plan(1)), faults=(
        parse_fault_arg("tpdo_loss@0:0.1,node=2,cycles=5"),), say=lambda _: None)
    assert result.stopped is None and result.trials[0].complete  # 5 < 6: bridged
    assert [e.kind for e in result.events] == ["bus"]


# -- recovery -----------------------------------------------------------------------------------


def test_a_node_that_cannot_confirm_rest_is_never_reset(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A dead node cannot confirm that it took the quick stop: the recovery is refused, no node
    is reset (no enabling after the stop), and the session ends with the stop, saying why."""
    log = tmp_path / "s.mcap"
    (tmp_path / "two.toml").write_text(
        'name = "two"\n[ilc]\nt_d = 0.05\n[calibration]\nenabled = false\n'
        '[[trial]]\nspeed = 0.12\n[[trial]]\nspeed = 0.12\n')
    code = main(["run", "--plan", str(tmp_path / "two.toml"), "--log", str(log),
                 "--fault", "node_death@0:0.1,node=4", "--recover", "1"])
    out = capsys.readouterr()
    assert code == 1, out.err
    assert "recovering from" not in out.out and "recovery refused" in out.out
    assert "quick stop: not confirmed by J4" in out.out
    (line,) = [s for s in out.err.splitlines() if s.startswith("hil run: stopped at")]
    assert "node 4" in line or "0x184" in line, line
    assert ("not recovered: the quick stop was not confirmed (not confirmed by J4), and a node "
            "not confirmed at rest is never reset" in line)
    assert "the drives did not all report rest within 2 s" in line
    cycles = read_log(log, {"/hil/cycle": CYCLE})[0]["/hil/cycle"]
    trial = cycles["trial"]
    stop = int(np.flatnonzero(trial == -3)[0])
    assert set(trial[stop:].tolist()) == {-3}  # the quick stop, and nothing after it
    assert (np.diff(cycles["cycle"].astype(np.int64)) == 1).all()


def test_a_confirmed_stop_is_recovered_and_the_arm_moved_back_to_the_start(
        cabinet, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """A drive fault: quick stop confirmed, every node recommissioned, the joint move back to
    the path's start (phase −4, the move before the calibration's), the next trial."""
    log = tmp_path / "s.mcap"
    lines: list[str] = []
    result = run_embedded(cabinet, SessionOptions(plan(2), log=log, recover=1),
                          faults=(parse_fault_arg("drive_fault@0:0.3,node=3,code=0x2310"),),
                          say=lines.append)
    assert result.stopped is None, (result.stopped, lines)
    (recovery,) = result.recoveries
    assert recovery.halted_s > recovery.stopped_s and "0x2310" in recovery.cause
    assert [t.complete for t in result.trials] == [False, True]
    assert any(s.startswith("move to the path's start: ") and "peak 0.250 rad/s" in s
               for s in lines), lines
    cycles = read_log(log, {"/hil/cycle": CYCLE})[0]["/hil/cycle"]
    phases = [int(k) for k, _ in itertools.groupby(cycles["trial"].tolist())]
    assert phases == [-2, -5, 0, -3, -2, -4, 1]  # the registration check (-5) before trial 0
    back = cycles[cycles["trial"] == -4]
    assert np.abs(back["qd"]).max() < 1.2 * 0.25 and np.abs(back["qd"][-1]).max() < 1e-2
    assert (np.diff(cycles["cycle"].astype(np.int64)) == 1).all()
