"""The MIT ("Mini Cheetah") actuator protocol: special frames, the packed command, the 6-byte reply.

As Ben Katz' motorcontrol firmware defines it (and CubeMars AK, Damiao and others copy it),
classic CAN, standard identifiers, big-endian bit fields:

- to the motor, identifier = its CAN id, 8 bytes:
  - enter motor mode  FF FF FF FF FF FF FF FC
  - exit motor mode   FF FF FF FF FF FF FF FD   (rest: current off)
  - zero position     FF FF FF FF FF FF FF FE   (the present angle becomes 0)
  - command: position 16 bits, velocity 12, kp 12, kd 12, torque 12; the motor applies
    torque + kp (position - q) + kd (velocity - qdot)
- from the motor, identifier = the master id (CAN_MASTER), 6 bytes, after *every* frame it
  receives (and only then): its CAN id (1 byte), position 16 bits, velocity 12, torque 12.

Each field is a fraction of the model's range: x_int = (x - x_min) (2^bits - 1) / (x_max - x_min).
`MitRanges` holds them (the robot description's per-model values).  The host refuses to encode a
value outside its range (FrameError: never a saturated command), except where the gain that
multiplies it is zero and the value is then meaningless to the motor (clamped: see
`MitCodec.command`).  The firmware's own float_to_uint truncates; this codec rounds on the host
side and truncates on the emulated module's side, as the firmware does, and reads the module's
truncated reply at the centre of each integer's bin (`from_uint_truncated`), not its lower edge.
"""
from __future__ import annotations

from dataclasses import dataclass

import can

from firmware_interface.frames import codec_frame
from firmware_interface.protocol import FrameError

SPECIAL_PREFIX = b"\xff" * 7
ENTER_MOTOR_MODE = 0xFC
EXIT_MOTOR_MODE = 0xFD
ZERO_POSITION = 0xFE
COMMAND_LENGTH = 8
REPLY_LENGTH = 6
_SPECIAL_KINDS = (ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, ZERO_POSITION)


@dataclass(frozen=True, slots=True)
class MitRanges:
    """One model's packing ranges, at the output (rad, rad/s, N m/rad, N m s/rad, N m)."""

    p_min: float
    p_max: float
    v_min: float
    v_max: float
    kp_min: float
    kp_max: float
    kd_min: float
    kd_max: float
    t_min: float
    t_max: float

    def __post_init__(self) -> None:
        for name in ("p", "v", "kp", "kd", "t"):
            lo, hi = getattr(self, f"{name}_min"), getattr(self, f"{name}_max")
            if not lo < hi:
                raise ValueError(f"MIT range {name}: min {lo} must be below max {hi}")


@dataclass(frozen=True, slots=True)
class MitCommand:
    position: float
    velocity: float
    kp: float
    kd: float
    torque: float


@dataclass(frozen=True, slots=True)
class MitReply:
    motor_id: int
    position: float
    velocity: float
    torque: float


def to_uint(x: float, lo: float, hi: float, bits: int, what: str) -> int:
    """Host side: the nearest integer of the field; outside [lo, hi] (or NaN) a FrameError."""
    if not lo <= x <= hi:
        raise FrameError(f"MIT {what} {x!r} outside the model's range [{lo}, {hi}]")
    top = (1 << bits) - 1
    return int(round((x - lo) * (top / (hi - lo))))      # the factor as MitCodec.command_fields has it


def to_uint_truncated(x: float, lo: float, hi: float, bits: int) -> int:
    """Module side, as the firmware's float_to_uint: clamped to the range, then truncated."""
    x = lo if x < lo else hi if x > hi else x
    return int((x - lo) * ((1 << bits) - 1) / (hi - lo))


def from_uint(v: int, lo: float, hi: float, bits: int) -> float:
    """A field the host rounded (a command): the integer's own value, its nearest."""
    return v * (hi - lo) / ((1 << bits) - 1) + lo


def from_uint_truncated(v: int, lo: float, hi: float, bits: int) -> float:
    """A field the module truncated (the reply): the centre of the values that truncate to it.

    The usual uint_to_float gives the bin's lower edge, so every reading is half a step low: at rest a
    velocity of +-4 rad/s in 12 bits reads -0.98 mrad/s, never 0, and a passive joint's friction
    compensation (its smooth sign) leans one way the whole time it stands still."""
    top = (1 << bits) - 1
    x = lo + (v + 0.5) * ((hi - lo) / top)
    return hi if x > hi else x          # the top integer is hi itself, truncated from nothing above it


def special(kind: int) -> bytes:
    return SPECIAL_PREFIX + bytes([kind])


def special_kind(data: bytes | bytearray) -> int | None:
    """ENTER/EXIT/ZERO for a special frame, else None."""
    if len(data) == COMMAND_LENGTH and data[:7] == SPECIAL_PREFIX and data[7] in (ENTER_MOTOR_MODE, EXIT_MOTOR_MODE,
                                                                                 ZERO_POSITION):
        return data[7]
    return None


def pack_command(p: int, v: int, kp: int, kd: int, t: int) -> bytes:
    return bytes((p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (kp >> 8), kp & 0xFF, kd >> 4,
                  ((kd & 0xF) << 4) | (t >> 8), t & 0xFF))


def unpack_command(data: bytes | bytearray) -> tuple[int, int, int, int, int]:
    return ((data[0] << 8) | data[1], (data[2] << 4) | (data[3] >> 4), ((data[3] & 0xF) << 8) | data[4],
            (data[5] << 4) | (data[6] >> 4), ((data[6] & 0xF) << 8) | data[7])


