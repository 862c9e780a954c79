"""The odometry's calibration against a knob held still, and the correction the loop applies.

The unit tests build what the arm and the odometry would report for a base that truly moves by
known factors of what its odometry says; the opening tests run the default scenario (its odometry
reports 1 % too much distance and 2 % too much yaw) and check the task finds that, and that the
door's radius, which carried the error, comes out right."""
from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_interface.types import BaseCommand, BaseOdometry
from mrr_hil.control.odometry_correction import OdometryCorrection, OdometryFactors
from mrr_hil.door.odometry_calibration import (OdometryCalibrationError, Rest, base_motion, factors_from_legs)
from mrr_hil.door.opening_controllers import TimedMove
from mrr_hil.robot.robot_description import OdometrySpec

KNOB = np.array([0.95, -0.01])          # the gripper's grasp point in the world (the start frame)
GRIPPER_YAW = -0.03


def _rest(x: float, y: float, yaw: float, odo: tuple[float, float, float], t: float = 0.0,
          resolution: tuple[float, float] = (1e-3, 1e-4), knob_dx: float = 0.0) -> Rest:
    """What the arm and the odometry report with the base truly at (x, y, yaw) and the odometry at `odo`
    (to the base frame's resolution), the knob `knob_dx` m from where it was."""
    c, s = math.cos(yaw), math.sin(yaw)
    d = KNOB + (knob_dx, 0.0) - (x, y)
    k = (c * d[0] + s * d[1], -s * d[0] + c * d[1])
    q = [round(v / r) * r for v, r in zip(odo, (resolution[0], resolution[0], resolution[1]))]
    return Rest(k, GRIPPER_YAW - yaw, tuple(q), t)


def _calibration_run(speed_factor: float, yaw_factor: float, resolution=(1e-3, 1e-4), knob_slips: float = 0.0,
                     turns: bool = True):
    """Rests and samples of the forth-and-back drive (5 cm) and the left-and-right turn (0.1 rad):
    the odometry reports the true motion divided by the factors."""
    rests, samples = [], []
    legs = [("drive", 0.05), ("drive", -0.05), ("turn", 0.1), ("turn", -0.1)][:4 if turns else 2]
    x = yaw = knob = t = 0.0
    rests.append(_rest(x, 0.0, yaw, (x / speed_factor, 0.0, yaw / yaw_factor), t, resolution=resolution))
    for k, (kind, amount) in enumerate(legs):
        leg = []
        for u in np.linspace(0.0, 1.0, 60)[1:]:
            t += 0.02
            xs, ys = (x + u * amount, yaw) if kind == "drive" else (x, yaw + u * amount)
            # knob_slips: on the way back the knob goes along with the base by that fraction
            ks = knob + knob_slips * u * amount * (k == 1)
            leg.append(_rest(xs, 0.0, ys, (xs / speed_factor, 0.0, ys / yaw_factor), t, resolution=resolution,
                             knob_dx=ks))
        x, yaw, knob = xs, ys, ks
        rests.append(leg.pop())
        samples.append(leg)
    return rests, samples


def test_base_motion_reads_the_base_from_the_grasp_point():
    a = _rest(0.0, 0.0, 0.0, (0.0, 0.0, 0.0))
    turned = _rest(0.0, 0.0, 0.08, (0.0, 0.0, 0.0))
    t_arm, yaw_arm, _, _ = base_motion(a, turned, "turn")
    assert yaw_arm == pytest.approx(0.08, abs=1e-12) and t_arm == pytest.approx([0.0, 0.0], abs=1e-12)
    driven = _rest(0.03, 0.0, 0.0005, (0.03, 0.0, 0.0005))
    t_arm, yaw_arm, t_odo, yaw_odo = base_motion(a, driven, "drive")
    assert yaw_arm == yaw_odo == pytest.approx(0.0005) and t_arm == pytest.approx([0.03, 0.0], abs=1e-9)
    # a grasp that twists (the gripper's heading turning against the knob) is not read as the base's yaw
    twisted = Rest(driven.gripper_xy, driven.gripper_yaw - 0.004, driven.odometry, 0.0)
    assert base_motion(a, twisted, "drive")[0] == pytest.approx(t_arm, abs=1e-12)
    with pytest.raises(ValueError, match="kind"):
        base_motion(a, driven, "hop")


