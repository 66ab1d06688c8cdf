"""Security: no code runs from a user's file, the master talks only to its cabinet, scan reads.

- The source (hil/, drivers/, sim_target/) is parsed with ``ast``, so that strings and comments
  do not count: no pickle (or its relatives), no ``eval``/``exec``, no shell, no YAML loader
  that builds objects, every ``np.load`` with ``allow_pickle=False``.
- Tables: an object array in an .npz is refused without being unpickled.
- The master, on the wire: a sniffer (one more bus on the python-can ``virtual`` channel)
  records every frame of a bring-up, a few cycles and a shutdown, with a drive on the bus that
  the cabinet does not list. Every frame the master sends goes to a configured node, every
  RPDO is on a COB-ID of the layout, every SDO download writes an object of the commissioning
  list (``drivers/canopen/commissioning.py``), and all of that list is written.
- ``hil scan`` (the command, in-process) against the virtual cabinet: only SDO uploads and node
  guarding requests; no download, no RPDO, no NMT command, no SYNC.
"""

from __future__ import annotations

import ast
import io
import json
import math
import pickle
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.cabinet import CabinetConfig
from drivers.cabinet_file import load_cabinet
from drivers.canopen import cob, nmt
from drivers.canopen.bus import open_bus
from drivers.canopen.commissioning import commissioning_writes
from drivers.canopen.layout import axis_layouts, master_codecs
from drivers.canopen.master import Master
from drivers.errors import ConfigError
from hil.cli import builtin_cabinet, main
from hil.ilc import IlcConfig, PathIlc
from hil.ilc_table import load_table, table_bytes
from sim_target.cabinet import VirtualCabinet
from tests.conftest import make_cabinet, unique_channel
from tests.test_scan import check_read_only

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hil", "drivers", "sim_target")

# -- the source -------------------------------------------------------------------------------

#: Modules that turn bytes into objects by running code (or read such stores).
UNSAFE_MODULES = frozenset({"pickle", "_pickle", "cPickle", "cloudpickle", "dill", "shelve",
                            "marshal", "jsonpickle", "joblib"})
#: Builtins that run text as code.
UNSAFE_BUILTINS = frozenset({"eval", "exec"})
#: ``module.function`` calls that run a shell or unpickle.
UNSAFE_CALLS = frozenset({("os", "system"), ("os", "popen"), ("subprocess", "getoutput"),
                          ("subprocess", "getstatusoutput"), ("yaml", "unsafe_load"),
                          ("yaml", "full_load"), ("yaml", "unsafe_load_all"),
                          ("yaml", "full_load_all"), ("pd", "read_pickle"),
                          ("pandas", "read_pickle"), ("torch", "load"), ("builtins", "eval"),
                          ("builtins", "exec")})
SAFE_YAML_LOADERS = frozenset({"SafeLoader", "CSafeLoader", "BaseLoader", "CBaseLoader"})


def _dotted(node: ast.expr) -> tuple[str, ...]:
    """``a.b.c`` as ("a", "b", "c"); () for anything else."""
    parts: list[str] = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return ()
    return (node.id, *reversed(parts))


def _is_false(node: ast.expr) -> bool:
    return isinstance(node, ast.Constant) and node.value is False


def unsafe_constructs(source: str, filename: str = "<source>") -> list[str]:
    """Every unsafe construct in ``source`` as "file:line: what" (strings, comments and
    docstrings are not code and do not count)."""
    found: list[str] = []

    def flag(node: ast.AST, what: str) -> None:
        found.append(f"{filename}:{getattr(node, 'lineno', 0)}: {what}")

    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] in UNSAFE_MODULES:
                    flag(node, f"import {alias.name}")
        elif isinstance(node, ast.ImportFrom):
            module = (node.module or "").split(".")[0]
            if module in UNSAFE_MODULES:
                flag(node, f"from {node.module} import ...")
            if module in ("numpy", "yaml") and any(a.name == "load" for a in node.names):
                flag(node, f"from {node.module} import load (its calls escape the checks)")
        elif isinstance(node, ast.Call):
            name = _dotted(node.func)
            keywords = {k.arg: k.value for k in node.keywords if k.arg is not None}
            if len(name) == 1 and name[0] in UNSAFE_BUILTINS | {"__import__"}:
                flag(node, f"{name[0]}()")
            if name[-2:] in UNSAFE_CALLS:
                flag(node, f"{'.'.join(name)}()")
            if "shell" in keywords and not _is_false(keywords["shell"]):
                flag(node, "shell=True (or not literally False)")
            if "allow_pickle" in keywords and not _is_false(keywords["allow_pickle"]):
                flag(node, "allow_pickle not literally False")
            if name[-2:] in (("np", "load"), ("numpy", "load")) and "allow_pickle" not in keywords:
                flag(node, "np.load without allow_pickle=False")
            if name[-2:] in (("yaml", "load"), ("yaml", "load_all")):
                loader = keywords.get("Loader", node.args[1] if len(node.args) > 1 else None)
                if loader is None or (_dotted(loader) or ("",))[-1] not in SAFE_YAML_LOADERS:
                    flag(node, "yaml.load without a safe Loader")
    return found


