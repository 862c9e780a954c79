"""Time parametrisation and closed-loop tracking of the base path (mrr_hil.door.base_trajectory)."""
from __future__ import annotations

import numpy as np
import pytest

from mrr_hil.door.base_trajectory import (BaseLimits, BaseTrajectory, TrackingController, _turn_part,
                                     align_and_pull_trajectories,
                                     time_parametrise, tracking_error, trajectory_from_plan)
from mrr_hil.door.planning import OpeningGeometry, j5_position, plan_opening
from mrr_hil.robot.robot_description import load_robot

ROBOT = load_robot()
LIMITS = BaseLimits.from_spec(ROBOT.base)


@pytest.fixture(scope="module", params=["shortest", "ellipse"])
def trajectory(request):
    g = OpeningGeometry.from_robot(ROBOT, 0.80, 0.95, "left")
    start = j5_position(g, 0.0) - g.d15 * np.array([1.0, 0.0])
    plan = plan_opening(g, start, 0.0, np.pi / 2, request.param)
    return plan, trajectory_from_plan(plan, LIMITS)


def test_limits_are_respected(trajectory):
    _, tr = trajectory
    dt = np.diff(tr.t)
    assert np.all(dt > 0)
    tol = 1e-6
    assert np.max(np.abs(tr.v)) <= LIMITS.max_speed + tol
    assert np.max(np.abs(tr.w)) <= LIMITS.max_yaw_rate + tol
    assert np.max(np.abs(np.diff(tr.v) / dt)) <= LIMITS.max_accel * 1.01
    assert np.max(np.abs(np.diff(tr.w) / dt)) <= LIMITS.max_yaw_accel * 1.01


def test_reference_is_consistent_with_a_unicycle(trajectory):
    _, tr = trajectory
    dt = np.diff(tr.t)
    v_mid, w_mid = 0.5 * (tr.v[1:] + tr.v[:-1]), 0.5 * (tr.w[1:] + tr.w[:-1])
    heading = tr.yaw[:-1]
    # Motion is along the heading, signed by v (no side slip).
    dx, dy = np.diff(tr.x), np.diff(tr.y)
    along = np.cos(heading) * dx + np.sin(heading) * dy
    lateral = -np.sin(heading) * dx + np.cos(heading) * dy
    assert np.allclose(along / dt, v_mid, atol=5e-3)
    assert np.max(np.abs(lateral)) < 5e-4
    assert np.allclose(np.diff(tr.yaw) / dt, w_mid, atol=1e-2)


def test_trajectory_follows_the_plan(trajectory):
    plan, tr = trajectory
    assert np.allclose([tr.x[0], tr.y[0]], plan.base_xy[0])
    assert np.allclose([tr.x[-1], tr.y[-1]], plan.base_xy[-1], atol=1e-9)
    assert tr.yaw[0] == pytest.approx(plan.start_yaw)
    assert tr.v[0] == 0 and abs(tr.v[-1]) < 1e-12
    assert np.any(tr.v < 0)
    # Time-optimal-ish: no slower than twice the path at full speed plus the turns.
    bound = plan.path_length / LIMITS.max_speed + plan.total_turning / LIMITS.max_yaw_rate
    assert tr.duration < 2 * bound + 10


def test_turn_in_place_first():
    xy = np.column_stack([np.linspace(0, -1, 11), np.zeros(11)])
    tr = time_parametrise(xy, np.zeros(11), -np.ones(11), LIMITS, start_yaw=1.0)
    turning = np.abs(tr.w) > 1e-9
    first_move = int(np.argmax(np.abs(tr.v) > 0))
    assert turning[:first_move].any() and not turning[first_move:].any()
    assert np.allclose(tr.x[:first_move], 0.0) and tr.yaw[first_move] == pytest.approx(0.0)
    assert tr.x[-1] == pytest.approx(-1.0)
    assert np.max(np.abs(tr.w)) <= LIMITS.max_yaw_rate + 1e-9


def test_bad_paths_are_refused():
    with pytest.raises(ValueError, match="base_xy"):
        time_parametrise(np.zeros((1, 2)), np.zeros(1), np.ones(1), LIMITS)
    with pytest.raises(ValueError, match="NaN"):
        time_parametrise(np.array([[0, 0], [np.nan, 1]]), np.zeros(2), np.ones(2), LIMITS)
    with pytest.raises(ValueError, match="positive"):
        BaseLimits(0.4, 0.5, 0.0, 2.0)


