"""The passive joints' forecast (mrr_hil.door.passive_forecast) against the planner's own arm."""
from __future__ import annotations

import math

import numpy as np
import pytest

from mrr_hil.door.passive_forecast import BelievedArm, PassiveForecast
from mrr_hil.door.planning import OpeningGeometry, j5_position, plan_opening
from mrr_hil.robot.angles import wrap_angle
from mrr_hil.robot.robot_description import load_robot

ROBOT = load_robot()


def _plan(side: str, door_yaw: float = 0.0):
    g = OpeningGeometry.from_robot(ROBOT, 0.80, 0.95, side, door_yaw)
    start = j5_position(g, 0.0) - g.d15 * np.array([math.cos(0.2), g.sign * math.sin(0.2)])
    return g, plan_opening(g, start, 0.0, math.pi / 2, "arc")


@pytest.mark.parametrize("side,door_yaw", [("left", 0.0), ("right", 0.0), ("left", 0.05)])
def test_the_believed_arm_is_the_plans_arm_at_every_node(side, door_yaw):
    g, plan = _plan(side, door_yaw)
    arm = BelievedArm(g, float(plan.phi[0]))
    for k in range(len(plan.phi)):              # node after node, as the loop walks the path
        x, y = plan.base_xy[k]
        q1, q5, reach = arm.at(float(x), float(y), float(plan.base_yaw[k]))
        assert arm.phi == pytest.approx(plan.phi[k], abs=1e-6), k
        assert wrap_angle(q1 - plan.q[k, 0]) == pytest.approx(0.0, abs=1e-6), k
        assert wrap_angle(q5 - plan.q[k, 4]) == pytest.approx(0.0, abs=1e-6), k
        assert reach == pytest.approx(g.d15, abs=1e-6)


@pytest.mark.parametrize("side", ["left", "right"])
def test_the_forecast_is_the_plans_joint_motion_for_the_command_that_drives_along_it(side):
    g, plan = _plan(side)
    dt = 0.05
    checked = 0
    for k in range(plan.n_square, len(plan.phi) - 1, 7):
        step = plan.base_xy[k + 1] - plan.base_xy[k]
        dyaw = plan.base_yaw[k + 1] - plan.base_yaw[k]
        heading = np.array([math.cos(plan.base_yaw[k] + dyaw / 2), math.sin(plan.base_yaw[k] + dyaw / 2)])
        v, w = float(step @ heading) / dt, dyaw / dt       # the twist that carries the base node to node
        forecast = PassiveForecast(g, float(plan.phi[k]), ahead_s=dt)
        rates = forecast.rates(*map(float, plan.base_xy[k]), float(plan.base_yaw[k]), v, w)
        want = [wrap_angle(plan.q[k + 1, j] - plan.q[k, j]) / dt for j in (0, 4)]
        for got, exp in zip((rates[0], rates[4]), want):
            assert got == pytest.approx(exp, rel=0.05, abs=2e-3), k
        assert rates[1:4] == [0.0, 0.0, 0.0]
        checked += 1
    assert checked >= 5


def test_a_base_at_rest_forecasts_no_motion_and_a_forecast_needs_a_horizon():
    g, plan = _plan("left")
    forecast = PassiveForecast(g, float(plan.phi[0]), ahead_s=0.01)
    assert forecast.rates(*map(float, plan.base_xy[0]), float(plan.base_yaw[0]), 0.0, 0.0) == [0.0] * 5
    with pytest.raises(ValueError, match="ahead_s"):
        PassiveForecast(g, 0.0, ahead_s=0.0)


def test_a_forecast_every_nth_call_gives_the_last_rates_in_between():
    g, plan = _plan("left")
    k = plan.n_square + 10
    pose = (*map(float, plan.base_xy[k]), float(plan.base_yaw[k]))
    every = PassiveForecast(g, float(plan.phi[k]), ahead_s=0.01, every=3)
    fresh = PassiveForecast(g, float(plan.phi[k]), ahead_s=0.01)
    first = every.rates(*pose, -0.1, 0.0)
    assert first == fresh.rates(*pose, -0.1, 0.0) and first[0] != 0.0
    assert every.rates(*pose, 0.0, 0.0) == first and every.rates(*pose, 0.0, 0.0) == first
    assert every.rates(*pose, 0.0, 0.0) == [0.0] * 5          # the third call after: worked out again
    with pytest.raises(ValueError, match="every"):
        PassiveForecast(g, 0.0, ahead_s=0.01, every=0)


