"""Master and virtual cabinet in two processes, over udp_multicast, inside a private netns.

Every scenario runs in one shell of its own network namespace (``unshare --net``): only a
loopback interface exists there, with multicast routed over it, so no datagram can reach a real
network. In that shell ``hil sim-target`` (clock wall, as a real cabinet) runs in the background
and the masters run in the foreground, each writing its output and exit status to files in
pytest's tmp_path; the test reads those files once the shell has exited.

Clean-up: the shell is the leader of its own process group (and session); whatever is still in
that group when a test ends, passes or fails, is killed with SIGKILL.

The masters run paced on the wall clock (4 ms SYNC, hil/cabinets/udp.toml) on a machine that is
not real-time. A TPDO that misses its cycle is counted, not a fault; a fault (SYNC watchdog of the
drives, 50 cycles = 200 ms; heartbeat timeouts) makes the master exit non-zero, and that fails
the test. The bound on counted misses is MAX_MISSING_SHARE of the TPDOs of a run, see below.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CABINET = ROOT / "hil" / "cabinets" / "udp.toml"
BIN = Path(sys.executable).parent
HIL = BIN / "hil"
NODES = (1, 2, 3, 4, 5, 6)
CYCLE_TIME = 0.004  # s, [bus] cycle_time of udp.toml
NETNS_SETUP = ("ip link set lo up; ip link set lo multicast on; "
               "ip route add 224.0.0.0/4 dev lo")
# Before any datagram: the shell must be in a fresh namespace whose only link is loopback.
ONLY_LOOPBACK = ('[ "$(ip -o link show | wc -l)" = 1 ] && ip -o link show | grep -q " lo: " '
                 '|| { echo "not a private network namespace:"; ip -o link show; exit 97; } >&2')
SHELL_TIMEOUT = 45.0  # s, one namespace shell, all its processes included
COMMAND_TIMEOUT = 20  # s, one master command inside the shell

# A missing TPDO costs its cycle the whole TPDO timeout (50 ms = 12 cycles at 4 ms) and leaves
# that axis' values stale for the cycle. 1 % of the TPDOs of a run (15 of ~1550 in a 1 s demo) is
# far above what an idle machine shows (0) and still a run whose every axis got > 99 % of its
# cycles; more than that means the link or the pacing is broken, not just noisy.
MAX_MISSING_SHARE = 0.01
TPDOS_PER_CYCLE = len(NODES)  # one FD TPDO per axis

# CiA 402 identity of the built-in EDS (drivers/canopen/eds/hil_virtual_drive.eds).
DEVICE_TYPE = "0x00020192"
VENDOR_ID, PRODUCT_CODE, REVISION = "0x48494C00", "0x00000402", "0x00010000"
DEVICE_NAME = "hil-bridge virtual CiA 402 drive"


@cache
def netns_unavailable() -> str | None:
    """Why this host cannot run the tests, or None."""
    if not sys.platform.startswith("linux"):
        return "network namespaces need Linux"
    for tool in ("unshare", "ip", "bash", "timeout"):
        if shutil.which(tool) is None:
            return f"{tool} not found"
    if not HIL.exists():
        return f"{HIL} not found (install hil-bridge into this environment)"
    try:
        probe = subprocess.run(["unshare", "--net", "true"], capture_output=True, text=True,
                               timeout=10)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"unshare --net true: {exc}"
    if probe.returncode != 0:
        return f"unshare --net true failed ({probe.returncode}): {probe.stderr.strip()}"
    return None


pytestmark = [
    pytest.mark.netns,
    pytest.mark.skipif(netns_unavailable() is not None,
                       reason=f"no private network namespace: {netns_unavailable()}"),
]


# -- the namespace shell ------------------------------------------------------------------------

@dataclass
class Shell:
    """Outcome of one namespace shell; its processes' outputs are files in ``dir``."""

    returncode: int
    stdout: str
    stderr: str
    seconds: float
    leftovers: bool  # a process of the shell's group outlived the shell
    dir: Path

    def text(self, name: str) -> str:
        path = self.dir / name
        return path.read_text(errors="replace") if path.exists() else ""

    def rc(self, name: str) -> int | None:
        text = self.text(f"{name}.rc").strip()
        return int(text) if text else None

    def describe(self) -> str:
        """Every output of the scenario, for assertion messages."""
        parts = [f"shell exit {self.returncode} after {self.seconds:.1f} s",
                 f"shell stderr: {self.stderr.strip()}"]
        for path in sorted(self.dir.iterdir()):
            parts.append(f"--- {path.name}\n{path.read_text(errors='replace').rstrip()}")
        return "\n".join(parts)


def _group_alive(pgid: int) -> bool:
    """A process of group ``pgid`` is still running. A zombie does not count: it has exited,
    and only waits for a parent to reap it. Orphans are reaped by PID 1, which on some hosts
    (containers) does so late: e.g. the multiprocessing resource trackers of `hil run` and of
    its logger, which end right after their parents by design."""
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # the group exists, it is just not ours to signal
        pass
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # gone meanwhile
        state, group = fields[0], int(fields[2])  # after "pid (comm)": state, ppid, pgrp
        if group == pgid and state not in ("Z", "X"):
            return True
    return False


def _kill_group(pgid: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, signal.SIGKILL)