def _sources() -> Iterator[Path]:
    for package in PACKAGES:
        yield from sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize(("snippet", "what"), [
    ("import pickle", "import pickle"),
    ("import shelve as s", "import shelve"),
    ("from pickle import loads", "from pickle import"),
    ("from numpy import load", "from numpy import load"),
    ("x = eval(text)", "eval()"),
    ("exec(code, {})", "exec()"),
    ("builtins.eval(text)", "builtins.eval()"),
    ("m = __import__(name)", "__import__()"),
    ("subprocess.run(cmd, shell=True)", "shell=True"),
    ("subprocess.run(cmd, shell=flag)", "shell=True"),
    ("os.system('ls')", "os.system()"),
    ("np.load(f, allow_pickle=True)", "allow_pickle not literally False"),
    ("numpy.load(f)", "np.load without allow_pickle=False"),
    ("np.lib.format.read_array(f, allow_pickle=True)", "allow_pickle not literally False"),
    ("yaml.load(text)", "yaml.load without a safe Loader"),
    ("yaml.load(text, Loader=yaml.Loader)", "yaml.load without a safe Loader"),
    ("yaml.unsafe_load(text)", "yaml.unsafe_load()"),
    ("pd.read_pickle(path)", "pd.read_pickle()"),
])
def test_the_checker_finds_each_unsafe_construct(snippet: str, what: str) -> None:
    found = unsafe_constructs(snippet)
    assert len(found) == 1 and what in found[0], found


def test_the_checker_ignores_strings_comments_and_safe_calls() -> None:
    source = '''
"""Docstring: no pickle, no eval(, no exec(, no shell=True, no allow_pickle=True."""
# import pickle; eval("1"); yaml.load(text)
message = "np.load(f, allow_pickle=True) and subprocess.run(c, shell=True)"
data = np.load(path, allow_pickle=False)
doc = yaml.load(text, Loader=yaml.SafeLoader)
doc = yaml.safe_load(text)
pattern = re.compile("eval")
model.eval()
subprocess.Popen([sys.executable, "-m", "x"], shell=False)
'''
    assert unsafe_constructs(source) == []


def test_no_pickle_eval_exec_or_shell_in_the_source() -> None:
    files = list(_sources())
    assert len(files) > 50, "the scan did not find the packages"
    found = [f for path in files
             for f in unsafe_constructs(path.read_text(), str(path.relative_to(ROOT)))]
    assert found == []


def test_every_np_load_refuses_pickles() -> None:
    """Every np.load (there is at least one: the ILC tables) passes allow_pickle=False."""
    calls = []
    for path in _sources():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Call) and _dotted(node.func)[-2:] in (("np", "load"),
                                                                         ("numpy", "load")):
                keywords = {k.arg: k.value for k in node.keywords}
                calls.append((f"{path.relative_to(ROOT)}:{node.lineno}",
                              _is_false(keywords.get("allow_pickle", ast.Constant(True)))))
    assert ("hil/ilc_table.py", True) in {(c.split(":")[0], ok) for c, ok in calls}
    assert [c for c, ok in calls if not ok] == []


# -- tables -----------------------------------------------------------------------------------

