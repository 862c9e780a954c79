"""Scenario files: what the simulated world is like, beyond the robot's nominal description.

A scenario is TOML, validated by the pydantic v2 models below (unknown keys
are refused, every number has an allowed range).  Load errors are raised as
:class:`ScenarioError` naming the field and its range, e.g.::

    door.radius_m = 2.5: must be <= 1.5 (allowed 0.4..1.5)

The packaged default is ``sim/scenarios/default.toml``; ``load_scenario()``
with no argument returns it.  ``random_scenario(seed)`` draws the perturbed
scenarios of the robustness sweep.  All randomness of a run comes from
``numpy.random.Generator`` seeded by ``Scenario.seed``.
"""
from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from mrr_hil.robot.robot_description import RobotDescription
from sim.faults import FaultSpec

JOINT_NAMES = ("J1", "J2", "J3", "J4", "J5")


class ScenarioError(ValueError):
    """A scenario file that does not load: the message names the field and the allowed range."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DoorConfig(_Strict):
    """The door, in its frame G (origin where the hinge axis meets the floor)."""

    radius_m: float = Field(0.80, ge=0.4, le=1.5, description="hinge axis to the knob's grasp point (m)")
    knob_height_m: float = Field(0.95, ge=0.6, le=1.4, description="grasp point above the floor (m)")
    side: Literal["left", "right"] = Field("left", description="hinge on the robot's left/right as it faces the door")
    hinge_damping: float = Field(2.0, ge=0.0, le=100.0, description="viscous hinge damping (N m s/rad)")
    hinge_friction: float = Field(1.0, ge=0.0, le=50.0, description="dry hinge friction (N m)")
    closer_stiffness: float = Field(0.0, ge=0.0, le=100.0, description="door closer spring (N m/rad)")
    closer_preload: float = Field(0.0, ge=0.0, le=50.0, description="closer torque at phi = 0 (N m)")
    leaf_width_m: float | None = Field(None, ge=0.45, le=1.6,
                                       description="hinge axis to the leaf's free edge (m); default radius + 0.08")
    leaf_height_m: float = Field(2.0, ge=1.5, le=3.0)
    leaf_thickness_m: float = Field(0.04, ge=0.01, le=0.1)
    leaf_mass_kg: float = Field(20.0, ge=2.0, le=100.0)
    knob_protrusion_m: float = Field(0.06, ge=0.02, le=0.12,
                                     description="grasp point in front of the leaf's pull face (m)")
    latch_threshold_rad: float = Field(0.6, ge=0.05, le=1.5, description="|knob angle| that withdraws the latch")
    knob_spring: float = Field(0.5, ge=0.0, le=20.0, description="knob return spring (N m/rad)")
    knob_range_rad: float = Field(1.3, ge=0.2, le=3.0, description="knob turns within +-this")

    @model_validator(mode="after")
    def _leaf(self) -> "DoorConfig":
        if self.leaf_width_m is not None and self.leaf_width_m < self.radius_m + 0.03:
            raise ValueError(f"door.leaf_width_m = {self.leaf_width_m}: must be >= door.radius_m + 0.03 "
                             f"= {self.radius_m + 0.03:.3f} (the knob must sit on the leaf)")
        return self

    @property
    def leaf_width(self) -> float:
        return self.radius_m + 0.08 if self.leaf_width_m is None else self.leaf_width_m


class BaseStart(_Strict):
    """Nominal pose of O (the robot base frame) in G; None = computed from the geometry."""

    x_m: float | None = Field(None, ge=-3.0, le=0.0)
    y_m: float | None = Field(None, ge=-3.0, le=3.0)
    yaw_rad: float | None = Field(None, ge=-1.0, le=1.0)


class StartError(_Strict):
    """Error of the true start pose w.r.t. the nominal one: the plant applies it, the host does not know it."""

    dx_m: float = Field(0.0, ge=-0.1, le=0.1)
    dy_m: float = Field(0.0, ge=-0.1, le=0.1)
    dyaw_rad: float = Field(0.0, ge=-0.2, le=0.2)


class JointPerturbation(_Strict):
    """How one real joint module differs from its nominal description.

    Friction (eq. 2): an absolute value replaces the nominal one, else nominal x scale.
    """

    b_m_scale: float = Field(1.0, ge=0.0, le=5.0)
    f_c_scale: float = Field(1.0, ge=0.0, le=5.0)
    f_s_scale: float = Field(1.0, ge=0.0, le=5.0)
    f_tau_scale: float = Field(1.0, ge=0.1, le=10.0)
    b_m: float | None = Field(None, ge=0.0, le=1.0, description="N m s/rad, motor side")
    f_c: float | None = Field(None, ge=0.0, le=100.0, description="N m")
    f_s: float | None = Field(None, ge=0.0, le=100.0, description="N m")
    f_tau: float | None = Field(None, ge=0.0, le=1e4, description="s^2/rad^2")
    gear_ratio_scale: float = Field(1.0, ge=0.8, le=1.25)
    rotor_inertia_scale: float = Field(1.0, ge=0.2, le=5.0)
    link_mass_scale: float = Field(1.0, ge=0.5, le=2.0)
    encoder_counts: int | None = Field(None, ge=256, le=1 << 24, description="counts per output revolution")


class JointsConfig(_Strict):
    J1: JointPerturbation = JointPerturbation()
    J2: JointPerturbation = JointPerturbation()
    J3: JointPerturbation = JointPerturbation()
    J4: JointPerturbation = JointPerturbation()
    J5: JointPerturbation = JointPerturbation()

    def __getitem__(self, i: int) -> JointPerturbation:
        return getattr(self, JOINT_NAMES[i])


class SensorsConfig(_Strict):
    torque_noise_std_nm: float = Field(0.05, ge=0.0, le=5.0, description="joint torque sensor noise (N m)")
    velocity_window_s: float = Field(0.002, ge=0.0005, le=0.02,
                                     description="encoder velocity: quantised position difference over this window")
    limit_switch_margin_rad: float = Field(0.02, ge=0.0, le=0.2, description="limit switches trip this far inside the range")
    home_window_rad: float = Field(0.005, ge=0.0005, le=0.05, description="home switch closed for |q| < this")
    vision_noise_std_m: float = Field(0.003, ge=0.0, le=0.05, description="knob observation noise per axis (m)")
    vision_normal_noise_std_rad: float = Field(0.01, ge=0.0, le=0.2,
                                               description="door plane observation noise: its normal's yaw (rad)")


class OdometryConfig(_Strict):
    speed_scale_error: float = Field(0.0, ge=-0.2, le=0.2, description="measured v = (1 + this) x track speed")
    yaw_rate_scale_error: float = Field(0.0, ge=-0.3, le=0.3, description="measured w = (1 + this) x track yaw rate")
    speed_noise_std: float = Field(0.0, ge=0.0, le=0.1, description="m/s, per control period")
    yaw_rate_noise_std: float = Field(0.0, ge=0.0, le=0.2, description="rad/s, per control period")


class PlantConfig(_Strict):
    timestep: float = Field(0.001, ge=0.0002, le=0.002, description="MuJoCo substep (s)")
    traction_force_n: float = Field(500.0, ge=50.0, le=5000.0, description="tracks' force limit along/across the heading")
    traction_torque_nm: float = Field(250.0, ge=20.0, le=3000.0, description="tracks' yaw torque limit")
    grasp_stiffness: float = Field(2.0e5, ge=1.0e4, le=1.0e7, description="padded fingers: grasp stiffness (N/m)")
    grasp_damping: float = Field(800.0, ge=10.0, le=1.0e5, description="padded fingers: grasp damping (N s/m)")
    grasp_tolerance_m: float = Field(0.02, ge=0.001, le=0.1)
    grasp_tolerance_rad: float = Field(math.radians(15), ge=0.01, le=1.0)
    knob_turn_rate: float = Field(3.0, ge=0.1, le=20.0, description="gripper roll rate when turning the knob (rad/s)")
    finger_centring_speed: float = Field(0.02, ge=0.001, le=1.0,
                                         description="closing fingers pull the knob onto the gripper's roll axis "
                                                     "at this speed (m/s) at most (a close may ask for less); the "
                                                     "gripper reports closed once centred")


class Scenario(_Strict):
    name: str = "default"
    seed: int = Field(0, ge=0, le=2**63 - 1)
    door: DoorConfig = DoorConfig()
    base_start: BaseStart = BaseStart()
    start_error: StartError = StartError()
    joints: JointsConfig = JointsConfig()
    sensors: SensorsConfig = SensorsConfig()
    odometry: OdometryConfig = OdometryConfig()
    plant: PlantConfig = PlantConfig()
    faults: tuple[FaultSpec, ...] = Field((), description="[[faults]]: faults the emulated robot will have "
                                                          "(sim/faults.py, docs/faults.md)")

    # -- geometry derived from the robot -------------------------------------------------
    def nominal_base_start(self, robot: RobotDescription) -> tuple[float, float, float]:
        """Nominal pose (x, y, yaw) of O in G: the arm in its opening configuration reaches the knob.

        Values given in [base_start] override the computed ones.
        """
        x, y, yaw = nominal_base_start(robot, self.door.radius_m, self.door.knob_height_m, self.door.side)
        b = self.base_start
        return (x if b.x_m is None else b.x_m, y if b.y_m is None else b.y_m,
                yaw if b.yaw_rad is None else b.yaw_rad)

    def true_base_start(self, robot: RobotDescription) -> tuple[float, float, float]:
        """Nominal start + start error (both in G): where the plant really puts the base."""
        x, y, yaw = self.nominal_base_start(robot)
        e = self.start_error
        return x + e.dx_m, y + e.dy_m, yaw + e.dyaw_rad


# -- geometry helpers (shared with the plant and the tests) ------------------------------

def opening_angle_q2(robot: RobotDescription, knob_height: float) -> float:
    """theta_2d of eq. 24: J2 lifts the upper arm so that the levelled forearm is at the knob height."""
    l2 = float(np.linalg.norm(robot.joints[2].offset))
    s = (knob_height - robot.shoulder_height) / l2
    if not -1.0 <= s <= 1.0:
        raise ValueError(f"knob height {knob_height} m is out of the arm's reach "
                         f"(shoulder {robot.shoulder_height} m, upper arm {l2} m)")
    q2 = math.asin(s)
    j = robot.joints[1]
    if not j.lower <= q2 <= j.upper or not robot.joints[2].lower <= -q2 <= robot.joints[2].upper:
        raise ValueError(f"knob height {knob_height} m needs q2 = {q2:.3f} rad, outside J2/J3's range")
    return q2


def opening_configuration(robot: RobotDescription, knob_height: float) -> np.ndarray:
    """The paper's opening configuration (Fig. 2): q1 = 0, q2 = theta_2d, q3 = -q2, q4 = 0, q5 = 0."""
    q2 = opening_angle_q2(robot, knob_height)
    return np.array([0.0, q2, -q2, 0.0, 0.0])


