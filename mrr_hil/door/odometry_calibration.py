"""Calibrating the base's odometry against the knob the latched door holds still.

With the knob grasped and the door still on its latch, the knob is a point fixed in the world.
The arm's encoders then measure the base's own motion: with every joint passive (weightless,
friction compensated) the arm follows wherever the base goes, and the grasp point's position in
the base frame O, from the forward kinematics, moves by the inverse of the base's true motion.
Driving the base a few cm forth and back and turning it a few degrees each way compares that with
what the odometry reported: the factors true / reported of the distance along the heading and of
the yaw, the odometry's scale errors, which nothing else the task does can tell from the door's
radius (docs/planning.md).

The legs go out and back so the arm ends where it started (J2, J3 then take hold there). Each
factor is the slope of the arm's measure against the odometry's over the frames the base sent on
the way, not the ratio of the end points: the odometry's frames carry its pose to 1 mm and 0.1
mrad, 2 % of a 5 cm leg at its ends, while over a leg's ~80 frames that resolution averages out.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from mrr_hil.control.odometry_correction import MAX_FACTOR_ERROR, OdometryFactors
from mrr_hil.door.estimation import correlation_time
from mrr_hil.door.opening_controllers import TimedMove, base_pose
from mrr_hil.door.passive_forecast import HeldGripperForecast
from mrr_hil.robot.angles import wrap_angle
from mrr_hil.robot.kinematics import ArmKinematics
from mrr_hil.robot.robot_description import OdometrySpec

CALIBRATION_DISTANCE = 0.05     # m, each straight leg (toward the door, then back again)
CALIBRATION_SPEED = 0.05        # m/s
CALIBRATION_ACCEL = 0.08        # m/s^2 (the estimation's: gentle on the passive arm)
CALIBRATION_TURN = 0.10         # rad, each turn in place (left, then right again)
CALIBRATION_YAW_RATE = 0.2      # rad/s
CALIBRATION_YAW_ACCEL = 0.5     # rad/s^2
REST_SPEED = 0.01               # rad/s: every joint slower than this ...
REST_CYCLES = 15                # ... for this many cycles, and the base stopped: at rest
AVERAGE_CYCLES = 10             # the rest pose: the gripper's pose in O averaged over this many cycles
#: s: an arm not at rest by then is measured as it is, the rest counted as unsettled (a passive joint
#: whose friction the model over-compensates swings in a small limit cycle under the grasp and never
#: settles; averaged over AVERAGE_CYCLES its swing is a few 0.1 mm, in the fit's scatter and its sigma).
REST_TIMEOUT_S = 1.0
#: The two legs of a pair disagree by more than this (fraction of the leg): the knob moved.
LEG_MISMATCH = 0.03


class OdometryCalibrationError(RuntimeError):
    """The calibration's measurements do not describe a base moving under a knob held still."""


@dataclass
class Rest:
    """The base at rest: the gripper's pose in O (from the encoders) and the odometry's pose."""

    gripper_xy: tuple[float, float]
    gripper_yaw: float
    odometry: tuple[float, float, float]
    time: float
    settled: bool = True


@dataclass
class OdometryCalibrationResult:
    """What the calibration measured: factors true / reported against the odometry as it was."""

    measured: OdometryFactors               # on the odometry as it was corrected before
    factors: OdometryFactors                # in force after: the previous ones composed with `measured`
    speed_std: float                        # 1 sigma of the factors (fraction), from the noise model
    yaw_rate_std: float
    legs: list[dict] = field(default_factory=list)   # per leg: the arm's and the odometry's measure
    duration_s: float = 0.0
    unsettled_rests: int = 0                # rests measured with the arm still moving (REST_TIMEOUT_S)
    forecast: bool = False                  # the legs forecast the sensorless joints' rates (HeldGripperForecast)

    def to_dict(self) -> dict:
        return {"speed_factor": self.factors.speed, "yaw_rate_factor": self.factors.yaw_rate,
                "measured_speed_factor": self.measured.speed, "measured_yaw_rate_factor": self.measured.yaw_rate,
                "speed_factor_std": self.speed_std, "yaw_rate_factor_std": self.yaw_rate_std,
                "duration_s": self.duration_s, "unsettled_rests": self.unsettled_rests,
                "forecast": self.forecast, "legs": [dict(leg) for leg in self.legs]}


