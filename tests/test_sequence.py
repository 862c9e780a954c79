"""The open-door task end to end: host, CAN protocol on the virtual bus, emulated robot in lockstep."""
import asyncio
import math

import numpy as np
import pytest

from firmware_interface.bus import BusConfig
from mrr_hil.control.joint_modes import HostMode
from mrr_hil.service.open_door_command import run_once
from mrr_hil.door.sequence import OpenDoorRequest, SequenceError, open_door
from mrr_hil.service.system import SimMode, System, SystemSettings
from sim.scenario import load_scenario


def _system(channel: str) -> System:
    return System(SystemSettings(sim=SimMode.LOCKSTEP, bus=BusConfig(channel=channel)))


def test_default_scenario_opens_to_90_with_small_internal_forces():
    out = run_once(load_scenario(), OpenDoorRequest())
    assert out["success"], out["message"]
    assert out["true_door_angle_deg"] == pytest.approx(90.0, abs=2.0)
    assert out["final_door_angle_deg"] == pytest.approx(out["true_door_angle_deg"], abs=2.0)
    est, truth = out["estimate"], out["truth"]
    assert est["radius_m"] == pytest.approx(truth["radius_m"], abs=0.015)
    # and knows its error: the default scenario's odometry (1 % speed scale error, noise) is in its sigma
    assert abs(est["radius_m"] - truth["radius_m"]) <= 2 * est["radius_std_m"]
    assert est["base_x_m"] == pytest.approx(truth["base_x_m"], abs=0.015)
    assert est["base_y_m"] == pytest.approx(truth["base_y_m"], abs=0.015)
    assert est["knob_height_m"] == pytest.approx(truth["knob_height_m"], abs=0.01)
    # The passive arm is a rod free at both ends: the knob feels a few newtons, not hundreds,
    # over the whole grasp (every SYNC from the gripper closing to the end), in every phase of it.
    assert out["grasp_force_n"]["radial_peak"] < 4.0
    by_phase = out["grasp_force_by_phase_n"]
    order = ["grasp", "estimate", "set-j2", "plan", "align", "pull", "hold"]   # plan takes no loop time
    assert [p for p in order if p in by_phase] == list(by_phase)
    # set-j2 takes no loop time either when the grasp already holds the gripper level (J2, J3 keep it)
    assert {"grasp", "estimate", "align", "pull", "hold"} <= set(by_phase)
    assert out["grasp_force_n"]["radial_peak"] == pytest.approx(max(f["radial_peak"] for f in by_phase.values()))
    rec = out["_recording"]
    assert out["grasp_samples"] == sum(len(v) for v in rec.grasp.values())
    assert len(rec.grasp["pull"]) > 1000       # every SYNC of the pull, not a subsample
    assert [p["name"] for p in out["phases"]] == ["prepare", "approach", "grasp", "estimate", "set-j2",
                                                  "plan", "align", "pull", "hold"]
    # The alignment (turns in place, the arm swung square about J5) leaves the door about where it
    # is (within a degree: the swing circles the believed J5), and its grasp forces are reported
    # apart from the pull's.
    assert out["plan"]["square_up_deg"] != 0.0 and out["plan"]["align_duration_s"] > 0.0
    align, _ = out["_recording"].phase("align")
    assert len(align) > 10 and np.degrees(np.ptp(align[:, 1])) < 1.5
    assert 0.0 < by_phase["align"]["radial_peak"] < 5.0