@pytest.mark.parametrize("speed_factor,yaw_factor", [(1.0, 1.0), (0.99, 0.98), (1.025, 1.04)])
def test_factors_recovered_through_the_odometrys_resolution(speed_factor, yaw_factor):
    rests, samples = _calibration_run(speed_factor, yaw_factor)
    factors, speed_std, yaw_std, legs = factors_from_legs(rests, samples, OdometrySpec(), 0.002, (1.6, 1.6, 0.9, 0.9))
    # the end points alone, read to 1 mm of 5 cm, are up to 2 % off: the slope over the leg's frames is
    # held to a few tenths of a per cent by the same resolution
    assert factors.speed == pytest.approx(speed_factor, abs=3e-3)
    assert factors.yaw_rate == pytest.approx(yaw_factor, abs=1e-3)
    assert 0.0 < speed_std < 0.006 and 0.0 < yaw_std < 0.004
    assert [leg["kind"] for leg in legs] == ["drive", "drive", "turn", "turn"]
    assert all(leg["samples"] == 60 for leg in legs)        # the two rests and the 58 frames between


def test_without_the_turns_the_yaw_is_left_alone_with_the_robots_own_sigma():
    rests, samples = _calibration_run(0.99, 0.98, turns=False)
    factors, _, yaw_std, legs = factors_from_legs(rests, samples, OdometrySpec(), 0.002, (1.6, 1.6))
    assert factors.speed == pytest.approx(0.99, abs=3e-3)
    assert factors.yaw_rate == 1.0 and yaw_std == OdometrySpec().yaw_rate_scale_std
    assert len(legs) == 2


def test_legs_that_disagree_are_refused_as_a_knob_that_moved():
    rests, samples = _calibration_run(1.0, 1.0, knob_slips=0.1)
    with pytest.raises(OdometryCalibrationError, match="the drive legs disagree.*knob moved"):
        factors_from_legs(rests, samples, OdometrySpec(), 0.002, (1.6, 1.6, 0.9, 0.9))


def test_the_factors_sigma_counts_the_arms_correlated_lag():
    """The passive arm lags the base by its friction, more as the base speeds up: runs of one sign along a
    leg. White least squares reads them as independent: on AR(1) residuals (0.9 a frame, 80 frames a leg)
    its sigma covers a third of the errors within 2 sigma; with the residuals' correlation time, 80 %
    (the correlation time of 80 residuals of a fit is itself read short)."""
    from mrr_hil.door.odometry_calibration import _fit
    rng = np.random.default_rng(7)
    x = np.linspace(0.0, 0.05, 80)
    covered, white_covered, ratios = 0, 0, []
    for _ in range(300):
        legs = []
        for sign in (1.0, -1.0):
            e = np.zeros(x.size)
            for i in range(1, x.size):               # AR(1), correlation 0.9 a frame: the arm's lag
                e[i] = 0.9 * e[i - 1] + rng.normal(0.0, 4e-5)
            legs.append(list(zip(sign * x, 0.99 * sign * x + e)))
        factor, std = _fit(legs)
        # the same residuals read as white: the sigma without the correlation time
        resid = np.concatenate([np.array(ys) - np.mean(ys) - factor * (np.array(xs) - np.mean(xs))
                                for xs, ys in (zip(*leg) for leg in legs)])
        white = math.sqrt(float(resid @ resid) / (resid.size - 3) / (2 * float(((x - x.mean()) ** 2).sum())))
        covered += abs(factor - 0.99) <= 2 * std
        white_covered += abs(factor - 0.99) <= 2 * white
        ratios.append(std / white)
    assert covered / 300 > 0.75 and white_covered / 300 < 0.45, (covered, white_covered)
    assert np.median(ratios) > 2.0


