"""The ``hil`` command line: ``hil --help`` lists the commands, ``hil CMD --help`` teaches each."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from dataclasses import replace
from importlib import resources
from pathlib import Path
from typing import Any

from drivers.cabinet import CabinetConfig
from drivers.cabinet_file import load_cabinet
from drivers.errors import BusError, ConfigError, DriveError, HilError
from hil.confirm import NotConfirmed, confirm

EXIT_FAULT, EXIT_CONFIG, EXIT_BUS = 1, 2, 3
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as shells report it


def builtin_cabinet(name: str = "sim") -> Path:
    """Path of a cabinet file shipped with hil-bridge (``hil/cabinets/NAME.toml``)."""
    return Path(str(resources.files("hil") / "cabinets" / f"{name}.toml"))


def _external_args(p: argparse.ArgumentParser) -> None:
    """--external and --tracker-listen of the commands that move the arm under the tracker."""
    p.add_argument("--external", action="store_true",
                   help="connect to the cabinet on the cabinet file's bus (a real one, or "
                        "'hil sim-target') instead of the embedded one, and listen for its "
                        "tracker; paced on the wall clock, after a confirmation. The cabinet "
                        "file must say robot = the nominal model's")
    p.add_argument("--tracker-listen", default="127.0.0.1:0", metavar="HOST:PORT",
                   help="address the tracker receiver binds to (external; default a free "
                        "loopback port)")


def _cabinet_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cabinet", "-c", metavar="FILE", default=None,
                   help="cabinet file (TOML); default: the built-in virtual cabinet "
                        f"({builtin_cabinet()})")
    p.add_argument("--interface", metavar="NAME",
                   help="override [bus] interface: socketcan, virtual, udp_multicast, pcan, ...")
    p.add_argument("--channel", metavar="NAME",
                   help="override [bus] channel: can0, vcan0, a multicast address, ...")


def _load(args: argparse.Namespace, *, check_bus_load: bool = True) -> CabinetConfig:
    path = Path(args.cabinet) if args.cabinet else builtin_cabinet()
    cabinet = load_cabinet(path, check_bus_load=check_bus_load)
    bus = cabinet.bus
    if getattr(args, "interface", None):
        bus = replace(bus, interface=args.interface)
    if getattr(args, "channel", None):
        bus = replace(bus, channel=args.channel)
    return replace(cabinet, bus=bus)


def cmd_bus_load(args: argparse.Namespace) -> int:
    from drivers.cabinet_checks import cabinet_budget
    from drivers.canopen.busload import format_budget

    cabinet = _load(args, check_bus_load=False)
    budget = cabinet_budget(cabinet)
    print(f"cabinet {cabinet.source}: {len(cabinet.axes)} axes on "
          f"{cabinet.bus.interface}:{cabinet.bus.channel}")
    print(format_budget(budget))
    return 0 if budget.ok else EXIT_CONFIG


def cmd_plan(args: argparse.Namespace) -> int:
    from drivers.canopen.commissioning import commissioning_writes
    from drivers.canopen.layout import axis_layouts

    cabinet = _load(args)
    commissioning = commissioning_writes(cabinet, axis_layouts(cabinet))
    for write in commissioning.writes:
        print(write)
    if commissioning.notes:
        print("notes (from the drives' EDS files; commissioning reads the drives again):")
        for note in commissioning.notes:
            print(f"  {note}")
    return 0


def cmd_sim_target(args: argparse.Namespace) -> int:
    from sim_target.cabinet import VirtualCabinet

    # the drives' own checks only (VirtualCabinet): what a master may do with them (its modes,
    # its bus budget, its commissioning values) is the master's to refuse, as a real cabinet's
    cabinet = _load(args, check_bus_load=False)
    if cabinet.bus.interface == "virtual":
        print("note: interface 'virtual' is in-process only; a master in another process will "
              "not see this cabinet (use socketcan or udp_multicast)", file=sys.stderr)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    tracker, sender = None, None
    if args.tracker:
        from sim_target.cabinet import tracker_placement
        from sim_target.tracker import TrackerConfig, UdpSender, VirtualTracker

        host, port = _address(args.tracker, "--tracker", port_required=True)
        sender = UdpSender((host, port or 0))
        # a real-time stream, as a session's receiver expects: one sample per datagram (the
        # tracker on its own clock: its offset and drift are estimated from arrivals)
        # where the plant profile's [tracker] places it: a session registers it first
        tracker = VirtualTracker(TrackerConfig(samples_per_datagram=1, seed=args.tracker_seed,
                                               placement=tracker_placement(cabinet)))
    with VirtualCabinet(cabinet, clock=args.clock, tracker=tracker,
                        tracker_send=sender.send_all if sender else None) as sim:
        b = cabinet.bus
        rates = f"{b.bitrate / 1e6:g} Mbit/s" + (f" / {b.data_bitrate / 1e6:g} Mbit/s FD"
                                                 if b.fd and b.data_bitrate else "")
        print(f"hil sim-target: {len(cabinet.axes)} virtual CiA 402 drives "
              f"(nodes {', '.join(map(str, cabinet.node_ids))}) on {b.interface}:{b.channel}, "
              f"{rates}, clock {args.clock}; SIGINT/SIGTERM to stop", flush=True)
        last = time.monotonic()
        while not stop.wait(0.2):
            if sim.error is not None:
                print(f"hil sim-target: stopped: {sim.error}", file=sys.stderr)
                return EXIT_FAULT
            if args.status_every and time.monotonic() - last >= args.status_every:
                last = time.monotonic()
                states = " ".join(f"{a.name}:{d.nmt_state.name[:4]}/{d.state.name}"
                                  for a, d in zip(cabinet.axes, sim.drives, strict=True))
                print(f"  SYNC {sim.syncs}  {states}", flush=True)
        syncs = sim.syncs
    if sender is not None:
        print(f"hil sim-target: virtual tracker sent {sender.sent} datagrams to "
              f"{args.tracker}", flush=True)
        sender.close()
    print(f"hil sim-target: stopped cleanly after {syncs} SYNC cycles", flush=True)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from drivers.canopen.master import Master
    from hil.demo import demo_motion, run_demo

    cabinet = _load(args)
    clock = args.clock or ("realtime" if args.external else "lockstep")
    demo = {"seconds": args.seconds, "amplitude": args.amplitude,
            "reset_faults": args.reset_faults}
    if args.external:
        if args.tracker:
            raise ConfigError("--tracker runs the virtual tracker of the embedded cabinet: drop "
                              "it with --external (a real cabinet's tracker streams itself)")
        confirm("hil demo --external", cabinet, demo_motion(cabinet, args.seconds,
                                                            args.amplitude),
                realtime=clock == "realtime", yes=args.yes, interactive=_stdin_is_terminal())
        run_demo(Master(cabinet, lockstep=clock == "lockstep"), **demo)
        return 0
    from hil.embedded import EmbeddedRig
    from sim_target.tracker import TrackerConfig

    if clock == "realtime":
        print("note: the embedded cabinet runs on SYNC time; --clock realtime only paces the "
              "master", file=sys.stderr)
    send_to = _tracker_address(args.tracker) if args.tracker else None
    rig = EmbeddedRig(cabinet, tracker=TrackerConfig() if send_to else None, send_to=send_to,
                      realtime=clock == "realtime")
    with rig:
        print(f"virtual cabinet: {len(cabinet.axes)} drives on virtual:"
              f"{rig.cabinet.bus.channel} ({'lock-step' if clock == 'lockstep' else clock})")
        try:
            run_demo(rig.master, **demo)
        finally:
            truth = rig.truth()
            if send_to is not None and truth is not None:
                x = truth.position
                print(f"tracker: {rig.datagrams_sent} datagrams sent to {send_to[0]}:"
                      f"{send_to[1]}; true TCP at the end {x[0]:.6f} {x[1]:.6f} {x[2]:.6f} m")
    if rig.sim.error is not None:
        raise rig.sim.error
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from hil.embedded import EmbeddedRig
    from hil.experiment import load_experiment
    from hil.metrics import SOURCE_TEXT, Source, format_table
    from hil.rig import ExternalRig, Rig
    from hil.session import run_session, timing_line
    from hil.session_setup import SessionOptions, prepare_session

    experiment = load_experiment(args.plan)  # refused here, before anything starts
    cabinet = _load(args)
    if args.ilc_table is not None and not Path(args.ilc_table).is_file():
        raise ConfigError(f"{args.ilc_table}: ILC table not found")
    if args.table_out is not None and not Path(args.table_out).resolve().parent.is_dir():
        raise ConfigError(f"{args.table_out}: its folder does not exist")
    listen = _address(args.tracker_listen, "--tracker-listen", port_required=True)
    log = None if args.no_log else _log_file(args.log, experiment.name)
    live = None
    if args.live is not None:
        host, port = _address(args.live, "--live", port_required=True)
        if not port:
            raise ConfigError(f"--live {args.live!r}: give the port Foxglove connects to "
                              "(1..65535), e.g. 127.0.0.1:8765")
        live = (host or "127.0.0.1", port)
    if args.external and (args.fault or experiment.faults):
        raise ConfigError("fault injection needs the embedded virtual cabinet (a real cabinet "
                          "gets its faults from the world): drop the faults, or drop --external")
    if args.external and args.profile:
        raise ConfigError("--profile is the plant of the embedded cabinet: drop it with "
                          "--external")
    from sim_target.fault_spec import parse_fault_arg

    faults = tuple(parse_fault_arg(text) for text in args.fault or ())
    realtime = _run_clock(args) == "realtime"
    options = SessionOptions(
        experiment, table_in=Path(args.ilc_table) if args.ilc_table else None,
        table_out=Path(args.table_out) if args.table_out else None, trials=args.trials,
        placement=args.placement, log=log, live=live, recover=args.recover,
        **_registration_options(args))
    # external: none given is refused (prepare_session); embedded: the cell's, once the rest
    # of the session has passed its checks
    session = prepare_session(cabinet, options, say=lambda s: print(s, flush=True),
                              registration=None if args.external else (
                                  lambda: _cell_registration(args, cabinet)))
    bind = (listen[0], listen[1] or 0)
    rig: Rig
    if args.external:  # every check is behind us: ask, then build the master
        confirm("hil run --external", session.cabinet, session.motion(), realtime=realtime,
                yes=args.yes, interactive=_stdin_is_terminal())
        rig = ExternalRig(session.cabinet, bind, realtime=realtime)
    else:
        rig = EmbeddedRig.for_session(session, profile=args.profile, faults=faults,
                                      seed=args.seed, realtime=realtime, listen=bind)
    result = run_session(session, rig)
    if result.trials:
        print(format_table(result.trials))
        if any(t.source != Source.TRUTH for t in result.trials):
            print(f"({SOURCE_TEXT[result.trials[0].source]})")
    print(f"{result.cycles} cycles in {result.wall_s:.1f} s wall "
          f"({result.cycles * cabinet.bus.cycle_time / max(result.wall_s, 1e-9):.2f} "
          f"simulated s per wall s)" + (f", {result.overruns} overruns" if realtime else ""))
    if result.timing is not None:
        print(timing_line(result))
    if result.log is not None:
        cycles = result.log.messages.get("/hil/cycle", 0)
        print(f"session log: {result.log.path} ({cycles} cycle records; dropped: "
              f"{result.log.dropped} cycle records, {result.log.tracker_dropped} tracker "
              "samples)" + (f"; error: {result.log.error}" if result.log.error else ""))
    if result.stopped:
        at = result.stopped_s or 0.0
        rest = (f"every drive at rest {1e3 * (result.halted_s - at):.0f} ms later"
                if result.halted_s is not None else "the drives did not all report rest "
                "within 2 s")
        print(f"hil run: stopped at {at:.3f} s: {result.stopped} ({rest})", file=sys.stderr)
        return EXIT_FAULT
    return EXIT_INTERRUPTED if result.interrupted else 0


def _registration_options(args: argparse.Namespace) -> dict[str, Any]:
    """``hil run``'s registration options."""
    if not args.registration_max_age_days > 0:
        raise ConfigError(f"--registration-max-age-days {args.registration_max_age_days:g}: "
                          "must be > 0")
    if not args.registration_check_mm > 0:
        raise ConfigError(f"--registration-check-mm {args.registration_check_mm:g}: must be > "
                          "0 (mm)")
    return {"registration": Path(args.registration) if args.registration else None,
            "registration_max_age_s": args.registration_max_age_days * 86400.0,
            "registration_check_m": args.registration_check_mm * 1e-3}


