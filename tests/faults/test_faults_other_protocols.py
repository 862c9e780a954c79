"""Faults on the modules of other protocols (docs/faults.md, "Faults on other protocols' modules"): each
kind on the joint it names (J1..J5, the robot description's order), acting as that module would on the
bus: an MIT module's replies, an ODrive's cyclic messages and heartbeat, a CiA 402 drive's TPDOs, EMCY
and NMT heartbeat.  In lockstep, a few simulated seconds at most."""
from __future__ import annotations

import math
import struct

import pytest

from drivers_harness import Harness, shipped_robot
from firmware_interface.cia402_protocol import DriveState, Emcy, NmtCommand, NmtState
from firmware_interface.frames import make_message
from firmware_interface.odrive_protocol import AxisError, AxisState
from mrr_hil.robot.robot_description import load_robot
from sim.faults import FaultError, check_fits, parse_fault


def _held(robot_file: str, channel: str) -> Harness:
    """The arm holding its pose (POST_ACTIVE) once every module has reported (the task's prepare phase)."""
    h = Harness(robot_file, channel)
    for _ in range(200):
        h.cycles(1)
        if max(h.loop.snapshot().feedback_age) < 3 and all(j.status is not None for j in h.system.owner.joints):
            break
    h.hold_all()
    h.cycles(10)
    return h


def _until_safe_stop(h: Harness, max_cycles: int) -> int:
    """Cycles until the loop safe-stops (at most `max_cycles`); the cycles it took."""
    for k in range(1, max_cycles + 1):
        h.cycles(1)
        if h.loop.snapshot().safe_stopped:
            return k
    raise AssertionError(f"no safe stop in {max_cycles} cycles")


def _arm(robot_file: str):
    """A fixture: the arm of `robot_file`, held (closed after the test)."""
    @pytest.fixture
    def arm(virtual_channel):
        h = _held(robot_file, virtual_channel)
        yield h
        h.close()
    return arm


mixed = _arm("robot-mixed.toml")
odrive = _arm("robot-odrive.toml")
cia402 = _arm("robot-cia402.toml")


def test_silent_mit_joint_on_a_mixed_arm_silences_that_module_alone(mixed):
    h = mixed
    j4_frames = h.emulator.stats.frames_out
    h.system.add_fault({"kind": "silent", "target": "J2"})
    k = _until_safe_stop(h, 20)
    reason = h.loop.snapshot().safe_stop_reason
    assert "J2 feedback stale" in reason and "J4" not in reason, reason
    # The fault starts at the next SYNC; the reply to that cycle's command is read the cycle after.
    assert k == h.loop.cfg.loop.stale_feedback_cycles + 3
    fault = h.system.list_faults()[0]
    assert fault["state"] == "active" and fault["frames_dropped_out"] >= k     # the MIT replies, one a cycle
    # The mrr J4 (node 4, the node the injector used to take for "J2") went on answering.
    assert h.emulator.stats.frames_out > j4_frames and h.system.owner.joints[3].feedback.seq > 0


def test_mrr_joints_after_a_foreign_one_are_targets_too(mixed):
    # J4 is the mixed arm's second mrr module: once a KeyError in the injector's first SYNC.
    h = mixed
    h.system.add_fault({"kind": "encoder_glitch", "target": "J4", "counts": 20000, "cycles": 1})
    _until_safe_stop(h, 5)
    assert "J4 encoder implausible" in h.loop.snapshot().safe_stop_reason


def test_torque_bias_reaches_the_mit_reply_the_module_sends_when_commanded(mixed):
    h = mixed
    j2 = h.system.owner.joints[1]
    h.cycles(5)
    before = j2.feedback.torque
    h.system.add_fault({"kind": "torque_bias", "target": "J2", "bias_nm": 10.0})
    h.cycles(5)
    # Its current's torque estimate, as it reports it (the MIT-150's 12-bit torque: 0.07 N m a step).
    assert j2.feedback.torque - before == pytest.approx(10.0, abs=0.5)
    assert not h.loop.snapshot().safe_stopped                       # nothing on the host can tell


def test_what_a_module_cannot_suffer_is_refused_when_added(mixed):
    h = mixed
    with pytest.raises(FaultError, match=r"frames: J2's module \(mit\) sends no heartbeat frames"):
        h.system.add_fault({"kind": "silent", "target": "J2", "frames": "heartbeat"})
    with pytest.raises(FaultError, match=r"J2's module \(mit\) sends no heartbeat"):
        h.emulator.add_fault({"kind": "silent", "target": "J2", "frames": "heartbeat"})
    assert h.system.list_faults() == []
    h.system.add_fault({"kind": "silent", "target": "J3", "frames": "heartbeat"})      # an ODrive has one
    h.system.add_fault({"kind": "brake_fails", "target": "J2"})                        # a power-off brake


def test_brake_fails_is_refused_for_a_module_without_a_brake(tmp_path):
    robot = tmp_path / "robot-odrive-no-brake.toml"
    robot.write_text(f'extends = "{shipped_robot("robot-odrive.toml")}"\n'
                     '[modules]\nJ2 = { protocol = "odrive", brake = "none" }\n')
    r = load_robot(str(robot))
    with pytest.raises(FaultError, match=r"target: J2's module \(odrive\) has no brake"):
        check_fits(parse_fault({"kind": "brake_fails", "target": "J2"}), r)
    check_fits(parse_fault({"kind": "brake_fails", "target": "J3"}), r)


