"""One law object per host mode: the torques that mode's joints get this cycle, and the state it keeps.

The control loop asks each law for the joints in its mode (a boolean mask) and nothing else: the
active law owns its friction adaptation (eq. 41), the passive law the torque trend's low-passed
outside torque, the hold law (post-active, and the safe stop's hold) is stateless.  Each law returns
a full-length vector; only the rows of its mask are meaningful.  The equations are in
mrr_hil.control.control_laws and mrr_hil.robot.friction; docs/control.md says why each is as it is.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from mrr_hil.control.config import PassiveConfig
from mrr_hil.control.control_laws import ActiveAdaptiveLaw, clip_torque, passive_law, post_active_law
from mrr_hil.robot.dynamics import ArmDynamics
from mrr_hil.robot.friction import FrictionParams, passive_trend_torque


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
    when configured, and always in a safe stop (a braked or tripped joint must not sag while it is held)."""

    def __init__(self, kp, kd, max_torque: np.ndarray, gravity_ff: bool):
        self.kp = np.asarray(kp, float)
        self.kd = np.asarray(kd, float)
        self.max_torque = max_torque
        self.gravity_ff = gravity_ff

    def torques(self, q: np.ndarray, qd: np.ndarray, q_hold: np.ndarray, gravity: np.ndarray,
                safe: bool) -> np.ndarray:
        return post_active_law(q, qd, q_hold, self.kp, self.kd, self.max_torque,
                               gravity if self.gravity_ff or safe else None)


class PassiveLaw:
    """Passive mode (eq. 32) with the torque trend of a joint at rest (mrr_hil.robot.friction.passive_trend_torque).

    The trend reads the torque sensor: what pushes the link is g minus the transmitted torque.  Filtered
    (first order, `trend_filter_s`): times trend_gain, the sensor's noise alone would swing the drive by
    most of the friction level from one cycle to the next, and the grasp feels it.  The filter starts
    afresh (at the present reading) for a joint that was not passive in the cycle before."""

    def __init__(self, friction: FrictionParams, cfg: PassiveConfig, max_torque: np.ndarray, period: float):
        self.friction = friction
        self.cfg = cfg
        self.max_torque = max_torque
        self._alpha = period / (cfg.trend_filter_s + period)
        n = len(max_torque)
        self._outside = np.zeros(n)       # low-passed outside torque (g - tau_s) of the passive joints
        self._was_passive = np.zeros(n, bool)

    def idle(self) -> None:
        """No joint is passive this cycle: every filter starts afresh when one becomes passive."""
        self._was_passive[:] = False

    def torques(self, mask: np.ndarray, qd: np.ndarray, gravity: np.ndarray, tau_s: np.ndarray) -> np.ndarray:
        pc = self.cfg
        tau = passive_law(qd, self.friction, pc, self.max_torque)
        if pc.torque_trend:
            outside = gravity - tau_s
            self._outside = np.where(self._was_passive, self._outside + self._alpha * (outside - self._outside),
                                     outside)
            self._was_passive = mask.copy()
            tau = tau + passive_trend_torque(qd, self._outside, self.friction, pc.kappa_c, pc.kappa_s, pc.v_eps,
                                             pc.trend_gain)
        if pc.gravity_ff:
            tau = tau + gravity
        return clip_torque(tau, self.max_torque)
