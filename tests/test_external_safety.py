"""Safe by default against anything external (issue 15): an external cabinet is paced on the wall
clock unless lock-step is asked for, moves only after a confirmation that names the cabinet, the
nodes and the motion, and gets the nominal model's torques only when it says it drives the
model's robot. Every refusal is one line, exit status 2, before a master exists."""

from __future__ import annotations

import builtins
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.cabinet_file import load_cabinet
from drivers.errors import ConfigError
from hil.cli import EXIT_CONFIG, builtin_cabinet, main
from hil.confirm import NotConfirmed, confirm
from hil.demo import demo_motion, feedforward_off, run_demo
from hil.embedded import EmbeddedRig  # bound to the real master before any stand-in
from hil.experiment import parse_experiment
from hil.model.description import load_robot
from hil.motion import AT_START_RAD, MIN_MOVE_S, MOVE_RAD_S, JointMove, move_to_start
from hil.session_setup import SessionOptions, prepare_session
from hil.supervisor import SafetyStop
from tests.conftest import synthetic_registration

ROBOT = load_robot().name
#: one trial, no calibration: cheap to prepare
PLAN = 'name = "one"\n[ilc]\nt_d = 0.05\n[calibration]\nenabled = false\n[[trial]]\nspeed = 0.12\n'


class Built(Exception):
    """Raised by the stand-ins of the master and the external rig: what was built, and how."""


@pytest.fixture
def built(monkeypatch: pytest.MonkeyPatch) -> list[dict[str, Any]]:
    """Stand-ins for the external rig (``hil run``) and the master (``hil demo``): each records
    how it was built and stops the command there, before anything could be sent."""
    calls: list[dict[str, Any]] = []

    def rig(cabinet: Any, bind: Any, *, realtime: bool) -> None:
        calls.append({"what": "rig", "realtime": realtime, "cabinet": cabinet})
        raise Built

    def master(cabinet: Any, *, lockstep: bool) -> None:
        calls.append({"what": "master", "realtime": not lockstep, "cabinet": cabinet})
        raise Built

    monkeypatch.setattr("hil.rig.ExternalRig", rig)
    monkeypatch.setattr("drivers.canopen.master.Master", master)
    return calls


def _terminal(monkeypatch: pytest.MonkeyPatch, answer: str | None) -> list[str]:
    """stdin a terminal (``answer`` typed; None: no terminal); returns the questions asked."""
    asked: list[str] = []

    def ask(prompt: str) -> str:
        asked.append(prompt)
        if answer is None:
            raise AssertionError("asked without a terminal")
        return answer

    monkeypatch.setattr("hil.cli._stdin_is_terminal", lambda: answer is not None)
    monkeypatch.setattr(builtins, "input", ask)
    return asked


def _plan(tmp_path: Path) -> str:
    (tmp_path / "one.toml").write_text(PLAN)
    return str(tmp_path / "one.toml")


def _cabinet_without(tmp_path: Path, robot: str | None, *, plant: str = "paper") -> Path:
    """sim.toml with its robot line removed (None) or naming ``robot``, on ``plant``."""
    text = builtin_cabinet().read_text()
    line = f'robot = "{ROBOT}"'
    assert line in text and 'plant = "paper"' in text
    path = tmp_path / "cabinet.toml"
    path.write_text(text.replace(line, "" if robot is None else f'robot = "{robot}"')
                    .replace('plant = "paper"', f'plant = "{plant}"'))
    return path


# -- the clock -----------------------------------------------------------------------------------


