"""One law object per host mode: the torques that mode's joints get this cycle, and the state it keeps.

The control loop asks each law for the joints in its mode (a boolean mask) and nothing else: the
active law owns its friction adaptation (eq. 41), the passive law the torque trend's low-passed
outside torque, the hold law (post-active, and the safe stop's hold) is stateless.  Each law returns
a full-length vector; only the rows of its mask are meaningful.  The equations are in
mrr_hil.control.control_laws and mrr_hil.robot.friction; docs/control.md says why each is as it is.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from mrr_hil.control.config import PassiveConfig
from mrr_hil.control.control_laws import ActiveAdaptiveLaw
from mrr_hil.robot.dynamics import ArmDynamics
from mrr_hil.robot.friction import FrictionParams, PassiveFloats


class ActiveLaw:
    """Active mode (eq. 35-41): trajectory tracking with the adaptive friction model."""

    def __init__(self, adaptive: ActiveAdaptiveLaw, dynamics: ArmDynamics, period: float):
        self.adaptive = adaptive
        self.dyn = dynamics
        self.period = period

    @property
    def estimates(self) -> FrictionParams:
        return self.adaptive.estimates

    def torques(self, mask: Sequence[bool], q: np.ndarray, qd: np.ndarray, q_ref: np.ndarray, qd_ref: np.ndarray,
                qdd_ref: np.ndarray, gravity: list[float], tau_s: np.ndarray,
                constraint_torque: np.ndarray | None) -> list[float]:
        """The active joints' torques (0.0 for the others), as plain floats (ActiveAdaptiveLaw.evaluate)."""
        dyn = self.dyn
        qdl = qd.tolist()
        tau = self.adaptive.evaluate(
            q.tolist(), qd, q_ref.tolist(), qd_ref.tolist(), qdd_ref.tolist(), dyn.mass_matrix(q),
            lambda u: dyn.coriolis_times_floats(q, qdl, u), gravity, self.period, active=mask,
            tau_s=tau_s.tolist(), constraint_torque=None if constraint_torque is None else constraint_torque.tolist())[0]
        return tau


class HoldLaw:
    """Post-active mode (eq. 33-34), and the safe stop's hold: a PD to the held angle, gravity fed forward
    when configured, and always in a safe stop (a braked or tripped joint must not sag while it is held).

    Joint by joint on plain floats (five joints are cheaper in Python than in numpy's dispatch): the
    operations of control_laws.post_active_law in its order, so the same bits (tests/test_control_laws.py)."""

    def __init__(self, kp, kd, max_torque: np.ndarray, gravity_ff: bool):
        self.kp = np.asarray(kp, float)
        self.kd = np.asarray(kd, float)
        self.max_torque = max_torque
        self.gravity_ff = gravity_ff
        n = len(max_torque)
        self._c = list(zip(_per_joint(-self.kp, n), _per_joint(self.kd, n), _per_joint(max_torque, n)))

    def torques(self, q: np.ndarray, qd: np.ndarray, q_hold: np.ndarray, gravity: list[float],
                safe: bool) -> list[float]:
        ff = self.gravity_ff or safe
        out = []
        for (neg_kp, kd, tmax), qj, vj, hj, gj in zip(self._c, q.tolist(), qd.tolist(), q_hold.tolist(), gravity):
            t = neg_kp * (qj - hj) - kd * (vj - 0.0)
            if ff:
                t = t + gj
            out.append(_clip(t, tmax))
        return out


@dataclass(frozen=True, slots=True)
class PassiveRates:
    """The rates (rad/s, per joint) a task forecasts for the passive joints; `sensorless_only`: for the
    joints whose module has no link-side torque sensor only (the others have their torque trend)."""

    rates: list[float]
    sensorless_only: bool = False