def run_netns(body: str, workdir: Path, timeout: float = SHELL_TIMEOUT) -> Shell:
    """Run ``body`` in bash in a new network namespace with multicast over loopback."""
    script = f"set -e\n{ONLY_LOOPBACK}\n{NETNS_SETUP}\nset +e\ncd {shlex.quote(str(ROOT))}\n{body}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    start = time.monotonic()
    proc = subprocess.Popen(["unshare", "--net", "bash", "-c", script], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True, env=env)
    try:
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            _kill_group(proc.pid)
            out, err = proc.communicate()
            shell = Shell(proc.returncode, out, err, time.monotonic() - start, True, workdir)
            pytest.fail(f"namespace shell still running after {timeout} s; killed\n"
                        f"{shell.describe()}")
        time.sleep(0.05)  # then look: a process the shell left behind is still in its group
        leftovers = _group_alive(proc.pid)
        return Shell(proc.returncode, out, err, time.monotonic() - start, leftovers, workdir)
    finally:
        _kill_group(proc.pid)  # whatever is left, pass or fail


def q(path: Path | str) -> str:
    return shlex.quote(str(path))


def start_sim_target(d: Path, cabinet: Path = CABINET, extra: str = "") -> str:
    """Shell lines: sim-target in the background ($SIM), wait for its first line (-> ready)."""
    return textwrap.dedent(f"""\
        {q(HIL)} sim-target --cabinet {q(cabinet)} --clock wall{extra} \\
            > {q(d / "sim.out")} 2> {q(d / "sim.err")} &
        SIM=$!
        echo $SIM > {q(d / "sim.pid")}
        trap 'kill -KILL $SIM 2>/dev/null' EXIT
        ready=0
        for i in $(seq 200); do
            if grep -q 'SIGINT/SIGTERM to stop' {q(d / "sim.out")} 2>/dev/null; then
                ready=1; break
            fi
            kill -0 $SIM 2>/dev/null || break
            sleep 0.1
        done
        echo $ready > {q(d / "ready")}
        """)


def stop_sim_target(d: Path, sig: str = "TERM") -> str:
    """Shell lines: signal $SIM, give it 10 s to exit, record its exit status (sim.rc)."""
    return textwrap.dedent(f"""\
        kill -{sig} $SIM
        for i in $(seq 100); do
            kill -0 $SIM 2>/dev/null || break
            sleep 0.1
        done
        if kill -0 $SIM 2>/dev/null; then
            echo "sim-target still running 10 s after SIG{sig}" > {q(d / "sim.hung")}
            kill -KILL $SIM
        fi
        wait $SIM
        echo $? > {q(d / "sim.rc")}
        """)


def command(d: Path, name: str, args: str, timeout: float = COMMAND_TIMEOUT) -> str:
    """Shell line: one master command, output to NAME.out, exit status to NAME.rc."""
    return (f"timeout --foreground -k 5 {timeout:g} {args} > {q(d / f'{name}.out')} 2>&1; "
            f"echo $? > {q(d / f'{name}.rc')}\n")


def hil(args: str) -> str:
    return f"{q(HIL)} {args}"


def script_session(factory: pytest.TempPathFactory, name: str, script_text: str,
                   extra_args: str) -> Shell:
    """sim-target; a Python master script (its JSON result on the last line); SIGTERM."""
    d = factory.mktemp(name)
    script = d / f"master_{name}.py"
    script.write_text(script_text)
    body = start_sim_target(d) + 'if [ "$ready" = 1 ]; then\n'
    body += command(d, "master", f"{q(sys.executable)} {q(script)} {q(CABINET)}{extra_args}")
    body += "fi\n" + stop_sim_target(d, "TERM")
    return run_netns(body, d)


