"""The MuJoCo plant: joint module physics, sensors, base, door, grasp (fast, lockstep)."""
from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from mrr_hil.robot.robot_description import load_robot
from sim.joint_physics import eq2_friction
from sim.plant import Plant
from sim.scenario import Scenario, load_scenario, scenario_from_dict

PERIOD = 0.002
QUIET = {"sensors": {"torque_noise_std_nm": 0.0, "vision_noise_std_m": 0.0}}


@pytest.fixture(scope="module")
def robot():
    return load_robot()


def quiet_plant(robot, **overrides) -> Plant:
    data = {**QUIET, **overrides}
    return Plant(robot, Scenario.model_validate(data))


def run(plant: Plant, seconds: float, each=None) -> None:
    for _ in range(round(seconds / PERIOD)):
        if each is not None:
            each(plant)
        plant.step(PERIOD)


def encoder_positions(plant: Plant) -> np.ndarray:
    return np.array([plant.joint_sensors(i).position for i in range(plant.n_joints)])


# -- friction (eq. 2) --------------------------------------------------------------------------

@pytest.mark.parametrize("velocity", [0.05, -0.15, 0.6])
def test_friction_torque_matches_eq2(robot, velocity):
    """Drive J1 (vertical axis: no gravity, constant inertia) at constant speed; the mean torque is eq. 2."""
    p = quiet_plant(robot)
    p.set_arm_configuration([-1.0 if velocity > 0 else 1.0, 0.5, -0.5, 0.0, 0.0])
    p.set_brake(0, False)
    q0 = p.joint_sensors(0).position
    kp, kd = 2000.0, 150.0            # ~critically damped on J1's ~2.5 kg m^2
    taus, sensed = [], []
    n = round(1.0 / PERIOD)
    for k in range(n):
        s = p.joint_sensors(0)
        ref = q0 + velocity * p.time
        tau = kp * (ref - s.position) + kd * (velocity - s.velocity)
        p.set_joint_torque(0, tau)
        p.step(PERIOD)
        if k >= 0.6 * n:
            taus.append(tau)
            sensed.append(p.joint_sensors(0).torque)
    j = p.true_robot.joints[0]
    expected = float(eq2_friction(velocity, j.b_m, j.gear_ratio, j.f_c, j.f_s, j.f_tau))
    measured = float(np.mean(taus))
    assert measured == pytest.approx(expected, rel=0.03, abs=0.03)
    # the joint's torque sensor is on the link side of the friction: at constant speed it reads ~0
    assert abs(float(np.mean(sensed))) < 0.05 * abs(expected) + 0.05


def test_friction_sticks_below_breakaway(robot):
    """A torque below f_c + f_s does not move a joint; just above, it does."""
    j = robot.joints[0]
    for tau, moves in ((0.9 * (j.f_c + j.f_s), False), (1.3 * (j.f_c + j.f_s), True)):
        p = quiet_plant(robot)
        p.set_brake(0, False)
        q0 = p.arm_configuration()[0]
        run(p, 0.3, lambda pl: pl.set_joint_torque(0, tau))
        moved = abs(p.arm_configuration()[0] - q0)
        assert bool(moved > 1e-3) is moves, (tau, moved)


# -- brake -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("config", ["tucked", "opening"])
def test_brake_holds_arm_against_gravity(robot, config):
    p = quiet_plant(robot)
    if config == "opening":
        p.set_arm_configuration(p.nominal_opening_configuration())
    q0 = encoder_positions(p)
    run(p, 2.0)
    drift_counts = (encoder_positions(p) - q0) / p.joints.resolution
    assert np.all(np.abs(drift_counts) <= 1.0), drift_counts
    # the torque sensors read the gravity load the brakes hold (J2 carries the most)
    assert p.joint_sensors(1).torque > 10.0


def test_without_brake_the_arm_falls(robot):
    p = quiet_plant(robot)
    p.set_arm_configuration(p.nominal_opening_configuration())
    q0 = p.arm_configuration()
    for i in range(5):
        p.set_brake(i, False)
    run(p, 0.5)
    assert p.arm_configuration()[1] < q0[1] - 0.1          # the upper arm drops


def test_brake_reengages_where_the_joint_is(robot):
    p = quiet_plant(robot)
    p.set_brake(0, False)
    run(p, 0.3, lambda pl: pl.set_joint_torque(0, 10.0))
    p.set_joint_torque(0, 0.0)
    run(p, 0.3)
    p.set_brake(0, True)                               # while still coasting: it stops the joint
    run(p, 0.2)
    assert abs(p.joint_sensors(0).velocity) < 1e-6
    q = p.joint_sensors(0).position
    run(p, 0.5, lambda pl: pl.set_joint_torque(0, 50.0))     # well below the holding torque
    assert abs(p.joint_sensors(0).position - q) < 5 * p.joints.resolution[0]