def test_an_encoder_glitch_on_an_odrive_trips_the_hosts_plausibility_check(odrive):
    h = odrive
    # 20000 counts of J4's 19-bit encoder (0.24 rad), in the axis' motor turns, for 30 ms: the axis
    # reports on its own 10 ms clock, so a one-cycle glitch could fall between two reports.
    h.system.add_fault({"kind": "encoder_glitch", "target": "J4", "counts": 20000, "seconds": 0.03})
    _until_safe_stop(h, 10)
    assert "J4 encoder implausible" in h.loop.snapshot().safe_stop_reason
    assert h.emulator.joints[3].report_offset is not None
    h.cycles(20)
    assert h.emulator.joints[3].report_offset is None             # ended: the axis reports the truth


def test_an_odrive_heartbeat_silence_is_its_heartbeat_alone(odrive):
    h = odrive
    h.system.add_fault({"kind": "silent", "target": "J3", "frames": "heartbeat"})
    k = _until_safe_stop(h, 300)
    assert "J3 heartbeat lost" in h.loop.snapshot().safe_stop_reason
    assert k > 200                                 # the encoder estimates went on: no staleness first


def test_a_rebooted_odrive_comes_back_idle(odrive):
    h = odrive
    emu = h.emulator
    old = emu.joints[1]
    assert old.state is AxisState.CLOSED_LOOP_CONTROL
    h.system.add_fault({"kind": "reboot", "target": "J2", "cycles": 20})
    h.cycles(2)
    off = emu.joints[1]
    assert off is not old and off.state is AxisState.IDLE          # no power: no torque, brake on
    _until_safe_stop(h, 20)
    assert "J2" in h.loop.snapshot().safe_stop_reason
    h.cycles(25)
    fw = emu.joints[1]
    assert h.system.list_faults()[0]["rebooted"] and fw is not off
    assert fw.state is AxisState.IDLE and fw.error is AxisError.NONE
    # Its identifiers are routed to the new axis.
    assert emu._foreign_ids[(2 << 5) | 0x07] is fw
    emu.handle(make_message((2 << 5) | 0x07, struct.pack("<I", AxisState.CLOSED_LOOP_CONTROL)))
    assert fw.frames_in == 1 and fw.state is AxisState.CLOSED_LOOP_CONTROL


def test_commands_lost_on_a_drive_trips_its_rpdo_deadline_and_the_host_sees_its_fault(cia402):
    h = cia402
    fw = h.emulator.joints[2]
    h.system.add_fault({"kind": "commands_lost", "target": "J3"})
    _until_safe_stop(h, 40)
    # The drive's own deadline monitoring (0x1400:05, 50 ms): an EMCY 0x8250, the fault reaction; its
    # TPDOs go on (it still hears the SYNC), so the host sees the fault, not a silence.
    assert fw.state is DriveState.FAULT and fw.error_code == Emcy.RPDO_TIMEOUT
    reason = h.loop.snapshot().safe_stop_reason
    assert "J3" in reason and "stale" not in reason, reason
    mod = h.system.owner.snapshot()["joints"][2]["module"]
    assert mod["active_emcy"] == ["0x8250"]
    assert all(d.state is not DriveState.FAULT for i, d in enumerate(h.emulator.joints) if i != 2)


def test_a_drives_feedback_silence_is_its_tpdos(cia402):
    h = cia402
    h.system.add_fault({"kind": "silent", "target": "J2", "frames": "feedback"})
    k = _until_safe_stop(h, 20)
    assert "J2 feedback stale" in h.loop.snapshot().safe_stop_reason
    assert k <= h.loop.cfg.loop.stale_feedback_cycles + 3
    assert h.system.list_faults()[0]["frames_dropped_out"] >= k - 2           # its TPDO1, one a SYNC


def test_a_rebooted_drive_comes_back_pre_operational_and_routed(cia402):
    h = cia402
    emu = h.emulator
    seen: list = []
    h.system.owner.taps.append(lambda m: seen.append((m.arbitration_id, bytes(m.data))) if m.is_rx else None)
    h.system.add_fault({"kind": "reboot", "target": "J3", "cycles": 10})
    h.cycles(12)
    fw = emu.joints[2]
    assert h.system.list_faults()[0]["rebooted"]
    assert fw.nmt_state is NmtState.PRE_OPERATIONAL and fw.state is DriveState.SWITCH_ON_DISABLED
    assert (0x703, b"\x00") in seen                                  # its boot-up message reached the host
    # Its identifiers and the shared NMT / SYNC reach the new drive.
    assert emu._canopen.drives[2] is fw and emu._foreign_ids[0x203] is fw
    emu.handle(make_message(0x000, bytes((NmtCommand.START, 3))))
    assert fw.nmt_state is NmtState.OPERATIONAL


def test_an_encoder_glitch_on_a_drive_is_in_its_increments(cia402):
    h = cia402
    j1, fw = h.system.owner.joints[0], h.emulator.joints[0]
    h.system.add_fault({"kind": "encoder_glitch", "target": "J1", "counts": 100})
    h.cycles(3)
    assert fw._position_out() - fw._inc(fw._q) == 100
    # What the host reads: 100 of the drive's increments (0x608F, the joint's encoder) off the truth.
    assert round((j1.feedback.position - fw._q) * fw.encoder_counts / (2 * math.pi)) == 100
