"""Opening geometry, base paths and the pre-motion checks (mrr_hil.door.planning)."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mrr_hil.door.planning import (
    ARC_ROD_DRIFT, OpeningGeometry, PlanError, check_plan, check_workable_area, door_directions,
                              ellipse_constraint_violation, j5_position, knob_position,
                              paper_ellipse, path_constraint_errors, plan_opening, transmission)
from mrr_hil.robot.angles import wrap_angle
from mrr_hil.robot.robot_description import load_robot

ROBOT = load_robot()


def geometry(side: str = "left", r: float = 0.80, h: float = 0.95) -> OpeningGeometry:
    return OpeningGeometry.from_robot(ROBOT, r, h, side)


def start_for(g: OpeningGeometry, alpha: float = 0.0) -> np.ndarray:
    """A start base position on the reach circle, rod at alpha (rad) from G's x axis."""
    return j5_position(g, 0.0) - g.d15 * np.array([np.cos(alpha), g.sign * np.sin(alpha)])


@pytest.fixture(scope="module")
def plans():
    g = geometry()
    start = start_for(g)
    return {p: plan_opening(g, start, 0.0, np.pi / 2, p) for p in ("ellipse", "shortest", "arc")}


def test_opening_configuration_numbers():
    g = geometry(h=0.95)
    assert g.q2d == pytest.approx(np.arcsin(0.25 / 0.50))
    assert g.d15 == pytest.approx(0.5 * np.cos(g.q2d) + 0.4)
    assert g.dw == pytest.approx(np.hypot(0.80, 0.12))


def test_a_held_arm_sets_the_reach_and_the_planned_joints():
    """J2, J3 kept where the grasp put them: the rod is as long as they make it, and the plan holds them."""
    g = geometry()
    q2, q3 = g.q2d + 0.01, -g.q2d - 0.025
    held = OpeningGeometry.from_robot(ROBOT, 0.80, 0.95, "left", held_arm=(q2, q3))
    assert g.arm == pytest.approx((g.q2d, -g.q2d))
    assert held.d15 == pytest.approx(g.upper_arm * np.cos(q2) + g.forearm * np.cos(q2 + q3))
    assert abs(held.d15 - g.d15) > 1e-3
    plan = plan_opening(held, start_for(held), 0.0, np.radians(60.0), planner="arc")
    assert np.allclose(plan.q[:, 1], q2) and np.allclose(plan.q[:, 2], q3)
    assert np.allclose(plan.q[:, 1] + plan.q[:, 2] + plan.q[:, 3], 0.0)     # the gripper stays level
    check_plan(plan, ROBOT)


def test_knob_and_j5_follow_the_convention():
    g = geometry()
    assert np.allclose(knob_position(g, 0.0), [0.0, -0.8])
    assert np.allclose(j5_position(g, 0.0), [-0.12, -0.8])
    assert np.allclose(j5_position(g, np.pi / 2), [-0.8, 0.12])
    phi = np.linspace(0, np.pi / 2, 50)
    assert np.allclose(np.linalg.norm(j5_position(g, phi), axis=1), g.dw)
    assert np.allclose(j5_position(geometry("right"), phi), j5_position(g, phi) * [1, -1])


def test_knob_out_of_reach_is_refused():
    with pytest.raises(PlanError, match="out of reach"):
        geometry(h=1.25)
    with pytest.raises(ValueError, match="side"):
        geometry(side="up")


@pytest.mark.parametrize("planner", ["ellipse", "shortest"])
def test_path_keeps_the_rod_length_and_starts_at_the_start(plans, planner):
    p = plans[planner]
    g = p.geometry
    assert np.allclose(np.linalg.norm(p.base_xy - p.j5_xy, axis=1), g.d15, atol=1e-9, rtol=0)
    assert np.allclose(np.linalg.norm(p.j5_xy, axis=1), g.dw, atol=1e-12)
    assert np.allclose(p.j5_xy, j5_position(g, p.phi))
    assert np.allclose(p.base_xy[0], start_for(g), atol=1e-12)
    assert p.phi[0] == 0 and p.phi[-1] == pytest.approx(np.pi / 2)
    assert p.start_offset < 1e-12
    errors = path_constraint_errors(g, p.phi, p.base_xy, start_for(g))
    assert max(errors.values()) < 1e-9, errors
    # q2, q3 held, q4 = 0; q1, q5 reproduce the gripper heading -n(phi).
    assert np.allclose(p.q[:, 1], g.q2d) and np.allclose(p.q[:, 2], -g.q2d)
    assert np.allclose(p.q[:, 3], 0.0)
    grip = p.base_yaw + p.q[:, 0] + p.q[:, 4]
    expected = np.arctan2(-np.sin(p.phi), np.cos(p.phi))      # -n(phi) for a left door
    assert np.allclose(np.angle(np.exp(1j * (grip - expected))), 0.0, atol=1e-9)