def test_passive_against_all_active_at_20_mm_hinge_error():
    """The paper's claim, guarded where it is measured: the hinge believed 20 mm off, the passive
    method's whole-grasp radial peak against the all-active baseline's: issue 12's goal, < 2 N and
    >= 20x (18 Dec 2026: 1.59 N against 64.00 N, 40x, the base's turns eased in and out; 2.84 N with
    linear ramps, the J1/J5 break-aways at each turn's start)."""
    out = {s: run_once(load_scenario(), OpenDoorRequest(strategy=s, hinge_error_mm=20.0))
           for s in ("passive", "all-active")}
    for s, o in out.items():
        assert o["success"], (s, o["message"])
        # The pull's door angle comes from the hinge refitted to its own knob points (issue 12 item 5):
        # the door stops within a degree of 90 true (89.5 and 89.7; the believed hinge alone: 91.4),
        # the refit having moved the hinge back across the leaf (-11 mm of the 20; at 0 mm it moves +7).
        assert o["true_door_angle_deg"] == pytest.approx(90.0, abs=1.0), s
        refit = o["plan"]["hinge_refit"]
        assert refit["active"] and refit["shift_x_m"] < -0.005 and refit["rms_m"] < 0.005, (s, refit)
    passive, active = (out[s]["grasp_force_n"]["radial_peak"] for s in ("passive", "all-active"))
    assert passive < 2.0
    assert active / passive >= 20.0
    # the gripper along the door's normal: turning the knob left it level, so the grasp's pitch is not
    # forced through the pull (the vertical peak was 10.4 N with the gripper along the base's heading)
    assert out["passive"]["grasp_force_n"]["vertical_peak"] < 8.0
    # the pull alone: the arm a rod free at both ends against a stiff one
    assert out["passive"]["grasp_force_by_phase_n"]["pull"]["radial_peak"] < 2.0
    assert out["all-active"]["grasp_force_by_phase_n"]["pull"]["radial_peak"] > 20.0


def test_a_plan_that_breaks_a_limit_is_refused_before_the_base_moves(virtual_channel):
    system = _system(virtual_channel)
    system.start()
    try:
        with pytest.raises(SequenceError) as info:
            asyncio.run(open_door(system, OpenDoorRequest(planner="ellipse")))
        assert info.value.phase == "plan" and "refused before moving" in info.value.reason
        snap = system.loop.snapshot()
        assert snap.base_command.speed == 0.0 and snap.base_command.yaw_rate == 0.0
        assert all(m is HostMode.POST_ACTIVE for m in snap.modes)      # every joint holding
        door = system.plant.truth.door_angle
        assert math.degrees(door) < 20.0                               # only the estimation arc
    finally:
        system.stop()


def test_cancelling_mid_task_leaves_the_robot_safe(virtual_channel):
    system = _system(virtual_channel)
    system.start()
    phases = []

    async def go():
        task = asyncio.ensure_future(open_door(system, OpenDoorRequest(),
                                               lambda p: phases.append(p.phase)))
        while "estimate" not in phases:
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.5)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    try:
        asyncio.run(go())
        snap = system.loop.snapshot()
        assert snap.base_command.speed == 0.0
        assert all(m is HostMode.POST_ACTIVE for m in snap.modes)
        # The tracks decelerate at the base's limit: at rest within half a second of loop time.
        system.loop.wait_until(lambda _: abs(system.plant.base_speeds()[0]) < 1e-3, 0.5,
                               "base at rest").result(timeout=30)
    finally:
        system.stop()


def test_a_knob_outside_the_workable_area_is_refused(virtual_channel):
    system = _system(virtual_channel)
    system.start()
    try:
        with pytest.raises(SequenceError, match="workable area"):
            asyncio.run(open_door(system, OpenDoorRequest(knob_position=(2.5, 0.0, 0.95))))
        assert system.plant.base_speeds() == (0.0, 0.0)
    finally:
        system.stop()


