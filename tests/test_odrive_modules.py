"""ODrive CAN Simple: the frames, the emulated axis as ODrive documents it, and the host driver behind
the control loop's one contract (modes acknowledged by heartbeats, the axis' own hold, errors, e-stop)."""
from __future__ import annotations

import math
import struct

import pytest

from drivers_harness import Harness
from firmware_interface import odrive_protocol as op
from firmware_interface.odrive_firmware import OdriveFirmware
from firmware_interface.odrive_protocol import AxisError, AxisState, Cmd, ControlMode
from firmware_interface.protocol import FrameError
from mrr_hil.control.joint_modes import HostMode


class _S:
    def __init__(self, q=0.0, qd=0.0):
        self.position, self.velocity, self.torque = q, qd, 0.0
        self.limit_lower = self.limit_upper = self.home_switch = False


def test_frames_follow_odrives_layouts():
    # ODrive's own example: node 1, Set_Axis_State(CLOSED_LOOP_CONTROL) is id 0x027, '<I' 8 first.
    m = op.set_axis_state(1, AxisState.CLOSED_LOOP_CONTROL)
    assert m.arbitration_id == 0x027 and bytes(m.data[:4]) == struct.pack("<I", 8)
    assert op.set_input_torque(3, 0.5).arbitration_id == 3 << 5 | 0x0E
    assert bytes(op.set_input_pos(1, 2.0, 0.25, -1.5).data) == struct.pack("<fhh", 2.0, 250, -1500)
    with pytest.raises(FrameError):
        op.set_input_pos(1, 0.0, 0.0, 40.0)           # Torque_FF is int16 x 0.001 N m
    with pytest.raises(FrameError):
        op.set_input_torque(1, float("nan"))
    hb = op.heartbeat(2, int(AxisError.WATCHDOG_TIMER_EXPIRED), 1, 3, False)
    assert hb.arbitration_id == 0x041 and struct.unpack("<IBB", bytes(hb.data[:6])) == (0x1000000, 1, 3)


def _armed(fw: OdriveFirmware, mode: ControlMode, now: float = 0.0) -> None:
    fw.receive_frame(op.set_controller_mode(fw.node, mode), now)
    fw.receive_frame(op.set_axis_state(fw.node, AxisState.CLOSED_LOOP_CONTROL), now)


def test_axis_torque_control_is_at_the_motor_and_its_brake_engages_while_idle():
    fw = OdriveFirmware(1, gear_ratio=100.0, max_torque=30.0, max_velocity=2.0)
    a = fw.actuate(0.0, _S())
    assert fw.state is AxisState.IDLE and a.brake and a.torque == 0.0
    _armed(fw, ControlMode.TORQUE_CONTROL)
    fw.receive_frame(op.set_input_torque(1, 0.1), 0.0)      # 0.1 N m at the motor
    a = fw.actuate(0.001, _S())
    assert a.torque == pytest.approx(10.0) and not a.brake   # 10 N m at the joint
    fw.receive_frame(op.set_input_torque(1, 5.0), 0.001)
    assert fw.actuate(0.002, _S()).torque == pytest.approx(30.0)   # its current limit


def test_axis_position_cascade_holds_with_its_own_gains():
    fw = OdriveFirmware(1, gear_ratio=100.0, max_torque=30.0, max_velocity=2.0)
    fw.receive_frame(op.set_pos_gain(1, 20.0), 0.0)
    fw.receive_frame(op.set_vel_gains(1, 0.02, 0.0), 0.0)
    fw.receive_frame(op.set_input_pos(1, 100.0 * 0.01 / (2 * math.pi), 0.0, 0.05), 0.0)   # 0.01 rad at the joint
    _armed(fw, ControlMode.POSITION_CONTROL)
    t = fw.actuate(0.001, _S(0.0, 0.0)).torque
    # motor: 0.02 * 20 * (0.15915 turns) + 0.05 = 0.1137 N m -> x100 at the joint
    assert t == pytest.approx(100.0 * (0.02 * 20.0 * 100.0 * 0.01 / (2 * math.pi) + 0.05), rel=1e-6)
    assert fw.actuate(0.002, _S(0.0, 0.05)).torque < t                # its velocity term damps


