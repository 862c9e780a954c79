"""MIT-mode modules: the frames, the robot description's ranges, the host driver against the emulated
firmware (modes, holding, silence, e-stop), all behind the control loop's one contract."""
from __future__ import annotations

import tomllib

import pytest

from drivers_harness import Harness, shipped_robot
from firmware_interface.frames import make_message
from firmware_interface.mit_firmware import MitFirmware
from firmware_interface.mit_protocol import (ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, MitCodec, MitCommand, MitRanges,
                                             special)
from firmware_interface.protocol import FrameError
from mrr_hil.control.joint_modes import HostMode
from mrr_hil.robot.robot_description import RobotDescription, load_robot

AK = MitRanges(-12.5, 12.5, -65.0, 65.0, 0.0, 500.0, 0.0, 5.0, -18.0, 18.0)   # the Mini Cheetah's constants


class _S:
    def __init__(self, q=0.0, qd=0.0, tau=0.0):
        self.position, self.velocity, self.torque = q, qd, tau
        self.limit_lower = self.limit_upper = self.home_switch = False


def test_command_packs_as_the_firmware_unpacks_it():
    c = MitCodec(1, 0, AK)
    # Mid-range everything: p 32767.5 -> 32768 (rounded), v 2047.5 -> 2048, kp 0, kd 0, t 2048.
    assert bytes(c.command(MitCommand(0.0, 0.0, 0.0, 0.0, 0.0)).data) == bytes.fromhex("8000800000000800")
    # Full scale of each field lands in its own bits.
    assert bytes(c.command(MitCommand(12.5, -65.0, 0.0, 5.0, -18.0)).data) == bytes.fromhex("ffff000000fff000")
    back = c.decode_command(c.command(MitCommand(1.234, -3.21, 50.0, 1.5, 4.2)).data)
    assert back.position == pytest.approx(1.234, abs=25 / 65535)
    assert back.velocity == pytest.approx(-3.21, abs=130 / 4095)
    assert back.kp == pytest.approx(50.0, abs=500 / 4095)
    assert back.kd == pytest.approx(1.5, abs=5 / 4095)
    assert back.torque == pytest.approx(4.2, abs=36 / 4095)


def test_reply_is_six_bytes_with_the_motor_id_first_and_truncates_like_the_firmware():
    c = MitCodec(7, 0x10, AK)
    m = c.reply(0.0, 0.0, 0.0)
    assert m.arbitration_id == 0x10 and len(m.data) == 6 and m.data[0] == 7
    # float_to_uint truncates: mid-scale 32767.5 -> 32767 (the host rounds its commands instead).
    assert (m.data[1] << 8 | m.data[2]) == 32767
    r = c.decode_reply(c.reply(3.0, -2.0, 9.0).data)
    assert (r.position, r.velocity, r.torque) == pytest.approx((3.0, -2.0, 9.0), abs=0.04)
    with pytest.raises(FrameError):
        c.decode_reply(bytes(5))


def test_the_host_reads_a_truncated_reply_at_its_bins_centre_without_bias():
    """The firmware truncates, so an integer stands for the values from it to the next: read at the lower
    edge (uint_to_float), a joint at rest reported -0.98 mrad/s (+-4 rad/s in 12 bits), never 0."""
    import numpy as np
    ranges = MitRanges(-3.2, 3.2, -4.0, 4.0, 0.0, 500.0, 0.0, 5.0, -10.0, 10.0)
    c = MitCodec(1, 0x10, ranges)
    r = c.decode_reply(c.reply(0.0, 0.0, 0.0).data)
    assert (r.position, r.velocity, r.torque) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    steps = {"position": 6.4 / 65535, "velocity": 8.0 / 4095, "torque": 20.0 / 4095}
    rng = np.random.default_rng(0)
    truth = {"position": rng.uniform(-3.2, 3.2, 4000), "velocity": rng.uniform(-4.0, 4.0, 4000),
             "torque": rng.uniform(-10.0, 10.0, 4000)}
    read = [c.decode_reply(c.reply(p, v, t).data) for p, v, t in zip(*truth.values())]
    for name, step in steps.items():
        err = np.array([getattr(x, name) for x in read]) - truth[name]
        assert np.abs(err).max() <= 0.5 * step * (1 + 1e-6), name          # within half a step
        assert abs(err.mean()) < 0.05 * step, name                          # and no bias (it was -step / 2)
    # The ends: the range's top integer is the top of the range, not beyond it.
    top = c.decode_reply(c.reply(3.2, 4.0, 10.0).data)
    assert (top.position, top.velocity, top.torque) == (3.2, 4.0, 10.0)


