"""Which protocol each joint module speaks, and that protocol's own configuration.

A joint's `[joints.module]` table in robot.toml; without one the joint speaks the project's own
protocol (`mrr`, firmware_interface/mrr_joint.dbc).  The joint's node id stays in the robot's
`protocol_node_ids` list (the mrr or ODrive node id; for an MIT module the CAN id it listens on).

Everything that would otherwise become a silent scaling bug is refused here, at load: an MIT
model's packing range that does not cover the joint (its limits, 1.5 x its velocity limit, its
torque rating), a range whose minimum is not below its maximum, negative gains; and the
identifiers of all the robot's nodes must not overlap (`identifier_plan`).
"""
from __future__ import annotations

from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, model_validator

from firmware_interface.mit_protocol import MitRanges

# The mrr protocol's node field: identifier = node << 5 | command (firmware_interface.protocol).
NODE_SHIFT = 5
BROADCAST_BLOCK = frozenset(range(0, 1 << NODE_SHIFT))   # ESTOP, SYNC, ESTOP_CLEAR of node 0
OVER_VELOCITY_FACTOR = 1.5                                # the modules' over-velocity threshold


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MrrModule(_Strict):
    """The project's own protocol (docs/protocol.md): modes, heartbeat, mode acks, brake, torque sensor."""

    protocol: Literal["mrr"] = "mrr"

    @property
    def link_torque_sensor(self) -> bool:
        return True


class MitModule(_Strict):
    """A Mini Cheetah ("MIT mode") actuator: CubeMars AK, Damiao, Ben Katz' motorcontrol firmware.

    The ranges are the model's packing constants (P_MIN/P_MAX, V_MIN/V_MAX, KP, KD, T_MIN/T_MAX in
    its firmware), at the actuator's output: rad, rad/s, N m/rad, N m s/rad, N m.  They must be the
    module's own: the frame carries fractions of them (16 bits of position, 12 of the rest)."""

    protocol: Literal["mit"]
    model: str = Field(description="the actuator model, for people and logs (e.g. 'AK80-64')")
    master_id: int = Field(ge=0, le=0x7FF, description="the CAN id its replies are sent on (CAN_MASTER)")
    p_min: float
    p_max: float
    v_min: float
    v_max: float
    t_min: float
    t_max: float
    kp_min: float = Field(0.0, ge=0)
    kp_max: float = Field(gt=0)
    kd_min: float = Field(0.0, ge=0)
    kd_max: float = Field(gt=0)
    brake: Literal["none", "on_rest"] = Field(
        "on_rest", description="on_rest: a power-off brake, engaged while the motor is in rest mode")
    torque_sensor: Literal["current", "link"] = Field(
        "current", description="current: the reply's torque is the q-axis current times Kt times the gear ratio "
                               "(the stock firmware); link: the module's firmware puts its link-side torque "
                               "sensor's reading there instead (a torque-sensing actuator)")

    @model_validator(mode="after")
    def _ranges(self) -> "MitModule":
        for name in ("p", "v", "t", "kp", "kd"):
            lo, hi = getattr(self, f"{name}_min"), getattr(self, f"{name}_max")
            if not lo < hi:
                raise ValueError(f"MIT model {self.model}: {name}_min {lo} must be below {name}_max {hi}")
        return self

    @property
    def link_torque_sensor(self) -> bool:
        return self.torque_sensor == "link"     # stock: the motor current, drive side

    def ranges(self) -> MitRanges:
        """The packing ranges as the codec takes them."""
        return MitRanges(self.p_min, self.p_max, self.v_min, self.v_max, self.kp_min, self.kp_max, self.kd_min,
                         self.kd_max, self.t_min, self.t_max)

    def check_joint(self, joint: str, lower: float, upper: float, max_velocity: float, max_torque: float) -> None:
        """The joint must fit the model's ranges: every angle it may take, every velocity up to the
        over-velocity threshold, every torque it is rated for."""
        need = {"p": (lower, upper), "v": (-OVER_VELOCITY_FACTOR * max_velocity, OVER_VELOCITY_FACTOR * max_velocity),
                "t": (-max_torque, max_torque)}
        for name, (lo, hi) in need.items():
            r_lo, r_hi = getattr(self, f"{name}_min"), getattr(self, f"{name}_max")
            if lo < r_lo or hi > r_hi:
                raise ValueError(f"{joint}: MIT model {self.model}'s {name} range [{r_lo}, {r_hi}] does not cover "
                                 f"[{lo:g}, {hi:g}] the joint needs")