class PassiveLaw:
    """Passive mode (eq. 32) with the torque trend of a joint at rest (mrr_hil.robot.friction.passive_trend_torque).

    The trend reads the torque sensor: what pushes the link is g minus the transmitted torque.  Filtered
    (first order, `trend_filter_s`): times trend_gain, the sensor's noise alone would swing the drive by
    most of the friction level from one cycle to the next, and the grasp feels it.  The filter starts
    afresh (at the present reading) for a joint that was not passive in the cycle before.

    Joint by joint on plain floats (mrr_hil.robot.friction.PassiveFloats): the same bits as the
    vector formulas, without numpy's per-call dispatch on 5-vectors.

    `torque_sensors`: per joint, whether its module's torque is a link-side sensor's.  One that reports
    its motor current instead (MIT, ODrive) reads back the drive's own torque, not what pushes the
    link: fed back as a trend it would chase itself, so such a joint gets no trend."""

    def __init__(self, friction: FrictionParams, cfg: PassiveConfig, max_torque: np.ndarray, period: float,
                 torque_sensors: Sequence[bool] | None = None):
        self.friction = friction
        self.cfg = cfg
        self.max_torque = max_torque
        self._alpha = period / (cfg.trend_filter_s + period)
        n = len(max_torque)
        self._model = PassiveFloats(friction, cfg.kappa_c, cfg.kappa_s, cfg.kappa_b, cfg.v_eps, cfg.deadband, n)
        self._tmax = _per_joint(max_torque, n)
        self._outside = [0.0] * n         # low-passed outside torque (g - tau_s) of the passive joints
        self._was_passive = [False] * n
        sensors = (True,) * n if torque_sensors is None else tuple(bool(x) for x in torque_sensors)
        self._no_sensor = None if all(sensors) else tuple(not x for x in sensors)

    def idle(self) -> None:
        """No joint is passive this cycle: every filter starts afresh when one becomes passive."""
        self._was_passive = [False] * len(self._was_passive)

    def torques(self, mask: Sequence[bool], qd: np.ndarray, gravity: list[float], tau_s: np.ndarray,
                forecast: "PassiveRates | None" = None) -> list[float]:
        """forecast: the rates a task expects of the passive joints (ControlLoop.expect_passive_rates)."""
        pc = self.cfg
        tau = [_clip(t, tmax) for t, tmax in zip(self._model.torque(qd), self._tmax)]     # passive_law
        anticipate = forecast is not None and pc.anticipation > 0.0
        at_rest = self._model.at_rest(qd) if anticipate or pc.torque_trend else None
        if anticipate:
            ahead = self._model.anticipation(forecast.rates, pc.anticipation, at_rest)
            if forecast.sensorless_only:
                sensorless = self._no_sensor or (False,) * len(ahead)
                ahead = [a if none else 0.0 for a, none in zip(ahead, sensorless)]
            tau = [t + a for t, a in zip(tau, ahead)]
        if pc.torque_trend:
            alpha = self._alpha
            self._outside = [prev + alpha * ((g - ts) - prev) if was else g - ts
                             for prev, was, g, ts in zip(self._outside, self._was_passive, gravity, tau_s.tolist())]
            self._was_passive = list(mask)
            trend = self._model.trend(qd, self._outside, pc.trend_gain, at_rest)
            if self._no_sensor is not None:
                trend = [0.0 if none else tr for tr, none in zip(trend, self._no_sensor)]
            tau = [t + tr for t, tr in zip(tau, trend)]
        if pc.gravity_ff:
            tau = [t + g for t, g in zip(tau, gravity)]
        return [_clip(t, tmax) for t, tmax in zip(tau, self._tmax)]


def _per_joint(x, n: int) -> list[float]:
    return np.broadcast_to(np.asarray(x, float), (n,)).tolist()


def _clip(t: float, tmax: float) -> float:
    """control_laws.clip_torque for one joint (tmax > 0; NaN passes, as through np.minimum/np.maximum)."""
    return -tmax if t < -tmax else tmax if t > tmax else t
