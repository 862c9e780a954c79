"""The joint control laws of paper section III.D, vectorised over joints (SI in, N m out).

- passive (eq. 32): mrr_hil.robot.friction.passive_torque, wrapped by `passive_law`;
- post-active (eq. 33-34): tau = -kp (q - q_hold) - kd (qdot - qdot_hold) [+ g(q)];
  the paper prints tau = kp e + kd edot with e = q - q_d: positive feedback;
- active (eq. 35-41): `ActiveAdaptiveLaw`.

Corrections to the paper (see docs/control.md): eq. 35 must read
u = qdot_d - Lambda e (a reference *velocity*: it is what r = qdot - u with
r = edot + Lambda e of eq. 36 implies); eq. 40 omits gravity (eq. 1 has no
g(q)) and is implemented as M(q) udot + C(q, qdot) u + g(q) + B_hat qdot +
(f_c_hat + f_s_hat rho) sgn(qdot); the adapted parameters are kept bounded by
projection of nominal + u_p onto [adapt_lo, adapt_hi] x nominal.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mrr_hil.control.config import ActiveGains, PassiveConfig
from mrr_hil.robot.friction import FrictionParams, passive_torque, smooth_sign


def clip_torque(tau, max_torque):
    # np.minimum/np.maximum: np.clip's dispatch costs ~3 us per call on 5-vectors.
    return np.minimum(np.maximum(tau, -max_torque), max_torque)


def passive_law(qd, params: FrictionParams, cfg: PassiveConfig, max_torque) -> np.ndarray:
    """Eq. 32 (sign-corrected, smooth sign) clipped to the module's max torque."""
    return clip_torque(passive_torque(qd, params, cfg.kappa_c, cfg.kappa_s, cfg.kappa_b,
                                      cfg.v_eps, cfg.deadband), max_torque)


def post_active_law(q, qd, q_hold, kp, kd, max_torque, gravity=None, qd_hold=0.0) -> np.ndarray:
    """Eq. 33-34 with the stable sign, plus optional gravity feed-forward."""
    e = np.asarray(q, float) - q_hold
    edot = np.asarray(qd, float) - qd_hold
    tau = -np.asarray(kp) * e - np.asarray(kd) * edot
    if gravity is not None:
        tau = tau + gravity
    return clip_torque(tau, max_torque)


def regressor(qd, nominal: FrictionParams, v_eps) -> np.ndarray:
    """D(qdot) of eq. 37, one row per joint: [qdot, s, rho s, -f_s_hat qdot^2 rho s], s = sgn_eps."""
    qd = np.asarray(qd, float)
    s = smooth_sign(qd, v_eps)
    rho = np.exp(-nominal.f_tau * qd**2)
    return np.column_stack([qd, s, rho * s, -nominal.f_s * qd**2 * rho * s])


@dataclass(slots=True)
class ActiveTerms:
    """The parts of one active-law evaluation (for logging and tests)."""

    tau: np.ndarray
    tau0: np.ndarray
    adaptive: np.ndarray
    feedback: np.ndarray
    e: np.ndarray
    r: np.ndarray
    saturated: np.ndarray


