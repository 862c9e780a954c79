"""Nominal rigid-body dynamics of the arm (paper eq. 1) and the grasp constraint (eq. 4-15).

M(q), C(q, qdot) qdot and g(q) come from MuJoCo evaluating the same body tree
as the plant (mrr_hil.robot.arm_mjcf.fixed_base_arm_xml): one description, no
hand-derived Lagrangian to drift from it.  M includes the reflected rotor
inertia (armature, I_m gamma^2).  Friction is not in the model (eq. 2 lives in
mrr_hil.robot.friction).

C(q, qdot) u for a vector u != qdot (needed by eq. 40, C(q, qdot) u) uses the
polarisation identity: the Coriolis/centrifugal vector c(q, v) = C(q, v) v is
a quadratic form in v whose symmetric bilinear form is exactly the Christoffel
matrix product, so

    C(q, qdot) u = (c(q, qdot + u) - c(q, qdot - u)) / 4

with c evaluated by recursive Newton-Euler (mj_rne, gravity cancels in the
difference).  This C satisfies the skew-symmetry of Mdot - 2C used in the
paper's stability proof.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import mujoco
import numpy as np

from mrr_hil.robot.arm_mjcf import TCP_SITE, fixed_base_arm_xml
from mrr_hil.robot.kinematics import ArmKinematics
from mrr_hil.robot.robot_description import RobotDescription


class ArmDynamics:
    """M, C, g of the nominal arm model.  Not thread-safe (owns one MjData)."""

    def __init__(self, robot: RobotDescription, model: mujoco.MjModel | None = None):
        self.robot = robot
        self.model = model if model is not None else mujoco.MjModel.from_xml_string(fixed_base_arm_xml(robot))
        self.data = mujoco.MjData(self.model)
        self.n = self.model.nv
        self._site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, TCP_SITE)
        self._M = np.zeros((self.n, self.n))
        self._res = np.zeros(self.n)
        self._q_key: bytes | None = None
        self._crb_done = False
        self._zero = np.zeros(self.n)

    # --------------------------------------------------------------- internals
    def _set_q(self, q) -> None:
        q = np.asarray(q, float)
        key = q.tobytes()
        if key == self._q_key:
            return
        m, d = self.model, self.data
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        self._q_key = key
        self._crb_done = False

    def _rne(self, qd) -> np.ndarray:
        self.data.qvel[:] = qd
        mujoco.mj_comVel(self.model, self.data)
        mujoco.mj_rne(self.model, self.data, 0, self._res)
        return self._res.copy()

    # ------------------------------------------------------------------ public
    def mass_matrix(self, q) -> np.ndarray:
        self._set_q(q)
        if not self._crb_done:
            mujoco.mj_crb(self.model, self.data)
            mujoco.mj_fullM(self.model, self.data, self._M)
            self._crb_done = True
        return self._M.copy()

    def bias(self, q, qd) -> np.ndarray:
        """C(q, qdot) qdot + g(q)."""
        self._set_q(q)
        return self._rne(qd)

    def gravity(self, q) -> np.ndarray:
        self._set_q(q)
        return self._rne(self._zero)

    def coriolis(self, q, qd) -> np.ndarray:
        """C(q, qdot) qdot."""
        self._set_q(q)
        return self._rne(qd) - self._rne(np.zeros(self.n))

    def coriolis_times(self, q, qd, u) -> np.ndarray:
        """C(q, qdot) u (Christoffel form) by polarisation."""
        return np.array(self.coriolis_times_floats(q, np.asarray(qd, float).tolist(), np.asarray(u, float).tolist()))

    def coriolis_times_floats(self, q, qd: list[float], u: list[float]) -> list[float]:
        """`coriolis_times` on plain floats (the control loop's path: five joints are cheaper in Python
        than in numpy's per-call dispatch; the same elementwise operations, so the same bits)."""
        self._set_q(q)
        m, d, res = self.model, self.data, self._res
        d.qvel[:] = [a + b for a, b in zip(qd, u)]
        mujoco.mj_comVel(m, d)
        mujoco.mj_rne(m, d, 0, res)
        plus = res.tolist()
        d.qvel[:] = [a - b for a, b in zip(qd, u)]
        mujoco.mj_comVel(m, d)
        mujoco.mj_rne(m, d, 0, res)
        return [0.25 * (a - b) for a, b in zip(plus, res.tolist())]

    def coriolis_matrix(self, q, qd) -> np.ndarray:
        """C(q, qdot) as an n x n matrix (Christoffel form)."""
        eye = np.eye(self.n)
        return np.column_stack([self.coriolis_times(q, qd, eye[:, j]) for j in range(self.n)])

    def inverse_dynamics(self, q, qd, qdd) -> np.ndarray:
        """M qdd + C qdot + g."""
        return self.mass_matrix(q) @ np.asarray(qdd, float) + self.bias(q, qd)

    def tcp_jacobian(self, q) -> np.ndarray:
        """6 x n (linear over angular), MuJoCo's mj_jacSite; cross-check for ArmKinematics."""
        self._set_q(q)
        jp = np.zeros((3, self.n))
        jr = np.zeros((3, self.n))
        mujoco.mj_jacSite(self.model, self.data, jp, jr, self._site)
        return np.vstack([jp, jr])

    def tcp_position(self, q) -> np.ndarray:
        self._set_q(q)
        return self.data.site_xpos[self._site].copy()


# ---------------------------------------------------------------- constraints
class ConstraintError(ValueError):
    pass


def point_constraint_jacobian(kin: ArmKinematics, q) -> np.ndarray:
    """TCP held at a fixed point: phi(q) = p_tcp(q) - p0, J_c = J_v (3 x n)."""
    return kin.jacobian(q)[:3]


def circle_constraint_jacobian(kin: ArmKinematics, q, center_xy) -> np.ndarray:
    """TCP on a horizontal circle about a vertical hinge through center_xy (O frame).

    phi(q) = [z(q) - h, |p_xy(q) - c| - r]: 2 constraints, J_c (2 x n) =
    [J_z; n_r^T J_xy] with n_r the horizontal radial unit vector.
    """
    c = kin.chain(q)
    Jv = kin.jacobian(q, c)[:3]
    radial = c.tcp[:2] - np.asarray(center_xy, float)
    nr = np.linalg.norm(radial)
    if nr < 1e-9:
        raise ConstraintError("TCP is on the hinge axis: the radial direction is undefined")
    return np.vstack([Jv[2], (radial / nr) @ Jv[:2]])


def choose_partition(Jc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pick (independent q^1, dependent q^2) index sets: q^2 = the m best-conditioned columns.

    Uses QR with column pivoting: the first m pivots give a well-conditioned,
    invertible J_c2 whenever J_c has full row rank.
    """
    import scipy.linalg

    m, n = Jc.shape
    _, R, piv = scipy.linalg.qr(Jc, pivoting=True, mode="economic")
    if m > n or abs(R[m - 1, m - 1]) < 1e-9 * max(1.0, abs(R[0, 0])):
        raise ConstraintError(f"J_c ({m}x{n}) is rank deficient: no partition with invertible J_c2")
    dep = np.sort(piv[:m])
    ind = np.array([i for i in range(n) if i not in set(dep.tolist())])
    return ind, dep


def constraint_L(Jc: np.ndarray, partition: tuple[Sequence[int], Sequence[int]] | None = None,
                 check: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """L(q) of eq. 9 in the original joint order: qdot = L qdot^1, L^T J_c^T = 0 (eq. 10).

    Returns (L (n x (n-m)), independent indices, dependent indices).
    """
    Jc = np.atleast_2d(np.asarray(Jc, float))
    m, n = Jc.shape
    ind, dep = choose_partition(Jc) if partition is None else (np.asarray(partition[0]), np.asarray(partition[1]))
    if len(ind) + len(dep) != n or len(dep) != m:
        raise ConstraintError(f"partition sizes {len(ind)}+{len(dep)} do not match J_c {m}x{n}")
    Jc1, Jc2 = Jc[:, ind], Jc[:, dep]
    cond = np.linalg.cond(Jc2)
    if not np.isfinite(cond) or cond > 1e10:
        raise ConstraintError(f"J_c2 for dependent joints {dep.tolist()} is singular (cond {cond:.3g})")
    L = np.zeros((n, n - m))
    L[ind, :] = np.eye(n - m)
    L[dep, :] = -np.linalg.solve(Jc2, Jc1)
    if check:
        err = np.abs(L.T @ Jc.T).max()
        if err > 1e-8 * max(1.0, np.abs(Jc).max()):
            raise ConstraintError(f"L^T J_c^T = 0 violated: max |.| = {err:.3g}")
    return L, ind, dep


@dataclass(frozen=True, slots=True)
class ReducedDynamics:
    """Eq. 12-15: M1 qdd1 + C1 qd1 + L^T f_d + Gamma1^-1 tau_s = L^T tau."""

    L: np.ndarray
    independent: np.ndarray
    dependent: np.ndarray
    M1: np.ndarray           # L^T M L                          (eq. 13)
    C1: np.ndarray           # L^T M Ldot + L^T C L             (eq. 14)
    Gamma1_inv: np.ndarray   # L^T Gamma^-1  (eq. 15 as it must read: the paper writes Gamma_1^-1 on both sides)


def reduced_dynamics(dyn: ArmDynamics, jc_fn: Callable[[np.ndarray], np.ndarray], q, qd,
                     partition=None, h: float = 1e-6) -> ReducedDynamics:
    """Reduced (constrained) dynamics at (q, qdot) for a constraint whose Jacobian is jc_fn(q).

    Ldot is taken by a central difference along qdot with the partition frozen.
    """
    q = np.asarray(q, float)
    qd = np.asarray(qd, float)
    L, ind, dep = constraint_L(jc_fn(q), partition)
    part = (ind, dep)
    Lp, _, _ = constraint_L(jc_fn(q + h * qd), part, check=False)
    Lm, _, _ = constraint_L(jc_fn(q - h * qd), part, check=False)
    Ldot = (Lp - Lm) / (2 * h)
    M = dyn.mass_matrix(q)
    C = dyn.coriolis_matrix(q, qd)
    gamma_inv = np.diag(1.0 / dyn.robot.array("gear_ratio"))
    return ReducedDynamics(L, ind, dep, L.T @ M @ L, L.T @ M @ Ldot + L.T @ C @ L, L.T @ gamma_inv)
