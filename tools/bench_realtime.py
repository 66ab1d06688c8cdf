"""Benchmark: an external session at 1 kHz on the wall clock, controller and cabinet in two
processes, as on a rig.

Run: ``.venv/bin/python tools/bench_realtime.py`` (``--seconds S`` of trials, default 60;
``--speed`` λ̇ of the trials, default 0.12; ``--keep DIR`` keeps the outputs). Linux with
``unshare --net`` (a private network namespace: nothing leaves loopback); about S + 90 s.

In a network namespace of its own (only loopback, multicast routed over it), the script starts
``hil sim-target --clock wall --tracker`` on hil/cabinets/sim.toml moved to udp_multicast
(six drives, the paper plant, the virtual tracker, 1 ms SYNC from the master), registers the
tracker with ``hil tracker register --external`` (six poses near home), and runs ``hil run
--external --realtime`` for trials adding up to ``--seconds``. It prints what the session's
paced clock measured (``drivers.canopen.pacing.CycleTiming``, the ``cycle timing`` line of
``hil run``): the controller's own work per cycle (from its wake-up to its next wait, less the
time it waited for the TPDOs), that wait (the cabinet's answer to SYNC over the link), the
wake-up lateness, the cycles late (overruns), the TPDOs late and missing, and the controller
process's CPU share.
It is a benchmark, not a test: the machine is shared, so compare runs of one sitting.

Goals (issue 17): controller work median ≤ 150 µs and p99 ≤ 300 µs; ≤ 0.1 % of cycles late and
0 missing TPDOs on an otherwise idle 2-core machine.
"""

from __future__ import annotations

import argparse
import math
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HIL = Path(sys.executable).parent / "hil"
TRACKER = "127.0.0.1:5555"  # loopback of the private namespace
GROUP = "239.74.163.9"  # the cabinet's multicast group, inside the namespace only
NETNS = ("ip link set lo up; ip link set lo multicast on; ip route add 224.0.0.0/4 dev lo")
ONLY_LOOPBACK = ('[ "$(ip -o link show | wc -l)" = 1 ] || { echo "not a private network '
                 'namespace" >&2; exit 97; }')
POSES = """\
unit = "deg"
poses = [[-21, 23, -63, -26, 25, 27], [-14, 29, -57, -21, 26, 35], [-1, 34, -69, -28, 38, 35],
         [10, 24, -80, -18, 49, 31], [7, -1, -56, 6, 28, 55], [16, 9, -66, 14, 20, 65]]
"""
TIMING = re.compile(
    r"cycle timing: work median (?P<work_median>\d+) µs, p99 (?P<work_p99>\d+) µs, max "
    r"(?P<work_max>\d+) µs; waiting for the TPDOs median (?P<wait_median>\d+) µs, p99 "
    r"(?P<wait_p99>\d+) µs; wake-up late median (?P<late_median>\d+) µs, p99 (?P<late_p99>\d+) "
    r"µs, max (?P<late_max>\d+) µs; (?P<overruns>\d+) overruns \((?P<share>[0-9.]+) % of "
    r"(?P<cycles>\d+) cycles\); TPDOs late (?P<late_tpdos>\d+), missing (?P<missing>\d+); CPU "
    r"(?P<cpu>[0-9.]+) s of (?P<wall>[0-9.]+) s wall \((?P<cpu_share>\d+) %\)")


def cabinet_file(folder: Path) -> Path:
    """hil/cabinets/sim.toml on udp_multicast (the group inside the namespace)."""
    text = (ROOT / "hil" / "cabinets" / "sim.toml").read_text()
    for old, new in (('interface = "virtual"', 'interface = "udp_multicast"'),
                     ('channel = "hil-sim"', f'channel = "{GROUP}"')):
        if text.count(old) != 1:
            sys.exit(f"bench_realtime: hil/cabinets/sim.toml has no single line {old!r}")
        text = text.replace(old, new)
    path = folder / "realtime.toml"
    path.write_text(text)
    return path


def plan_file(folder: Path, seconds: float, speed: float) -> Path:
    """Trials of λ̇ = ``speed`` adding up to about ``seconds`` (one at least)."""
    trials = max(1, math.ceil(seconds * speed))
    path = folder / "plan.toml"
    path.write_text('name = "bench-realtime"\n[ilc]\nt_d = 0.05\n[calibration]\nsettle_s = 1.0\n'
                    + f"[[trial]]\nspeed = {speed}\n" * trials)
    return path