def test_the_resting_forecast_keeps_j5_and_the_gripper_where_the_grasp_holds_them():
    """The door at rest: turned by the forecast rates while the base follows its command, the arm's J5
    and its gripper stay put in the world (to first order: 1 ms of the command). The held arm keeps
    |J1 - J5|, so the base moves as the planner's paths do: turning about J1, or along its heading
    with the rod across it."""
    from mrr_hil.door.passive_forecast import RestingDoorForecast
    from mrr_hil.robot.kinematics import ArmKinematics
    kin = ArmKinematics(ROBOT)

    def in_world(q, pose):
        chain = kin.chain(q)
        c, s = math.cos(pose[2]), math.sin(pose[2])
        j5 = chain.origins[-1]
        r = chain.tcp_rotation
        return (np.array([pose[0] + c * j5[0] - s * j5[1], pose[1] + s * j5[0] + c * j5[1]]),
                pose[2] + math.atan2(r[1, 0], r[0, 0]))

    pose, dt = (0.1, -0.2, 0.3), 1e-3
    for q1, v, w in ((0.3, 0.0, 0.3), (math.pi / 2, 0.1, 0.0), (-math.pi / 2, -0.12, -0.2)):
        q = np.array([q1, 0.5, -0.6, 0.1, -0.4])
        j5, grip = in_world(q, pose)
        f = RestingDoorForecast(tuple(kin.chain(q).origins[0][:2]), tuple(j5), ahead_s=dt)
        rates = f.rates(*pose, v, w)
        assert rates[1:4] == [0.0, 0.0, 0.0] and abs(rates[0]) + abs(rates[4]) > 0.01
        mid = pose[2] + 0.5 * w * dt
        after = (pose[0] + v * dt * math.cos(mid), pose[1] + v * dt * math.sin(mid), pose[2] + w * dt)
        j5_after, grip_after = in_world(q + dt * np.array(rates), after)
        assert np.linalg.norm(j5_after - j5) < 1e-6, (q1, v, w)
        assert abs(wrap_angle(grip_after - grip)) < 1e-6, (q1, v, w)


def test_the_held_gripper_forecast_keeps_the_gripper_where_the_knob_holds_it():
    """The whole arm passive on a knob that stays put (the odometry's calibration): turned by the forecast
    rates while the base follows its command for 1 ms, the gripper keeps its place and its heading in the
    world (to first order), whichever way the base drives or turns; the arm folds and stretches for it
    (J2, J3 move, not only J1 and J5)."""
    from mrr_hil.door.passive_forecast import HeldGripperForecast
    from mrr_hil.robot.dynamics import ArmDynamics
    from mrr_hil.robot.kinematics import ArmKinematics
    kin = ArmKinematics(ROBOT)

    def in_world(q, pose):
        p, r = kin.tcp_pose(q)
        c, s = math.cos(pose[2]), math.sin(pose[2])
        return (np.array([pose[0] + c * p[0] - s * p[1], pose[1] + s * p[0] + c * p[1], p[2]]),
                pose[2] + math.atan2(r[1, 0], r[0, 0]), math.asin(-r[2, 0]))

    q = np.array([0.1, 0.55, -0.95, 0.4, -0.1])        # reaching forward and down, as at a knob
    dt = 1e-3
    for v, w in ((0.025, 0.0), (-0.025, 0.0), (0.0, 0.05), (0.0, -0.05), (0.02, 0.03)):
        rates = HeldGripperForecast(ArmDynamics(ROBOT)).rates(q, v, w)
        p0, yaw0, pitch0 = in_world(q, (0.0, 0.0, 0.0))
        p1, yaw1, pitch1 = in_world(q + dt * np.array(rates), (v * dt, 0.0, w * dt))
        assert np.linalg.norm(p1 - p0) < 2e-3 * dt * (abs(v) + abs(w)), (v, w, p1 - p0)
        assert abs(wrap_angle(yaw1 - yaw0)) < 2e-3 * dt * (abs(v) + abs(w)) and abs(pitch1 - pitch0) < 1e-7
        if v:       # driving toward the knob folds the arm, backing away stretches it
            assert abs(rates[1]) > 1e-3 and abs(rates[2]) > 1e-3
    assert HeldGripperForecast(ArmDynamics(ROBOT)).rates(q, 0.0, 0.0) == [0.0] * 5


def test_the_held_gripper_forecast_every_nth_call_and_afresh_on_a_new_leg():
    from mrr_hil.door.passive_forecast import HeldGripperForecast
    from mrr_hil.robot.dynamics import ArmDynamics
    from mrr_hil.robot.kinematics import ArmKinematics
    q = np.array([0.1, 0.55, -0.95, 0.4, -0.1])
    f = HeldGripperForecast(ArmDynamics(ROBOT), every=3)
    first = f.rates(q, 0.025, 0.0)
    assert f.rates(q, -0.025, 0.0) == first                  # in between: the last rates
    f.restart()                                              # a new leg: worked out at once
    back = f.rates(q, -0.025, 0.0)
    assert back == pytest.approx([-r for r in first])
    with pytest.raises(ValueError, match="every"):
        HeldGripperForecast(ArmDynamics(ROBOT), every=0)
