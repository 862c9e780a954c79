"""CiA 402 drives over CANopen (CiA 301 communication, CiA 402 drive profile): what both sides share.

The identifiers are CANopen's predefined connection set (CiA 301 7.3.5), node id n in 1..127:

    NMT 0x000 (host -> all, 2 bytes: command, node)   SYNC 0x080 (host -> all, 0 bytes)
    EMCY 0x080 + n    TPDO1 0x180 + n   TPDO2 0x280 + n   RPDO1 0x200 + n   RPDO2 0x300 + n
    SDO 0x580 + n (drive -> host), 0x600 + n (host -> drive)   heartbeat 0x700 + n

The drive's object dictionary is the shipped EDS (firmware_interface/cia402_drive.eds, written by
tools/make_cia402_eds.py).  The process data this project maps (`RPDO_MAPS`, `TPDO_MAPS`) keep five
drives at 500 Hz under the bus' 70 %: per cycle one 4-byte RPDO and one 8-byte TPDO per drive and one
SYNC; the statusword goes with the torque in an event-driven TPDO (on a change of the statusword or the
mode display, and every `event_timer` ms), the CSP target in an RPDO sent only when holding.

Units as CiA 402 has them: position and velocity in increments (of the encoder, 0x608F) and
increments/s, torques in per mille of the motor's rated torque (0x6076, mN m).
"""
from __future__ import annotations

import enum
import struct
from importlib import resources
from pathlib import Path

import can

from firmware_interface.frames import codec_frame

DEVICE_TYPE_402 = 0x0192                     # 0x1000 bits 0-15: the device profile number
NMT_ID, SYNC_ID = 0x000, 0x080
EMCY_BASE, TPDO1_BASE, RPDO1_BASE, TPDO2_BASE, RPDO2_BASE = 0x080, 0x180, 0x200, 0x280, 0x300
SDO_TX_BASE, SDO_RX_BASE, HEARTBEAT_BASE = 0x580, 0x600, 0x700
NODE_MIN, NODE_MAX = 1, 127


def eds_path() -> Path:
    """The shipped EDS of the drive (the emulated drive's object dictionary; the host's description)."""
    return Path(str(resources.files("firmware_interface").joinpath("cia402_drive.eds")))


def drive_ids(node: int) -> dict[str, int]:
    """Every identifier a drive node sends or receives on, by name (its EMCY, PDOs, SDO, heartbeat)."""
    return {"EMCY": EMCY_BASE + node, "TPDO1": TPDO1_BASE + node, "TPDO2": TPDO2_BASE + node,
            "RPDO1": RPDO1_BASE + node, "RPDO2": RPDO2_BASE + node, "SDO_TX": SDO_TX_BASE + node,
            "SDO_RX": SDO_RX_BASE + node, "HEARTBEAT": HEARTBEAT_BASE + node}


