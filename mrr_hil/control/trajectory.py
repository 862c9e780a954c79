"""Joint-space trajectories: quintic (minimum-jerk) segments with velocity/acceleration limits.

A segment goes from (q0, v0, a0) to (q1, 0, 0) in time T, all joints
synchronised.  For rest-to-rest motion the peaks are |v| = 1.875 |dq| / T and
|a| = 5.7735 |dq| / T^2; T is the smallest duration meeting every joint's
limits (checked numerically when starting from a non-zero velocity).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_VPEAK = 1.875
_APEAK = 10.0 / np.sqrt(3.0)


@dataclass(frozen=True, slots=True)
class Quintic:
    """q(t) = sum c_k t^k per joint; t measured from t0 (the loop's clock)."""

    t0: float
    duration: float
    coeffs: np.ndarray   # (6, n)
    q1: np.ndarray

    @classmethod
    def between(cls, q0, q1, duration: float, v0=None, a0=None, t0: float = 0.0) -> "Quintic":
        q0 = np.asarray(q0, float)
        q1 = np.asarray(q1, float)
        v0 = np.zeros_like(q0) if v0 is None else np.asarray(v0, float)
        a0 = np.zeros_like(q0) if a0 is None else np.asarray(a0, float)
        T = float(duration)
        if T <= 0:
            raise ValueError(f"trajectory duration must be > 0, got {T}")
        d = q1 - q0
        c0, c1, c2 = q0, v0, a0 / 2
        c3 = (20 * d - (12 * v0) * T - (3 * a0) * T**2) / (2 * T**3)
        c4 = (-30 * d + (16 * v0) * T + (3 * a0) * T**2) / (2 * T**4)
        c5 = (12 * d - (6 * v0) * T - a0 * T**2) / (2 * T**5)
        return cls(t0, T, np.vstack([c0, c1, c2, c3, c4, c5]), q1)

    @property
    def t_end(self) -> float:
        return self.t0 + self.duration

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, qdot, qddot) at loop time t; holds q1 after the end, q(t0) before."""
        p, v, a = self.sample_floats(t)
        return np.array(p), np.array(v), np.array(a)

    def sample_floats(self, t: float) -> tuple[list[float], list[float], list[float]]:
        """`sample` as lists of plain floats (the control loop's path: a few joints are cheaper in Python
        than in numpy's per-call dispatch; the same operations in the same order, so the same bits)."""
        tau = min(max(t - self.t0, 0.0), self.duration)
        n = len(self.q1)
        if t - self.t0 >= self.duration:
            return self.q1.tolist(), [0.0] * n, [0.0] * n
        t5 = tau * 5
        t20 = tau * 20
        p, v, a = [], [], []
        for k0, k1, k2, k3, k4, k5 in zip(*self.coeffs.tolist()):     # joint by joint: its six coefficients
            p.append(k0 + tau * (k1 + tau * (k2 + tau * (k3 + tau * (k4 + tau * k5)))))
            v.append(k1 + tau * (2 * k2 + tau * (3 * k3 + tau * (4 * k4 + t5 * k5))))
            a.append(2 * k2 + tau * (6 * k3 + tau * (12 * k4 + t20 * k5)))
        return p, v, a

    def peaks(self, samples: int = 201) -> tuple[np.ndarray, np.ndarray]:
        ts = self.t0 + np.linspace(0, self.duration, samples)
        vs = np.array([self.sample(t)[1] for t in ts[:-1]])
        acc = np.array([self.sample(t)[2] for t in ts[:-1]])
        return np.abs(vs).max(axis=0), np.abs(acc).max(axis=0)


def min_jerk(q0, q1, max_velocity, max_acceleration, v0=None, a0=None, t0: float = 0.0,
             min_duration: float = 0.0, duration: float | None = None) -> Quintic:
    """The shortest synchronised quintic from (q0, v0, a0) to q1 at rest within the limits.

    If `duration` is given it is used as a lower bound.
    """
    q0 = np.asarray(q0, float)
    q1 = np.asarray(q1, float)
    vmax = np.broadcast_to(np.asarray(max_velocity, float), q0.shape)
    amax = np.broadcast_to(np.asarray(max_acceleration, float), q0.shape)
    d = np.abs(q1 - q0)
    T = max(float(np.max(_VPEAK * d / vmax)), float(np.max(np.sqrt(_APEAK * d / amax))),
            min_duration, duration or 0.0, 1e-3)
    if v0 is not None:
        v0a = np.abs(np.asarray(v0, float))
        # Stopping from v0 alone needs ~ v0 / a time; start there and stretch until within limits.
        T = max(T, float(np.max(1.5 * v0a / amax)))
    for _ in range(40):
        traj = Quintic.between(q0, q1, T, v0, a0, t0)
        if v0 is None and a0 is None:
            return traj
        vp, ap = traj.peaks(101)
        if np.all(vp <= vmax * 1.001 + 1e-9) and np.all(ap <= amax * 1.001 + 1e-9):
            return traj
        T *= 1.15
    return traj
