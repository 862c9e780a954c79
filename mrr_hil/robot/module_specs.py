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

from pathlib import Path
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
    """A CiA 402 drive over CANopen (firmware_interface.cia402_driver): its node id (1..127) in
    `protocol_node_ids`, its object dictionary from an EDS (the shipped one by default).

    The drive's own data (its motor's rated torque 0x6076, its encoder's increments 0x608F) are set with
    the vendor's tool; the description says what they are, and the host refuses at start-up a drive
    that says otherwise (every torque is in per mille of the rated torque, every position in
    increments: a mismatch would scale every value wrongly)."""

    protocol: Literal["cia402"]
    rated_torque_nm: float = Field(gt=0, le=2000, description="the motor's rated torque at the joint (0x6076): "
                                   "the unit of every torque, per mille")
    heartbeat_rate_ms: int = Field(100, ge=1, le=10_000, description="the drive's producer heartbeat (0x1017)")
    rpdo_deadline_ms: int = Field(50, ge=1, le=10_000, description="RPDO1's event timer (0x1400:05): the "
                                  "drive's deadline monitoring of the host, its watchdog")
    torque_rate_ms: int = Field(100, ge=1, le=10_000, description="the statusword/torque TPDO's event timer "
                                "(it is also sent on every change of the statusword or the mode display)")
    brake: Literal["none", "drive"] = Field(
        "drive", description="drive: a holding brake the drive controls, engaged whenever its power stage is off")
    eds: str | None = Field(None, description="the drive's EDS, absolute or relative to the working directory "
                             "(default: firmware_interface/cia402_drive.eds)")
    torque_sensor: Literal["current"] = "current"

    @model_validator(mode="after")
    def _eds_exists(self) -> "Cia402Module":
        if self.eds is not None and not Path(self.eds).is_file():
            raise ValueError(f"CiA 402 drive EDS {self.eds!r}: no such file")
        return self

    @property
    def link_torque_sensor(self) -> bool:
        return False        # 0x6077 is the drive's torque (its current loop's), not a link-side sensor's

    def check_joint(self, joint: str, max_torque: float) -> None:
        """The joint's torque rating must be a target torque (INTEGER16, per mille of the rated torque)."""
        if max_torque / self.rated_torque_nm * 1000.0 > 32767:
            raise ValueError(f"{joint}: a CiA 402 target torque is INTEGER16 per mille of the rated torque: "
                             f"{max_torque:g} N m is beyond 32.767 x {self.rated_torque_nm:g} N m")


ModuleSpec = Annotated[Union[MrrModule, MitModule, OdriveModule, Cia402Module], Field(discriminator="protocol")]


# CANopen's predefined connection set (firmware_interface.cia402_protocol): SYNC is one identifier for every
# drive; NMT (0x000, 2 bytes) shares the project's ESTOP identifier (1 byte), told apart by their length.
CANOPEN_SYNC = 0x080
CANOPEN_NODE_IDS = (0x080, 0x180, 0x280, 0x200, 0x300, 0x580, 0x600, 0x700)   # EMCY, TPDO1/2, RPDO1/2, SDO, HB


def identifiers(module: "MrrModule | MitModule | OdriveModule | Cia402Module", node: int) -> frozenset[int]:
    """The 11-bit identifiers a node occupies on the bus."""
    if isinstance(module, MitModule):
        return frozenset({node})          # its replies' master id is checked apart (it may be shared)
    if isinstance(module, Cia402Module):
        return frozenset(base + node for base in CANOPEN_NODE_IDS)
    return frozenset(range(node << NODE_SHIFT, (node + 1) << NODE_SHIFT))


def check_node_id(joint: str, module: "MrrModule | MitModule | OdriveModule | Cia402Module", node: int) -> None:
    if isinstance(module, MitModule):
        # Its replies name it in one byte (data[0]): the id must fit that byte.
        if not 1 <= node <= 0xFF:
            raise ValueError(f"{joint}: an MIT module's CAN id must be in 1..0xFF (its replies carry it in "
                             f"one byte), not {node}")
    elif isinstance(module, Cia402Module):
        if not 1 <= node <= 127:
            raise ValueError(f"{joint}: a CANopen node id must be in 1..127, not {node}")
    elif isinstance(module, OdriveModule):
        if not 1 <= node <= 63:
            raise ValueError(f"{joint}: an ODrive node id must be in 1..63 (6-bit node field), not {node}")
    elif not 1 <= node <= 31:
        raise ValueError(f"{joint}: an mrr node id must be in 1..31, not {node}")


def identifier_plan(joints: list[tuple[str, "MrrModule | MitModule | OdriveModule | Cia402Module", int]],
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

    if any(isinstance(m, Cia402Module) for _, m, _ in joints):
        # Before the nodes: an mrr or ODrive node 4 (0x080-0x09F) is refused as the drives' SYNC's.
        claim("CANopen SYNC", frozenset({CANOPEN_SYNC}))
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