def test_watchdog_is_fed_by_any_frame_and_disarms_the_axis_when_starved():
    fw = OdriveFirmware(1, gear_ratio=100.0, max_torque=30.0, max_velocity=2.0, watchdog_timeout=0.05)
    _armed(fw, ControlMode.TORQUE_CONTROL)
    fw.receive_frame(op.rtr(1, Cmd.GET_ENCODER_ESTIMATES), 0.04)     # a request feeds it too
    fw.actuate(0.08, _S())
    assert fw.state is AxisState.CLOSED_LOOP_CONTROL
    a = fw.actuate(0.0901, _S())
    assert fw.state is AxisState.IDLE and fw.error & AxisError.WATCHDOG_TIMER_EXPIRED and a.brake
    assert fw.disarm_reason == AxisError.WATCHDOG_TIMER_EXPIRED
    fw.receive_frame(op.set_axis_state(1, AxisState.CLOSED_LOOP_CONTROL), 0.1)
    assert fw.state is AxisState.IDLE                                # refused while the error is active
    fw.receive_frame(op.clear_errors(1), 0.1)
    fw.receive_frame(op.set_axis_state(1, AxisState.CLOSED_LOOP_CONTROL), 0.1)
    assert fw.state is AxisState.CLOSED_LOOP_CONTROL


def test_cyclic_messages_on_the_axis_own_clock():
    fw = OdriveFirmware(4, gear_ratio=100.0, max_torque=30.0, max_velocity=2.0, heartbeat_rate_ms=20,
                        encoder_rate_ms=2, torques_rate_ms=0)
    sent = []
    for k in range(51):                 # 0 .. 100 ms in 2 ms steps
        sent += [m.arbitration_id & 0x1F for m in fw.poll(k * 0.002)]
    assert sent.count(Cmd.GET_ENCODER_ESTIMATES) == 51 and sent.count(Cmd.HEARTBEAT) == 6
    assert Cmd.GET_TORQUES not in sent
    (reply,) = fw.receive_frame(op.rtr(4, Cmd.GET_ERROR), 0.0)
    assert reply.arbitration_id == 4 << 5 | Cmd.GET_ERROR


def test_odrive_arm_modes_are_acknowledged_by_heartbeats_and_the_axis_holds(virtual_channel):
    h = Harness("robot-odrive.toml", virtual_channel)
    try:
        h.cycles(15)
        snap = h.loop.snapshot()
        assert snap.modes == (HostMode.DISABLED,) * 5 and max(snap.feedback_age) == 0
        assert all(st.brake_engaged for st in snap.joint_status)
        took = h.hold_all()
        assert 1 <= took <= 11              # the next heartbeat (20 ms = 10 cycles) says CLOSED_LOOP_CONTROL
        axes = h.emulator.joints
        assert all(a.state is AxisState.CLOSED_LOOP_CONTROL and a.control_mode is ControlMode.POSITION_CONTROL
                   for a in axes)
        q0 = h.loop.snapshot().q
        h.cycles(250)
        snap = h.loop.snapshot()
        assert not snap.safe_stopped, snap.safe_stop_reason
        assert max(abs(a - b) for a, b in zip(snap.q, q0)) < 2e-3
        # Every fifth cycle a Set_Input_Pos: the watchdog stays fed, nothing tripped.
        assert all(a.error == 0 for a in axes)
        assert h.switch({4: HostMode.PASSIVE}) == 1          # armed already: a controller-mode change
        h.cycles(2)
        assert axes[4].control_mode is ControlMode.TORQUE_CONTROL
    finally:
        h.close()


def test_a_lost_request_is_asked_again_once_the_heartbeats_contradict_it(virtual_channel):
    # (In real time a full receive queue loses frames: seen over the Unix-datagram bus on a loaded machine.)
    h = Harness("robot-odrive.toml", virtual_channel)
    try:
        h.cycles(15)
        axes, drivers = h.emulator.joints, h.system.owner.joints
        fut = h.loop.switch_modes({j: HostMode.POST_ACTIVE for j in range(5)})
        h.emulator._drop_in = lambda module: module is axes[1]       # J2 hears none of this cycle's frames
        h.cycles(1)
        h.emulator._drop_in = None
        acked: dict[int, int] = {}
        for k in range(1, 41):
            h.cycles(1)
            modes = h.loop.snapshot().modes
            acked.update({j: k for j, m in enumerate(modes) if m is HostMode.POST_ACTIVE and j not in acked})
            if fut.done():
                break
        assert fut.done(), acked
        assert fut.result()[1] is HostMode.POST_ACTIVE
        # The others at their first heartbeat (20 ms: 10 cycles); J2 asked again after its second said IDLE.
        assert max(acked[j] for j in (0, 2, 3, 4)) <= 11 < acked[1]
        assert [d.counters.extra.get("mode_requests_repeated", 0) for d in drivers] == [0, 1, 0, 0, 0]
        assert axes[1].state is AxisState.CLOSED_LOOP_CONTROL and axes[1].control_mode is ControlMode.POSITION_CONTROL
    finally:
        h.close()