def _cell_registration(args: argparse.Namespace, cabinet: CabinetConfig) -> Path:
    """The embedded cell's registration from the cache, measured there first if it is not
    (``hil run`` without --registration), and how far it is from the cell's truth."""
    from hil.embedded import embedded_registration, registration_against_truth

    path = embedded_registration(cabinet, profile=args.profile,
                                 max_age_s=args.registration_max_age_days * 86400.0,
                                 say=lambda s: print(s, flush=True))
    print(registration_against_truth(cabinet, path, profile=args.profile), flush=True)
    return path


def _run_clock(args: argparse.Namespace) -> str:
    """``hil run``'s clock: ``--clock``, ``--realtime`` (the same as ``--clock realtime``), or
    by default the wall clock for an external cabinet and lock-step for the embedded one."""
    if args.realtime and args.clock == "lockstep":
        raise ConfigError("--realtime is --clock realtime: give one of --realtime and --clock "
                          "lockstep")
    if args.realtime:
        return "realtime"
    return str(args.clock or ("realtime" if args.external else "lockstep"))


def _stdin_is_terminal() -> bool:
    """Whether a confirmation can be asked for on stdin."""
    return sys.stdin is not None and sys.stdin.isatty()


def _log_file(given: str | None, plan: str) -> Path:
    """``--log FILE``, or sessions/PLAN-YYYYmmdd-HHMMSS.mcap here (the folder made if needed)."""
    if given is not None:
        path = Path(given)
        if not path.resolve().parent.is_dir():
            raise ConfigError(f"{given}: its folder does not exist")
        return path
    folder = Path("sessions")
    folder.mkdir(exist_ok=True)
    return folder / f"{plan}-{time.strftime('%Y%m%d-%H%M%S')}.mcap"


