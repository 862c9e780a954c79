"""CiA 402 drives over CANopen: the emulated drive (its object dictionary from the shipped EDS, NMT, the 402
state machine, SYNC-driven PDOs, EMCY, SDO refusals) and the host driver behind the control loop's one
contract (SDO configuration from the EDS through the bus owner, PDO layouts, modes, faults, heartbeat)."""
from __future__ import annotations

import math
import struct
import tomllib

import pytest
from canopen.sdo import SdoAbortedError

from drivers_harness import Harness, shipped_robot
from firmware_interface import cia402_protocol as cp
from firmware_interface.bus_load import BusLoadError
from firmware_interface.cia402_driver import Cia402ConfigError
from firmware_interface.cia402_firmware import Cia402Firmware
from firmware_interface.cia402_protocol import Controlword, DriveState, Emcy, NmtCommand, OpMode
from firmware_interface.bus import BusConfig
from firmware_interface.frames import make_message
from firmware_interface.types import Fault, ModuleState
from mrr_hil.control.joint_drivers import robot_bus_load, robot_databases
from mrr_hil.control.joint_modes import HostMode
from mrr_hil.robot.robot_description import RobotDescription, load_robot

COUNTS, RATED = 524288, 40.0


class _S:
    def __init__(self, q=0.0, qd=0.0):
        self.position, self.velocity, self.torque = q, qd, 0.0
        self.limit_lower = self.limit_upper = self.home_switch = False


def _drive(node: int = 3) -> Cia402Firmware:
    fw = Cia402Firmware(node, encoder_counts=COUNTS, rated_torque_nm=RATED)
    assert fw.poll(0.0)[0].arbitration_id == 0x700 + node            # the boot-up message
    return fw


def _write(fw: Cia402Firmware, index: int, sub: int, fmt: str, value) -> None:
    """An expedited SDO download, as a frame (the drive's SDO server answers it)."""
    size = struct.calcsize(fmt)
    req = struct.pack("<BHB", 0x23 | (4 - size) << 2, index, sub) + struct.pack(fmt, value).ljust(4, b"\0")
    reply = fw.receive_frame(make_message(0x600 + fw.node, req), 0.0)[0]
    if reply.data[0] == 0x80:
        raise SdoAbortedError(struct.unpack_from("<I", reply.data, 4)[0])
    assert reply.data[0] == 0x60


def _rpdo1(fw: Cia402Firmware, cw: int, torque: int = 0, now: float = 0.0) -> None:
    assert fw.receive_frame(make_message(0x200 + fw.node, struct.pack("<Hh", cw, torque)), now) == []


def _sync(fw: Cia402Firmware, now: float = 0.0) -> list:
    return fw.receive_frame(make_message(cp.SYNC_ID, b""), now)


def _operational(fw: Cia402Firmware) -> None:
    fw.receive_frame(make_message(cp.NMT_ID, bytes((NmtCommand.START, 0))), 0.0)


def test_the_shipped_eds_is_the_generators_and_reads_as_a_402_drive():
    from tools.make_cia402_eds import render
    assert cp.eds_path().read_text() == render()
    fw = _drive()
    assert fw._param(0x1000) & 0xFFFF == 402 and fw._param(0x6502) >> 7 & 1 and fw._param(0x6502) >> 9 & 1
    assert fw._param(0x1400, 1) == 0x203 and fw._param(0x1A01, 1) == 0x60410010     # $NODEID resolved


def test_the_402_state_machine_takes_what_a_drive_takes_and_nothing_else():
    fw = _drive()
    _operational(fw)
    assert fw.state is DriveState.SWITCH_ON_DISABLED
    _rpdo1(fw, Controlword.ENABLE_OPERATION)
    _sync(fw)
    assert fw.state is DriveState.SWITCH_ON_DISABLED and fw.refused == 1      # enable without shutdown: refused
    walk = [(Controlword.SHUTDOWN, DriveState.READY_TO_SWITCH_ON), (Controlword.SWITCH_ON, DriveState.SWITCHED_ON),
            (Controlword.ENABLE_OPERATION, DriveState.OPERATION_ENABLED),
            (Controlword.SWITCH_ON, DriveState.SWITCHED_ON),                  # disable operation (5)
            (Controlword.ENABLE_OPERATION, DriveState.OPERATION_ENABLED),
            (Controlword.SHUTDOWN, DriveState.READY_TO_SWITCH_ON),            # (8)
            (Controlword.ENABLE_OPERATION, DriveState.OPERATION_ENABLED),     # (3 + 4)
            (Controlword.QUICK_STOP, DriveState.QUICK_STOP_ACTIVE),           # (11)
            (Controlword.QUICK_STOP, DriveState.QUICK_STOP_ACTIVE)]
    before = fw.state
    for cw, state in walk:
        _rpdo1(fw, cw)
        out = _sync(fw)
        assert fw.state is state, (cw, fw.state)
        assert cp.state_of(fw.statusword) is state
        # The statusword's TPDO2 goes out on each change of state (event-driven), and only then.
        events = [struct.unpack("<Hbh", f.data)[0] for f in out if f.arbitration_id == 0x283]
        assert events == ([fw.statusword] if state is not before else []), (cw, events)
        before = state
    a = fw.actuate(0.01, _S(0.0, 0.3))                    # decelerating (0x605A = 2) ...
    assert a.torque < 0 and not a.brake
    a = fw.actuate(0.02, _S(0.0, 0.0))                    # ... stopped: switch on disabled, the brake on
    assert fw.state is DriveState.SWITCH_ON_DISABLED and fw.actuate(0.03, _S()).brake
    assert cp.state_of(0x0208) is DriveState.FAULT and cp.state_of(0x0637) is DriveState.OPERATION_ENABLED


