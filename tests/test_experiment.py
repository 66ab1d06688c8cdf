"""Trial plans: the shipped ones are the paper's experiments; bad files are refused by key."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.errors import ConfigError
from hil.experiment import load_experiment, parse_experiment, shipped


def test_shipped_plans_are_the_papers_experiments() -> None:
    assert {"experiment1", "experiment2"} <= set(shipped())
    e1 = load_experiment("experiment1")
    assert e1.speeds == (0.1, 0.1, 0.1, 0.12, 0.12, 0.12, 0.12)
    assert [(t.learning, t.output) for t in e1.trials][5] == (False, False)
    assert all(t.learning and t.output for i, t in enumerate(e1.trials) if i != 5)
    assert e1.calibration.enabled and e1.calibration.lam == 0.0
    e2 = load_experiment("experiment2")
    assert e2.ilc_table == "required"
    assert e2.speeds == (0.1, 0.1, 0.1, 0.1, 0.12, 0.1)
    assert not any(t.learning for t in e2.trials)
    assert [t.output for t in e2.trials] == [False, True, True, True, True, True]


def _plan(**extra: object) -> dict[str, object]:
    raw: dict[str, object] = {"name": "p", "trial": [{"speed": 0.1}]}
    raw.update(extra)
    return raw


@pytest.mark.parametrize(("raw", "needle"), [
    (_plan(trial=[]), "at least one [[trial]]"),
    (_plan(trial=[{"speed": 0.0}]), "trial 0: speed"),
    (_plan(trial=[{"speed": 0.1}, {"speed": "fast"}]), "trial 1: speed"),
    (_plan(trial=[{"speed": 0.1, "learnin": True}]), "unknown key 'learnin'"),
    (_plan(trial=[{"speed": 0.1, "output": 1}]), "output must be true or false"),
    (_plan(ilc={"t_dd": 0.1}), "[ilc]: unknown key 't_dd'"),
    (_plan(ilc_table="maybe"), "ilc_table = 'maybe'"),
    (_plan(calibration={"iterations": 0}), "iterations must be an integer in [1, 10]"),
    (_plan(calibration={"lam": 2.0}), "lam must be a number in [0, 1]"),
    (_plan(speed=0.1), "unknown key 'speed'"),
])
def test_bad_plans_are_refused_naming_the_key(raw: dict[str, object], needle: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_experiment(raw, source=Path("bad.toml"))
    assert needle in str(exc.value) and "bad.toml" in str(exc.value)


def test_a_plan_file_and_a_missing_one(tmp_path: Path) -> None:
    f = tmp_path / "mine.toml"
    f.write_text('path = "mypath.toml"\n[[trial]]\nspeed = 0.05\nlearning = false\n')
    e = load_experiment(f)
    assert e.name == "mine" and e.trials[0].speed == 0.05 and not e.trials[0].learning
    assert e.path == str(tmp_path / "mypath.toml")  # relative to the plan file
    with pytest.raises(ConfigError, match=r"plan not found.*experiment1"):
        load_experiment(tmp_path / "nope.toml")
