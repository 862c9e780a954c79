"""Friction identification on the robot: a constant-velocity sweep of one joint through the
hardware interface, whose (velocity, torque) pairs `mrr_hil.robot.friction.fit_friction` fits to eq. 2.

Apart from the friction model because it drives hardware: it belongs with the control layer.
"""
from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Awaitable, Callable, Sequence

import numpy as np

from firmware_interface.types import JointCommand, Mode
from mrr_hil.robot.friction import FrictionFit, fit_friction
from mrr_hil.control.hardware import HardwareCommands
from mrr_hil.robot.robot_description import RobotDescription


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
