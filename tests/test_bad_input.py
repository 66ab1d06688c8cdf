"""Bad input on the master side: counted and dropped, or a clear error naming the cause."""

from __future__ import annotations

import contextlib
import gc
import io
import json
import os
import subprocess
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from can.interfaces.virtual import channels as virtual_channels

from drivers.canopen import emcy
from drivers.canopen.cia402 import State
from drivers.canopen.datatypes import DataType
from drivers.canopen.drive_proxy import ProxyStatus
from drivers.canopen.sdo import SdoAbortError, SdoClient, SdoTimeoutError
from drivers.errors import ConfigError, DriveTimeoutError
from hil.cli import EXIT_CONFIG, builtin_cabinet, main
from hil.ilc import IlcConfig, PathIlc
from hil.ilc_table import table_bytes
from hil.path import default_path_file, load_path
from sim_target.profile import PROFILE_DIR
from tests.conftest import Session, close_session, make_cabinet, open_session


def _injector(session: Session) -> can.BusABC:
    return can.Bus(interface="virtual", channel=session.cabinet.bus.channel,
                   receive_own_messages=False)


def test_wrong_length_tpdo_is_counted_dropped_and_reported(session: Session) -> None:
    m = session.master
    m.enable_all()
    assert m.network is not None and m.exchange is not None
    m.network.drain_events()
    bad = _injector(session)
    try:
        m.collect()
        bad.send(can.Message(arbitration_id=0x181, data=bytes(5), is_fd=True,
                             is_extended_id=False))
        m.send()
        report = m.collect()
        m.send()
    finally:
        bad.shutdown()
    assert m.network.counters.malformed == 1
    assert m.network.counters.by_cob_id == {0x181: 1}
    assert any(e.kind == "malformed" and "0x181" in e.text and "expected 12" in e.text
               for e in report.events)
    assert report.faults == []  # a malformed frame alone is no fault
    assert m.proxies[0].status == ProxyStatus.DONE


def test_frames_from_unknown_nodes_and_ids_are_counted(session: Session) -> None:
    m = session.master
    assert m.network is not None
    bad = _injector(session)
    try:
        bad.send(can.Message(arbitration_id=0x72A, data=b"\x05", is_extended_id=False))
        bad.send(can.Message(arbitration_id=0x0AA, data=bytes(8), is_extended_id=False))
        bad.send(can.Message(arbitration_id=0x7E5, data=b"\x00", is_extended_id=False))  # LSS
        bad.send(can.Message(arbitration_id=0x12345, data=b"", is_extended_id=True))
        bad.send(can.Message(arbitration_id=0x702, data=b"\x05\x00", is_extended_id=False))
        m.network.poll(0.2)
    finally:
        bad.shutdown()
    c = m.network.counters
    assert c.unknown_node == 2
    assert c.unknown_cob_id == 2
    assert c.malformed == 1  # 2-byte heartbeat of a configured node


def test_sdo_abort_names_code_and_meaning(session: Session) -> None:
    with pytest.raises(SdoAbortError) as info:
        session.master.sdo[1].read(0x5FFF, 0, DataType.UNSIGNED32)
    err = info.value
    assert err.code == 0x06020000 and err.node_id == 1
    assert "object does not exist in the object dictionary" in str(err)
    assert "0x5FFF:00" in str(err)


def test_sdo_timeout_names_the_node_and_aborts(session: Session) -> None:
    assert session.master.network is not None
    client = SdoClient(9, session.master.network, timeout=0.05)
    session.sniffed()
    with pytest.raises(SdoTimeoutError) as info:
        client.read(0x1000, 0, DataType.UNSIGNED32)
    assert "node 9" in str(info.value) and "0x1000:00" in str(info.value)
    sent = [m for m in session.sniffed() if m.arbitration_id == 0x609]
    assert [bytes(m.data)[0] for m in sent] == [0x40, 0x80]  # request, then abort
    assert bytes(sent[1].data)[4:] == (0x05040000).to_bytes(4, "little")