def process_gone(pid: int) -> bool:
    """True if ``pid`` is no longer a sim-target (exited; not reused by something else)."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except (FileNotFoundError, ProcessLookupError):
        return True
    return b"sim-target" not in cmdline


# -- parsing ------------------------------------------------------------------------------------

FIRST_LINE = re.compile(
    r"hil sim-target: 6 virtual CiA 402 drives \(nodes 1, 2, 3, 4, 5, 6\) on "
    r"udp_multicast:239\.74\.163\.2, .*clock wall; SIGINT/SIGTERM to stop")
STOPPED = re.compile(r"hil sim-target: stopped cleanly after (\d+) SYNC cycles")
ENABLED = re.compile(r"enabled: all drives OPERATION ENABLED after (\d+) cycles")
MOVED = re.compile(r"moved: (\d+) cycles, missing TPDOs (\d+), malformed frames (\d+), "
                   r"worst tracking error ([0-9.]+) mdeg")
SCAN_ROW = re.compile(r"^\s*(\d+)\s+(\S+)\s+(0x[0-9A-F]{8})\s+(CiA \d+|no profile|\?)\s+"
                      r"(\S+)\s+(\S+)\s+(\S+)\s+(\S+)\s*(.*)$")


def scan_rows(text: str) -> dict[int, tuple[str, ...]]:
    rows = {}
    for line in text.splitlines():
        m = SCAN_ROW.match(line)
        if m:
            rows[int(m.group(1))] = tuple(g.strip() for g in m.groups()[1:])
    return rows


def check_scan(shell: Shell, name: str, state: str) -> None:
    out = shell.text(f"{name}.out")
    assert shell.rc(name) == 0, shell.describe()
    assert "scan of udp_multicast:239.74.163.2, nodes 1-8:" in out
    rows = scan_rows(out)
    assert sorted(rows) == list(NODES), out  # 7 and 8 were asked and did not answer
    for node, row in rows.items():
        assert row == (state, DEVICE_TYPE, "CiA 402", VENDOR_ID, PRODUCT_CODE, REVISION,
                       f"0x{0x5E000000 + node:08X}", DEVICE_NAME), out
    assert "!" not in out and "missing from the cabinet file" not in out, out


def check_sim_stopped(shell: Shell, min_syncs: int, first_line: re.Pattern[str] = FIRST_LINE
                      ) -> int:
    """sim-target printed its first line, exited 0 and cleanly; returns its SYNC count."""
    sim_out = shell.text("sim.out")
    assert shell.text("ready").strip() == "1", shell.describe()
    assert first_line.match(sim_out.splitlines()[0]), sim_out
    assert not (shell.dir / "sim.hung").exists(), shell.describe()
    assert shell.rc("sim") == 0, shell.describe()
    m = STOPPED.search(sim_out)
    assert m, shell.describe()
    assert "stopped:" not in shell.text("sim.err"), shell.describe()
    syncs = int(m.group(1))
    assert syncs >= min_syncs, shell.describe()
    pid = int(shell.text("sim.pid"))
    assert process_gone(pid), f"sim-target (pid {pid}) still running"
    assert not shell.leftovers, f"a process outlived the namespace shell\n{shell.describe()}"
    assert shell.returncode == 0, shell.describe()
    return syncs


# -- scenarios (each runs its namespace once; several tests read it) -----------------------

@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Shell:
    """sim-target; scan (fresh drives); doctor; demo --external 1 s; scan again; SIGTERM."""
    d = tmp_path_factory.mktemp("session")
    cab = q(CABINET)
    body = start_sim_target(d) + 'if [ "$ready" = 1 ]; then\n'
    body += command(d, "scan1", hil(f"scan --cabinet {cab} --nodes 1-8"))
    body += command(d, "doctor", hil(f"doctor --cabinet {cab}"))
    body += command(d, "demo", hil(f"demo --external --yes --cabinet {cab} --seconds 1"))
    body += command(d, "scan2", hil(f"scan --cabinet {cab} --nodes 1-8"))
    body += "fi\n" + stop_sim_target(d, "TERM")
    return run_netns(body, d)


@pytest.fixture(scope="module")
def sigint_session(tmp_path_factory: pytest.TempPathFactory) -> Shell:
    """sim-target alone for a moment (no master), then SIGINT."""
    d = tmp_path_factory.mktemp("sigint")
    body = start_sim_target(d) + "sleep 0.5\n" + stop_sim_target(d, "INT")
    return run_netns(body, d)


MASTER_SCRIPT = '''
"""One master session in CSP without hil demo: enable, move J4 by AMPLITUDE, hold, disable."""
import json
import math
import sys
import time

from drivers.cabinet_file import load_cabinet
from drivers.canopen.master import Master

AXIS, AMPLITUDE, MOVE, HOLD = 3, 0.05, 300, 25  # J4; rad; cycles; cycles
cabinet = load_cabinet(sys.argv[1])
master = Master(cabinet, lockstep=False)
out = {"faults": [], "errors": [], "stale": 0, "missing": 0, "cycles": 0}
t0 = time.monotonic()
try:
    master.configure()
    master.activate()
    out["enable_cycles"] = master.enable_all()
    q0 = master.positions()
    out["start"] = q0
    previous = None
    drift = 0.0
    for k in range(MOVE + HOLD + 1):
        report = master.collect()
        if report.faults:
            out["faults"] = [str(f) for f in report.faults]
            break
        out["cycles"] += 1
        out["missing"] += len(report.status.missing)
        q = master.positions()
        fresh = master.exchange.fresh[AXIS]
        if previous is not None:
            if fresh:
                out["errors"].append(abs(q[AXIS] - previous))
            else:
                out["stale"] += 1
        drift = max(drift, max(abs(q[i] - q0[i]) for i in range(len(q)) if i != AXIS))
        s = math.sin(0.5 * math.pi * min(k, MOVE) / MOVE) ** 2
        target = q0[AXIS] + AMPLITUDE * s  # rest to rest, from q0 to q0 + AMPLITUDE
        targets = list(q0)
        targets[AXIS] = target
        master.set_targets(targets)
        master.send()
        previous = target
    out["final"] = master.positions()
    out["drift_other_axes"] = drift
    if not out["faults"]:
        out["disable_cycles"] = master.disable_all()
    out["states"] = [p.state.name if p.state else None for p in master.proxies]
finally:
    master.shutdown()
out["overruns"] = master.clock.overruns
out["missing_total"] = master.exchange.missing_total if master.exchange else None
out["malformed"] = master.network.counters.malformed if master.network else None
out["seconds"] = time.monotonic() - t0
out["amplitude"], out["axis"], out["move_cycles"], out["hold_cycles"] = AMPLITUDE, AXIS, MOVE, HOLD
print(json.dumps(out))
'''


@pytest.fixture(scope="module")
def python_session(tmp_path_factory: pytest.TempPathFactory) -> Shell:
    """sim-target; a Python master (drivers.canopen.master.Master, paced) moving J4; SIGTERM."""
    return script_session(tmp_path_factory, "python", MASTER_SCRIPT, "")


# -- tests ----------------------------------------------------------------------------------

def test_namespace_shell_is_private_and_cleaned_up(tmp_path: Path) -> None:
    """The harness itself: only loopback in the namespace, the multicast route is set, and a
    process the shell leaves behind is detected and killed."""
    body = (f"ip -o link show > {q(tmp_path / 'links')}\n"
            f"ip route show table all > {q(tmp_path / 'routes')}\n"
            f"sleep 30 > /dev/null 2>&1 &\necho $! > {q(tmp_path / 'sleep.pid')}\n")
    shell = run_netns(body, tmp_path, timeout=20)
    assert shell.returncode == 0, shell.describe()
    links = shell.text("links").splitlines()
    assert len(links) == 1 and " lo: " in links[0], links
    assert "224.0.0.0/4 dev lo" in shell.text("routes"), shell.text("routes")
    assert shell.leftovers, "the background sleep was not noticed"
    pid = int(shell.text("sleep.pid"))
    deadline = time.monotonic() + 5
    while Path(f"/proc/{pid}").exists() and time.monotonic() < deadline:
        state = Path(f"/proc/{pid}/stat").read_text().split(") ")[-1][:1]
        if state == "Z":  # killed, waiting for its (new) parent to reap it
            break
        time.sleep(0.05)
    else:
        assert not Path(f"/proc/{pid}").exists(), f"sleep (pid {pid}) survived the clean-up"


def test_udp_cabinet_fits_its_bus() -> None:
    from drivers.cabinet_checks import cabinet_budget
    from drivers.cabinet_file import load_cabinet

    cabinet = load_cabinet(CABINET)  # raises if over its load limit
    assert cabinet.bus.interface == "udp_multicast"
    assert cabinet.bus.channel == "239.74.163.2"
    assert cabinet.bus.cycle_time == CYCLE_TIME
    assert cabinet.node_ids == NODES
    budget = cabinet_budget(cabinet)
    assert budget.ok
    bus_load = subprocess.run([str(HIL), "bus-load", "--cabinet", str(CABINET)],
                              capture_output=True, text=True, timeout=30)
    assert bus_load.returncode == 0, bus_load.stdout + bus_load.stderr
    assert "on udp_multicast:239.74.163.2" in bus_load.stdout


def test_demo_external_enables_and_moves(session: Shell) -> None:
    out = session.text("demo.out")
    assert session.rc("demo") == 0, session.describe()
    m = ENABLED.search(out)
    assert m, session.describe()
    assert int(m.group(1)) < 50, out  # a few cycles per CiA 402 transition
    m = MOVED.search(out)
    assert m, session.describe()
    cycles, missing, malformed, worst_mdeg = (int(m.group(1)), int(m.group(2)),
                                              int(m.group(3)), float(m.group(4)))
    assert cycles == round(1.0 / CYCLE_TIME), out
    assert malformed == 0, out
    assert missing <= MAX_MISSING_SHARE * TPDOS_PER_CYCLE * cycles, out
    if missing == 0:
        # CSP on the ideal plant: the drive reports exactly the previous cycle's setpoint.
        assert worst_mdeg < 1.0, out
    else:
        assert worst_mdeg < 5730.0, out  # below the 0.1 rad amplitude: it still followed
    assert "disabled: all drives SWITCH ON DISABLED" in out, out


def test_scan_lists_the_six_drives_before_and_after_a_session(session: Shell) -> None:
    # Fresh drives send no heartbeat: the state came from node guarding. After the demo the
    # drives were left PRE-OPERATIONAL and heartbeat every 100 ms.
    check_scan(session, "scan1", "PRE_OPERATIONAL")
    check_scan(session, "scan2", "PRE_OPERATIONAL")


def test_doctor_reads_every_drive_of_another_process(session: Shell) -> None:
    """`hil doctor` over the wire: each drive's identity, modes, units, PDOs, supervision and
    the commissioning the master would do, all read over SDO from sim-target's drives."""
    out = session.text("doctor.out")
    assert session.rc("doctor") == 0, session.describe()
    assert "(read over SDO; nothing written)" in out and "NOT READ" not in out, out
    for node in NODES:
        assert f"(node {node}), EDS " in out, out
    assert out.count(f"identity: vendor {VENDOR_ID}, product {PRODUCT_CODE}") == len(NODES), out
    assert out.count("modes: CSP, CSV, CST (0x6502 = 0x00000380)") == len(NODES), out
    assert out.count("commissioning: ") == len(NODES), out
    # The demo that follows commissions and moves the same drives (its own test).


