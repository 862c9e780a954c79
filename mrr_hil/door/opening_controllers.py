"""Per-cycle controllers of the opening sequence (they run on the control loop's thread).

Every pose here is in the task frame T: the odometry frame, i.e. the robot
base frame O at the task's start. The door frame G is T translated to the
(estimated) hinge, as in the paper (G parallel to O).
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from mrr_hil.door.base_trajectory import BaseTrajectory, TrackingController
from mrr_hil.robot.kinematics import ArmKinematics
from mrr_hil.door.planning import OpeningGeometry
from mrr_hil.door.hinge_refit import HingeRefit
from mrr_hil.door.passive_forecast import BelievedArm, JointRateForecast
from mrr_hil.robot.angles import wrap_angle



def base_pose(loop) -> np.ndarray | None:
    b = loop.base
    return None if b is None else np.array([b.x, b.y, b.yaw])


def tool_pose(kin: ArmKinematics, q: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, float]:
    """The grasp point (TCP) in T and the gripper's heading about z in T, from the encoders and odometry."""
    p_o, r_o = kin.tcp_pose(q)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    p = np.array([pose[0] + c * p_o[0] - s * p_o[1], pose[1] + s * p_o[0] + c * p_o[1], p_o[2]])
    yaw = pose[2] + math.atan2(r_o[1, 0], r_o[0, 0])
    return p, yaw


_NO_POSE = np.full(3, np.nan)


@dataclass
class Samples:
    """Tool samples collected on the loop thread, read by the sequence (thread-safe)."""

    points: list = field(default_factory=list)
    yaws: list = field(default_factory=list)
    times: list = field(default_factory=list)
    steady: list = field(default_factory=list)     # taken while the base moved at a constant command
    poses: list = field(default_factory=list)      # the odometry pose each was put on (NaNs: not given)
    torques_z: list = field(default_factory=list)  # the grasp's observed torque about the vertical (N m; NaN: none)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, p: np.ndarray, yaw: float, t: float, steady: bool = True, pose: np.ndarray | None = None,
            torque_z: float = math.nan) -> None:
        with self.lock:
            self.points.append(p)
            self.yaws.append(yaw)
            self.times.append(t)
            self.steady.append(steady)
            self.poses.append(_NO_POSE if pose is None else pose)
            self.torques_z.append(torque_z)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        with self.lock:
            return np.array(self.points), np.unwrap(np.array(self.yaws))

    def steady_mask(self) -> np.ndarray:
        with self.lock:
            return np.array(self.steady, bool)

    def odometry(self) -> tuple[np.ndarray, np.ndarray]:
        """(poses (N, 3), times (N,)) of the samples."""
        with self.lock:
            return np.array(self.poses, float).reshape(-1, 3), np.array(self.times, float)

    def grasp_torques_z(self) -> np.ndarray:
        """The grasp's torque about the vertical at each sample (N m; NaN where none was observed)."""
        with self.lock:
            return np.array(self.torques_z, float)

    def __len__(self) -> int:
        return len(self.points)


def _trapezoid(remaining: float, current: float, cruise: float, accel: float, period: float) -> float:
    """The next command of a trapezoid toward the goal: sqrt(2 a d) near it, capped at the cruise
    rate, changed by at most accel * period a cycle."""
    goal = math.copysign(min(cruise, math.sqrt(2 * accel * abs(remaining))), remaining)
    step = accel * period
    return min(max(goal, current - step), current + step)


