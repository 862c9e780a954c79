"""Gaussian noise drawn from a numpy Generator in blocks, handed out as Python floats.

The plant draws a handful of normals every control period (odometry, torque sensors); a Generator
call costs ~3-6 us whatever its size, so they are drawn 4,096 at a time. The values are the ones
`rng.normal(0.0, scale, n)` would have given, call after call, bit for bit: numpy computes each as
loc + scale * (the stream's next standard normal), and so does `normal` here.
"""
from __future__ import annotations

import numpy as np

BLOCK = 4096


class NormalStream:
    """The next standard normals of one Generator, in order, whatever the sizes asked for."""

    def __init__(self, rng: np.random.Generator, block: int = BLOCK):
        self.rng = rng
        self._block = int(block)
        self._buf: list[float] = []
        self._i = 0

    def normal(self, scale: float, n: int) -> list[float]:
        """As rng.normal(0.0, scale, n).tolist()."""
        return [0.0 + scale * z for z in self.standard(n)]

    def standard(self, n: int) -> list[float]:
        """As rng.standard_normal(n).tolist()."""
        i, j = self._i, self._i + n
        if j > len(self._buf):
            # the rest of this block, then as many new ones as it takes
            rest = self._buf[i:]
            self._buf = rest + self.rng.standard_normal(max(self._block, n - len(rest))).tolist()
            i, j = 0, n
        self._i = j
        return self._buf[i:j]