def test_heading_is_tangent_to_the_path(plans):
    p = plans["shortest"]
    d = np.diff(p.base_xy, axis=0)
    moving = np.linalg.norm(d, axis=1) > 1e-6
    heading = np.column_stack([np.cos(p.base_yaw[:-1]), np.sin(p.base_yaw[:-1])])
    cross = heading[:, 0] * d[:, 1] - heading[:, 1] * d[:, 0]
    assert np.allclose(cross[moving] / np.linalg.norm(d[moving], axis=1), 0.0, atol=1e-6)
    dots = np.sum(heading * d, axis=1)
    assert np.all(np.sign(dots[moving]) == p.direction[:-1][moving])
    assert np.any(p.direction < 0)                 # it backs away from the door


def test_shortest_is_shorter_than_ellipse_but_meets_a_toggle(plans):
    e, s = plans["ellipse"], plans["shortest"]
    assert s.path_length < e.path_length
    assert s.total_turning < e.total_turning
    assert np.all(s.clearance >= 0)
    # Its straight reverse line brings the rod across J5's motion near the end: a toggle
    # position where the door stops following the base (seen in simulation: it swings back).
    tr = transmission(s.geometry, s.phi, s.base_xy)
    assert tr.min() < 0 < tr.max()
    with pytest.raises(PlanError) as info:
        check_plan(s, ROBOT)
    assert info.value.what == "transmission" and "toggle" in str(info.value)


def test_arc_keeps_the_arm_nearly_square_to_the_leaf_turning_it_steadily_and_passes_every_check(plans):
    a = plans["arc"]
    check_plan(a, ROBOT)
    g = a.geometry
    assert transmission(g, a.phi, a.base_xy).min() > 0.95
    # Rod length held (eq. 28), J5 on its circle (eq. 27), start where the base is.
    err = path_constraint_errors(g, a.phi, a.base_xy, start_for(g))
    assert err["rod_length"] < 1e-9 and err["j5_circle"] < 1e-9 and err["start"] < 1e-9
    # The rod off the leaf's normal: 0 at the start, then turning one way in proportion to the
    # opening, ARC_ROD_DRIFT at the end, away from the hinge (J1 further from it than square).
    _, n = door_directions(g, a.phi)
    off = wrap_angle(np.arctan2(*(a.base_xy - j5_position(g, a.phi)).T[::-1]) - np.arctan2(n[:, 1], n[:, 0]))
    opened = (a.phi - a.phi[0]) / (a.phi[-1] - a.phi[0])
    assert np.allclose(off, g.sign * ARC_ROD_DRIFT * opened, atol=1e-9)
    assert np.all(np.diff(a.q[:, 4]) * np.sign(a.q[-1, 4] - a.q[0, 4]) >= -1e-9)   # q5 turns one way
    assert abs(a.q[-1, 4] - a.q[0, 4]) > 0.5 * ARC_ROD_DRIFT
    assert np.all(np.abs(a.q[:, 4]) < 0.1 + ARC_ROD_DRIFT)
    radius = np.linalg.norm(a.base_xy, axis=1)
    assert radius[-1] > radius[0] + 0.01              # away from the hinge


def test_paper_ellipse_plan_is_refused_naming_the_joint(plans):
    with pytest.raises(PlanError) as info:
        check_plan(plans["ellipse"], ROBOT)
    assert info.value.what in ("J1", "J5", "leaf", "transmission")
    assert info.value.what in str(info.value)
    assert "deg" in str(info.value) and info.value.excess > 0


def test_right_door_mirrors_the_left():
    left = plan_opening(geometry("left"), start_for(geometry("left"), 0.1), 0.0, np.pi / 2, "shortest")
    right = plan_opening(geometry("right"), start_for(geometry("right"), 0.1), 0.0, np.pi / 2, "shortest")
    assert np.allclose(right.base_xy, left.base_xy * [1, -1], atol=1e-9)
    assert np.allclose(right.base_yaw, -left.base_yaw, atol=1e-9)
    assert np.allclose(right.q[:, [0, 4]], -left.q[:, [0, 4]], atol=1e-9)
    assert right.path_length == pytest.approx(left.path_length)