# -- determinism -----------------------------------------------------------------------------------

def test_lockstep_determinism(robot):
    sc = load_scenario()          # noisy sensors, perturbed joints, start error
    a, b = Plant(robot, sc), Plant(robot, sc)
    rng = np.random.default_rng(7)
    cmds = rng.uniform(-20, 20, size=(150, 5))
    for p in (a, b):
        for i in range(5):
            p.set_brake(i, i >= 3)
    for k in range(150):
        out = []
        for p in (a, b):
            for i in range(5):
                p.set_joint_torque(i, cmds[k, i])
            p.set_base_velocity(0.1 * math.sin(k / 20), 0.2)
            p.step(PERIOD)
            out.append(([p.joint_sensors(i) for i in range(5)], p.base_odometry(), p.base_speeds(),
                        p.observe_knob().tobytes()))
        assert out[0] == out[1]


# -- dynamics sign and magnitude -------------------------------------------------------------------

def test_positive_j1_torque_accelerates_as_the_model_says(robot):
    p = quiet_plant(robot)
    p.set_arm_configuration([0.0, 0.5, -0.5, 0.0, 0.0])
    p.set_brake(0, False)
    tau = 20.0
    p.set_joint_torque(0, tau)
    p.step(p.timestep)
    m, d = p.model, p.data
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    # J2..J5 are locked by their brakes: the free dofs are the base's and J1 (door is another tree)
    free = list(p._base_dof) + [int(p.joints.dof[0])]
    Minv = np.linalg.inv(M[np.ix_(free, free)])
    j = p.true_robot.joints[0]
    expected = Minv[-1, -1] * (tau - (j.f_c + j.f_s))            # static friction at breakaway
    qacc = d.qacc[p.joints.dof[0]]
    assert qacc > 0
    assert qacc == pytest.approx(expected, rel=0.03)
    # and it keeps going the right way: the TCP swings toward +y of O (counter-clockwise from above)
    y0 = p.truth.tcp_in_G()[1]
    run(p, 0.2)
    assert p.arm_configuration()[0] > 0.05 and p.truth.tcp_in_G()[1] > y0 + 0.03


# -- switches ----------------------------------------------------------------------------------------

def test_limit_and_home_switches(robot):
    p = quiet_plant(robot)
    j = robot.joints[0]
    q = np.array([0.0, 0.5, -0.5, 0.0, 0.0])
    cases = [(j.upper - 0.01, (False, True, False)), (j.upper - 0.05, (False, False, False)),
             (j.lower + 0.01, (True, False, False)), (0.0, (False, False, True)),
             (0.01, (False, False, False)), (-0.003, (False, False, True))]
    for q1, (lo, up, home) in cases:
        q[0] = q1
        p.set_arm_configuration(q)
        s = p.joint_sensors(0)
        assert (bool(s.limit_lower), bool(s.limit_upper), bool(s.home_switch)) == (lo, up, home), q1


def test_encoder_quantisation(robot):
    sc = Scenario.model_validate({**QUIET, "joints": {"J2": {"encoder_counts": 4096}}})
    p = Plant(robot, sc)
    p.set_arm_configuration([0.0, 0.5001, -0.5, 0.0, 0.0])
    res = 2 * math.pi / 4096
    pos = p.joint_sensors(1).position
    assert pos / res == pytest.approx(round(pos / res), abs=1e-9)
    assert abs(pos - 0.5001) <= res / 2


# -- grasp, latch, door -------------------------------------------------------------------------------

def test_grasp_refused_when_far_accepted_at_knob(robot):
    p = quiet_plant(robot)
    assert not p.grasp()                             # tucked: far from the knob
    p.set_arm_configuration(p.nominal_opening_configuration())
    assert p.grasp_error()[0] < 1e-6
    assert p.grasp() and p.truth.grasped
    # nothing jumps at activation
    run(p, 0.2)
    assert p.grasp_error()[0] < 1e-3
    p.release()
    assert not p.truth.grasped and not p.truth.grasp_wrench().active


def test_grasp_with_start_error_needs_the_true_pose(robot):
    p = Plant(robot, load_scenario())                # 2 cm / 1.5 cm / 0.03 rad start error
    p.set_arm_configuration(p.nominal_opening_configuration())
    assert not p.grasp()
    p.set_arm_configuration(p.grasp_configuration())
    assert p.grasp_error()[0] < 1e-6 and p.grasp_error()[1] < 1e-6
    assert p.grasp()


def _knob_in_gripper(p: Plant) -> np.ndarray:
    d = p.data
    R = d.xmat[p._gripper].reshape(3, 3)
    return R.T @ (d.xpos[p._knob_body] - d.xpos[p._gripper])


