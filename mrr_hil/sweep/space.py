"""The scenario space of a sweep: which doors, which task, which seeds.

A sweep is a range of seeds and the ranges each seed draws its door from.
Seed k names one door: `sim.scenario.random_scenario(k, ...)` draws its radius,
knob height, start error and joint frictions (the robustness sweep's one
definition), and the hinge error is drawn from a stream of its own so that
turning it on does not move the others.  A space is written as command-line
options or as a TOML file, validated here like the scenarios (unknown keys
refused, every range checked against what the scenario and the task accept,
the knob heights against the arm's reach)::

    first_seed = 0
    count = 1000
    side = "right"
    radius_m = [0.70, 0.95]
    knob_height_m = [0.85, 1.10]
    friction_scale = [0.7, 1.3]
    start_error_xy_m = 0.05
    start_error_yaw_rad = 0.087
    hinge_error_mm = [0.0, 20.0]
    strategy = "passive"
    planner = "arc"
    target_angle_deg = 90.0
    identify_friction = true

    [base]              # optional: a whole scenario (sim/scenario.py) the doors start from
    door.hinge_friction = 2.0
"""
from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from mrr_hil.door.sequence import OpenDoorRequest
from sim.scenario import Scenario, ScenarioError, nominal_base_start, random_scenario

#: The hinge error's own random stream: Generator((seed, HINGE_STREAM)).
HINGE_STREAM = 13


def _robot_odometry() -> tuple[float, float, float, float]:
    from mrr_hil.robot.robot_description import load_robot
    o = load_robot().base.odometry
    return o.speed_scale_std, o.yaw_rate_scale_std, o.speed_noise_std, o.yaw_rate_noise_std


class SweepError(ValueError):
    """A sweep that cannot run as asked (bad file, bad range): the message says what and where."""


Range = tuple[float, float]


