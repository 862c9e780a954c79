"""Module firmware semantics over python-can's virtual bus: mode acks, watchdog,
e-stop latch, limits, parameters, liveness, and bad frames counted, not raised."""
import asyncio
import time

import can
import pytest

from firmware_interface.bus import BusOwner
from firmware_interface.codec import Codec
from firmware_interface.types import (
    BaseCommand, Fault, GripperAction, JointCommand, Mode, ModeResult, ModuleState, ParamStatus,
)
from mrr_hil.robot.robot_description import load_robot
from sim.emulator import Clock, Emulator
from toy_plant import ToyPlant

PERIOD = 0.002


class Rig:
    """Host and emulated robot on one virtual channel, pumped in one thread (deterministic)."""

    def __init__(self, channel: str, watchdog: float = 0.05):
        self.codec = Codec()
        self.robot = load_robot()
        self.plant = ToyPlant()
        self.sim_bus = can.Bus(interface="virtual", channel=channel)
        self.host_bus = can.Bus(interface="virtual", channel=channel)
        self.emu = Emulator(self.sim_bus, self.codec, self.robot, self.plant, Clock.LOCKSTEP,
                            watchdog_timeout=watchdog, base_feedback_divider=1)
        self.host = BusOwner(self.host_bus, self.codec, clock=lambda: self.plant.time)
        self.counter = 0
        self.pump()

    def pump(self):
        while (m := self.sim_bus.recv(timeout=0)) is not None:
            self.emu.handle(m)
        self.emu._heartbeats()
        self.host.poll()

    def cycle(self, commands=(), n=1):
        for _ in range(n):
            self.host.send_cycle(list(commands) + [self.codec.sync(self.counter, PERIOD)])
            self.counter += 1
            self.pump()

    def set_mode(self, j, mode):
        token = self.host.joints[j].send_mode(mode)
        self.pump()
        ack = self.host.joints[j].last_ack
        assert ack is not None and ack.token == token
        return ack

    def close(self):
        self.sim_bus.shutdown()
        self.host_bus.shutdown()


@pytest.fixture
def rig(virtual_channel):
    r = Rig(virtual_channel)
    yield r
    r.close()


def test_heartbeats_report_boot_state(rig):
    rig.cycle(n=60)   # 0.12 s: at least one heartbeat per node
    for j in rig.host.joints:
        assert j.status is not None and j.status.state is ModuleState.READY
        assert j.mode is Mode.DISABLED and j.status.brake_engaged
        assert j.status.protocol_version == rig.codec.protocol.version
    assert rig.host.base.status.state is ModuleState.READY


def test_mode_change_is_acknowledged_with_the_real_mode(rig):
    ack = rig.set_mode(0, Mode.ACTIVE)
    assert ack.result is ModeResult.OK and ack.actual is Mode.ACTIVE
    assert rig.host.joints[0].mode is Mode.ACTIVE
    rig.host.estop()
    rig.pump()
    ack = rig.set_mode(0, Mode.ACTIVE)
    assert ack.result is ModeResult.ESTOPPED and ack.actual is Mode.BRAKED
    assert rig.host.joints[0].mode is Mode.BRAKED


def test_a_lost_set_mode_is_sent_again_after_two_heartbeats_in_the_old_mode(rig):
    # (In real time a full receive queue loses frames: seen over the Unix-datagram bus on a loaded machine.)
    j1, fw1 = rig.host.joints[0], rig.emu.joints[0]
    rig.cycle(n=5)
    rig.emu._drop_in = lambda module: module is fw1
    token = j1.send_mode(Mode.BRAKED)
    rig.pump()
    rig.emu._drop_in = None
    heartbeats = []
    for _ in range(120):        # heartbeats every 100 ms: 50 cycles
        rig.cycle()
        heartbeats.append(j1.status)
        if j1.last_ack is not None:
            break
    assert j1.last_ack.token == token and j1.last_ack.result is ModeResult.OK and j1.mode is Mode.BRAKED
    assert len(set(map(id, heartbeats))) >= 2 and j1.counters.extra["mode_requests_repeated"] == 1
    assert all("mode_requests_repeated" not in j.counters.extra for j in rig.host.joints[1:])