def test_missing_node_fails_configure_naming_it() -> None:
    cabinet = make_cabinet(2, extra={"timeouts": {"boot": 0.3}})
    sim_cabinet = make_cabinet(1, channel=cabinet.bus.channel)  # only node 1 exists
    from drivers.canopen.master import Master
    from sim_target.cabinet import VirtualCabinet

    with VirtualCabinet(sim_cabinet, clock="sync"):
        master = Master(cabinet)
        try:
            with pytest.raises(DriveTimeoutError) as info:
                master.configure()
        finally:
            master.shutdown()
    assert "J2 (node 2)" in str(info.value) and "boot-up" in str(info.value)


def test_emcy_during_motion_reaches_the_proxy_with_its_meaning(session: Session) -> None:
    m = session.master
    m.enable_all()
    q0 = m.positions()
    session.sim.inject(lambda c: c.drives[1].raise_fault(0x2310, "over-current"))
    faults = []
    for k in range(200):
        report = m.collect()
        faults += report.faults
        m.set_targets([q0[0] + 1e-4 * k, q0[1]])
        m.send()
        if faults:
            break
    assert len(faults) == 1
    text = str(faults[0])
    assert faults[0].node_id == 2
    assert "0x2310" in text and "continuous over-current" in text
    assert m.network is not None and m.network.last_emcy[2].code == 0x2310
    assert m.proxies[1].status == ProxyStatus.FAULT
    assert m.proxies[0].status == ProxyStatus.DONE  # the other axis is untouched by the proxy
    assert session.sim.drives[1].state in (State.FAULT_REACTION_ACTIVE, State.FAULT)


def test_emcy_error_register_is_decoded() -> None:
    message = emcy.decode(3, emcy.encode(0x3210, 0x05))
    assert message.meaning == "DC link over-voltage"
    assert "generic, voltage" in str(message)


def test_receive_filters_pass_only_the_cabinets_frames() -> None:
    from dataclasses import replace

    cabinet = make_cabinet(1)
    cabinet = replace(cabinet, bus=replace(cabinet.bus, filter=True))
    s = open_session(cabinet)
    try:
        m = s.master
        m.enable_all()
        bad = _injector(s)
        try:
            bad.send(can.Message(arbitration_id=0x72A, data=b"\x05", is_extended_id=False))
            bad.send(can.Message(arbitration_id=0x0AA, data=bytes(8), is_extended_id=False))
        finally:
            bad.shutdown()
        for _ in range(10):
            m.collect()
            m.send()
        assert m.network is not None and m.network.counters.unknown_node == 0
        assert m.exchange is not None and m.exchange.missing_total == 0
    finally:
        close_session(s)


# -- bad files: refused before anything starts --------------------------------------------------
#
# Every file a user hands ``hil run`` — the cabinet, its EDS, the plan, the path it names, the
# plant profile, the ILC table (.npz or a session's .mcap) — is broken once per class of error.
# Each must be refused with exit status 2 and a message that names the file, the key and what
# is allowed, and nothing may be left behind: no log file, no logger process, no thread, no
# open CAN bus, no open file or socket.

SIM_CABINET = builtin_cabinet().read_text()
DEFAULT_PATH = default_path_file().read_text()
PAPER_PROFILE = (PROFILE_DIR / "paper.toml").read_text()
SHIPPED_EDS = Path(make_cabinet(1).eds_path(make_cabinet(1).axes[0])).read_text()
PLAN = 'name = "bad-input"\nilc_table = "optional"\n[[trial]]\nspeed = 0.1\n'


def _edit(text: str, old: str, new: str) -> str:
    assert text.count(old) >= 1, f"the edit needs {old!r} in the file"
    return text.replace(old, new, 1)