def test_an_axis_that_disarms_shows_as_a_fault_with_odrives_reason(virtual_channel):
    h = Harness("robot-odrive.toml", virtual_channel)
    try:
        h.cycles(15)
        h.hold_all()
        h.cycles(10)
        # J2's axis hears nothing more (its CAN wire cut): its watchdog disarms it; its cyclic messages go on.
        h.emulator._drop_in = lambda module: module is h.emulator.joints[1]
        for _ in range(60):
            h.cycles(1)
            if h.loop.snapshot().safe_stopped:
                break
        snap = h.loop.snapshot()
        assert snap.safe_stopped and "J2" in snap.safe_stop_reason
        assert snap.modes[1] is HostMode.FAULT and "WATCHDOG" in repr(snap.joint_status[1].faults)
        h.emulator._drop_in = None
        h.cycles(20)
        mod = h.system.owner.joints[1].snapshot(0.0)["module"]
        assert mod["axis_error"] == ["WATCHDOG_TIMER_EXPIRED"] and mod["disarm_reason"] == ["WATCHDOG_TIMER_EXPIRED"]
        h.loop.reset_faults()
        h.cycles(25)
        assert h.loop.snapshot().modes[1] is HostMode.BRAKED
    finally:
        h.close()


def test_estop_reaches_every_axis(virtual_channel):
    h = Harness("robot-odrive.toml", virtual_channel)
    try:
        h.cycles(15)
        h.hold_all()
        h.system.estop("test")
        h.cycles(15)
        snap = h.loop.snapshot()
        assert all(a.state is AxisState.IDLE and a.error & AxisError.ESTOP_REQUESTED for a in h.emulator.joints)
        assert snap.modes == (HostMode.ESTOPPED,) * 5
    finally:
        h.close()


def test_odrive_cycle_on_the_bus_load_model():
    from firmware_interface.bus import BusConfig, robot_cycle_load
    from firmware_interface.bus_load import BusLoadError
    from mrr_hil.control.joint_drivers import joint_cycles, robot_bus_load
    from mrr_hil.robot.robot_description import load_robot
    from drivers_harness import shipped_robot
    robot = load_robot(shipped_robot("robot-odrive.toml"))
    r = robot_bus_load(BusConfig(), 500.0, robot)
    # 5 x 4-byte Set_Input_Torque a cycle; 5 x 8-byte encoder estimates at 500 Hz, heartbeats at 50 Hz and
    # torques at 10 Hz on the axes' own clocks; SYNC and the base.
    assert 0.66 < r.load < 0.69
    with pytest.raises(BusLoadError, match="highest rate that fits is 537 Hz"):
        robot_bus_load(BusConfig(), 600.0, robot)
    # ODrive's published DBC's 8-byte Set_Input_Torque would not fit five axes at 500 Hz.
    cycles = [([8], periodic) for _, periodic in joint_cycles(robot, (7, 7, 6))]
    with pytest.raises(BusLoadError, match="77.7%"):
        robot_cycle_load(BusConfig(), 500.0, joints=cycles)


def test_realtime_axes_send_their_cyclic_messages_on_their_own_clock(virtual_bus_pair):
    """The real-time emulator: encoder estimates at the axis' rate with no SYNC on the bus at all."""
    import time
    from firmware_interface.codec import Codec
    from mrr_hil.robot.robot_description import load_robot
    from drivers_harness import shipped_robot
    from sim.emulator import Clock, Emulator
    from sim.plant import Plant
    from sim.scenario import load_scenario
    a, b = virtual_bus_pair
    robot = load_robot(shipped_robot("robot-odrive.toml"))
    emu = Emulator(a, Codec(joint_nodes=robot.mrr_node_ids, base_node=robot.base_node_id), robot,
                   Plant(robot, load_scenario()), Clock.REALTIME)
    emu.start()
    try:
        t0, n = time.perf_counter(), 0
        while time.perf_counter() - t0 < 0.5:
            m = b.recv(0.05)
            n += m is not None and m.arbitration_id == (1 << 5 | Cmd.GET_ENCODER_ESTIMATES)
        sim_s = emu.plant.time
    finally:
        emu.stop()
    # Every 2 ms of the robot's time on the period's grid: a late poll sends one message, not a burst (as
    # the firmware's timers do), so a loaded machine sees fewer, never more.
    expected = sim_s / 0.002
    assert 0.3 * expected < n <= expected + 3