@pytest.mark.slow
def test_the_gripper_approaches_along_the_doors_normal_and_turns_the_knob_level(virtual_channel):
    # The base starts 5 deg off square: a gripper along the base's heading met the knob 5 deg yawed
    # against its axis, and turning the knob tilted it ~3.5 deg (J2, J3 then re-posed on the held knob).
    from mrr_hil.door.opening_controllers import base_pose, tool_pose
    from mrr_hil.door.sequence import LEVEL_TOLERANCE
    from mrr_hil.robot.kinematics import ArmKinematics
    from sim.scenario import scenario_from_dict
    d = load_scenario().model_dump()
    d["start_error"] = {"dx_m": 0.0, "dy_m": 0.0, "dyaw_rad": math.radians(5.0)}
    system = System(SystemSettings(sim=SimMode.LOCKSTEP, bus=BusConfig(channel=virtual_channel)),
                    scenario=scenario_from_dict(d, "yawed 5 deg"))
    seen = {}
    kin = ArmKinematics(system.robot)

    def progress(p) -> None:
        loop, truth = system.loop, system.plant.truth
        if p.phase == "estimate" and "yaw" not in seen:          # the knob grasped and turned, the door closed
            _, yaw_o = tool_pose(kin, loop.q, base_pose(loop))
            n = truth.door_normal()
            into_g = math.atan2(-n[1], -n[0])
            seen["yaw"] = math.remainder(yaw_o + truth.base_pose_in_G()[2] - into_g, math.tau)
        if p.phase == "set-j2" and "pitch" not in seen:
            q = loop.snapshot().q
            seen["pitch"] = q[1] + q[2] + q[3]

    system.start()
    try:
        with pytest.raises(SequenceError, match="plan"):       # 10 deg: the estimation's arc is already more
            asyncio.run(open_door(system, OpenDoorRequest(target_angle_deg=10.0), progress))
    finally:
        system.stop()
    assert abs(seen["yaw"]) < math.radians(2.0), math.degrees(seen["yaw"])
    assert abs(seen["pitch"]) < LEVEL_TOLERANCE / 2, seen["pitch"]


@pytest.mark.slow
def test_an_arm_that_static_friction_stops_a_few_mm_short_still_reaches_the_knob():
    # The sweep's seed 90: the last 7.5 mrad of J5's move to the knob stay in its static friction and the
    # arm comes to rest 3.1 mm from the grasp pose (the old 3 mm tolerance: "not reached within 20 s").
    from mrr_hil.sweep.space import SweepSpace
    space = SweepSpace(target_angle_deg=10.0)
    out = run_once(space.scenario(90), space.request(90))
    assert out["failed_phase"] == "plan", out["message"]          # 10 deg: past the grasp and the estimate


def test_request_validation():
    with pytest.raises(ValueError):
        OpenDoorRequest(side="up")
    with pytest.raises(ValueError):
        OpenDoorRequest(target_angle_deg=500)
    with pytest.raises(ValueError):
        OpenDoorRequest(unknown=1)
    assert OpenDoorRequest().strategy == "passive"


def test_grasp_force_figures_use_every_sync_of_every_phase_of_the_grasp():
    from mrr_hil.service.open_door_command import Recording, grasp_forces
    rec = Recording()
    assert math.isnan(grasp_forces(rec)["radial_peak"])
    # One spike among 10 SYNCs: a 1-in-10 figure row could miss it, the force figures must not.
    rec.grasp["pull"] = [(0.5, -3.0, 1.0)] * 9 + [(-2.5, -3.0, 1.0)]
    f = grasp_forces(rec, "pull")
    assert f["radial_peak"] == pytest.approx(2.5)
    assert f["radial_rms"] == pytest.approx(math.sqrt((9 * 0.25 + 6.25) / 10))
    assert f["vertical_peak"] == pytest.approx(3.0) and f["tangential_peak"] == pytest.approx(1.0)
    # The whole grasp takes in the other phases: a spike while estimating is the grasp's peak too.
    rec.grasp["estimate"] = [(0.1, 0.0, 0.0), (4.0, -1.0, 0.5)]
    whole = grasp_forces(rec)
    assert whole["radial_peak"] == pytest.approx(4.0) and whole["vertical_peak"] == pytest.approx(3.0)
    assert grasp_forces(rec, "pull")["radial_peak"] == pytest.approx(2.5)
    assert math.isnan(grasp_forces(rec, "hold")["radial_peak"])