def test_sync_samples_the_tpdos_and_makes_the_rpdos_take_effect():
    fw = _drive()
    fw.sense(_S(0.5, -0.25))
    assert _sync(fw) == []                                # pre-operational: no PDOs
    _operational(fw)
    tp1 = [f for f in _sync(fw) if f.arbitration_id == 0x183]
    pos, vel = struct.unpack("<ii", tp1[0].data)
    assert pos == round(0.5 * COUNTS / (2 * math.pi)) and vel == round(-0.25 * COUNTS / (2 * math.pi))
    # CST: the target torque (per mille of 0x6076) acts from the SYNC after it arrived, not before.
    fw.receive_frame(make_message(0x303, struct.pack("<ihb", 0, 0, OpMode.CST)), 0.0)
    for cw in (Controlword.SHUTDOWN, Controlword.ENABLE_OPERATION):
        _rpdo1(fw, cw)
        events = _sync(fw)
    sw, mode, _tq = struct.unpack("<Hbh", [f for f in events if f.arbitration_id == 0x283][0].data)
    assert cp.state_of(sw) is DriveState.OPERATION_ENABLED and mode == OpMode.CST
    _rpdo1(fw, Controlword.ENABLE_OPERATION, 250)         # 250 per mille of 40 N m
    assert fw.actuate(0.001, _S()).torque == 0.0
    _sync(fw, 0.002)
    assert fw.actuate(0.003, _S()).torque == pytest.approx(10.0)
    # A mode it has not (profile position): the display stays, the drive counts the refusal.
    fw.receive_frame(make_message(0x303, struct.pack("<ihb", 0, 0, OpMode.PROFILE_POSITION)), 0.004)
    _sync(fw, 0.004)
    assert fw.mode_display == OpMode.CST and fw.refused >= 1


def test_a_fault_raises_emcy_and_takes_a_fault_reset_once_its_cause_is_gone():
    fw = _drive()
    _operational(fw)
    _write(fw, 0x607F, 0, "<I", 10_000)                   # inc/s: its over-velocity limit
    fw.receive_frame(make_message(0x303, struct.pack("<ihb", 0, 0, OpMode.CST)), 0.0)
    for cw in (Controlword.SHUTDOWN, Controlword.ENABLE_OPERATION):
        _rpdo1(fw, cw)
        _sync(fw)
    fast = 20_000 * 2 * math.pi / COUNTS
    assert fw.actuate(0.001, _S(0.0, fast)).brake         # over-velocity: fault, power off, the brake on
    out = fw.poll(0.001)
    emcy = [f for f in out if f.arbitration_id == 0x83]
    code, register, _ = cp.EMCY_STRUCT.unpack(bytes(emcy[0].data))
    assert code == Emcy.VELOCITY_SPEED_CONTROLLER and register & cp.ERR_GENERIC
    assert fw.state is DriveState.FAULT and fw.statusword & cp.SW_FAULT
    assert fw._on_read(0x1003, 1, None) == Emcy.VELOCITY_SPEED_CONTROLLER and fw.error_code == 0x8400
    _rpdo1(fw, Controlword.ENABLE_OPERATION)
    _sync(fw)
    assert fw.state is DriveState.FAULT                   # nothing but a fault reset leaves fault
    _rpdo1(fw, Controlword.FAULT_RESET)
    _sync(fw)
    assert fw.state is DriveState.FAULT                   # still too fast: the reset is refused
    _rpdo1(fw, 0)
    _sync(fw)
    fw.sense(_S(0.0, 0.0))
    _rpdo1(fw, Controlword.FAULT_RESET)                   # the rising edge, the cause gone: (15)
    out = _sync(fw)
    assert fw.state is DriveState.SWITCH_ON_DISABLED and fw.error_code == 0
    assert any(f.arbitration_id == 0x83 and f.data[:2] == b"\0\0" for f in out)    # EMCY error reset