def cmd_report(args: argparse.Namespace) -> int:
    from hil.log.report import format_report, read_report

    print(format_report(read_report(args.session)))
    if args.plot:
        from hil.log.plots import plot_session

        for path in plot_session(Path(args.session), Path(args.plot)):
            print(f"plot: {path}")
    return 0


def cmd_log_recover(args: argparse.Namespace) -> int:
    from hil.log.recover import format_recovery, recover

    src = Path(args.file)
    dst = Path(args.output) if args.output else src.with_suffix(".recovered.mcap")
    try:
        report = recover(src, dst, overwrite=args.force)
    except OSError as exc:
        raise ConfigError(f"{dst}: cannot write the recovered log: {exc}") from exc
    print(format_recovery(report))
    return 0


def cmd_scan(args: argparse.Namespace) -> int:
    from drivers.canopen.bus import open_bus
    from drivers.canopen.scan import format_scan, scan

    cabinet = _load(args, check_bus_load=False)
    nodes = _parse_nodes(args.nodes)
    bus = open_bus(cabinet.bus)
    try:
        found = scan(bus, nodes, timeout=args.timeout, listen=args.listen)
    finally:
        bus.shutdown()
    print(f"scan of {cabinet.bus.interface}:{cabinet.bus.channel}, nodes {args.nodes}:")
    print(format_scan(found))
    expected = set(cabinet.node_ids) if args.cabinet else set()
    missing = sorted(expected - {n.node_id for n in found})
    if missing:
        print(f"missing from the cabinet file: nodes {', '.join(map(str, missing))}")
        return EXIT_FAULT
    return 0