def base_motion(a: Rest, b: Rest, kind: str) -> tuple[np.ndarray, float, np.ndarray, float]:
    """From rest a to rest b, in a's base frame: (the arm's translation, its yaw, the odometry's, its yaw).

    Read from the grasp point's position in O alone, not from the gripper's heading: the grasp twists
    a few mrad against the knob as the passive joints' friction turns about (the estimate's own finding,
    docs/planning.md), 0.5 % of a 5 cm drive through the 5 cm the point sits beside J1's plane.  A
    "turn" turns about O, so the point's bearing from O turns by minus the base's yaw; a "drive" barely
    turns the base (its yaw is the odometry's, a few 0.1 mrad), so the point moves by minus the base's
    translation."""
    ca, sa = math.cos(a.odometry[2]), math.sin(a.odometry[2])
    dx, dy = b.odometry[0] - a.odometry[0], b.odometry[1] - a.odometry[1]
    t_odo = np.array([ca * dx + sa * dy, -sa * dx + ca * dy])
    yaw_odo = float(wrap_angle(b.odometry[2] - a.odometry[2]))
    (ax, ay), (bx, by) = a.gripper_xy, b.gripper_xy
    if kind == "turn":
        yaw_arm = float(wrap_angle(math.atan2(ay, ax) - math.atan2(by, bx)))
    elif kind == "drive":
        yaw_arm = yaw_odo
    else:
        raise ValueError(f"kind {kind!r}: 'drive' or 'turn'")
    c, s = math.cos(yaw_arm), math.sin(yaw_arm)
    t_arm = np.array([ax - (c * bx - s * by), ay - (s * bx + c * by)])
    return t_arm, yaw_arm, t_odo, yaw_odo


def _fit(legs: list[list[tuple[float, float]]]) -> tuple[float, float]:
    """The factor true / reported over legs of (the odometry's measure, the arm's): (factor, 1 sigma).

    Least squares of the arm's measure on the odometry's, pooled over the legs, each with an intercept of
    its own: the rest a leg starts from is read by the odometry to its resolution (1 mm and 0.1 mrad in
    the base's frame), an offset the factor then ignores. The sigma counts the residuals' correlation
    along each leg (the passive arm lags the base by its friction, more as the base speeds up and less as
    it slows: runs of one sign that white least squares reads as independent; over 100 doors its
    errors came out 1.2-1.3 sigma without it)."""
    sxy = sxx = 0.0
    n = 0
    for leg in legs:
        xs, ys = zip(*leg)
        mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
        sxy += sum((x - mx) * (y - my) for x, y in leg)
        sxx += sum((x - mx) ** 2 for x in xs)
        n += len(leg)
    if sxx <= 0.0:
        raise OdometryCalibrationError("the calibration's legs did not move the base")
    factor = sxy / sxx
    ss = tau_n = 0.0
    for leg in legs:
        xs, ys = zip(*leg)
        mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
        resid = np.array([y - my - factor * (x - mx) for x, y in leg])
        ss += float(resid @ resid)
        tau_n += correlation_time(resid) * len(leg)
    tau = tau_n / n
    return factor, math.sqrt(ss / max(1, n - len(legs) - 1) * tau / sxx)