def test_torque_command_moves_the_joint_only_in_its_mode(rig):
    rig.set_mode(1, Mode.ACTIVE)
    rig.cycle([rig.codec.command(2, JointCommand(Mode.ACTIVE, 1.0))], n=50)
    fb = rig.host.joints[1].feedback
    assert fb.velocity > 0.1 and fb.position > 0.0
    # A command meant for another mode is refused by the module.
    q = rig.plant.q[1]
    rig.cycle([rig.codec.command(2, JointCommand(Mode.PASSIVE, -50.0))], n=1)
    assert rig.emu.joints[1].refused == 1


def test_a_mode_switch_is_bumpless_until_the_new_modes_first_setpoint(rig):
    """The host sends the new mode's setpoints only once the MODE_ACK is back; in that gap the module
    keeps its last setpoint's torque (leaving an enabled mode) or its brake (leaving a holding one), so a
    joint under load does not fall while the host is late.  Limp there, the joint below falls at 1 rad/s
    within 30 ms (OVER_VELOCITY at J3/J4 under gravity, in real time, with the host late)."""
    rig.plant.external[2] = -0.5 * rig.plant.inertia * 30.0     # a steady load: 15 rad/s^2 if unheld
    fw = rig.emu.joints[2]
    rig.set_mode(2, Mode.POST_ACTIVE)
    assert fw.brake and rig.plant.brake[2]          # from BRAKED/DISABLED: braked until the first setpoint
    rig.cycle(n=15)                                 # 30 ms with no setpoint: the brake holds
    assert rig.plant.q[2] == 0.0 and fw.brake
    hold = rig.codec.command(3, JointCommand(Mode.POST_ACTIVE, 15.0 / 2, 0.0, 0.0, brake=False))
    rig.cycle([hold], n=5)
    assert not fw.brake and abs(rig.plant.qd[2]) < 1e-9     # released, held by its setpoint's torque
    for target in (Mode.ACTIVE, Mode.PASSIVE, Mode.POST_ACTIVE):
        q0 = rig.plant.q[2]
        rig.set_mode(2, target)
        assert fw.mode is target and fw.command is None
        rig.cycle(n=15)                             # the host late by 15 cycles: the torque carried
        assert abs(rig.plant.q[2] - q0) < 1e-9 and abs(rig.plant.qd[2]) < 1e-9 and not fw.brake
        rig.cycle([rig.codec.command(3, JointCommand(target, 15.0 / 2, q0, 0.0))], n=2)
    # A setpoint of the new mode replaces the carried torque: 0 N m lets the load move the joint.
    rig.cycle([rig.codec.command(3, JointCommand(Mode.POST_ACTIVE, 0.0, rig.plant.q[2], 0.0))], n=15)
    assert rig.plant.qd[2] < -0.3
    # A safe stop carries nothing: braked, and a later switch starts braked again.
    rig.set_mode(2, Mode.BRAKED)
    assert fw.brake and fw._carried_torque is None


def test_watchdog_trips_latches_and_clears(rig):
    rig.set_mode(0, Mode.ACTIVE)
    cmd = rig.codec.command(1, JointCommand(Mode.ACTIVE, 0.0))
    rig.cycle([cmd], n=40)
    assert rig.emu.joints[0].state is ModuleState.READY
    rig.cycle(n=30)      # 60 ms without commands > 50 ms timeout
    fw = rig.emu.joints[0]
    assert fw.state is ModuleState.FAULT and Fault.WATCHDOG in fw.faults and fw.mode is Mode.BRAKED
    rig.cycle(n=60)
    st = rig.host.joints[0].status
    assert st.state is ModuleState.FAULT and Fault.WATCHDOG in st.faults and st.brake_engaged
    # Latched: commands are refused and modes other than braked too, until cleared.
    assert rig.set_mode(0, Mode.ACTIVE).result is ModeResult.FAULTED
    rig.host.joints[0].clear_faults()
    rig.pump()
    assert rig.host.joints[0].status.state is ModuleState.READY
    assert rig.set_mode(0, Mode.ACTIVE).result is ModeResult.OK