def test_closed_loop_tracking_from_a_start_error(trajectory):
    plan, tr = trajectory
    ctl = TrackingController(tr, LIMITS)
    pose0 = np.array([tr.x[0] + 0.05 * np.cos(2.0), tr.y[0] + 0.05 * np.sin(2.0),
                      tr.yaw[0] + np.radians(5.0)])
    t, poses, cmds = simulate_unicycle(ctl, pose0, tr.duration + 2.0)
    errors = np.array([tracking_error(p, tr.sample(tt)[0]) for tt, p in zip(t, poses)])
    dist = np.hypot(errors[:, 0], errors[:, 1])
    assert dist[0] == pytest.approx(0.05, abs=1e-9)
    assert np.max(np.abs(cmds[:, 0])) <= LIMITS.max_speed + 1e-9
    assert np.max(np.abs(cmds[:, 1])) <= LIMITS.max_yaw_rate + 1e-9
    # a tracked base corrects a sideways error only by driving: it shrinks within 2 s of the
    # first drive (the shortest plan turns in place first, for 3.1 s on its eased rate) and stays small
    settled = t > max(3.0, tr.t[np.argmax(np.abs(tr.v) > 1e-6)] + 2.0)
    assert dist[settled].max() < 0.03
    assert dist[-1] < 0.01
    assert np.abs(errors[settled, 2]).max() < np.radians(3.0)


def test_controller_refuses_bad_pose(trajectory):
    _, tr = trajectory
    with pytest.raises(ValueError, match="pose"):
        TrackingController(tr, LIMITS)(np.array([0.0, np.nan, 0.0]), 0.0)


def test_alignment_and_pull_split_where_the_door_starts_to_move():
    g = OpeningGeometry.from_robot(ROBOT, 0.80, 0.95, "left")
    phi0 = np.radians(15)
    start = j5_position(g, phi0) - g.d15 * np.array([1.0, 0.0])
    plan = plan_opening(g, start, 0.0, np.pi / 2, "arc", start_angle=phi0)
    align, pull = align_and_pull_trajectories(plan, LIMITS)
    n = plan.n_square
    assert align is not None and np.allclose([align.x[0], align.y[0], align.yaw[0]], [*start, 0.0])
    # The alignment ends at rest where the pull starts, on the pull's heading: no turn in the pull.
    assert np.allclose([align.x[-1], align.y[-1]], plan.base_xy[n], atol=1e-9)
    assert align.yaw[-1] == pytest.approx(plan.base_yaw[n]) == pytest.approx(pull.yaw[0])
    assert align.v[-1] == 0 and align.w[-1] == 0 and pull.v[0] == 0
    first_move = int(np.argmax(np.abs(pull.v) > 0))
    assert np.allclose(pull.w[:first_move], 0.0)
    assert np.allclose([pull.x[-1], pull.y[-1]], plan.base_xy[-1], atol=1e-9)
    # Together they drive what the whole trajectory drives.
    whole = trajectory_from_plan(plan, LIMITS)
    assert align.duration + pull.duration == pytest.approx(whole.duration, abs=0.05)


def test_alignment_of_a_square_start_is_just_the_turn():
    g = OpeningGeometry.from_robot(ROBOT, 0.80, 0.95, "left")
    start = j5_position(g, 0.0) - g.d15 * np.array([1.0, 0.0])
    plan = plan_opening(g, start, 0.0, np.pi / 2, "arc")
    align, pull = align_and_pull_trajectories(plan, LIMITS)
    assert plan.n_square == 0
    assert align is not None and np.allclose(align.v, 0.0) and np.allclose(align.x, start[0])
    assert align.yaw[-1] == pytest.approx(plan.base_yaw[0])


def test_tracker_leaves_small_errors_alone_while_the_reference_rests():
    xy = np.column_stack([np.linspace(0, -0.5, 11), np.zeros(11)])
    tr = time_parametrise(xy, np.zeros(11), -np.ones(11), LIMITS)
    end = tr.duration + 1.0
    ctl = TrackingController(tr, LIMITS)
    ctl(np.array([-0.5, 0.0, 0.0]), end - 0.1)
    # Within the rest tolerances: no nudging (the passive J1 would swing about zero velocity).
    assert ctl(np.array([-0.5 + 0.003, 0.0, 0.01]), end) == (0.0, 0.0)
    # Beyond them: corrected.
    v, w = ctl(np.array([-0.5 + 0.003, 0.0, 0.05]), end + 0.5)
    assert w < 0 and v == 0.0
    v, w = ctl(np.array([-0.5 + 0.02, 0.0, 0.0]), end + 1.0)
    assert v < 0


def test_tracker_leaves_small_along_track_errors_alone_in_a_turn_in_place():
    """A turn in place (v_r = 0, w_r != 0) drives no nudges along the heading for errors within the
    tolerance: with J2 and J3 held and J4, J5 sticking, each nudge pushes the arm into the knob."""
    tr = BaseTrajectory(*_turn_part(0.0, 0.0, 0.0, 1.0, LIMITS, 0.01))
    t_mid = 0.5 * tr.duration
    ref, v_r, w_r = tr.sample(t_mid)
    assert v_r == 0.0 and abs(w_r) > 0.1
    ctl = TrackingController(tr, LIMITS)
    ctl(np.array([0.0, 0.0, ref[2]]), t_mid - 0.5)
    ctl(np.array([0.0, 0.0, ref[2]]), t_mid - 0.25)
    v, w = ctl(np.array([-0.003, 0.0, ref[2]]), t_mid)          # 3 mm short along the heading
    assert v == 0.0 and w == pytest.approx(w_r, abs=0.05)
    v, w = ctl(np.array([0.0, 0.0, ref[2] - 0.01]), t_mid + 0.01)  # 10 mrad behind: the heading is corrected
    assert w > w_r
    v, w = ctl(np.array([-0.02, 0.0, ref[2]]), t_mid + 0.02)       # 20 mm short: corrected
    assert v > 0.0


