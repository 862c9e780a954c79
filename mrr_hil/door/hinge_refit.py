"""The hinge refined online during the pull, from the knob points the arm's kinematics give.

The estimate (eq. 16-25) fits the door from the estimation's arc, the first 15 deg: its radius is
good (the pose method reads it from the knob's displacement over the tool's rotation).  The door
angle the host stops at is the knob's bearing about the hinge it believes, so a hinge believed 50 mm
off across the closed leaf (`hinge_error_mm`) stops the door 3.6 deg wrong, while near the closed
door, where the pull starts, that error costs almost no angle (0.06 deg at 15 deg).

During the pull the knob sweeps 75 deg about the real hinge.  `HingeRefit` keeps the pull's knob
points and fits the circle's centre to them with the estimate's radius held (a Gauss-Newton step on
sum (|p - c| - r)^2 now and then, from the centre it had).  The radius is held because the free
circle picks up the odometry's errors: the knob points are the base's odometry plus the arm, and
the odometry drifts while the base turns (the default scenario's +2 % yaw-rate scale moves the held
knob's point ~30 mm during the alignment, with the door at rest); a free fit of the pull read r =
0.793 m and the angle +1.9 deg at 85 deg, the held radius +0.4 deg (docs/planning.md).

Only the pull's own points are used: what the odometry got wrong before the pull (the alignment's
turn) moves all of them alike, and the angle is counted from the pull's first point, whose angle the
believed hinge gives (near the closed door, where a hinge error costs little angle).  The refit
takes over once its points span `min_arc` about the fitted centre.
"""
from __future__ import annotations

import math

import numpy as np

from mrr_hil.robot.angles import wrap_angle


class HingeRefit:
    """The pull's door angle about a hinge fitted to the pull's knob points (radius held)."""

    def __init__(self, hinge: np.ndarray, radius: float, sign: float, min_arc: float = math.radians(10.0),
                 refit_every: int = 5, iterations: int = 2):
        if not radius > 0:
            raise ValueError(f"hinge refit: radius {radius!r} must be positive")
        self.believed = np.array(hinge[:2], float)
        self.center = self.believed.copy()
        self.radius, self.sign = float(radius), float(sign)
        self.min_arc, self.refit_every, self.iterations = min_arc, max(1, refit_every), max(1, iterations)
        self.active = False          # the fitted centre is in use (its points span min_arc)
        self.rms = math.nan          # m, the fit's residual
        # The points in a growing array (x column, y column): the refit runs on the control loop's thread,
        # and building an array from a list of 1,500 points each time cost it ~1 ms.
        self._xy = np.empty((2, 1024))
        self._n = 0
        self._start: np.ndarray | None = None
        self._start_angle = 0.0

    def start(self, p: np.ndarray, angle: float) -> None:
        """The pull's first knob point and its door angle (the believed hinge's)."""
        self._start = np.array(p[:2], float)
        self._start_angle = float(angle)
        self._n = 0
        self._append(p)

    def add(self, p: np.ndarray) -> None:
        """A knob point of the pull; every refit_every-th refits."""
        if self._start is None:
            raise RuntimeError("hinge refit: add() before start()")
        self._append(p)
        if self._n % self.refit_every == 0:
            self._refit()

    def _append(self, p: np.ndarray) -> None:
        if self._n == self._xy.shape[1]:
            self._xy = np.concatenate([self._xy, np.empty_like(self._xy)], axis=1)
        self._xy[0, self._n], self._xy[1, self._n] = p[0], p[1]
        self._n += 1

    def angle(self, p: np.ndarray) -> float:
        """The door angle of knob point p: the pull's first angle plus the bearing swept about the
        fitted centre since."""
        c, s = self.center, self._start
        return self._start_angle + self.sign * wrap_angle(
            math.atan2(p[1] - c[1], p[0] - c[0]) - math.atan2(s[1] - c[1], s[0] - c[0]))

    def info(self) -> dict[str, float | bool | None]:
        """For the task's result: where the refit put the hinge, relative to the believed one."""
        d = self.center - self.believed
        return {"active": self.active, "shift_x_m": float(d[0]), "shift_y_m": float(d[1]),
                "rms_m": None if math.isnan(self.rms) else self.rms, "points": self._n}

    def _refit(self) -> None:
        """Gauss-Newton on sum (|p - c| - r)^2 over c, its 2 x 2 normal equations written out (a few
        vector operations on the points: ~0.1 ms for a whole pull's, on the loop's thread)."""
        x, y = self._xy[0, :self._n], self._xy[1, :self._n]
        cx, cy = float(self.center[0]), float(self.center[1])
        for _ in range(self.iterations):
            dx, dy = x - cx, y - cy
            n = np.sqrt(dx * dx + dy * dy)
            if not n.all():
                return
            ux, uy, e = dx / n, dy / n, n - self.radius
            # J = -u per point: J^T J = sum u u^T, J^T e = -sum u e; the step solves J^T J s = -J^T e
            a, b, d = float(ux @ ux), float(ux @ uy), float(uy @ uy)
            gx, gy = float(ux @ e), float(uy @ e)
            det = a * d - b * b
            if not det > 1e-12 * (a + d) ** 2:
                return                      # the points do not pin the centre down (yet)
            cx += (d * gx - b * gy) / det
            cy += (a * gy - b * gx) / det
        if not (math.isfinite(cx) and math.isfinite(cy)):
            return
        first = math.atan2(y[0] - cy, x[0] - cx)
        last = math.atan2(y[-1] - cy, x[-1] - cx)
        if abs(wrap_angle(last - first)) < self.min_arc:
            return
        self.center, self.active = np.array([cx, cy]), True
        dx, dy = x - cx, y - cy
        self.rms = float(np.sqrt(np.mean((np.sqrt(dx * dx + dy * dy) - self.radius) ** 2)))
