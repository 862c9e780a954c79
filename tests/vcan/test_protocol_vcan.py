"""Every message of the protocol through the kernel: the host's BusOwner in this process,
the emulated robot (`mrr-hil sim --bus socketcan --clock lockstep`) in its own, on vcan0.

Each host->node kind (COMMAND, SET_MODE, BRAKE, HOMING, CLEAR_FAULTS, PARAM_READ,
PARAM_WRITE, BASE_COMMAND, GRIPPER, SYNC, ESTOP, ESTOP_CLEAR) is sent by the host and the
robot's reaction observed as the protocol says (docs/protocol.md); each node->host kind
(FEEDBACK, HEARTBEAT, MODE_ACK, PARAM_VALUE, ODOMETRY, SPEEDS, the base's HEARTBEAT) is
received and decoded by the BusOwner. Then the kernel's receive filters: frames of a
foreign node never reach the host's socket.

The robot is in lockstep: its plant (and its clock: watchdogs, heartbeats) advances only
by the SYNCs the host sends, so every test drives it explicitly (`host.sync`).
"""
from __future__ import annotations

import os

import can
import pytest

from firmware_interface.types import (
    BaseCommand, Fault, GripperAction, JointCommand, Mode, ModeResult, ModuleState, ParamStatus,
)
from mrr_hil.robot.robot_description import load_robot
pytestmark = pytest.mark.vcan

SLOW = 10.0 if os.environ.get("MRR_HIL_VCAN_GUEST") == "1" else 1.0   # as in conftest
PERIOD = 0.02   # s of plant time per SYNC (conftest's Host.sync default)

ROBOT = load_robot()
START_Q = (0.0, 1.2, -2.2, 1.0, 0.0)    # the plant's start configuration (scene keyframe 'start')
HEARTBEAT_SYNCS = round(0.1 / PERIOD) + 1   # > one heartbeat period (10 Hz) of plant time


def hold_commands(host, modes: dict[int, Mode], torque: dict[int, float] | None = None):
    """One COMMAND per joint: the given mode (DISABLED for the others), zero torque unless given."""
    torque = torque or {}

    def frames(_cycle):
        out = []
        for j, joint in enumerate(host.joints):
            mode = modes.get(j, Mode.DISABLED)
            q = joint.feedback.position if joint.feedback is not None else START_Q[j]
            out.append(joint.command_frame(JointCommand(mode, torque.get(j, 0.0), q, 0.0)))
        return out
    return frames


def test_sync_answered_by_feedback_odometry_speeds_and_heartbeats(host):
    """SYNC -> FEEDBACK from every joint (each SYNC), ODOMETRY + SPEEDS from the base (every 10th),
    HEARTBEATs on the modules' own 10 Hz clock of plant time."""
    o = host.owner
    base_before = o.base.counters.frames_in
    seqs = []
    t0 = o.clock()
    for _ in range(12):
        host.sync()
        seqs.append([j.feedback.seq for j in host.joints])
    host.settle(0.1 * SLOW)
    # FEEDBACK: a new frame per SYNC, consecutive sequence numbers, nothing lost
    for a, b in zip(seqs, seqs[1:]):
        assert all((y - x) % 32 == 1 for x, y in zip(a, b)), seqs
    for i, j in enumerate(host.joints):
        fb = j.feedback
        assert fb.position == pytest.approx(START_Q[i], abs=0.3), (j.name, fb)
        assert abs(fb.velocity) < 0.5 and abs(fb.torque) < ROBOT.joints[i].max_torque
        assert j.counters.dropped == 0 and j.counters.malformed == 0
        assert j.feedback_time >= t0
    for i in (1, 2, 3):   # J2..J4 carry the arm's weight on their brakes: they did not move
        assert host.joints[i].feedback.position == pytest.approx(START_Q[i], abs=0.02)
    # J5 (vertical axis at the start) sits on its home switch
    assert host.joints[4].feedback.home_switch
    # ODOMETRY + SPEEDS: the base answers every 10th SYNC -> at least one of each in 12 SYNCs
    b = o.base
    assert b.odometry is not None and b.speeds is not None
    assert b.odometry.stamp >= t0 and b.speeds.stamp >= t0
    assert abs(b.odometry.x) < 0.5 and abs(b.odometry.y) < 0.5 and abs(b.odometry.yaw) < 0.5
    assert abs(b.speeds.speed) < 1e-3 and abs(b.speeds.left_track) < 1e-3 and abs(b.speeds.right_track) < 1e-3
    assert b.counters.dropped == 0
    # HEARTBEAT: 0.24 s of plant time -> at least two per node, with the protocol version
    for c in (*host.joints, b):
        assert c.status is not None and c.status.stamp >= t0, c.name
        assert c.status.protocol_version == host.codec.protocol.version and not c.version_mismatch
        assert c.liveness().alive
    assert b.counters.frames_in - base_before >= 2 + 2   # ODOMETRY + SPEEDS, two heartbeats
    for j in host.joints:
        assert j.status.state is ModuleState.READY and j.mode is Mode.DISABLED and j.status.brake_engaged
        assert j.status.homed
    assert b.status.state is ModuleState.READY and b.status.faults == Fault.NONE
    assert o.counters.malformed == 0 and o.counters.unknown_ids == 0 and o.counters.error_frames == 0