def test_the_drive_refuses_the_sdo_writes_a_drive_refuses():
    fw = _drive()
    for index, sub, fmt, value, code in [
            (0x605A, 0, "<h", 7, 0x06090030),              # a quick stop option it has not
            (0x6060, 0, "<b", 1, 0x06090030),              # profile position: not supported
            (0x6041, 0, "<H", 0, 0x06010002),              # the statusword is read-only
            (0x1A00, 1, "<I", 0x60770010, 0x08000022),     # mapping a valid PDO
            (0x1800, 2, "<B", 245, 0x06090030),            # a reserved transmission type
            (0x1800, 1, "<I", 0x190, 0x06090030)]:         # a valid PDO's COB-ID
        with pytest.raises(SdoAbortedError) as exc:
            _write(fw, index, sub, fmt, value)
        assert exc.value.code == code, hex(index)
    # The mapping sequence: PDO invalid, count 0, entries, count; longer than 8 bytes is refused.
    _write(fw, 0x1800, 1, "<I", 0x80000183)
    _write(fw, 0x1A00, 0, "<B", 0)
    for sub in (1, 2, 3):
        _write(fw, 0x1A00, sub, "<I", 0x60640020)
    with pytest.raises(SdoAbortedError) as exc:
        _write(fw, 0x1A00, 0, "<B", 3)
    assert exc.value.code == 0x06040042
    _write(fw, 0x1A00, 2, "<I", 0x60400010)               # a TPDO may read back a writable object too
    _write(fw, 0x1A00, 0, "<B", 2)                        # 32 + 16 bits: taken
    with pytest.raises(SdoAbortedError) as exc:
        _write(fw, 0x1600, 0, "<B", 2)                    # RPDO1 is valid: its mapping is locked
    assert exc.value.code == 0x08000022


@pytest.fixture
def arm(virtual_channel):
    h = Harness("robot-cia402.toml", virtual_channel)
    h.cycles(5)
    yield h
    h.close()


def test_configuration_by_sdo_from_the_eds_and_the_pdo_layouts(arm):
    owner = arm.system.owner
    j2, fw2 = owner.joints[1], arm.emulator.joints[1]
    spec = arm.system.robot.joints[1]
    assert all(j.configured for j in owner.joints) and fw2.nmt_state is cp.NmtState.OPERATIONAL
    # What the host wrote, as the drive holds it: limits and gains in its units.
    assert fw2._param(0x6072) == math.ceil(spec.max_torque / 75.0 * 1000)
    assert fw2._param(0x607F) == round(1.5 * spec.max_velocity * COUNTS / (2 * math.pi))
    assert fw2._param(0x60FB, 1) == round(1500.0 * 1000) and fw2._param(0x1017) == 100
    assert fw2._param(0x1400, 5) == 50 and (fw2._param(0x60C2, 1), fw2._param(0x60C2, 2)) == (2, -3)
    # The layouts the drive reports back, made into structs once; and the drive's own from its mapping.
    assert j2._rpdo1[0].format == "<Hh" and j2._rpdo2[0].format == "<ihb"
    assert (j2._tpdo1.format, j2._tpdo2.format) == ("<ii", "<Hbh") and j2._tpdo_ids == (0x182, 0x282)
    assert {cob: st.format for cob, (st, *_r) in fw2._rpdos.items()} == {0x202: "<Hh", 0x302: "<ihb"}
    # The canopen node read them over SDO as well.
    assert j2.canopen.sdo[0x6076].raw == 75000 and j2.canopen.tpdo[1].trans_type == cp.TRANS_SYNC
    assert j2.feedback.position == pytest.approx(fw2._q, abs=2 * math.pi / COUNTS) and j2.feedback.seq > 0


