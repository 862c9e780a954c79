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
from typing import Callable, Sequence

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


def _per_joint(x, n: int) -> list[float]:
    return np.broadcast_to(np.asarray(x, float), (n,)).tolist()


def _clip_like_numpy(x: float, lo: float, hi: float) -> float:
    """np.clip(x, lo, hi) for one float, bit for bit: NaN passes, and max/min keep the bound on a tie
    (so np.clip(-0.0, 0.0, hi) is +0.0, as numpy's (a > b ? a : b) gives)."""
    if not (x != x or x > lo):
        x = lo
    if not (x != x or x < hi):
        x = hi
    return x


class ActiveAdaptiveLaw:
    """Eq. 39: tau = tau_0 + D(qdot) u_p + Gamma^-1 tau_s - J_c^T lambda_d - K_r r.

    `u_p` (n x 4) integrates -k D^T r (eq. 41) for the joints told to adapt;
    the joint-wise structure of D makes the regressor block-diagonal, so each
    joint adapts its own 4 friction parameters.  `estimates` gives
    nominal + u_p, the current friction estimate.

    The law is evaluated joint by joint on plain Python floats (`evaluate`): for five joints that
    is several times cheaper than numpy's per-call dispatch on 5-vectors (~1-2 us a call, ~35 calls),
    and it gives the same bits as the vectorised formula (same elementwise operations in the same
    order; tests/test_control_laws.py checks it against that formula).  Only the tanh of the
    smooth sign (numpy's SIMD tanh differs from math.tanh in the last digit) and M(q) udot (BLAS
    summation order) stay in numpy.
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
        # The per-joint constants as floats, once (the gains are frozen, the nominal model too).
        self._consts = list(zip(
            _per_joint(self.lam, n), _per_joint(-self.k_r, n), _per_joint(self.max_torque, n),
            _per_joint(self.gamma_inv, n), _per_joint(nominal.viscous, n), _per_joint(nominal.f_c, n),
            _per_joint(nominal.f_s, n), _per_joint(-np.asarray(nominal.f_tau, float), n),
            _per_joint(-np.asarray(nominal.f_s, float), n)))
        self._k4 = np.broadcast_to(self.k, (4,)).tolist()
        # smooth_sign(qd, v_eps) with a scalar v_eps > 0 (and no deadband) is np.tanh(qd / v_eps): that
        # branch taken directly each cycle, without the function's scalar tests.
        v_eps = gains.v_eps
        self._tanh_scale = v_eps if np.isscalar(v_eps) and v_eps != 0 else None
        self._lo_rows = self._lo.tolist()
        self._hi_rows = self._hi.tolist()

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
        n = self.lam.size
        terms = self.evaluate(
            _per_joint(q, n), np.asarray(qd, float), _per_joint(q_d, n), _per_joint(qd_d, n),
            _per_joint(qdd_d, n), M, lambda u: _per_joint(coriolis_times(np.array(u)), n),
            _per_joint(gravity, n), dt, None if active is None else np.asarray(active, bool).tolist(),
            None if tau_s is None else _per_joint(tau_s, n),
            None if constraint_torque is None else _per_joint(constraint_torque, n), adapt)
        tau, tau0, adaptive, feedback, e, r, saturated = terms
        return ActiveTerms(np.array(tau), np.array(tau0), np.array(adaptive), np.array(feedback),
                           np.array(e), np.array(r), np.array(saturated, bool))

    def evaluate(self, q: list[float], qd: np.ndarray, q_d: list[float], qd_d: list[float], qdd_d: list[float],
                 M: np.ndarray, coriolis_times: Callable[[list[float]], Sequence[float]], gravity: list[float],
                 dt: float, active: Sequence[bool] | None = None, tau_s: Sequence[float] | None = None,
                 constraint_torque: Sequence[float] | None = None, adapt: bool | None = None) -> tuple[list, ...]:
        """`compute` on plain floats (the loop's path): lists in (qd also as an array, for the smooth
        sign), and lists out: (tau, tau0, adaptive, feedback, e, r, saturated).  coriolis_times takes
        and returns a list.  Inactive rows of tau are 0.0."""
        n = len(q)
        qdl = qd.tolist()
        if self._tanh_scale is not None:
            s = np.tanh(np.asarray(qd, float) / self._tanh_scale).tolist()
        else:
            s = smooth_sign(qd, self.gains.v_eps).tolist()
        e = [0.0] * n
        edot = [0.0] * n
        u = list(qdl)
        udot = [0.0] * n
        consts = self._consts
        for j in range(n):
            if active is None or active[j]:
                lam = consts[j][0]
                e[j] = ej = q[j] - q_d[j]
                edot[j] = edj = qdl[j] - qd_d[j]
                u[j] = qd_d[j] - lam * ej                        # eq. 35 (corrected)
                udot[j] = qdd_d[j] - lam * edj
        Mu = M.dot(np.array(udot)).tolist()      # = M @ udot bit for bit (the same gemv), ~2 us cheaper
        cu = coriolis_times(u)
        up = self.u_p.tolist()
        use_sensor = self.gains.use_torque_sensor and tau_s is not None
        tau = [0.0] * n
        tau0 = [0.0] * n
        adaptive = [0.0] * n
        feedback = [0.0] * n
        r = [0.0] * n
        saturated = [False] * n
        rows = []                                                # D of eq. 37, one row per joint
        # numpy's exp (the vector formula's bits on every CPU: with AVX-512 libm's exp differs in the last
        # digit); f_tau >= 0 (validated): no overflow
        rhos = np.exp(np.array([consts[j][7] * qdl[j] * qdl[j] for j in range(n)])).tolist()
        for j in range(n):
            lam, neg_kr, tmax, g_inv, visc, f_c, f_s, neg_ftau, neg_fs = consts[j]
            v = qdl[j]
            sj = s[j]
            rj = r[j] = edot[j] + lam * e[j]                     # eq. 36
            rho = rhos[j]
            rs = rho * sj
            d = (v, sj, rs, neg_fs * v * v * rs)
            rows.append(d)
            t0 = tau0[j] = Mu[j] + cu[j] + gravity[j] + visc * v + f_c * sj + f_s * rs
            # numpy's row sum, term for term: it starts from 0.0 (so four -0.0 terms sum to +0.0)
            a = adaptive[j] = 0.0 + d[0] * up[j][0] + d[1] * up[j][1] + d[2] * up[j][2] + d[3] * up[j][3]
            fb = feedback[j] = neg_kr * rj
            t = t0 + a + fb
            if use_sensor:
                t = t + g_inv * tau_s[j]
            if constraint_torque is not None:
                t = t - constraint_torque[j]
            saturated[j] = abs(t) > tmax
            tau[j] = -tmax if t < -tmax else tmax if t > tmax else t   # clip_torque; NaN passes
        do_adapt = self.gains.adapt if adapt is None else adapt
        if do_adapt:
            self._adapt(rows, r, saturated, active, dt, up)
        if active is not None:
            tau = [t if a else 0.0 for t, a in zip(tau, active)]
        return tau, tau0, adaptive, feedback, e, r, saturated

    def _adapt(self, rows: list[tuple[float, ...]], r: list[float], saturated: list[bool],
               active: Sequence[bool] | None, dt: float, up: list[list[float]]) -> None:
        """Eq. 41 (explicit Euler), projected onto [lo, hi], for the active, unsaturated joints with
        |r| above the deadzone."""
        dz = self.gains.adapt_deadzone
        k4 = self._k4
        for j, d in enumerate(rows):
            if saturated[j] or not abs(r[j]) > dz or (active is not None and not active[j]):
                continue
            c = -dt * r[j]
            new = []
            for x, k, di, lo, hi in zip(up[j], k4, d, self._lo_rows[j], self._hi_rows[j]):
                x = x + c * k * di
                # _clip_like_numpy(x, lo, hi), inlined: four of them for each adapting joint, every cycle
                if not (x != x or x > lo):
                    x = lo
                if not (x != x or x < hi):
                    x = hi
                new.append(x)
            self.u_p[j] = new