def script(folder: Path, seconds: float, speed: float) -> str:
    """The namespace shell: sim-target in the background, the registration, the session."""
    q = shlex.quote
    cab, hil = q(str(cabinet_file(folder))), q(str(HIL))
    plan, poses = plan_file(folder, seconds, speed), folder / "poses.toml"
    poses.write_text(POSES)
    reg = q(str(folder / "registration.toml"))
    out = {name: q(str(folder / f"{name}.out")) for name in ("sim", "register", "run")}
    return f"""set -e
{ONLY_LOOPBACK}
{NETNS}
set +e
{hil} sim-target --cabinet {cab} --clock wall --tracker {TRACKER} > {out['sim']} 2>&1 &
SIM=$!
trap 'kill -KILL $SIM 2>/dev/null' EXIT
for i in $(seq 300); do
    grep -q 'SIGINT/SIGTERM to stop' {out['sim']} 2>/dev/null && break
    kill -0 $SIM 2>/dev/null || exit 3
    sleep 0.1
done
{hil} tracker register --external --yes --cabinet {cab} --poses {q(str(poses))} \\
    --tracker-listen {TRACKER} --out {reg} > {out['register']} 2>&1 || exit 4
{hil} run --external --realtime --yes --cabinet {cab} --plan {q(str(plan))} \\
    --tracker-listen {TRACKER} --registration {reg} --no-log > {out['run']} 2>&1
status=$?
kill -TERM $SIM; wait $SIM
exit $status
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="trials' length (s)")
    ap.add_argument("--speed", type=float, default=0.12, help="λ̇ of the trials (1/s)")
    ap.add_argument("--keep", type=Path, help="keep the outputs in this folder")
    args = ap.parse_args()
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        sys.exit("bench_realtime: needs unshare and ip (Linux, a private network namespace)")
    folder = args.keep or Path(tempfile.mkdtemp(prefix="bench-realtime-"))
    folder.mkdir(parents=True, exist_ok=True)
    body = script(folder, args.seconds, args.speed)
    print(f"bench_realtime: sim-target and hil run --external --realtime in a private network "
          f"namespace, 1 ms SYNC, trials of λ̇ = {args.speed} for ~{args.seconds:g} s "
          f"(outputs in {folder})", flush=True)
    shell = subprocess.run(["unshare", "--net", "bash", "-c", body], cwd=ROOT,
                           capture_output=True, text=True, timeout=args.seconds * 4 + 600)
    run = (folder / "run.out").read_text() if (folder / "run.out").exists() else ""
    m = TIMING.search(run)
    if shell.returncode != 0 or m is None:
        for name in ("register", "run", "sim"):
            path = folder / f"{name}.out"
            if path.exists():
                print(f"--- {name}.out (last lines)\n" + "\n".join(
                    path.read_text().splitlines()[-15:]))
        sys.exit(f"bench_realtime: the session failed (shell exit {shell.returncode}) "
                 f"{shell.stderr.strip()}")
    f = m.groupdict()
    print(f"{'':28s}{'median':>8s}{'p99':>8s}{'max':>9s}")
    print(f"{'controller work (µs)':28s}{f['work_median']:>8s}{f['work_p99']:>8s}"
          f"{f['work_max']:>9s}")
    print(f"{'waiting for the TPDOs (µs)':28s}{f['wait_median']:>8s}{f['wait_p99']:>8s}"
          f"{'':>9s}")
    print(f"{'wake-up lateness (µs)':28s}{f['late_median']:>8s}{f['late_p99']:>8s}"
          f"{f['late_max']:>9s}")
    print(f"cycles late: {f['overruns']} of {f['cycles']} ({f['share']} %); TPDOs late "
          f"{f['late_tpdos']}, missing {f['missing']}; controller CPU {f['cpu']} s of "
          f"{f['wall']} s wall ({f['cpu_share']} %)")
    print("goals: work median <= 150 µs, p99 <= 300 µs; <= 0.1 % of cycles late, 0 missing "
          "TPDOs (an otherwise idle 2-core machine)")


if __name__ == "__main__":
    main()