def test_modes_are_the_402_modes_the_drives_acknowledge(arm):
    owner, emu = arm.system.owner, arm.emulator
    assert [j.status.state for j in owner.joints] == [ModuleState.READY] * 5
    assert all(j.status.brake_engaged for j in owner.joints)          # shutdown: the drive's brake
    assert arm.hold_all() <= 4
    assert [(fw.state, fw.mode_display) for fw in emu.joints] == [(DriveState.OPERATION_ENABLED, OpMode.CSP)] * 5
    q0 = [j.feedback.position for j in owner.joints]
    arm.cycles(200)                                                    # its own PD holds the arm against gravity
    assert [j.feedback.position for j in owner.joints] == pytest.approx(q0, abs=2e-3)
    assert not any(j.status.brake_engaged for j in owner.joints)
    assert arm.switch({j: HostMode.ACTIVE for j in range(5)}) <= 4
    assert [fw.mode_display for fw in emu.joints] == [OpMode.CST] * 5
    # Per cycle in CST: RPDO1 (4 bytes) per drive and one SYNC out; TPDO1 (8 bytes) per drive in.
    seen: list = []
    owner.taps.append(lambda m: seen.append((m.is_rx, m.arbitration_id, len(m.data))))
    arm.cycles(10)
    owner.taps.clear()
    sent = [(i, n) for rx, i, n in seen if not rx and (i == 0x080 or 0x200 <= i < 0x400)]
    assert sorted(set(sent)) == [(0x080, 0)] + [(0x200 + n, 4) for n in range(1, 6)] and len(sent) == 60
    assert sum(1 for rx, i, n in seen if rx and 0x181 <= i <= 0x185 and n == 8) == 50
    assert arm.switch({j: HostMode.BRAKED for j in range(5)}) <= 4
    assert [fw.state for fw in emu.joints] == [DriveState.READY_TO_SWITCH_ON] * 5
    assert arm.loop.snapshot().safe_stop_reason is None


def test_an_emcy_fault_reaches_the_apis_fault_flags_and_clears(arm):
    owner = arm.system.owner
    j4, fw4 = owner.joints[3], arm.emulator.joints[3]
    arm.hold_all()
    j4.canopen.sdo[0x607F].raw = 1                         # 1 inc/s: any motion is over-velocity
    arm.switch({j: HostMode.ACTIVE for j in range(5)})
    arm.loop.move_joints({3: j4.feedback.position + 0.3}, 1.0)
    arm.cycles(100)
    assert fw4.state is DriveState.FAULT
    st = j4.status
    assert st.state is ModuleState.FAULT and Fault.OVER_VELOCITY in st.faults
    snap = owner.snapshot()["joints"][3]
    assert snap["status"]["faults"] == ["OVER_VELOCITY"] and snap["module"]["drive_state"] == "fault"
    assert snap["module"]["emcy"][-1]["code"] == "0x8400" and snap["module"]["active_emcy"] == ["0x8400"]
    assert arm.loop.snapshot().safe_stop_reason is not None          # the loop stopped safely
    j4.canopen.sdo[0x607F].raw = 100_000
    j4.clear_faults()
    arm.cycles(5)
    assert fw4.state is not DriveState.FAULT and j4.status.state is ModuleState.READY
    assert j4.status.faults == Fault.NONE and j4.canopen.emcy.active == []


def test_a_silent_drive_is_caught_by_its_heartbeat(arm):
    j3 = arm.system.owner.joints[2]
    arm.hold_all()
    j3.canopen.sdo[0x1017].raw = 0                         # the drive stops its heartbeat; PDOs go on
    arm.cycles(int(0.6 * 500))
    reason = arm.loop.snapshot().safe_stop_reason or ""
    assert "J3 heartbeat lost" in reason, reason
    assert not j3.liveness(j3.heartbeat_time + 0.51).alive and j3.liveness(j3.heartbeat_time + 0.1).alive


def test_estop_quick_stops_every_drive_and_enables_are_refused_until_cleared(arm):
    owner, emu = arm.system.owner, arm.emulator
    arm.hold_all()
    owner.estop()
    assert all(fw.state in (DriveState.QUICK_STOP_ACTIVE, DriveState.SWITCH_ON_DISABLED) for fw in emu.joints)
    arm.cycles(10)
    assert [fw.state for fw in emu.joints] == [DriveState.SWITCH_ON_DISABLED] * 5
    assert all(j.status.state is ModuleState.ESTOP and j.status.brake_engaged for j in owner.joints)
    owner.estop_clear()
    arm.loop.reset_faults()
    arm.cycles(2)
    arm.loop.clear_safe_stop()
    arm.cycles(2)
    assert arm.hold_all() <= 6


def test_lockstep_configuration_and_cycles_are_deterministic(virtual_channel):
    runs = []
    for k in range(2):
        h = Harness("robot-cia402.toml", f"{virtual_channel}-{k}")
        try:
            h.hold_all()
            h.switch({j: HostMode.ACTIVE for j in range(5)})
            h.cycles(100)
            runs.append([(j.feedback.position, j.feedback.velocity, j.feedback.torque, j.statusword)
                         for j in h.system.owner.joints])
        finally:
            h.close()
    assert runs[0] == runs[1]


