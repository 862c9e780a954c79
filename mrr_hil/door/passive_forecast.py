"""Where the base's command takes the passive joints: the rates it will give J1 and J5.

A passive joint's friction compensation (eq. 32) follows its velocity, so a joint at rest gets none
and is broken away by the grasp, and a joint that reverses gets it a cycle late. The host knows more
than the joint does: it commands the base, and the held arm, a rod of length d15 from J1 to J5
(planning.py), must turn with that command, about J5 where the grasp holds it while the door is at
rest (RestingDoorForecast), or with the believed leaf while it turns (PassiveForecast); with the
whole arm passive on a knob that stays put (the odometry's calibration on the latched door), every
joint turns as the arm's Jacobian says (HeldGripperForecast). These rates are for the passive law to
anticipate (mode_laws.PassiveLaw, `anticipation`).

Plain floats (math, not numpy): it runs on the control loop's thread (every 5th cycle of the task's
drives), on 2-vectors where numpy's per-call cost is most of the work; HeldGripperForecast's six by
five least squares is numpy's.
"""
from __future__ import annotations

import math

import numpy as np

from mrr_hil.door.planning import OpeningGeometry
from mrr_hil.robot.angles import wrap_angle
from mrr_hil.robot.dynamics import ArmDynamics


class BelievedArm:
    """The passive arm's J1 and J5 angles that the believed door implies at a base pose in G.

    The door angle solves |J1 - J5(phi)| = d15 (eq. 28) near the previous solution (Newton);
    q1 points the rod from J1 to J5(phi), q5 the gripper along the leaf's normal into the door."""

    def __init__(self, geometry: OpeningGeometry, phi0: float):
        g = geometry
        self.phi = float(phi0)
        self._r, self._lg, self._s, self._d15 = g.radius, g.gripper_length, g.sign, g.d15
        self._cy, self._sy = math.cos(g.door_yaw), math.sin(g.door_yaw)

    def _directions(self, phi: float) -> tuple[float, float, float, float]:
        """planning.door_directions in floats: (u_x, u_y, n_x, n_y) in G."""
        c, s, sg, cy, sy = math.cos(phi), math.sin(phi), self._s, self._cy, self._sy
        ux, uy, nx, ny = -s, -sg * c, -c, sg * s
        return cy * ux - sy * uy, sy * ux + cy * uy, cy * nx - sy * ny, sy * nx + cy * ny

    def _rod_error(self, jx: float, jy: float, phi: float) -> float:
        ux, uy, nx, ny = self._directions(phi)
        return math.hypot(jx - (self._r * ux + self._lg * nx), jy - (self._r * uy + self._lg * ny)) - self._d15

    def door_angle(self, jx: float, jy: float) -> float:
        """The believed door angle with J1 at (jx, jy) in G (rad); the solution is kept for the next call."""
        phi, h = self.phi, 1e-5
        for _ in range(4):
            f = self._rod_error(jx, jy, phi)
            df = (self._rod_error(jx, jy, phi + h) - f) / h
            if abs(df) < 1e-9:
                break
            phi -= f / df
        self.phi = phi
        return phi

    def at(self, x: float, y: float, yaw: float) -> tuple[float, float, float]:
        """(q1, q5, reach): J1's and J5's angles (rad) and J1 to J5 in the horizontal plane (m), with the
        base at (x, y, yaw) in G (J1 on the base's origin, as planned)."""
        phi = self.door_angle(x, y)
        ux, uy, nx, ny = self._directions(phi)
        j5x, j5y = self._r * ux + self._lg * nx - x, self._r * uy + self._lg * ny - y
        q1 = wrap_angle(math.atan2(j5y, j5x) - yaw)
        q5 = wrap_angle(math.atan2(-ny, -nx) - yaw - q1)     # the gripper points into the door: -n
        return q1, q5, math.hypot(j5x, j5y)


class JointRateForecast:
    """J1's and J5's rates (rad/s) over the next `ahead_s` if the base follows its command (v, w): the
    difference of the arm's model at the pose now and at the pose the command reaches, so the model's
    offsets from the measured arm cancel. Subclasses give the model (`_q1_q5`)."""

    def __init__(self, ahead_s: float, n_joints: int = 5, every: int = 1):
        """every: work the rates out on every `every`-th call, and give the last ones in between (the
        base's command changes by its acceleration limits; ~15 us a forecast on the loop's thread)."""
        if not ahead_s > 0:
            raise ValueError(f"ahead_s must be positive, got {ahead_s}")
        if every < 1:
            raise ValueError(f"every must be at least 1, got {every}")
        self.ahead_s, self.n, self.every = ahead_s, n_joints, every
        self._calls = 0
        self._last: list[float] = [0.0] * n_joints

    def _q1_q5(self, x: float, y: float, yaw: float, later: bool) -> tuple[float, float]:
        raise NotImplementedError

    def rates(self, x: float, y: float, yaw: float, v: float, w: float) -> list[float]:
        """Per joint (J1..Jn): J1's and J5's forecast rates, 0 for the rest; the base at (x, y, yaw)."""
        self._calls += 1
        if (self._calls - 1) % self.every:
            return self._last
        dt = self.ahead_s
        q1a, q5a = self._q1_q5(x, y, yaw, False)
        yaw_mid = yaw + 0.5 * w * dt
        q1b, q5b = self._q1_q5(x + v * dt * math.cos(yaw_mid), y + v * dt * math.sin(yaw_mid), yaw + w * dt, True)
        out = [0.0] * self.n
        out[0] = wrap_angle(q1b - q1a) / dt
        out[self.n - 1] = wrap_angle(q5b - q5a) / dt
        self._last = out
        return out


