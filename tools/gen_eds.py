"""Generate the EDS (CiA 306 electronic data sheet) of the virtual CiA 402 drive.

The EDS in ``drivers/canopen/eds/hil_virtual_drive.eds`` is the drive's device description: the
virtual drive builds its object dictionary from it, the master reads data types from it, and any
CANopen tool can open it. This script is its source; ``tests/test_eds.py`` checks the two agree.

Run: ``python tools/gen_eds.py > drivers/canopen/eds/hil_virtual_drive.eds``

Wire units (documented in the README):
- position 0x607A/0x6064/0x607D/0x60F4/0x6065: motor encoder counts (0x608F increments/motor rev)
- velocity 0x606C/0x60FF/0x60B1: counts per second
- torque 0x6071/0x6077/0x60B2/0x6072: per mille of the motor rated torque 0x6076 (mN·m)

Manufacturer objects: 0x2010 servo loop gains (REAL32: position 1/s, velocity N·m·s/rad, velocity
integral N·m/rad, link side), 0x2100 safe torque off active (UNSIGNED8, 0/1), 0x5FF0 virtual
cabinet clock (UNSIGNED8, ro: 1 = SYNC-clocked lock-step, 0 = wall clock; every virtual drive
has it, whatever its EDS: sim_target/factory.py).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

VENDOR_ID = 0x48494C00  # "HIL\0": not a CiA-assigned vendor id (this is a simulated device)
PRODUCT_CODE = 0x00000402
REVISION = 0x00010000
N_PDO = 4
N_MAP = 32  # mapping entries per PDO (CiA 1301 allows up to 64 for CAN FD)

U8, U16, U32, I8, I16, I32, R32, STR = 0x05, 0x06, 0x07, 0x02, 0x03, 0x04, 0x08, 0x09


@dataclass
class Var:
    name: str
    dtype: int
    access: str
    default: str
    pdo: bool = False
    low: str | None = None
    high: str | None = None


@dataclass
class Obj:
    index: int
    name: str
    subs: list[Var] | Var
    kind: int = 0x9  # 0x7 var, 0x8 array, 0x9 record


def var(index: int, name: str, dtype: int, access: str, default: str, pdo: bool = False,
        low: str | None = None, high: str | None = None) -> Obj:
    return Obj(index, name, Var(name, dtype, access, default, pdo, low, high), 0x7)


def highest(n: int, access: str = "ro") -> Var:
    return Var("Highest sub-index supported", U8, access, str(n))


def objects() -> list[Obj]:
    objs = [
        var(0x1000, "Device type", U32, "ro", "0x00020192"),
        var(0x1001, "Error register", U8, "ro", "0", pdo=True),
        var(0x1005, "COB-ID SYNC", U32, "rw", "0x00000080"),
        var(0x1006, "Communication cycle period", U32, "rw", "0"),
        var(0x1008, "Manufacturer device name", STR, "const", "hil-bridge virtual CiA 402 drive"),
        var(0x1009, "Manufacturer hardware version", STR, "const", "sim"),
        var(0x100A, "Manufacturer software version", STR, "const", "0.1.0"),
        var(0x1014, "COB-ID EMCY", U32, "rw", "$NODEID+0x80"),
        Obj(0x1016, "Consumer heartbeat time", [highest(1),
            Var("Consumer heartbeat time 1", U32, "rw", "0")], 0x8),
        var(0x1017, "Producer heartbeat time", U16, "rw", "0"),
        Obj(0x1018, "Identity object", [highest(4),
            Var("Vendor-ID", U32, "ro", f"0x{VENDOR_ID:08X}"),
            Var("Product code", U32, "ro", f"0x{PRODUCT_CODE:08X}"),
            Var("Revision number", U32, "ro", f"0x{REVISION:08X}"),
            Var("Serial number", U32, "ro", "$NODEID+0x5E000000")]),
        Obj(0x1200, "SDO server parameter", [highest(2),
            Var("COB-ID client to server", U32, "ro", "$NODEID+0x600"),
            Var("COB-ID server to client", U32, "ro", "$NODEID+0x580")]),
    ]
    for n in range(N_PDO):
        rx_cob = f"$NODEID+0x{0x200 + 0x100 * n:X}"
        tx_cob = f"$NODEID+0x{0x180 + 0x100 * n:X}"
        # Only PDO1 is valid after reset; the others start disabled (bit 31 set).
        rx_cob = rx_cob if n == 0 else f"$NODEID+0x{0x80000000 + 0x200 + 0x100 * n:X}"
        tx_cob = tx_cob if n == 0 else f"$NODEID+0x{0x80000000 + 0x180 + 0x100 * n:X}"
        objs.append(Obj(0x1400 + n, f"RPDO{n + 1} communication parameter", [highest(2),
            Var("COB-ID used by RPDO", U32, "rw", rx_cob),
            Var("Transmission type", U8, "rw", "1")]))
        objs.append(Obj(0x1800 + n, f"TPDO{n + 1} communication parameter", [highest(5),
            Var("COB-ID used by TPDO", U32, "rw", tx_cob),
            Var("Transmission type", U8, "rw", "1"),
            Var("Inhibit time", U16, "rw", "0"),
            Var("Reserved", U8, "rw", "0"),
            Var("Event timer", U16, "rw", "0")]))
    rx_default = {0: ["0x60400010", "0x607A0020"]}
    tx_default = {0: ["0x60410010", "0x60640020"], 1: ["0x606C0020", "0x60770010"]}
    for n in range(N_PDO):
        for base, defaults, what in ((0x1600, rx_default, "RPDO"), (0x1A00, tx_default, "TPDO")):
            entries = defaults.get(n, [])
            subs = [highest(len(entries), "rw")]
            subs += [Var(f"Mapping entry {i + 1}", U32, "rw",
                         entries[i] if i < len(entries) else "0") for i in range(N_MAP)]
            subs[0].default = str(len(entries))
            objs.append(Obj(base + n, f"{what}{n + 1} mapping parameter", subs))
    objs += [
        # Manufacturer object: the safe-torque-off input. While it is active (non-zero) the drive
        # refuses Switch on and Enable operation (it stays in READY TO SWITCH ON), as real drives
        # do with STO asserted.
        var(0x2100, "Safe torque off active", U8, "rw", "0", pdo=True),
        # Manufacturer object: gains of the drive's own loops in CSP/CSV when its plant is driven
        # by torque (link side: 1/s, N·m·s/rad, N·m/rad); see sim_target/servo.py.
        Obj(0x2010, "Servo loop gains", [highest(3),
            Var("Position loop gain", R32, "rw", "20.0"),
            Var("Velocity loop proportional gain", R32, "rw", "1.0"),
            Var("Velocity loop integral gain", R32, "rw", "0.0")]),
        # Manufacturer object: how the virtual cabinet clocks its drives. 1: SYNC-clocked
        # lock-step (the drive's time advances only by SYNC), 0: the wall clock, as a real
        # drive. The drive sets it at power on from its cabinet's clock; a master asked to run
        # lock-step reads it and refuses a drive that does not say 1.
        var(0x5FF0, "Virtual cabinet clock", U8, "ro", "0"),
        var(0x603F, "Error code", U16, "ro", "0", pdo=True),
        var(0x6040, "Controlword", U16, "rw", "0", pdo=True),
        var(0x6041, "Statusword", U16, "ro", "0", pdo=True),
        var(0x605A, "Quick stop option code", I16, "rw", "2", low="0", high="8"),
        var(0x605E, "Fault reaction option code", I16, "rw", "2", low="0", high="4"),
        var(0x6060, "Modes of operation", I8, "rw", "8", pdo=True),
        var(0x6061, "Modes of operation display", I8, "ro", "0", pdo=True),
        var(0x6064, "Position actual value", I32, "ro", "0", pdo=True),
        var(0x6065, "Following error window", U32, "rw", "0xFFFFFFFF"),
        var(0x6066, "Following error time out", U16, "rw", "10"),
        var(0x606C, "Velocity actual value", I32, "ro", "0", pdo=True),
        var(0x6071, "Target torque", I16, "rw", "0", pdo=True),
        var(0x6072, "Max torque", U16, "rw", "3000", pdo=True),
        var(0x6076, "Motor rated torque", U32, "rw", "1000"),
        var(0x6077, "Torque actual value", I16, "ro", "0", pdo=True),
        var(0x607A, "Target position", I32, "rw", "0", pdo=True),
        Obj(0x607D, "Software position limit", [highest(2),
            Var("Min position limit", I32, "rw", "-2147483648"),
            Var("Max position limit", I32, "rw", "2147483647")], 0x8),
        var(0x6085, "Quick stop deceleration", U32, "rw", "100000000"),
        Obj(0x608F, "Position encoder resolution", [highest(2),
            Var("Encoder increments", U32, "rw", "1048576"),
            Var("Motor revolutions", U32, "rw", "1")]),
        Obj(0x6091, "Gear ratio", [highest(2),
            Var("Motor revolutions", U32, "rw", "100"),
            Var("Shaft revolutions", U32, "rw", "1")]),
        var(0x60B1, "Velocity offset", I32, "rw", "0", pdo=True),
        var(0x60B2, "Torque offset", I16, "rw", "0", pdo=True),
        Obj(0x60C2, "Interpolation time period", [highest(2),
            Var("Interpolation time period value", U8, "rw", "1"),
            Var("Interpolation time index", I8, "rw", "-3", low="-128", high="63")]),
        var(0x60F4, "Following error actual value", I32, "ro", "0", pdo=True),
        var(0x60FF, "Target velocity", I32, "rw", "0", pdo=True),
        var(0x6502, "Supported drive modes", U32, "ro", "0x00000380"),
    ]
    return objs


def _var_lines(section: str, v: Var) -> list[str]:
    lines = [f"[{section}]", f"ParameterName={v.name}", "ObjectType=0x7",
             f"DataType=0x{v.dtype:04X}", f"AccessType={v.access}",
             f"DefaultValue={v.default}", f"PDOMapping={int(v.pdo)}"]
    if v.low is not None:
        lines.append(f"LowLimit={v.low}")
    if v.high is not None:
        lines.append(f"HighLimit={v.high}")
    return [*lines, ""]


def render() -> str:
    objs = objects()
    out = [
        "; Electronic data sheet of the hil-bridge virtual CiA 402 drive.",
        "; Generated by tools/gen_eds.py; edit that script, not this file.",
        "[FileInfo]", "FileName=hil_virtual_drive.eds", "FileVersion=1", "FileRevision=0",
        "EDSVersion=4.0", "Description=Virtual CiA 402 servo drive (CSP/CSV/CST) of hil-bridge",
        "CreationTime=12:00PM", "CreationDate=12-14-2026", "CreatedBy=hil-bridge", "",
        "[DeviceInfo]", "VendorName=hil-bridge (simulated device)",
        f"VendorNumber=0x{VENDOR_ID:08X}", "ProductName=hil-bridge virtual CiA 402 drive",
        f"ProductNumber=0x{PRODUCT_CODE:08X}", f"RevisionNumber=0x{REVISION:08X}",
        *[f"BaudRate_{b}=1" for b in (10, 20, 50, 125, 250, 500, 800, 1000)],
        "SimpleBootUpMaster=0", "SimpleBootUpSlave=1", "Granularity=8",
        "DynamicChannelsSupported=0", "GroupMessaging=0", f"NrOfRXPDO={N_PDO}",
        f"NrOfTXPDO={N_PDO}", "LSS_Supported=0", "",
        "[DummyUsage]", *[f"Dummy000{i}={int(i >= 2)}" for i in range(1, 8)], "",
    ]
    mandatory = [o.index for o in objs if o.index in (0x1000, 0x1001, 0x1018)]
    optional = [o.index for o in objs if (o.index < 0x2000 and o.index not in mandatory)
                or o.index >= 0x6000]
    manufacturer = [o.index for o in objs if 0x2000 <= o.index < 0x6000]
    for title, indices in (("MandatoryObjects", mandatory), ("OptionalObjects", optional),
                           ("ManufacturerObjects", manufacturer)):
        out += [f"[{title}]", f"SupportedObjects={len(indices)}"]
        out += [f"{i + 1}=0x{index:04X}" for i, index in enumerate(indices)] + [""]
    for o in objs:
        if isinstance(o.subs, Var):
            out += _var_lines(f"{o.index:04X}", o.subs)
            continue
        out += [f"[{o.index:04X}]", f"ParameterName={o.name}", f"ObjectType=0x{o.kind:X}",
                f"SubNumber={len(o.subs)}", ""]
        for sub, v in enumerate(o.subs):
            out += _var_lines(f"{o.index:04X}sub{sub:X}", v)
    return "\n".join(out)


if __name__ == "__main__":
    sys.stdout.write(render())