class DriveStraight:
    """Drive the base `distance` m along its heading (negative: backward), then stop.

    With `samples`, record the tool pose meanwhile (the estimation phase: the
    passive arm lets the door follow the base) on each cycle that brought a new
    odometry frame, each marked steady while the base's command is at the
    cruise speed.  Only then: the base reports every few SYNCs (the robot's
    base divider), and the encoders of a cycle in between paired with the
    last odometry put the knob up to a few mm behind the base's travel, a
    sawtooth the circle fit reads as curvature (at 250 Hz the radius came out
    116 mm long).
    """

    def __init__(self, distance: float, speed: float, accel: float, kin: ArmKinematics | None = None,
                 samples: Samples | None = None, tolerance: float = 0.002, timeout_s: float = 30.0,
                 forecast: JointRateForecast | None = None, hinge: np.ndarray | None = None,
                 grasp_torque_z: Callable[[Any], float] | None = None):
        """forecast, hinge: the passive joints' rates for each command, on a door hinged at `hinge` (in T),
        for the joints without a torque sensor (see Pull). grasp_torque_z(loop): the grasp's torque about
        the vertical, recorded with each sample (mrr_hil.door.grasp_twist)."""
        if (forecast is None) != (hinge is None):
            raise ValueError("a forecast needs the hinge it is about, and a hinge a forecast")
        self.distance, self.speed, self.accel = distance, abs(speed), accel
        self.kin, self.samples = kin, samples
        self.forecast, self.hinge = forecast, hinge
        self.grasp_torque_z = grasp_torque_z
        self._sampled: object = None        # the odometry frame the last sample was taken with
        self.tolerance, self.timeout_s = tolerance, timeout_s
        self._start: np.ndarray | None = None
        self._t0 = 0.0
        self._v = 0.0

    def update(self, loop, t: float):
        pose = base_pose(loop)
        if pose is None:
            raise RuntimeError("no base odometry yet")
        if self._start is None:
            self._start, self._t0 = pose, t
        if self.samples is not None and loop.base is not self._sampled:
            self._sampled = loop.base
            # the command in force since the last cycle: steady at the cruise speed, not ramping to or from it
            self.samples.add(*tool_pose(self.kin, loop.q, pose), t, steady=abs(self._v) >= self.speed * (1 - 1e-9),
                             pose=pose,
                             torque_z=math.nan if self.grasp_torque_z is None else self.grasp_torque_z(loop))
        heading = np.array([math.cos(self._start[2]), math.sin(self._start[2])])
        travelled = float(heading @ (pose[:2] - self._start[:2]))
        remaining = self.distance - travelled
        # Past the goal the base stops where it is rather than come back: the odometry reaches the host a
        # few SYNCs late, so the stop overshoots by a few mm, and driving back reverses every passive
        # joint under the grasp (each reversal a stick and slip: 1.8 N at the estimation's end).
        past = remaining * self.distance < 0.0
        if (abs(remaining) < self.tolerance or past) and abs(self._v) < 1e-3:
            loop.command_base(0.0, 0.0)
            return travelled
        if t - self._t0 > self.timeout_s:
            raise TimeoutError(f"base did not cover {self.distance:+.3f} m in {self.timeout_s:g} s "
                               f"(covered {travelled:+.3f} m)")
        self._v = _trapezoid(0.0 if past else remaining, self._v, self.speed, self.accel, loop.period)
        loop.command_base(self._v, 0.0)
        if self.forecast is not None:
            loop.expect_passive_rates(self.forecast.rates(float(pose[0] - self.hinge[0]), float(pose[1] - self.hinge[1]),
                                                          float(pose[2]), loop.base_cmd.speed, 0.0),
                                      sensorless_only=True)
        return None