def test_host_refuses_out_of_range_values_and_a_command_that_reads_as_a_mode_frame():
    c = MitCodec(1, 0, AK)
    with pytest.raises(FrameError, match="torque"):
        c.command(MitCommand(0.0, 0.0, 0.0, 0.0, 18.5))
    with pytest.raises(FrameError, match="kp"):
        c.command(MitCommand(0.0, 0.0, 600.0, 0.0, 0.0))
    with pytest.raises(FrameError, match="position"):
        c.command(MitCommand(13.0, 0.0, 10.0, 0.0, 0.0))      # kp != 0: the position matters
    with pytest.raises(FrameError, match="position"):
        c.command(MitCommand(float("nan"), 0.0, 0.0, 0.0, 0.0))
    # With kp = 0 the position is meaningless to the motor: clamped, not refused.
    c.command(MitCommand(13.0, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(FrameError, match="mode frame"):
        c.command(MitCommand(12.5, 65.0, 500.0, 5.0, 18.0 - 36 / 4095 * 3))


def test_firmware_answers_every_frame_and_nothing_else_and_applies_commands_only_in_motor_mode():
    fw = MitFirmware(3, 0, AK, max_torque=18.0, brake_on_rest=True)
    c = MitCodec(3, 0, AK)
    fw.sense(_S(0.5, 0.1))
    assert fw.poll(1.0) == [] and fw.on_sync(0, 1.0, _S(0.5)) == []        # no heartbeat, deaf to SYNC
    rest = fw.receive_frame(c.command(MitCommand(0.0, 0.0, 0.0, 0.0, 5.0)), 0.0)
    assert len(rest) == 1 and fw.ignored == 1
    a = fw.actuate(0.0, _S(0.5))
    assert a.torque == 0.0 and a.brake                                      # rest: off, braked
    fw.receive_frame(make_message(3, special(ENTER_MOTOR_MODE)), 0.0)
    assert fw.actuate(0.0, _S(0.5)).torque == 0.0                           # entered with zero setpoints
    fw.receive_frame(c.command(MitCommand(1.0, 0.0, 10.0, 1.0, 2.0)), 0.0)
    a = fw.actuate(0.0, _S(0.5, 0.2))
    assert a.torque == pytest.approx(2.0 + 10.0 * 0.5 - 1.0 * 0.2, abs=0.05) and not a.brake
    # No watchdog: the command stays in force however long nothing comes.
    assert fw.actuate(100.0, _S(0.5, 0.2)).torque == pytest.approx(a.torque)
    fw.receive_frame(make_message(3, special(EXIT_MOTOR_MODE)), 0.0)
    assert fw.actuate(100.0, _S(0.5)).torque == 0.0


def _description_with(module: str, joint: int = 0, node: int | None = None) -> dict:
    d = tomllib.loads(shipped_robot("robot.toml").read_text())
    d["joints"][joint]["module"] = tomllib.loads(f"m = {module}")["m"]
    if node is not None:
        d["protocol_node_ids"][joint] = node
    return d


MIT_OK = ('{ protocol = "mit", model = "X", master_id = 0x20, p_min = -3.2, p_max = 3.2, v_min = -4.0, '
          'v_max = 4.0, t_min = -80.0, t_max = 80.0, kp_max = 2000.0, kd_max = 100.0 }')


def test_a_wrong_range_is_a_configuration_error_at_load():
    RobotDescription.model_validate(_description_with(MIT_OK, node=0x21))
    with pytest.raises(ValueError, match="t range .* does not cover"):
        RobotDescription.model_validate(_description_with(MIT_OK.replace("t_min = -80.0, t_max = 80.0",
                                                                         "t_min = -18.0, t_max = 18.0"), node=0x21))
    with pytest.raises(ValueError, match="v range"):       # J1: 1.5 x 1.5 rad/s must fit
        RobotDescription.model_validate(_description_with(MIT_OK.replace("v_max = 4.0", "v_max = 2.0"), node=0x21))
    with pytest.raises(ValueError, match="p range"):       # J1 turns +-2.6 rad
        RobotDescription.model_validate(_description_with(MIT_OK.replace("p_max = 3.2", "p_max = 2.0"), node=0x21))
    with pytest.raises(ValueError, match="must be below"):
        RobotDescription.model_validate(_description_with(MIT_OK.replace("kd_max = 100.0", "kd_min = 5.0, kd_max = 5.0"),
                                                          node=0x21))


def test_identifiers_must_not_overlap_across_protocols():
    with pytest.raises(ValueError, match="already"):      # 0x41 is mrr node 2's block
        RobotDescription.model_validate(_description_with(MIT_OK, node=0x41))
    with pytest.raises(ValueError, match="already"):      # the broadcast block (SYNC is 0x001)
        RobotDescription.model_validate(_description_with(MIT_OK, node=0x01))
    with pytest.raises(ValueError, match="master_id"):    # replies on the base's identifiers
        RobotDescription.model_validate(_description_with(MIT_OK.replace("0x20", "0x101"), node=0x21))
    with pytest.raises(ValueError, match="rated_torque_nm"):   # a CiA 402 drive needs its rated torque
        RobotDescription.model_validate(_description_with('{ protocol = "cia402" }'))


def test_shipped_descriptions_load():
    assert load_robot(shipped_robot("robot-mit.toml")).protocols == ("mit",) * 5
    assert load_robot(shipped_robot("robot-mit-torque-sensing.toml")).link_torque_sensors == (True,) * 5
    assert load_robot(shipped_robot("robot-mit.toml")).link_torque_sensors == (False,) * 5
    assert set(load_robot(shipped_robot("robot-mixed.toml")).protocols) == {"mrr", "mit", "odrive"}


def test_mit_arm_acknowledges_modes_and_its_modules_hold(virtual_channel):
    h = Harness("robot-mit.toml", virtual_channel)
    try:
        h.cycles(10)
        snap = h.loop.snapshot()
        assert snap.modes == (HostMode.DISABLED,) * 5 and max(snap.feedback_age) == 0    # replies every cycle
        assert all(not fw.motor_mode for fw in h.emulator.joints)
        # The reply to the enter frame is the acknowledgement: in lockstep within the cycle it was asked in.
        assert h.hold_all() == 1
        assert all(fw.motor_mode for fw in h.emulator.joints)
        q0 = h.loop.snapshot().q
        h.cycles(250)                                                    # half a second holding
        snap = h.loop.snapshot()
        assert not snap.safe_stopped, snap.safe_stop_reason
        assert max(abs(a - b) for a, b in zip(snap.q, q0)) < 2e-3
        # The module's own PD holds (the loop's gains in the frame), not the host's torque alone.
        assert all(fw.command.kp > 100 for fw in h.emulator.joints)
        sent = h.emulator.joints[0].frames_in
        assert h.switch({0: HostMode.ACTIVE}) == 1                       # motor mode already: no frame needed
        assert h.emulator.joints[0].frames_in == sent + 1                # the cycle's command, nothing else
        assert h.emulator.joints[0].command.kp == 0.0                    # ACTIVE: the loop's torque alone
    finally:
        h.close()


def test_the_host_catches_a_silent_mit_module_within_the_staleness_limit(virtual_channel):
    h = Harness("robot-mit.toml", virtual_channel)
    try:
        h.cycles(5)
        h.hold_all()
        h.cycles(20)
        # J3 goes silent (unplugged): it neither hears nor answers; its firmware would hold forever.
        h.emulator._drop_in = lambda module: module is h.emulator.joints[2]
        limit = h.loop.cfg.loop.stale_feedback_cycles
        for k in range(1, limit + 3):
            h.cycles(1)
            if h.loop.snapshot().safe_stopped:
                break
        snap = h.loop.snapshot()
        assert snap.safe_stopped and "J3 feedback stale" in snap.safe_stop_reason
        # The reply to the last command it heard was still on its way: the loop sees no new reading from the
        # second period on and trips when the age passes the limit, 7 periods (14 ms at 500 Hz) after it died.
        assert k == limit + 2
        h.cycles(5)
        # The others are sent to rest (the safe stop's BRAKED), their brakes on.
        assert all(not fw.motor_mode for i, fw in enumerate(h.emulator.joints) if i != 2)
        assert h.emulator.joints[2].motor_mode          # what no host can change: it heard nothing
    finally:
        h.close()


def test_estop_sends_every_mit_module_to_rest_and_reports_estopped(virtual_channel):
    h = Harness("robot-mit.toml", virtual_channel)
    try:
        h.cycles(5)
        h.hold_all()
        h.system.estop("test")
        h.cycles(3)
        snap = h.loop.snapshot()
        assert all(not fw.motor_mode for fw in h.emulator.joints)
        assert snap.modes == (HostMode.ESTOPPED,) * 5 and snap.safe_stopped
        st = snap.joint_status[0]
        assert st.brake_engaged and "ESTOP" in repr(st.faults)
        # Cleared: braked at rest, and motor mode again on request.
        h.loop.reset_faults()
        h.cycles(3)
        assert h.loop.snapshot().modes == (HostMode.BRAKED,) * 5
    finally:
        h.close()


def test_over_velocity_is_the_hosts_fault_for_a_module_that_reports_none(virtual_channel):
    h = Harness("robot-mit.toml", virtual_channel)
    try:
        h.cycles(5)
        h.hold_all()
        # A reply as J4's module would send it spinning at 2 x its limit (the firmware does not care).
        reply = h.emulator.joints[3].codec.reply(h.loop.snapshot().q[3], 2 * 2.0 * 1.5, 0.0)
        h.system.owner.dispatch(reply)
        h.cycles(2)
        snap = h.loop.snapshot()
        assert snap.modes[3] is HostMode.FAULT and snap.safe_stopped
        assert "OVER_VELOCITY" in repr(snap.joint_status[3].faults)
        assert not h.emulator.joints[3].motor_mode       # sent to rest by the host
    finally:
        h.close()


def test_mit_cycle_on_the_bus_load_model():
    from mrr_hil.service.system import SystemSettings, System
    from firmware_interface.bus import BusConfig
    from firmware_interface.bus_load import BusLoadError
    s = System(SystemSettings(sim="none", bus=BusConfig(channel="mit-load"), robot=shipped_robot("robot-mit.toml")))
    try:
        # 5 x (8-byte command + 6-byte reply), SYNC, the base every 10th cycle; no heartbeats.
        assert 0.65 < s.bus_load.load < 0.70 and 500 <= s.bus_load.max_rate_hz < 520
    finally:
        s.stop()
    with pytest.raises(BusLoadError, match="highest rate that fits"):
        System(SystemSettings(sim="none", bus=BusConfig(channel="mit-load2"), rate_hz=600.0,
                              robot=shipped_robot("robot-mit.toml")))