class PassiveForecast(JointRateForecast):
    """The forecast on a door that turns: the believed door (BelievedArm), base poses in G."""

    def __init__(self, geometry: OpeningGeometry, phi0: float, ahead_s: float, n_joints: int = 5, every: int = 1):
        super().__init__(ahead_s, n_joints, every)
        self._now, self._then = BelievedArm(geometry, phi0), BelievedArm(geometry, phi0)

    def _q1_q5(self, x: float, y: float, yaw: float, later: bool) -> tuple[float, float]:
        q1, q5, _ = (self._then if later else self._now).at(x, y, yaw)
        return q1, q5


class RestingDoorForecast(JointRateForecast):
    """The forecast while the door stays put (the alignment): J5's axis and the gripper stay where the
    grasp holds them, measured, so no error of the believed hinge enters it (on the believed door,
    20 mm off, the alignment's peak was 2.00 N against 1.32 N without a forecast). The base alone
    turns J1 (the rod from J1 to J5) and J5 (the gripper against the rod): q5 = gripper yaw - yaw - q1.

    j1_xy: J1's axis in the base frame O; j5_xy: J5's axis in the frame the poses are in (m)."""

    def __init__(self, j1_xy: tuple[float, float], j5_xy: tuple[float, float], ahead_s: float,
                 n_joints: int = 5, every: int = 1):
        super().__init__(ahead_s, n_joints, every)
        self._j1 = (float(j1_xy[0]), float(j1_xy[1]))
        self._j5 = (float(j5_xy[0]), float(j5_xy[1]))

    def _q1_q5(self, x: float, y: float, yaw: float, later: bool) -> tuple[float, float]:
        c, s = math.cos(yaw), math.sin(yaw)
        jx, jy = x + c * self._j1[0] - s * self._j1[1], y + s * self._j1[0] + c * self._j1[1]
        q1 = wrap_angle(math.atan2(self._j5[1] - jy, self._j5[0] - jx) - yaw)
        return q1, wrap_angle(-yaw - q1)          # the gripper's yaw (fixed) left out: it cancels in the rate


class HeldGripperForecast:
    """Every joint's rate (rad/s) while the gripper holds a knob that stays put in the world and the base
    moves under it (the odometry's calibration: the door latched, the whole arm passive).

    Seen from the base frame O, a base moving at v along its heading and turning at w moves a point fixed
    in the world by -(v x + w z x p) and turns it by -w z. The rates that carry the gripper so solve
    J(q) qd = that twist at the measured angles (J: the TCP's geometric Jacobian). Five joints, six rows:
    J1 and J5 turn about the vertical and J2-J4 pitch, so the motion a planar base asks for (no roll) is
    the arm's to give exactly; least squares takes what is left near a singularity. A current-only module
    on J2 or J3 has no torque trend to find the grasp's pull while the calibration's legs fold and
    stretch the arm: this is its direction ahead of the motion (on robot-mixed.toml a leg left J2, J3
    stuck with 1.25 N on the knob without it)."""

    def __init__(self, dynamics: ArmDynamics, every: int = 1):
        """dynamics: the arm's MuJoCo model (its TCP Jacobian: ~8 us, against ~130 us for ArmKinematics'
        in numpy), this forecast's own (ArmDynamics is not thread-safe; the loop's thread calls rates()).
        every: work the rates out on every `every`-th call, and give the last ones in between."""
        if every < 1:
            raise ValueError(f"every must be at least 1, got {every}")
        self.dyn, self.every = dynamics, every
        self._calls = 0
        self._last: list[float] = [0.0] * dynamics.n

    def restart(self) -> None:
        """The next call works the rates out afresh (a new leg: the last one's rates are not its)."""
        self._calls = 0

    def rates(self, q, v: float, w: float) -> list[float]:
        """The joints' rates at angles q (rad) with the base commanded at v (m/s) and w (rad/s)."""
        self._calls += 1
        if (self._calls - 1) % self.every:
            return self._last
        if v == 0.0 and w == 0.0:
            self._last = [0.0] * self.dyn.n
            return self._last
        p = self.dyn.tcp_position(q)
        twist = np.array([-v + w * p[1], -w * p[0], 0.0, 0.0, 0.0, -w])
        qd = np.linalg.lstsq(self.dyn.tcp_jacobian(q), twist, rcond=None)[0]
        self._last = qd.tolist()
        return self._last