def test_closing_fingers_centre_the_knob_on_the_roll_axis(robot):
    """An approach a few mm off: the fingers pull the knob onto the roll axis, the depth stays."""
    p = quiet_plant(robot)
    q = p.nominal_opening_configuration()
    p.set_arm_configuration(q + np.array([0.008, 0.006, 0.0, 0.0, -0.01]))
    off0 = _knob_in_gripper(p)
    assert 0.004 < float(np.hypot(off0[1], off0[2])) < 0.02          # off the axis, within the tolerance
    assert p.grasp() and not p.gripper_closed                          # holding, not yet closed
    for i in (0, 3, 4):                                                # J1, J4, J5 free to follow
        p.set_brake(i, False)
    run(p, 0.1)
    assert not p.gripper_closed
    run(p, 1.0)
    assert p.gripper_closed
    off = _knob_in_gripper(p)
    assert float(np.hypot(off[1], off[2])) < 5e-4
    assert off[0] == pytest.approx(off0[0], abs=1e-3)


def _grasped_paper_modes(robot, **overrides) -> Plant:
    """Grasped in the opening configuration, J2/J3 held (brakes), J1/J4/J5 limp (zero torque)."""
    p = quiet_plant(robot, **overrides)
    p.set_arm_configuration(p.nominal_opening_configuration())
    assert p.grasp()
    for i in (0, 3, 4):
        p.set_brake(i, False)
    return p


@pytest.mark.parametrize("side", ["left", "right"])
def test_door_latched_until_knob_turned_then_pulling_opens_it(robot, side):
    p = _grasped_paper_modes(robot, door={"side": side})
    p.set_base_velocity(-0.1, 0.0)
    run(p, 0.5)
    assert p.truth.latched and abs(p.truth.door_angle) < 5e-3   # the latch is a stiff (soft) equality
    pull = p.truth.grasp_wrench()
    assert pull.tangential > 100.0                    # large ...
    assert np.all(np.isfinite(pull.force)) and pull.tangential < 2000.0   # ... but finite
    p.set_base_velocity(0.0, 0.0)
    run(p, 0.3)
    p.turn_knob()                                     # gripper.knob_turn_angle past the threshold
    run(p, 0.5)
    assert not p.truth.latched and p.truth.knob_angle > p.scenario.door.latch_threshold_rad
    p.set_base_velocity(-0.1, 0.0)
    run(p, 1.5)
    assert p.truth.door_angle > 0.1
    assert p.truth.grasped
    # the knob went where the host's model says: r*u(phi) in G
    s = -1.0 if side == "left" else 1.0
    phi = p.truth.door_angle
    expect = p.truth.radius * np.array([-math.sin(phi), s * math.cos(phi)])
    assert np.allclose(p.truth.knob_in_G()[:2], expect, atol=1e-6)


def test_door_stays_shut_without_pull(robot):
    p = _grasped_paper_modes(robot)
    p.turn_knob()
    run(p, 1.0)
    assert not p.truth.latched and p.truth.door_angle < 0.02


def test_grasp_wrench_radial_dominates_when_base_pushes_sideways(robot):
    p = quiet_plant(robot)
    p.set_arm_configuration(p.nominal_opening_configuration())
    assert p.grasp()                                  # all brakes engaged: a stiff arm
    p.set_base_velocity(0.0, 0.3)                     # turning in place swings the TCP along the leaf
    run(p, 0.5)
    w = p.truth.grasp_wrench()
    assert abs(w.radial) > 100.0
    assert abs(w.radial) > 3 * abs(w.tangential) and abs(w.radial) > 3 * abs(w.vertical)


def test_grasp_wrench_balances_a_hanging_arm(robot):
    """Limp arm hanging from the knob: the grasp carries weight (vertical < 0 on the knob = pushes down... or holds up)."""
    p = _grasped_paper_modes(robot)
    for i in range(5):
        p.set_brake(i, False)
    run(p, 0.3)
    w = p.truth.grasp_wrench()
    # the gripper hangs on the knob: the robot pulls the knob down
    assert w.vertical < -5.0


# -- base, vision, API ----------------------------------------------------------------------------------

def test_base_follows_unicycle_and_odometry(robot):
    p = quiet_plant(robot)
    x0, y0, yaw0 = p.truth.base_pose_in_G()
    p.set_base_velocity(0.2, 0.0)
    run(p, 1.0)
    p.set_base_velocity(0.0, 0.5)
    run(p, 1.0)
    p.set_base_velocity(0.0, 0.0)
    run(p, 0.3)
    x, y, yaw = p.truth.base_pose_in_G()
    ox, oy, oyaw = p.base_odometry()
    assert ox == pytest.approx(x - x0, abs=2e-3) and oy == pytest.approx(y - y0, abs=2e-3)
    assert oyaw == pytest.approx(yaw - yaw0, abs=2e-3)
    assert ox > 0.15 and oyaw > 0.3
    assert p.base_speeds() == (0.0, 0.0)