def test_set_mode_command_watchdog_and_clear_faults(host):
    """SET_MODE -> MODE_ACK with the mode the module really is in; COMMAND drives the joint and
    feeds its watchdog; without COMMANDs the watchdog latches; CLEAR_FAULTS clears it."""
    j1 = host.joints[0]
    # PASSIVE: the module applies the COMMAND's torque (J1's axis is vertical: no gravity)
    ack = host.set_mode(0, Mode.PASSIVE)
    assert (ack.requested, ack.actual, ack.result) == (Mode.PASSIVE, Mode.PASSIVE, ModeResult.OK)
    assert j1.mode is Mode.PASSIVE
    host.sync(1, hold_commands(host, {0: Mode.PASSIVE}))
    q0 = j1.feedback.position
    host.sync(5, hold_commands(host, {0: Mode.PASSIVE}, {0: 6.0}))
    assert j1.feedback.velocity > 0.05, j1.feedback
    assert j1.feedback.position > q0 + 0.002, (q0, j1.feedback)
    host.sync(5, hold_commands(host, {0: Mode.PASSIVE}, {0: -6.0}))   # and back, roughly
    # a COMMAND meant for another mode is refused by the module: it stays PASSIVE, no fault
    host.sync(1, hold_commands(host, {0: Mode.ACTIVE}))   # 40 ms without an accepted one: < 50 ms
    t0 = host.owner.clock()
    host.sync(HEARTBEAT_SYNCS, hold_commands(host, {0: Mode.PASSIVE}))
    host.expect(host.fresh_status(j1, t0), "a J1 heartbeat")
    assert j1.status.state is ModuleState.READY and j1.status.mode is Mode.PASSIVE
    assert j1.status.faults == Fault.NONE and not j1.status.brake_engaged

    # POST_ACTIVE without COMMANDs: the watchdog (50 ms of plant time) latches, the module brakes
    ack = host.set_mode(0, Mode.POST_ACTIVE)
    assert (ack.actual, ack.result) == (Mode.POST_ACTIVE, ModeResult.OK)
    t0 = host.owner.clock()
    n = host.sync_until(host.fresh_status(j1, t0, lambda s: s.state is ModuleState.FAULT), "J1 watchdog fault",
                        2 * HEARTBEAT_SYNCS)           # SYNCs only
    assert n >= 3                                       # not before 50 ms of plant time
    assert Fault.WATCHDOG in j1.status.faults and j1.status.mode is Mode.BRAKED and j1.status.brake_engaged
    ack = host.set_mode(0, Mode.POST_ACTIVE)  # refused while faulted, and says where it is
    assert (ack.requested, ack.actual, ack.result) == (Mode.POST_ACTIVE, Mode.BRAKED, ModeResult.FAULTED)
    # CLEAR_FAULTS answers with a heartbeat at once: READY, braked, waiting for a mode
    t0 = host.owner.clock()
    j1.clear_faults()
    host.expect(host.fresh_status(j1, t0), "J1 heartbeat after CLEAR_FAULTS")
    assert j1.status.state is ModuleState.READY and j1.status.faults == Fault.NONE
    assert j1.status.mode is Mode.BRAKED and j1.status.brake_engaged
    # with COMMANDs every cycle the same mode holds for longer than the watchdog timeout
    assert host.set_mode(0, Mode.POST_ACTIVE).result is ModeResult.OK
    t0 = host.owner.clock()
    host.sync(HEARTBEAT_SYNCS, hold_commands(host, {0: Mode.POST_ACTIVE}))
    host.expect(host.fresh_status(j1, t0), "a J1 heartbeat")
    assert j1.status.state is ModuleState.READY and j1.status.mode is Mode.POST_ACTIVE, j1.status
    assert host.owner.counters.malformed == 0