class TimedMove:
    """Drive `distance` m along the heading or turn `angle` rad (positive: left) on an eased trapezoid
    in time (see rate()), open loop, then stop; returns the travel the profile commanded.

    For motions whose end need not be exact (the odometry's calibration measures wherever the base
    came to rest): a feedback stop on the odometry, which the base reports every few SYNCs, comes
    late and backs up, and every reversal makes a passive joint stick and slip under the grasp."""

    def __init__(self, distance: float = 0.0, angle: float = 0.0, *, speed: float, accel: float):
        if (distance == 0.0) == (angle == 0.0):
            raise ValueError("a TimedMove drives or turns: give a distance or an angle, not both")
        travel = distance or angle
        cruise, accel = abs(speed), abs(accel)
        # The rate eases in and out (smoothstep: its acceleration peaks at 1.5 rate / ramp, mid-ramp,
        # and starts from zero): a base that starts turning under a grasped knob loads the still
        # passive joints through a stiff grasp within milliseconds, faster than their torque trend
        # can follow (a linear ramp broke J1 away at 2.3 N).
        ramp = 1.5 * cruise / accel
        if cruise * ramp > abs(travel):                # too short to reach the cruise rate
            ramp = math.sqrt(1.5 * abs(travel) / accel)
            cruise = abs(travel) / ramp
        self._rate, self._ramp = math.copysign(cruise, travel), ramp
        self._duration = 2 * ramp + (abs(travel) - cruise * ramp) / cruise
        self._turn = angle != 0.0
        self.travel = travel
        self._t0: float | None = None

    def rate(self, elapsed: float) -> float:
        """The commanded speed (m/s) or yaw rate (rad/s) `elapsed` s into the move."""
        if elapsed <= 0.0 or elapsed >= self._duration:
            return 0.0
        u = min(1.0, elapsed / self._ramp, (self._duration - elapsed) / self._ramp)
        return self._rate * u * u * (3.0 - 2.0 * u)

    def update(self, loop, t: float):
        if self._t0 is None:
            self._t0 = t
        elapsed = t - self._t0
        if elapsed >= self._duration:
            loop.command_base(0.0, 0.0)
            return self.travel
        r = self.rate(elapsed + loop.period)        # the command in force over the coming period
        loop.command_base(0.0, r) if self._turn else loop.command_base(r, 0.0)
        return None


@dataclass
class DoorTracker:
    """The door angle from the host's own kinematics: the tool's bearing about the believed hinge."""

    hinge: np.ndarray            # in T
    closed_bearing: float        # bearing of the grasp point, door closed
    sign: float                  # +1: the bearing grows as the door opens

    def angle(self, p: np.ndarray) -> float:
        return self.sign * wrap_angle(math.atan2(p[1] - self.hinge[1], p[0] - self.hinge[0]) - self.closed_bearing)


class Pull:
    """Drive the base along the planned trajectory until the door reaches its target angle.

    passive strategy: J1, J4, J5 are passive and J2, J3 held, so only the base
    is commanded. all-active strategy (the baseline the paper argues against):
    every joint is ACTIVE and follows, cycle by cycle, the inverse kinematics
    of the believed door at the measured base pose.
    """

    def __init__(self, trajectory: BaseTrajectory, tracker: TrackingController, door: DoorTracker,
                 kin: ArmKinematics, target: float, hinge_g: np.ndarray, samples: Samples | None = None,
                 every: int = 5, overtime_s: float = 5.0, all_active: "AllActiveIK | None" = None,
                 tolerance: float = math.radians(0.5), settle_s: float = 0.3, stop_accel: float = 0.08,
                 refit: "HingeRefit | None" = None, forecast: JointRateForecast | None = None,
                 forecast_sensorless_only: bool = False):
        """refit: the door angle from a hinge refined to the pull's own knob points (hinge_refit.py)
        once it has them, else from the believed hinge (`door`). forecast: the passive joints' rates
        for each cycle's command, handed to the loop's passive law (for the joints without a torque
        sensor only, with `forecast_sensorless_only`)."""
        self.forecast, self.forecast_sensorless_only = forecast, forecast_sensorless_only
        self.trajectory, self.tracker, self.door, self.kin = trajectory, tracker, door, kin
        self.refit = refit
        # The base slows as the door nears the target so that it arrives at rest: no more than
        # stop_accel (m/s^2) to stop in the knob's remaining travel. Stopped short, a swinging
        # leaf would be braked by the arm (base, arm and door locked together), pushing the knob.
        self.stop_accel = stop_accel
        self.target, self.hinge_g = target, hinge_g
        self.samples, self.every, self.overtime_s = samples, max(1, every), overtime_s
        self.all_active, self.tolerance, self.settle_s = all_active, tolerance, settle_s
        self._t0: float | None = None
        self._k = 0
        self._still_since: float | None = None
        self.door_angle = float("nan")
        self.finished_by = ""

    def update(self, loop, t: float):
        pose = base_pose(loop)
        if self._t0 is None:
            self._t0 = t
            self.tracker.reset()
        tau = t - self._t0
        p, yaw = tool_pose(self.kin, loop.q, pose)
        refit = self.refit
        if refit is not None:
            if self._k == 0:
                refit.start(p, self.door.angle(p))
            elif self._k % self.every == 0:
                refit.add(p)
        self.door_angle = refit.angle(p) if refit is not None and refit.active else self.door.angle(p)
        if self.samples is not None and self._k % self.every == 0:
            self.samples.add(p, yaw, t)
        self._k += 1
        pose_g = np.array([pose[0] - self.hinge_g[0], pose[1] - self.hinge_g[1], pose[2]])
        v, w = self.tracker(pose_g, tau)
        # The path is done when its reference has ended and the tracker has had nothing left to
        # correct for settle_s: by the base's own progress, not the clock, so a plant that runs
        # behind real time still gets there. overtime_s past the reference is the limit.
        ended = tau > self.trajectory.duration
        if ended and v == 0.0 and w == 0.0:
            self._still_since = t if self._still_since is None else self._still_since
        else:
            self._still_since = None
        if self.door_angle >= self.target - self.tolerance:
            self.finished_by = "target angle"
        elif self._still_since is not None and t - self._still_since >= self.settle_s:
            self.finished_by = "end of path"
        elif tau > self.trajectory.duration + self.overtime_s:
            self.finished_by = "end of path (overtime)"
        if self.finished_by:
            loop.command_base(0.0, 0.0)
            return self.door_angle
        if math.isfinite(self.target):
            hinge = refit.center if refit is not None and refit.active else self.door.hinge
            remaining = max(0.0, self.target - self.door_angle) * float(np.hypot(p[0] - hinge[0], p[1] - hinge[1]))
            cap = math.sqrt(2.0 * self.stop_accel * remaining)
            if abs(v) > cap:
                v, w = math.copysign(cap, v), w * cap / abs(v)
        loop.command_base(v, w)
        if self.forecast is not None:
            cmd = loop.base_cmd
            loop.expect_passive_rates(self.forecast.rates(float(pose_g[0]), float(pose_g[1]), float(pose_g[2]),
                                                          cmd.speed, cmd.yaw_rate), self.forecast_sensorless_only)
        if self.all_active is not None:
            self.all_active.stream(loop, pose_g)
        return None


