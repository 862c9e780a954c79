"""Typed, SI-unit views of what travels on the bus.

These are what the host and the emulated firmware exchange with the codec;
scaled integers exist only inside the codec.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field


class Mode(enum.IntEnum):
    """A joint module's working mode, as the module reports it."""

    DISABLED = 0      # amplifier off, brake engaged
    PASSIVE = 1       # turns freely; torque setpoint = friction feed-forward (eq. 32)
    ACTIVE = 2        # trajectory control; torque setpoint from the host's law (eq. 39)
    POST_ACTIVE = 3   # holds its angle (eq. 33-34), brake optional
    BRAKED = 4        # brake engaged, amplifier off, holds mechanically


class ModuleState(enum.IntEnum):
    """The module's own state machine, reported in its heartbeat."""

    BOOT = 0
    READY = 1         # healthy, accepts mode changes
    FAULT = 2         # a latched fault; needs CLEAR_FAULTS
    ESTOP = 3         # e-stop latched; needs ESTOP_CLEAR on the bus


class Fault(enum.IntFlag):
    """Latched fault flags (heartbeat `faults`, CLEAR_FAULTS mask)."""

    NONE = 0
    WATCHDOG = 1 << 0          # no command within the watchdog timeout
    LIMIT = 1 << 1             # hit a hard limit switch
    OVER_VELOCITY = 1 << 2
    BAD_COMMAND = 1 << 3       # out-of-range or NaN setpoint received
    ENCODER = 1 << 4
    OVER_TORQUE = 1 << 5
    HOMING_FAILED = 1 << 6
    ESTOP = 1 << 7


class ModeResult(enum.IntEnum):
    """Why a mode change was or was not carried out (MODE_ACK `result`)."""

    OK = 0
    ILLEGAL_TRANSITION = 1
    FAULTED = 2
    ESTOPPED = 3
    NOT_HOMED = 4


class WatchdogReaction(enum.IntEnum):
    BRAKE = 0         # engage the brake, amplifier off
    DAMPED_HOLD = 1   # amplifier on, pure velocity damping (moteus-style timeout)


class GripperAction(enum.IntEnum):
    OPEN = 0
    CLOSE = 1
    TURN_KNOB = 2
    RELEASE_KNOB = 3


@dataclass(slots=True)
class JointCommand:
    """One control period's setpoint for one joint (SI units).

    The module applies torque + kp*(position - q) + kd*(velocity - qdot),
    kp and kd being its own parameters (zero unless configured), and only if
    `mode` is the mode it is in: a command meant for another mode is refused.
    """

    mode: Mode
    torque: float = 0.0       # N m, at the joint output
    position: float = 0.0     # rad
    velocity: float = 0.0     # rad/s
    brake: bool = False       # request the brake (POST_ACTIVE may be backed by it)


@dataclass(slots=True)
class JointFeedback:
    """One feedback frame from a joint module (SI units)."""

    position: float           # rad, from the encoder
    velocity: float           # rad/s
    torque: float             # N m, the joint torque sensor's reading
    limit_lower: bool = False
    limit_upper: bool = False
    home_switch: bool = False
    seq: int = 0              # wraps; gaps mean lost frames
    stamp: float = 0.0        # host monotonic time of reception, s


@dataclass(slots=True)
class JointStatus:
    """A joint module's heartbeat."""

    state: ModuleState
    mode: Mode
    faults: Fault
    brake_engaged: bool = False
    homed: bool = False
    counter: int = 0
    protocol_version: int = 0
    stamp: float = 0.0


@dataclass(slots=True)
class BaseCommand:
    speed: float = 0.0        # m/s along the heading
    yaw_rate: float = 0.0     # rad/s
    enable: bool = True


@dataclass(slots=True)
class BaseOdometry:
    x: float                  # m, pose of O in the odometry frame
    y: float
    yaw: float                # rad
    seq: int = 0
    stamp: float = 0.0


@dataclass(slots=True)
class BaseStatus:
    state: ModuleState
    faults: Fault
    gripper_closed: bool = False
    knob_turned: bool = False
    counter: int = 0
    protocol_version: int = 0
    stamp: float = 0.0


@dataclass(slots=True)
class NodeCounters:
    """Frame accounting for one node (plain data for the API and metrics)."""

    frames_in: int = 0
    frames_out: int = 0
    malformed: int = 0        # wrong length, out-of-range or NaN
    dropped: int = 0          # sequence gaps seen in feedback
    refused: int = 0          # commands the module refused (mode mismatch, ...)
    extra: dict[str, int] = field(default_factory=dict)


@dataclass(slots=True)
class BaseSpeeds:
    left_track: float         # m/s
    right_track: float
    speed: float              # m/s, body forward speed
    yaw_rate: float           # rad/s
    stamp: float = 0.0


@dataclass(slots=True)
class ModeAck:
    requested: Mode
    actual: Mode
    token: int
    result: "ModeResult"
    stamp: float = 0.0


class ParamStatus(enum.IntEnum):
    OK = 0
    UNKNOWN_PARAMETER = 1
    READ_ONLY = 2
    OUT_OF_RANGE = 3
    NOT_ALLOWED = 4


@dataclass(slots=True)
class ParamValue:
    name: str
    value: float
    status: ParamStatus = ParamStatus.OK
    stamp: float = 0.0


# Requests a module receives (host -> module), as decoded by the codec.
@dataclass(slots=True)
class SetMode:
    mode: Mode
    token: int


@dataclass(slots=True)
class BrakeRequest:
    engage: bool


@dataclass(slots=True)
class HomingRequest:
    start: bool
    direction: int = 1
    speed: float = 0.1        # rad/s


@dataclass(slots=True)
class ClearFaults:
    mask: Fault


@dataclass(slots=True)
class ParamRead:
    name: str


@dataclass(slots=True)
class ParamWrite:
    name: str
    value: float


@dataclass(slots=True)
class GripperCommand:
    action: GripperAction
    angle: float = 0.0        # rad, for TURN_KNOB
    speed: float = 0.0        # m/s, for CLOSE: the fingers' closing speed (0: the gripper's own)


@dataclass(slots=True)
class Sync:
    counter: int
    period: float             # s


@dataclass(slots=True)
class Estop:
    reason: int = 0


@dataclass(slots=True)
class EstopClear:
    pass