def test_brake_and_homing(host):
    """BRAKE and HOMING are answered by a heartbeat at once; homing in POST_ACTIVE un-homes the
    module until its switch closes (J5 starts on it), and is refused in DISABLED."""
    j5 = host.joints[4]
    # HOMING in DISABLED: refused, still homed
    t0 = host.owner.clock()
    j5.home(direction=1, speed=0.05)
    host.expect(host.fresh_status(j5, t0), "J5 heartbeat after HOMING")
    assert j5.status.homed and j5.status.mode is Mode.DISABLED
    # BRAKE release in DISABLED is allowed (amplifier off, brake off), engage again
    t0 = host.owner.clock()
    j5.brake(False)
    host.expect(host.fresh_status(j5, t0), "J5 heartbeat after BRAKE(0)")
    assert not j5.status.brake_engaged and j5.status.mode is Mode.DISABLED
    t0 = host.owner.clock()
    j5.brake(True)
    host.expect(host.fresh_status(j5, t0), "J5 heartbeat after BRAKE(1)")
    assert j5.status.brake_engaged

    # POST_ACTIVE: HOMING starts (homed drops) and ends on the home switch (homed again)
    assert host.set_mode(4, Mode.POST_ACTIVE).result is ModeResult.OK
    t0 = host.owner.clock()
    j5.home(direction=1, speed=0.05)
    host.expect(host.fresh_status(j5, t0), "J5 heartbeat after HOMING")
    assert not j5.status.homed and j5.status.mode is Mode.POST_ACTIVE
    # while homing, a switch to ACTIVE is refused as an illegal transition
    ack = host.set_mode(4, Mode.ACTIVE)
    assert (ack.actual, ack.result) == (Mode.POST_ACTIVE, ModeResult.ILLEGAL_TRANSITION)
    t0 = host.owner.clock()
    host.sync_until(host.fresh_status(j5, t0, lambda s: s.homed), "J5 homed on its switch", 2 * HEARTBEAT_SYNCS,
                    hold_commands(host, {4: Mode.POST_ACTIVE}))
    assert j5.status.state is ModuleState.READY and j5.status.faults == Fault.NONE
    assert abs(j5.feedback.position) < 0.01 and j5.feedback.home_switch
    # BRAKE in POST_ACTIVE backs the hold: brake on, mode kept
    t0 = host.owner.clock()
    j5.brake(True)
    host.expect(host.fresh_status(j5, t0), "J5 heartbeat after BRAKE(1)")
    assert j5.status.brake_engaged and j5.status.mode is Mode.POST_ACTIVE
    # BRAKE in PASSIVE: the module goes BRAKED
    assert host.set_mode(0, Mode.PASSIVE).result is ModeResult.OK
    t0 = host.owner.clock()
    host.joints[0].brake(True)
    host.expect(host.fresh_status(host.joints[0], t0), "J1 heartbeat after BRAKE(1)")
    assert host.joints[0].status.mode is Mode.BRAKED and host.joints[0].status.brake_engaged