def cmd_doctor(args: argparse.Namespace) -> int:
    from drivers.canopen.bus import open_bus
    from drivers.canopen.doctor import doctor, format_doctor

    cabinet = _load(args, check_bus_load=False)
    bus = open_bus(cabinet.bus)
    try:
        reports = doctor(cabinet, bus, timeout=args.timeout)
    finally:
        bus.shutdown()
    print(f"doctor of {cabinet.source} on {cabinet.bus.interface}:{cabinet.bus.channel} "
          "(read over SDO; nothing written):")
    print(format_doctor(reports))
    unread = [r.axis.name for r in reports if r.error is not None]
    refused = [r.axis.name for r in reports if r.refused]
    if unread:
        print(f"not read: axes {', '.join(unread)}")
    if refused:
        print(f"not ready: the commissioning of axes {', '.join(refused)} is refused (above)")
    return EXIT_FAULT if unread or refused else 0


def _address(text: str, what: str, *, port_required: bool) -> tuple[str, int | None]:
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = text, ""
    try:
        number = int(port) if port else None
    except ValueError:
        raise ConfigError(f"{what} {text!r}: use HOST:PORT, e.g. 127.0.0.1:5555") from None
    if (number is None and port_required) or (number is not None and not 0 <= number < 65536):
        raise ConfigError(f"{what} {text!r}: needs a port 0..65535 (HOST:PORT)")
    return host, number


def _tracker_address(text: str) -> tuple[str, int]:
    host, port = _address(text, "--tracker", port_required=True)
    assert port is not None
    return host, port


def cmd_tracker_listen(args: argparse.Namespace) -> int:
    from drivers.tracker.receiver import UdpTrackerSource
    from hil.tracker_listen import listen

    bind = _address(args.bind, "--bind", port_required=True)
    source = _address(args.source, "--source", port_required=False)
    with UdpTrackerSource(bind=(bind[0], bind[1] or 0), source=source,
                          sender_id=args.sender_id) as tracker:
        host, port = tracker.address
        print(f"hil tracker listen: {host}:{port}, accepting {args.source}, "
              f"{args.seconds:g} s", flush=True)
        total = listen(tracker, seconds=args.seconds, say=lambda s: print(s, flush=True))
    if not total.samples:
        print("hil tracker listen: no valid datagram arrived", file=sys.stderr)
        return EXIT_FAULT
    return 0