class SweepSpace(BaseModel):
    """Seeds, the ranges every seed's door is drawn from, and the task each door gets."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    first_seed: int = Field(0, ge=0, le=2**62, description="the first seed of the sweep")
    count: int = Field(100, ge=1, le=10_000_000, description="how many seeds, from first_seed on")
    side: Literal["left", "right"] | None = Field(None, description="every door this side (default: the base "
                                                                      "scenario's, left)")
    radius_m: Range = Field((0.70, 0.95), description="door radius, hinge to grasp point (m): uniform in [lo, hi]")
    knob_height_m: Range = Field((0.85, 1.10), description="grasp point above the floor (m): uniform in [lo, hi]")
    friction_scale: Range = Field((0.70, 1.30), description="each joint's b_m, f_c, f_s times uniform(lo, hi), "
                                                            "independently")
    start_error_xy_m: float = Field(0.05, ge=0.0, le=0.1, description="base start error in x and y, uniform "
                                                                      "within +-this (m)")
    start_error_yaw_rad: float = Field(math.radians(5.0), ge=0.0, le=0.2,
                                       description="base start heading error, uniform within +-this (rad)")
    hinge_error_mm: Range = Field((0.0, 0.0), description="the host's belief of the hinge offset by uniform(lo, hi) "
                                                          "mm along the door frame's x axis (as open-door --hinge-error-mm)")
    strategy: Literal["passive", "all-active"] = "passive"
    planner: Literal["arc", "shortest", "ellipse"] = "arc"
    target_angle_deg: float = Field(90.0, ge=10.0, le=120.0, description="door angle to open to (deg)")
    identify_friction: bool = Field(False, description="each task first identifies J1, J4 and J5's friction "
                                                       "(eq. 2) and compensates that, as open-door "
                                                       "--identify-friction: the seeds' robots have their "
                                                       "friction drawn off the model's")
    calibrate_odometry: bool = Field(True, description="each task first calibrates its base's odometry against "
                                                       "the latched door, as open-door does by default")
    correct_grasp_twist: bool = Field(True, description="each task takes the grasp's twist out of its estimate, as "
                                                        "open-door does by default (false: measured, not applied)")
    odometry_scale_std: Range = Field(
        default_factory=lambda: _robot_odometry()[:2],
        description="each door's base: its odometry's speed and yaw-rate scale errors drawn from N(0, these) "
                    "(default: the robot description's stated accuracy); (0, 0) with odometry_noise_std (0, 0): "
                    "the base scenario's odometry")
    odometry_noise_std: Range = Field(
        default_factory=lambda: _robot_odometry()[2:],
        description="each door's base: the odometry's white noise on speed (m/s) and yaw rate (rad/s), held over "
                    "each control period (default: the robot description's)")
    angle_tolerance_deg: float = Field(2.0, gt=0.0, le=30.0,
                                       description="a run succeeds when the true door angle is within this of "
                                                   "the target (deg)")
    base: Scenario = Field(default_factory=Scenario, description="the scenario every door starts from")

    @model_validator(mode="after")
    def _ranges(self) -> "SweepSpace":
        for name in ("radius_m", "knob_height_m", "friction_scale", "hinge_error_mm"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"{name} = [{lo}, {hi}]: the low end must not exceed the high end")
        for name, highest in (("odometry_scale_std", (0.05, 0.075)), ("odometry_noise_std", (0.05, 0.1))):
            for value, top, what in zip(getattr(self, name), highest, ("speed", "yaw rate")):
                if not 0.0 <= value <= top:
                    raise ValueError(f"{name} = {list(getattr(self, name))}: the {what}'s must be within 0..{top} "
                                     f"(a scale error is drawn within +-4 of these)")
        # What the scenario and the task accept is defined once, by their own models: draw the corners
        # of the space through them, so a range is refused here rather than in a worker hours later.
        from mrr_hil.robot.robot_description import load_robot
        robot = load_robot()
        for corner in range(2):
            pick = (lambda r: (r[corner], r[corner]))
            try:
                sc = random_scenario(self.first_seed, radius_range=pick(self.radius_m),
                                     knob_height_range=pick(self.knob_height_m),
                                     friction_scale_range=pick(self.friction_scale), side=self.side,
                                     start_error_xy_m=self.start_error_xy_m,
                                     start_error_yaw_rad=self.start_error_yaw_rad, base=self.base,
                                     odometry=self._odometry())
            except ScenarioError as exc:
                raise ValueError(f"the {('low', 'high')[corner]} end of the ranges makes an invalid door: "
                                 f"{_sweep_terms(str(exc))}") from None
            try:
                nominal_base_start(robot, sc.door.radius_m, sc.door.knob_height_m, sc.door.side)
            except ValueError as exc:
                raise ValueError(f"knob_height_m = {list(self.knob_height_m)}: {exc}") from None
            try:
                self.request(self.first_seed, hinge_error_mm=self.hinge_error_mm[corner])
            except ValidationError as exc:
                raise ValueError(f"hinge_error_mm = {list(self.hinge_error_mm)}: "
                                 f"{exc.errors()[0]['msg']}") from None
        return self

    # -- what a seed stands for ------------------------------------------------------------
    @property
    def seeds(self) -> range:
        return range(self.first_seed, self.first_seed + self.count)

    def scenario(self, seed: int) -> Scenario:
        """Seed's door: the robustness sweep's random scenario over this space's ranges."""
        return random_scenario(seed, radius_range=self.radius_m, knob_height_range=self.knob_height_m,
                               friction_scale_range=self.friction_scale, side=self.side,
                               start_error_xy_m=self.start_error_xy_m,
                               start_error_yaw_rad=self.start_error_yaw_rad, base=self.base,
                               odometry=self._odometry())

    def _odometry(self) -> tuple[float, float, float, float] | None:
        spread = (*self.odometry_scale_std, *self.odometry_noise_std)
        return None if not any(spread) else spread

    def hinge_error(self, seed: int) -> float:
        lo, hi = self.hinge_error_mm
        if lo == hi:
            return float(lo)
        return float(np.random.default_rng((seed, HINGE_STREAM)).uniform(lo, hi))

    def request(self, seed: int, hinge_error_mm: float | None = None) -> OpenDoorRequest:
        """Seed's task, as `mrr-hil open-door` would be asked for it."""
        side = self.side or self.base.door.side
        return OpenDoorRequest(side=side, target_angle_deg=self.target_angle_deg, strategy=self.strategy,
                               planner=self.planner, identify_friction=self.identify_friction,
                               calibrate_odometry=self.calibrate_odometry,
                               correct_grasp_twist=self.correct_grasp_twist,
                               hinge_error_mm=self.hinge_error(seed) if hinge_error_mm is None else hinge_error_mm)

    def identity(self) -> dict[str, Any]:
        """Everything that decides a seed's row: a file's rows belong to one identity (the seeds aside)."""
        return self.model_dump(mode="json", exclude={"first_seed", "count"})


#: The scenario's field names in a scenario error, as the sweep's keys that set them.
_SCENARIO_TO_SWEEP = ((r"joints\.J\d\.(b_m|f_c|f_s)_scale", "friction_scale (x)"), (r"door\.radius_m", "radius_m"),
                      (r"door\.knob_height_m", "knob_height_m"))


def _sweep_terms(scenario_error: str) -> str:
    """A ScenarioError's first complaint, named by the sweep key that caused it."""
    lines = [ln.strip() for ln in scenario_error.splitlines()[1:] if ln.strip()] or [scenario_error]
    first = lines[0]
    for pattern, key in _SCENARIO_TO_SWEEP:
        first = re.sub(pattern, key, first)
    return first


def _readable(exc: ValidationError, where: str) -> str:
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err.get("loc", ()))
        msg = err.get("msg", "invalid").removeprefix("Value error, ")
        if err.get("type") == "extra_forbidden":
            lines.append(f"{loc}: unknown key (not part of the sweep format)")
        elif loc:
            lines.append(f"{loc} = {err.get('input')!r}: {msg}")
        else:
            lines.append(msg)
    return f"{where}: invalid sweep:\n  " + "\n  ".join(lines)


def space_from_dict(data: dict[str, Any], where: str = "<sweep>") -> SweepSpace:
    try:
        return SweepSpace.model_validate(data)
    except ValidationError as exc:
        raise SweepError(_readable(exc, where)) from None


def load_sweep_file(path: str | Path) -> dict[str, Any]:
    """A sweep TOML file as a dict (validated when merged with the command line's options)."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise SweepError(f"{path}: cannot read: {exc}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{path}: not valid TOML: {exc}") from None
