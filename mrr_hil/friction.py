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

import asyncio
from dataclasses import dataclass
from typing import Awaitable, Callable, Sequence

import numpy as np
from scipy.optimize import least_squares

from firmware_interface.types import JointCommand, Mode
from mrr_hil.hardware import HardwareCommands
from mrr_hil.robot_description import RobotDescription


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
    return np.clip(gain * np.asarray(external, float), -level, level) * at_rest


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


# --------------------------------------------------------------- the sweep
@dataclass(frozen=True, slots=True)
class SweepResult:
    joint: int
    velocities: np.ndarray   # steady mean velocity per segment
    torques: np.ndarray      # mean friction torque (command minus nominal gravity) per segment
    samples: np.ndarray      # samples averaged per segment

    def fit(self, gear_ratio: float | None = None) -> FrictionFit:
        return fit_friction(self.velocities, self.torques, gear_ratio)


class SweepError(RuntimeError):
    pass


async def friction_sweep(hw, robot: RobotDescription, joint: int, speeds: Sequence[float], *,
                         dynamics=None, rate_hz: float = 500.0, settle_s: float = 0.6,
                         window_s: float = 1.5, kv: float | None = None, ki: float | None = None,
                         hold_kp: Sequence[float] | None = None, hold_kd: Sequence[float] | None = None,
                         margin: float = 0.15, ack_timeout_s: float = 1.0,
                         pace: Callable[[float], Awaitable[None]] | None = None) -> SweepResult:
    """Constant-velocity friction sweep of one joint through a HardwareInterface.

    Every joint is switched to ACTIVE (waiting for the acknowledgements); the
    others hold their angle by PD (+ nominal gravity if `dynamics` is given).
    For each speed the swept joint runs a PI velocity loop at +speed across a
    stretch of its range and then at -speed back; once the velocity has
    settled, the torque command minus nominal gravity is averaged.  Give
    `dynamics` (an ArmDynamics) for joints that carry gravity load (J2-J4).
    `pace(period)` is awaited once per cycle (default asyncio.sleep): a
    lockstep hardware may await its plant in read() and pass a no-op.
    Returns the (velocity, torque) pairs for fit_friction.
    """
    n = robot.n
    dt = 1.0 / rate_hz
    pace = pace or asyncio.sleep
    spec = robot.joints[joint]
    inertia = spec.armature + 0.2
    kv = kv if kv is not None else 40.0 * inertia
    ki = ki if ki is not None else 400.0 * inertia
    hold_kp = np.asarray(hold_kp if hold_kp is not None else [600, 1200, 600, 120, 120], float)
    hold_kd = np.asarray(hold_kd if hold_kd is not None else [30, 50, 25, 4, 4], float)
    max_tau = robot.array("max_torque")

    async def read_q():
        st = await hw.read()
        if any(j.feedback is None for j in st.joints):
            raise SweepError("sweep: a joint has no feedback")
        q = np.array([j.feedback.position for j in st.joints])
        qd = np.array([j.feedback.velocity for j in st.joints])
        return st, q, qd

    st, q, qd = await read_q()
    hold = q.copy()

    def grav(qq):
        return dynamics.gravity(qq) if dynamics is not None else np.zeros(n)

    async def send(tau_joint: float | None, setpoint):
        nonlocal st, q, qd
        tau = grav(q) - hold_kp * (q - setpoint) - hold_kd * qd
        if tau_joint is not None:
            tau[joint] = tau_joint
        tau = np.clip(tau, -max_tau, max_tau)
        await hw.write(HardwareCommands([JointCommand(Mode.ACTIVE, float(t)) for t in tau]))
        await pace(dt)
        st, q, qd = await read_q()

    # Switch everything to ACTIVE (host-side control), wait for the acks while holding.
    for i in range(n):
        if st.joints[i].status is None or st.joints[i].status.mode != Mode.ACTIVE:
            await hw.request_mode(i, Mode.ACTIVE)
    t = 0.0
    while any(j.status is None or j.status.mode != Mode.ACTIVE for j in st.joints):
        modes = [None if j.status is None else j.status.mode for j in st.joints]
        await hw.write(HardwareCommands([JointCommand(m if m is not None else Mode.DISABLED, 0.0)
                                          for m in modes]))
        await pace(dt)
        st, q, qd = await read_q()
        t += dt
        if t > ack_timeout_s:
            raise SweepError(f"sweep: joints did not acknowledge ACTIVE within {ack_timeout_s} s: {modes}")
    hold = q.copy()

    lo, hi = spec.lower + margin, spec.upper - margin
    centre = 0.5 * (lo + hi)
    vs, taus, counts = [], [], []
    for speed in speeds:
        speed = abs(float(speed))
        span = min(speed * (settle_s + window_s) + speed**2 / 2.0, hi - lo)
        start, end = centre - span / 2, centre + span / 2
        # Move to the start with the hold PD on a ramped setpoint.
        target = hold.copy()
        t = 0.0
        while abs(q[joint] - start) > 0.01 or abs(qd[joint]) > 0.05:
            t += dt
            if t > 4.0 + 2.0 * (hi - lo):
                raise SweepError(f"sweep J{joint + 1}: could not reach the start angle {start:.3f} rad "
                                 f"(at {q[joint]:.3f})")
            step = np.clip(start - target[joint], -0.5 * dt, 0.5 * dt)
            target[joint] += step
            await send(None, target)
        for direction in (+1.0, -1.0):
            v_ref = direction * speed
            integ, t = 0.0, 0.0
            acc_tau, acc_v, k = 0.0, 0.0, 0
            goal = end if direction > 0 else start
            while (goal - q[joint]) * direction > 0 and t < settle_s + window_s + 5.0:
                err = v_ref - qd[joint]
                integ = np.clip(integ + err * dt, -max_tau[joint] / ki, max_tau[joint] / ki)
                g = grav(q)[joint]
                tau_j = g + kv * err + ki * integ
                if t >= settle_s and abs(err) < 0.1 * speed + 0.01:
                    acc_tau += tau_j - g
                    acc_v += qd[joint]
                    k += 1
                await send(tau_j, hold)
                t += dt
            if k < 10:
                raise SweepError(f"sweep J{joint + 1} at {v_ref:+.3f} rad/s: velocity never settled "
                                 f"({k} steady samples); widen the range or lower the speed")
            vs.append(acc_v / k)
            taus.append(acc_tau / k)
            counts.append(k)
        hold[joint] = q[joint]
    return SweepResult(joint, np.array(vs), np.array(taus), np.array(counts))