def pack_reply(motor_id: int, p: int, v: int, t: int) -> bytes:
    return bytes((motor_id & 0xFF, p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (t >> 8), t & 0xFF))


class MitCodec:
    """The frames of one MIT module (its CAN id, its master id, its model's ranges)."""

    def __init__(self, can_id: int, master_id: int, ranges: MitRanges):
        if not 1 <= can_id <= 0xFF or not 0 <= master_id <= 0x7FF or can_id == master_id:
            raise ValueError(f"MIT ids: CAN id {can_id} must be 1..0xFF and differ from master id {master_id}")
        self.can_id = can_id
        self.master_id = master_id
        self.r = ranges
        r = ranges
        # (2^bits - 1) / span per field, as to_uint multiplies (the same operations, in the same order).
        self._scales = tuple(((1 << bits) - 1) / (hi - lo) for bits, lo, hi in (
            (16, r.p_min, r.p_max), (12, r.v_min, r.v_max), (12, r.kp_min, r.kp_max), (12, r.kd_min, r.kd_max),
            (12, r.t_min, r.t_max)))

    def special(self, kind: int) -> can.Message:
        return codec_frame(self.can_id, special(kind), False)

    def command(self, c: MitCommand) -> can.Message:
        """The packed command.  Position and velocity are clamped where their gain is zero (the motor
        multiplies them by it: any value is the same command); everything else must be in range."""
        return self.command_fields(c.position, c.velocity, c.kp, c.kd, c.torque)

    def command_fields(self, p: float, v: float, kp: float, kd: float, t: float) -> can.Message:
        """command() from the values themselves (every joint, every cycle: no MitCommand in between);
        the same checks and rounding as to_uint, inline."""
        r = self.r
        if kp == 0.0 and p == p:
            p = r.p_min if p < r.p_min else r.p_max if p > r.p_max else p
        if kd == 0.0 and v == v:
            v = r.v_min if v < r.v_min else r.v_max if v > r.v_max else v
        if not (r.p_min <= p <= r.p_max and r.v_min <= v <= r.v_max and r.kp_min <= kp <= r.kp_max
                and r.kd_min <= kd <= r.kd_max and r.t_min <= t <= r.t_max):
            # The slow path names the field (and raises for it).
            to_uint(p, r.p_min, r.p_max, 16, "position"), to_uint(v, r.v_min, r.v_max, 12, "velocity")
            to_uint(kp, r.kp_min, r.kp_max, 12, "kp"), to_uint(kd, r.kd_min, r.kd_max, 12, "kd")
            to_uint(t, r.t_min, r.t_max, 12, "torque")
        sp, sv, skp, skd, st = self._scales
        pi = int(round((p - r.p_min) * sp))
        vi = int(round((v - r.v_min) * sv))
        kpi = int(round((kp - r.kp_min) * skp))
        kdi = int(round((kd - r.kd_min) * skd))
        ti = int(round((t - r.t_min) * st))
        data = bytes((pi >> 8, pi & 0xFF, vi >> 4, ((vi & 0xF) << 4) | (kpi >> 8), kpi & 0xFF, kdi >> 4,
                      ((kdi & 0xF) << 4) | (ti >> 8), ti & 0xFF))
        if data[7] in _SPECIAL_KINDS and data[:7] == SPECIAL_PREFIX:
            # Every field at its maximum packs as a special frame: the motor would change mode instead.
            raise FrameError("MIT command with every field at its maximum reads as a mode frame; refused")
        return codec_frame(self.can_id, data, False)

    def decode_command(self, data: bytes | bytearray) -> MitCommand:
        """Module side (a non-special 8-byte frame)."""
        if len(data) != COMMAND_LENGTH:
            raise FrameError(f"MIT command must be {COMMAND_LENGTH} bytes, got {len(data)}")
        r = self.r
        p, v, kp, kd, t = unpack_command(data)
        return MitCommand(from_uint(p, r.p_min, r.p_max, 16), from_uint(v, r.v_min, r.v_max, 12),
                          from_uint(kp, r.kp_min, r.kp_max, 12), from_uint(kd, r.kd_min, r.kd_max, 12),
                          from_uint(t, r.t_min, r.t_max, 12))

    def reply(self, position: float, velocity: float, torque: float) -> can.Message:
        """Module side: the firmware's pack_reply (saturating, truncating)."""
        r = self.r
        return codec_frame(self.master_id, pack_reply(
            self.can_id, to_uint_truncated(position, r.p_min, r.p_max, 16),
            to_uint_truncated(velocity, r.v_min, r.v_max, 12), to_uint_truncated(torque, r.t_min, r.t_max, 12)), False)

    def decode_reply(self, data: bytes | bytearray) -> MitReply:
        if len(data) != REPLY_LENGTH:
            raise FrameError(f"MIT reply must be {REPLY_LENGTH} bytes, got {len(data)}")
        r = self.r
        p = (data[1] << 8) | data[2]
        v = (data[3] << 4) | (data[4] >> 4)
        t = ((data[4] & 0xF) << 8) | data[5]
        return MitReply(data[0], from_uint_truncated(p, r.p_min, r.p_max, 16),
                        from_uint_truncated(v, r.v_min, r.v_max, 12), from_uint_truncated(t, r.t_min, r.t_max, 12))