def test_sim_target_stops_cleanly_on_sigterm(session: Shell) -> None:
    # The demo's master sent a SYNC for every cycle of the motion (and of enable/disable).
    check_sim_stopped(session, min_syncs=round(1.0 / CYCLE_TIME))
    assert session.seconds < SHELL_TIMEOUT


def test_sim_target_stops_cleanly_on_sigint_and_leaves_nothing(sigint_session: Shell) -> None:
    syncs = check_sim_stopped(sigint_session, min_syncs=0)
    assert syncs == 0  # no master: nobody sent SYNC


def test_sim_target_closes_its_bus(sigint_session: Shell) -> None:
    assert sigint_session.rc("sim") == 0, sigint_session.describe()
    assert "not properly shut down" not in sigint_session.text("sim.err")


def test_python_master_moves_one_axis_in_csp(python_session: Shell) -> None:
    shell = python_session
    assert shell.rc("master") == 0, shell.describe()
    lines = shell.text("master.out").strip().splitlines()
    assert lines, shell.describe()
    r = json.loads(lines[-1])
    assert r["faults"] == [], shell.describe()
    total = r["move_cycles"] + r["hold_cycles"] + 1
    assert r["cycles"] == total, r
    assert r["enable_cycles"] < 50, r
    assert r["malformed"] == 0, r
    assert r["missing_total"] <= MAX_MISSING_SHARE * TPDOS_PER_CYCLE * total, r
    axis, amplitude = r["axis"], r["amplitude"]
    # The axis arrived: the drive reports the commanded end position to ~1 count.
    assert abs(r["final"][axis] - (r["start"][axis] + amplitude)) < 1e-6, r
    # ... and followed on the way: each fresh reading is the previous cycle's setpoint.
    errors = r["errors"]
    assert len(errors) + r["stale"] == total - 1, r
    tight = sum(e < 1e-6 for e in errors)
    assert tight >= 0.95 * len(errors), f"{tight}/{len(errors)} cycles within 1e-6 rad: {r}"
    if r["missing"] == 0:
        assert max(errors) < 1e-6, r
    assert max(errors) < 0.1 * amplitude, r
    # The other axes held their positions.
    assert r["drift_other_axes"] < 1e-6, r
    assert r["states"] == ["SWITCH_ON_DISABLED"] * len(NODES), r
    check_sim_stopped(shell, min_syncs=total)


