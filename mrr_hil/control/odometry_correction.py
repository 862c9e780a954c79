"""The base's odometry as calibrated: its reported pose increments rescaled by measured factors.

A tracked base integrates its tracks' speeds into a pose. A drive sprocket's radius a per cent off
scales every distance it reports by the same factor, a track gauge off every turn: constant factors,
not noise. The door estimate reads the knob's travel over the base's odometry, so a 1 % speed
scale is a 1 % radius error (8-13 mm on an 0.8 m door). `OdometryCalibration` (door/) measures the
factors against a knob the latched door holds still; this class applies them.

The factors (true / reported) act on the increments from the moment they are set, so a pose the
host has already used stays where it was: the task frame does not jump.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_interface.types import BaseOdometry
from mrr_hil.robot.angles import wrap_angle

#: Factors beyond this far from 1 are not a calibration of a working base (a slipping track, a
#: grasp that let go): refused rather than applied.
MAX_FACTOR_ERROR = 0.2


@dataclass(frozen=True, slots=True)
class OdometryFactors:
    """true / reported, for the distance along the heading and for the yaw."""

    speed: float = 1.0
    yaw_rate: float = 1.0

    def __post_init__(self) -> None:
        for name, value in (("speed", self.speed), ("yaw_rate", self.yaw_rate)):
            if not (math.isfinite(value) and abs(value - 1.0) <= MAX_FACTOR_ERROR):
                raise ValueError(f"odometry {name} factor {value!r}: must be finite and within "
                                 f"{1 - MAX_FACTOR_ERROR:g}..{1 + MAX_FACTOR_ERROR:g}")

    def compose(self, measured: "OdometryFactors") -> "OdometryFactors":
        """These factors, then `measured` ones found on the odometry they had corrected."""
        return OdometryFactors(self.speed * measured.speed, self.yaw_rate * measured.yaw_rate)


class OdometryCorrection:
    """Reported poses in, corrected poses out (one call per new odometry frame, on the loop thread)."""

    __slots__ = ("factors", "_raw", "_x", "_y", "_yaw")

    def __init__(self, factors: OdometryFactors = OdometryFactors()):
        self.factors = factors
        self._raw: BaseOdometry | None = None
        self._x = self._y = self._yaw = 0.0

    def __call__(self, raw: BaseOdometry) -> BaseOdometry:
        last = self._raw
        self._raw = raw
        if last is None:                     # the first frame anchors the corrected pose
            self._x, self._y, self._yaw = raw.x, raw.y, raw.yaw
            return raw
        dyaw = wrap_angle(raw.yaw - last.yaw)
        dx, dy = raw.x - last.x, raw.y - last.y
        # The increment along and across the reported heading at its midpoint (a base that moves along
        # its heading reports nothing across it but noise: left as reported).
        mid = last.yaw + 0.5 * dyaw
        c, s = math.cos(mid), math.sin(mid)
        along = (dx * c + dy * s) * self.factors.speed
        across = -dx * s + dy * c
        dyaw_c = dyaw * self.factors.yaw_rate
        mid_c = self._yaw + 0.5 * dyaw_c
        c, s = math.cos(mid_c), math.sin(mid_c)
        self._x += along * c - across * s
        self._y += along * s + across * c
        self._yaw = wrap_angle(self._yaw + dyaw_c)
        return BaseOdometry(self._x, self._y, self._yaw, raw.seq, raw.stamp)

    def set_factors(self, factors: OdometryFactors) -> None:
        """New factors from the next frame's increment on; the corrected pose carries on from where it is."""
        self.factors = factors
