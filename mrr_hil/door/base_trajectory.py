"""Time parametrisation and tracking of the planned base path (tracked base).

The tracked base is a unicycle: it moves along its heading at a signed speed
v (m/s, negative = reverse) and turns at a yaw rate w (rad/s). Given a planned
path (mrr_hil.door.planning.OpeningPlan: positions, headings, driving direction),
``time_parametrise`` builds a reference trajectory that respects the base's
limits (robot.toml [base]: max_speed, max_accel, max_yaw_rate, max_yaw_accel),
starting with a turn in place if the start heading differs from the path's
(free for the door: J1, the arm's root, is the base's centre of rotation).
The path is split at cusps (changes of driving direction), where the base stops.

``TrackingController`` closes the loop with Kanayama's tracking law (with its
reverse-driving form) and saturates the command to the speed and acceleration
limits. SI units; poses are (x, y, yaw) in the door frame G (m, m, rad).
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from mrr_hil.door.monotone_cubic import MonotoneCubic
from mrr_hil.robot.robot_description import BaseSpec
from mrr_hil.robot.angles import wrap_angle

#: Resample the path this finely (m) before building the speed profile.
_DS = 0.005


@dataclass(frozen=True)
class BaseLimits:
    """Speed and acceleration limits of the base (m/s, m/s^2, rad/s, rad/s^2)."""

    max_speed: float
    max_accel: float
    max_yaw_rate: float
    max_yaw_accel: float

    def __post_init__(self) -> None:
        if min(self.max_speed, self.max_accel, self.max_yaw_rate, self.max_yaw_accel) <= 0:
            raise ValueError(f"base limits must be positive, got {self}")

    @classmethod
    def from_spec(cls, base: BaseSpec) -> "BaseLimits":
        """Limits from a robot description's [base] table."""
        return cls(base.max_speed, base.max_accel, base.max_yaw_rate, base.max_yaw_accel)