@pytest.fixture(scope="module")
def two_sessions(tmp_path_factory: pytest.TempPathFactory) -> Shell:
    """Two ``hil demo --external`` against one sim-target, 1 s apart."""
    d = tmp_path_factory.mktemp("two")
    cab = q(CABINET)
    body = start_sim_target(d) + 'if [ "$ready" = 1 ]; then\n'
    body += command(d, "demo1", hil(f"demo --external --yes --cabinet {cab} --seconds 0.5"))
    body += "sleep 1.0\n"  # longer than the drives' master-heartbeat timeout (0.5 s)
    body += command(d, "demo2", hil(f"demo --external --yes --cabinet {cab} --seconds 0.5"))
    body += "fi\n" + stop_sim_target(d, "TERM")
    return run_netns(body, d)


def test_second_master_session_after_the_first(two_sessions: Shell) -> None:
    """The first master's clean end must not leave the drives faulted for the next one: after
    it, the drives must stop consuming its heartbeat (0x1016:1), or the 500 ms timeout latches
    a heartbeat fault in every drive 0.5 s later and the second ``hil demo`` fails with
    'node 1 entered FAULT while enabling'."""
    shell = two_sessions
    assert shell.rc("demo1") == 0, shell.describe()
    assert shell.rc("demo2") == 0, shell.describe()
    for name in ("demo1", "demo2"):
        out = shell.text(f"{name}.out")
        assert ENABLED.search(out) and MOVED.search(out), shell.describe()
        assert "disabled: all drives SWITCH ON DISABLED" in out, out
    check_sim_stopped(shell, min_syncs=2 * round(0.5 / CYCLE_TIME))


STALL_SCRIPT = '''
"""A master moving J4 at constant speed; the cabinet process is stopped for STALL s once.

Per cycle it finds the lag d of the position it reads: q_k equals the setpoint of d + 1 cycles
ago (d = 0 is the timing contract: TPDOs of SYNC k carry the result of the setpoint sent with it).
"""
import json
import os
import signal
import sys
import threading

from drivers.cabinet_file import load_cabinet
from drivers.canopen.master import Master

AXIS, SPEED, CYCLES, STALL_AT, STALL = 3, 0.02, 300, 100, 0.1  # J4; rad/s; cycles; s
cabinet = load_cabinet(sys.argv[1])
sim_pid = int(sys.argv[2])
master = Master(cabinet, lockstep=False)
out = {"faults": [], "lags": [], "missing": [], "complete": []}
try:
    master.configure()
    master.activate()
    master.enable_all()
    q0 = master.positions()
    history = []
    for k in range(CYCLES):
        if k == STALL_AT:
            os.kill(sim_pid, signal.SIGSTOP)
            threading.Timer(STALL, os.kill, (sim_pid, signal.SIGCONT)).start()
        report = master.collect()
        if report.faults:
            out["faults"] = [str(f) for f in report.faults]
            break
        out["missing"].append(len(report.status.missing))
        out["complete"].append(report.status.complete)
        q = master.positions()[AXIS]
        out["lags"].append(next((d for d in range(50) if d < len(history)
                                 and abs(q - history[-1 - d]) < 1e-6), None))
        target = q0[AXIS] + SPEED * cabinet.bus.cycle_time * k
        targets = list(q0)
        targets[AXIS] = target
        master.set_targets(targets)
        master.send()
        history.append(target)
    if not out["faults"]:
        master.disable_all()
finally:
    os.kill(sim_pid, signal.SIGCONT)
    master.shutdown()
out["stall_at"] = STALL_AT
print(json.dumps(out))
'''


@pytest.fixture(scope="module")
def stall_session(tmp_path_factory: pytest.TempPathFactory) -> Shell:
    """sim-target; a Python master that SIGSTOPs the sim-target for 100 ms mid-motion; SIGTERM."""
    return script_session(tmp_path_factory, "stall", STALL_SCRIPT, " $SIM")


