"""Write firmware_interface/cia402_drive.eds, the emulated CiA 402 drive's electronic data sheet.

    .venv/bin/python tools/make_cia402_eds.py          # rewrites the shipped file

The EDS (CiA 306) is the drive's object dictionary: the emulated drive (firmware_interface.cia402_firmware)
is built from it with canopen's LocalNode, the host's driver reads it for its SDO and PDO configuration,
and candump users decode with it.  Written from this table so that every object says the same thing once;
tests/test_cia402_modules.py checks the shipped file is this script's output.
"""
from __future__ import annotations

import sys
from pathlib import Path

BOOL, I8, I16, I32, U8, U16, U32, VSTR = 0x1, 0x2, 0x3, 0x4, 0x5, 0x6, 0x7, 0x9
VAR, ARRAY, RECORD = 0x7, 0x8, 0x9

# (index, name, dtype, access, default, pdo_mappable) for a VAR; (index, name, kind, [subs]) otherwise,
# each sub (name, dtype, access, default, pdo_mappable).  Defaults are the drive's state out of the box.
OBJECTS: list[tuple] = [
    (0x1000, "Device type", U32, "ro", "0x00020192", 0),
    (0x1001, "Error register", U8, "ro", "0", 1),
    (0x1003, "Pre-defined error field", ARRAY, [("Number of errors", U8, "rw", "0", 0)]
     + [(f"Standard error field {i}", U32, "ro", "0", 0) for i in range(1, 5)]),
    (0x1005, "COB-ID SYNC", U32, "rw", "0x00000080", 0),
    (0x1008, "Manufacturer device name", VSTR, "const", "MRR CiA 402 joint drive", 0),
    (0x1014, "COB-ID EMCY", U32, "ro", "$NODEID+0x80", 0),
    (0x1017, "Producer heartbeat time", U16, "rw", "0", 0),
    (0x1018, "Identity object", RECORD, [("Highest sub-index supported", U8, "ro", "4", 0),
                                         ("Vendor-ID", U32, "ro", "0x00000000", 0),
                                         ("Product code", U32, "ro", "0x00000402", 0),
                                         ("Revision number", U32, "ro", "0x00010000", 0),
                                         ("Serial number", U32, "ro", "0", 0)]),
]
for n, (cob, trans) in enumerate([("$NODEID+0x200", "1"), ("$NODEID+0x300", "1")]):
    OBJECTS.append((0x1400 + n, f"RPDO{n + 1} communication parameter", RECORD, [
        ("Highest sub-index supported", U8, "ro", "5", 0), ("COB-ID used by RPDO", U32, "rw", cob, 0),
        ("Transmission type", U8, "rw", trans, 0), ("Inhibit time", U16, "rw", "0", 0),
        ("Compatibility entry", U8, "rw", "0", 0), ("Event-timer (deadline monitoring, ms)", U16, "rw", "0", 0)]))
for n, maps in enumerate([["0x60400010", "0x60710010"], ["0x607A0020", "0x60B20010", "0x60600008"]]):
    OBJECTS.append((0x1600 + n, f"RPDO{n + 1} mapping parameter", RECORD,
                    [("Number of mapped objects", U8, "rw", str(len(maps)), 0)]
                    + [(f"Mapping entry {i}", U32, "rw", maps[i - 1] if i <= len(maps) else "0", 0)
                       for i in range(1, 9)]))
for n, (cob, trans, timer) in enumerate([("$NODEID+0x180", "1", "0"), ("$NODEID+0x280", "255", "100")]):
    OBJECTS.append((0x1800 + n, f"TPDO{n + 1} communication parameter", RECORD, [
        ("Highest sub-index supported", U8, "ro", "6", 0), ("COB-ID used by TPDO", U32, "rw", cob, 0),
        ("Transmission type", U8, "rw", trans, 0), ("Inhibit time", U16, "rw", "0", 0),
        ("Reserved", U8, "rw", "0", 0), ("Event timer (ms)", U16, "rw", timer, 0),
        ("SYNC start value", U8, "rw", "0", 0)]))
for n, maps in enumerate([["0x60640020", "0x606C0020"], ["0x60410010", "0x60610008", "0x60770010"]]):
    OBJECTS.append((0x1A00 + n, f"TPDO{n + 1} mapping parameter", RECORD,
                    [("Number of mapped objects", U8, "rw", str(len(maps)), 0)]
                    + [(f"Mapping entry {i}", U32, "rw", maps[i - 1] if i <= len(maps) else "0", 0)
                       for i in range(1, 9)]))