class ActiveAdaptiveLaw:
    """Eq. 39: tau = tau_0 + D(qdot) u_p + Gamma^-1 tau_s - J_c^T lambda_d - K_r r.

    `u_p` (n x 4) integrates -k D^T r (eq. 41) for the joints told to adapt;
    the joint-wise structure of D makes the regressor block-diagonal, so each
    joint adapts its own 4 friction parameters.  `estimates` gives
    nominal + u_p, the current friction estimate.
    """

    def __init__(self, nominal: FrictionParams, gains: ActiveGains, max_torque, gear_ratio):
        self.nominal = nominal
        self.gains = gains
        self.max_torque = np.asarray(max_torque, float)
        self.gamma_inv = 1.0 / np.asarray(gear_ratio, float)
        self.lam = np.asarray(gains.lambda_, float)
        self.k_r = np.asarray(gains.k_r, float)
        self.k = np.asarray(gains.adapt_gain, float)
        n = self.lam.size
        self.u_p = np.zeros((n, 4))
        nom = np.column_stack([nominal.viscous, nominal.f_c, nominal.f_s, nominal.f_tau])
        self._lo = (gains.adapt_lo - 1.0) * nom
        self._hi = (gains.adapt_hi - 1.0) * nom

    @property
    def estimates(self) -> FrictionParams:
        nom = np.column_stack([self.nominal.viscous, self.nominal.f_c, self.nominal.f_s, self.nominal.f_tau])
        est = nom + self.u_p
        return FrictionParams(est[:, 0], est[:, 1], est[:, 2], est[:, 3])

    def reset(self, joints=None) -> None:
        if joints is None:
            self.u_p[:] = 0.0
        else:
            self.u_p[np.asarray(joints)] = 0.0

    def compute(self, q, qd, q_d, qd_d, qdd_d, M, coriolis_times, gravity, dt: float,
                active=None, tau_s=None, constraint_torque=None, adapt: bool | None = None) -> ActiveTerms:
        """One evaluation; all vectors length n.

        M: M(q) (n x n); coriolis_times(u) -> C(q, qdot) u; gravity: g(q).
        active: boolean mask of the joints under this law (default all).  For
        the others u = qdot and udot = 0 (their motion is whatever it is), and
        only the active rows of tau are meaningful.  constraint_torque is
        J_c^T lambda_d (subtracted, eq. 39); tau_s the joint torque sensors.
        Adaptation (eq. 41, explicit Euler over dt) runs for active,
        unsaturated joints with |r| above the deadzone.
        """
        q = np.asarray(q, float)
        qd = np.asarray(qd, float)
        n = q.size
        lam = self.lam
        if active is None or np.all(active):
            active = None
            e = q - q_d
            edot = qd - qd_d
            u = qd_d - lam * e                                   # eq. 35 (corrected)
            udot = qdd_d - lam * edot
        else:
            active = np.asarray(active, bool)
            e = np.where(active, q - q_d, 0.0)
            edot = np.where(active, qd - qd_d, 0.0)
            u = np.where(active, qd_d - lam * e, qd)
            udot = np.where(active, qdd_d - lam * edot, 0.0)
        r = edot + lam * e                                       # eq. 36
        nom = self.nominal
        s = smooth_sign(qd, self.gains.v_eps)
        rho = np.exp(-nom.f_tau * qd * qd)
        rs = rho * s
        D = np.empty((n, 4))                                     # eq. 37, one row per joint
        D[:, 0] = qd
        D[:, 1] = s
        D[:, 2] = rs
        D[:, 3] = -nom.f_s * qd * qd * rs
        tau0 = M @ udot + coriolis_times(u) + gravity + nom.viscous * qd + nom.f_c * s + nom.f_s * rs
        adaptive = (D * self.u_p).sum(axis=1)
        feedback = -self.k_r * r
        tau = tau0 + adaptive + feedback
        if self.gains.use_torque_sensor and tau_s is not None:
            tau = tau + self.gamma_inv * np.asarray(tau_s, float)
        if constraint_torque is not None:
            tau = tau - np.asarray(constraint_torque, float)
        saturated = np.abs(tau) > self.max_torque
        tau = clip_torque(tau, self.max_torque)
        do_adapt = self.gains.adapt if adapt is None else adapt
        if do_adapt:
            mask = ~saturated & (np.abs(r) > self.gains.adapt_deadzone)
            if active is not None:
                mask &= active
            if mask.any():
                step = (-dt * r)[:, None] * self.k[None, :] * D            # eq. 41
                self.u_p[mask] = np.clip(self.u_p[mask] + step[mask], self._lo[mask], self._hi[mask])
        if active is not None:
            tau = np.where(active, tau, 0.0)
        return ActiveTerms(tau, tau0, adaptive, feedback, e, r, saturated)
