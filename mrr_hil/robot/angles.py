"""Angle helpers: one definition of the wrap for the host, the planners and the simulator."""
from __future__ import annotations

import math

import numpy as np

TWO_PI = 2.0 * math.pi


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """Wrap to [-pi, pi). A plain float stays a float (the per-cycle callers: no numpy call),
    anything else becomes an array."""
    if isinstance(a, (float, int)):
        return (a + math.pi) % TWO_PI - math.pi
    return (np.asarray(a, float) + math.pi) % TWO_PI - math.pi
