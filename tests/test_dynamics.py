"""Nominal dynamics (M, C, g from MuJoCo), the constraint matrix L and the reduced model."""
import numpy as np
import pytest

from mrr_hil.robot.dynamics import (ArmDynamics, ConstraintError, choose_partition, circle_constraint_jacobian,
                              constraint_L, point_constraint_jacobian, reduced_dynamics)
from mrr_hil.robot.kinematics import ArmKinematics
from mrr_hil.robot.robot_description import load_robot

ROBOT = load_robot()
DYN = ArmDynamics(ROBOT)
KIN = ArmKinematics(ROBOT)
RNG = np.random.default_rng(3)


def random_state():
    q = RNG.uniform(ROBOT.lower, ROBOT.upper)
    return q, RNG.normal(0, 1.0, 5)


def test_mass_matrix_spd_and_includes_armature():
    q, _ = random_state()
    M = DYN.mass_matrix(q)
    assert np.allclose(M, M.T)
    assert np.all(np.linalg.eigvalsh(M) > 0)
    assert np.all(np.diag(M) >= ROBOT.armature - 1e-12)


def test_gravity_at_stretched_arm():
    g = DYN.gravity(np.zeros(5))
    # J1 and J5 are vertical axes: no gravity torque; J2 carries the whole arm.
    assert abs(g[0]) < 1e-9 and abs(g[4]) < 1e-9
    assert g[1] > g[2] > g[3] > 0


def test_coriolis_times_consistent_with_bias():
    q, qd = random_state()
    assert np.allclose(DYN.coriolis_times(q, qd, qd), DYN.coriolis(q, qd), atol=1e-10)
    C = DYN.coriolis_matrix(q, qd)
    u = RNG.normal(size=5)
    assert np.allclose(C @ u, DYN.coriolis_times(q, qd, u), atol=1e-10)


def test_mdot_minus_2c_is_skew():
    q, qd = random_state()
    h = 1e-6
    Mdot = (DYN.mass_matrix(q + h * qd) - DYN.mass_matrix(q - h * qd)) / (2 * h)
    N = Mdot - 2 * DYN.coriolis_matrix(q, qd)
    assert np.allclose(N, -N.T, atol=1e-6)


def test_inverse_dynamics_matches_mujoco_forward():
    import mujoco
    q, qd = random_state()
    tau = RNG.normal(0, 5, 5)
    m, d = DYN.model, mujoco.MjData(DYN.model)
    d.qpos[:] = q
    d.qvel[:] = qd
    d.qfrc_applied[:] = tau
    m.jnt_limited[:] = 0
    mujoco.mj_forward(m, d)
    m.jnt_limited[:] = 1
    assert np.allclose(DYN.inverse_dynamics(q, qd, d.qacc), tau, atol=1e-8)


@pytest.mark.parametrize("kind", ["point", "circle"])
def test_L_annihilates_constraint(kind):
    q, _ = KIN.opening_configuration(0.95)
    q = q + np.array([0.1, 0.0, 0.0, 0.05, -0.2])
    if kind == "point":
        Jc = point_constraint_jacobian(KIN, q)
    else:
        Jc = circle_constraint_jacobian(KIN, q, center_xy=[0.9, -0.6])
    L, ind, dep = constraint_L(Jc)
    m = Jc.shape[0]
    assert L.shape == (5, 5 - m) and len(dep) == m
    assert np.allclose(L.T @ Jc.T, 0, atol=1e-10)        # eq. 10
    assert np.allclose(L[ind], np.eye(5 - m))             # eq. 9
    # qdot = L qdot1 keeps the TCP on the constraint to first order.
    qd = L @ RNG.normal(size=5 - m)
    assert np.allclose(Jc @ qd, 0, atol=1e-10)


def test_partition_refuses_rank_deficient():
    with pytest.raises(ConstraintError):
        choose_partition(np.array([[1.0, 0, 0, 0, 0], [2.0, 0, 0, 0, 0]]))
    with pytest.raises(ConstraintError):
        constraint_L(np.array([[1.0, 1, 0, 0, 0]]), partition=([0, 1, 2, 3], [4]))


def test_reduced_dynamics_matches_projected_full_model():
    """M1 qdd1 + C1 qd1 = L^T (tau - g) for motion on the constraint (eq. 12 without friction)."""
    q, _ = KIN.opening_configuration(0.95)
    q = q + np.array([0.1, 0.0, 0.0, 0.05, -0.2])
    jc = lambda qq: point_constraint_jacobian(KIN, qq)
    L, ind, dep = constraint_L(jc(q))
    qd1 = RNG.normal(0, 0.5, 5 - 3)
    qd = L @ qd1
    red = reduced_dynamics(DYN, jc, q, qd, partition=(ind, dep))
    assert np.allclose(red.M1, red.L.T @ DYN.mass_matrix(q) @ red.L)
    assert np.allclose(red.Gamma1_inv, red.L.T @ np.diag(1 / ROBOT.array("gear_ratio")))
    # Pick qdd1, build the full qdd = L qdd1 + Ldot qd1, the torque from the full model:
    qdd1 = RNG.normal(size=2)
    h = 1e-6
    Ldot = (constraint_L(jc(q + h * qd), (ind, dep), check=False)[0]
            - constraint_L(jc(q - h * qd), (ind, dep), check=False)[0]) / (2 * h)
    qdd = L @ qdd1 + Ldot @ qd1
    tau = DYN.inverse_dynamics(q, qd, qdd)
    lhs = red.M1 @ qdd1 + red.C1 @ qd1
    rhs = L.T @ (tau - DYN.gravity(q))
    assert np.allclose(lhs, rhs, atol=1e-6)
