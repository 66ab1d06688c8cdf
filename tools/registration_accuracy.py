"""Registration accuracy on the embedded rig: ``hil tracker register`` against the truth.

Run: ``.venv/bin/python tools/registration_accuracy.py`` (``--plants rigid,paper-nokin,paper``,
``--seeds 20261214,1,2``, ``--poses compact`` or ``default``). About a minute per registration
with the compact set, five with the default set (2-core VM).

For each plant variant and plant seed the virtual tracker stands where ``CELL`` puts it (3 m
away, turned 30°, tilted; the reflector 2, −3, 4 mm off the TCP; default noise), the embedded
rig registers it (tracker seed 1), and the result is compared with the truth of the placement:
rotation ‖δφ‖ (µrad), translation t (µm), offset o (µm), and the compliance scale c. Variants:
``rigid`` (the nominal model), ``paper-nokin`` (the paper plant without its ``[kinematics]``
deviations), ``paper`` (all of it). With the joint zero offsets on, a rotation about the j1
axis cannot be told from the j1 zero (the base is where j1's encoder says): ``rot j1`` is the
rotation error with the true j1 zero offset taken out.
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.cabinet_file import load_cabinet
from hil.cli import builtin_cabinet
from hil.embedded import EmbeddedRig, with_plant
from hil.registration_file import read_registration
from hil.tracker_register import RegisterOptions, prepare_registration, run_registration
from sim_target.cabinet import make_robot
from sim_target.profile import PROFILE_DIR
from sim_target.tracker_placement import CELL

VARIANTS = ("rigid", "paper-nokin", "paper")


def profile_text(variant: str, seed: int) -> str:
    """The plant profile of ``variant`` with plant seed ``seed`` (no [tracker]: CELL)."""
    plant = "rigid" if variant == "rigid" else "paper"
    text = (PROFILE_DIR / f"{plant}.toml").read_text()
    if variant == "paper-nokin":
        text = text.replace("origin_sigma_mm = 0.2", "origin_sigma_mm = 0.0").replace(
            "offset_sigma_deg = 0.02", "offset_sigma_deg = 0.0")
    lines = [line for line in text.splitlines() if not line.startswith("seed = ")]
    return f"seed = {seed}\n" + "\n".join(lines) + "\n"


def measure(variant: str, seed: int, poses: str, folder: Path) -> dict[str, float]:
    profile = folder / f"{variant}-{seed}.toml"
    profile.write_text(profile_text(variant, seed))
    out = folder / f"{variant}-{seed}-registration.toml"
    cabinet = load_cabinet(builtin_cabinet())
    prepared = prepare_registration(cabinet, RegisterOptions(poses=poses, out=out),
                                    say=lambda _: None)
    result = run_registration(prepared, EmbeddedRig.for_registration(
        prepared, profile=str(profile), seed=1))
    reg = read_registration(out).registration
    r, t = CELL.tracker_from_base()
    plant = make_robot(with_plant(replace(cabinet), str(profile)))
    z1 = float(getattr(plant, "zero_offset", np.zeros(6))[0])
    j1 = Rotation.from_rotvec([0.0, 0.0, z1]).as_matrix()  # the base j1's encoder defines
    return {
        "rot": np.linalg.norm(Rotation.from_matrix(r.T @ reg.rotation).as_rotvec()) * 1e6,
        "rot_j1": np.linalg.norm(Rotation.from_matrix((r @ j1).T @ reg.rotation).as_rotvec())
        * 1e6,
        "t": np.linalg.norm(reg.translation - t) * 1e6,
        "o": np.linalg.norm(reg.offset - np.array(CELL.reflector_offset_m)) * 1e6,
        "c": reg.compliance, "rms": reg.rms * 1e6, "max": reg.max * 1e6,
        "sigma_rot": float(np.linalg.norm(reg.sigma_rotation)) * 1e6,
        "sigma_t": float(np.linalg.norm(reg.sigma_translation)) * 1e6,
        "sim_s": result.sim_s, "wall_s": result.wall_s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", default=",".join(VARIANTS),
                    help=f"comma-separated variants of {VARIANTS}")
    ap.add_argument("--seeds", default="20261214,1,2", help="plant seeds, comma-separated")
    ap.add_argument("--poses", default="compact", choices=("compact", "default"))
    args = ap.parse_args()
    variants = [v for v in args.plants.split(",") if v]
    for v in variants:
        if v not in VARIANTS:
            ap.error(f"--plants: {v!r}; allowed: {', '.join(VARIANTS)}")
    print(f"pose set {args.poses}; errors against the truth of CELL "
          f"(µrad, µm); residuals µm; sim/wall s")
    print(f"{'plant':<12} {'seed':>9} {'rot':>8} {'rot j1':>8} {'t':>8} {'o':>8} {'c':>7} "
          f"{'σ rot':>7} {'σ t':>7} {'RMS':>7} {'max':>7} {'sim/wall':>10}")
    with tempfile.TemporaryDirectory() as tmp:
        for variant in variants:
            for seed in (int(s) for s in args.seeds.split(",")):
                e = measure(variant, seed, args.poses, Path(tmp))
                print(f"{variant:<12} {seed:>9} {e['rot']:8.1f} {e['rot_j1']:8.1f} "
                      f"{e['t']:8.1f} {e['o']:8.1f} {e['c']:7.3f} {e['sigma_rot']:7.1f} "
                      f"{e['sigma_t']:7.1f} {e['rms']:7.1f} {e['max']:7.1f} "
                      f"{e['sim_s']:4.0f}/{e['wall_s']:<4.0f}", flush=True)


if __name__ == "__main__":
    main()
