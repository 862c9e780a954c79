"""The grasp's twist: the wrench observer against its tare, the stiffness fit, the knob's yaw."""
from __future__ import annotations

import math

import numpy as np
import pytest

from mrr_hil.door.grasp_twist import (Average, GraspTorqueObserver, GraspTwistError, centred_mean,
                                      fit_twist_stiffness, knob_yaws)
from mrr_hil.robot.dynamics import ArmDynamics
from mrr_hil.robot.kinematics import ArmKinematics
from mrr_hil.robot.robot_description import load_robot

# The arm as it holds the default door's knob (J2, J3 at the grasp's angles, the gripper level).
Q_GRASP = np.array([-0.011, 0.5354, -0.5478, 0.0117, -0.027])


@pytest.fixture(scope="module")
def arm():
    robot = load_robot()
    return ArmKinematics(robot), ArmDynamics(robot)


def _joint_torques(kin, dyn, q, w_knob, model_error):
    """What the modules' sensors read with `w_knob` on the knob: the static balance tau = g - J^T W_arm,
    with a gravity model that is off by `model_error` (the real arm's, which the tare absorbs)."""
    return dyn.gravity(q) + model_error - kin.jacobian(q).T @ (-np.asarray(w_knob, float))


def test_the_tare_takes_out_what_the_gravity_model_gets_wrong(arm):
    kin, dyn = arm
    model_error = np.array([0.3, -3.5, -1.9, 0.05, -0.02])      # N m: J2's and J3's as measured on the plant
    q_ref = Q_GRASP + np.array([0.0, 0.0, 0.0125, -0.0125, 0.0])  # the arm settles a little once grasped
    obs = GraspTorqueObserver(kin, dyn, q_ref, _joint_torques(kin, dyn, q_ref, np.zeros(6), model_error))
    # N, N m on the knob, none of it along the one direction the joints do not see (the roll torque)
    w = np.array([0.8, -1.6, 2.0, 0.0, 0.05, 0.21])
    _, _, vt = np.linalg.svd(kin.jacobian(Q_GRASP).T)
    w -= (w @ vt[-1]) * vt[-1]
    tau = _joint_torques(kin, dyn, Q_GRASP, w, model_error)
    assert obs.torque_z(Q_GRASP, tau) == pytest.approx(w[5], abs=1e-9)
    np.testing.assert_allclose(obs.wrench(Q_GRASP, tau), w, atol=1e-9)
    # Without the tare (the model taken as right), J2's 3.5 N m model error reads as a wrench.
    bare = GraspTorqueObserver(kin, dyn, q_ref, dyn.gravity(q_ref))
    assert abs(bare.torque_z(Q_GRASP, tau) - 0.21) > 0.05 or \
        np.abs(bare.wrench(Q_GRASP, tau)[:3] - w[:3]).max() > 1.0


def test_the_roll_torque_is_the_one_wrench_the_five_joints_do_not_see(arm):
    kin, dyn = arm
    obs = GraspTorqueObserver(kin, dyn, Q_GRASP, dyn.gravity(Q_GRASP))
    assert obs.vertical_observability(Q_GRASP) > 0.99
    # a torque about the gripper's own axis (along the rod, horizontal) moves no joint's torque
    _, rot = kin.tcp_pose(Q_GRASP)
    roll = np.r_[np.zeros(3), rot[:, 0]]
    tau = _joint_torques(kin, dyn, Q_GRASP, 0.7 * roll + np.r_[0, 0, 0, 0, 0, 0.1], np.zeros(5))
    assert obs.torque_z(Q_GRASP, tau) == pytest.approx(0.1, abs=0.01)


def test_the_stiffness_is_the_torques_slope_over_the_grippers_yaw():
    rng = np.random.default_rng(3)
    yaw = 0.02 + 4e-4 * np.sin(np.linspace(0, 12, 2000))           # the gripper swinging 0.4 mrad
    tz = 110.0 * (yaw - 0.02) + 0.03 + rng.normal(0, 0.04, yaw.size)
    cal = fit_twist_stiffness(yaw, tz)
    assert cal.stiffness == pytest.approx(110.0, abs=4 * cal.stiffness_std)
    assert 0.5 < cal.stiffness_std < 10.0 and cal.n_samples == 2000
    assert cal.yaw_spread_mrad == pytest.approx(0.4 / math.sqrt(2), rel=0.05)


def test_correlated_noise_widens_the_stiffness_sigma():
    rng = np.random.default_rng(4)
    yaw = 4e-4 * np.sin(np.linspace(0, 12, 2000))
    white = rng.normal(0, 0.04, yaw.size)
    slow = np.convolve(rng.normal(0, 0.04, yaw.size + 19), np.ones(20) / np.sqrt(20), mode="valid")
    assert (fit_twist_stiffness(yaw, 110 * yaw + slow).stiffness_std
            > 2 * fit_twist_stiffness(yaw, 110 * yaw + white).stiffness_std)


@pytest.mark.parametrize("yaw, tz, match", [
    (np.zeros(5), np.zeros(5), "need 10 or more"),
    (np.zeros(50), np.linspace(0, 1, 50), "did not change"),
    (np.linspace(0, 1e-3, 50), -100 * np.linspace(0, 1e-3, 50), "outside"),
    (np.linspace(0, 1e-5, 50), np.random.default_rng(0).normal(0, 0.1, 50), "too little|outside"),
])
def test_a_stiffness_the_samples_cannot_give_is_refused(yaw, tz, match):
    with pytest.raises(GraspTwistError, match=match):
        fit_twist_stiffness(yaw, tz)


def test_the_knobs_yaw_is_the_tools_less_the_twist():
    tool = np.linspace(0.0, 0.25, 200)
    tz = 0.1 + 0.4 * tool                                          # the torque grows as the door turns
    knob = knob_yaws(tool, tz, 110.0)
    # the twist's trend comes out of the rotation the fit sees: 0.4 / 110 of it
    slope = np.polyfit(tool, knob, 1)[0]
    assert slope == pytest.approx(1 - 0.4 / 110.0, abs=1e-9)
    with pytest.raises(ValueError, match="200 yaws and 3 torques"):
        knob_yaws(tool, tz[:3], 110.0)


def test_centred_mean_keeps_a_ramp_and_averages_noise():
    x = np.arange(20.0)
    np.testing.assert_allclose(centred_mean(x, 5), x, atol=1e-12)   # narrowing at the ends keeps a ramp
    noisy = np.random.default_rng(1).normal(0, 1, 2000)
    assert centred_mean(noisy, 11).std() < 0.4
    np.testing.assert_array_equal(centred_mean(x, 1), x)


def test_average_finishes_with_the_mean_after_its_cycles():
    vals = iter([1.0, 2.0, 6.0])
    avg = Average(lambda loop: [next(vals), 1.0], 3)
    assert avg.update(None, 0.0) is None and avg.update(None, 0.002) is None
    np.testing.assert_allclose(avg.update(None, 0.004), [3.0, 1.0])
    with pytest.raises(ValueError):
        Average(lambda loop: 0.0, 0)
