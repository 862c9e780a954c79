"""The DBCs for MIT and ODrive frames: the shipped files are what the exporter writes for the shipped
robots, and a run's frames decode with them (plain cantools) to what the drivers read."""
from __future__ import annotations

from importlib import resources

import cantools
import pytest

from drivers_harness import Harness, shipped_robot
from mrr_hil.control.joint_drivers import robot_databases
from mrr_hil.control.joint_modes import HostMode
from mrr_hil.robot.robot_description import load_robot


def _shipped(name: str) -> str:
    return resources.files("firmware_interface").joinpath(name).read_text()


@pytest.mark.parametrize("robot,dbc", [("robot-mit.toml", "mit_mode.dbc"), ("robot-odrive.toml", "odrive_cansimple.dbc"),
                                       ("robot-cia402.toml", "cia402_pdos.dbc")])
def test_shipped_dbcs_are_the_exporters(robot, dbc):
    written = robot_databases(load_robot(shipped_robot(robot)))[dbc].as_dbc_string().replace("\r\n", "\n")
    assert written == _shipped(dbc)


@pytest.mark.parametrize("robot,dbc", [("robot-mit.toml", "mit_mode.dbc"), ("robot-odrive.toml", "odrive_cansimple.dbc")])
def test_a_runs_frames_decode_with_the_dbc(robot, dbc, virtual_channel):
    db = cantools.database.load_string(_shipped(dbc), "dbc")
    h = Harness(robot, virtual_channel)
    frames = []
    h.system.owner.taps.append(lambda m: frames.append((m.arbitration_id, bytes(m.data), m.is_remote_frame)))
    try:
        h.cycles(12)
        h.hold_all()
        h.cycles(12)
        ids = {m.frame_id for m in db.messages}
        decoded = [db.decode_message(i, d) for i, d, rtr in frames if i in ids and not rtr and d[:7] != b"\xff" * 7]
        assert len(decoded) > 100
        q1 = h.loop.snapshot().q[0]
        if dbc == "mit_mode.dbc":
            pos = [d["J1_Position"] for d in decoded if d.get("Motor_ID") == 0x21]
            assert pos[-1] == pytest.approx(q1, abs=1e-3)
            assert any("Kp" in d and d["Kp"] == pytest.approx(800.0, abs=0.5) for d in decoded)   # the hold
        else:
            gear = load_robot(shipped_robot(robot)).joints[0].gear_ratio
            pos = [d["Pos_Estimate"] for i, d in zip([f[0] for f in frames if f[0] in ids and not f[2]], decoded)
                   if i == 1 << 5 | 0x09]
            assert pos[-1] * 2 * 3.141592653589793 / gear == pytest.approx(q1, abs=1e-4)
        assert h.loop.snapshot().modes == (HostMode.POST_ACTIVE,) * 5
    finally:
        h.close()


def test_mit_replies_decode_with_the_dbc_as_the_host_reads_them():
    # The firmware truncates each reply field; the host reads an integer at its bin's centre
    # (from_uint_truncated), and so must a candump log decoded with the DBC (not half a step low).
    import random

    from firmware_interface.mit_protocol import from_uint_truncated, pack_reply
    robot = load_robot(shipped_robot("robot-mit.toml"))
    db = cantools.database.load_string(_shipped("mit_mode.dbc"), "dbc")
    rng = random.Random(7)
    for j, can_id in zip(robot.joints, robot.protocol_node_ids):
        m, r = j.module, j.module.ranges()
        for _ in range(200):
            p, v, t = rng.randrange(0, 0xFFFF), rng.randrange(0, 0xFFF), rng.randrange(0, 0xFFF)   # not the top
            d = db.decode_message(m.master_id, pack_reply(can_id, p, v, t))
            assert d[f"{j.name}_Position"] == pytest.approx(from_uint_truncated(p, r.p_min, r.p_max, 16), abs=1e-9)
            assert d[f"{j.name}_Velocity"] == pytest.approx(from_uint_truncated(v, r.v_min, r.v_max, 12), abs=1e-9)
            assert d[f"{j.name}_Torque"] == pytest.approx(from_uint_truncated(t, r.t_min, r.t_max, 12), abs=1e-9)
        mid_v = (1 << 11) - 1        # the integer a velocity of 0 truncates to: at rest it reads within 1 mrad/s
        d = db.decode_message(m.master_id, pack_reply(can_id, 0x8000, mid_v, 0x800))
        assert abs(d[f"{j.name}_Velocity"]) < 1e-6