def test_watchdog_damped_hold_reaction(rig):
    async def configure():
        await rig.host.joints[2].write_param("watchdog_reaction", 1)
    task = asyncio.new_event_loop()
    rig.host.send(rig.codec.param_write(3, "watchdog_reaction", 1))
    rig.pump()
    assert rig.host.joints[2].params["watchdog_reaction"].status is ParamStatus.OK
    rig.set_mode(2, Mode.PASSIVE)
    rig.cycle([rig.codec.command(3, JointCommand(Mode.PASSIVE, 5.0))], n=20)
    v_before = rig.plant.qd[2]
    assert v_before > 0.1
    rig.cycle(n=200)    # the watchdog fires; the module damps the motion out, brake released
    fw = rig.emu.joints[2]
    assert fw.state is ModuleState.FAULT and Fault.WATCHDOG in fw.faults
    assert not rig.plant.brake[2]
    assert abs(rig.plant.qd[2]) < 0.2 * v_before


def test_estop_latched_in_every_node_until_cleared(rig):
    for j in range(5):
        rig.set_mode(j, Mode.ACTIVE)
    holds = [rig.codec.command(n, JointCommand(Mode.ACTIVE, 0.0)) for n in rig.codec.joint_nodes]
    rig.cycle(holds + [rig.codec.base_command(BaseCommand(0.2, 0.0, True))], n=250)
    assert all(fw.mode is Mode.ACTIVE for fw in rig.emu.joints)
    assert rig.plant.v > 0.1
    rig.host.estop(reason=0)
    rig.cycle(n=1)
    assert all(fw.state is ModuleState.ESTOP and fw.mode is Mode.BRAKED for fw in rig.emu.joints)
    assert rig.emu.base.state is ModuleState.ESTOP and rig.plant.v == 0.0
    # Commands change nothing while latched; clearing faults doesn't clear the e-stop.
    rig.host.joints[0].clear_faults()
    rig.cycle([rig.codec.base_command(BaseCommand(0.2, 0.0, True))], n=20)
    assert rig.plant.v == 0.0 and rig.emu.joints[0].state is ModuleState.ESTOP
    rig.host.estop_clear()
    rig.cycle(n=60)
    assert all(fw.state is ModuleState.READY and fw.mode is Mode.BRAKED for fw in rig.emu.joints)
    assert all(j.status.state is ModuleState.READY for j in rig.host.joints)


def test_module_enforces_torque_and_position_limits(rig):
    rig.set_mode(3, Mode.ACTIVE)
    lim = rig.robot.joints[3].max_torque
    rig.cycle([rig.codec.command(4, JointCommand(Mode.ACTIVE, 100.0))], n=1)
    assert rig.plant.tau[3] == pytest.approx(lim)
    rig.plant.q[3] = rig.robot.joints[3].upper + 0.01
    rig.cycle([rig.codec.command(4, JointCommand(Mode.ACTIVE, 10.0))], n=1)
    assert rig.plant.tau[3] == 0.0
    rig.cycle([rig.codec.command(4, JointCommand(Mode.ACTIVE, -10.0))], n=1)
    assert rig.plant.tau[3] == -10.0


def test_parameters_read_write_and_refusals(rig):
    j = rig.host.joints[0]
    rig.host.send(rig.codec.param_read(1, "friction_f_c"))
    rig.host.send(rig.codec.param_write(1, "gear_ratio", 50))
    rig.host.send(rig.codec.param_write(1, "position_lower", 3.0))      # above position_upper
    rig.host.send(rig.codec.param_write(8, "kp", 1.0))                  # not a base parameter
    rig.host.send(rig.codec.param_write(1, "watchdog_timeout", 0.2))
    rig.pump()
    assert j.params["friction_f_c"].value == pytest.approx(rig.robot.joints[0].f_c)
    assert j.params["gear_ratio"].status is ParamStatus.READ_ONLY
    assert j.params["position_lower"].status is ParamStatus.OUT_OF_RANGE
    assert rig.host.base.params["kp"].status is ParamStatus.UNKNOWN_PARAMETER
    assert j.params["watchdog_timeout"].status is ParamStatus.OK
    assert rig.emu.joints[0].params["watchdog_timeout"] == pytest.approx(0.2)