class NmtCommand(enum.IntEnum):
    START = 0x01
    STOP = 0x02
    PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(enum.IntEnum):
    """The state byte of a heartbeat (0: the boot-up message)."""

    BOOTUP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class DriveState(enum.Enum):
    """The CiA 402 power drive state machine (CiA 402-2, 6.2), decoded from the statusword."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


# Statusword bits and the state patterns (mask, value), CiA 402-2 table 30.
SW_FAULT, SW_VOLTAGE_ENABLED, SW_QUICK_STOP, SW_REMOTE, SW_FOLLOWS = 0x0008, 0x0010, 0x0020, 0x0200, 0x1000
STATUSWORD = {DriveState.NOT_READY_TO_SWITCH_ON: 0x0000, DriveState.SWITCH_ON_DISABLED: 0x0040,
              DriveState.READY_TO_SWITCH_ON: 0x0021, DriveState.SWITCHED_ON: 0x0023,
              DriveState.OPERATION_ENABLED: 0x0027, DriveState.QUICK_STOP_ACTIVE: 0x0007,
              DriveState.FAULT_REACTION_ACTIVE: 0x000F, DriveState.FAULT: 0x0008}
_PATTERNS = [(0x4F, 0x00, DriveState.NOT_READY_TO_SWITCH_ON), (0x4F, 0x40, DriveState.SWITCH_ON_DISABLED),
             (0x6F, 0x21, DriveState.READY_TO_SWITCH_ON), (0x6F, 0x23, DriveState.SWITCHED_ON),
             (0x6F, 0x27, DriveState.OPERATION_ENABLED), (0x6F, 0x07, DriveState.QUICK_STOP_ACTIVE),
             (0x4F, 0x0F, DriveState.FAULT_REACTION_ACTIVE), (0x4F, 0x08, DriveState.FAULT)]


def state_of(statusword: int) -> DriveState:
    """The drive state a statusword shows (every 16-bit word decodes to one)."""
    for mask, value, state in _PATTERNS:
        if statusword & mask == value:
            return state
    return DriveState.NOT_READY_TO_SWITCH_ON      # x0xx 0xxx patterns not in the table: not ready


class Controlword(enum.IntEnum):
    """The device control commands (CiA 402-2 table 26; bits 0-3 and 7)."""

    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007          # also "disable operation" from operation enabled
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080        # on its rising edge


class OpMode(enum.IntEnum):
    """Modes of operation (0x6060 / 0x6061) and their bit in the supported drive modes (0x6502)."""

    NONE = 0
    PROFILE_POSITION = 1
    PROFILE_VELOCITY = 3
    PROFILE_TORQUE = 4
    HOMING = 6
    CSP = 8       # cyclic synchronous position
    CSV = 9
    CST = 10      # cyclic synchronous torque


SUPPORTED_BIT = {OpMode.PROFILE_POSITION: 0, OpMode.PROFILE_VELOCITY: 2, OpMode.PROFILE_TORQUE: 3,
                 OpMode.HOMING: 5, OpMode.CSP: 7, OpMode.CSV: 8, OpMode.CST: 9}


class Emcy(enum.IntEnum):
    """The EMCY error codes the emulated drive raises (CiA 301 table 21, CiA 402-2 annex)."""

    ERROR_RESET = 0x0000
    CONTINUOUS_OVER_CURRENT = 0x2310
    POSITION_SENSOR = 0x7300
    COMMUNICATION = 0x8100
    HEARTBEAT_OR_LIFE_GUARD = 0x8130
    RPDO_TIMEOUT = 0x8250
    VELOCITY_SPEED_CONTROLLER = 0x8400      # over-velocity
    FOLLOWING_ERROR = 0x8611
    REFERENCE_LIMIT = 0x8612


# Error register (0x1001) bits.
ERR_GENERIC, ERR_CURRENT, ERR_COMMUNICATION, ERR_PROFILE = 0x01, 0x02, 0x10, 0x20

# The process data this project maps: (index, subindex, bits), in frame order.
RPDO_MAPS: dict[int, list[tuple[int, int, int]]] = {
    1: [(0x6040, 0, 16), (0x6071, 0, 16)],                        # controlword, target torque
    2: [(0x607A, 0, 32), (0x60B2, 0, 16), (0x6060, 0, 8)],        # target position, torque offset, mode
}
TPDO_MAPS: dict[int, list[tuple[int, int, int]]] = {
    1: [(0x6064, 0, 32), (0x606C, 0, 32)],                        # position, velocity actual value
    2: [(0x6041, 0, 16), (0x6061, 0, 8), (0x6077, 0, 16)],        # statusword, mode display, torque actual
}
# Transmission types: synchronous (every SYNC) and event-driven (manufacturer-specific event).
TRANS_SYNC, TRANS_EVENT = 1, 255

# struct codes of the CANopen basic types (CiA 301 table 44), by data type number.
STRUCT_CODE = {0x01: "?", 0x02: "b", 0x03: "h", 0x04: "i", 0x05: "B", 0x06: "H", 0x07: "I"}


def map_length(entries: list[tuple[int, int, int]]) -> int:
    return sum(bits for _, _, bits in entries) // 8


def nmt(command: NmtCommand, node: int) -> can.Message:
    return codec_frame(NMT_ID, bytes((int(command), node)), False)


def sync() -> can.Message:
    """The CANopen SYNC: no data (the drives' 0x1019 counter overflow is 0)."""
    return codec_frame(SYNC_ID, b"", False)


EMCY_STRUCT = struct.Struct("<HB5s")


def emcy(node: int, code: int, register: int, extra: bytes = b"") -> can.Message:
    return codec_frame(EMCY_BASE + node, EMCY_STRUCT.pack(code, register, extra[:5]), False)


def heartbeat(node: int, state: NmtState) -> can.Message:
    return codec_frame(HEARTBEAT_BASE + node, bytes((int(state),)), False)