def _section(eds: str, name: str) -> tuple[int, int]:
    """Start and end of the EDS section [name] (up to the next section)."""
    start = eds.index(f"[{name}]\n")
    end = eds.find("\n[", start + 1)
    return start, end + 1


def _eds_edit(name: str, old: str, new: str) -> str:
    """The shipped EDS with ``old`` replaced by ``new`` inside section [name] only."""
    start, end = _section(SHIPPED_EDS, name)
    return SHIPPED_EDS[:start] + _edit(SHIPPED_EDS[start:end], old, new) + SHIPPED_EDS[end:]


def _eds_without(name: str) -> str:
    start, end = _section(SHIPPED_EDS, name)
    return SHIPPED_EDS[:start] + SHIPPED_EDS[end:]


def _npz(**arrays: Any) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def _npz_single(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def _table(*, meta: dict[str, Any] | None = None, shape: tuple[int, int] = (10_000, 6),
           u: np.ndarray | None = None, alpha: Any = None, **extra: Any) -> bytes:
    """The .npz of a table for the default path (as ``save_table`` writes), with changes."""
    written = table_bytes(PathIlc(IlcConfig(n_intervals=10_000, n_joints=6)),
                          {"path_hash": load_path().digest})
    with np.load(io.BytesIO(written)) as data:
        text = json.loads(str(data["metadata"]))
    text.update(meta or {})
    return _npz(alpha=np.zeros(shape) if alpha is None else alpha,
                u=np.zeros(shape) if u is None else u, metadata=np.array(json.dumps(text)),
                **extra)


class _Unpickled:
    """An object whose unpickling leaves a mark: creates the file ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (Path.touch, (self.marker,))


def _mcap(path: Path, attachments: list[tuple[str, bytes]]) -> None:
    """A session log holding only ``attachments`` (name, bytes)."""
    from mcap.writer import Writer

    with path.open("wb") as fh:
        writer = Writer(fh)
        writer.start(profile="", library="tests")
        for k, (name, data) in enumerate(attachments):
            writer.add_attachment(k, k, name, "application/x-npz", data)
        writer.finish()


@dataclass
class Files:
    """A session's files in a folder of their own; each case breaks one of them."""

    folder: Path
    cabinet: Path
    plan: Path
    extra: list[str]  # further ``hil run`` arguments (--ilc-table, --profile)

    def write(self, name: str, content: str | bytes) -> Path:
        path = self.folder / name
        path.write_bytes(content.encode() if isinstance(content, str) else content)
        return path


@dataclass(frozen=True)
class Case:
    name: str
    setup: Callable[[Files], list[str]]  # breaks a file, returns what the message must hold

    def __str__(self) -> str:
        return self.name


def _cabinet(text: str) -> Callable[[Files], list[str]]:
    def setup(f: Files) -> list[str]:
        f.write("cabinet.toml", text)
        return [str(f.cabinet)]
    return setup


def _with_eds(eds: str, cabinet: str = SIM_CABINET) -> Callable[[Files], list[str]]:
    def setup(f: Files) -> list[str]:
        f.write("cabinet.toml", _edit(cabinet, "[defaults]\n", '[defaults]\neds = "d.eds"\n'))
        return [str(f.write("d.eds", eds))]
    return setup


def _plan(text: str) -> Callable[[Files], list[str]]:
    def setup(f: Files) -> list[str]:
        f.write("plan.toml", text)
        return [str(f.plan)]
    return setup


def _path(text: str) -> Callable[[Files], list[str]]:
    def setup(f: Files) -> list[str]:
        f.write("plan.toml", 'path = "path.toml"\n' + PLAN)
        return [str(f.write("path.toml", text))]
    return setup


def _ilc_table(name: str, content: bytes) -> Callable[[Files], list[str]]:
    def setup(f: Files) -> list[str]:
        f.extra = ["--ilc-table", str(f.write(name, content))]
        return [str(f.folder / name)]
    return setup


def _session_log(attachments: list[tuple[str, bytes]], *,
                 last: str = "") -> Callable[[Files], list[str]]:
    def setup(f: Files) -> list[str]:
        log = f.folder / "learned.mcap"
        _mcap(log, attachments)
        f.extra = ["--ilc-table", str(log)]
        return [f"{log}:{last}" if last else str(log)]
    return setup


def _missing(option: str, name: str) -> Callable[[Files], list[str]]:
    def setup(f: Files) -> list[str]:
        f.extra = [option, str(f.folder / name)]
        return [str(f.folder / name)]
    return setup


def _needles(setup: Callable[[Files], list[str]], *needles: str) -> Callable[[Files], list[str]]:
    return lambda f: [*setup(f), *needles]


def _pickled_table(f: Files) -> list[str]:
    marker = f.folder / "unpickled"
    f.extra = ["--ilc-table", str(f.write("pickled.npz", _table(
        alpha=np.array([_Unpickled(marker)], dtype=object))))]
    return [str(f.folder / "pickled.npz"), "alpha is a pickled object array",
            "never unpickled"]


def _pickled_attachment(f: Files) -> list[str]:
    marker = f.folder / "unpickled"
    log = f.folder / "learned.mcap"
    _mcap(log, [("ilc_table_trial0.npz",
                 _table(u=np.array([_Unpickled(marker)], dtype=object)))])
    f.extra = ["--ilc-table", str(log)]
    return [f"{log}:ilc_table_trial0.npz", "u is a pickled object array"]


def _missing_path(f: Files) -> list[str]:
    f.write("plan.toml", 'path = "nope.toml"\n' + PLAN)
    return [f"{f.folder / 'nope.toml'}: path file not found"]


_TRIAL = "[[trial]]\nspeed = 0.1\n"
_J1_EDS_LIMIT = _eds_edit("608Fsub1", "DefaultValue=1048576",
                          "DefaultValue=4096\nLowLimit=1\nHighLimit=4096")

CASES = [
    # the cabinet file
    Case("cabinet-syntax", _needles(_cabinet(SIM_CABINET + "\n[bus\n"), "not valid TOML",
                                    "at line")),
    Case("cabinet-unknown-key", _needles(
        _cabinet(_edit(SIM_CABINET, "[bus]\n", "[bus]\nspeed = 1\n")),
        "[bus]: unknown key 'speed'; allowed:", "bitrate", "cycle_time")),
    Case("cabinet-wrong-type", _needles(
        _cabinet(_edit(SIM_CABINET, "bitrate = 1_000_000", 'bitrate = "fast"')),
        "[bus]: bitrate must be an integer, got 'fast'")),
    Case("cabinet-out-of-range", _needles(
        _cabinet(_edit(SIM_CABINET, "node_id = 6", "node_id = 200")),
        "axis 6 (J6): node_id = 200 must be <= 127")),
    Case("cabinet-out-of-range-for-the-drive", _needles(
        _cabinet(_edit(SIM_CABINET, "node_id = 1\n", "node_id = 1\ncounts_per_rev = 8589934592\n")),
        "axis J1 (node 1): counts_per_rev", "0x608F:01", "8589934592",
        "allowed range 0..4294967295")),
    Case("cabinet-not-finite", _needles(
        _cabinet(_edit(SIM_CABINET, "velocity_limit = 3.8397", "velocity_limit = nan")),
        "axis 1 (J1): velocity_limit must be finite, got nan")),
    Case("cabinet-heartbeat-overflows-0x1016", _needles(
        _cabinet(SIM_CABINET + "\n[master]\ndrive_heartbeat_timeout = 70.0\n"),
        "[master] drive_heartbeat_timeout = 70.0 s", "1..65535 ms")),
    Case("cabinet-unknown-value", _needles(
        _cabinet(_edit(SIM_CABINET, 'rpdo_layout = "shared"', 'rpdo_layout = "star"')),
        "rpdo_layout = 'star'; allowed: 'per-axis', 'shared'")),
    Case("cabinet-options-override-the-bus", _needles(
        _cabinet(_edit(SIM_CABINET, "[bus]\n", '[bus]\noptions = { channel = "can1" }\n')),
        "[bus]: options.channel is not allowed", "set it in [bus]")),
    Case("cabinet-missing", _needles(_missing("--cabinet", "nope.toml"),
                                     "cabinet file not found")),
    # the EDS a cabinet names
    Case("eds-syntax", _needles(_with_eds(_edit(SHIPPED_EDS, "[607A]", "[607A")),
                                "cannot read EDS", "option 'ParameterName'", "[line")),
    Case("eds-unknown-object", _needles(_with_eds(_eds_without("607A")),
                                        "axis J1 RPDO: object 0x607A:00 is not in the drive's "
                                        "EDS")),
    Case("eds-unknown-data-type", _needles(
        _with_eds(_eds_edit("607A", "DataType=0x0004", "DataType=0x0099")),
        "object 0x607A:00 (Target position)", "an unknown DataType is read as DOMAIN")),
    # (a DefaultValue of the wrong type, or outside its limits, is a warning: `hil plan` lists
    # it, tests/test_drive_profile.py; it is refused only where the session relies on it)
    Case("eds-limit-refuses-a-cabinet-value", lambda f: [
        *_with_eds(_J1_EDS_LIMIT)(f), str(f.cabinet), "axis J1 (node 1): counts_per_rev",
        "0x608F:01", "= 1048576, outside its allowed range 1..4096"]),
    Case("eds-builtin-outside-the-package", _needles(
        _cabinet(_edit(SIM_CABINET, "[defaults]\n", '[defaults]\neds = "builtin:../../x"\n')),
        "eds = 'builtin:../../x'; allowed: a path to an EDS file, or builtin:hil_virtual_drive")),
    Case("eds-missing", lambda f: [
        *_cabinet(_edit(SIM_CABINET, "node_id = 2\n", 'node_id = 2\neds = "nope.eds"\n'))(f),
        "axis J2: eds file", f"{f.folder / 'nope.eds'} not found"]),
    # the plan
    Case("plan-syntax", _needles(_plan('name = "x\n' + _TRIAL), "not valid TOML")),
    Case("plan-unknown-key", _needles(_plan(PLAN + "sped = 0.1\n"),
                                      "trial 0: unknown key 'sped'; allowed: learning, output, "
                                      "speed")),
    Case("plan-wrong-type", _needles(_plan(PLAN + 'learning = "yes"\n'),
                                     "trial 0: learning must be true or false, got 'yes'")),
    Case("plan-out-of-range", _needles(_plan(_edit(PLAN, "speed = 0.1", "speed = 5.0")),
                                       "trial 0: speed must be a number in (0, 1], got 5.0")),
    Case("plan-ilc-wrong-type", _needles(_plan(_TRIAL + '[ilc]\nkp = "x"\n'),
                                         "[ilc]: kp must be a number or a list of numbers "
                                         "(one per joint), got 'x'")),
    Case("plan-ilc-out-of-range", _needles(_plan(_TRIAL + "[ilc]\nn_q = -1\n"),
                                           "[ilc]: ilc.n_q: must be >= 0, got -1")),
    Case("plan-path-value", _needles(_plan('path = "circle"\n' + _TRIAL),
                                     "path = 'circle'; allowed: 'default'", ".toml")),
    Case("plan-missing", _needles(_missing("--plan", "nope.toml"),
                                  "plan not found (shipped plans: experiment1, experiment2)")),
    # the path the plan names
    Case("path-syntax", _needles(_path(DEFAULT_PATH + "\n[[waypoint]\n"), "not valid TOML")),
    Case("path-unknown-key", _needles(
        _path(_edit(DEFAULT_PATH, "# 0: start\n", "# 0: start\nspeed = 1.0\n")),
        "waypoint[0]: unknown key 'speed'; allowed: orientation_deg, position, quaternion")),
    Case("path-wrong-type", _needles(_path(_edit(DEFAULT_PATH, "closed = true", 'closed = "yes"')),
                                     "closed must be true or false, got 'yes'")),
    Case("path-out-of-range", _needles(
        _path(_edit(DEFAULT_PATH, "orientation_deg = [0, 128, 5]",
                    "quaternion = [2.0, 0.0, 0.0, 0.0]")),
        "waypoint[0].quaternion must be a unit [w, x, y, z] (norm 2)")),
    Case("path-missing", _missing_path),
    # the ILC table (.npz)
    Case("table-syntax", _needles(_ilc_table("t.npz", b"not a table"), "unreadable")),
    Case("table-truncated", _needles(_ilc_table("t.npz", _table()[:200]), "unreadable")),
    Case("table-unknown-key", _needles(_ilc_table("t.npz", _table(extra=np.zeros(3))),
                                       "unknown array 'extra'", "alpha, metadata, u")),
    Case("table-missing-key", _needles(
        _ilc_table("t.npz", _npz(alpha=np.zeros((10_000, 6)), metadata=np.array("{}"))),
        "missing array 'u'", "alpha, metadata, u")),
    Case("table-single-array", _needles(_ilc_table("t.npy", _npz_single(np.zeros(3))),
                                        "not an .npz archive", "alpha, metadata, u")),
    Case("table-wrong-type", _needles(
        _ilc_table("t.npz", _npz(alpha=np.zeros((10_000, 6)), u=np.zeros((10_000, 6)),
                                 metadata=np.array("[1, 2]"))),
        "metadata must be a JSON object, got list")),
    Case("table-out-of-range", _needles(
        _ilc_table("t.npz", _table(u=np.full((10_000, 6), np.nan))),
        "u holds non-finite values (nan or inf)")),
    Case("table-wrong-path-digest", lambda f: [
        *_ilc_table("t.npz", _table(meta={"path_hash": "0" * 64}))(f),
        "incompatible path hash (path_hash)", "'" + "0" * 64 + "'",
        f"expected '{load_path().digest}'"]),
    Case("table-wrong-n", _needles(_ilc_table("t.npz", _table(meta={"n_intervals": 2000},
                                                              shape=(2000, 6))),
                                   "incompatible N (n_intervals): table has 2000, expected "
                                   "10000")),
    Case("table-wrong-shape", _needles(_ilc_table("t.npz", _table(shape=(100, 6))),
                                       "arrays (100, 6)/(100, 6) do not match the metadata "
                                       "(10000, 6)")),
    Case("table-wrong-format", _needles(_ilc_table("t.npz", _table(meta={"format": 2})),
                                        "format = 2; allowed: 1")),
    Case("table-pickled-object-array", _pickled_table),
    Case("table-missing", _needles(_missing("--ilc-table", "nope.npz"), "ILC table not found")),
    # a session log given as the table
    Case("log-syntax", _needles(_ilc_table("learned.mcap", b"\x89MCAP0\r\n garbage"),
                                "not a readable session log")),
    Case("log-without-table", _needles(_session_log([("notes.txt", b"x")]),
                                       "holds no ILC table", "ilc_table_trialN.npz")),
    Case("log-last-table-wrong-digest", _needles(
        _session_log([("ilc_table_trial0.npz", _table()),
                      ("ilc_table_trial1.npz", _table(meta={"path_hash": "0" * 64}))],
                     last="ilc_table_trial1.npz"),
        "incompatible path hash (path_hash)")),
    Case("log-table-wrong-shape", _needles(
        _session_log([("ilc_table_trial0.npz", _table(shape=(10_000, 5)))],
                     last="ilc_table_trial0.npz"),
        "do not match the metadata (10000, 6)")),
    Case("log-pickled-table", _pickled_attachment),
    Case("log-missing", _needles(_missing("--ilc-table", "nope.mcap"), "ILC table not found")),
]


def _children() -> set[int]:
    """Process ids of this process's children (Linux /proc)."""
    pids: set[int] = set()
    for task in Path("/proc/self/task").iterdir():
        with contextlib.suppress(OSError):
            pids.update(int(p) for p in (task / "children").read_text().split())
    return pids


@dataclass(frozen=True)
class Running:
    """What of a process can be left half-started: threads, children, CAN buses, files."""

    threads: frozenset[threading.Thread]
    children: frozenset[int]
    channels: frozenset[str]
    fds: frozenset[str]

    @staticmethod
    def now() -> Running:
        return Running(frozenset(t for t in threading.enumerate() if t.is_alive()),
                       frozenset(_children()), frozenset(map(str, virtual_channels)),
                       frozenset(os.listdir("/proc/self/fd")))


@pytest.fixture
def spawned(monkeypatch: pytest.MonkeyPatch) -> list[list[str]]:
    """The argument list of every process started (subprocess.Popen) while the test runs."""
    calls: list[list[str]] = []

    class Recording(subprocess.Popen):
        def __init__(self, args: Any, *rest: Any, **kwargs: Any) -> None:
            calls.append([str(a) for a in args] if isinstance(args, list | tuple) else [args])
            super().__init__(args, *rest, **kwargs)

    monkeypatch.setattr(subprocess, "Popen", Recording)
    return calls


@pytest.fixture
def files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Files:
    monkeypatch.chdir(tmp_path)  # a default sessions/ folder would appear here
    f = Files(tmp_path, tmp_path / "cabinet.toml", tmp_path / "plan.toml", [])
    f.write("cabinet.toml", SIM_CABINET)
    f.write("plan.toml", PLAN)
    return f


def _refused(argv: list[str], capsys: pytest.CaptureFixture[str],
             spawned: list[list[str]]) -> tuple[str, Running, Running]:
    """``hil ARGV``: exit status 2; returns stderr and what ran before and after."""
    before = Running.now()
    code = main(argv)
    gc.collect()  # a bus left open is closed by its __del__, which says so (see _unclosed)
    after = Running.now()
    out = capsys.readouterr()
    assert code == EXIT_CONFIG, (code, out.out, out.err)
    assert not any("hil.log.writer" in " ".join(args) for args in spawned), spawned
    return out.err, before, after


def _unclosed(caplog: pytest.LogCaptureFixture) -> list[str]:
    """python-can's warnings about buses that were garbage-collected, not shut down."""
    return [r.getMessage() for r in caplog.records if "not properly shut down" in r.getMessage()]


@pytest.mark.parametrize("case", CASES, ids=str)
def test_bad_files_are_refused_naming_file_key_and_values_before_anything_starts(
        case: Case, files: Files, capsys: pytest.CaptureFixture[str],
        caplog: pytest.LogCaptureFixture, spawned: list[list[str]]) -> None:
    needles = case.setup(files)
    log = files.folder / "session.mcap"
    err, before, after = _refused(
        ["run", "--cabinet", str(files.cabinet), "--plan", str(files.plan), "--log", str(log),
         *files.extra], capsys, spawned)
    assert err.startswith("hil: configuration error: ") and err.count("\n") == 1, err
    for needle in needles:
        assert needle in err, f"{needle!r} not in: {err}"
    assert not log.exists() and not (files.folder / "sessions").exists()
    assert not (files.folder / "unpickled").exists(), "a pickle in a table was loaded"
    assert after.threads <= before.threads, after.threads - before.threads
    assert after.children <= before.children, "a child process is left running"
    assert after.channels <= before.channels and not _unclosed(caplog), "a CAN bus was left open"
    assert after.fds <= before.fds, "a file or socket is left open"


PROFILE_CASES = [
    ("syntax", "kind = \n" + PAPER_PROFILE, ["not valid TOML"]),
    ("unknown-key", "elasticity = true\n" + PAPER_PROFILE,
     ["unknown key 'elasticity'; allowed:", "elastic", "seed"]),
    ("wrong-type", _edit(PAPER_PROFILE, "elastic = true", 'elastic = "yes"'),
     ["elastic must be true or false"]),
    ("out-of-range", _edit(PAPER_PROFILE, "seed = 20261214", "seed = -1"),
     ["seed must be an integer >= 0, got -1"]),
    ("out-of-range-per-joint", _edit(PAPER_PROFILE, "coulomb = [14.0", "coulomb = [-14.0"),
     ["[joints] coulomb[0] = -14.0 must be >= 0"]),
    ("unknown-value", _edit(PAPER_PROFILE, 'kind = "mujoco"', 'kind = "bullet"'),
     ["kind = 'bullet'; allowed: 'ideal', 'mujoco'"]),
]


@pytest.mark.parametrize(("name", "text", "needles"), PROFILE_CASES,
                         ids=[c[0] for c in PROFILE_CASES])
def test_bad_plant_profiles_are_refused_naming_file_and_key(
        name: str, text: str, needles: list[str], files: Files,
        capsys: pytest.CaptureFixture[str], spawned: list[list[str]]) -> None:
    profile = files.write("profile.toml", text)
    err, before, after = _refused(["run", "--cabinet", str(files.cabinet), "--plan",
                                   str(files.plan), "--no-log", "--profile", str(profile)],
                                  capsys, spawned)
    for needle in [str(profile), *needles]:
        assert needle in err, f"{needle!r} not in: {err}"
    assert after.threads <= before.threads, after.threads - before.threads
    assert after.children <= before.children
    assert after.fds <= before.fds, "a file or socket is left open"


def test_a_missing_plant_profile_is_refused_naming_the_builtin_ones(
        files: Files, capsys: pytest.CaptureFixture[str], spawned: list[list[str]]) -> None:
    missing = files.folder / "nope.toml"
    err, _, _ = _refused(["run", "--cabinet", str(files.cabinet), "--plan", str(files.plan),
                          "--no-log", "--profile", str(missing)], capsys, spawned)
    assert f"plant profile '{missing}': {missing} not found" in err
    assert "built-in profiles: ideal, rigid, paper" in err


def test_a_bad_plant_profile_starts_no_session_log(
        files: Files, capsys: pytest.CaptureFixture[str], spawned: list[list[str]]) -> None:
    profile = files.write("profile.toml", _edit(PAPER_PROFILE, "seed = 20261214", "seed = -1"))
    log = files.folder / "session.mcap"
    _refused(["run", "--cabinet", str(files.cabinet), "--plan", str(files.plan),
              "--log", str(log), "--profile", str(profile)], capsys, spawned)
    assert not log.exists(), "a session log was started for a session that never ran"


def test_a_bad_plant_profile_leaves_no_bus_open(
        files: Files, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture,
        spawned: list[list[str]]) -> None:
    profile = files.write("profile.toml", _edit(PAPER_PROFILE, "seed = 20261214", "seed = -1"))
    _, before, after = _refused(["run", "--cabinet", str(files.cabinet), "--plan",
                                 str(files.plan), "--no-log", "--profile", str(profile)],
                                capsys, spawned)
    assert after.channels <= before.channels and not _unclosed(caplog), "a CAN bus was left open"


def test_a_bad_commissioning_value_is_refused_before_the_bus_opens() -> None:
    """Built in code (no file check): the master refuses the value before it sends anything."""
    from drivers.canopen.master import Master

    cabinet = make_cabinet(2, axis={"counts_per_rev": 2**33})
    master = Master(cabinet)
    try:
        with pytest.raises(ConfigError) as info:
            master.configure()
    finally:
        master.shutdown()
    assert "counts_per_rev" in str(info.value) and "0..4294967295" in str(info.value)
    assert cabinet.bus.channel not in virtual_channels  # the bus was never opened