class _Unpickled:
    """Unpickling it creates the file ``marker``: proof that a pickle was loaded."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, ...]:
        return (Path.touch, (self.marker,))


def _a_table(**arrays: object) -> bytes:
    """A table as ``save_table`` writes it, with ``arrays`` replaced."""
    with np.load(io.BytesIO(table_bytes(PathIlc(IlcConfig(n_intervals=100, n_joints=2, n_q=5)),
                                        {"path_hash": "p"}))) as data:
        members = {k: data[k] for k in data.files}
    members.update(arrays)
    buffer = io.BytesIO()
    np.savez(buffer, **members)
    return buffer.getvalue()


@pytest.mark.parametrize("member", ["alpha", "u", "metadata"])
def test_an_object_array_in_a_table_is_refused_unread(member: str, tmp_path: Path) -> None:
    marker = tmp_path / "unpickled"
    content = _a_table(**{member: np.array([_Unpickled(marker)], dtype=object)})
    assert b"unpickled" in content  # the archive really holds the pickle
    path = tmp_path / "table.npz"
    path.write_bytes(content)
    with pytest.raises(ConfigError, match=f"{member} is a pickled object array"):
        load_table(path, {})
    with pytest.raises(ConfigError, match=f"{member} is a pickled object array"):
        load_table("log.mcap:ilc_table_trial0.npz", {}, content=content)  # an attachment
    assert not marker.exists()
    path.write_bytes(_a_table())  # the same table without the object array loads
    assert load_table(path, {"path_hash": "p"}).u.shape == (100, 2)


def test_a_pickle_named_npz_is_refused_unread(tmp_path: Path) -> None:
    marker = tmp_path / "unpickled"
    path = tmp_path / "table.npz"
    path.write_bytes(pickle.dumps({"alpha": _Unpickled(marker)}))
    with pytest.raises(ConfigError, match="unreadable"):
        load_table(path, {})
    assert not marker.exists()


def test_table_metadata_is_json_not_code(tmp_path: Path) -> None:
    """The metadata is parsed as JSON: text that would be code elsewhere is just refused."""
    path = tmp_path / "table.npz"
    path.write_bytes(_a_table(metadata=np.array("__import__('os').system('touch x')")))
    with pytest.raises(ConfigError, match="metadata is not JSON"):
        load_table(path, {})
    path.write_bytes(_a_table(metadata=np.array(json.dumps(["format", 1]))))
    with pytest.raises(ConfigError, match="metadata must be a JSON object"):
        load_table(path, {})


# -- the master on the wire -------------------------------------------------------------------

#: CiA 301 client command specifiers (the top 3 bits of an SDO request's first byte).
SDO_DOWNLOAD_SEGMENT, SDO_DOWNLOAD_INITIATE, SDO_UPLOAD_INITIATE = 0, 1, 2
SDO_UPLOAD_SEGMENT, SDO_ABORT = 3, 4
NMT_COMMANDS = {int(c) for c in nmt.NmtCommand}


def _is_drive_frame(msg: can.Message, nodes: set[int]) -> bool:
    """A frame only a drive sends: SDO answer, heartbeat, EMCY, TPDO (of any node on the bus)."""
    if msg.is_remote_frame or msg.is_extended_id or msg.is_error_frame:
        return False
    function, node = msg.arbitration_id & 0x780, msg.arbitration_id & 0x7F
    return node in nodes and function in (cob.SDO_TX_BASE, cob.HEARTBEAT_BASE, cob.EMCY_BASE,
                                         *cob.TPDO_BASE) and msg.arbitration_id != cob.SYNC


def check_master_frames(frames: list[can.Message], cabinet: CabinetConfig) -> dict[str, int]:
    """Every frame of the master addresses the cabinet only (see the module docstring) and the
    whole commissioning list is written; returns the count of each kind of frame, and as
    ``downloads`` the number of objects written."""
    nodes = set(cabinet.node_ids)
    rpdo_ids = {codec.cob_id for codec in master_codecs(cabinet)[0]}
    listed = {(w.node_id, w.index, w.subindex)
              for w in commissioning_writes(cabinet, axis_layouts(cabinet)).writes}
    counts = {"nmt": 0, "sync": 0, "rpdo": 0, "sdo": 0, "heartbeat": 0}
    written: set[tuple[int, int, int]] = set()
    for msg in frames:
        can_id, data = msg.arbitration_id, bytes(msg.data)
        where = f"0x{can_id:03X} [{data.hex(' ')}]"
        assert not msg.is_extended_id and not msg.is_remote_frame, where
        if can_id == cob.NMT:
            assert len(data) == 2 and data[0] in NMT_COMMANDS, where
            # addressed, never broadcast (node 0): the master has no reason to command a node
            # it was not configured with
            assert data[1] in nodes, f"NMT command to node {data[1]}: {where}"
            counts["nmt"] += 1
        elif can_id == cob.SYNC:  # the cycle's clock: broadcast by definition (CiA 301 §7.2.5)
            assert len(data) in (0, 1), where
            counts["sync"] += 1
        elif can_id == cob.heartbeat(cabinet.master.node_id):  # its own, consumed via 0x1016
            assert data == nmt.encode_heartbeat(nmt.NmtState.OPERATIONAL), where
            counts["heartbeat"] += 1
        elif can_id & 0x780 in cob.RPDO_BASE:
            assert can_id in rpdo_ids, f"RPDO on a COB-ID not in the layout: {where}"
            counts["rpdo"] += 1
        elif can_id & 0x780 == cob.SDO_RX_BASE:
            node = can_id & 0x7F
            assert node in nodes, f"SDO request to node {node}: {where}"
            assert len(data) == 8, where
            command = data[0] >> 5
            assert command in (SDO_DOWNLOAD_INITIATE, SDO_DOWNLOAD_SEGMENT, SDO_UPLOAD_INITIATE,
                               SDO_UPLOAD_SEGMENT, SDO_ABORT), f"SDO command {command}: {where}"
            if command == SDO_DOWNLOAD_INITIATE:
                key = (node, int.from_bytes(data[1:3], "little"), data[3])
                assert key in listed, (f"node {node}: download of 0x{key[1]:04X}:{key[2]:02X}, "
                                       f"which commissioning does not list: {where}")
                written.add(key)
            counts["sdo"] += 1
        else:
            raise AssertionError(f"the master sent {where}: not a frame it has any use for")
    counts["downloads"] = len(written)
    assert written == listed, f"listed but not written: {sorted(listed - written)}"
    return counts


@pytest.mark.parametrize("fd", [True, False], ids=["fd-shared-rpdo", "classic-per-axis"])
def test_the_master_talks_only_to_its_cabinet(fd: bool) -> None:
    channel = unique_channel()
    cabinet = make_cabinet(2, fd=fd, channel=channel)
    # a third drive on the bus that the cabinet file does not list: it boots and answers
    # like the others; the master must leave it alone
    sim_cabinet = make_cabinet(3, fd=fd, channel=channel)
    sniffer = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    sent: list[tuple[int, bytes]] = []
    bus = open_bus(cabinet.bus)
    original_send = bus.send

    def recording_send(msg: can.Message, timeout: float | None = None) -> None:
        sent.append((msg.arbitration_id, bytes(msg.data)))  # the exchange reuses its frames
        original_send(msg, timeout)

    bus.send = recording_send  # type: ignore[method-assign]
    try:
        with VirtualCabinet(sim_cabinet, clock="sync") as sim:
            master = Master(cabinet, bus, owns_bus=True)
            try:
                master.configure()
                master.activate()
                master.enable_all()
                q0 = master.positions()
                for k in range(50):
                    master.collect()
                    master.set_targets([q0[0] + 1e-3 * math.sin(0.1 * k), q0[1]])
                    master.send()
                master.disable_all()
            finally:
                master.shutdown()
            assert sim.error is None
            frames = []
            while (msg := sniffer.recv(0.05)) is not None:
                frames.append(msg)
    finally:
        sniffer.shutdown()
    all_nodes = set(sim_cabinet.node_ids)
    from_master = [m for m in frames if not _is_drive_frame(m, all_nodes)]
    # the sniffer's view of the master agrees with what the master's bus was asked to send
    assert [(m.arbitration_id, bytes(m.data)) for m in from_master] == sent
    counts = check_master_frames(from_master, cabinet)
    # reset communication, start and pre-operational per configured node; cycles ran
    assert counts["nmt"] == 3 * len(cabinet.axes)
    assert counts["sync"] > 50 and counts["rpdo"] > 50 and counts["heartbeat"] > 0
    assert counts["downloads"] > 30 * len(cabinet.axes)
    # the stranger booted (its boot-up is on the wire) and was never addressed
    assert any(m.arbitration_id == cob.heartbeat(3) for m in frames)
    assert not any(m.arbitration_id in (cob.sdo_rx(3), cob.rpdo(1, 3)) for m in frames)


def test_the_wire_check_rejects_what_the_master_must_not_send() -> None:
    cabinet = make_cabinet(2)
    plan = commissioning_writes(cabinet, axis_layouts(cabinet)).writes
    good = []
    for w in plan:  # the whole list, as expedited downloads of 4 bytes
        good.append(can.Message(arbitration_id=cob.sdo_rx(w.node_id), is_extended_id=False,
                                data=bytes([0x23, w.index & 0xFF, w.index >> 8, w.subindex,
                                            0, 0, 0, 0])))
    check_master_frames(good, cabinet)
    bad = [
        can.Message(arbitration_id=cob.NMT, data=bytes([0x01, 0x00]), is_extended_id=False),
        can.Message(arbitration_id=cob.NMT, data=bytes([0x82, 0x03]), is_extended_id=False),
        can.Message(arbitration_id=cob.sdo_rx(3), data=bytes([0x40, 0, 0x10, 0, 0, 0, 0, 0]),
                    is_extended_id=False),
        can.Message(arbitration_id=cob.sdo_rx(1),  # 0x1017 is listed, 0x1018 is not
                    data=bytes([0x23, 0x18, 0x10, 0x01, 0, 0, 0, 0]), is_extended_id=False),
        can.Message(arbitration_id=cob.rpdo(1, 1), data=bytes(8), is_extended_id=False),
        can.Message(arbitration_id=0x7E5, data=bytes(8), is_extended_id=False),  # LSS
    ]
    for msg in bad:
        with pytest.raises(AssertionError):
            check_master_frames([*good, msg], cabinet)
    with pytest.raises(AssertionError, match="listed but not written"):
        check_master_frames(good[1:], cabinet)


def test_the_network_refuses_nmt_to_nodes_it_does_not_have() -> None:
    """NMT goes only to configured nodes: no broadcast (node 0), no stranger."""
    from drivers.canopen.network import Network

    channel = unique_channel()
    sniffer = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        network = Network(bus, [1, 2])
        for node in (nmt.ALL_NODES, 3, 127):
            with pytest.raises(ConfigError, match=f"to node {node}: not a node of this network"):
                network.send_nmt(nmt.NmtCommand.RESET_NODE, node)
        network.send_nmt(nmt.NmtCommand.START, 2)
        frames = [bytes(m.data) for m in iter(lambda: sniffer.recv(0.05), None)]
    finally:
        bus.shutdown()
        sniffer.shutdown()
    assert frames == [bytes([nmt.NmtCommand.START, 2])]


# -- hil scan ---------------------------------------------------------------------------------

def test_hil_scan_only_reads(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``hil scan`` against the virtual cabinet (six drives, wall clock, in this process)."""
    channel = unique_channel()
    cabinet = load_cabinet(builtin_cabinet())
    cabinet = replace(cabinet, bus=replace(cabinet.bus, channel=channel))
    sniffer = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        with VirtualCabinet(replace(cabinet, axes=tuple(replace(a, plant="ideal")
                                                       for a in cabinet.axes)), clock="wall"):
            while sniffer.recv(0.05) is not None:  # the boot-ups
                pass
            code = main(["scan", "--channel", channel, "--nodes", "1-9", "--timeout", "0.3",
                         "--listen", "0.3"])
            frames = []
            while (msg := sniffer.recv(0.05)) is not None:
                frames.append(msg)
    finally:
        sniffer.shutdown()
    out = capsys.readouterr().out
    assert code == 0, out
    nodes = set(cabinet.node_ids)
    for node in sorted(nodes):
        assert any(line.split()[:2] == [str(node), "PRE_OPERATIONAL"]
                   for line in out.splitlines()), out
    counts = check_read_only(frames, nodes)  # tests/test_scan.py: uploads and guard RTRs only
    assert counts["upload_initiate"] >= 9 and counts["guard_rtr"] == len(nodes)
    assert not [m for m in frames if m.arbitration_id == cob.NMT or m.arbitration_id == cob.SYNC
                or m.arbitration_id & 0x780 in cob.RPDO_BASE]