def d15(robot: RobotDescription, q2: float) -> float:
    """Horizontal J1-J5 distance in the opening configuration (eq. 25): l2 cos q2 + l3."""
    l2 = float(np.linalg.norm(robot.joints[2].offset))
    l3 = float(np.linalg.norm(robot.joints[3].offset))
    return l2 * math.cos(q2) + l3


def door_u(phi: float, side: str) -> np.ndarray:
    """Unit vector (in G's xy plane) from the hinge axis toward the grasp point at door angle phi."""
    s = -1.0 if side == "left" else 1.0
    return np.array([-math.sin(phi), s * math.cos(phi)])


def nominal_base_start(robot: RobotDescription, radius: float, knob_height: float,
                       side: str) -> tuple[float, float, float]:
    """Pose of O in G such that the opening configuration puts the TCP on the grasp point at phi = 0.

    J5 = grasp point + l_g n (n = -x of G, the door's normal toward the robot),
    J1 = J5 - d15 along +x; O is below J1 with the heading along +x of G.
    """
    q2 = opening_angle_q2(robot, knob_height)
    grasp = radius * door_u(0.0, side)
    j5 = grasp + robot.gripper.length * np.array([-1.0, 0.0])
    j1 = j5 - d15(robot, q2) * np.array([1.0, 0.0])
    return float(j1[0]), float(j1[1]), 0.0