class OdriveModule(_Strict):
    """An ODrive (Pro/S1, firmware 0.6) on CAN Simple: node id << 5 | command, float32 in turns."""

    protocol: Literal["odrive"]
    heartbeat_rate_ms: int = Field(100, ge=1, le=10_000)
    encoder_rate_ms: int = Field(2, ge=1, le=1_000, description="Get_Encoder_Estimates' cyclic period")
    torques_rate_ms: int = Field(20, ge=0, le=1_000, description="Get_Torques' cyclic period (0: off)")
    watchdog_timeout_s: float = Field(0.05, gt=0, le=10, description="axis.config.watchdog_timeout")
    brake: Literal["none", "mechanical"] = Field(
        "mechanical", description="mechanical: a brake on a GPIO, engaged whenever the axis is not armed")
    torque_sensor: Literal["current"] = "current"

    @property
    def link_torque_sensor(self) -> bool:
        return False        # Torque_Estimate is the motor current times the torque constant


class Cia402Module(_Strict):
    """A CiA 402 drive over CANopen: declared so a description can say it; not implemented yet."""

    protocol: Literal["cia402"]

    @model_validator(mode="after")
    def _not_yet(self) -> "Cia402Module":
        raise ValueError("protocol 'cia402' (CiA 402 over CANopen) is not implemented yet; "
                         "use 'mrr', 'mit' or 'odrive'")


ModuleSpec = Annotated[Union[MrrModule, MitModule, OdriveModule, Cia402Module], Field(discriminator="protocol")]


def identifiers(module: MrrModule | MitModule | OdriveModule, node: int) -> frozenset[int]:
    """The 11-bit identifiers a node occupies on the bus."""
    if isinstance(module, MitModule):
        return frozenset({node})          # its replies' master id is checked apart (it may be shared)
    return frozenset(range(node << NODE_SHIFT, (node + 1) << NODE_SHIFT))


def check_node_id(joint: str, module: MrrModule | MitModule | OdriveModule, node: int) -> None:
    if isinstance(module, MitModule):
        # Its replies name it in one byte (data[0]): the id must fit that byte.
        if not 1 <= node <= 0xFF:
            raise ValueError(f"{joint}: an MIT module's CAN id must be in 1..0xFF (its replies carry it in "
                             f"one byte), not {node}")
    elif isinstance(module, OdriveModule):
        if not 1 <= node <= 63:
            raise ValueError(f"{joint}: an ODrive node id must be in 1..63 (6-bit node field), not {node}")
    elif not 1 <= node <= 31:
        raise ValueError(f"{joint}: an mrr node id must be in 1..31, not {node}")


def identifier_plan(joints: list[tuple[str, MrrModule | MitModule | OdriveModule, int]],
                    base_node: int) -> dict[str, frozenset[int]]:
    """Every node's identifiers, refusing any overlap (and MIT reply ids on another node's)."""
    owners: dict[int, str] = {i: "broadcast (ESTOP/SYNC)" for i in BROADCAST_BLOCK}
    plan: dict[str, frozenset[int]] = {}

    def claim(who: str, ids: frozenset[int]) -> None:
        clash = sorted(i for i in ids if i in owners)
        if clash:
            raise ValueError(f"{who}'s CAN identifiers {[hex(i) for i in clash[:4]]} are already "
                             f"{owners[clash[0]]}'s: node ids must not overlap across protocols")
        for i in ids:
            owners[i] = who
        plan[who] = ids

    claim("base", frozenset(range(base_node << NODE_SHIFT, (base_node + 1) << NODE_SHIFT)))
    for name, module, node in joints:
        check_node_id(name, module, node)
        claim(name, identifiers(module, node))
    masters = {m.master_id for _, m, _ in joints if isinstance(m, MitModule)}
    for mid in sorted(masters):
        if mid in owners:
            raise ValueError(f"MIT reply id (master_id) {hex(mid)} is {owners[mid]}'s identifier")
        owners[mid] = "MIT replies"
    return plan