def test_a_factor_beyond_a_scale_error_is_refused():
    rests, samples = _calibration_run(1.3, 1.0)
    with pytest.raises(OdometryCalibrationError, match="speed factor came out 1.29"):
        factors_from_legs(rests, samples, OdometrySpec(), 0.002, (1.6, 1.6, 0.9, 0.9))


def test_timed_move_covers_its_travel_without_reversing():
    class Loop:
        period = 0.002
        cmd = (0.0, 0.0)

        def command_base(self, v, w):
            self.cmd = (v, w)

    for kwargs, i in (({"distance": -0.05, "speed": 0.05, "accel": 0.08}, 0),
                      ({"angle": 0.1, "speed": 0.2, "accel": 0.5}, 1),
                      ({"distance": 0.004, "speed": 0.05, "accel": 0.08}, 0)):     # too short to cruise
        move, loop, travelled, t, rates = TimedMove(**kwargs), Loop(), 0.0, 0.0, []
        while (done := move.update(loop, t)) is None:
            rates.append(loop.cmd[i])
            travelled += loop.cmd[i] * loop.period
            t += loop.period
        assert done == move.travel
        assert travelled == pytest.approx(move.travel, rel=0.01)
        assert all(r * move.travel >= 0.0 for r in rates)           # one direction throughout
        assert max(abs(r) for r in rates) <= kwargs["speed"] + 1e-12
    with pytest.raises(ValueError, match="a distance or an angle"):
        TimedMove(0.1, 0.1, speed=1.0, accel=1.0)


def test_correction_scales_the_increments_and_never_jumps():
    corr = OdometryCorrection()
    first = corr(BaseOdometry(0.2, 0.1, 0.3, seq=1))
    assert (first.x, first.y, first.yaw) == (0.2, 0.1, 0.3)     # anchored where the base said it was
    corr.set_factors(OdometryFactors(0.98, 1.02))
    # a reported drive of 0.1 m along the heading 0.3 rad, then a reported turn of 0.5 rad
    for k in range(1, 11):
        out = corr(BaseOdometry(0.2 + 0.01 * k * math.cos(0.3), 0.1 + 0.01 * k * math.sin(0.3), 0.3, seq=1 + k))
    assert math.hypot(out.x - 0.2, out.y - 0.1) == pytest.approx(0.098, abs=1e-12)
    assert math.atan2(out.y - 0.1, out.x - 0.2) == pytest.approx(0.3, abs=1e-12)
    x, y = out.x, out.y
    for k in range(1, 11):
        out = corr(BaseOdometry(0.2 + 0.1 * math.cos(0.3), 0.1 + 0.1 * math.sin(0.3), 0.3 + 0.05 * k, seq=20 + k))
    assert out.yaw == pytest.approx(0.3 + 0.5 * 1.02, abs=1e-12)
    assert (out.x, out.y) == pytest.approx((x, y), abs=1e-12)       # a turn in place does not move O
    assert out.seq == 30


def test_factors_refused_beyond_a_scale_error():
    with pytest.raises(ValueError, match="speed factor"):
        OdometryFactors(1.5, 1.0)
    with pytest.raises(ValueError, match="yaw_rate factor"):
        OdometryFactors(1.0, float("nan"))
    both = OdometryFactors(0.99, 1.0).compose(OdometryFactors(1.01, 0.98))
    assert (both.speed, both.yaw_rate) == pytest.approx((0.9999, 0.98))


# -- the opening ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def openings():
    """The default scenario to 20 deg, calibrated and not (lockstep, through the bus); "untwisted": calibrated,
    the grasp's twist measured but not taken out of the estimate."""
    from mrr_hil.door.sequence import OpenDoorRequest
    from mrr_hil.service.open_door_command import run_once
    from sim.scenario import load_scenario
    runs = {}
    for key, kw in ((True, {}), (False, {"calibrate_odometry": False}), ("untwisted", {"correct_grasp_twist": False})):
        out = run_once(load_scenario(), OpenDoorRequest(target_angle_deg=20.0, **kw))
        out.pop("_recording", None)
        runs[key] = out
    return runs