def test_parameters_read_write(host):
    """PARAM_READ / PARAM_WRITE -> PARAM_VALUE with the value and a status, joints and base."""
    j2, j3, base = host.joints[1], host.joints[2], host.base
    p = host.param(j3, "gear_ratio")
    assert p.status is ParamStatus.OK and p.value == pytest.approx(ROBOT.joints[2].gear_ratio)
    p = host.param(j2, "watchdog_timeout")
    assert p.status is ParamStatus.OK and p.value == pytest.approx(0.05)
    p = host.param(j2, "kp", 12.5)
    assert p.status is ParamStatus.OK and p.value == pytest.approx(12.5)
    assert host.param(j2, "kp").value == pytest.approx(12.5)
    assert host.param(j2, "kp", 0.0).value == 0.0
    p = host.param(j3, "gear_ratio", 99.0)
    assert p.status is ParamStatus.READ_ONLY and p.value == pytest.approx(ROBOT.joints[2].gear_ratio)
    p = host.param(j2, "position_lower", 3.0)         # above position_upper
    assert p.status is ParamStatus.OUT_OF_RANGE and p.value == pytest.approx(ROBOT.joints[1].lower)
    p = host.param(j2, "max_speed")                   # a base parameter asked of a joint
    assert p.status is ParamStatus.UNKNOWN_PARAMETER
    p = host.param(base, "max_speed")
    assert p.status is ParamStatus.OK and p.value == pytest.approx(ROBOT.base.max_speed)
    assert host.param(base, "max_speed", 0.3).value == pytest.approx(0.3)
    assert host.param(base, "max_speed", ROBOT.base.max_speed).status is ParamStatus.OK
    assert host.owner.counters.malformed == 0 and host.owner.counters.unknown_ids == 0


def test_base_command_and_gripper(host):
    """BASE_COMMAND drives the tracks (SPEEDS, ODOMETRY follow); its 100 ms watchdog latches
    without commands; GRIPPER is obeyed (its sensors report the truth: 0.4 m from the knob, a
    closing gripper does not grasp)."""
    base = host.base
    # the base reports after every SYNC for this test (feedback_divider 10 by default)
    assert host.param(base, "feedback_divider", 1).status is ParamStatus.OK
    try:
        # GRIPPER CLOSE + TURN_KNOB in the air: nothing to grasp at the start configuration
        base.gripper(GripperAction.CLOSE)
        base.gripper(GripperAction.TURN_KNOB, 0.9)
        t0 = host.owner.clock()
        host.sync_until(host.fresh_status(base, t0), "a base heartbeat", 2 * HEARTBEAT_SYNCS)
        assert not base.status.gripper_closed and not base.status.knob_turned
        assert base.status.state is ModuleState.READY
        base.gripper(GripperAction.RELEASE_KNOB)
        base.gripper(GripperAction.OPEN)
        assert base.odometry is not None and base.odometry.stamp >= t0
        x0 = base.odometry.x

        # backwards at 0.1 m/s (away from the door): ramped at 0.5 m/s^2, reached in 0.2 s
        back = BaseCommand(-0.1, 0.0, True)
        host.sync(15, lambda _c: [base.command_frame(back)])
        assert base.speeds.speed == pytest.approx(-0.1, abs=0.02), base.speeds
        assert base.speeds.left_track == pytest.approx(-0.1, abs=0.02)
        assert base.speeds.right_track == pytest.approx(-0.1, abs=0.02)
        assert base.odometry.x < x0 - 0.005, (x0, base.odometry)
        assert base.status.state is ModuleState.READY
        # turning in place: the tracks run in opposite directions
        turn = BaseCommand(0.0, 0.4, True)
        host.sync(15, lambda _c: [base.command_frame(turn)])
        assert base.speeds.yaw_rate == pytest.approx(0.4, abs=0.08), base.speeds
        assert abs(base.speeds.speed) < 0.03
        assert base.speeds.left_track < -0.02 < 0.02 < base.speeds.right_track
        # the watchdog: enabled, but no command for > 100 ms of plant time
        t0 = host.owner.clock()
        n = host.sync_until(host.fresh_status(base, t0, lambda s: s.state is ModuleState.FAULT),
                            "base watchdog fault", 3 * HEARTBEAT_SYNCS)          # SYNCs only
        assert n >= 5                                                          # not before 100 ms
        assert Fault.WATCHDOG in base.status.faults
        t0 = host.owner.clock()
        base.clear_faults()
        host.expect(host.fresh_status(base, t0), "base heartbeat after CLEAR_FAULTS")
        assert base.status.state is ModuleState.READY and base.status.faults == Fault.NONE
        assert base.counters.malformed == 0 and base.counters.dropped == 0
    finally:
        assert host.param(base, "feedback_divider", 10).status is ParamStatus.OK


