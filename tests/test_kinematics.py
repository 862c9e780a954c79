"""Forward kinematics vs MuJoCo, the Jacobian, IK and the opening configuration."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mrr_hil.robot.dynamics import ArmDynamics
from mrr_hil.robot.kinematics import ArmKinematics, ConfigurationError, IKError
from mrr_hil.robot.robot_description import load_robot

ROBOT = load_robot()
KIN = ArmKinematics(ROBOT)
DYN = ArmDynamics(ROBOT)

q_strategy = st.tuples(*[st.floats(j.lower, j.upper) for j in ROBOT.joints]).map(np.array)


def test_zero_configuration_is_stretched_forward():
    p = KIN.tcp_position(np.zeros(5))
    assert np.allclose(p, [0.5 + 0.4 + 0.12, 0.0, ROBOT.shoulder_height])


def test_closed_form_reach():
    """The reduced closed form (module docstring) of the generalised eq. 18-20."""
    q = np.array([0.3, 0.4, -0.7, 0.2, 0.5])
    l2, l3, lg = 0.5, 0.4, ROBOT.gripper.length
    rho = l2 * np.cos(q[1]) + l3 * np.cos(q[1] + q[2])
    z4 = ROBOT.shoulder_height + l2 * np.sin(q[1]) + l3 * np.sin(q[1] + q[2])
    th = q[1] + q[2] + q[3]
    x = np.array([np.cos(th) * np.cos(q[4]), np.sin(q[4]), np.sin(th) * np.cos(q[4])])  # in the J1 frame
    c1, s1 = np.cos(q[0]), np.sin(q[0])
    x = np.array([c1 * x[0] - s1 * x[1], s1 * x[0] + c1 * x[1], x[2]])
    expected = np.array([rho * c1, rho * s1, z4]) + lg * x
    assert np.allclose(KIN.tcp_position(q), expected, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(q_strategy)
def test_fk_and_jacobian_match_mujoco(q):
    assert np.allclose(KIN.tcp_position(q), DYN.tcp_position(q), atol=1e-9)
    assert np.allclose(KIN.jacobian(q), DYN.tcp_jacobian(q), atol=1e-9)


def test_jacobian_matches_finite_differences():
    q = np.array([0.2, 0.5, -0.4, 0.3, -0.6])
    J = KIN.jacobian(q)
    h = 1e-6
    for i in range(5):
        dq = np.zeros(5)
        dq[i] = h
        num = (KIN.tcp_position(q + dq) - KIN.tcp_position(q - dq)) / (2 * h)
        assert np.allclose(J[:3, i], num, atol=1e-7)


@settings(max_examples=15, deadline=None)
@given(q_strategy)
def test_ik_recovers_reachable_positions(q):
    target = KIN.tcp_position(q)
    sol = KIN.inverse(target, q0=q + 0.2)
    assert np.linalg.norm(KIN.tcp_position(sol) - target) < 1e-4
    assert np.all(sol >= ROBOT.lower) and np.all(sol <= ROBOT.upper)


def test_ik_level_gripper_and_yaw():
    target = np.array([0.8, 0.2, 0.95])
    sol = KIN.inverse(target, yaw=0.3, level=True)
    p, R = KIN.tcp_pose(sol)
    assert np.linalg.norm(p - target) < 1e-4
    x = R[:, 0]
    assert abs(x[2]) < 1e-3
    assert np.allclose(x[:2] / np.linalg.norm(x[:2]), [np.cos(0.3), np.sin(0.3)], atol=1e-3)


def test_ik_refuses_unreachable_with_residual():
    with pytest.raises(IKError) as err:
        KIN.inverse([3.0, 0.0, 1.0], restarts=2)
    assert err.value.residual > 1.0
    assert "residual" in str(err.value)


def test_opening_configuration():
    h = 0.95
    q, d15 = KIN.opening_configuration(h)
    assert np.isclose(np.sin(q[1]), (h - ROBOT.shoulder_height) / 0.5)
    assert q[2] == -q[1] and q[3] == 0.0
    chain = KIN.chain(q)
    # J4 (= J5, the DAUJ) at the knob height, d15 away from J1's axis, J5 vertical.
    assert np.isclose(chain.origins[3][2], h)
    assert np.isclose(np.linalg.norm(chain.origins[4][:2]), d15)
    assert np.allclose(chain.axes[4], [0, 0, 1])
    assert np.isclose(KIN.tcp_position(q)[2], h)
    with pytest.raises(ConfigurationError):
        KIN.opening_configuration(2.0)


def test_the_written_out_rotation_is_scipys():
    from scipy.spatial.transform import Rotation
    from mrr_hil.robot.kinematics import rotation
    rng = np.random.default_rng(3)
    for _ in range(20):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(-np.pi, np.pi)
        assert np.allclose(rotation(axis, angle), Rotation.from_rotvec(axis * angle).as_matrix(), atol=1e-12)