def _pair_factor(kind: str, rests: list[Rest], samples: list[list[Rest]], noise_std: float, period: float,
                 moving_s: list[float]) -> tuple[float, float, list[dict]]:
    """One pair of legs (out and back) of one `kind` ("drive" or "turn") from its three rests and the
    samples each leg took on its way: (factor, its 1 sigma, the legs' account).

    Each leg's measures are taken from the rest it started at; the factor is the slope of the arm's
    measure against the odometry's over both legs."""
    legs, fits = [], []
    for k, (a, b) in enumerate(zip(rests, rests[1:])):
        pairs = []
        for s in [a, *samples[k], b]:
            t_arm, yaw_arm, t_odo, yaw_odo = base_motion(a, s, kind)
            pairs.append((t_odo[0], t_arm[0]) if kind == "drive" else (yaw_odo, yaw_arm))
        t_arm, yaw_arm, t_odo, yaw_odo = base_motion(a, b, kind)
        reported, measured = pairs[-1]
        if reported == 0.0 or measured == 0.0:
            raise OdometryCalibrationError(f"a {kind} leg did not move the base (arm {t_arm.tolist()} m, "
                                           f"{yaw_arm:+.4f} rad; odometry {t_odo.tolist()} m, {yaw_odo:+.4f} rad)")
        legs.append({"kind": kind, "arm_m": t_arm.tolist(), "arm_yaw_rad": yaw_arm, "odometry_m": t_odo.tolist(),
                     "odometry_yaw_rad": yaw_odo,
                     "grasp_twist_rad": float(wrap_angle(a.gripper_yaw - b.gripper_yaw)) - yaw_arm,
                     "factor": _fit([pairs])[0], "samples": len(pairs), "moving_s": moving_s[k],
                     "reported": reported})
        fits.append(pairs)
    r = [leg["factor"] for leg in legs]
    if abs(r[0] - r[1]) > LEG_MISMATCH * max(abs(x) for x in r):
        raise OdometryCalibrationError(
            f"the {kind} legs disagree: true / reported {r[0]:.4f} out, {r[1]:.4f} back (more than "
            f"{100 * LEG_MISMATCH:g} % apart): the knob moved (a door off its latch?) or the grasp slipped")
    factor, fit_std = _fit(fits)
    name = "speed" if kind == "drive" else "yaw-rate"
    if abs(factor - 1.0) > MAX_FACTOR_ERROR:
        raise OdometryCalibrationError(
            f"the {name} factor came out {factor:.4f} (true / reported): beyond {100 * MAX_FACTOR_ERROR:g} %, "
            f"not a scale error: the knob moved (a door off its latch?) or the grasp slipped")
    # 1 sigma: the fit's own scatter (the odometry's resolution, the arm's) and, beside it, the odometry's
    # white noise integrated over a leg (held over each control period): a random walk the scatter under-reads.
    walk = math.sqrt(sum(noise_std ** 2 * period * t for t in moving_s) / len(moving_s))
    reach = sum(abs(leg.pop("reported")) for leg in legs) / len(legs)
    return float(factor), math.hypot(fit_std, walk / reach / math.sqrt(len(legs))), legs


def factors_from_legs(rests: list[Rest], samples: list[list[Rest]], spec: OdometrySpec, period: float,
                      moving_s: tuple[float, ...]) -> tuple[OdometryFactors, float, float, list[dict]]:
    """The factors from the rests (before, after the forward leg, after the back leg, and with the
    turns after the left turn, after the right turn) and the samples each leg took on its way (every
    new odometry frame).  Without the turns the yaw rate is left as it was (factor 1) and its sigma is
    the robot description's.  Returns (factors, speed std, yaw-rate std, the legs' account)."""
    if len(rests) not in (3, 5) or len(samples) != len(rests) - 1:
        raise ValueError(f"three or five rests and a leg between each two expected, got {len(rests)} and "
                         f"{len(samples)}")
    speed, speed_std, legs = _pair_factor("drive", rests[:3], samples[:2], spec.speed_noise_std, period,
                                          list(moving_s[:2]))
    yaw, yaw_std = 1.0, spec.yaw_rate_scale_std
    if len(rests) == 5:
        yaw, yaw_std, turns = _pair_factor("turn", rests[2:], samples[2:], spec.yaw_rate_noise_std, period,
                                           list(moving_s[2:]))
        legs += turns
    return OdometryFactors(speed, yaw), speed_std, yaw_std, legs