# -- loading -------------------------------------------------------------------------------

def _field_info(loc: tuple) -> Any:
    """The pydantic FieldInfo at a location of the Scenario tree, or None."""
    model: Any = Scenario
    info = None
    for part in loc:
        if not isinstance(part, str) or model is None or not hasattr(model, "model_fields"):
            return info
        info = model.model_fields.get(part)
        if info is None:
            return None
        ann = info.annotation
        model = ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None
    return info


def _bounds(info) -> tuple[Any, Any]:
    lo = hi = None
    for m in getattr(info, "metadata", []) or []:
        lo = getattr(m, "ge", None) if getattr(m, "ge", None) is not None else lo
        lo = getattr(m, "gt", None) if getattr(m, "gt", None) is not None else lo
        hi = getattr(m, "le", None) if getattr(m, "le", None) is not None else hi
        hi = getattr(m, "lt", None) if getattr(m, "lt", None) is not None else hi
    return lo, hi


def _readable(exc: ValidationError, where: str) -> str:
    lines = []
    for err in exc.errors():
        loc = tuple(err.get("loc", ()))
        name = ".".join(str(p) for p in loc) or "(scenario)"
        value = err.get("input")
        msg = err.get("msg", "invalid").removeprefix("Value error, ")
        etype = err.get("type", "")
        info = _field_info(loc) if loc else None
        lo, hi = _bounds(info) if info is not None else (None, None)
        if etype in ("greater_than_equal", "greater_than", "less_than_equal", "less_than"):
            ctx = err.get("ctx", {})
            op = {"greater_than_equal": ">=", "greater_than": ">", "less_than_equal": "<=",
                  "less_than": "<"}[etype]
            bound = next(iter(ctx.values())) if ctx else "?"
            rng = f" (allowed {lo}..{hi})" if lo is not None and hi is not None else ""
            lines.append(f"{name} = {value}: must be {op} {bound}{rng}")
        elif etype == "extra_forbidden":
            lines.append(f"{name}: unknown field (not part of the scenario format)")
        elif etype == "literal_error":
            lines.append(f"{name} = {value!r}: {msg}")
        elif etype == "value_error" and not loc:
            lines.append(msg.removeprefix("Value error, "))
        else:
            rng = f" (allowed {lo}..{hi})" if lo is not None and hi is not None else ""
            lines.append(f"{name} = {value!r}: {msg}{rng}")
    return f"{where}: invalid scenario:\n  " + "\n  ".join(lines)


