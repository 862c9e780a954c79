"""ODrive CAN Simple (firmware 0.6, ODrive Pro / S1): identifiers, enums, the frames the project uses.

Identifier = node_id << 5 | cmd_id (standard 11-bit), little-endian, float32 in the axis' own units:
turns and turns/s of the motor, N m at the motor.  The message set and layouts are ODrive's published
odrive-cansimple DBC (0.6.10); firmware_interface/odrive_cansimple.dbc is the subset used here, with the
lengths this project sends (Set_Input_Torque as 4 bytes: the firmware reads only the float at byte 0, and
the 8-byte frame would not leave room on the bus for five axes at 500 Hz; docs/modules.md).
"""
from __future__ import annotations

import enum
import struct

import can

from firmware_interface.frames import codec_frame, make_message
from firmware_interface.protocol import FrameError

NODE_SHIFT = 5


class Cmd(enum.IntEnum):
    GET_VERSION = 0x00
    HEARTBEAT = 0x01
    ESTOP = 0x02
    GET_ERROR = 0x03
    SET_AXIS_STATE = 0x07
    GET_ENCODER_ESTIMATES = 0x09
    SET_CONTROLLER_MODE = 0x0B
    SET_INPUT_POS = 0x0C
    SET_INPUT_VEL = 0x0D
    SET_INPUT_TORQUE = 0x0E
    SET_LIMITS = 0x0F
    REBOOT = 0x16
    CLEAR_ERRORS = 0x18
    SET_POS_GAIN = 0x1A
    SET_VEL_GAINS = 0x1B
    GET_TORQUES = 0x1C


class AxisState(enum.IntEnum):
    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    SENSORLESS_CONTROL = 5
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8
    LOCKIN_SPIN = 9
    ENCODER_DIR_FIND = 10
    HOMING = 11


class ControlMode(enum.IntEnum):
    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(enum.IntEnum):
    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3


class ProcedureResult(enum.IntEnum):
    SUCCESS = 0
    BUSY = 1
    CANCELLED = 2
    DISARMED = 3
    INVALID_STATE = 13
    NOT_CALIBRATED = 14


class AxisError(enum.IntFlag):
    """ODrive.Error (the heartbeat's Axis_Error, Get_Error's Active_Errors and Disarm_Reason)."""

    NONE = 0
    INITIALIZING = 0x1
    SYSTEM_LEVEL = 0x2
    TIMING_ERROR = 0x4
    MISSING_ESTIMATE = 0x8
    BAD_CONFIG = 0x10
    DRV_FAULT = 0x20
    MISSING_INPUT = 0x40
    DC_BUS_OVER_VOLTAGE = 0x100
    DC_BUS_UNDER_VOLTAGE = 0x200
    DC_BUS_OVER_CURRENT = 0x400
    DC_BUS_OVER_REGEN_CURRENT = 0x800
    CURRENT_LIMIT_VIOLATION = 0x1000
    MOTOR_OVER_TEMP = 0x2000
    INVERTER_OVER_TEMP = 0x4000
    VELOCITY_LIMIT_VIOLATION = 0x8000
    POSITION_LIMIT_VIOLATION = 0x10000
    WATCHDOG_TIMER_EXPIRED = 0x1000000
    ESTOP_REQUESTED = 0x2000000
    SPINOUT_DETECTED = 0x4000000
    BRAKE_RESISTOR_DISARMED = 0x8000000
    THERMISTOR_DISCONNECTED = 0x10000000
    CALIBRATION_ERROR = 0x40000000


# Payload lengths as sent (the bus-load model's figures).
LENGTHS = {"Heartbeat": 8, "Estop": 0, "Get_Error": 8, "Set_Axis_State": 8, "Get_Encoder_Estimates": 8,
           "Set_Controller_Mode": 8, "Set_Input_Pos": 8, "Set_Input_Torque": 4, "Clear_Errors": 1,
           "Set_Pos_Gain": 8, "Set_Vel_Gains": 8, "Get_Torques": 8}


def arbitration_id(node: int, cmd: int) -> int:
    return (node << NODE_SHIFT) | cmd


