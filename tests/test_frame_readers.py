"""The recorder's frame readers (MCAP joint states of MIT, ODrive and CiA 402 modules) read a frame as the
loop's own driver does: the same frame into both, the same SI values at the joint."""
from __future__ import annotations

import math
import struct

import pytest

from drivers_harness import Harness
from firmware_interface import cia402_protocol as cp
from firmware_interface import odrive_protocol as op
from firmware_interface.frames import codec_frame
from firmware_interface.mit_protocol import ENTER_MOTOR_MODE, EXIT_MOTOR_MODE
from firmware_interface.protocol import FrameError


@pytest.fixture
def mixed(virtual_channel):
    h = Harness("robot-mixed.toml", virtual_channel)
    yield h
    h.close()


@pytest.fixture
def cia402(virtual_channel):
    h = Harness("robot-cia402.toml", virtual_channel)
    yield h
    h.close()


def _same_feedback(driver, msg, reading) -> None:
    driver.on_frame(msg, 1.0)
    fb = driver.feedback
    assert (reading.position, reading.velocity) == pytest.approx((fb.position, fb.velocity), rel=1e-12, abs=1e-12)


def test_mit_reply_command_and_mode_frames(mixed):
    mit = mixed.system.owner.joints[1]
    assert mit.protocol == "mit"
    reader = mit.frame_reader()
    reply = mit.codec.reply(0.4, -1.2, 7.5)
    r = reader.read(reply.arbitration_id, bytes(reply.data))
    assert r.kind == "MIT_Reply" and r.mode_ack is None
    assert (r.position, r.velocity, r.torque) == pytest.approx((0.4, -1.2, 7.5), abs=0.08)    # 12-bit torque
    _same_feedback(mit, reply, r)
    # Another module's reply on the same master id is not this joint's.
    other = bytearray(reply.data)
    other[0] = (other[0] + 1) & 0xFF
    assert reader.read(reply.arbitration_id, bytes(other)) is None
    # A mode frame, then the reply that answers it: acknowledged.
    enter = mit.codec.special(ENTER_MOTOR_MODE)
    assert reader.read(enter.arbitration_id, bytes(enter.data)).mode_command == "MOTOR"
    assert reader.read(reply.arbitration_id, bytes(reply.data)).mode_ack == "MOTOR"
    assert reader.read(reply.arbitration_id, bytes(reply.data)).mode_ack is None
    ex = reader.read(enter.arbitration_id, bytes(mit.codec.special(EXIT_MOTOR_MODE).data))
    assert (ex.kind, ex.mode_command, ex.torque_command) == ("Exit_Motor_Mode", "REST", 0.0)
    cmd = mit.codec.command_fields(0.1, 0.0, 0.0, 0.0, -12.0)
    assert reader.read(cmd.arbitration_id, bytes(cmd.data)).torque_command == pytest.approx(-12.0, abs=0.08)
    with pytest.raises(FrameError):
        reader.read(reply.arbitration_id, bytes(reply.data)[:5])


def test_odrive_readings_are_at_the_joint_through_the_gear(mixed):
    od = mixed.system.owner.joints[2]
    assert od.protocol == "odrive" and od.gear != 1.0
    reader = od.frame_reader()
    enc = op.encoder_estimates(od.node, 3.0, -0.5)            # motor turns, turns/s
    r = reader.read(enc.arbitration_id, bytes(enc.data))
    assert r.kind == "Get_Encoder_Estimates"
    assert (r.position, r.velocity) == pytest.approx((3.0 * 2 * math.pi / od.gear, -0.5 * 2 * math.pi / od.gear))
    _same_feedback(od, enc, r)
    tq = op.torques(od.node, 0.2, 0.25)                       # motor N m
    assert reader.read(tq.arbitration_id, bytes(tq.data)).torque == pytest.approx(0.25 * od.gear)
    cmd = op.set_input_torque(od.node, 0.1)
    assert reader.read(cmd.arbitration_id, bytes(cmd.data)).torque_command == pytest.approx(0.1 * od.gear)
    hb = op.heartbeat(od.node, 0, int(op.AxisState.CLOSED_LOOP_CONTROL), 0, False)
    assert reader.read(hb.arbitration_id, bytes(hb.data)).mode_ack == "CLOSED_LOOP_CONTROL"
    hb = op.heartbeat(od.node, int(op.AxisError.WATCHDOG_TIMER_EXPIRED), int(op.AxisState.IDLE), 0, False)
    assert reader.read(hb.arbitration_id, bytes(hb.data)).mode_ack.startswith("IDLE (error 0x")
    req = op.set_axis_state(od.node, op.AxisState.IDLE)
    assert reader.read(req.arbitration_id, bytes(req.data)).mode_command == "IDLE"
    assert reader.read(op.rtr(od.node, op.Cmd.GET_ERROR).arbitration_id, b"").kind == "Get_Error (request)"
    assert reader.read(op.arbitration_id(od.node + 1, op.Cmd.HEARTBEAT), bytes(hb.data)) is None


def test_cia402_pdos_as_configured_and_the_torque_the_host_commands(cia402):
    drive = cia402.system.owner.joints[3]
    assert drive.protocol == "cia402" and drive.configured
    reader = drive.frame_reader()
    ids = cp.drive_ids(drive.node)
    inc = drive.encoder_counts / (2 * math.pi)
    t1 = codec_frame(ids["TPDO1"], struct.pack("<ii", round(0.7 * inc), round(-0.3 * inc)), False)
    r = reader.read(t1.arbitration_id, bytes(t1.data))
    assert r.kind == "TPDO1" and (r.position, r.velocity) == pytest.approx((0.7, -0.3), abs=1e-4)
    _same_feedback(drive, t1, r)
    sw = 0x0027                                               # operation enabled
    t2 = codec_frame(ids["TPDO2"], struct.pack("<Hbh", sw, int(cp.OpMode.CST), 250), False)
    r = reader.read(t2.arbitration_id, bytes(t2.data))
    assert r.torque == pytest.approx(0.25 * drive.rated) and r.mode_ack == "OPERATION_ENABLED CST"
    rp1 = codec_frame(ids["RPDO1"], struct.pack("<Hh", 0x000F, -100), False)
    assert reader.read(rp1.arbitration_id, bytes(rp1.data)).torque_command == pytest.approx(-0.1 * drive.rated)
    # In CSP the torque offset of RPDO2 is the command, RPDO1's target torque (then 0) is not.
    rp2 = codec_frame(ids["RPDO2"], struct.pack("<ihb", 1000, 40, int(cp.OpMode.CSP)), False)
    r = reader.read(rp2.arbitration_id, bytes(rp2.data))
    assert r.mode_command == "CSP" and r.torque_command == pytest.approx(0.04 * drive.rated)
    rp1 = codec_frame(ids["RPDO1"], struct.pack("<Hh", 0x000F, 0), False)
    assert reader.read(rp1.arbitration_id, bytes(rp1.data)).torque_command is None
    assert reader.read(ids["HEARTBEAT"], b"\x05").kind == "HEARTBEAT"
    assert reader.shared_names == {cp.SYNC_ID: "CANopen.SYNC"}
    with pytest.raises(FrameError):
        reader.read(t1.arbitration_id, bytes(t1.data)[:6])