def test_joint_limit_violation_names_the_joint_and_angle():
    g = geometry()
    plan = plan_opening(g, start_for(g), 0.0, np.pi / 2, "shortest")
    tight = ROBOT.model_copy(update={"joints": (ROBOT.joints[0],) + ROBOT.joints[1:4] + (
        ROBOT.joints[4].model_copy(update={"lower": -1.0, "upper": 1.0}),)})
    with pytest.raises(PlanError, match="J5") as info:
        check_plan(plan, tight)
    assert info.value.what == "J5"
    k = int(np.argmax(np.abs(plan.q[:, 4]) > 1.0 - 0.05))
    assert info.value.phi == pytest.approx(plan.phi[k])
    assert f"{np.degrees(plan.phi[k]):.1f} deg" in str(info.value)


def test_start_off_the_reach_circle_is_refused():
    g = geometry()
    far = start_for(g) - [0.10, 0.0]
    with pytest.raises(PlanError, match="workable area"):
        check_workable_area(g, far, ROBOT)
    plan = plan_opening(g, far, 0.0, np.pi / 2, "shortest")
    assert plan.start_offset == pytest.approx(0.10, abs=1e-9)
    with pytest.raises(PlanError, match="workable area"):
        check_plan(plan, ROBOT)
    check_workable_area(g, start_for(g) - [0.01, 0.0], ROBOT)    # within tolerance


def test_knob_too_low_for_the_shoulder_limit_is_refused():
    g = geometry(h=0.40)      # q2 = asin(-0.6) = -0.64 rad, J2 stops at -0.5
    with pytest.raises(PlanError, match="J2"):
        check_workable_area(g, start_for(g), ROBOT)


def test_bad_inputs_are_refused():
    g = geometry()
    with pytest.raises(ValueError, match="start_base_xy"):
        plan_opening(g, [np.nan, 0.0], 0.0)
    with pytest.raises(ValueError, match="target_angle"):
        plan_opening(g, start_for(g), 0.0, 0.0)
    with pytest.raises(ValueError, match="planner"):
        plan_opening(g, start_for(g), 0.0, np.pi / 2, "teleport")


def test_paper_closed_form_ellipse_misses_the_start():
    g = geometry()
    start = start_for(g)
    literal = paper_ellipse(g, start, closed_form=True)
    assert abs(literal.start_residual) > 0.5                 # eq. 31 does not solve eq. 26
    solved = paper_ellipse(g, start)
    assert abs(solved.start_residual) < 1e-9
    assert solved.a == pytest.approx(g.dw + solved.h_e) and solved.b == pytest.approx(g.dw - solved.h_e)
    phi = np.linspace(0, np.pi / 2, 46)
    assert ellipse_constraint_violation(g, literal, phi).max() > 0.5


def test_plan_from_a_partly_open_door():
    g = geometry()
    phi0 = np.radians(10)
    start = j5_position(g, phi0) - g.d15 * np.array([1.0, 0.0])
    plan = plan_opening(g, start, 0.0, np.pi / 2, "arc", start_angle=phi0)
    assert plan.phi[0] == pytest.approx(phi0)
    assert np.allclose(plan.base_xy[0], start)
    check_plan(plan, ROBOT)


def test_sweep_clearance_is_stricter_than_the_instant_one(plans):
    p = plans["shortest"]
    assert np.all(p.sweep_clearance <= p.clearance + 1e-12)
    assert p.sweep_clearance[-1] == pytest.approx(p.clearance[-1])
    # The nominal start lies where the leaf will pass (see docs/planning.md).
    assert p.sweep_clearance[0] < 0 < p.clearance[0]


def test_from_estimate_to_a_checked_plan():
    from mrr_hil.door.estimation import fit_door

    # Knob 0.953 m straight ahead of J1, hinge 0.80 m to its left; door opened 25 deg.
    g_true = geometry()
    start_true = start_for(g_true)
    phi = np.linspace(0.0, np.radians(25.0), 60)
    rng = np.random.default_rng(2)
    knob_G = knob_position(g_true, phi) + rng.normal(0, 1e-3, (60, 2))
    points = np.column_stack([knob_G - start_true, np.full(60, 0.95)])   # G is parallel to O
    yaw = -phi                                                             # a left door turns clockwise
    est = fit_door(points, yaw)
    g = OpeningGeometry.from_estimate(ROBOT, est)
    assert g.side == "left"
    assert abs(g.door_yaw) < 0.01
    assert g.radius == pytest.approx(0.80, abs=5e-3)
    assert np.allclose(est.base_xy, start_true, atol=5e-3)
    # The base has not moved but the door has: the arm is no longer at d15 from
    # J5, and the workable-area check says so before anything moves.
    phi_now = abs(est.door_angle)
    with pytest.raises(PlanError, match="workable area"):
        check_workable_area(g, np.array(est.base_xy), ROBOT, phi_now)
    j5 = j5_position(g, phi_now)
    start = j5 + g.d15 * (np.array(est.base_xy) - j5) / np.linalg.norm(np.array(est.base_xy) - j5)
    plan = plan_opening(g, start, 0.0, np.pi / 2, "arc", start_angle=phi_now)
    check_plan(plan, ROBOT)