def _description(**mods) -> dict:
    d = tomllib.loads(shipped_robot("robot.toml").read_text())
    for joint, (module, node) in mods.items():
        i = int(joint[1]) - 1
        d["joints"][i]["module"] = tomllib.loads(f"m = {module}")["m"]
        d["protocol_node_ids"][i] = node
    return d


def test_bad_configurations_are_refused_with_the_reason(virtual_channel, tmp_path):
    ok = '{ protocol = "cia402", rated_torque_nm = 40.0 }'
    RobotDescription.model_validate(_description(J1=(ok, 1), J4=(ok, 4)))          # drives and mrr nodes 2, 3, 5
    with pytest.raises(ValueError, match="J4's CAN identifiers .* CANopen SYNC"):
        # mrr node 4 is not, once any drive is on the bus: 0x080-0x09F is the drives' SYNC and EMCYs.
        RobotDescription.model_validate(_description(J1=(ok, 1)))
    with pytest.raises(ValueError, match="1..127"):
        RobotDescription.model_validate(_description(J1=(ok, 128)))
    with pytest.raises(ValueError, match="already"):        # node 12's block holds TPDO1 0x181..
        RobotDescription.model_validate(_description(J1=(ok, 1), J2=('{ protocol = "odrive" }', 12)))
    with pytest.raises(ValueError, match="no such file"):
        RobotDescription.model_validate(_description(J1=('{ protocol = "cia402", rated_torque_nm = 40.0, '
                                                          'eds = "/nonexistent.eds" }', 1), J4=(ok, 4)))
    with pytest.raises(ValueError, match="INTEGER16 per mille"):
        RobotDescription.model_validate(_description(J2=('{ protocol = "cia402", rated_torque_nm = 2.0 }', 2)))
    # At start-up: a drive commissioned otherwise than described, and an EDS without CST.
    from mrr_hil.service.system import SimMode, System, SystemSettings
    sys_ = System(SystemSettings(sim=SimMode.LOCKSTEP, bus=BusConfig(channel=virtual_channel),
                                 robot=shipped_robot("robot-cia402.toml")))
    sys_.emulator.joints[1].commission(60.0, COUNTS)        # the vendor's tool set another motor
    with pytest.raises(Cia402ConfigError, match=r"J2 \(CiA 402 node 2\): its motor rated torque 0x6076 is 60 N m"):
        sys_._start_robot()
    sys_._stop_robot()
    eds = tmp_path / "no-cst.eds"
    eds.write_text(cp.eds_path().read_text().replace("DefaultValue=0x00000280", "DefaultValue=0x00000080"))
    robot = tmp_path / "r.toml"
    robot.write_text(f'extends = "{shipped_robot("robot.toml")}"\nprotocol_node_ids = [1, 2, 3, 5, 6]\n'
                     f'[modules]\nJ1 = {{ protocol = "cia402", rated_torque_nm = 40.0, eds = "{eds}" }}\n')
    sys_ = System(SystemSettings(sim=SimMode.LOCKSTEP, bus=BusConfig(channel=virtual_channel + "b"), robot=robot,
                                 rate_hz=400.0))      # a mixed arm: the two SYNCs do not fit 500 Hz
    with pytest.raises(Cia402ConfigError, match="does not support CST"):
        sys_._start_robot()
    sys_._stop_robot()


def test_bus_load_knows_the_cycle_and_the_dbc_decodes_the_pdos():
    robot = load_robot(shipped_robot("robot-cia402.toml"))
    r = robot_bus_load(BusConfig(), 500.0, robot)
    assert 0.6 < r.load < 0.70 and 500 < r.max_rate_hz < 560
    with pytest.raises(BusLoadError, match="highest rate that fits is 5"):
        robot_bus_load(BusConfig(), 600.0, robot)
    db = robot_databases(robot)["cia402_pdos.dbc"]
    inc = round(0.5 * COUNTS / (2 * math.pi))
    got = db.decode_message(0x182, struct.pack("<ii", inc, -inc))
    assert got["Position_actual_value"] == pytest.approx(0.5, abs=1e-5)
    assert db.decode_message(0x282, struct.pack("<Hbh", 0x1237, 10, 500))["Torque_actual_value"] == pytest.approx(37.5)
    # A pure CiA 402 arm with the base on mrr loads; so does a mixed one.
    assert robot.protocols == ("cia402",) * 5 and robot.base_node_id == 8
