"""DBC files for the other protocols' frames, so candump logs of a robot decode with plain cantools.

For a CiA 402 drive the EDS (firmware_interface/cia402_drive.eds) is the description; the DBC written
here is the part of it candump needs: the PDOs as this project maps them, with SI scales
(firmware_interface/cia402_pdos.dbc is robot-cia402.toml's).

The MIT frames' scales are each model's ranges, and an ODrive's identifiers its node id: both DBCs
are written for a robot's modules (`mrr-hil dbc --robot FILE`); the shipped ones
(firmware_interface/mit_mode.dbc, odrive_cansimple.dbc) are those of mrr_hil/data/robot-mit.toml and
robot-odrive.toml, and tests/test_dbc_export.py checks they are what this module writes.

    python -m cantools decode firmware_interface/odrive_cansimple.dbc < candump.log

MIT caveats a DBC cannot express: the enter/exit/zero frames share the command's identifier (they
decode as a command with every field at its maximum), and the replies of every module on one master id
are told apart by their first byte (a multiplexer here).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from cantools.database import Database
from cantools.database.can import Message, Signal
from cantools.database.conversion import BaseConversion

from firmware_interface import odrive_protocol as op
from firmware_interface.mit_protocol import MitRanges


@dataclass(frozen=True)
class MitNode:
    name: str
    can_id: int
    master_id: int
    ranges: MitRanges


def _scaled(name: str, start: int, bits: int, lo: float, hi: float, unit: str, **kw) -> Signal:
    scale = (hi - lo) / ((1 << bits) - 1)
    return Signal(name, start, bits, "big_endian", False, conversion=BaseConversion.factory(scale, lo),
                  minimum=lo, maximum=hi, unit=unit, **kw)


def _truncated(name: str, start: int, bits: int, lo: float, hi: float, unit: str, **kw) -> Signal:
    """A reply field the firmware truncated (float_to_uint): each integer read at its bin's centre, as
    the host reads it (mit_protocol.from_uint_truncated), not at the lower edge, half a step low. The
    top integer, the host's `hi`, reads half a step above it here: a DBC has one linear scale."""
    scale = (hi - lo) / ((1 << bits) - 1)
    return Signal(name, start, bits, "big_endian", False, conversion=BaseConversion.factory(scale, lo + scale / 2),
                  minimum=lo, maximum=hi, unit=unit, **kw)


def mit_database(nodes: Sequence[MitNode]) -> Database:
    """A command message per module (its CAN id) and one reply message per master id, multiplexed by
    the motor id in its first byte.  Big-endian fields, as the firmware packs them."""
    messages = []
    for n in nodes:
        r = n.ranges
        messages.append(Message(n.can_id, f"{n.name}_MIT_Command", 8, [
            _scaled("Position", 7, 16, r.p_min, r.p_max, "rad"),
            _scaled("Velocity", 23, 12, r.v_min, r.v_max, "rad/s"),
            _scaled("Kp", 27, 12, r.kp_min, r.kp_max, "N.m/rad"),
            _scaled("Kd", 47, 12, r.kd_min, r.kd_max, "N.m.s/rad"),
            _scaled("Torque", 51, 12, r.t_min, r.t_max, "N.m")],
            comment="FF FF FF FF FF FF FF FC/FD/FE on this id: enter/exit motor mode, zero position"))
    for master in sorted({n.master_id for n in nodes}):
        sigs = [Signal("Motor_ID", 7, 8, "big_endian", False, is_multiplexer=True)]
        for n in nodes:
            if n.master_id != master:
                continue
            r, mux = n.ranges, dict(multiplexer_ids=[n.can_id], multiplexer_signal="Motor_ID")
            sigs += [_truncated(f"{n.name}_Position", 15, 16, r.p_min, r.p_max, "rad", **mux),
                     _truncated(f"{n.name}_Velocity", 31, 12, r.v_min, r.v_max, "rad/s", **mux),
                     _truncated(f"{n.name}_Torque", 35, 12, r.t_min, r.t_max, "N.m", **mux)]
        messages.append(Message(master, f"MIT_Reply_0x{master:03X}", 6, sigs,
                                comment="every MIT module's answer to each frame it receives"))
    return Database(messages)


def _u32(name: str, start: int, bits: int = 32) -> Signal:
    return Signal(name, start, bits, "little_endian", False)


def _f32(name: str, start: int, unit: str) -> Signal:
    return Signal(name, start, 32, "little_endian", True, conversion=BaseConversion.factory(1, 0, is_float=True),
                  unit=unit)