@settings(max_examples=8, deadline=None, database=None)
@given(r=st.floats(0.70, 0.95), h=st.floats(0.85, 1.10), side=st.sampled_from(["left", "right"]),
       alpha=st.floats(-0.2, 0.3), yaw0=st.floats(-0.3, 0.3))
def test_arc_plans_hold_the_constraint_and_pass_the_checks(r, h, side, alpha, yaw0):
    g = geometry(side, r, h)
    plan = plan_opening(g, start_for(g, alpha), yaw0, np.pi / 2, "arc")
    assert np.allclose(np.linalg.norm(plan.base_xy - plan.j5_xy, axis=1), g.d15, atol=1e-9, rtol=0)
    assert np.allclose(plan.base_xy[0], start_for(g, alpha), atol=1e-12)
    check_plan(plan, ROBOT)


def test_path_check_detects_a_base_on_the_paper_ellipse():
    g = geometry()
    start = start_for(g)
    e = paper_ellipse(g, start)
    phi = np.linspace(0, np.pi / 2, 91)
    # Put the base on the ellipse, moving along it as the door opens.
    t0 = np.arctan2((0.8 - e.h_e) / e.b, (0.953 - e.h_e) / e.a)
    t = t0 - np.linspace(0, 1.0, phi.size)
    XY = np.column_stack([e.h_e + e.a * np.cos(t), e.h_e + e.b * np.sin(t)])
    xy = np.column_stack([-XY[:, 0], -XY[:, 1]])       # paper frame back to G (left door)
    errors = path_constraint_errors(g, phi, xy, start)
    assert errors["j5_circle"] < 1e-12
    assert errors["start"] < 1e-3
    assert errors["rod_length"] > 0.05


@pytest.mark.parametrize("side", ["left", "right"])
def test_arc_squares_the_arm_about_j5_before_the_door_moves(side):
    g = geometry(side)
    phi0 = np.radians(15)
    # As after the estimation: the base backed straight, the rod along its heading, not the normal.
    start = j5_position(g, phi0) - g.d15 * np.array([1.0, 0.0])
    plan = plan_opening(g, start, 0.0, np.pi / 2, "arc", start_angle=phi0)
    check_plan(plan, ROBOT)
    n = plan.n_square
    assert n > 0 and abs(np.degrees(plan.square_up)) > 10.0
    assert np.all(plan.phi[:n + 1] == phi0)                      # the door stays where it is
    assert np.allclose(plan.base_xy[0], start)
    assert np.allclose(np.linalg.norm(plan.base_xy[:n + 1] - plan.j5_xy[0], axis=1), g.d15)
    # Square after the swing: the rod along the leaf's normal, so J5 and the gripper in line; then
    # the rod turns off it steadily over the pull (ARC_ROD_DRIFT), J5 with it.
    opened = (plan.phi[n:] - phi0) / (np.pi / 2 - phi0)
    assert abs(plan.q[n, 4]) < 0.01
    assert np.allclose(plan.q[n:, 4], -g.sign * ARC_ROD_DRIFT * opened, atol=0.05)
    # J5 moves atan(l_g / r) off n, and the rod turns ARC_ROD_DRIFT further from it by the end
    floor = np.cos(np.arctan2(g.gripper_length, g.radius) + ARC_ROD_DRIFT)
    assert transmission(g, plan.phi[n:], plan.base_xy[n:]).min() > floor - 1e-3
    # The turn from the swing's heading to the pull's goes the way the pull then steers, so
    # the passive J1 keeps turning one way from the turn into the pull.
    turn = plan.base_yaw[n] - plan.base_yaw[n - 1]
    steer = plan.base_yaw[n + 5] - plan.base_yaw[n]
    assert np.sign(turn) == np.sign(steer) and abs(turn) > 0.1


def test_arc_from_a_square_start_has_no_swing(plans):
    a = plans["arc"]
    assert a.n_square == 0 and a.square_up == 0.0