def test_async_requests_on_a_running_emulator(virtual_channel):
    r = Rig(virtual_channel)
    r.host.clock = time.monotonic
    r.emu.clock = Clock.REALTIME
    r.emu.start()
    try:
        async def go():
            ack = await r.host.joints[4].set_mode(Mode.POST_ACTIVE, timeout=1.0)
            p = await r.host.joints[4].write_param("kp", 30.0, timeout=1.0)
            with pytest.raises(ValueError, match="READ_ONLY"):
                await r.host.joints[4].write_param("encoder_counts", 1000, timeout=1.0)
            return ack, p
        ack, p = asyncio.run(go())
        assert ack.actual is Mode.POST_ACTIVE and p.value == pytest.approx(30.0)
    finally:
        r.emu.stop()
        r.close()


def test_liveness_detects_a_silent_node(rig):
    rig.cycle(n=60)
    now = rig.plant.time
    assert all(j.liveness(now, timeout=0.25).alive for j in rig.host.joints)
    # The nodes fall silent: advance the host's clock without the emulator.
    rig.plant.time += 0.3
    rig.host.liveness_timeout = 0.25
    assert not any(j.liveness(timeout=0.25).alive for j in rig.host.joints)
    snap = rig.host.snapshot()
    assert snap["joints"][0]["alive"] is False and snap["joints"][0]["heartbeat_age_s"] > 0.25


def test_bad_frames_are_counted_never_raised(rig, virtual_channel):
    intruder = can.Bus(interface="virtual", channel=virtual_channel)
    try:
        good = rig.codec.feedback(1, __import__("firmware_interface.types", fromlist=["JointFeedback"]).JointFeedback(0.1, 0.0, 0.0))
        intruder.send(can.Message(arbitration_id=good.arbitration_id, data=good.data[:3], is_extended_id=False))
        intruder.send(can.Message(arbitration_id=1 << 5 | 29, data=b"\x00", is_extended_id=False))   # unknown cmd
        intruder.send(can.Message(arbitration_id=0x123, is_error_frame=True, is_extended_id=False))
        intruder.send(can.Message(arbitration_id=1 << 5 | 3, data=bytes([0x0F, 0, 0, 0, 0, 1]),
                                  is_extended_id=False))   # state 15: out of range
        rig.host.poll()
        c = rig.host.counters
        assert c.malformed == 2 and c.unknown_ids == 1 and c.error_frames == 1
        assert rig.host.joints[0].counters.malformed == 2
        # Module side: a wrong-length command is dropped and counted.
        rig.pump()
        before = rig.emu.stats.malformed
        cmd = rig.codec.command(1, JointCommand(Mode.ACTIVE, 1.0))
        intruder.send(can.Message(arbitration_id=cmd.arbitration_id, data=cmd.data[:4], is_extended_id=False))
        rig.pump()
        assert rig.emu.stats.malformed == before + 1
    finally:
        intruder.shutdown()


def test_feedback_sequence_gaps_counted_as_drops(rig):
    rig.cycle(n=3)
    fw = rig.emu.joints[0]
    fw.feedback_seq = (fw.feedback_seq + 4) % 32    # as if four frames were lost
    rig.cycle(n=1)
    assert rig.host.joints[0].counters.dropped == 4


def test_gripper_actions_reach_the_plant(rig):
    rig.host.base.gripper(GripperAction.CLOSE)
    rig.host.base.gripper(GripperAction.TURN_KNOB, 0.9)
    rig.cycle(n=1)
    assert rig.plant.grasped and rig.plant.knob == pytest.approx(0.9, abs=1e-3)
    assert rig.host.base.status.gripper_closed and rig.host.base.status.knob_turned


def test_kernel_style_filters_keep_other_nodes_out(virtual_channel):
    codec = Codec()
    host_bus = can.Bus(interface="virtual", channel=virtual_channel)
    other = can.Bus(interface="virtual", channel=virtual_channel)
    try:
        host = BusOwner(host_bus, codec)
        other.send(can.Message(arbitration_id=20 << 5 | 2, data=b"\0" * 7, is_extended_id=False))
        other.send(codec.heartbeat(1, __import__("firmware_interface.types", fromlist=["JointStatus"]).JointStatus(
            ModuleState.READY, Mode.DISABLED, Fault.NONE)))
        host.poll()
        assert host.counters.frames_in == 1 and host.counters.unknown_ids == 0
        assert host.counters.filtered == 1
        assert host.joints[0].status is not None
    finally:
        host_bus.shutdown()
        other.shutdown()