def test_the_task_finds_the_scenarios_scale_errors(openings):
    out = openings[True]
    assert out["success"], out["message"]
    cal, truth = out["odometry"], out["odometry_truth"]
    # the default scenario: reported distance 1.01 x, yaw 1.02 x the true
    assert truth["speed_factor"] == pytest.approx(1 / 1.01) and truth["yaw_rate_factor"] == pytest.approx(1 / 1.02)
    for key in ("speed", "yaw_rate"):
        err = cal[f"{key}_factor"] - truth[f"{key}_factor"]
        assert abs(err) < 0.004, (key, cal[f"{key}_factor"], truth[f"{key}_factor"])
        assert abs(err) <= 3 * cal[f"{key}_factor_std"], (key, err, cal[f"{key}_factor_std"])
    assert [leg["kind"] for leg in cal["legs"]] == ["drive", "drive", "turn", "turn"]
    assert out["odometry_in_force"]["speed_factor"] == cal["speed_factor"]
    grasp = next(p for p in out["phases"] if p["name"] == "grasp")
    assert grasp["end_s"] - grasp["start_s"] < 10.0     # closing (a few mm at 2.5 mm/s), the calibration, the knob


def test_the_radius_comes_out_right_once_the_odometry_is_calibrated(openings):
    """The default scenario's 13 mm radius error was the odometry's 1 % distance scale (docs/planning.md)."""
    errors = {}
    for calibrate, out in ((k, openings[k]) for k in (True, False)):
        e, t = out["estimate"], out["truth"]
        errors[calibrate] = (e["radius_m"] - t["radius_m"], e["radius_std_m"])
    err, std = errors[True]
    assert abs(err) < 0.006, errors
    assert abs(err) <= 2 * std and std < 0.004, errors      # and the estimate knows its error
    assert abs(errors[False][0]) > 0.008, errors            # without: the scale's error
    assert "odometry" not in openings[False]


def test_the_grasps_twist_taken_out_of_the_estimate(openings):
    """The radius came out millimetres long on the default door: the grasp's torque about the vertical grows over
    the backing and twists the gripper against the knob (docs/planning.md). Its stiffness is measured in
    the calibration, its torque observed from the joints' sensors; the same run without the correction
    keeps the bias. Both runs are the same to the fit (the tare and the measurement are made either way)."""
    on, off = openings[True], openings["untwisted"]
    tw = on["grasp_twist"]
    assert tw["applied"] and off["grasp_twist"]["applied"] is False
    assert 60.0 < tw["stiffness_nm_per_rad"] < 160.0 and tw["stiffness_std_nm_per_rad"] < 0.15 * tw["stiffness_nm_per_rad"]
    assert tw["n_samples"] > 500
    assert on["odometry"] == off["odometry"]                       # the same run up to the fit
    err_on = on["estimate"]["radius_m"] - on["truth"]["radius_m"]
    err_off = off["estimate"]["radius_m"] - off["truth"]["radius_m"]
    assert err_off > 0.0025 and err_on < err_off - 0.001, (err_on, err_off)
    # the correction is the twist's trend over the tool's rotation, of the radius
    trend = tw["estimation"]["twist_per_tool_yaw"]
    assert trend < 0 and (err_on - err_off) == pytest.approx(trend * on["truth"]["radius_m"], rel=0.3)
    assert abs(err_on) <= 2 * on["estimate"]["radius_std_m"]


