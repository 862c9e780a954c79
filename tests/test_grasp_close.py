"""The gripper closes on the knob at the speed the host asks for (BASE_GRIPPER's `speed`), and the
task asks for a slow one: the fingers pull the passive arm across onto the knob, and the arm's
inertia (J5's rotor through the gripper's 0.12 m) starting at 20 mm/s was the largest force of the
whole grasp on most random doors."""
from __future__ import annotations

import pytest

import mrr_hil.door.sequence as sequence
from firmware_interface.codec import Codec
from firmware_interface.types import GripperAction
from mrr_hil.door.sequence import OpenDoorRequest
from mrr_hil.service.open_door_command import run_once
from mrr_hil.sweep.space import SweepSpace


def test_the_close_frame_carries_its_speed():
    codec = Codec()
    msg = codec.gripper(GripperAction.CLOSE, speed=0.005)
    assert len(msg.data) == 5
    got = codec.decode(msg).payload
    assert (got.action, got.angle, got.speed) == (GripperAction.CLOSE, 0.0, pytest.approx(0.005, abs=1e-4))
    assert codec.decode(codec.gripper(GripperAction.TURN_KNOB, 0.9)).payload.speed == 0.0


def test_the_plant_centres_the_knob_at_the_asked_speed_at_most_its_own():
    from mrr_hil.robot.robot_description import load_robot
    from sim.plant import Plant
    from sim.scenario import load_scenario
    times = {}
    for speed in (0.0, 0.005, 0.5):
        plant = Plant(load_robot(), load_scenario())
        q = plant.grasp_configuration()
        q[0] += 0.004 / 0.95                    # the knob ~4 mm across the gripper's roll axis at contact
        plant.set_arm_configuration(q)
        assert plant.grasp(speed) and not plant.gripper_closed
        t0 = plant.time
        while not plant.gripper_closed:
            plant.step(plant.timestep)
            assert plant.time - t0 < 2.0
        times[speed] = plant.time - t0
    top = load_scenario().plant.finger_centring_speed
    assert times[0.0] == pytest.approx(times[0.5], abs=0.002)          # 0 and above: the gripper's own
    assert times[0.0] == pytest.approx(0.004 / top, rel=0.15)
    assert times[0.005] == pytest.approx(times[0.0] * top / 0.005, rel=0.05)


@pytest.fixture(scope="module")
def closings():
    """Seed 9 of the sweeps (its knob a few mm across the fingers at contact) to 20 deg, the fingers closing
    at the task's speed and at the gripper's own."""
    space = SweepSpace()
    scenario, request = space.scenario(9), space.request(9).model_copy(update={"target_angle_deg": 20.0})
    runs = {"slow": run_once(scenario, request)}
    mp = pytest.MonkeyPatch()
    mp.setattr(sequence, "GRASP_CLOSE_SPEED", 0.0)
    try:
        runs["own"] = run_once(scenario, request)
    finally:
        mp.undo()
    return runs


def test_a_slow_close_halves_the_grasps_force(closings):
    slow, own = (closings[k]["grasp_force_by_phase_n"]["grasp"]["radial_peak"] for k in ("slow", "own"))
    assert closings["slow"]["success"] and closings["own"]["success"]
    # 18 Dec 2026: 1.79 N against 4.08 N
    assert slow < 2.5 < 3.5 < own, (slow, own)