def cmd_tracker_register(args: argparse.Namespace) -> int:
    from hil.embedded import EmbeddedRig
    from hil.registration import RegistrationError
    from hil.rig import ExternalRig, Rig
    from hil.tracker_register import (
        RegisterOptions,
        prepare_registration,
        report_lines,
        run_registration,
    )

    cabinet = _load(args)
    listen = _address(args.tracker_listen, "--tracker-listen", port_required=True)
    if args.external and args.profile:
        raise ConfigError("--profile is the plant of the embedded cabinet: drop it with "
                          "--external")
    if args.max_residual_um is not None and not args.max_residual_um > 0:
        raise ConfigError(f"--max-residual-um {args.max_residual_um:g}: must be > 0 (µm)")
    options = RegisterOptions(
        poses=args.poses, out=Path(args.out),
        max_residual=None if args.max_residual_um is None else args.max_residual_um * 1e-6)

    def say(text: str) -> None:
        print(text, flush=True)

    realtime = _run_clock(args) == "realtime"
    try:
        prepared = prepare_registration(cabinet, options, say=say)
        bind = (listen[0], listen[1] or 0)
        rig: Rig
        if args.external:  # every check is behind us: ask, then build the master
            confirm("hil tracker register --external", prepared.cabinet, prepared.motion(),
                    realtime=realtime, yes=args.yes, interactive=_stdin_is_terminal())
            rig = ExternalRig(prepared.cabinet, bind, realtime=realtime)
        else:
            say("hil tracker register on the embedded cabinet:")
            for line in prepared.motion():
                say(f"  {line}")
            rig = EmbeddedRig.for_registration(prepared, profile=args.profile, seed=args.seed,
                                               realtime=realtime, listen=bind)
        say(f"pose set: {len(prepared.poses)} poses ({prepared.source}), condition number "
            f"{prepared.condition:.2f}")
        result = run_registration(prepared, rig)
    except RegistrationError as exc:
        print(f"hil tracker register: refused: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    for line in report_lines(result, prepared.robot.joint_names):
        print(line)
    print(f"registration written: {options.out}")
    return 0


def _parse_nodes(text: str) -> list[int]:
    nodes: set[int] = set()
    try:
        for part in text.split(","):
            lo, _, hi = part.partition("-")
            nodes.update(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        raise ConfigError(f"--nodes {text!r}: use e.g. 1-127 or 1,2,5-8") from None
    if not nodes or min(nodes) < 1 or max(nodes) > 127:
        raise ConfigError(f"--nodes {text!r}: node ids are 1..127")
    return sorted(nodes)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil",
        description="hil-bridge: a hardware-in-the-loop bridge for industrial robots. A CANopen "
                    "(CiA 301/402) master drives servo drives over python-can; a virtual cabinet "
                    "of CiA 402 drives stands in for the real one in tests and on a laptop.",
        epilog="Start here: 'hil demo' runs the built-in virtual cabinet in-process, enables six "
               "drives and moves them. 'hil bus-load' shows whether a cabinet fits its bus.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log protocol steps")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("demo", help="enable every drive of a cabinet, move every axis, stop",
                       description="Bring up a cabinet (reset, identify, commission over SDO), "
                       "enable all drives through the CiA 402 state machine, move each axis by "
                       "AMPLITUDE rad and back in its mode (CSP/CSV/CST), disable. Embedded by "
                       "default: the virtual cabinet runs in this process, lock-step. With "
                       "--external the demo says what it will move (cabinet, nodes, motion) and "
                       "asks before anything is sent; --yes answers for scripts.")
    _cabinet_arg(p)
    p.add_argument("--seconds", type=float, default=2.0, help="motion time, s (default 2)")
    p.add_argument("--amplitude", type=float, default=0.1, help="motion per axis, rad (0.1)")
    p.add_argument("--external", action="store_true",
                   help="connect to a running cabinet (e.g. 'hil sim-target' or a real one) on "
                        "the cabinet file's bus instead of embedding one; paced on the wall "
                        "clock, after a confirmation")
    p.add_argument("--clock", choices=("lockstep", "realtime"),
                   help="'realtime' paces SYNC on the wall clock (always the default with "
                        "--external: what real drives and 'hil sim-target --clock wall' "
                        "expect); 'lockstep' runs in virtual time as fast as possible (default "
                        "embedded; with --external only on request, against 'hil sim-target "
                        "--clock sync': the master refuses it against drives that do not "
                        "declare themselves SYNC-clocked virtual drives)")
    p.add_argument("--yes", "-y", action="store_true",
                   help="confirm the motion of an external cabinet beforehand (scripts; "
                        "without it and without a terminal to ask on, the demo refuses, exit "
                        "status 2); the embedded cabinet is never asked about")
    p.add_argument("--tracker", metavar="HOST:PORT",
                   help="embedded cabinet: also run the virtual laser tracker on the plant's "
                        "true TCP, sending wire format v1 to HOST:PORT (loopback only)")
    p.add_argument("--reset-faults", action="store_true",
                   help="reset drives found in FAULT before enabling (default: refuse and "
                        "report the fault with its error code)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("run", help="a learning session: path, cascade and online path ILC",
                       description="Run a trial plan: the path, the computed-torque cascade "
                       "and the online path ILC of the paper, over CANopen. With no arguments: "
                       "Experiment 1 of the paper (7 trials, λ̇ 0.1 then 0.12 trials/s, ILC "
                       "off in trial 5) on the embedded virtual cabinet (paper plant, virtual "
                       "tracker on loopback, lock-step), after the static joint-offset "
                       "calibration; prints progress per trial and the per-trial table "
                       "(Table II columns) measured on the plant's true TCP. A session first "
                       "moves the arm to the path's start (a joint move at most 0.25 rad/s; none "
                       "if it is there). With --external it says what it will move (cabinet, "
                       "nodes, the move to the start, the calibration, the trials and their "
                       "speeds) and asks before anything is sent; --yes answers for scripts.",
                       epilog="Examples: 'hil run --log learned.mcap' then 'hil run --plan "
                       "experiment2 --ilc-table learned.mcap' (the paper's Experiment 2, on the "
                       "last table of that session; --table-out FILE.npz / --ilc-table FILE.npz "
                       "work the same with a table file). A real cabinet: 'hil run "
                       "--external --cabinet rig.toml --tracker-listen 0.0.0.0:5555' (the bus "
                       "budget and the cabinet's robot are checked first, then you are asked). "
                       "'hil report FILE.mcap' reads a log back. "
                       "Ctrl-C ramps λ̇ down and stops the drives; a second Ctrl-C quick-stops. "
                       "Exit status: 0 done, 1 stopped by the supervisor or a fault (the reason "
                       "is printed), 2 bad configuration, 3 bus error, 130 interrupted.")
    _cabinet_arg(p)
    p.add_argument("--plan", default="experiment1",
                   help="the trial plan (the trials, speeds, ILC and calibration; not the "
                        "joint reference, not 'hil plan'): a shipped name (experiment1, "
                        "experiment2) or a plan file (TOML, see hil/experiment.py); default "
                        "experiment1")
    p.add_argument("--trials", type=int, default=0, help="run only the first N trials")
    p.add_argument("--profile", help="plant profile of the embedded cabinet: paper (default "
                   "of sim.toml), rigid, or a profile file")
    p.add_argument("--seed", type=int, default=1, help="seed of the virtual tracker (default 1)")
    p.add_argument("--ilc-table", metavar="FILE", help="start from this learned table: a "
                   ".npz from --table-out, or a session log (.mcap: its last table); it must "
                   "match the path, N and the joints")
    p.add_argument("--table-out", metavar="FILE", help="write the learned table here after "
                   "every learning trial (atomically)")
    _external_args(p)
    p.add_argument("--clock", choices=("lockstep", "realtime"),
                   help="'realtime' paces SYNC on the wall clock with absolute deadlines and "
                        "counts overruns (always the default with --external); 'lockstep' runs "
                        "in virtual time as fast as the CPU allows (default embedded; with "
                        "--external only on request, against 'hil sim-target --clock sync': the "
                        "master refuses it against drives that do not declare themselves "
                        "SYNC-clocked virtual drives)")
    p.add_argument("--realtime", action="store_true",
                   help="the same as --clock realtime")
    p.add_argument("--yes", "-y", action="store_true",
                   help="confirm the motion of an external cabinet beforehand (scripts; "
                        "without it and without a terminal to ask on, the session refuses, "
                        "exit status 2); the embedded cabinet is never asked about")
    p.add_argument("--log", metavar="FILE", help="session log (MCAP; open it in Foxglove or "
                   "read it with the mcap reader); default sessions/PLAN-DATE-TIME.mcap")
    p.add_argument("--no-log", action="store_true", help="write no session log")
    p.add_argument("--live", nargs="?", const="127.0.0.1:8765", metavar="HOST:PORT",
                   help="also serve the session's topics live on Foxglove's WebSocket protocol "
                        "(from the logger process: the control cycle does not wait for it); "
                        "default 127.0.0.1:8765; open ws://HOST:PORT in Foxglove")
    p.add_argument("--fault", action="append", metavar="KIND@WHEN[,KEY=VALUE...]",
                   help="inject a fault into the embedded cabinet or tracker (repeatable; a "
                        "plan's [[fault]] tables do the same). WHEN: simulated seconds "
                        "('12.5s') or TRIAL:LAM, the path position in a trial ('1:0.5'). "
                        "Kinds: tpdo_loss, tpdo_late, node_death, heartbeat_loss, drive_fault, "
                        "sync_loss, "
                        "corrupt_frame, nmt_change, beam_break, noise_burst, outliers, frozen, "
                        "clock_jump, malformed, foreign, flood, collision, divergence; their "
                        "keys in sim_target/fault_spec.py. E.g. 'drive_fault@1:0.5,node=3,"
                        "code=0x8611' or 'beam_break@1:0.3,duration_s=0.5'")
    p.add_argument("--recover", type=int, default=0, metavar="N",
                   help="after a stop by the supervisor (a fault, a following error): "
                        "recommission and re-enable the drives, move back to the path's start "
                        "and go on with the next trial, up to N times (default 0: a stop ends "
                        "the session). Only after a confirmed quick stop (every drive took it, "
                        "every joint at rest): a node that cannot confirm it (a dead one) is "
                        "never reset, and the session ends. Ctrl-C is never recovered from")
    p.add_argument("--placement", choices=("controller", "drive"), default="controller",
                   help="where the cascade (4)-(9) is closed: 'controller' (drives in CST, "
                        "Fig. 2 of the paper; default) or 'drive' (drives in CSP with velocity "
                        "and torque offsets, the ILC shifts the setpoint to q_r + u)")
    p.add_argument("--registration", metavar="FILE",
                   help="the tracker's registration (from 'hil tracker register'): what the "
                        "tracker measures is mapped into the robot's base through it, and it "
                        "is attached to the log. Needed with --external; embedded, the cell's "
                        "is taken from the cache ($HIL_CACHE_DIR, else ~/.cache/hil-bridge), "
                        "measured there first (~35 s simulated) when it is not")
    p.add_argument("--registration-max-age-days", type=float, default=7.0, metavar="DAYS",
                   help="warn when the registration is older (default 7 days)")
    p.add_argument("--registration-check-mm", type=float, default=1.0, metavar="MM",
                   help="before the first trial, at rest at the calibration pose, stop when "
                        "the tracker sees the TCP farther than MM from where the registration "
                        "puts it (or 3x the registration's largest residual, if more; "
                        "default 1 mm): a tracker or a robot that was moved")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("report", help="the per-trial table of a session log",
                       description="Read a session log (MCAP, from hil run) and print its "
                       "per-trial table with the columns of Tables II/III (on the plant's true "
                       "TCP in simulated sessions), and next to it the tracker's own view of "
                       "each trial. Reads only the file.")
    p.add_argument("session", metavar="SESSION.mcap", help="the session log")
    p.add_argument("--plot", metavar="OUT.png", help="also draw the paper's views: position "
                   "error, ILC input and path speed over time with the trials shaded (Fig. 5/7) "
                   "into OUT.png, and the path with its deviation amplified 50x (Fig. 4) into "
                   "OUT_3d.png")
    p.set_defaults(func=cmd_report)

    logs = sub.add_parser("log", help="session-log tools").add_subparsers(
        dest="log_command", required=True, metavar="COMMAND")
    p = logs.add_parser("recover", help="rewrite a damaged session log as a complete one",
                        description="Read what is recoverable of a session log whose logger "
                        "was killed or lost power (no footer; the public reader only streams "
                        "such a file and its time-ordered read returns nothing), stopping at "
                        "the first cut or corrupt record, and write a complete, indexed MCAP "
                        "file with every schema, channel, message, metadata record and "
                        "attachment before it. Says how much was lost. The input is only read.")
    p.add_argument("file", metavar="FILE.mcap", help="the damaged log")
    p.add_argument("-o", "--output", metavar="OUT.mcap",
                   help="where to write (default FILE.recovered.mcap next to it)")
    p.add_argument("--force", action="store_true", help="overwrite OUT.mcap if it exists")
    p.set_defaults(func=cmd_log_recover)

    p = sub.add_parser("sim-target", help="run a virtual drive cabinet on a CAN bus",
                       description="Serve a virtual cabinet of CiA 402 drives (one per [[axis]] "
                       "of the cabinet file) on any python-can interface until SIGINT/SIGTERM. "
                       "Example on a private udp_multicast bus: hil sim-target --interface "
                       "udp_multicast --channel 239.74.163.2")
    _cabinet_arg(p)
    p.add_argument("--clock", choices=("wall", "sync"), default="wall",
                   help="supervision clock: 'wall' like real drives (heartbeats while idle, "
                        "faults on SYNC loss), 'sync' virtual time from SYNC for a lock-step "
                        "master (default wall)")
    p.add_argument("--tracker", metavar="HOST:PORT",
                   help="also run a virtual laser tracker on the plant's true TCP, sending "
                        "wire format v1 to HOST:PORT (loopback only); needs a MuJoCo plant")
    p.add_argument("--tracker-seed", type=int, default=1, help="seed of the virtual tracker")
    p.add_argument("--status-every", type=float, default=0.0, metavar="S",
                   help="print drive states every S seconds (default: never)")
    p.set_defaults(func=cmd_sim_target)

    p = sub.add_parser("bus-load", help="print a cabinet's bus budget per cycle",
                       description="Bits per cycle of every cyclic frame with worst-case bit "
                       "stuffing (classic and FD), time per frame and in total, against the "
                       "cabinet's load limit. Exit status 2 if the cabinet is over its limit.")
    _cabinet_arg(p)
    p.add_argument("config", nargs="?", metavar="CONFIG", help="cabinet file (same as --cabinet)")
    p.set_defaults(func=cmd_bus_load)

    p = sub.add_parser("plan", help="print the commissioning writes (each SDO write and why)",
                       description="The commissioning writes (not the trial plan of 'hil run "
                       "--plan'): every object the master writes to each drive when it "
                       "commissions the cabinet, with the reason. Nothing is sent.")
    _cabinet_arg(p)
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("scan", help="list the nodes on a bus (read-only)",
                       description="Ask every node id for 0x1000 (device type) over SDO, then "
                       "read 0x1018 (identity) and 0x1008; NMT state from heartbeats or node "
                       "guarding. Writes nothing. With --cabinet, reports configured nodes that "
                       "did not answer (exit status 1).")
    _cabinet_arg(p)
    p.add_argument("--nodes", default="1-127", help="node ids to ask, e.g. 1-6 or 1,3,5 "
                   "(default 1-127)")
    p.add_argument("--timeout", type=float, default=0.3, help="SDO answer timeout, s (0.3)")
    p.add_argument("--listen", type=float, default=0.5,
                   help="time to listen for heartbeats, s (0.5)")
    p.set_defaults(func=cmd_scan)

    p = sub.add_parser("doctor", help="the bring-up report of a cabinet's drives (read-only)",
                       description="Read each drive of the cabinet over SDO and print: its "
                       "identity (0x1018) and modes (0x6502), set against its EDS and the "
                       "cabinet file; its units from its factor group, and where they come "
                       "from; its PDO mappings as it holds them now; its heartbeat, guarding "
                       "and SYNC set-up; its error register and error history (0x1003); and "
                       "the commissioning 'hil run' would do for it, with every object it "
                       "would skip and why. No NMT command, no SDO download, no PDO: safe on "
                       "a live cabinet. Exit status 1 if a drive could not be read or its "
                       "commissioning would be refused, 2 if the cabinet file is refused.")
    _cabinet_arg(p)
    p.add_argument("--timeout", type=float, default=0.5, help="SDO answer timeout, s (0.5)")
    p.set_defaults(func=cmd_doctor)

    tracker = sub.add_parser("tracker", help="laser tracker tools").add_subparsers(
        dest="tracker_command", required=True, metavar="COMMAND")
    p = tracker.add_parser("listen", help="show a live tracker stream's rate, latency, drops "
                           "and validity", description="Receive the tracker's UDP stream "
                           "(wire format v1 of the README) and print, once per second, the "
                           "sample rate on the tracker's timestamps, datagrams/s, valid and "
                           "beam-broken shares, the arrival-minus-timestamp spread, losses and "
                           "every rejection. Exit status 1 if nothing valid arrived.")
    p.add_argument("--bind", default="127.0.0.1:5555",
                   help="local HOST:PORT to receive on (default 127.0.0.1:5555)")
    p.add_argument("--source", default="127.0.0.1",
                   help="accept datagrams only from HOST[:PORT] (default 127.0.0.1, any port)")
    p.add_argument("--sender-id", type=int, default=None, help="accept only this sender id")
    p.add_argument("--seconds", type=float, default=10.0, help="how long to listen (10 s)")
    p.set_defaults(func=cmd_tracker_listen)

    p = tracker.add_parser("register", help="register the tracker to the robot's base: move "
                           "through poses, average the tracker at rest, solve, write the file",
                           description="Move the arm slowly through a set of joint poses (the "
                           "session's joint move, at most 0.25 rad/s per joint), wait at each "
                           "until every joint is at rest, average the tracker's raw samples "
                           "there, then quick-stop and disable the arm and solve, by least "
                           "squares on the nominal kinematics, for the tracker ← base transform "
                           "and the reflector's offset from the TCP. Prints the residual per "
                           "pose (µm), their RMS and max, the condition number and the 1-σ of "
                           "each parameter, and writes the registration file (date, the "
                           "tracker's sender id, the poses). Embedded by default (the virtual "
                           "tracker where the plant profile's [tracker] table puts it); with "
                           "--external it says what it will move and asks before anything is "
                           "sent; --yes answers for scripts.",
                           epilog="A pose file (--poses): unit = \"deg\" (or \"rad\") and "
                           "poses = [[j1, j2, j3, j4, j5, j6], ...], visited in that order. "
                           "Refusals (a pose the tracker did not see, too few poses, a badly "
                           "conditioned set, a residual over --max-residual-um, an arm not at "
                           "rest) name the pose and the number. Exit status: 0 written, 1 a "
                           "fault or a stop, 2 a refusal or bad configuration, 3 bus error. "
                           "Design notes: docs/tracker-registration.md.")
    _cabinet_arg(p)
    p.add_argument("--poses", metavar="SET|FILE", default="default",
                   help="the poses: 'default' (12 over the workspace, ~290 s of moves), "
                   "'compact' (8 in front of the robot, ~19 s; what an embedded session's "
                   "registration uses) or a pose file (TOML, see below)")
    p.add_argument("--out", "-o", default="registration.toml", metavar="FILE",
                   help="the registration file to write (default registration.toml)")
    p.add_argument("--max-residual-um", type=float, metavar="UM",
                   help="refuse when a pose's residual exceeds UM µm (default: no bound)")
    _external_args(p)
    p.add_argument("--profile", help="plant profile of the embedded cabinet (its [tracker] "
                   "table places the virtual tracker): paper, rigid, or a profile file")
    p.add_argument("--seed", type=int, default=1, help="seed of the virtual tracker (default 1)")
    p.add_argument("--clock", choices=("lockstep", "realtime"),
                   help="as for 'hil run': realtime is the default with --external, lockstep "
                        "embedded")
    p.add_argument("--realtime", action="store_true", help="the same as --clock realtime")
    p.add_argument("--yes", "-y", action="store_true",
                   help="confirm the motion of an external cabinet beforehand (scripts); the "
                        "embedded cabinet is never asked about")
    p.set_defaults(func=cmd_tracker_register)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "config", None):
        args.cabinet = args.config
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except NotConfirmed as exc:
        print(f"hil: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except ConfigError as exc:
        print(f"hil: configuration error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except BusError as exc:
        print(f"hil: bus error: {exc}", file=sys.stderr)
        return EXIT_BUS
    except DriveError as exc:
        print(f"hil: drive fault: {exc}", file=sys.stderr)
        return EXIT_FAULT
    except HilError as exc:
        print(f"hil: {exc}", file=sys.stderr)
        return EXIT_FAULT


if __name__ == "__main__":
    sys.exit(main())