def test_master_recovers_from_a_cabinet_stall(stall_session: Shell) -> None:
    """A 100 ms stall of the cabinet process (2x the TPDO timeout, half the drives' SYNC
    watchdog) is survived: the cycles it covers count as missing, and afterwards the master reads
    the current cycle's TPDOs again. Without that, the late frames queued during the stall
    satisfy the next cycles' collects and every axis is read n cycles late for the rest of the
    session while each cycle reports complete."""
    shell = stall_session
    lines = shell.text("master.out").strip().splitlines()
    assert shell.rc("master") == 0 and lines, shell.describe()
    r = json.loads(lines[-1])
    stall_at, lags = r["stall_at"], r["lags"]
    assert r["faults"] == [], r
    before, after = lags[1:stall_at], lags[stall_at + 20:]  # 20 cycles (80 ms) to recover
    # In step before the stall (a rare hiccup of this noisy machine aside) ...
    assert before.count(0) >= 0.95 * len(before), f"lag before the stall: {r}"
    assert sum(r["missing"][stall_at:stall_at + 20]) > 0, f"the stall was not seen: {r}"
    # ... and in step again after it; a master that stays behind has lag 0 in no cycle at all.
    assert after.count(0) >= 0.95 * len(after), (
        f"lags after the stall (cycles: count): "
        f"{ {d: after.count(d) for d in sorted(set(after), key=str)} }; "
        f"cycles reported complete: {sum(r['complete'])}/{len(lags)}")
    check_sim_stopped(shell, min_syncs=len(lags))


# -- a vendor's drive: the Nanotec C5-E-2-09 personality, moved ---------------------------------

# The public vendor EDS files (../shared/eds beside the repository, as CI has it; never copied
# into the repository). README.md there lists each file's quirks.
SHARED_EDS = ROOT.parent / "shared" / "eds"
NANOTEC_EDS = SHARED_EDS / "nanotec_C5-E-2-09.eds"
NANOTEC_CYCLE_TIME = 0.004  # s
# One axis served with the drive's own object dictionary: its static PDOs, its factor group
# (positions in 0.1° of the link, 0x60A8), its identity. Gear 1 and the ideal plant: the link is
# the motor, and the drive reports the setpoint it got, in its position units.
NANOTEC_CABINET = """\
[bus]
interface = "udp_multicast"
channel = "239.74.163.2"
bitrate = 1_000_000
cycle_time = {cycle_time}

[[axis]]
name = "A1"
node_id = 1
eds = {eds}
mode = "csp"
gear_ratio = 1.0
counts_per_rev = 4096
rated_torque = 0.5
plant = "ideal"
"""
NANOTEC_FIRST_LINE = re.compile(
    r"hil sim-target: 1 virtual CiA 402 drives \(nodes 1\) on udp_multicast:239\.74\.163\.2, "
    r".*clock wall; SIGINT/SIGTERM to stop")
# 0x1018:01..03 and 0x6502 as the EDS has them (DefaultValue): Nanotec's vendor ID 0x26C.
NANOTEC_IDENTITY = "identity: vendor 0x0000026C, product 0x00000011, revision 0x08A50000"
NANOTEC_MODES = "modes: PP, VL, PV, TQ, HM, IP, CSP, CSV, CST (0x6502 = 0x000003EF)"
NANOTEC_UNIT_MDEG = 100.0  # one position unit (0x60A8: 0.1°) in mdeg
NANOTEC_TPDOS_PER_CYCLE = 2  # statusword + mode display; position actual (its static mapping)


def require_shared_eds(eds: Path) -> None:
    if not eds.is_file():
        pytest.skip(f"{eds} not found: the public vendor EDS files (../shared/eds beside the "
                    "repository, as CI has it) are not on this machine")


def nanotec_cabinet(folder: Path, cycle_time: float = NANOTEC_CYCLE_TIME) -> Path:
    path = folder / "nanotec.toml"
    # a JSON string is a TOML basic string
    path.write_text(NANOTEC_CABINET.format(eds=json.dumps(str(NANOTEC_EDS)),
                                           cycle_time=cycle_time))
    return path


@pytest.fixture(scope="module")
def nanotec_session(tmp_path_factory: pytest.TempPathFactory) -> Shell:
    """sim-target serving the Nanotec EDS; doctor; demo --external 1 s; SIGTERM."""
    require_shared_eds(NANOTEC_EDS)
    d = tmp_path_factory.mktemp("nanotec")
    cabinet = nanotec_cabinet(d)
    cab = q(cabinet)
    body = start_sim_target(d, cabinet) + 'if [ "$ready" = 1 ]; then\n'
    body += command(d, "doctor", hil(f"doctor --cabinet {cab}"))
    body += command(d, "demo", hil(f"demo --external --yes --cabinet {cab} --seconds 1"))
    body += "fi\n" + stop_sim_target(d, "TERM")
    return run_netns(body, d)


def test_doctor_reads_the_nanotec_personality_of_another_process(nanotec_session: Shell) -> None:
    """`hil doctor` against `hil sim-target` serving the vendor's EDS: the identity, modes,
    units and static PDO mapping are the Nanotec's, read over SDO."""
    shell = nanotec_session
    out = shell.text("doctor.out")
    assert shell.rc("doctor") == 0, shell.describe()
    assert "(read over SDO; nothing written)" in out and "NOT READ" not in out, out
    assert f"axis A1 (node 1), EDS {NANOTEC_EDS}:" in out, out
    assert NANOTEC_IDENTITY in out, out
    assert NANOTEC_MODES in out, out
    assert "units: positions in 0.1 ° (0x60A8)" in out, out
    # its own (static) mappings, read back from the drive
    assert "TPDO2: enabled on 0x281, transmission type 255: position_actual/32" in out, out
    m = re.search(r"commissioning: (\d+) SDO writes", out)
    assert m and int(m.group(1)) > 0, out
    assert "node 1 0x6060:00 = 8 (mode of operation CSP)" in out, out