# The ideal plant the tracking tests close the loop on (exact arc integration per step).
def simulate_unicycle(controller: TrackingController, pose0: np.ndarray, duration: float,
                      dt: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed loop on an ideal unicycle (exact arc integration per step).

    Returns t (M,) s, poses (M, 3) and commands (M, 2) (v, w).
    """
    n = int(np.ceil(duration / dt)) + 1
    t = np.arange(n) * dt
    poses = np.empty((n, 3))
    cmds = np.empty((n, 2))
    p = np.asarray(pose0, dtype=float).copy()
    for k in range(n):
        poses[k] = p
        v, w = controller(p, t[k])
        cmds[k] = v, w
        p = _unicycle_step(p, v, w, dt)
    return t, poses, cmds


def _unicycle_step(p: np.ndarray, v: float, w: float, dt: float) -> np.ndarray:
    th = p[2]
    if abs(w) < 1e-9:
        return np.array([p[0] + v * dt * np.cos(th), p[1] + v * dt * np.sin(th), th])
    r = v / w
    th1 = th + w * dt
    return np.array([p[0] + r * (np.sin(th1) - np.sin(th)), p[1] - r * (np.cos(th1) - np.cos(th)), th1])


# --------------------------------------------------------------------------- the heading's spline
@pytest.mark.parametrize("seed", range(6))
def test_monotone_cubic_equals_scipy_pchip(seed):
    """Our PCHIP (no scipy.interpolate import at run time) is scipy's, to rounding: values and both
    derivatives, inside and beyond the nodes, flat stretches and reversals included."""
    from scipy.interpolate import PchipInterpolator
    from mrr_hil.door.monotone_cubic import MonotoneCubic
    rng = np.random.default_rng(seed)
    n = 2 if seed == 0 else int(rng.integers(3, 40))
    x = np.cumsum(rng.uniform(0.001, 0.3, n))
    y = np.cumsum(rng.normal(0.0, 0.2, n))
    if seed % 2:
        y[n // 3: n // 2] = y[n // 3]            # a flat stretch: zero secants
    s = np.linspace(x[0] - 0.1, x[-1] + 0.1, 997)
    ref, ours = PchipInterpolator(x, y), MonotoneCubic(x, y)
    scale = 1.0 + np.max(np.abs(y))
    np.testing.assert_allclose(ours(s), ref(s), rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(ours.derivative(s), ref.derivative()(s), rtol=1e-9, atol=1e-9 * scale)
    np.testing.assert_allclose(ours.second_derivative(s), ref.derivative(2)(s), rtol=1e-8, atol=1e-7 * scale)


def test_monotone_cubic_keeps_monotone_data_monotone_and_refuses_bad_nodes():
    from mrr_hil.door.monotone_cubic import MonotoneCubic
    x = np.array([0.0, 0.1, 0.15, 0.6, 0.61, 1.0])
    y = np.array([0.0, 0.0, 0.5, 0.55, 2.0, 2.0])
    s = np.linspace(0.0, 1.0, 2001)
    assert np.all(np.diff(MonotoneCubic(x, y)(s)) >= -1e-15)      # no overshoot between the nodes
    with pytest.raises(ValueError, match="strictly increasing"):
        MonotoneCubic([0.0, 0.0, 1.0], [0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="same length"):
        MonotoneCubic([0.0, 1.0], [0.0])


def test_a_turn_in_place_eases_its_rate_in_and_out():
    """The rate starts with zero acceleration (a smoothstep, not a linear ramp: the passive joints under
    a grasped knob break away from rest with less), its acceleration within 1.5 / TURN_EASE of the
    limit, and the turn reaches its angle exactly."""
    from mrr_hil.door.base_trajectory import TURN_EASE, _turn_profile
    for dist, w_max in ((1.6, 0.4), (0.05, 0.4)):           # cruising, and too short to cruise
        yaw, w = _turn_profile(0.3, 0.3 + dist, w_max, 1.0, 0.001)
        accel = np.diff(w) / 0.001
        assert yaw[0] == 0.3 and yaw[-1] == pytest.approx(0.3 + dist, abs=1e-12)
        assert np.sum(0.5 * (w[1:] + w[:-1])) * 0.001 == pytest.approx(dist, rel=1e-3)
        assert np.max(np.abs(accel)) <= 1.5 / TURN_EASE * 1.0 + 1e-3
        assert abs(accel[0]) < 0.01 and abs(accel[-1]) < 0.01    # no step in acceleration at either end
        assert np.all(w >= 0.0) and np.max(w) <= w_max + 1e-12
    yaw, w = _turn_profile(1.0, 0.2, 0.4, 1.0, 0.01)
    assert yaw[-1] == pytest.approx(0.2) and np.all(w <= 0.0)
