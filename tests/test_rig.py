"""One control loop, two rigs: a session on the external rig against a cabinet that is not in
its thread (a threaded virtual cabinet on its own channel, its tracker streaming over UDP), and
what the embedded rig refuses before anything starts."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
from mcap.reader import make_reader

from drivers.cabinet_file import load_cabinet
from drivers.errors import ConfigError
from hil.cli import builtin_cabinet
from hil.embedded import EmbeddedRig, plan_faults
from hil.experiment import parse_experiment
from hil.ilc_table import load_table
from hil.log.report import format_report, read_report
from hil.metrics import Source
from hil.rig import ExternalRig
from hil.session import run_session
from hil.session_setup import SessionOptions, prepare_session
from sim_target.cabinet import VirtualCabinet, tracker_placement
from sim_target.fault_spec import parse_fault_arg
from sim_target.tracker import TrackerConfig, UdpSender, VirtualTracker
from tests.conftest import registration_of, unique_channel

#: one trial, no calibration
PLAN = {"name": "one", "ilc": {"t_d": 0.05}, "calibration": {"enabled": False},
        "trial": [{"speed": 0.12}]}
#: the same, twice as fast (the external rig's cabinet serves on a thread of its own: slower)
FAST = {**PLAN, "trial": [{"speed": 0.25}]}


class _LateSender:
    """The virtual tracker's datagrams to wherever the rig's receiver was bound (known once
    the session has entered the rig; the cabinet sends nothing before the first SYNC)."""

    def __init__(self, rig: ExternalRig) -> None:
        self.rig = rig
        self.sender: UdpSender | None = None

    def __call__(self, payloads: list[bytes]) -> None:
        if self.sender is None:
            self.sender = UdpSender(self.rig.tracker.address)  # type: ignore[attr-defined]
        self.sender.send_all(payloads)


def test_a_session_runs_on_an_external_rig(tmp_path: Path) -> None:
    """The external rig's master and receiver, as for a real cabinet: the cabinet serves on a
    thread of its own, the tracker runs on its own clock (offset, drift) and is estimated from
    arrivals. No ground truth: no figures, no /sim/ topics; the table still learns."""
    cabinet = load_cabinet(builtin_cabinet())
    cabinet = replace(cabinet, bus=replace(cabinet.bus, channel=unique_channel()))
    table, log = tmp_path / "t.npz", tmp_path / "s.mcap"
    options = SessionOptions(parse_experiment(FAST), table_out=table, log=log,
                             registration=registration_of(cabinet))
    lines: list[str] = []
    session = prepare_session(cabinet, options, say=lines.append)
    rig = ExternalRig(session.cabinet, ("127.0.0.1", 0), realtime=False)
    send = _LateSender(rig)
    tracker = TrackerConfig(seed=3, placement=tracker_placement(cabinet))  # the cell's
    sim = VirtualCabinet(session.cabinet, clock="sync", start_positions=list(session.start),
                         tracker=VirtualTracker(tracker), tracker_send=send)
    with sim:
        result = run_session(session, rig)
    if send.sender is not None:
        send.sender.close()
    assert result.stopped is None and not result.interrupted, (result.events, lines)
    (trial,) = result.trials
    # no ground truth: the figures come from the tracker (position) and the encoders
    assert trial.complete and trial.source == Source.TRACKER and trial.position.size > 2000
    assert 0.1 < trial.max_mm < 20.0 and trial.max_mdeg > 0
    assert result.notes == [] and sim.error is None
    assert result.tracker["rx_samples"] > 4000 and result.tracker["kf_accepted"] > 4000, \
        result.tracker
    assert abs(load_table(table, {"n_joints": 6}).u).max() > 1e-5  # learned from the tracker
    with open(log, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        counts = {summary.channels[c].topic: n
                  for c, n in summary.statistics.channel_message_counts.items()}
        meta = next(m for m in reader.iter_metadata() if m.name == "session").metadata
    assert counts["/hil/cycle"] > 4000
    assert not any(n for t, n in counts.items() if t.startswith("/sim/")), counts
    assert meta["plant"] == "real" and meta["embedded"] == "False"
    report = read_report(log)
    assert [t.source for t in report.trials] == [Source.TRACKER]
    assert "figures from the tracker (position) and the motor encoders" in format_report(report)
    rig.close()  # again: nothing happens


def test_the_embedded_rig_refuses_what_cannot_work_before_anything_starts() -> None:
    cabinet = load_cabinet(builtin_cabinet())
    session = prepare_session(cabinet, SessionOptions(parse_experiment(PLAN),
                                                      registration=registration_of(cabinet)),
                              say=print)
    with pytest.raises(ConfigError, match="node 9 is not in the cabinet"):
        EmbeddedRig.for_session(session, faults=(parse_fault_arg("node_death@1s,node=9"),))
    with pytest.raises(ConfigError, match="needs a MuJoCo plant profile"):
        EmbeddedRig.for_session(session, profile="ideal")
    plan = parse_experiment({**PLAN, "fault": [{"kind": "beam_break", "trial": 0}]},
                            source=Path("p.toml"))
    with pytest.raises(ConfigError, match=r"p\.toml: fault 0: .*lam"):
        plan_faults(plan)
    rig = EmbeddedRig.for_session(session)  # built, never entered: closing frees its bus
    rig.close()
    assert rig.sim.bus._is_shutdown  # type: ignore[attr-defined]