def test_demo_moves_the_nanotec_axis_and_disables_it(nanotec_session: Shell) -> None:
    shell = nanotec_session
    out = shell.text("demo.out")
    assert shell.rc("demo") == 0, shell.describe()
    assert "cabinet " in out and "nodes 1 (A1)" in out and "by ±0.1 rad and back" in out, out
    assert "confirmed by --yes" in out, out
    m = ENABLED.search(out)
    assert m and int(m.group(1)) < 50, shell.describe()
    m = MOVED.search(out)
    assert m, shell.describe()
    cycles, missing, malformed, worst_mdeg = (int(m.group(1)), int(m.group(2)),
                                              int(m.group(3)), float(m.group(4)))
    assert cycles == round(1.0 / NANOTEC_CYCLE_TIME), out
    assert malformed == 0, out
    assert missing <= MAX_MISSING_SHARE * NANOTEC_TPDOS_PER_CYCLE * cycles, out
    # The axis moved: the demo sends ±0.1 rad (5730 mdeg) and back; on the ideal plant the
    # drive reports each setpoint rounded to its 0.1° unit, so with every TPDO there the error
    # is nonzero (the setpoints moved off the unit grid) and at most half a unit (the reported
    # position followed). An axis that stood still would show ~5730 mdeg, no motion 0.
    assert worst_mdeg > 0.0, out
    if missing == 0:
        assert worst_mdeg <= NANOTEC_UNIT_MDEG / 2 + 1e-3, out
    else:
        assert worst_mdeg < 5730.0, out
    assert "disabled: all drives SWITCH ON DISABLED" in out, out


def test_nanotec_sim_target_stops_cleanly_on_sigterm(nanotec_session: Shell) -> None:
    check_sim_stopped(nanotec_session, min_syncs=round(1.0 / NANOTEC_CYCLE_TIME),
                      first_line=NANOTEC_FIRST_LINE)


# -- an external session, short: hil run --external against hil sim-target at 1 ms --------------

EXTERNAL_TRACKER = "127.0.0.1:5555"  # loopback of the private namespace
EXTERNAL_COMMAND_TIMEOUT = 120  # s; the session itself takes ~25 s wall
REGISTER_TIMEOUT = 150  # s; the registration (six poses) ~25 s wall, more on a loaded machine
EXTERNAL_SHELL_TIMEOUT = 360  # s
# Two trials as short as they stay meaningful: the default path at 0.25 trials/s (a lap in 4 s,
# the joints at most ~3.3 rad/s, below every velocity limit), two calibration iterations with a
# short settle. The move to the path's start (~7.5 s) cannot be shortened from here.
EXTERNAL_PLAN = """\
name = "ci-external"
[ilc]
t_d = 0.05
[calibration]
settle_s = 1.0
iterations = 2
[[trial]]
speed = 0.25
[[trial]]
speed = 0.25
"""
#: The external registration's poses: six near the robot's home, where sim-target's arm starts
#: (12 s of moves from there, condition number 19.4; the compact set takes twice as long).
EXTERNAL_POSES = """\
unit = "deg"
poses = [[-21, 23, -63, -26, 25, 27], [-14, 29, -57, -21, 26, 35], [-1, 34, -69, -28, 38, 35],
         [10, 24, -80, -18, 49, 31], [7, -1, -56, 6, 28, 55], [16, 9, -66, 14, 20, 65]]
"""
TABLE_HEAD = re.compile(r"^trial\s+λ̇ \(1/s\)\s+ILC\s+‖e‖∞ \(mm\)")
TABLE_ROW = re.compile(r"^\s*(\d+)\s+([0-9.]+)\s+(on|off|frozen|\S+)\s+([0-9.]+)\s+([0-9.]+)\s")
SESSION_END = re.compile(r"^(\d+) cycles in [0-9.]+ s wall \(.*\), (\d+) overruns$", re.M)
CALIBRATED = re.compile(r"^calibration at λ = 0: TCP error ([0-9.]+) mm → ([0-9.]+) mm", re.M)


def external_cabinet(folder: Path) -> Path:
    """hil/cabinets/sim.toml (six axes, paper plant, 1 ms) on udp_multicast."""
    text = (ROOT / "hil" / "cabinets" / "sim.toml").read_text()
    for old, new in (('interface = "virtual"', 'interface = "udp_multicast"'),
                     ('channel = "hil-sim"', 'channel = "239.74.163.2"')):
        assert text.count(old) == 1, f"hil/cabinets/sim.toml has no single line {old!r}"
        text = text.replace(old, new)
    path = folder / "external1ms.toml"
    path.write_text(text)
    return path


# A wall-clock drive faults when it handles no SYNC for 50 cycles, 50 ms at 1 ms. The virtual
# drive also trips when its own process is descheduled that long while the SYNCs wait in its
# socket (it ticks at processing time, not at reception: a 300 ms SIGSTOP of sim-target at 4 ms
# faults every drive with EMCY 0x8700 although the master sent every SYNC). On a loaded 2-core
# machine that happens now and then: a session stopped by exactly that is run once more.
SYNC_LOST = re.compile(r"EMCY 0x8700[ :(]+sync controller")  # a session's and a registration's