OBJECTS += [
    (0x6007, "Abort connection option code", I16, "rw", "1", 0),
    (0x603F, "Error code", U16, "ro", "0", 1),
    (0x6040, "Controlword", U16, "rw", "0", 1),
    (0x6041, "Statusword", U16, "ro", "0", 1),
    (0x605A, "Quick stop option code", I16, "rw", "2", 0),
    (0x6060, "Modes of operation", I8, "rw", "0", 1),
    (0x6061, "Modes of operation display", I8, "ro", "0", 1),
    (0x6064, "Position actual value", I32, "ro", "0", 1),
    (0x606C, "Velocity actual value", I32, "ro", "0", 1),
    (0x6071, "Target torque", I16, "rw", "0", 1),
    (0x6072, "Max torque", U16, "rw", "1000", 1),
    (0x6076, "Motor rated torque", U32, "ro", "1000", 0),
    (0x6077, "Torque actual value", I16, "ro", "0", 1),
    (0x607A, "Target position", I32, "rw", "0", 1),
    (0x607D, "Software position limit", ARRAY, [("Number of entries", U8, "ro", "2", 0),
                                                 ("Min position limit", I32, "rw", "0", 0),
                                                 ("Max position limit", I32, "rw", "0", 0)]),
    (0x607F, "Max profile velocity", U32, "rw", "0", 0),
    (0x608F, "Position encoder resolution", RECORD, [("Highest sub-index supported", U8, "ro", "2", 0),
                                                     ("Encoder increments", U32, "ro", "4096", 0),
                                                     ("Motor revolutions", U32, "ro", "1", 0)]),
    (0x60B2, "Torque offset", I16, "rw", "0", 1),
    (0x60C2, "Interpolation time period", RECORD, [("Highest sub-index supported", U8, "ro", "2", 0),
                                                   ("Interpolation time period value", U8, "rw", "1", 0),
                                                   ("Interpolation time index", I8, "rw", "-3", 0)]),
    (0x60FB, "Position control parameter set", RECORD, [("Highest sub-index supported", U8, "ro", "2", 0),
                                                        ("Proportional gain (mN m/rad)", U32, "rw", "0", 0),
                                                        ("Derivative gain (mN m s/rad)", U32, "rw", "0", 0)]),
    (0x6502, "Supported drive modes", U32, "ro", "0x00000280", 0),   # CSP (bit 7) and CST (bit 9)
]
MANDATORY = (0x1000, 0x1001, 0x1018)


def _var(section: str, name: str, dtype: int, access: str, default: str, pdo: int) -> list[str]:
    return [f"[{section}]", f"ParameterName={name}", f"ObjectType=0x{VAR:X}", f"DataType=0x{dtype:04X}",
            f"AccessType={access}", f"DefaultValue={default}", f"PDOMapping={pdo}", ""]


def render() -> str:
    lines = ["[FileInfo]", "FileName=cia402_drive.eds", "FileVersion=1", "FileRevision=0", "EDSVersion=4.0",
             "Description=The MRR joint's CiA 402 drive as mrr-hil emulates it (CST and CSP, SYNC-driven PDOs)",
             "CreationTime=12:00PM", "CreationDate=12-17-2026", "CreatedBy=mrr-hil tools/make_cia402_eds.py", "",
             "[DeviceInfo]", "VendorName=mrr-hil (emulated)", "VendorNumber=0x00000000",
             "ProductName=MRR CiA 402 joint drive", "ProductNumber=0x00000402", "RevisionNumber=0x00010000",
             "OrderCode=", "BaudRate_10=0", "BaudRate_20=0", "BaudRate_50=0", "BaudRate_125=0", "BaudRate_250=0",
             "BaudRate_500=1", "BaudRate_800=0", "BaudRate_1000=1", "SimpleBootUpMaster=0", "SimpleBootUpSlave=1",
             "Granularity=8", "DynamicChannelsSupported=0", "GroupMessaging=0", "NrOfRXPDO=2", "NrOfTXPDO=2",
             "LSS_Supported=0", "", "[DummyUsage]"] + [f"Dummy000{i}=0" for i in range(1, 8)] + [""]
    groups = {"MandatoryObjects": [o for o in OBJECTS if o[0] in MANDATORY],
              "OptionalObjects": [o for o in OBJECTS if o[0] not in MANDATORY and not 0x2000 <= o[0] < 0x6000],
              "ManufacturerObjects": [o for o in OBJECTS if 0x2000 <= o[0] < 0x6000]}
    for group, objs in groups.items():
        lines += [f"[{group}]", f"SupportedObjects={len(objs)}"]
        lines += [f"{i}=0x{o[0]:04X}" for i, o in enumerate(objs, 1)] + [""]
        for o in objs:
            if len(o) == 6:
                lines += _var(f"{o[0]:04X}", o[1], o[2], o[3], o[4], o[5])
            else:
                index, name, kind, subs = o
                lines += [f"[{index:04X}]", f"ParameterName={name}", f"ObjectType=0x{kind:X}",
                          f"SubNumber=0x{len(subs):X}", ""]
                for s, sub in enumerate(subs):
                    lines += _var(f"{index:04X}sub{s:X}", *sub)
    return "\n".join(lines)


def main() -> int:
    out = Path(__file__).resolve().parent.parent / "firmware_interface" / "cia402_drive.eds"
    out.write_text(render())
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