def odrive_database(nodes: Sequence[tuple[str, int]]) -> Database:
    """The CAN Simple messages this project sends and reads, per axis (name, node id): ODrive's
    published layouts (odrive-cansimple 0.6.10), Set_Input_Torque as the 4 bytes sent."""
    messages = []
    for name, node in nodes:
        def m(cmd: op.Cmd, title: str, length: int, signals: list[Signal]) -> Message:
            return Message(op.arbitration_id(node, cmd), f"{name}_{title}", length, signals)
        messages += [
            m(op.Cmd.HEARTBEAT, "Heartbeat", 8, [_u32("Axis_Error", 0), _u32("Axis_State", 32, 8),
                                                 _u32("Procedure_Result", 40, 8), _u32("Trajectory_Done_Flag", 48, 1)]),
            m(op.Cmd.ESTOP, "Estop", 0, []),
            m(op.Cmd.GET_ERROR, "Get_Error", 8, [_u32("Active_Errors", 0), _u32("Disarm_Reason", 32)]),
            m(op.Cmd.SET_AXIS_STATE, "Set_Axis_State", 8, [_u32("Axis_Requested_State", 0)]),
            m(op.Cmd.GET_ENCODER_ESTIMATES, "Get_Encoder_Estimates", 8,
              [_f32("Pos_Estimate", 0, "rev"), _f32("Vel_Estimate", 32, "rev/s")]),
            m(op.Cmd.SET_CONTROLLER_MODE, "Set_Controller_Mode", 8, [_u32("Control_Mode", 0), _u32("Input_Mode", 32)]),
            m(op.Cmd.SET_INPUT_POS, "Set_Input_Pos", 8, [
                _f32("Input_Pos", 0, "rev"),
                Signal("Vel_FF", 32, 16, "little_endian", True, conversion=BaseConversion.factory(0.001, 0), unit="rev/s"),
                Signal("Torque_FF", 48, 16, "little_endian", True, conversion=BaseConversion.factory(0.001, 0),
                       unit="N.m")]),
            m(op.Cmd.SET_INPUT_TORQUE, "Set_Input_Torque", 4, [_f32("Input_Torque", 0, "N.m")]),
            m(op.Cmd.CLEAR_ERRORS, "Clear_Errors", 1, [_u32("Identify", 0, 8)]),
            m(op.Cmd.SET_POS_GAIN, "Set_Pos_Gain", 8, [_f32("Pos_Gain", 0, "(rev/s)/rev")]),
            m(op.Cmd.SET_VEL_GAINS, "Set_Vel_Gains", 8, [_f32("Vel_Gain", 0, "N.m/(rev/s)"),
                                                         _f32("Vel_Integrator_Gain", 32, "N.m/rev")]),
            m(op.Cmd.GET_TORQUES, "Get_Torques", 8, [_f32("Torque_Target", 0, "N.m"), _f32("Torque_Estimate", 32, "N.m")]),
        ]
    return Database(messages)


@dataclass(frozen=True)
class Cia402Node:
    name: str
    node: int
    encoder_counts: int          # 0x608F: increments per revolution
    rated_torque_nm: float       # 0x6076: the per mille torques' unit


_TITLE = {0x6040: "Controlword", 0x6041: "Statusword", 0x6060: "Modes_of_operation",
          0x6061: "Modes_of_operation_display", 0x6064: "Position_actual_value", 0x606C: "Velocity_actual_value",
          0x6071: "Target_torque", 0x6077: "Torque_actual_value", 0x607A: "Target_position", 0x60B2: "Torque_offset"}


def cia402_database(nodes: Sequence[Cia402Node], eds: str | None = None) -> Database:
    """The PDOs this project maps on each CiA 402 drive (cia402_protocol.RPDO_MAPS / TPDO_MAPS), their
    signals typed from the drive's EDS (its data types and names) and scaled to SI (increments -> rad with
    the joint's encoder, per mille -> N m with its rated torque); EMCY, heartbeat and SYNC too. The
    EDS is the drive's full description; this is what candump needs of it."""
    import canopen

    from firmware_interface import cia402_protocol as cp
    od = canopen.import_od(eds or str(cp.eds_path()), 1)
    signed = {0x02, 0x03, 0x04}
    # (NMT is left out: its identifier 0x000 is mrr_joint.dbc's ESTOP, the two told apart only by length.)
    messages = [Message(cp.SYNC_ID, "CANopen_SYNC", 0, [])]
    for n in nodes:
        rad = 2 * 3.141592653589793 / n.encoder_counts
        unit = {0x6064: (rad, "rad"), 0x607A: (rad, "rad"), 0x606C: (rad, "rad/s"),
                0x6071: (n.rated_torque_nm / 1000, "N.m"), 0x6077: (n.rated_torque_nm / 1000, "N.m"),
                0x60B2: (n.rated_torque_nm / 1000, "N.m")}
        ids = cp.drive_ids(n.node)
        for kind, maps in (("RPDO", cp.RPDO_MAPS), ("TPDO", cp.TPDO_MAPS)):
            for number, entries in maps.items():
                sigs, start = [], 0
                for index, _sub, bits in entries:
                    var = od[index]
                    scale, u = unit.get(index, (1, None))
                    sigs.append(Signal(_TITLE.get(index, var.name.replace(" ", "_")), start, bits, "little_endian",
                                       var.data_type in signed, conversion=BaseConversion.factory(scale, 0), unit=u,
                                       comment=f"0x{index:04X} {var.name}"))
                    start += bits
                messages.append(Message(ids[f"{kind}{number}"], f"{n.name}_{kind}{number}", start // 8, sigs))
        messages += [
            Message(ids["EMCY"], f"{n.name}_EMCY", 8, [_u32("Error_code", 0, 16), _u32("Error_register", 16, 8)]),
            Message(ids["HEARTBEAT"], f"{n.name}_Heartbeat", 1, [_u32("NMT_state", 0, 7)]),
        ]
    return Database(messages)


def dbc_text(db: Database) -> str:
    return db.as_dbc_string()