def _external_attempt(d: Path) -> Shell:
    cabinet = external_cabinet(d)
    plan = d / "plan.toml"
    plan.write_text(EXTERNAL_PLAN)
    cab = q(cabinet)
    registration = q(d / "registration.toml")
    poses = d / "poses.toml"
    poses.write_text(EXTERNAL_POSES)
    body = start_sim_target(d, cabinet, f" --tracker {EXTERNAL_TRACKER}")
    body += 'if [ "$ready" = 1 ]; then\n'
    # the tracker is registered first, as on a rig: the virtual one stands 3 m away, turned
    body += command(d, "register", hil(f"tracker register --external --yes --cabinet {cab} "
                                       f"--poses {q(poses)} --tracker-listen {EXTERNAL_TRACKER} "
                                       f"--out {registration}"),
                    timeout=REGISTER_TIMEOUT)
    body += command(d, "run", hil(f"run --external --yes --cabinet {cab} --plan {q(plan)} "
                                  f"--trials 2 --tracker-listen {EXTERNAL_TRACKER} "
                                  f"--registration {registration} "
                                  f"--log {q(d / 'session.mcap')}"),
                    timeout=EXTERNAL_COMMAND_TIMEOUT)
    body += "fi\n" + stop_sim_target(d, "TERM")
    return run_netns(body, d, timeout=EXTERNAL_SHELL_TIMEOUT)


@pytest.fixture(scope="module")
def external_session(tmp_path_factory: pytest.TempPathFactory) -> Shell:
    """sim-target (paper plant, virtual tracker) ; hil run --external --yes, 2 trials; SIGTERM."""
    from drivers.cabinet_file import load_cabinet

    d = tmp_path_factory.mktemp("external")
    config = load_cabinet(external_cabinet(d))
    assert config.bus.cycle_time == 0.001 and config.node_ids == NODES, config.bus
    assert {a.plant for a in config.axes} == {"paper"}, [a.plant for a in config.axes]
    shell = _external_attempt(d)
    stalled = [name for name in ("register", "run")
               if shell.rc(name) == 1 and SYNC_LOST.search(shell.text(f"{name}.out"))]
    if stalled:
        first = shell.text(f"{stalled[0]}.out")
        stop = next((line for line in first.splitlines() if "stopped at" in line
                     or SYNC_LOST.search(line)), SYNC_LOST.pattern)
        warnings.warn(f"external session stopped by a SYNC loss (host stall), run again: {stop}",
                      stacklevel=1)
        shell = _external_attempt(tmp_path_factory.mktemp("external_again"))
    return shell


def table_rows(out: str) -> list[tuple[str, ...]]:
    """The rows of the per-trial table that follows its header line."""
    lines = out.splitlines()
    start = next((i for i, line in enumerate(lines) if TABLE_HEAD.match(line)), None)
    assert start is not None, out
    rows = []
    for line in lines[start + 1:]:
        m = TABLE_ROW.match(line)
        if not m:
            break
        rows.append(m.groups())
    return rows


@pytest.mark.timeout(2 * EXTERNAL_SHELL_TIMEOUT + 30)
def test_external_session_runs_two_trials_on_the_tracker(external_session: Shell) -> None:
    """The short form of the acceptance's external session: the arm goes to the start, is
    calibrated on the tracker, runs two trials; the table's figures come from the tracker and
    say so, and the overruns are counted (not judged: this machine is not real-time)."""
    shell = external_session
    assert shell.rc("register") == 0, shell.describe()
    assert "registration written:" in shell.text("register.out"), shell.describe()
    out = shell.text("run.out")
    assert shell.rc("run") == 0, shell.describe()
    assert re.search(r"^registration check at λ = 0: the tracker sees the TCP [0-9.]+ mm", out,
                     re.M), out
    assert "hil run --external will move an external cabinet:" in out, out
    assert "confirmed by --yes" in out, out
    assert "SYNC every 1 ms on the wall clock" in out, out
    assert "move to the path's start:" in out, out
    m = CALIBRATED.search(out)
    assert m, out
    for trial in (0, 1):
        assert re.search(rf"^  trial {trial}: λ̇ 0\.25 ", out, re.M), out
    rows = table_rows(out)
    assert [r[0] for r in rows] == ["0", "1"], out
    assert all(r[1] == "0.25" and r[2] == "on" for r in rows), out
    assert "figures from the tracker" in out and "no ground truth" in out, out
    m = SESSION_END.search(out)
    assert m and int(m.group(1)) > 0, out  # the overrun count, whatever it is
    assert "session log: " in out and "dropped: 0 cycle records" in out, out


@pytest.mark.timeout(2 * EXTERNAL_SHELL_TIMEOUT + 30)
def test_external_session_log_has_the_trials_from_the_tracker(external_session: Shell) -> None:
    from hil.log.report import read_report
    from hil.metrics import Source

    shell = external_session
    assert shell.rc("run") == 0, shell.describe()
    report = read_report(shell.dir / "session.mcap")
    trials = report.trials
    assert [t.index for t in trials] == [0, 1], trials
    assert all(t.complete and t.speed == 0.25 for t in trials), trials
    assert all(t.source == Source.TRACKER for t in trials), trials
    assert report.cycles > 0
    # the table printed the same figures that /hil/trial holds
    rows = table_rows(shell.text("run.out"))
    for t, row in zip(trials, rows, strict=True):
        assert row[3] == f"{t.max_mm:.3f}", (row, t)
        assert 0.0 < t.rms_mm <= t.max_mm, t


@pytest.mark.timeout(2 * EXTERNAL_SHELL_TIMEOUT + 30)
def test_external_sim_target_ran_the_tracker_and_stops_cleanly(external_session: Shell) -> None:
    shell = external_session
    sim_out = shell.text("sim.out")
    m = re.search(r"virtual tracker sent (\d+) datagrams to " + re.escape(EXTERNAL_TRACKER),
                  sim_out)
    assert m and int(m.group(1)) > 0, shell.describe()
    check_sim_stopped(shell, min_syncs=1000)