def test_observe_knob_and_ground_truth(robot):
    p = Plant(robot, load_scenario())
    obs = np.array([p.observe_knob() for _ in range(50)])
    truth = p.truth.knob_in_O()
    assert np.allclose(obs.mean(axis=0), truth, atol=0.003)
    assert np.all(np.abs(obs - truth) < 0.02)
    # the hinge seen from the true start and the knob radius are consistent
    hinge = p.truth.hinge_in_O_at_start
    assert math.hypot(*(truth - hinge)[:2]) == pytest.approx(p.truth.radius, abs=1e-9)
    assert truth[2] == pytest.approx(p.truth.knob_height, abs=1e-9)


def test_observe_door_normal_sees_the_leafs_plane_from_a_yawed_base(robot):
    d = load_scenario().model_dump()
    d["start_error"] = {"dx_m": 0.0, "dy_m": 0.0, "dyaw_rad": 0.08}
    p = Plant(robot, scenario_from_dict(d))
    obs = np.array([p.observe_door_normal() for _ in range(400)])
    n = p.truth.door_normal()
    truth = math.atan2(-n[1], -n[0]) - p.truth.base_pose_in_G()[2]
    assert abs(truth + 0.08) < 0.01        # the nominal start faces the door: the error is the start's yaw
    std = p.scenario.sensors.vision_normal_noise_std_rad
    assert abs(obs.mean() - truth) < 4 * std / math.sqrt(len(obs))
    assert 0.85 * std < obs.std() < 1.15 * std


def test_step_must_be_whole_substeps_and_mjcf_loads(robot):
    p = quiet_plant(robot)
    with pytest.raises(ValueError):
        p.step(p.timestep * 1.5)
    p.step(3 * p.timestep)
    assert p.time == pytest.approx(3 * p.timestep)
    m = mujoco.MjModel.from_xml_string(p.mjcf())
    assert m.nq == p.model.nq and m.nkey == 1


def test_torque_saturates_at_max_torque(robot):
    p = quiet_plant(robot)
    p.set_joint_torque(0, 1e4)
    p.step(PERIOD)
    assert p.data.actuator_force[p.joints.act[0]] == pytest.approx(robot.joints[0].max_torque)
    with pytest.raises(ValueError):
        p.set_joint_torque(0, float("nan"))


def test_scenario_perturbs_a_copy_of_the_description(robot):
    sc = Scenario.model_validate({"joints": {"J2": {"f_c_scale": 1.3, "link_mass_scale": 1.5, "f_s": 0.1,
                                                    "gear_ratio_scale": 1.1}}})
    p = Plant(robot, sc)
    j, n = p.true_robot.joints[1], robot.joints[1]
    assert j.f_c == pytest.approx(1.3 * n.f_c) and j.f_s == 0.1 and j.link_mass == pytest.approx(1.5 * n.link_mass)
    assert j.armature == pytest.approx(n.rotor_inertia * (1.1 * n.gear_ratio) ** 2)
    assert p.model.dof_armature[p.joints.dof[1]] == pytest.approx(j.armature)
    assert p.model.dof_damping[p.joints.dof[1]] == pytest.approx(j.b_m * j.gear_ratio)
    assert robot.joints[1].f_c == n.f_c                        # the nominal one is untouched


def test_random_scenario_plant_grasps_with_true_pose(robot):
    from sim.scenario import random_scenario
    p = Plant(robot, random_scenario(5, side="right"))
    p.set_arm_configuration(p.grasp_configuration())
    assert p.grasp()


def test_grasp_compliance_is_the_scenarios_pad_stiffness(robot):
    """Stalled pull on the latched door: stretch of the padded grasp ~ force / grasp_stiffness."""
    p = quiet_plant(robot, plant={"grasp_stiffness": 1.0e5})
    p.set_arm_configuration(p.nominal_opening_configuration())
    assert p.grasp()
    p.set_base_velocity(-0.1, 0.0)
    run(p, 0.6)
    w = p.truth.grasp_wrench()
    stretch = float(np.linalg.norm(p.truth.tcp_in_G() - p.truth.knob_in_G()))
    assert np.linalg.norm(w.force) / stretch == pytest.approx(1.0e5, rel=0.3)


def test_torque_sensors_read_the_gravity_load_on_the_brakes(robot):
    p = quiet_plant(robot)
    p.set_arm_configuration(p.nominal_opening_configuration())
    run(p, 0.3)
    mujoco.mj_forward(p.model, p.data)
    gravity = p.data.qfrc_bias[p.joints.dof]          # at rest: the torque the drives must transmit
    sensed = np.array([p.joint_sensors(i).torque for i in range(5)])
    assert np.allclose(sensed, gravity, rtol=0.01, atol=0.02), (sensed, gravity)
    assert sensed[1] > 20.0
