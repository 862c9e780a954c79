"""A monotone piecewise-cubic interpolant (PCHIP: Fritsch-Carlson slopes, Moler's end conditions).

The base trajectory's heading along its path needs a C1 interpolant that never overshoots its
nodes. scipy.interpolate.PchipInterpolator is that, but importing scipy.interpolate costs more
than a second in every process that plans (most of it scipy.special's docstring parsing), ten
times that in CI's emulated guest, for ~40 lines of arithmetic. Equal to scipy's to rounding
(tests/test_base_trajectory.py compares them).
"""
from __future__ import annotations

import numpy as np


class MonotoneCubic:
    """y(x) through (x_k, y_k), x strictly increasing: value and first two derivatives.

    Interior slopes: zero where the neighbouring secants differ in sign or one is zero (a local
    extremum stays at a node), else their weighted harmonic mean. End slopes: the one-sided
    three-point estimate, zeroed if it points against the first secant and capped at three times
    it where the secants change sign. Outside [x_0, x_n] the end cubics extend.
    """

    def __init__(self, x, y) -> None:
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        if x.ndim != 1 or y.shape != x.shape or x.size < 2:
            raise ValueError("x and y must be 1-D and of the same length, at least 2")
        h = np.diff(x)
        if not np.all(h > 0):
            raise ValueError("x must be strictly increasing")
        m = np.diff(y) / h
        d = self._slopes(h, m)
        self._x = x
        self._y = y[:-1]
        self._d = d[:-1]
        # y_k + d_k t + c2 t^2 + c3 t^3 on [x_k, x_k+1], t = x - x_k
        self._c2 = (3.0 * m - 2.0 * d[:-1] - d[1:]) / h
        self._c3 = (d[:-1] + d[1:] - 2.0 * m) / h**2

    @staticmethod
    def _slopes(h: np.ndarray, m: np.ndarray) -> np.ndarray:
        if m.size == 1:                      # two nodes: the straight line
            return np.array([m[0], m[0]])
        d = np.zeros(m.size + 1)
        w1 = 2.0 * h[1:] + h[:-1]
        w2 = h[1:] + 2.0 * h[:-1]
        flat = (np.sign(m[1:]) != np.sign(m[:-1])) | (m[1:] == 0) | (m[:-1] == 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            mean = (w1 / m[:-1] + w2 / m[1:]) / (w1 + w2)
        d[1:-1] = np.where(flat, 0.0, 1.0 / np.where(flat, 1.0, mean))
        d[0] = _end_slope(h[0], h[1], m[0], m[1])
        d[-1] = _end_slope(h[-1], h[-2], m[-1], m[-2])
        return d

    def _local(self, s) -> tuple[np.ndarray, np.ndarray]:
        s = np.asarray(s, float)
        k = np.clip(np.searchsorted(self._x, s, side="right") - 1, 0, self._x.size - 2)
        return k, s - self._x[k]

    def __call__(self, s) -> np.ndarray:
        k, t = self._local(s)
        return self._y[k] + t * (self._d[k] + t * (self._c2[k] + t * self._c3[k]))

    def derivative(self, s) -> np.ndarray:
        k, t = self._local(s)
        return self._d[k] + t * (2.0 * self._c2[k] + 3.0 * t * self._c3[k])

    def second_derivative(self, s) -> np.ndarray:
        k, t = self._local(s)
        return 2.0 * self._c2[k] + 6.0 * t * self._c3[k]


def _end_slope(h0: float, h1: float, m0: float, m1: float) -> float:
    d = ((2.0 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
    if np.sign(d) != np.sign(m0):
        return 0.0
    if np.sign(m0) != np.sign(m1) and abs(d) > 3.0 * abs(m0):
        return 3.0 * m0
    return float(d)
