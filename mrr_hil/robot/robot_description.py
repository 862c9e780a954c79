"""The robot's nominal description, loaded from one TOML file.

Both the host's model (mrr_hil.robot.kinematics, mrr_hil.robot.dynamics) and the MuJoCo
plant (sim/) are built from this; the plant may perturb a copy per scenario.
"""
from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from mrr_hil.robot.module_specs import Cia402Module, MitModule, ModuleSpec, MrrModule, identifier_plan

Vec3 = tuple[float, float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class JointSpec(_Strict):
    name: str
    offset: Vec3
    axis: Vec3
    lower: float = Field(ge=-np.pi, le=np.pi)
    upper: float = Field(ge=-np.pi, le=np.pi)
    max_velocity: float = Field(gt=0, le=20)
    max_torque: float = Field(gt=0, le=2000)
    gear_ratio: float = Field(ge=1, le=1000)
    rotor_inertia: float = Field(gt=0, le=1e-2)
    b_m: float = Field(ge=0, le=1.0)
    f_c: float = Field(ge=0, le=100)
    f_s: float = Field(ge=0, le=100)
    f_tau: float = Field(ge=0, le=1e4)
    encoder_counts: int = Field(ge=256, le=1 << 24)
    link_mass: float = Field(gt=0, le=100)
    link_com: Vec3
    link_length: float = Field(ge=0, le=3)
    link_radius: float = Field(gt=0, le=0.5)
    # The protocol its module speaks (mrr_hil.robot.module_specs); the project's own unless told.
    module: ModuleSpec = Field(default_factory=MrrModule)

    @model_validator(mode="after")
    def _check(self) -> "JointSpec":
        if self.lower >= self.upper:
            raise ValueError(f"{self.name}: lower limit {self.lower} must be below upper {self.upper}")
        if abs(np.linalg.norm(self.axis) - 1.0) > 1e-6:
            raise ValueError(f"{self.name}: axis {self.axis} must be a unit vector")
        if isinstance(self.module, MitModule):
            self.module.check_joint(self.name, self.lower, self.upper, self.max_velocity, self.max_torque)
        elif isinstance(self.module, Cia402Module):
            self.module.check_joint(self.name, self.max_torque)
        return self

    @property
    def armature(self) -> float:
        """Reflected rotor inertia at the joint: I_m * gamma^2 (what MuJoCo calls armature)."""
        return self.rotor_inertia * self.gear_ratio**2

    @property
    def viscous(self) -> float:
        """Joint-side viscous coefficient b_m * gamma of eq. 2 (N m s/rad)."""
        return self.b_m * self.gear_ratio

    @property
    def encoder_resolution(self) -> float:
        """One encoder count in radians."""
        return 2.0 * np.pi / self.encoder_counts


class OdometrySpec(_Strict):
    """What the host knows of its odometry's accuracy (1 sigma), in the simulator's terms (sim.scenario's
    OdometryConfig draws the errors): a calibration of the track speeds good to a fraction, and white
    noise on the measured speeds held over each control period.  The door estimate propagates it."""
    speed_scale_std: float = Field(0.01, ge=0, le=0.2)
    yaw_rate_scale_std: float = Field(0.02, ge=0, le=0.3)
    speed_noise_std: float = Field(0.002, ge=0, le=0.1)        # m/s, per control period
    yaw_rate_noise_std: float = Field(0.004, ge=0, le=0.2)     # rad/s, per control period


class BaseSpec(_Strict):
    deck_height: float = Field(gt=0, le=2)
    length: float = Field(gt=0, le=3)
    width: float = Field(gt=0, le=3)
    mass: float = Field(gt=0, le=2000)
    max_speed: float = Field(gt=0, le=5)
    max_yaw_rate: float = Field(gt=0, le=10)
    max_accel: float = Field(gt=0, le=20)
    max_yaw_accel: float = Field(gt=0, le=50)
    track_gauge: float = Field(gt=0, le=3)
    odometry: OdometrySpec = OdometrySpec()


class GripperSpec(_Strict):
    length: float = Field(ge=0, le=1)
    mass: float = Field(gt=0, le=20)
    knob_turn_angle: float = Field(gt=0, le=3.2)


class RobotDescription(_Strict):
    name: str
    protocol_node_ids: tuple[int, ...]
    base_node_id: int = Field(ge=1, le=31)
    base: BaseSpec
    gripper: GripperSpec
    joints: tuple[JointSpec, ...]

    @model_validator(mode="after")
    def _check(self) -> "RobotDescription":
        if len(self.joints) != 5:
            raise ValueError(f"the MRR has 5 joint modules, the description lists {len(self.joints)}")
        ids = list(self.protocol_node_ids) + [self.base_node_id]
        if len(set(ids)) != len(ids) or len(self.protocol_node_ids) != len(self.joints):
            raise ValueError(f"node ids must be unique, one per joint plus the base: {ids}")
        if not 1 <= self.base_node_id <= 31:
            raise ValueError(f"the base's node id must be in 1..31 (5-bit node field): {self.base_node_id}")
        # Each node's range by its protocol, and no identifier shared between nodes of any protocol.
        identifier_plan([(j.name, j.module, n) for j, n in zip(self.joints, self.protocol_node_ids)],
                        self.base_node_id)
        return self

    @property
    def protocols(self) -> tuple[str, ...]:
        """Each joint's module protocol, J1 first."""
        return tuple(j.module.protocol for j in self.joints)

    @property
    def mrr_node_ids(self) -> tuple[int, ...]:
        """The node ids of the joints on the project's own protocol (the mrr codec's joint nodes)."""
        return tuple(n for j, n in zip(self.joints, self.protocol_node_ids) if j.module.protocol == "mrr")

    @property
    def link_torque_sensors(self) -> tuple[bool, ...]:
        """Whether each joint's feedback torque is a link-side torque sensor's (else the motor current's)."""
        return tuple(j.module.link_torque_sensor for j in self.joints)

    # Convenience arrays, joint order J1..J5.
    @property
    def n(self) -> int:
        return len(self.joints)

    def array(self, field: str) -> np.ndarray:
        return np.array([getattr(j, field) for j in self.joints], dtype=float)

    @property
    def lower(self) -> np.ndarray:
        return self.array("lower")

    @property
    def upper(self) -> np.ndarray:
        return self.array("upper")

    @property
    def armature(self) -> np.ndarray:
        return np.array([j.armature for j in self.joints])

    @property
    def viscous(self) -> np.ndarray:
        return np.array([j.viscous for j in self.joints])

    @property
    def shoulder_height(self) -> float:
        """Height of J2's axis above the floor (O's origin) at any J1 angle."""
        return self.joints[0].offset[2] + self.joints[1].offset[2]


#: How many descriptions an `extends` chain may stack (a loop is an error, not a hang).
_MAX_EXTENDS = 4


def _read_table(path: Path, depth: int = 0) -> dict:
    """A description file's table, its `extends` resolved: a variant names the description it
    differs from (a path relative to itself) and gives only what differs: top-level keys, and per
    joint the module its joint speaks through ([modules], keyed by joint name)."""
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from exc
    base_name = data.pop("extends", None)
    modules = data.pop("modules", None)
    if base_name is None:
        if modules is not None:
            raise ValueError(f"{path}: [modules] belongs in a variant that extends a description "
                             f"(give each joint's module in its [[joints]] table otherwise)")
        return data
    if depth >= _MAX_EXTENDS:
        raise ValueError(f"{path}: 'extends' nests deeper than {_MAX_EXTENDS} descriptions (a loop?)")
    base = _read_table(path.parent / str(base_name), depth + 1)
    joints = [dict(j) for j in base.get("joints", [])]
    for name, module in (modules or {}).items():
        match = [j for j in joints if j.get("name") == name]
        if not match:
            raise ValueError(f"{path}: [modules] names {name!r}, which {base_name} has no joint of")
        match[0]["module"] = module
    return {**base, **data, "joints": joints}


def load_robot(path: str | Path | None = None) -> RobotDescription:
    """Load and validate a robot description; the packaged nominal one by default.

    A file may be a variant of another (`extends = "robot.toml"`, say): see _read_table."""
    if path is None:
        where = "mrr_hil/data/robot.toml"
        try:
            data = tomllib.loads(resources.files("mrr_hil.data").joinpath("robot.toml").read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{where}: not valid TOML: {exc}") from exc
    else:
        where = str(path)
        data = _read_table(Path(path))
    try:
        return RobotDescription.model_validate(data)
    except ValidationError as exc:
        raise ValueError(f"{where}: invalid robot description:\n{exc}") from exc