def test_dispatch_by_route_counts_and_delivers_as_the_first_decode():
    """BusOwner routes an identifier's later frames by what its first decode found: the same payloads
    and the same counters, good frames and bad ones alike."""
    import can as _can
    from firmware_interface.codec import Codec as _Codec
    from firmware_interface.types import JointFeedback as _Fb, JointStatus as _St, ModuleState as _MS, Fault as _F

    class _Bus(_can.BusABC):
        def __init__(self):
            super().__init__(channel="x")

        def send(self, msg, timeout=None):
            pass

        def _recv_internal(self, timeout):
            return None, True

    codec = _Codec()
    host = BusOwner(_Bus(), codec, clock=lambda: 1.0, use_kernel_filters=False)
    host.kernel_filters = True          # as if the kernel filtered: the broadcasts reach dispatch's decoding
    fb = [codec.feedback(2, _Fb(0.1 * k, -0.2, 0.3, k % 2 == 0, False, True, k)) for k in range(3)]
    short = _can.Message(arbitration_id=fb[0].arbitration_id, data=fb[0].data[:4], is_extended_id=False)
    hb = codec.heartbeat(2, _St(_MS.READY, Mode.ACTIVE, _F.NONE, False, True, 3, codec.protocol.version))
    for k, m in enumerate([fb[0], short, fb[1], codec.sync(1, 0.001), codec.sync(2, 0.001), hb, hb, fb[2]]):
        host.dispatch(m, stamp=float(k))
        if m is fb[1]:
            assert host.joints[1].feedback == codec.decode(fb[1], 2.0).payload
    j = host.joints[1]
    assert j.feedback == codec.decode(fb[2], 7.0).payload and j.status == codec.decode(hb, 6.0).payload
    assert (host.counters.frames_in, host.counters.malformed, host.counters.own_broadcasts) == (8, 1, 2)
    assert (j.counters.frames_in, j.counters.malformed) == (5, 1)
    assert set(host._routes) == {fb[0].arbitration_id, hb.arbitration_id, codec.sync(0, 0.001).arbitration_id}
    host.bus.shutdown()


def test_the_owner_counts_its_frames_by_length_as_the_counters_count_them(virtual_channel):
    """frames_by_length: every frame in and out at its data length (the service's measured bus load), a
    frame the software filter drops not among them, as it is not among frames_in."""
    from firmware_interface.types import JointCommand, JointFeedback
    codec = Codec()
    host_bus = can.Bus(interface="virtual", channel=virtual_channel)
    other = can.Bus(interface="virtual", channel=virtual_channel)
    try:
        host = BusOwner(host_bus, codec)
        fb = codec.feedback(1, JointFeedback(0.1, 0.0, 0.2, seq=1))
        other.send(fb)
        other.send(fb)
        other.send(can.Message(arbitration_id=20 << 5 | 2, data=b"\0" * 5, is_extended_id=False))  # not ours
        host.poll()
        command, sync = codec.command(1, JointCommand(Mode.PASSIVE, 0.5)), codec.sync(0, 0.002)
        host.send_cycle([command, sync])
        want = [0] * 65
        for m in (fb, fb, command, sync):
            want[len(m.data)] += 1
        assert host.frames_by_length == want
        assert sum(want) == host.counters.frames_in + host.counters.frames_out == 4
        assert host.counters.filtered == 1 and want[5] == 0
    finally:
        host_bus.shutdown()
        other.shutdown()


def test_the_services_measured_load_times_each_frame_at_its_length():
    from firmware_interface.bus import BusConfig
    from firmware_interface.bus_load import frame_time
    from mrr_hil.service.service import frame_seconds
    classic = frame_seconds(BusConfig(bitrate=1_000_000))
    assert classic[7] == pytest.approx(frame_time(7, 1e6)) and classic[3] == pytest.approx(frame_time(3, 1e6))
    assert classic[7] < classic[8] and classic[20] == classic[8]      # a classic bus: 8 bytes at most
    fd = frame_seconds(BusConfig(bitrate=1_000_000, fd=True, data_bitrate=5_000_000))
    assert fd[10] == pytest.approx(frame_time(12, 1e6, True, 5e6)) and fd[64] == pytest.approx(frame_time(64, 1e6, True, 5e6))
