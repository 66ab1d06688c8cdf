"""Run the SocketCAN tests (pytest marker ``vcan``) where a kernel with vcan is available.

- On a host whose kernel has CAN (``/proc/net/can`` exists, or ``modprobe vcan`` works) and that
  already has ``vcan0`` (FD, mtu 72) and ``vcan1`` (classic): the marked tests run directly.
- Otherwise the tests run in a software-emulated virtual machine (virtme-ng, ``vng``) that boots
  the Debian kernel of ``/boot/vmlinuz-*`` with this machine's root filesystem: the guest loads
  vcan, creates ``vcan0`` (mtu 72, CAN FD) and ``vcan1`` (mtu 16, classic), and runs exactly the
  marked tests with this interpreter. Nothing in the guest uses a network; vcan traffic stays in
  the guest's kernel.

The guest runs code many times slower than the host, so its tests get generous protocol
timeouts from ``tools/vcan_guest.toml`` (a cabinet ``[timeouts]`` table, passed through the
``HIL_CABINET_TIMEOUTS`` environment variable); the defaults in code are unchanged.

Usage::

    python tools/vcan_tests.py                # guest if needed, all vcan tests
    python tools/vcan_tests.py --direct       # never boot a guest (needs vcan0/vcan1 here)
    python tools/vcan_tests.py -- -k fd       # extra pytest arguments after --

Exit status: pytest's (0 all passed, 1 failures, 5 none collected ...); 4 if no guest can be
booted (missing kernel, vng or qemu) with the reason on stderr. The last line printed is the
pytest summary line.
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TIMEOUTS = ROOT / "tools" / "vcan_guest.toml"
SUMMARY = re.compile(r"^=*\s*(\d+ (passed|failed|skipped|error|deselected|xfailed|xpassed)"
                     r".* in [\d.]+s.*?)\s*=*$")
EXIT_NO_GUEST = 4


def host_has_vcan() -> bool:
    """vcan0 (mtu 72) and vcan1 exist on this host."""
    net = Path("/sys/class/net")
    return (net / "vcan0").exists() and (net / "vcan1").exists()


def find_vng() -> str | None:
    beside = Path(sys.executable).parent / "vng"
    return str(beside) if beside.exists() else shutil.which("vng")


def find_kernel() -> str | None:
    kernels = sorted(glob.glob("/boot/vmlinuz-*"))
    return kernels[-1] if kernels else None


def vcan_modules() -> list[str]:
    """The test modules that hold vcan-marked tests. Only they are collected: collecting the
    whole suite imports every module of it, which takes minutes in the emulated guest."""
    return sorted(str(p) for p in (ROOT / "tests").glob("test_*.py")
                  if "mark.vcan" in p.read_text(encoding="utf-8"))


def pytest_command(extra: list[str], *, guest: bool = False) -> list[str]:
    # In the guest a test may take minutes: pytest-timeout gets 10 min there (not on the host).
    timeout = ["-o", "timeout=600"] if guest else []
    return [sys.executable, "-m", "pytest", "-m", "vcan", "-p", "no:cacheprovider",
            *timeout, "-rs", *vcan_modules(), *extra]


def guest_script(extra: list[str]) -> str:
    setup = ("modprobe vcan && "
             "ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 && "
             "ip link set up vcan0 && "
             "ip link add dev vcan1 type vcan && ip link set up vcan1")
    env = f"HIL_CABINET_TIMEOUTS={shlex.quote(str(TIMEOUTS))} HIL_VCAN_GUEST=1"
    command = " ".join(shlex.quote(a) for a in pytest_command(extra, guest=True))
    return f"{setup} && cd {shlex.quote(str(ROOT))} && {env} {command}"


def run_streaming(argv: list[str], env: dict[str, str]) -> tuple[int, str | None]:
    """Run, echoing output; return the exit status and the pytest summary line seen."""
    summary = None
    with subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          env=env, errors="replace") as proc:
        assert proc.stdout is not None
        for line in proc.stdout:
            sys.stdout.write(line)
            match = SUMMARY.match(line.strip())
            if match:
                summary = match.group(1)
        return proc.wait(), summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--direct", action="store_true",
                        help="run on this host only; fail if vcan0/vcan1 are missing")
    parser.add_argument("--kernel", help="kernel image for the guest (default: newest "
                        "/boot/vmlinuz-*)")
    parser.add_argument("--memory", default="1G", help="guest memory (default 1G)")
    parser.add_argument("pytest_args", nargs="*", help="extra pytest arguments (after --)")
    args = parser.parse_args(argv)
    env = dict(os.environ)
    if host_has_vcan():
        print("vcan_tests: vcan0/vcan1 present on this host, running directly", flush=True)
        env["HIL_CABINET_TIMEOUTS"] = str(TIMEOUTS)
        status, summary = run_streaming(pytest_command(args.pytest_args), env)
    elif args.direct:
        print("vcan_tests: --direct but this host has no vcan0/vcan1", file=sys.stderr)
        return EXIT_NO_GUEST
    else:
        vng, kernel = find_vng(), args.kernel or find_kernel()
        missing = [what for what, found in (("vng (pip install virtme-ng)", vng),
                                            ("a kernel image in /boot (linux-image-amd64)", kernel),
                                            ("qemu-system-x86_64", shutil.which(
                                                "qemu-system-x86_64")),
                                            ("busybox (busybox-static)", shutil.which("busybox")))
                   if not found]
        if missing:
            print(f"vcan_tests: cannot boot a vcan guest: missing {', '.join(missing)}",
                  file=sys.stderr)
            return EXIT_NO_GUEST
        assert vng is not None and kernel is not None
        # vng runs its helper scripts from PATH: put the interpreter's bin first.
        env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
        # --disable-kvm: under KVM the kernel hangs before its first message on this kind of
        # machine; software emulation boots in about half a minute.
        argv_guest = [vng, "--disable-kvm", "--memory", args.memory, "-r", kernel,
                      "--exec", guest_script(args.pytest_args)]
        print(f"vcan_tests: booting {kernel} in a virtual machine (no KVM)", flush=True)
        status, summary = run_streaming(argv_guest, env)
    print(f"vcan_tests: exit {status}: {summary or 'no pytest summary line seen'}", flush=True)
    return status


if __name__ == "__main__":
    sys.exit(main())