class _HeldArmLoop:
    """What OdometryCalibration reads of the loop and sends it, for an arm standing still on the knob: the
    base's odometry integrates its command, each cycle a new frame; the forecasts it is given are kept."""

    period = 0.002

    def __init__(self, q):
        self.q, self.qd = np.asarray(q, float), np.zeros(5)
        self.base_cmd = BaseCommand(0.0, 0.0, True)
        self.base = BaseOdometry(0.0, 0.0, 0.0)
        self.odometry_factors = OdometryFactors(1.0, 1.0)
        self.forecasts: list = []

    def command_base(self, speed: float, yaw_rate: float) -> None:
        self.base_cmd = BaseCommand(speed, yaw_rate, True)

    def expect_passive_rates(self, rates, sensorless_only: bool = False) -> None:
        self.forecasts.append((self.base_cmd.speed, self.base_cmd.yaw_rate, rates, sensorless_only))

    def step(self) -> None:
        b, c = self.base, self.base_cmd
        yaw = b.yaw + c.yaw_rate * self.period
        self.base = BaseOdometry(b.x + c.speed * self.period * math.cos(yaw), b.y + c.speed * self.period * math.sin(yaw), yaw)


def test_the_legs_forecast_the_arms_motion_for_the_joints_without_a_torque_sensor():
    """With a forecast (an arm with a current-only module), every cycle of a leg tells the loop the rates its
    command gives the held arm, for the sensorless joints only; the leg's end and the rests tell it none.
    J2 and J3 fold toward the door and stretch back: the reverse leg's rates are the first one's, reversed."""
    from mrr_hil.door.odometry_calibration import OdometryCalibration
    from mrr_hil.door.passive_forecast import HeldGripperForecast
    from mrr_hil.robot.dynamics import ArmDynamics
    from mrr_hil.robot.kinematics import ArmKinematics
    from mrr_hil.robot.robot_description import load_robot
    robot = load_robot()
    kin = ArmKinematics(robot)
    q = np.array([0.1, 0.55, -0.95, 0.4, -0.1])
    cal = OdometryCalibration(kin, robot.base.odometry, robot.base.max_accel, robot.base.max_yaw_accel,
                              forecast=HeldGripperForecast(ArmDynamics(robot)))
    loop = _HeldArmLoop(q)
    t = 0.0
    while len(cal.rests) < 3:           # the first rest, the leg toward the door, its rest, the leg back
        assert cal.update(loop, t) is None
        loop.step()
        t += loop.period
        assert t < 10.0
    moving = [(v, rates) for v, w, rates, sensorless in loop.forecasts if rates is not None]
    assert all(sensorless for _, _, rates, sensorless in loop.forecasts if rates is not None)
    assert sum(v != 0.0 for v, _ in moving) > 500         # ~1 s a leg at 500 Hz
    want = HeldGripperForecast(ArmDynamics(robot))
    for v, rates in moving:
        assert rates == pytest.approx(want.rates(q, v, 0.0))
        assert (rates[1] != 0.0 and rates[2] != 0.0) if v else rates == [0.0] * 5
    moving = [(v, rates) for v, rates in moving if v]
    assert {math.copysign(1.0, rates[1]) for v, rates in moving if v > 0} == {math.copysign(1.0, moving[0][1][1])}
    assert {math.copysign(1.0, rates[1]) for v, rates in moving if v < 0} == {-math.copysign(1.0, moving[0][1][1])}
    # Each leg's end clears it (the rests send nothing more).
    ends = [k for k, (_, _, rates, _) in enumerate(loop.forecasts) if rates is None]
    assert len(ends) == 2 and loop.forecasts[-1][2] is None


def test_without_a_forecast_the_calibration_leaves_the_passive_law_alone():
    from mrr_hil.door.odometry_calibration import OdometryCalibration
    from mrr_hil.robot.kinematics import ArmKinematics
    from mrr_hil.robot.robot_description import load_robot
    robot = load_robot()
    cal = OdometryCalibration(ArmKinematics(robot), robot.base.odometry, robot.base.max_accel, robot.base.max_yaw_accel)
    loop = _HeldArmLoop([0.1, 0.55, -0.95, 0.4, -0.1])
    t = 0.0
    while len(cal.rests) < 2:
        cal.update(loop, t)
        loop.step()
        t += loop.period
    assert loop.forecasts == []
