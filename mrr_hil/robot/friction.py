"""Joint friction: the model (eq. 2), passive compensation (eq. 32), identification.

Eq. 2:   f_d = B qdot + (f_c + f_s exp(-f_tau qdot^2)) sgn(qdot),  B = b_m gamma.
f_d sits on the left of eq. 1 (M qdd + ... + f_d = tau): it is the torque the
actuator must supply to overcome friction, so the friction torque *acting on*
the joint is -f_d and compensating it means feeding +f_d forward.  (Eq. 32 as
printed, tau = -f_m ... - B qdot, would double the friction under eq. 1's own
sign convention.)

Near zero velocity the sign function is replaced by a smooth one,
sgn_eps(v) = tanh(v / v_eps) after an optional deadband, so encoder noise on
a joint at rest produces no chattering feed-forward: with 19-bit encoders at
500 Hz one count per period is ~6e-3 rad/s, so v_eps ~ 0.02 rad/s.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from mrr_hil.robot.robot_description import RobotDescription



@dataclass(frozen=True, slots=True)
class FrictionParams:
    """Eq. 2 parameters per joint (arrays), B joint-side (b_m * gamma)."""

    viscous: np.ndarray
    f_c: np.ndarray
    f_s: np.ndarray
    f_tau: np.ndarray

    @classmethod
    def from_robot(cls, robot: RobotDescription) -> "FrictionParams":
        return cls(robot.viscous, robot.array("f_c"), robot.array("f_s"), robot.array("f_tau"))

    def scaled(self, viscous=1.0, f_c=1.0, f_s=1.0, f_tau=1.0) -> "FrictionParams":
        return FrictionParams(self.viscous * viscous, self.f_c * f_c, self.f_s * f_s, self.f_tau * f_tau)


def smooth_sign(v, v_eps: float | np.ndarray = 0.0, deadband: float | np.ndarray = 0.0):
    """sgn(v) (eq. 3) when v_eps == 0; else tanh((|v| - deadband)+ / v_eps) * sgn(v)."""
    v = np.asarray(v, float)
    if np.isscalar(v_eps) and np.isscalar(deadband):   # the loop's fast path
        if v_eps == 0 and deadband == 0:
            return np.sign(v)
        if deadband == 0:
            return np.tanh(v / v_eps)
        if v_eps > 0:
            return np.tanh(np.maximum(np.abs(v) - deadband, 0.0) / v_eps) * np.sign(v)
        return (np.abs(v) > deadband) * np.sign(v)
    v_eps = np.broadcast_to(np.asarray(v_eps, float), v.shape)
    mag = np.maximum(np.abs(v) - deadband, 0.0)
    safe = np.where(v_eps > 0, v_eps, 1.0)
    s = np.where(v_eps > 0, np.tanh(mag / safe), (mag > 0).astype(float))
    return s * np.sign(v)


def friction_torque(qd, p: FrictionParams, v_eps=0.0):
    """f_d of eq. 2 (what the actuator must supply against friction)."""
    qd = np.asarray(qd, float)
    return p.viscous * qd + (p.f_c + p.f_s * np.exp(-p.f_tau * qd**2)) * smooth_sign(qd, v_eps)


def passive_torque(qd, p: FrictionParams, kappa_c=0.8, kappa_s=0.8, kappa_b=0.8, v_eps=0.02,
                   deadband=0.0):
    """Passive-mode feed-forward (eq. 32, sign-corrected, generalised).

        tau = (kappa_c f_c + f_m exp(-f_tau qdot^2)) sgn_eps(qdot) + kappa_b B qdot,
        f_m = kappa_s f_s  (< f_s as eq. 32 requires).

    kappa_c = 0, kappa_b = 1 is eq. 32 exactly.  Every kappa < 1 keeps the
    compensation under the friction it cancels, so the joint never
    self-accelerates (kappa_b > 1 would be negative damping) and comes to rest
    when the pushing stops.
    """
    qd = np.asarray(qd, float)
    f_m = kappa_s * p.f_s
    return (kappa_c * p.f_c + f_m * np.exp(-p.f_tau * qd**2)) * smooth_sign(qd, v_eps, deadband) \
        + kappa_b * p.viscous * qd


def passive_trend_torque(qd, external, p: FrictionParams, kappa_c=0.8, kappa_s=0.8, v_eps=0.02, gain=1.0):
    """The "motion trend" of a passive joint at rest, from its torque sensor.

    eq. 32 compensates friction in the direction of the joint's velocity, so a
    joint at rest gets none and the pushing body (the door, through the grasp)
    must break it away: (f_c + f_s) / lever of force. A module with a joint
    torque sensor knows which way it is pushed before it moves: `external` is
    the torque the link receives from outside (gravity removed). Near rest
    this adds `gain` times that torque, saturated at the compensated friction
    level, fading out as the velocity takes over as the trend.  The joint then
    breaks away at an outside torque of (f_c + f_s) / (1 + gain) until the
    saturation takes over, and never by itself: the level stays below f_c + f_s,
    so the sensor's noise alone cannot move it.
    """
    qd = np.asarray(qd, float)
    level = kappa_c * p.f_c + kappa_s * p.f_s
    at_rest = 1.0 - np.abs(np.tanh(qd / v_eps))
    # np.minimum/np.maximum: the same values as np.clip, without its dispatch (~3 us on 5-vectors)
    return np.minimum(np.maximum(gain * np.asarray(external, float), -level), level) * at_rest


# ------------------------------------------------------------ plain floats (the control loop's path)
def np_maximum(a: float, b: float) -> float:
    """np.maximum for two floats, bit for bit: NaN propagates, a tie (+0.0 vs -0.0) gives b."""
    return a if a != a or a > b else b


def np_minimum(a: float, b: float) -> float:
    """np.minimum for two floats, bit for bit: NaN propagates, a tie gives b."""
    return a if a != a or a < b else b


class PassiveFloats:
    """`passive_torque` and `passive_trend_torque` for fixed parameters, joint by joint on plain floats:
    for five joints several times cheaper than numpy's per-call dispatch on 5-vectors, and the same
    bits (the same operations in the same order; tests/test_friction.py checks it).  The tanh of the
    smooth sign and the Stribeck term's exp stay in numpy (numpy's SIMD tanh and exp and libm's differ in
    the last digit: tanh everywhere, exp with AVX-512)."""

    def __init__(self, p: FrictionParams, kappa_c: float, kappa_s: float, kappa_b: float, v_eps: float,
                 deadband: float, n: int):
        def per_joint(x):
            return np.broadcast_to(np.asarray(x, float), (n,)).tolist()

        self.v_eps, self.deadband = v_eps, deadband
        self._c = list(zip(per_joint(kappa_c * p.f_c), per_joint(kappa_s * p.f_s),
                           per_joint(-np.asarray(p.f_tau, float)), per_joint(kappa_b * p.viscous)))
        self._level = per_joint(kappa_c * p.f_c + kappa_s * p.f_s)

    def torque(self, qd: np.ndarray) -> list[float]:
        """passive_torque(qd, p, kappa_c, kappa_s, kappa_b, v_eps, deadband)."""
        s = smooth_sign(qd, self.v_eps, self.deadband).tolist()
        qdl = qd.tolist()
        # numpy's exp, not math.exp: with AVX-512 numpy's SIMD exp differs from libm's in the last digit
        # for ~5 % of arguments, and these floats must be the vector formula's bits on every CPU
        rho = np.exp(np.array([neg_ftau * (v * v) for (_, _, neg_ftau, _), v in zip(self._c, qdl)])).tolist()
        return [(kc_fc + f_m * r) * sj + kb_b * v      # f_tau >= 0: no overflow
                for (kc_fc, f_m, _, kb_b), v, sj, r in zip(self._c, qdl, s, rho)]

    def at_rest(self, qd: np.ndarray) -> list[float]:
        """1 - |tanh(qd / v_eps)| per joint: how far each joint is from moving, for trend and anticipation."""
        return [1.0 - abs(t) for t in np.tanh(qd / self.v_eps).tolist()]

    def trend(self, qd: np.ndarray, external: list[float], gain: float, at_rest: list[float] | None = None) -> list[float]:
        """passive_trend_torque(qd, external, p, kappa_c, kappa_s, v_eps, gain); at_rest: self.at_rest(qd)."""
        rest = self.at_rest(qd) if at_rest is None else at_rest
        return [np_minimum(np_maximum(gain * x, -lvl), lvl) * r for x, lvl, r in zip(external, self._level, rest)]

    def anticipation(self, forecast: list[float], share: float, at_rest: list[float]) -> list[float]:
        """`share` of the compensated friction level in the forecast rate's direction (its smooth sign),
        fading out as the joint's own velocity takes over (at_rest: self.at_rest(qd)): below the
        breakaway level, so a wrong forecast alone cannot move the joint."""
        ahead = np.tanh(np.asarray(forecast, float) / self.v_eps).tolist()
        return [share * lvl * a * r for lvl, a, r in zip(self._level, ahead, at_rest)]


# ------------------------------------------------------------ identification
@dataclass(frozen=True, slots=True)
class FrictionFit:
    viscous: float           # B = b_m gamma, N m s/rad at the joint
    b_m: float               # motor side, B / gamma (nan if no gamma was given)
    f_c: float
    f_s: float
    f_tau: float
    rms: float               # N m, fit residual
    std: dict[str, float]    # 1-sigma parameter std (from the Jacobian at the optimum)
    n: int

    def as_params(self) -> tuple[float, float, float, float]:
        return self.viscous, self.f_c, self.f_s, self.f_tau


def _model(x, v):
    B, fc, fs, ft = x
    return B * v + (fc + fs * np.exp(-ft * v**2)) * np.sign(v)


def fit_friction(velocities, torques, gear_ratio: float | None = None,
                 f_tau_max: float = 1e4) -> FrictionFit:
    """Fit eq. 2 to (steady velocity, mean torque) pairs from constant-velocity sweeps.

    Needs both directions and several speeds, including low ones where the
    Stribeck term lives.  Bounded least squares (all parameters >= 0), several
    starts for the exponential's rate; std from (J^T J)^-1 s^2.
    """
    v = np.asarray(velocities, float).ravel()
    tau = np.asarray(torques, float).ravel()
    if v.size != tau.size:
        raise ValueError(f"{v.size} velocities vs {tau.size} torques")
    if v.size < 6 or not (np.any(v > 0) and np.any(v < 0)):
        raise ValueError("friction fit needs at least 6 points and both directions of motion")
    if np.any(v == 0):
        raise ValueError("friction fit: zero velocity points carry no sign information; drop them")
    # Initial guess from the fastest points: tau ~ B v + f_c sgn v there.
    fast = np.abs(v) >= np.quantile(np.abs(v), 0.5)
    A = np.column_stack([v[fast], np.sign(v[fast])])
    (B0, fc0), *_ = np.linalg.lstsq(A, tau[fast], rcond=None)
    B0, fc0 = max(B0, 0.0), max(fc0, 0.0)
    slow = ~fast
    fs0 = max(float(np.mean(np.abs(tau[slow]) - B0 * np.abs(v[slow]) - fc0)) if slow.any() else 0.0, 0.0)
    vmin = max(np.min(np.abs(v)), 1e-3)
    lo, hi = [0.0, 0.0, 0.0, 0.0], [np.inf, np.inf, np.inf, f_tau_max]
    best = None
    for ft0 in np.geomspace(0.1 / np.max(np.abs(v))**2, min(f_tau_max, 3.0 / vmin**2), 7):
        x0 = np.clip([B0, fc0, fs0 + 1e-3, ft0], lo, [h if np.isfinite(h) else 1e9 for h in hi])
        sol = least_squares(lambda x: _model(x, v) - tau, x0, bounds=(lo, hi), x_scale="jac")
        if best is None or sol.cost < best.cost:
            best = sol
    x = best.x
    res = best.fun
    dof = max(v.size - 4, 1)
    s2 = float(res @ res) / dof
    J = best.jac
    try:
        cov = np.linalg.pinv(J.T @ J) * s2
        std = np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        std = np.full(4, np.nan)
    names = ("viscous", "f_c", "f_s", "f_tau")
    return FrictionFit(float(x[0]), float(x[0] / gear_ratio) if gear_ratio else float("nan"),
                       float(x[1]), float(x[2]), float(x[3]), float(np.sqrt(np.mean(res**2))),
                       {k: float(s) for k, s in zip(names, std)}, int(v.size))