def scenario_from_dict(data: dict, where: str = "<scenario>") -> Scenario:
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(_readable(exc, where)) from None


def load_scenario(path: str | Path | None = None) -> Scenario:
    """Load and validate a scenario TOML file; the packaged default when path is None."""
    if path is None:
        text = resources.files("sim").joinpath("scenarios/default.toml").read_text()
        where = "sim/scenarios/default.toml"
    else:
        where = str(path)
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise ScenarioError(f"{where}: cannot read: {exc}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{where}: not valid TOML: {exc}") from exc
    return scenario_from_dict(data, where)


#: The odometry errors' own random stream in random_scenario: Generator((seed, ODOMETRY_STREAM)).
ODOMETRY_STREAM = 17


def random_scenario(seed: int, *, radius_range: tuple[float, float] = (0.70, 0.95),
                    knob_height_range: tuple[float, float] = (0.85, 1.10),
                    start_error_xy_m: float = 0.05, start_error_yaw_rad: float = math.radians(5.0),
                    friction_scale_range: tuple[float, float] = (0.70, 1.30), side: str | None = None,
                    base: Scenario | None = None,
                    odometry: tuple[float, float, float, float] | None = None) -> Scenario:
    """A scenario of the robustness sweep (`mrr-hil sweep`), drawn from numpy Generator(seed).

    Door radius and knob height uniform in their ranges, start error uniform
    within +-start_error_xy_m (x and y) and +-start_error_yaw_rad, each joint's
    friction parameters (b_m, f_c, f_s) scaled by uniform(*friction_scale_range),
    independently.  The scenario's own seed (sensor noise) is `seed` too.
    The order of the draws is part of the contract: a seed names one door.
    `odometry` (speed scale std, yaw-rate scale std, speed noise std, yaw-rate noise std): the base's
    odometry errors, the scales drawn from N(0, std) on their own stream, Generator((seed,
    ODOMETRY_STREAM)), so that the door's other draws stay what they were; None: the base's odometry.
    """
    rng = np.random.default_rng(seed)
    base = base or Scenario()
    door = base.door.model_copy(update={
        "radius_m": float(rng.uniform(*radius_range)),
        "knob_height_m": float(rng.uniform(*knob_height_range)),
        **({"side": side} if side else {}),
    })
    err = StartError(dx_m=float(rng.uniform(-start_error_xy_m, start_error_xy_m)),
                     dy_m=float(rng.uniform(-start_error_xy_m, start_error_xy_m)),
                     dyaw_rad=float(rng.uniform(-start_error_yaw_rad, start_error_yaw_rad)))
    joints = {}
    for name in JOINT_NAMES:
        s = rng.uniform(*friction_scale_range, size=3)
        joints[name] = getattr(base.joints, name).model_copy(
            update={"b_m_scale": float(s[0]), "f_c_scale": float(s[1]), "f_s_scale": float(s[2])})
    data = base.model_dump()
    data.update(name=f"random-{seed}", seed=int(seed), door=door.model_dump(), start_error=err.model_dump(),
                joints={k: v.model_dump() for k, v in joints.items()})
    if odometry is not None:
        speed_std, yaw_std, speed_noise, yaw_noise = odometry
        e = np.random.default_rng((seed, ODOMETRY_STREAM)).normal(0.0, 1.0, 2)
        data["odometry"] = OdometryConfig(speed_scale_error=float(speed_std * e[0]),
                                          yaw_rate_scale_error=float(yaw_std * e[1]),
                                          speed_noise_std=speed_noise, yaw_rate_noise_std=yaw_noise).model_dump()
    return scenario_from_dict(data, f"random_scenario({seed})")