class AllActiveIK:
    """Joint references of a stiff arm that believes the door model: at the measured base
    pose, the door angle the believed geometry implies, and the joint angles that put the
    grasp point where that believed door has its knob (closed form, the opening
    configuration's planar geometry with a free elbow)."""

    def __init__(self, kin: ArmKinematics, geometry: OpeningGeometry, phi0: float, knob_height: float):
        self.kin, self.g = kin, geometry
        self._arm = BelievedArm(geometry, phi0)
        self.z = knob_height - kin.robot.shoulder_height
        self.l2 = float(np.linalg.norm(kin.offsets[2]))
        self.l3 = float(np.linalg.norm(kin.offsets[3]))
        self._prev: np.ndarray | None = None
        self._limits_of = None      # the robot whose joint limits _lower, _upper are
        self._lower = self._upper = None

    @property
    def phi(self) -> float:
        """The believed door angle of the last references (rad)."""
        return self._arm.phi

    def references(self, pose_g: np.ndarray) -> np.ndarray:
        q1, q5, r = self._arm.at(float(pose_g[0]), float(pose_g[1]), float(pose_g[2]))
        c3 = (r * r + self.z * self.z - self.l2 ** 2 - self.l3 ** 2) / (2 * self.l2 * self.l3)
        c3 = min(1.0, max(-1.0, c3))
        q3 = -math.acos(c3)
        q2 = math.atan2(self.z, r) - math.atan2(self.l3 * math.sin(q3), self.l2 + self.l3 * math.cos(q3))
        q4 = -(q2 + q3)
        return np.array([q1, q2, q3, q4, q5])

    def stream(self, loop, pose_g: np.ndarray) -> None:
        if self._limits_of is not loop.robot:   # robot.lower / .upper build new arrays on each access
            self._limits_of, self._lower, self._upper = loop.robot, loop.robot.lower, loop.robot.upper
        q = np.clip(self.references(pose_g), self._lower, self._upper)
        qd = np.zeros_like(q) if self._prev is None else (q - self._prev) / loop.period
        self._prev = q
        for j in range(len(q)):
            loop.stream_reference(j, float(q[j]), float(qd[j]))
