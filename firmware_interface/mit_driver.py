"""Host-side driver of an MIT-mode actuator (firmware_interface.mit_protocol).

What the module offers, and how the paper's modes map onto it:

- ACTIVE, PASSIVE: motor mode, kp = kd = 0, the loop's torque every period.
- POST_ACTIVE: motor mode with the module's own PD about the held angle (the loop's hold gains,
  which the model's kp/kd ranges must carry) and the loop's hold torque less that PD at the
  reading it was computed from as the feed-forward: at that reading the module applies exactly the
  loop's torque, and between readings its own PD holds on its own (faster) sensor.
- DISABLED, BRAKED: rest mode (exit motor mode); the brake, where the module has a power-off one
  (`brake_on_rest`), is engaged by rest mode itself.

What it lacks, and what the driver does instead:

- No heartbeat and no state in the reply: the driver is the module's state machine.  A mode is
  acknowledged when the reply to the frame that asked for it arrives (the module answers every
  frame it receives, in order); a status object is renewed every `STATUS_EVERY` replies, so the
  loop's heartbeat check sees a live module exactly while replies come.
- A reply only when commanded: every period gets a frame, the rest modes too (the exit frame,
  which is idempotent), so the position is always fresh.
- No watchdog in the common firmware: if the host stops, the module keeps its last command.  The
  host catches the module's silence by the loop's feedback staleness (`stale_feedback_cycles`,
  5 periods: 10 ms at 500 Hz) and safe-stops; the module's side of a dead host is not covered.
- No fault reporting: the driver trips OVER_VELOCITY itself (|qdot| > 1.5 max velocity, as the
  project's modules do) and sends the module to rest; a malformed reply (length, foreign id byte)
  is counted and dropped.
"""
from __future__ import annotations

from typing import Any

import can

from firmware_interface.joint_driver import ENABLED, FrameReader, FrameReading, JointDriver
from firmware_interface.mit_protocol import (ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, ZERO_POSITION, MitCodec,
                                             MitRanges, special_kind)
from firmware_interface.protocol import FrameError
from firmware_interface.types import (Fault, JointCommand, JointFeedback, JointStatus, Mode, ModeResult,
                                      ModuleState)

STATUS_EVERY = 10           # replies per renewed status (the loop's heartbeat check counts cycles)
# Enum members bound once: an Enum class attribute costs ~0.3 us to look up, every joint every cycle.
_ACTIVE, _PASSIVE, _POST_ACTIVE = Mode.ACTIVE, Mode.PASSIVE, Mode.POST_ACTIVE
OVER_VELOCITY_FACTOR = 1.5
_REST_MODES = (Mode.DISABLED, Mode.BRAKED)


_SPECIAL_NAMES = {ENTER_MOTOR_MODE: ("Enter_Motor_Mode", "MOTOR"), EXIT_MOTOR_MODE: ("Exit_Motor_Mode", "REST"),
                  ZERO_POSITION: ("Zero_Position", None)}


class MitFrameReader(FrameReader):
    """An MIT module's frames: the host's command or mode frame on its CAN id, its reply on the master
    id (told from the other modules' by the motor id in its first byte).  The reply carries no mode:
    the one that answers a mode frame acknowledges it (the module answers every frame, in order), so
    the reader keeps the mode frame it last saw."""

    def __init__(self, codec: MitCodec):
        self.codec = codec
        self.ids = frozenset({codec.can_id, codec.master_id})
        self._asked: str | None = None

    def read(self, arbitration_id: int, data: bytes) -> FrameReading | None:
        c = self.codec
        if arbitration_id == c.master_id:
            if not data or data[0] != c.can_id:
                return None
            r = c.decode_reply(data)
            ack, self._asked = self._asked, None
            return FrameReading("MIT_Reply", position=r.position, velocity=r.velocity, torque=r.torque, mode_ack=ack)
        kind = special_kind(data)
        if kind is not None:
            name, mode = _SPECIAL_NAMES[kind]
            self._asked = mode
            # rest: the motor's current off, which is what the host then commands
            return FrameReading(name, mode_command=mode, torque_command=0.0 if kind == EXIT_MOTOR_MODE else None)
        cmd = c.decode_command(data)
        return FrameReading("MIT_Command", torque_command=cmd.torque)