def split(arbitration: int) -> tuple[int, int]:
    return arbitration >> NODE_SHIFT, arbitration & 0x1F


def frame(node: int, cmd: Cmd, data: bytes = b"") -> can.Message:
    return codec_frame(arbitration_id(node, cmd), data, False)


def rtr(node: int, cmd: Cmd) -> can.Message:
    """A remote request (the ODrive answers it with the message): Get_Error, Get_Encoder_Estimates."""
    m = make_message(arbitration_id(node, cmd), b"", is_remote_frame=True)
    m.dlc = 8
    return m


def _finite(*xs: float) -> None:
    for x in xs:
        if x != x or x in (float("inf"), float("-inf")):
            raise FrameError(f"ODrive frame value {x!r} is not finite")


# Host -> axis ---------------------------------------------------------------------------
def set_axis_state(node: int, state: AxisState) -> can.Message:
    return frame(node, Cmd.SET_AXIS_STATE, struct.pack("<II", int(state), 0))


def set_controller_mode(node: int, control: ControlMode, inp: InputMode = InputMode.PASSTHROUGH) -> can.Message:
    return frame(node, Cmd.SET_CONTROLLER_MODE, struct.pack("<II", int(control), int(inp)))


def set_input_torque(node: int, torque_nm: float) -> can.Message:
    _finite(torque_nm)
    return frame(node, Cmd.SET_INPUT_TORQUE, struct.pack("<f", torque_nm))


def set_input_pos(node: int, pos_turns: float, vel_ff: float = 0.0, torque_ff: float = 0.0) -> can.Message:
    """Vel_FF and Torque_FF are int16 at 0.001 rev/s and 0.001 N m: outside +-32.767, a FrameError."""
    _finite(pos_turns, vel_ff, torque_ff)
    v, t = round(vel_ff * 1000), round(torque_ff * 1000)
    if not (-32768 <= v <= 32767 and -32768 <= t <= 32767):
        raise FrameError(f"ODrive Set_Input_Pos feed-forward outside int16 x 0.001: vel {vel_ff}, torque {torque_ff}")
    return frame(node, Cmd.SET_INPUT_POS, struct.pack("<fhh", pos_turns, v, t))


def set_pos_gain(node: int, pos_gain: float) -> can.Message:
    _finite(pos_gain)
    return frame(node, Cmd.SET_POS_GAIN, struct.pack("<fI", pos_gain, 0))


def set_vel_gains(node: int, vel_gain: float, vel_integrator_gain: float = 0.0) -> can.Message:
    _finite(vel_gain, vel_integrator_gain)
    return frame(node, Cmd.SET_VEL_GAINS, struct.pack("<ff", vel_gain, vel_integrator_gain))


def estop(node: int) -> can.Message:
    return frame(node, Cmd.ESTOP)


def clear_errors(node: int) -> can.Message:
    return frame(node, Cmd.CLEAR_ERRORS, b"\x00")


# Axis -> host ---------------------------------------------------------------------------
def heartbeat(node: int, error: int, state: int, result: int, traj_done: bool) -> can.Message:
    return frame(node, Cmd.HEARTBEAT, struct.pack("<IBBBx", error, state, result, int(traj_done)))


def encoder_estimates(node: int, pos: float, vel: float) -> can.Message:
    return frame(node, Cmd.GET_ENCODER_ESTIMATES, struct.pack("<ff", pos, vel))


def torques(node: int, target: float, estimate: float) -> can.Message:
    return frame(node, Cmd.GET_TORQUES, struct.pack("<ff", target, estimate))


def get_error(node: int, active: int, disarm_reason: int) -> can.Message:
    return frame(node, Cmd.GET_ERROR, struct.pack("<II", active, disarm_reason))


def unpack(fmt: str, data: bytes | bytearray, what: str) -> tuple:
    """struct.unpack of the payload's head; a FrameError if it is short."""
    need = struct.calcsize(fmt)
    if len(data) < need:
        raise FrameError(f"ODrive {what}: {len(data)} bytes, needs {need}")
    return struct.unpack_from(fmt, bytes(data))