@pytest.mark.parametrize(("argv", "realtime"), [
    (["run", "--external", "--yes"], True),
    (["run", "--external", "--yes", "--clock", "realtime"], True),
    (["run", "--external", "--yes", "--realtime"], True),
    (["run", "--external", "--yes", "--clock", "lockstep"], False),
    (["demo", "--external", "--yes"], True),
    (["demo", "--external", "--yes", "--clock", "lockstep"], False),
])
def test_an_external_cabinet_is_paced_on_the_wall_clock_unless_lockstep_is_asked_for(
        argv: list[str], realtime: bool, built: list[dict[str, Any]], tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    _terminal(monkeypatch, None)
    if argv[0] == "run":
        argv = [*argv, "--plan", _plan(tmp_path), "--no-log", "--registration",
                str(synthetic_registration(tmp_path))]
    with pytest.raises(Built):
        main(argv)
    (call,) = built
    assert call["realtime"] is realtime


def test_realtime_and_lockstep_together_are_refused(capsys: pytest.CaptureFixture[str],
                                                     built: list[dict[str, Any]]) -> None:
    assert main(["run", "--realtime", "--clock", "lockstep", "--no-log"]) == EXIT_CONFIG
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--realtime is --clock realtime" in err
    assert built == []


# -- the confirmation ----------------------------------------------------------------------------


@pytest.mark.parametrize("command", ["run", "demo"])
def test_without_yes_and_without_a_terminal_nothing_is_built(
        command: str, built: list[dict[str, Any]], tmp_path: Path,
        capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    _terminal(monkeypatch, None)
    extra = ["--plan", _plan(tmp_path), "--no-log", "--registration",
             str(synthetic_registration(tmp_path))] if command == "run" else []
    assert main([command, "--external", *extra]) == EXIT_CONFIG
    out = capsys.readouterr()
    assert out.err.count("\n") == 1, out.err
    assert out.err.startswith(f"hil: not confirmed: hil {command} --external moves the "
                              f"external cabinet {builtin_cabinet()} (virtual:hil-sim)")
    assert "pass --yes" in out.err and "nothing was sent" in out.err
    assert built == [] and out.out == ""


def test_the_demo_names_cabinet_nodes_and_motion_and_asks(
        built: list[dict[str, Any]], capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    asked = _terminal(monkeypatch, "n")
    argv = ["demo", "--external", "--interface", "socketcan", "--channel", "can0",
            "--seconds", "3", "--amplitude", "0.05"]
    assert main(argv) == EXIT_CONFIG
    out = capsys.readouterr()
    assert asked == ["Move it? [y/N] "] and built == []
    assert out.err == "hil: not confirmed: nothing was sent to the cabinet\n"
    said = out.out
    assert "hil demo --external will move an external cabinet:" in said
    assert f"cabinet {builtin_cabinet()} on socketcan:can0" in said
    assert "nodes 1 (J1), 2 (J2), 3 (J3), 4 (J4), 5 (J5), 6 (J6)" in said
    assert "SYNC every 1 ms on the wall clock" in said
    assert "every axis from where it stands by ±0.05 rad and back" in said
    assert "in CSP over 3 s, peak 0.052 rad/s" in said
    assert "gravity feedforward: the nominal model into 0x60B2" in said
    _terminal(monkeypatch, "yes")
    with pytest.raises(Built):
        main(argv)
    assert built[0]["what"] == "master"


def test_a_session_names_the_move_to_the_start_the_calibration_and_the_trials(
        built: list[dict[str, Any]], capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    _terminal(monkeypatch, None)
    with pytest.raises(Built):
        main(["run", "--external", "--yes", "--no-log", "--registration",
              str(synthetic_registration(tmp_path))])  # experiment1
    said = capsys.readouterr().out
    assert "hil run --external will move an external cabinet:" in said
    assert "nodes 1 (J1), 2 (J2)" in said and "on the wall clock" in said
    assert "drives in CST, the cascade closed in the controller" in said
    assert (f"1. to the path's start: a joint move at most {MOVE_RAD_S:g} rad/s per joint"
            in said)
    assert "2. the calibration at λ = 0: held at rest, 4 holds of 2.2 s" in said
    assert ("3. 7 trials back to back on path 'default'" in said
            and "trials 0-2 at λ̇ = 0.1 trials/s (a lap in 10 s), trials 3-6 at λ̇ = 0.12"
            in said)
    assert "the ILC output off in trial 5" in said
    assert said.index("will move") < said.index("confirmed by --yes")
    assert built[0]["what"] == "rig"


def test_confirm_takes_only_yes() -> None:
    cabinet = load_cabinet(builtin_cabinet())
    lines: list[str] = []
    for answer in ("", "no", "maybe", "ja"):
        with pytest.raises(NotConfirmed):
            confirm("x", cabinet, [], realtime=True, yes=False, interactive=True,
                    ask=lambda _, a=answer: a, say=lines.append)  # type: ignore[misc]

    def eof(_: str) -> str:
        raise EOFError

    with pytest.raises(NotConfirmed):
        confirm("x", cabinet, [], realtime=True, yes=False, interactive=True, ask=eof,
                say=lines.append)
    for answer in ("y", "Y", " yes "):
        confirm("x", cabinet, [], realtime=True, yes=False, interactive=True,
                ask=lambda _, a=answer: a, say=lines.append)  # type: ignore[misc]
    assert issubclass(NotConfirmed, ConfigError)


def test_the_embedded_cabinet_is_never_asked_about(capsys: pytest.CaptureFixture[str],
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    _terminal(monkeypatch, None)  # asking would fail the test
    assert main(["demo", "--seconds", "1"]) == 0
    out = capsys.readouterr().out
    assert "will move" not in out and "moved: 1000 cycles" in out


# -- the robot -----------------------------------------------------------------------------------


@pytest.mark.parametrize(("robot", "words"), [
    (None, "the cabinet does not say which robot its axes drive"),
    ("kuka-kr6", "the cabinet says robot = 'kuka-kr6'")])
def test_a_session_refuses_a_cabinet_that_does_not_drive_the_models_robot(
        robot: str | None, words: str, tmp_path: Path, built: list[dict[str, Any]],
        capsys: pytest.CaptureFixture[str]) -> None:
    path = _cabinet_without(tmp_path, robot)
    with pytest.raises(ConfigError, match="robot") as info:
        prepare_session(load_cabinet(path), SessionOptions(parse_experiment({
            "trial": [{"speed": 0.1}]}), registration=tmp_path / "none.toml"),
            say=lambda _: None)
    text = str(info.value)
    assert text.startswith(f"{path}: robot: {words}") and f"robot = '{ROBOT}'" in text
    for external in ([], ["--external", "--yes"]):
        assert main(["run", "--cabinet", str(path), "--no-log", *external]) == EXIT_CONFIG
        err = capsys.readouterr().err
        assert err == f"hil: configuration error: {text}\n"
    assert built == []


def test_the_demo_sends_the_gravity_feedforward_only_to_the_models_robot(
        tmp_path: Path) -> None:
    cabinet = load_cabinet(builtin_cabinet())
    assert cabinet.robot == ROBOT and feedforward_off(cabinet) is None
    assert "does not say its robot" in str(feedforward_off(replace(cabinet, robot=None)))
    other = feedforward_off(replace(cabinet, robot="kuka-kr6"))
    assert other == f"the cabinet's robot 'kuka-kr6' is not the model's '{ROBOT}'"
    assert demo_motion(replace(cabinet, robot=None), 2.0, 0.1)[1].startswith(
        "gravity feedforward: off: the cabinet file does not say its robot")
    lines: list[str] = []  # the ideal plant: no gravity for the demo to fall to without it
    with EmbeddedRig(load_cabinet(_cabinet_without(tmp_path, None, plant="ideal"))) as rig:
        result = run_demo(rig.master, seconds=0.5, say=lines.append)
    assert result.missing_tpdos == 0
    assert any(line.startswith("gravity feedforward: off: the cabinet file does not say its "
                               "robot") for line in lines), lines


# -- the move to the path's start ------------------------------------------------------------------


def test_the_joint_move_is_rest_to_rest_within_its_speed() -> None:
    q0, q1 = np.array([0.0, 0.3, -0.2]), np.array([0.5, 0.3, 0.1])
    move = JointMove.between(q0, q1)
    assert move.duration == pytest.approx(1.875 * 0.5 / MOVE_RAD_S)
    s = np.linspace(0.0, 1.0, 2001)
    samples = [move.at(x) for x in s]
    speed = np.array([np.abs(qd).max() for _, qd, _ in samples])
    assert speed.max() == pytest.approx(MOVE_RAD_S, rel=1e-6) == move.peak_rad_s
    np.testing.assert_array_equal(samples[0][0], q0)
    np.testing.assert_allclose(samples[-1][0], q1, atol=1e-15)
    assert speed[0] == speed[-1] == 0.0
    small = JointMove.between(q0, q0 + 1e-3)
    assert small.duration == MIN_MOVE_S and small.peak_rad_s < MOVE_RAD_S


def test_a_ctrl_c_during_the_move_is_a_stop() -> None:
    class Master:
        cabinet = load_cabinet(builtin_cabinet())
        axes = cabinet.axes

        def positions(self) -> list[float]:
            return [0.0] * 6

    class Cycle:
        master = Master()

    class Interrupted:
        count = 1

    lines: list[str] = []
    with pytest.raises(SafetyStop, match="interrupted during the move to the path's start"):
        move_to_start(Cycle(), np.full(6, 0.3), lines.append, Interrupted())  # type: ignore[arg-type]
    assert lines[0].startswith("move to the path's start: 17.19° on J1 at most")
    assert move_to_start(Cycle(), np.full(6, AT_START_RAD), lines.append,  # type: ignore[arg-type]
                         Interrupted()) is None  # there: no move, and nothing to interrupt
    assert lines[-1].startswith("move to the path's start: none, the arm is there")
