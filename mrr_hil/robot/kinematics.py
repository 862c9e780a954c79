"""Forward and inverse kinematics of the MRR arm, derived from robot.toml.

The chain (frames at zero configuration are all aligned with O):

    T_0 = I                                   (O: floor, below J1's axis)
    T_i = T_{i-1} * Trans(offset_i) * Rot(axis_i, q_i)      i = 1..5
    T_tcp = T_5 * Trans(gripper.length, 0, 0)

This is the general form of the paper's eq. 18-20 (which are written in the
hinge frame {G}, with typos: eq. 20's sum stops at n-2 and the base offset
l_1 appears in y instead of z).  For this arm it reduces to, with
theta = q2 + q3 + q4 and the pitch axes along -y (positive = lift):

    rho   = l2 cos q2 + l3 cos(q2+q3)                    (horizontal reach to J4)
    p_J4  = [rho cos q1, rho sin q1, z2 + l2 sin q2 + l3 sin(q2+q3)]
    x_tcp = R_z(q1) R_y(-theta) R_z(q5) e_x
    p_tcp = p_J4 + l_g x_tcp

with z2 = shoulder height, l2 = |offset J3|, l3 = |offset J4|, l_g the
gripper length.  The code below does not hard-code that closed form: it walks
the chain, so a changed robot.toml changes the kinematics.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from functools import cached_property

import mujoco
import numpy as np
from scipy.optimize import least_squares

from mrr_hil.robot.robot_description import RobotDescription


class IKError(ValueError):
    """The IK target is unreachable within the joint limits (carries the residual)."""

    def __init__(self, message: str, residual: float, q_best: np.ndarray):
        super().__init__(message)
        self.residual = residual
        self.q_best = q_best


class ConfigurationError(ValueError):
    """A requested special configuration (e.g. the opening one) is not feasible."""


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix about a unit axis (Rodrigues).  Written out, not scipy's Rotation: the forward
    kinematics calls it five times a control cycle, where Rotation.from_rotvec(...).as_matrix() costs
    ~10x as much; tests/test_kinematics.py checks it against scipy's."""
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    C = 1.0 - c
    return np.array([
        [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
        [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
        [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
    ])


@dataclass(frozen=True, slots=True)
class ChainPose:
    """World (O-frame) pose of every joint frame and of the TCP for one q."""

    origins: np.ndarray      # (n, 3) joint origins
    axes: np.ndarray         # (n, 3) joint axes in O
    rotations: np.ndarray    # (n, 3, 3) link frames
    tcp: np.ndarray          # (3,)
    tcp_rotation: np.ndarray  # (3, 3); column 0 is the gripper's approach (x) axis


class ArmKinematics:
    """Kinematics of the arm on a fixed base at O (SI units, joint order J1..J5)."""

    def __init__(self, robot: RobotDescription):
        self.robot = robot
        self.n = robot.n
        self.offsets = np.array([j.offset for j in robot.joints], float)
        self.axes = np.array([j.axis for j in robot.joints], float)
        self.lower = robot.lower
        self.upper = robot.upper
        self.tcp_offset = np.array([robot.gripper.length, 0.0, 0.0])
        self._fk = threading.local()

    # ------------------------------------------------------------------ FK
    def chain(self, q) -> ChainPose:
        q = np.asarray(q, float)
        R = np.eye(3)
        p = np.zeros(3)
        origins = np.empty((self.n, 3))
        axes = np.empty((self.n, 3))
        rots = np.empty((self.n, 3, 3))
        for i in range(self.n):
            p = p + R @ self.offsets[i]
            axes[i] = R @ self.axes[i]
            R = R @ rotation(self.axes[i], q[i])
            origins[i] = p
            rots[i] = R
        tcp = p + R @ self.tcp_offset
        return ChainPose(origins, axes, rots, tcp, R)

    def tcp_position(self, q) -> np.ndarray:
        return self.tcp_pose(q)[0]

    def tcp_pose(self, q) -> tuple[np.ndarray, np.ndarray]:
        """The TCP's position and rotation (= chain(q).tcp, .tcp_rotation, to rounding).

        Evaluated by MuJoCo's forward kinematics of the same chain (mrr_hil.robot.arm_mjcf): the
        control loop's controllers call this every cycle, and walking the chain in numpy
        costs ~15x more. One MjData per thread: the task and the loop both call it."""
        d = getattr(self._fk, "data", None)
        if d is None:
            d = self._fk.data = mujoco.MjData(self._fk_model)
        d.qpos[:] = q
        mujoco.mj_kinematics(self._fk_model, d)
        return d.site_xpos[self._fk_site].copy(), d.site_xmat[self._fk_site].reshape(3, 3).copy()

    @cached_property
    def _fk_model(self) -> mujoco.MjModel:
        from mrr_hil.robot.arm_mjcf import TCP_SITE, fixed_base_arm_xml
        model = mujoco.MjModel.from_xml_string(fixed_base_arm_xml(self.robot))
        self._fk_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, TCP_SITE)
        return model

    def jacobian(self, q, pose: ChainPose | None = None) -> np.ndarray:
        """6 x n geometric Jacobian at the TCP: rows 0-2 linear, 3-5 angular (like mj_jacSite)."""
        c = self.chain(q) if pose is None else pose
        J = np.empty((6, self.n))
        for i in range(self.n):
            J[:3, i] = np.cross(c.axes[i], c.tcp - c.origins[i])
            J[3:, i] = c.axes[i]
        return J

    # ------------------------------------------------------------------ IK
    def inverse(self, target, yaw: float | None = None, level: bool = False, q0=None,
                tol: float = 1e-4, orientation_weight: float = 0.3,
                margin: float = 1e-3, restarts: int = 8, seed: int = 0) -> np.ndarray:
        """Joint angles putting the TCP at `target` (m, O frame).

        yaw: heading of the gripper's x axis (its horizontal projection) about z.
        level: the gripper's x axis must be horizontal.
        Joint limits (shrunk by `margin`) are hard bounds.  Raises IKError with
        the best residual if no solution within `tol` (m; orientation residuals
        are scaled by `orientation_weight` m/rad) is found from q0 and a few
        restarts.
        """
        target = np.asarray(target, float)
        lo, hi = self.lower + margin, self.upper - margin
        if yaw is not None:
            c_yaw, s_yaw = np.cos(yaw), np.sin(yaw)

        def residual(q):
            c = self.chain(q)
            res = [c.tcp - target]
            x = c.tcp_rotation[:, 0]
            if level:
                res.append([orientation_weight * x[2]])
            if yaw is not None:
                lateral = -s_yaw * x[0] + c_yaw * x[1]          # component off the heading
                backward = min(0.0, c_yaw * x[0] + s_yaw * x[1])  # pointing backwards
                res.append([orientation_weight * lateral, orientation_weight * backward])
            return np.concatenate(res)

        def jac(q):
            # Numerical is fine (5 DOF, few iterations); keeps residual and jac consistent.
            return _numjac(residual, q)

        rng = np.random.default_rng(seed)
        starts = [np.clip(np.zeros(self.n) if q0 is None else np.asarray(q0, float), lo, hi)]
        if q0 is not None:
            starts.append(np.clip(np.zeros(self.n), lo, hi))
        starts += [rng.uniform(lo, hi) for _ in range(restarts)]
        best_q, best = starts[0], np.inf
        for start in starts:
            sol = least_squares(residual, start, jac=jac, bounds=(lo, hi), xtol=1e-12,
                                ftol=1e-12, gtol=1e-12, max_nfev=200)
            err = float(np.linalg.norm(sol.fun))
            if err < best:
                best, best_q = err, sol.x
            if best <= tol:
                break
        if best > tol:
            what = "position" + (", level" if level else "") + (f", yaw {yaw:.3f} rad" if yaw is not None else "")
            raise IKError(
                f"IK: target {np.round(target, 4).tolist()} ({what}) unreachable within the joint "
                f"limits: best residual {best:.4g} (> tol {tol:g})", best, best_q)
        return best_q

    # ---------------------------------------------------- opening configuration
    def opening_configuration(self, knob_height: float, q1: float = 0.0, q5: float = 0.0):
        """The paper's door-opening configuration (Fig. 2, eq. 24-25), generalised.

        sin q2 = (h - shoulder_height) / l2, q3 = -q2 (forearm level at h),
        q4 = 0 (J5 vertical).  Returns (q, d15) with d15 = l2 cos q2 + l3, the
        horizontal distance from J1's axis to J4/J5's.
        """
        l2 = float(np.linalg.norm(self.offsets[2]))
        l3 = float(np.linalg.norm(self.offsets[3]))
        s = (knob_height - self.robot.shoulder_height) / l2
        if not -1.0 <= s <= 1.0:
            raise ConfigurationError(
                f"knob height {knob_height:.3f} m is out of the arm's reach: needs sin q2 = {s:.3f}")
        q2 = float(np.arcsin(s))
        q = np.array([q1, q2, -q2, 0.0, q5])
        bad = [f"J{i + 1}={q[i]:.3f} not in [{self.lower[i]:.2f}, {self.upper[i]:.2f}]"
               for i in range(self.n) if not self.lower[i] <= q[i] <= self.upper[i]]
        if bad:
            raise ConfigurationError(f"opening configuration for h={knob_height:.3f} m violates limits: "
                                     + ", ".join(bad))
        return q, l2 * np.cos(q2) + l3


def _numjac(fun, x, h: float = 1e-7) -> np.ndarray:
    f0 = fun(x)
    J = np.empty((f0.size, x.size))
    for i in range(x.size):
        dx = np.zeros_like(x)
        dx[i] = h
        J[:, i] = (fun(x + dx) - fun(x - dx)) / (2 * h)
    return J
