"""One short lockstep opening per module protocol (20 deg, shortest planner): the same host, the same
sequence, only the robot description differs.  The default (90 deg) openings' figures are in
docs/modules.md; these are the unit suite's, one opening each.  The mixed arm (MIT, ODrive and mrr
modules) and the CiA 402 arm record their MCAP too: every joint's states from its own protocol's frames."""
from __future__ import annotations

import math
import tempfile
from pathlib import Path

import pytest

from drivers_harness import shipped_robot
from mcap_checks import read_mcap
from mrr_hil.door.sequence import OpenDoorRequest
from mrr_hil.service.open_door_command import run_once
from sim.scenario import load_scenario

_RUNS: dict[str, dict] = {}
_RECORDED = ("robot.toml", "robot-mixed.toml", "robot-cia402.toml")
_MCAP_DIR = tempfile.TemporaryDirectory(prefix="mrr-protocol-mcap-")


def _opening(robot: str) -> dict:
    if robot not in _RUNS:
        sc = load_scenario()
        mcap = Path(_MCAP_DIR.name) / f"{robot}.mcap" if robot in _RECORDED else None
        out = run_once(sc, OpenDoorRequest(side=sc.door.side, target_angle_deg=20.0, planner="shortest"),
                       robot=shipped_robot(robot), mcap=mcap)
        out.pop("_recording")
        out["mcap_path"] = mcap
        _RUNS[robot] = out
    return _RUNS[robot]


@pytest.mark.parametrize("robot", ["robot-mit.toml", "robot-odrive.toml", "robot-mixed.toml", "robot-cia402.toml",
                                   "robot-every-protocol.toml"])
def test_the_short_opening_on_each_protocol(robot):
    mrr, out = _opening("robot.toml"), _opening(robot)
    assert mrr["success"] and out["success"], out["message"]
    # The odometry's legs move the whole passive arm: its current-only modules are told which way ahead
    # of the motion (passive_forecast.HeldGripperForecast); the mrr arm's link torque sensors need no forecast.
    assert out["odometry"]["forecast"] and not mrr["odometry"]["forecast"]
    assert out["true_door_angle_deg"] == pytest.approx(20.0, abs=1.0)
    f, ref = out["grasp_force_n"], mrr["grasp_force_n"]
    # The pull's tangential force is what dragging the door and the passive joints takes.
    pull, ref_pull = out["grasp_force_by_phase_n"]["pull"], mrr["grasp_force_by_phase_n"]["pull"]
    if robot == "robot-mixed.toml":
        # J1, J4, J5 (the passive joints) are the project's modules, torque sensors and all: its forces
        # (17 Dec 2026: radial 4.78 N vs 5.33 N, the pull's tangential 6.27 vs 6.26 N).
        assert pull["tangential_peak"] == pytest.approx(ref_pull["tangential_peak"], rel=0.1)
        assert f["radial_peak"] == pytest.approx(ref["radial_peak"], rel=0.2)
    else:
        # Current-only modules (MIT stock, ODrive, a CiA 402 drive's 0x6077; the every-protocol arm's J4 and
        # J5 are CiA 402 drives): no torque trend on the passive joints, only the task's forecast of their
        # motion (docs/control.md), so dragging the door takes at least what it takes the project's arm (18
        # Dec 2026: the pull's tangential 6.43-7.37 N vs 6.34 N), and the knob's radial peak stays near it
        # (4.35-5.73 N vs 4.59 N; the every-protocol arm's is the lower), never a runaway.
        assert ref_pull["tangential_peak"] < pull["tangential_peak"] < 2.0 * ref_pull["tangential_peak"]
        assert 0.5 * ref["radial_peak"] < f["radial_peak"] < 2.0 * ref["radial_peak"]


# What each protocol's frames are named in /can/frames, per joint (the mixed arm: J2 MIT, J3 ODrive).
_FRAME_KINDS = {
    "robot-mixed.toml": {"J1": {"COMMAND", "FEEDBACK"}, "J2": {"MIT_Command", "MIT_Reply", "Enter_Motor_Mode"},
                         "J3": {"Set_Input_Torque", "Get_Encoder_Estimates", "Heartbeat", "Set_Axis_State"}},
    "robot-cia402.toml": {f"J{i}": {"RPDO1", "TPDO1", "TPDO2", "SDO_RX", "SDO_TX"} for i in range(1, 6)},
}


@pytest.mark.parametrize("robot", _RECORDED[1:])
def test_the_recording_shows_every_joint_from_its_own_protocols_frames(robot):
    """Joint states for every joint, whatever its module speaks: decoded from the module's own frames
    (an MIT reply, ODrive's encoder estimates, a drive's TPDOs) in SI units at the joint; a scaling slip
    (ODrive's turns before the gear, a drive's increments) would put the held arm elsewhere."""
    out, ref = _opening(robot), _opening("robot.toml")
    assert "mcap_error" not in out, out.get("mcap_error")
    rec = read_mcap(out["mcap_path"], skip=frozenset({"/telemetry"}))
    states = rec["messages"]["/joint_states"]
    assert states[0]["name"] == ["J1", "J2", "J3", "J4", "J5"]
    # Every joint's readings from the first cycles on (the first SYNCs come before any answer), its
    # commanded torque once it is armed (an idle ODrive axis is sent none: null until then).
    def finite(field: str, j: int, msgs: list) -> bool:
        return all(isinstance(m[field][j], float) and math.isfinite(m[field][j]) for m in msgs)
    for j in range(5):
        assert finite("position", j, states[50:]) and finite("velocity", j, states[50:]), j
        assert finite("effort", j, states[50:]) and finite("effort_command", j, states[len(states) // 2:]), j
    assert all(all(m["mode_ack"]) and all(m["mode_command"]) for m in states[-100:])
    # The arm ends where the project's own modules' arm ends (the same opening: within 2 deg a joint).
    mrr_end = read_mcap(ref["mcap_path"], skip=frozenset({"/telemetry", "/can/frames"}))["messages"]["/joint_states"][-1]
    assert states[-1]["position"] == pytest.approx(mrr_end["position"], abs=math.radians(2.0))
    # J2 and J3 hold their grasp angles from the alignment on (they are post-active): the same in both.
    progress = zip(rec["log_times"]["/task/progress"], rec["messages"]["/task/progress"])
    align_ns = next(t for t, p in progress if p["phase"] == "align")
    pull = [m["position"] for t, m in zip(rec["log_times"]["/joint_states"], states) if t >= align_ns]
    assert len(pull) > 200
    for j in (1, 2):
        assert max(p[j] for p in pull) - min(p[j] for p in pull) < math.radians(1.0), j
    frames = rec["messages"]["/can/frames"]
    names = {f["name"] for f in frames}
    for joint, kinds in _FRAME_KINDS[robot].items():
        assert {f"{joint}.{k}" for k in kinds} <= names, (joint, sorted(n for n in names if n.startswith(joint)))
    assert not [n for n in names if n.endswith(".?") or n.startswith("id")], names
