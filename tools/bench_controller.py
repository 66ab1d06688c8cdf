"""Controller compute per cycle of `hil run`, without the bus: what the control thread spends.

Per cycle, as in a session's trial (hil/trials.py): resampler ingest of one tracker sample and
estimate at the tick (in the tracker's frame), the registration (hil/tracker_frame.py: the
estimate into the base frame, the reflector's offset taken off with the encoders' orientation),
the joint error of (11)-(13) and (17) (hil/joint_error.py), one ILC step (Algorithm 1), and the
cascade (4)-(9) with the nominal model's rnea. Inputs follow the default path's joint reference
q_r(λ) at λ̇ = 0.12 (every cycle crosses 1.2 path intervals); the tracker stands where the
embedded cell's does (3 m away, turned), its reflector 5 mm off the TCP. Prints median and p99
per part and in total (µs); goal p99 <= 300. The registration's quick check runs once, at rest
before the first trial, not on the cycle.

    .venv/bin/python tools/bench_controller.py [--cycles N]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from drivers.tracker.resampler import Measurement, Resampler, ResamplerConfig
from hil.control import ComputedTorque
from hil.ilc import IlcConfig, PathIlc
from hil.joint_error import joint_error
from hil.model.description import load_robot
from hil.nominal import NominalModel
from hil.path import load_path
from hil.reference import load_reference
from hil.registration import compact_poses, register
from hil.tracker_frame import TrackerFrame

#: The bench's tracker: tracker ← base (30° about z, 3 m off), the reflector 5 mm off the TCP.
_YAW = np.radians(30.0)
ROTATION = np.array([[np.cos(_YAW), np.sin(_YAW), 0.0], [-np.sin(_YAW), np.cos(_YAW), 0.0],
                     [0.0, 0.0, 1.0]])
TRANSLATION, OFFSET = np.array([-2.5, 0.2, -0.5]), np.array([0.002, -0.003, 0.004])


def frame(model: NominalModel) -> TrackerFrame:
    """The registration of the bench's tracker (noiseless, on the compact set)."""
    poses = compact_poses()
    measured = []
    for q in poses:
        p, rot = model.fk(q)
        measured.append(ROTATION @ (p + rot @ OFFSET) + TRANSLATION)
    return TrackerFrame(register(model, poses, measured), model)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=20_000)
    args = ap.parse_args()
    model = NominalModel(load_robot())
    path = load_path()
    reference = load_reference(path, model, 0.12)
    ilc = PathIlc(IlcConfig(t_d=0.05))
    ctrl = ComputedTorque(model, 1e-3)
    res = Resampler(ResamplerConfig(clock="synchronized", nominal_latency_s=0.0027))
    tracker = frame(model)
    rng = np.random.default_rng(1)
    parts = {"resampler": [], "registration": [], "mapping (12)": [], "ilc step": [],
             "cascade": []}
    totals = []
    lam_d = 0.12
    sigma = np.full(3, 1e-5)
    for k in range(args.cycles):
        lam = (k * 1e-3 * lam_d) % 1.0
        q_r, qd_r, qdd_r = reference.reference(lam, lam_d, 0.0)
        q = q_r + rng.normal(0, 1e-4, 6)
        qd = qd_r + rng.normal(0, 1e-3, 6)
        x = np.asarray(path.position(lam))
        seen = ROTATION @ (x + model.fk(q)[1] @ OFFSET) + TRANSLATION  # the reflector
        now = k * 1_000_000
        sample = Measurement(now - 3_000_000, seen + rng.normal(0, 1e-5, 3), sigma, True, now)
        t0 = time.perf_counter_ns()  # the sample as the cycle reads it: decoded, not timed here
        res.ingest(sample)
        est = res.estimate(now)
        t1 = time.perf_counter_ns()
        x_tcp = tracker.tcp(est.position, q) if est.valid else None
        t2 = time.perf_counter_ns()
        e_q = joint_error(model, q_r, q, x, x_tcp)
        t3 = time.perf_counter_ns()
        u = ilc.step(lam, lam_d, e_q, qd_r - qd, est.valid, 1e-3)
        t4 = time.perf_counter_ns()
        ctrl.torque(q, qd, q_r, qd_r, qdd_r, u)
        t5 = time.perf_counter_ns()
        stamps = (t0, t1, t2, t3, t4, t5)
        for key, a, b in zip(parts, stamps[:-1], stamps[1:], strict=True):
            parts[key].append((b - a) / 1e3)
        totals.append((t5 - t0) / 1e3)
    skip = 1000  # warm-up
    print(f"controller compute per cycle, {args.cycles - skip} cycles (µs):")
    for key, vals in [*parts.items(), ("total", totals)]:
        v = np.asarray(vals[skip:])
        print(f"  {key:14s} median {np.median(v):7.1f}   p99 {np.percentile(v, 99):7.1f}")


if __name__ == "__main__":
    main()