class MitJoint(JointDriver):
    """One MIT module on the bus."""

    protocol = "mit"

    def __init__(self, owner, node: int, name: str, index: int, *, master_id: int, ranges: MitRanges,
                 hold_kp: float, hold_kd: float, max_velocity: float, brake_on_rest: bool, model: str = "MIT"):
        super().__init__(owner, node, name, index)
        for what, g, lo, hi in (("kp", hold_kp, ranges.kp_min, ranges.kp_max), ("kd", hold_kd, ranges.kd_min,
                                                                                 ranges.kd_max)):
            if not lo <= g <= hi:
                raise ValueError(f"{name}: the hold gain {what} = {g} is outside MIT model {model}'s range "
                                 f"[{lo}, {hi}]: the module cannot hold with it (lower post_active.{what} "
                                 f"or describe the model's real range)")
        self.codec = MitCodec(node, master_id, ranges)
        self.model = model
        self.hold_kp, self.hold_kd = hold_kp, hold_kd
        self.over_velocity = OVER_VELOCITY_FACTOR * max_velocity
        self.brake_on_rest = brake_on_rest
        self.motor_mode = False          # what the module was last told (and answered): motor or rest
        self._state = ModuleState.BOOT
        self._faults = Fault.NONE
        self._mode = Mode.DISABLED       # acknowledged
        self._pending: Mode | None = None
        self._sent = 0                   # frames sent to the module (each is answered)
        self._replies = 0
        self._ack_at: int | None = None  # the reply count that answers the pending mode frame
        self._seq = 0
        self._since_status = 0

    def receive_ids(self) -> frozenset[int]:
        return frozenset({self.codec.master_id})

    def frame_reader(self) -> MitFrameReader:
        return MitFrameReader(self.codec)

    # Frames out -------------------------------------------------------------------
    def _frame(self, msg: can.Message) -> can.Message:
        self._sent += 1
        return msg

    def _rest(self) -> can.Message:
        # A fresh message each time: the frame object is the sender's (taps stamp it).
        return self._frame(self.codec.special(EXIT_MOTOR_MODE))

    def _hold_here(self) -> can.Message:
        fb = self.feedback
        q = 0.0 if fb is None else fb.position
        return self._frame(self.codec.command_fields(q, 0.0, self.hold_kp, self.hold_kd, 0.0))

    def cycle_frames(self, c: JointCommand) -> list[can.Message]:
        if self._state is ModuleState.FAULT or self._state is ModuleState.ESTOP:
            return [self._rest()]
        pending = self._pending
        if pending is not None:
            # Until the module answered the mode frame, keep it where the request put it: a motor-mode
            # request holds the joint where it is, a rest request keeps it resting.
            return [self._hold_here() if pending in ENABLED else self._rest()]
        mode = self._mode
        if c.mode is not mode:
            self.counters.refused += 1      # a command meant for another mode: never applied
            return [self._hold_here() if mode in ENABLED else self._rest()]
        if mode is _ACTIVE or mode is _PASSIVE:
            f = self.codec.command_fields(c.position, c.velocity, 0.0, 0.0, c.torque)
        elif mode is _POST_ACTIVE:
            f = self.codec.command_fields(*self._hold(c))
        else:
            return [self._rest()]
        self._sent += 1                 # counted once built: a refused value (FrameError) sends nothing
        return [f]

    def _hold(self, c: JointCommand) -> tuple[float, float, float, float, float]:
        fb = self.feedback
        kp, kd = self.hold_kp, self.hold_kd
        q, qd = (c.position, 0.0) if fb is None else (fb.position, fb.velocity)
        ff = c.torque - kp * (c.position - q) + kd * qd
        r = self.codec.r
        if not r.t_min <= ff <= r.t_max:
            # The module saturates the sum anyway; a feed-forward at its range's end is still a command.
            self.counters.extra["hold_ff_clamped"] = self.counters.extra.get("hold_ff_clamped", 0) + 1
            ff = r.t_min if ff < r.t_min else r.t_max
        return c.position, 0.0, kp, kd, ff

    def mode_frames(self, mode: Mode) -> list[can.Message]:
        now = self.owner.clock()
        if self._state is ModuleState.FAULT or self._state is ModuleState.ESTOP:
            if mode in ENABLED:
                result = ModeResult.FAULTED if self._state is ModuleState.FAULT else ModeResult.ESTOPPED
                self._ack(mode, self._mode, result, now)
                self._renew(now)
                return []
            self._mode = mode           # braked / disabled: what a faulted module is anyway (at rest)
            self._ack(mode, mode, ModeResult.OK, now)
            self._renew(now)
            return []
        if mode in ENABLED and self.motor_mode and self._pending is None:
            # Motor mode already: the paper's modes differ only in the host's commands.
            self._mode = mode
            self._ack(mode, mode, ModeResult.OK, now)
            self._renew(now)
            return []
        if mode not in ENABLED and not self.motor_mode and self._pending is None:
            self._mode = mode
            self._ack(mode, mode, ModeResult.OK, now)
            self._renew(now)
            return []
        self._pending = mode
        frame = self._frame(self.codec.special(ENTER_MOTOR_MODE if mode in ENABLED else EXIT_MOTOR_MODE))
        self._ack_at = self._sent
        return [frame]

    def zero_position_frames(self) -> list[can.Message]:
        """The present angle becomes 0 (the module's own homing). Only at rest, as the firmware asks."""
        if self.motor_mode:
            raise ValueError(f"{self.name}: zero the MIT module's position in rest mode only")
        return [self._frame(self.codec.special(ZERO_POSITION))]

    def clear_fault_frames(self, mask: Fault) -> list[can.Message]:
        self._faults &= ~(mask & ~Fault.ESTOP)
        if self._state is ModuleState.FAULT and not self._faults:
            self._state = ModuleState.READY
            self._mode = Mode.BRAKED
        self._renew(self.owner.clock())
        return [self._rest()]

    def estop_frames(self) -> list[can.Message]:
        self._state = ModuleState.ESTOP
        self._faults |= Fault.ESTOP
        self._pending = None
        self._mode = Mode.BRAKED
        self.motor_mode = False
        self._renew(self.owner.clock())
        return [self._rest()]

    def estop_clear_frames(self) -> list[can.Message]:
        if self._state is ModuleState.ESTOP:
            self._faults &= ~Fault.ESTOP
            self._state = ModuleState.FAULT if self._faults else ModuleState.READY
            self._renew(self.owner.clock())
        return []

    # Frames in -------------------------------------------------------------------
    def on_frame(self, msg: can.Message, stamp: float) -> bool:
        data = msg.data
        if not data or data[0] != self.node:
            return False                 # another MIT module's reply on the shared master id
        try:
            r = self.codec.decode_reply(data)
        except FrameError as exc:
            self._malformed(exc)
            return True
        self.counters.frames_in += 1
        self._replies += 1
        self._seq = (self._seq + 1) & 0x1F
        self.feedback = JointFeedback(r.position, r.velocity, r.torque, False, False, False, self._seq, stamp)
        self.feedback_time = stamp
        self.heartbeat_time = stamp
        changed = False
        if self._state is ModuleState.BOOT:
            self._state = ModuleState.READY
            changed = True
        if self._pending is not None and self._ack_at is not None and self._replies >= self._ack_at:
            mode, self._pending, self._ack_at = self._pending, None, None
            self.motor_mode = mode in ENABLED
            self._mode = mode
            self._ack(mode, mode, ModeResult.OK, stamp)
            changed = True
        if self.motor_mode and abs(r.velocity) > self.over_velocity and self._state is ModuleState.READY:
            self._trip(Fault.OVER_VELOCITY)
            changed = True
        self._since_status += 1
        if changed or self._since_status >= STATUS_EVERY or self.status is None:
            self._renew(stamp)
        return True

    def _trip(self, fault: Fault) -> None:
        # The module cannot tell: the host's reaction is the module's rest mode (its brake, if any).
        self._faults |= fault
        self._state = ModuleState.FAULT
        self._pending = None
        self._mode = Mode.BRAKED
        self.motor_mode = False          # told at the next period: every frame to a faulted module is a rest frame

    def _renew(self, stamp: float) -> None:
        self._since_status = 0
        braked = self.brake_on_rest and not (self.motor_mode and self._state is ModuleState.READY)
        self.status = JointStatus(self._state, self._mode, self._faults, braked, True, self._replies & 0xFF, 0, stamp)

    def module_snapshot(self) -> dict[str, Any]:
        return {"model": self.model, "motor_mode": self.motor_mode, "master_id": self.codec.master_id,
                "pending": None if self._pending is None else self._pending.name}