def test_estop_and_clear(host):
    """ESTOP latches in every node (joints BRAKED, refusing enabled modes), ESTOP_CLEAR releases."""
    nodes = [*host.joints, host.base]
    assert host.set_mode(0, Mode.POST_ACTIVE).result is ModeResult.OK
    t0 = host.owner.clock()
    host.owner.estop(reason=7)
    host.expect(lambda: all(host.fresh_status(c, t0)() for c in nodes), "a heartbeat from every node after ESTOP")
    for c in nodes:
        assert c.status.state is ModuleState.ESTOP and Fault.ESTOP in c.status.faults, c.name
    for j in host.joints:
        assert j.status.mode is Mode.BRAKED and j.status.brake_engaged
    # latched: COMMANDs and SYNCs do not release it, an enabled mode is refused with the real mode
    host.sync(HEARTBEAT_SYNCS, hold_commands(host, {0: Mode.POST_ACTIVE}))
    assert all(c.status.state is ModuleState.ESTOP for c in nodes)
    ack = host.set_mode(0, Mode.POST_ACTIVE)
    assert (ack.requested, ack.actual, ack.result) == (Mode.POST_ACTIVE, Mode.BRAKED, ModeResult.ESTOPPED)
    # CLEAR_FAULTS does not clear the e-stop
    t0 = host.owner.clock()
    host.joints[0].clear_faults()
    host.expect(host.fresh_status(host.joints[0], t0), "J1 heartbeat after CLEAR_FAULTS")
    assert host.joints[0].status.state is ModuleState.ESTOP
    t0 = host.owner.clock()
    host.owner.estop_clear()
    host.expect(lambda: all(host.fresh_status(c, t0)() for c in nodes), "a heartbeat from every node after ESTOP_CLEAR")
    for c in nodes:
        assert c.status.state is ModuleState.READY and c.status.faults == Fault.NONE, (c.name, c.status)
    assert host.set_mode(0, Mode.POST_ACTIVE).result is ModeResult.OK


def test_kernel_filters_keep_foreign_nodes_out(host, vcan_bus):
    """The host's socket is filtered in the kernel: a foreign node's frames never reach it
    (frames_in and filtered stay), our nodes' frames do."""
    o = host.owner
    assert o.kernel_filters is True and getattr(o.bus, "_is_filtered", False)
    host.settle(0.1 * SLOW)
    spy = vcan_bus()                      # unfiltered: proves the frames were on the bus
    foreign = vcan_bus()
    before = (o.counters.frames_in, o.counters.filtered, o.counters.unknown_ids, o.counters.malformed)
    ids = [(n << 5) | cmd for n in (6, 7, 9, 20, 63) for cmd in (2, 3, 5, 11)]
    for arb in ids:                       # they look like FEEDBACK / HEARTBEAT / MODE_ACK / PARAM_VALUE
        foreign.send(can.Message(arbitration_id=arb, is_extended_id=False, data=bytes(7)), timeout=1.0)
    seen = []
    while len(seen) < len(ids) and (m := spy.recv(timeout=5.0 * SLOW)) is not None:
        if m.arbitration_id in ids:
            seen.append(m.arbitration_id)
    assert seen == ids
    host.settle(0.3 * SLOW)
    after = (o.counters.frames_in, o.counters.filtered, o.counters.unknown_ids, o.counters.malformed)
    assert after == before, f"foreign frames reached the host: {before} -> {after}"
    # our nodes' frames do: the robot's answers to a PARAM_READ per node
    for c in (*host.joints, host.base):
        n0 = c.counters.frames_in
        assert host.param(c, "heartbeat_rate").value == pytest.approx(10.0)
        assert c.counters.frames_in == n0 + 1
    assert o.counters.frames_in == before[0] + 6 and o.counters.filtered == 0