class OdometryCalibration:
    """A CycleController: the legs and the rests between them, then the correction applied.

    Runs on the loop's thread with every joint already passive and the knob grasped on a latched
    door. Finishes with an OdometryCalibrationResult, the loop's odometry corrected by it."""

    def __init__(self, kin: ArmKinematics, spec: OdometrySpec, max_accel: float, max_yaw_accel: float,
                 turns: bool = True, grasp_torque_z: Callable[[Any], float] | None = None,
                 forecast: HeldGripperForecast | None = None):
        """grasp_torque_z(loop): the grasp's torque about the vertical; with it, every cycle of the straight
        legs and their rests is kept as (the gripper's yaw in the world, that torque, the base's yaw):
        `twist_samples`, for the grasp's stiffness (mrr_hil.door.grasp_twist). forecast: the joints' rates
        each leg's command gives them, for the friction compensation of the joints without a link-side
        torque sensor to anticipate (ControlLoop.expect_passive_rates); none at the rests."""
        self.kin, self.spec = kin, spec
        self.forecast = forecast
        self.grasp_torque_z = grasp_torque_z
        self._twist: list[tuple[float, float, float]] = []
        accel, yaw_accel = min(CALIBRATION_ACCEL, max_accel), min(CALIBRATION_YAW_ACCEL, max_yaw_accel)
        # Toward the door first: the arm folds (backing away first stretches it toward its elbow's
        # singularity, where a passive arm stops following: the opening pose is near full reach).
        self._legs = [TimedMove(CALIBRATION_DISTANCE, speed=CALIBRATION_SPEED, accel=accel),
                      TimedMove(-CALIBRATION_DISTANCE, speed=CALIBRATION_SPEED, accel=accel),
                      TimedMove(angle=CALIBRATION_TURN, speed=CALIBRATION_YAW_RATE, accel=yaw_accel),
                      TimedMove(angle=-CALIBRATION_TURN, speed=CALIBRATION_YAW_RATE, accel=yaw_accel)]
        if not turns:
            del self._legs[2:]
        self.rests: list[Rest] = []
        self._samples: list[list[Rest]] = [[] for _ in self._legs]
        self._seen: object = None
        self._moving_s: list[float] = []
        self._leg_t0 = 0.0
        self._t_start: float | None = None
        self._resting_since: float | None = None
        self._still = 0
        self._avg: list[Rest] = []

    def update(self, loop, t: float):
        if self._t_start is None:
            self._t_start = t
        if self.grasp_torque_z is not None and len(self.rests) < 3:
            self._sample_twist(loop)
        k = len(self.rests)
        if k == len(self._moving_s):            # resting: wait for the arm to come to rest, then measure
            return self._rest(loop, t)
        if loop.base is not self._seen:         # a new odometry frame: the arm's pose at its SYNC beside it
            self._seen = loop.base
            self._samples[k - 1].append(self._measure(loop, t))
        done = self._legs[k - 1].update(loop, t)
        if done is not None:
            self._moving_s.append(t - self._leg_t0)
        if self.forecast is not None:
            if done is not None:
                loop.expect_passive_rates(None)
                self.forecast.restart()
            else:
                cmd = loop.base_cmd
                loop.expect_passive_rates(self.forecast.rates(loop.q, cmd.speed, cmd.yaw_rate), sensorless_only=True)
        return None

    def _sample_twist(self, loop) -> None:
        pose = base_pose(loop)
        if pose is None:
            return
        _, r = self.kin.tcp_pose(loop.q)
        yaw = float(pose[2])
        self._twist.append((math.atan2(r[1, 0], r[0, 0]) + yaw, self.grasp_torque_z(loop), yaw))

    def twist_samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(gripper yaw in the world, the grasp's torque about the vertical, the base's yaw), one per cycle of
        the straight legs and their rests (empty without grasp_torque_z)."""
        a = np.array(self._twist, float).reshape(-1, 3)
        return a[:, 0], a[:, 1], a[:, 2]

    def _measure(self, loop, t: float) -> Rest:
        p, r = self.kin.tcp_pose(loop.q)
        pose = base_pose(loop)
        if pose is None:
            raise OdometryCalibrationError("no base odometry")
        return Rest((float(p[0]), float(p[1])), math.atan2(r[1, 0], r[0, 0]), tuple(pose.tolist()), t)

    def _rest(self, loop, t: float):
        loop.command_base(0.0, 0.0)
        if self._resting_since is None:
            self._resting_since = t
        settled = True
        self._still = self._still + 1 if max(abs(v) for v in loop.qd) < REST_SPEED else 0
        if self._still < REST_CYCLES:
            if t - self._resting_since <= REST_TIMEOUT_S:
                return None
            settled = False
        m = self._measure(loop, t)
        m.settled = settled
        self._avg.append(m)
        if len(self._avg) < AVERAGE_CYCLES:
            return None
        xs, ys = zip(*(m.gripper_xy for m in self._avg))
        ref = self._avg[0].gripper_yaw
        yaw = ref + sum(wrap_angle(m.gripper_yaw - ref) for m in self._avg) / len(self._avg)
        self.rests.append(Rest((sum(xs) / len(xs), sum(ys) / len(ys)), yaw, self._avg[-1].odometry, t,
                               settled and all(m.settled for m in self._avg)))
        self._avg, self._still, self._resting_since = [], 0, None
        self._leg_t0 = t
        if len(self.rests) <= len(self._legs):
            return None
        return self._finish(loop, t)

    def _finish(self, loop, t: float) -> OdometryCalibrationResult:
        measured, speed_std, yaw_std, legs = factors_from_legs(self.rests, self._samples, self.spec, loop.period,
                                                               tuple(self._moving_s))
        factors = loop.odometry_factors.compose(measured)
        loop.correct_odometry(factors)
        return OdometryCalibrationResult(measured, factors, speed_std, yaw_std, legs, t - self._t_start,
                                         sum(not r.settled for r in self.rests), self.forecast is not None)

