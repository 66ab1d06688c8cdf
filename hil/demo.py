"""``hil demo``: bring up a cabinet, enable every drive, move every axis, stop cleanly.

Each axis follows q(t) = q0 + A sin²(π t / T) (rest to rest, smooth; then 0.3 s at rest to
settle), in its own mode: CSP sends
the position, CSV the velocity with a proportional correction, CST a torque from a PD law on the
link inertia of the cabinet file. With the robot's six axes and a mapped torque offset, and
only when the cabinet says its robot is the nominal model's, the model's gravity goes out as
feedforward. The demo prints its bring-up steps, progress, and a summary; it raises the drive's
error (with node, state and EMCY meaning) if anything faults. :func:`demo_motion` says what it
will move, for the confirmation of an external cabinet.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from drivers.cabinet import CabinetConfig
from drivers.canopen.cia402 import Mode
from drivers.canopen.master import Master
from drivers.canopen.objects import TORQUE_OFFSET

SETTLE_S = 0.3  # s at rest after the move


@dataclass
class DemoResult:
    cycles: int
    max_error: list[float]  # rad, per axis: |q_desired - q_measured| over the motion
    missing_tpdos: int
    malformed_frames: int
    final_positions: list[float]


def desired(q0: float, amplitude: float, period: float, t: float) -> tuple[float, float, float]:
    """(q, q̇, q̈) of q0 + A sin²(π t / T) for 0 <= t < T, at rest at q0 after; rad, rad/s,
    rad/s²."""
    if t >= period:
        return q0, 0.0, 0.0
    w = math.pi / period
    return (q0 + amplitude * math.sin(w * t) ** 2, amplitude * w * math.sin(2 * w * t),
            2 * amplitude * w * w * math.cos(2 * w * t))


def run_demo(master: Master, *, seconds: float = 2.0, amplitude: float = 0.1,
             reset_faults: bool = False, say: Callable[[str], None] = print) -> DemoResult:
    """Run the demo on ``master`` (not yet configured; shut down at the end); returns its
    figures, raises on any fault."""
    cabinet = master.cabinet
    try:
        t0 = time.perf_counter()
        master.configure()
        say(f"configured: nodes {', '.join(map(str, cabinet.node_ids))} reset, identified, "
            f"commissioned ({time.perf_counter() - t0:.2f} s)")
        master.activate()
        feedforward = gravity_feedforward(master)
        if feedforward is not None:
            say("gravity feedforward: nominal model of hil/model/racer7_14.toml into 0x60B2")
        else:
            say(f"gravity feedforward: off: {feedforward_off(cabinet)}")
        cycles = master.enable_all(
            reset_faults=reset_faults,
            each_cycle=None if feedforward is None else lambda _: feedforward())
        say(f"enabled: all drives OPERATION ENABLED after {cycles} cycles")
        result = _move(master, seconds, amplitude, say, feedforward)
        master.disable_all()
        say("disabled: all drives SWITCH ON DISABLED")
        return result
    finally:
        master.shutdown()


def demo_motion(cabinet: CabinetConfig, seconds: float, amplitude: float) -> list[str]:
    """What :func:`run_demo` moves on ``cabinet``, in words (the confirmation's lines)."""
    modes = {a.mode.name for a in cabinet.axes}
    mode = (f"in {modes.pop()}" if len(modes) == 1 else
            "in its mode (" + ", ".join(f"{a.name} {a.mode.name}" for a in cabinet.axes) + ")")
    peak = math.pi * amplitude / seconds
    off = feedforward_off(cabinet)
    return [f"motion: every axis from where it stands by ±{amplitude:g} rad and back (+, or − "
            f"where + would pass its upper limit) {mode} over {seconds:g} s, peak "
            f"{peak:.3f} rad/s, then {SETTLE_S:g} s held",
            "gravity feedforward: " + ("the nominal model into 0x60B2" if off is None
                                       else f"off: {off}")]


def feedforward_off(cabinet: CabinetConfig) -> str | None:
    """Why the demo sends ``cabinet`` no gravity feedforward (None: it does): no mapped
    ``torque_offset``, not six axes, or a cabinet that does not say its robot is the nominal
    model's (a model's torques on another arm are a disturbance, not a feedforward)."""
    if not any(TORQUE_OFFSET in pdo for a in cabinet.axes for pdo in a.rpdos):
        return "the cabinet maps no torque_offset (0x60B2)"
    if len(cabinet.axes) != 6:
        return f"the nominal model has 6 axes, the cabinet {len(cabinet.axes)}"
    # only here: a demo on fewer axes does not load the description
    from hil.model.description import load_robot

    name = load_robot().name
    if cabinet.robot is None:
        return (f"the cabinet file does not say its robot (robot = {name!r} if its axes drive "
                "the model's)")
    if cabinet.robot != name:
        return f"the cabinet's robot {cabinet.robot!r} is not the model's {name!r}"
    return None


def gravity_feedforward(master: Master) -> Callable[..., None] | None:
    """A per-cycle torque offset from the nominal robot model, unless :func:`feedforward_off`
    says why not: gravity, and the nominal friction (6) of the desired velocity when one is
    given (rad/s, link side)."""
    if feedforward_off(master.cabinet) is not None:
        return None
    # only here: the nominal model (numpy, pinocchio) costs a demo on two axes 0.4 s to import,
    # many times that in the emulated vcan guest
    import numpy as np

    from hil.model.description import load_robot
    from hil.nominal import NominalModel

    model = NominalModel(load_robot())

    def apply(velocities: list[float] | None = None) -> None:
        torque = model.gravity(np.asarray(master.positions()))
        if velocities is not None:
            torque = torque + model.friction_feedforward(np.asarray(velocities))
        master.set_feedforward(torques=list(torque))

    return apply


def _move(master: Master, seconds: float, amplitude: float, say: Callable[[str], None],
          feedforward: Callable[..., None] | None = None) -> DemoResult:
    axes = master.axes
    dt = master.cabinet.bus.cycle_time
    n_cycles = max(1, round(seconds / dt))
    q0 = master.positions()
    amps = [amplitude if q + amplitude <= a.position_limits[1] else -amplitude
            for q, a in zip(q0, axes, strict=True)]
    max_error = [0.0] * len(axes)
    report_every = max(1, n_cycles // 4)
    sent: list[float] | None = None  # desired positions sent last cycle (rad)
    settle = round(SETTLE_S / dt)  # held at rest after the move, so the axes settle
    for k in range(n_cycles + 1 + settle):
        report = master.collect()
        if report.faults:
            raise report.faults[0]
        t = k * dt
        q, qd = master.positions(), master.velocities()
        if sent is not None:  # this feedback answers last cycle's setpoint
            max_error = [max(e, abs(s - qi)) for e, s, qi in zip(max_error, sent, q, strict=True)]
        targets, sent, speeds = [], [], []
        for i, axis in enumerate(axes):
            pos, vel, acc = desired(q0[i], amps[i], seconds, t)
            sent.append(pos)
            speeds.append(vel)
            if axis.mode == Mode.CSP:
                targets.append(pos)
            elif axis.mode == Mode.CSV:
                targets.append(vel + 50.0 * (pos - q[i]))
            else:  # CST: PD on the link inertia, with acceleration feedforward
                targets.append(axis.inertia * (acc + 400.0 * (pos - q[i]) + 40.0 * (vel - qd[i])))
        master.set_targets(targets)
        if feedforward is not None:
            feedforward(speeds)
        master.send()
        if k % report_every == 0 and k <= n_cycles:
            worst = max(max_error)
            say(f"  t = {t:5.2f} s  cycle {k:6d}/{n_cycles}  max |error| so far "
                f"{math.degrees(worst) * 1e3:8.3f} mdeg")
    assert master.exchange is not None and master.network is not None
    result = DemoResult(n_cycles, max_error, master.exchange.missing_total,
                        master.network.counters.malformed, master.positions())
    say(f"moved: {n_cycles} cycles, missing TPDOs {result.missing_tpdos}, malformed frames "
        f"{result.malformed_frames}, worst tracking error "
        f"{math.degrees(max(max_error)) * 1e3:.3f} mdeg (motor encoders; with a torque-driven "
        "plant it includes the drives' position-loop lag v/K_p)")
    return result