@dataclass(frozen=True)
class BaseTrajectory:
    """A time-sampled reference: t (s), x, y (m), yaw (rad, unwrapped), v (m/s), w (rad/s)."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    v: np.ndarray
    w: np.ndarray

    @property
    def duration(self) -> float:
        """Total time (s)."""
        return float(self.t[-1])

    def sample(self, t: float) -> tuple[np.ndarray, float, float]:
        """Reference pose (x, y, yaw), speed v and yaw rate w at time t (s), held at the ends.

        Linear interpolation as np.interp does it, one search for all five signals (the
        tracker samples this every cycle)."""
        ts, rows = self._table
        if t <= ts[0] or t >= ts[-1]:
            r = rows[0] if t <= ts[0] else rows[-1]
            return np.array(r[:3]), 0.0, 0.0
        j = bisect.bisect_right(ts, t) - 1
        t0, t1 = ts[j], ts[j + 1]
        a, b = rows[j], rows[j + 1]
        h = t - t0
        d = t1 - t0
        x, y, yaw, v, w = ((b[k] - a[k]) / d * h + a[k] for k in range(5))
        return np.array([x, y, yaw]), v, w

    @cached_property
    def _table(self) -> tuple[list[float], list[tuple[float, ...]]]:
        return self.t.tolist(), list(zip(self.x.tolist(), self.y.tolist(), self.yaw.tolist(), self.v.tolist(),
                                         self.w.tolist()))


# ----------------------------------------------------------------------------
# profiles
# ----------------------------------------------------------------------------

#: A turn in place ramps its rate over TURN_EASE x (rate / the yaw acceleration limit), on a smoothstep:
#: the acceleration starts from zero and peaks at 1.5 / TURN_EASE of the limit. A base that starts
#: turning under a grasped knob loads the passive joints, still at rest, through a stiff grasp within
#: milliseconds, faster than their torque trend follows: the first to break away (J1, J5) took 2-4 N
#: to do it. Default opening, whole-grasp radial peak at 0 / 5 / 20 / 50 mm hinge error: linear ramps
#: 2.27 / 4.34 / 2.84 / 3.09 N; smoothstep over 1.5 x: 1.80 / 1.85 / 2.11 / 2.44; 4 x: 1.42 / - /
#: 1.56 / 2.16; 6 x: 1.51 / 1.43 / 1.59 / 1.54 N, for 3.6 s more of a 47 s opening.
TURN_EASE = 6.0


def _turn_profile(yaw0: float, yaw1: float, w_max: float, alpha_max: float,
                  dt: float, ease: float = TURN_EASE) -> tuple[np.ndarray, np.ndarray]:
    """Turn in place from yaw0 to yaw1 (rad), the yaw rate eased in and out: yaw, w samples.

    The rate ramps on a smoothstep (3u^2 - 2u^3 of the ramp's time u) lasting ease x w / alpha_max,
    whose acceleration starts from zero and peaks at 1.5 alpha_max / ease mid-ramp (TURN_EASE)."""
    dist = abs(yaw1 - yaw0)
    if dist < 1e-12:
        return np.array([yaw0]), np.array([0.0])
    # the two ramps cover w * ramp together
    w_peak = min(w_max, np.sqrt(alpha_max * dist / ease))
    t_ramp = ease * w_peak / alpha_max
    t_total = dist / w_peak + t_ramp
    t = np.append(np.arange(0.0, t_total, dt), t_total)
    u_up = np.clip(t / t_ramp, 0.0, 1.0)
    u_down = np.clip((t_total - t) / t_ramp, 0.0, 1.0)
    u = np.minimum(u_up, u_down)
    w = w_peak * u * u * (3.0 - 2.0 * u)

    def ramp(v: np.ndarray) -> np.ndarray:          # the eased rate's integral over a ramp's first v
        return w_peak * t_ramp * (v ** 3 - 0.5 * v ** 4)
    cruise_end = t_total - t_ramp
    angle = np.where(t < t_ramp, ramp(u_up),
                     np.where(t <= cruise_end, 0.5 * w_peak * t_ramp + w_peak * (t - t_ramp),
                              dist - ramp(u_down)))
    sign = np.sign(yaw1 - yaw0)
    return yaw0 + sign * angle, sign * w


class _Heading:
    """Heading along a piece as a function of arclength: a monotone C1 spline (PCHIP).

    C1 makes the curvature k = dyaw/ds, hence the yaw rate w = v k, continuous.
    """

    def __init__(self, s_nodes: np.ndarray, yaw: np.ndarray) -> None:
        keep = np.r_[True, np.diff(s_nodes) > 1e-9]
        if keep.sum() >= 2:
            self._f = MonotoneCubic(s_nodes[keep], yaw[keep])
        else:
            self._f = None
            self._yaw0 = float(yaw[0])

    def yaw(self, s: np.ndarray) -> np.ndarray:
        return self._f(s) if self._f is not None else np.full(np.shape(s), self._yaw0)

    def curvature(self, s: np.ndarray) -> np.ndarray:
        return self._f.derivative(s) if self._f is not None else np.zeros(np.shape(s))

    def curvature_rate(self, s: np.ndarray) -> np.ndarray:
        return self._f.second_derivative(s) if self._f is not None else np.zeros(np.shape(s))


def _speed_caps(s: np.ndarray, heading: _Heading, lim: BaseLimits) -> tuple[np.ndarray, np.ndarray]:
    """Node speed caps (m/s) and per-segment accelerations (m/s^2) from all four limits.

    With curvature k = dyaw/ds the yaw rate is w = v k, so v <= w_max / |k|;
    dw/dt = a k + v^2 dk/ds, so a <= alpha_max / (2 |k|) and
    v^2 |dk/ds| <= alpha_max / 2 (each term gets half of the yaw acceleration).
    Both are taken at the worse end of each segment.
    """
    mid = 0.5 * (s[:-1] + s[1:])
    k = np.abs(heading.curvature(s))
    dk = np.abs(heading.curvature_rate(np.r_[s[0], mid, s[-1]]))
    dk = np.maximum(dk[:-1], dk[1:])
    k_seg = np.maximum(k[:-1], k[1:])
    cap = np.minimum(lim.max_speed, lim.max_yaw_rate / np.maximum(k, 1e-12))
    cap = np.minimum(cap, np.sqrt(0.5 * lim.max_yaw_accel / np.maximum(dk, 1e-12)))
    accel = np.minimum(lim.max_accel, 0.5 * lim.max_yaw_accel / np.maximum(k_seg, 1e-12))
    cap[0] = cap[-1] = 0.0  # every piece starts and ends at rest (cusps, corners, the end)
    return cap, accel


def _speed_profile(s: np.ndarray, cap: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """Fastest node speeds (m/s) under the caps with v^2 changing by <= 2 a ds per segment."""
    v = cap.copy()
    ds = np.diff(s)
    for i in range(len(ds)):
        v[i + 1] = min(v[i + 1], np.sqrt(v[i] ** 2 + 2 * accel[i] * ds[i]))
    for i in range(len(ds) - 1, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * accel[i] * ds[i]))
    return v


def _drive_piece(xy: np.ndarray, yaw: np.ndarray, direction: float, lim: BaseLimits,
                 dt: float) -> tuple[np.ndarray, ...]:
    """Time samples (t, x, y, yaw, v, w) of one piece driven in one direction, rest to rest."""
    s_nodes = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]
    if s_nodes[-1] < 1e-9:
        return tuple(np.array([a]) for a in (0.0, xy[0, 0], xy[0, 1], yaw[0], 0.0, 0.0))
    heading = _Heading(s_nodes, yaw)
    s = np.linspace(0.0, s_nodes[-1], max(3, int(np.ceil(s_nodes[-1] / _DS)) + 1))
    cap, accel = _speed_caps(s, heading, lim)
    v = _speed_profile(s, cap, accel)
    # Constant acceleration per segment: dt = 2 ds / (v_i + v_{i+1}).
    seg_t = 2.0 * np.diff(s) / np.maximum(v[:-1] + v[1:], 1e-12)
    t_nodes = np.r_[0.0, np.cumsum(seg_t)]
    t = np.append(np.arange(0.0, t_nodes[-1], dt), t_nodes[-1])
    i = np.clip(np.searchsorted(t_nodes, t, side="right") - 1, 0, len(seg_t) - 1)
    tau = t - t_nodes[i]
    a_seg = (v[i + 1] - v[i]) / seg_t[i]
    s_t = np.clip(s[i] + v[i] * tau + 0.5 * a_seg * tau**2, 0.0, s[-1])
    speed = np.maximum(v[i] + a_seg * tau, 0.0)
    x = np.interp(s_t, s_nodes, xy[:, 0])
    y = np.interp(s_t, s_nodes, xy[:, 1])
    # Moving a distance ds turns the heading by k ds whichever way the base drives.
    return t, x, y, heading.yaw(s_t), direction * speed, speed * heading.curvature(s_t)


def _split_pieces(yaw: np.ndarray, direction: np.ndarray, corner: float) -> list[tuple[int, int]]:
    """Node index ranges [i, j] driven without stopping.

    A piece ends at a cusp (the driving direction changes) and at a corner
    (the heading changes by more than ``corner`` rad from one segment to the
    next): there the base stops and, at a corner, turns in place.
    """
    d = np.asarray(direction)[:-1]  # direction of the segment leaving each node
    seg_yaw = np.asarray(yaw)[:-1]
    cusp = np.diff(d) != 0
    sharp = np.abs(np.diff(seg_yaw)) > corner
    cuts = np.flatnonzero(cusp | sharp) + 1
    bounds = np.r_[0, cuts, len(direction) - 1]
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def _turn_part(x: float, y: float, yaw0: float, yaw1: float, limits: BaseLimits,
               dt: float) -> tuple[np.ndarray, ...]:
    turn_yaw, turn_w = _turn_profile(yaw0, yaw1, limits.max_yaw_rate, limits.max_yaw_accel, dt)
    n = len(turn_yaw)
    t = np.arange(n) * dt
    if n > 1:  # the profile's last sample is the exact end of the turn, < dt after the previous
        t[-1] = t[-2] + dt
    return t, np.full(n, x), np.full(n, y), turn_yaw, np.zeros(n), turn_w


def time_parametrise(base_xy: np.ndarray, base_yaw: np.ndarray, direction: np.ndarray,
                     limits: BaseLimits, start_yaw: float | None = None,
                     dt: float = 0.01, corner: float = 0.1) -> BaseTrajectory:
    """Reference trajectory along a planned path within the base limits.

    base_xy (N, 2) m; base_yaw (N,) rad, unwrapped: the heading of the segment
    leaving each node; direction (N,) +1/-1, that segment's driving direction.
    start_yaw: the base's heading before the path (rad); if it differs from
    base_yaw[0] the trajectory begins with a turn in place. dt: sample period
    (s). corner: heading change (rad) between segments above which the base
    stops and turns in place rather than steering through it. The base stops
    at every cusp and at the end.
    """
    xy = np.asarray(base_xy, dtype=float)
    yaw = np.asarray(base_yaw, dtype=float)
    direction = np.asarray(direction, dtype=float)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2:
        raise ValueError(f"base_xy must be (N, 2) with N >= 2, got shape {xy.shape}")
    if yaw.shape != (len(xy),) or direction.shape != (len(xy),):
        raise ValueError("base_yaw and direction must be (N,) like base_xy")
    if not (np.all(np.isfinite(xy)) and np.all(np.isfinite(yaw))):
        raise ValueError("path contains NaN or inf")
    if dt <= 0:
        raise ValueError(f"dt must be positive (s), got {dt}")
    parts: list[tuple[np.ndarray, ...]] = []
    heading = yaw[0] if start_yaw is None else yaw[0] - float(wrap_angle(yaw[0] - start_yaw))
    for a, b in _split_pieces(yaw, direction, corner):
        if abs(yaw[a] - heading) > 1e-9:
            parts.append(_turn_part(xy[a, 0], xy[a, 1], heading, yaw[a], limits, dt))
        piece_yaw = yaw[a:b + 1].copy()
        piece_yaw[-1] = yaw[b - 1]  # arrive with the last segment's heading
        parts.append(_drive_piece(xy[a:b + 1], piece_yaw, float(direction[a]), limits, dt))
        heading = yaw[b - 1]
    return _concatenate(parts, dt)


def _concatenate(parts: list[tuple[np.ndarray, ...]], dt: float) -> BaseTrajectory:
    out = [[] for _ in range(6)]
    t_end = 0.0
    for k, part in enumerate(parts):
        # Pieces meet at rest at the same pose; the next one starts dt later.
        t = part[0] + t_end + (dt if k > 0 else 0.0)
        for j, arr in enumerate((t,) + part[1:]):
            out[j].append(arr)
        t_end = float(t[-1])
    return BaseTrajectory(*(np.concatenate(a) for a in out))


def trajectory_from_plan(plan, limits: BaseLimits, dt: float = 0.01) -> BaseTrajectory:
    """Reference trajectory for a mrr_hil.door.planning.OpeningPlan, turn in place included."""
    return time_parametrise(plan.base_xy, plan.base_yaw, plan.direction, limits,
                            start_yaw=plan.start_yaw, dt=dt)


def align_and_pull_trajectories(plan, limits: BaseLimits,
                                dt: float = 0.01) -> tuple[BaseTrajectory | None, BaseTrajectory]:
    """A plan's trajectory in two: the alignment, with the door at rest, then the pull.

    The alignment is everything before the door is meant to move: the turn in
    place from the start heading, the arc planner's swing of the arm about J5
    (plan.n_square nodes) and the turn to the pull's heading; None if there is
    nothing to do. The pull starts at rest with the base already on its heading.
    """
    xy, yaw, direction = plan.base_xy, plan.base_yaw, plan.direction
    n = plan.n_square
    if n:
        swing_yaw = yaw[:n + 1].copy()
        swing_yaw[n] = yaw[n - 1]
        swing = time_parametrise(xy[:n + 1], swing_yaw, direction[:n + 1], limits,
                                 start_yaw=plan.start_yaw, dt=dt)
        turn = _turn_part(xy[n, 0], xy[n, 1], float(swing.yaw[-1]), float(yaw[n]), limits, dt)
        parts = [(swing.t, swing.x, swing.y, swing.yaw, swing.v, swing.w)]
        if len(turn[0]) > 1:
            parts.append(turn)
        align = _concatenate(parts, dt)
    else:
        heading = yaw[0] - float(wrap_angle(yaw[0] - plan.start_yaw))
        align = None
        if abs(yaw[0] - heading) > 1e-9:
            align = BaseTrajectory(*_turn_part(xy[0, 0], xy[0, 1], heading, float(yaw[0]), limits, dt))
    pull = time_parametrise(xy[n:], yaw[n:], direction[n:], limits, dt=dt)
    return align, pull


# ----------------------------------------------------------------------------
# tracking
# ----------------------------------------------------------------------------

def tracking_error(pose: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Reference minus pose in the base's frame: (along, lateral, heading) in m, m, rad."""
    dx, dy = float(ref[0] - pose[0]), float(ref[1] - pose[1])
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.array([c * dx + s * dy, -s * dx + c * dy, float(wrap_angle(ref[2] - pose[2]))])


def _clip(x: float, lo: float, hi: float) -> float:
    """np.clip for one float (a tenth of its cost)."""
    return float(min(max(x, lo), hi))


class TrackingController:
    """Kanayama's tracking law for a unicycle, valid driving forward and in reverse.

    v = v_r cos(e_th) + k_x e_x
    w = w_r + v_r k_y e_y + (|v_r| k_th + k_th0) sin(e_th)
    (the |v_r| and the sign of v_r k_y e_y make it the forward law for the
    base turned by pi when v_r < 0; k_th0 keeps the heading during turns in
    place, when v_r = 0 and the usual law has no heading feedback). While the
    reference does not drive (v_r = 0), along-track errors within rest_tolerance
    (m) are left alone, and heading errors within it (rad) while it is at rest
    too (w_r = 0). The output is saturated to the speed limits and
    rate-limited to the acceleration limits.
    """

    def __init__(self, trajectory: BaseTrajectory, limits: BaseLimits, k_x: float = 2.0,
                 k_y: float = 40.0, k_th: float = 8.0, k_th0: float = 2.0,
                 rest_tolerance: tuple[float, float] = (0.005, 0.02)) -> None:
        if min(k_x, k_y, k_th, k_th0) < 0:
            raise ValueError("gains must be non-negative")
        if min(rest_tolerance) < 0:
            raise ValueError("rest tolerances must be non-negative")
        self.trajectory = trajectory
        self.limits = limits
        self.gains = (k_x, k_y, k_th, k_th0)
        self.rest_tolerance = (float(rest_tolerance[0]), float(rest_tolerance[1]))   # m, rad
        self._last: tuple[float, float, float] | None = None  # t, v, w

    def reset(self) -> None:
        """Forget the previous command (the rate limiter starts from rest)."""
        self._last = None

    def __call__(self, pose: np.ndarray, t: float) -> tuple[float, float]:
        """Command (v m/s, w rad/s) for the measured pose (x, y, yaw) at time t (s)."""
        pose = np.asarray(pose, dtype=float)
        if pose.shape != (3,) or not all(map(math.isfinite, pose.tolist())):
            raise ValueError(f"pose must be a finite (x, y, yaw), got {pose!r}")
        ref, v_r, w_r = self.trajectory.sample(t)
        e_x, e_y, e_th = tracking_error(pose, ref)
        k_x, k_y, k_th, k_th0 = self.gains
        if v_r == 0.0:
            # The reference does not drive (at rest, or turning in place): correct only errors
            # beyond the tolerances. Nudging the base back and forth about its goal would swing the
            # passive J1 about zero velocity, and each reversal passes its stiction to the arm; a
            # nudge along the heading in a turn pushes the held arm's rod into the knob while J4
            # and J5 stick (the alignment's peak at 20 mm: 1.94 N with it, 1.34 N without). The
            # heading is left alone only at rest: in a turn it is what the turn is for.
            if w_r == 0.0 and abs(e_th) < self.rest_tolerance[1]:
                e_th = 0.0
            if abs(e_x) < self.rest_tolerance[0]:
                e_x = 0.0
        v = v_r * math.cos(e_th) + k_x * e_x
        w = w_r + v_r * k_y * e_y + (abs(v_r) * k_th + k_th0) * math.sin(e_th)
        return self._saturate(float(v), float(w), float(t))

    def _saturate(self, v: float, w: float, t: float) -> tuple[float, float]:
        lim = self.limits
        v = _clip(v, -lim.max_speed, lim.max_speed)
        w = _clip(w, -lim.max_yaw_rate, lim.max_yaw_rate)
        if self._last is not None and t > self._last[0]:
            h = t - self._last[0]
            v = _clip(v, self._last[1] - lim.max_accel * h, self._last[1] + lim.max_accel * h)
            w = _clip(w, self._last[2] - lim.max_yaw_accel * h, self._last[2] + lim.max_yaw_accel * h)
        elif self._last is None:
            v, w = 0.0, 0.0  # no elapsed time yet: start from rest
        self._last = (t, v, w)
        return v, w
