"""The joint modules' and the base's firmware semantics, module side.

What a real module does with the protocol: mode changes with acknowledgment,
a command watchdog with a configurable reaction (latched until cleared, like
moteus' timeout or ODrive's watchdog), the e-stop latch, limits enforced in
the module, homing, parameters. The emulator in sim/ runs one instance per
node against the MuJoCo plant; the same code could be ported to a module.

Time is whatever clock the caller passes as `now` (simulated time in
lockstep, the wall clock in real time); nothing here reads a clock.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol as TypingProtocol

import can

from firmware_interface.codec import Codec, Decoded
from firmware_interface.protocol import NODE_SHIFT
from firmware_interface.types import (
    BaseCommand, BaseOdometry, BaseSpeeds, BaseStatus, BrakeRequest, ClearFaults, Estop, EstopClear, Fault,
    GripperCommand, HomingRequest, JointCommand, JointStatus, Mode, ModeAck, ModeResult,
    ModuleState, ParamRead, ParamStatus, ParamValue, ParamWrite, SetMode, WatchdogReaction,
)

ENABLED_MODES = frozenset({Mode.PASSIVE, Mode.ACTIVE, Mode.POST_ACTIVE})
# Members the frame handlers test on every frame, bound once: `ModuleState.READY` is an attribute
# lookup through the enum's metaclass (~0.3 us on the shared machine, several a frame). The same
# objects, so `is` tests are unchanged.
_BOOT, _READY = ModuleState.BOOT, ModuleState.READY
_ACTIVE, _POST_ACTIVE = Mode.ACTIVE, Mode.POST_ACTIVE
OVER_VELOCITY_FACTOR = 1.5
_CMD_MASK = (1 << NODE_SHIFT) - 1
_NO_REPLY: list = []          # shared, never appended to: what most frames are answered with
HOMING_GAIN = 20.0            # N m s/rad, the homing velocity loop
HOMING_TIMEOUT = 30.0         # s


# The members the drive's tick compares with, as module constants: an attribute of an Enum
# class costs ~0.3 us to look up (the metaclass), a global a few ns; the objects are the same.
_READY, _ESTOP, _FAULT = ModuleState.READY, ModuleState.ESTOP, ModuleState.FAULT
_PASSIVE, _POST_ACTIVE = Mode.PASSIVE, Mode.POST_ACTIVE
_HOLDING_MODES = (Mode.DISABLED, Mode.BRAKED)       # the brake holds, the drive is off
_WATCHDOG, _OVER_VELOCITY, _BAD_COMMAND = Fault.WATCHDOG, Fault.OVER_VELOCITY, Fault.BAD_COMMAND


def _clamp(x: float, lo: float, hi: float) -> float:
    """min(max(x, lo), hi), the same result for every input (NaN, signed zeros) at a quarter of
    the cost, in the drive's tick: the builtins take the generic iterable path for two arguments."""
    m = lo if lo > x else x           # max(x, lo) keeps x unless lo > x
    return hi if hi < m else m        # min(m, hi) keeps m unless hi < m


class Sensors(TypingProtocol):
    """What a module reads from its hardware each tick."""

    position: float
    velocity: float
    torque: float
    limit_lower: bool
    limit_upper: bool
    home_switch: bool


@dataclass(slots=True)
class Actuation:
    torque: float             # N m at the output, to the drive
    brake: bool               # brake engaged


# How a module's outgoing frames count for a fault that silences some of them (sim/faults.py, `silent`
# with `frames`): its feedback, its heartbeat, or neither (an EMCY, a parameter reply: silenced only by
# frames = "all").  Each firmware class says which of the first two it has and classifies its own frames.
FEEDBACK, HEARTBEAT, OTHER = "feedback", "heartbeat", "other"


class ReportOffset:
    """What a fault (sim/faults.py) adds to the position and torque a module reports, at the joint (rad,
    N m), set by the fault injector; None: nothing, what a module without a fault pays is one None test
    per frame it sends.  Its control runs on the true readings: only what goes on the bus is off."""

    report_offset: tuple[float, float] | None = None

    def reported(self, q: float, tau: float, q_scale: float = 1.0, tau_scale: float = 1.0) -> tuple[float, float]:
        """(q, tau) as reported, the offsets scaled into the module's units (motor turns, ...)."""
        o = self.report_offset
        return (q, tau) if o is None else (q + o[0] * q_scale, tau + o[1] * tau_scale)


JOINT_READ_ONLY = frozenset({"gear_ratio", "encoder_counts"})
JOINT_PARAMS = ("watchdog_timeout", "watchdog_reaction", "feedback_divider", "heartbeat_rate", "friction_b_m",
                "friction_f_c", "friction_f_s", "friction_f_tau", "kp", "kd", "position_lower", "position_upper",
                "max_torque", "max_velocity", "hold_damping", "gear_ratio", "encoder_counts")
BASE_PARAMS = ("watchdog_timeout", "feedback_divider", "heartbeat_rate", "max_speed", "max_yaw_rate")


class _Node:
    """What joints and the base share: e-stop latch, faults, heartbeat, parameters."""

    read_only: frozenset[str] = frozenset()

    def __init__(self, node: int, codec: Codec, params: dict[str, float]):
        self.node = node
        self.codec = codec
        self.params = params
        self.state = ModuleState.BOOT
        self.faults = Fault.NONE
        self.estop_latched = False
        self.heartbeat_counter = 0
        # Of a heartbeat period, how much later than the boot's announcement this module's heartbeats
        # fall: modules that boot together would otherwise all send theirs in the same SYNC's burst.
        self.heartbeat_phase = 0.0
        self._next_heartbeat = 0.0
        self._last_command = 0.0
        self._syncs = 0
        self.refused = 0

    # Parameters ------------------------------------------------------------
    def _param_reply(self, name: str, status: ParamStatus) -> can.Message:
        value = self.params.get(name, 0.0)
        return self.codec.param_value(self.node, ParamValue(name, value, status))

    def _write_param(self, w: ParamWrite) -> can.Message:
        if w.name not in self.params:
            return self._param_reply(w.name, ParamStatus.UNKNOWN_PARAMETER)
        if w.name in self.read_only:
            return self._param_reply(w.name, ParamStatus.READ_ONLY)
        status = self._check_param(w.name, w.value)
        if status is ParamStatus.OK:
            self.params[w.name] = w.value
        return self._param_reply(w.name, status)

    def _check_param(self, name: str, value: float) -> ParamStatus:
        return ParamStatus.OK

    # Faults and e-stop -----------------------------------------------------
    def _estop(self) -> None:
        self.estop_latched = True
        self.faults |= Fault.ESTOP
        self.state = ModuleState.ESTOP
        self._on_safe_stop()

    def _estop_clear(self) -> None:
        self.estop_latched = False
        self.faults &= ~Fault.ESTOP
        self.state = ModuleState.FAULT if self.faults else ModuleState.READY

    def _trip(self, fault: Fault) -> None:
        # Announced at once (the next poll), not at the next heartbeat slot up to 100 ms later:
        # the host reacts to a module's fault from its heartbeat.
        self._next_heartbeat = -math.inf
        self.faults |= fault
        if self.state is not ModuleState.ESTOP:
            self.state = ModuleState.FAULT
        self._on_fault(fault)

    def _clear(self, mask: Fault) -> None:
        self.faults &= ~(mask & ~Fault.ESTOP)   # only ESTOP_CLEAR clears the e-stop
        if self.state is ModuleState.FAULT and not self.faults:
            self.state = ModuleState.READY
            self._on_faults_cleared()

    def _on_safe_stop(self) -> None: ...
    def _on_fault(self, fault: Fault) -> None: ...
    def _on_faults_cleared(self) -> None: ...

    def _common(self, d: Decoded, now: float) -> list[can.Message] | None:
        """Handle what every node handles; None when the frame is not one of those."""
        p = d.payload
        if isinstance(p, Estop):
            self._estop()
            return [self.status_frame()]
        if isinstance(p, EstopClear):
            if self.estop_latched:
                self._estop_clear()
                return [self.status_frame()]
            return []
        if d.node != self.node:
            return []
        if isinstance(p, ClearFaults):
            self._clear(p.mask)
            return [self.status_frame()]
        if isinstance(p, ParamRead):
            known = p.name in self.params
            return [self._param_reply(p.name, ParamStatus.OK if known else ParamStatus.UNKNOWN_PARAMETER)]
        if isinstance(p, ParamWrite):
            return [self._write_param(p)]
        return None

    def status_frame(self) -> can.Message:
        raise NotImplementedError

    frame_kinds = frozenset({FEEDBACK, HEARTBEAT})
    _feedback_cmds: frozenset[int] = frozenset()
    _heartbeat_cmd = -1

    def frame_kind(self, msg: can.Message) -> str:
        """One of its own frames: feedback, heartbeat or other (the fault injector's `silent`)."""
        cmd = msg.arbitration_id & _CMD_MASK
        return FEEDBACK if cmd in self._feedback_cmds else HEARTBEAT if cmd == self._heartbeat_cmd else OTHER

    def poll(self, now: float) -> list[can.Message]:
        """The heartbeat, when it is due."""
        booting = self.state is _BOOT
        if booting:
            self.state = _READY
            self._last_command = now
        if now + 1e-12 < self._next_heartbeat:
            return _NO_REPLY
        period = 1.0 / max(self.params["heartbeat_rate"], 1e-3)
        self._next_heartbeat = now + period * (1.0 + self.heartbeat_phase if booting else 1.0)
        frame = self.status_frame()
        self.heartbeat_counter = (self.heartbeat_counter + 1) & 0xFF
        return [frame]

    def _sync_due(self, counter: int) -> bool:
        # Count SYNCs received rather than use the 8-bit counter, which wraps unevenly.
        due = self._syncs % max(1, int(self.params["feedback_divider"])) == 0
        self._syncs += 1
        return due


class JointFirmware(_Node):
    """One joint module's protocol handler and drive logic."""

    read_only = JOINT_READ_ONLY
    has_brake = True

    def __init__(self, node: int, spec, codec: Codec, *, watchdog_timeout: float = 0.05,
                 watchdog_reaction: WatchdogReaction = WatchdogReaction.BRAKE, heartbeat_rate: float = 10.0,
                 hold_damping: float = 5.0, homed: bool = True):
        params = {
            "watchdog_timeout": watchdog_timeout, "watchdog_reaction": float(watchdog_reaction),
            "feedback_divider": 1.0, "heartbeat_rate": heartbeat_rate,
            "friction_b_m": spec.b_m, "friction_f_c": spec.f_c, "friction_f_s": spec.f_s,
            "friction_f_tau": spec.f_tau, "kp": 0.0, "kd": 0.0,
            "position_lower": spec.lower, "position_upper": spec.upper, "max_torque": spec.max_torque,
            "max_velocity": spec.max_velocity, "hold_damping": hold_damping,
            "gear_ratio": spec.gear_ratio, "encoder_counts": float(spec.encoder_counts),
        }
        super().__init__(node, codec, params)
        joint = codec.protocol.joint
        self._feedback_cmds = frozenset({joint["FEEDBACK"].cmd})
        self._heartbeat_cmd = joint["HEARTBEAT"].cmd
        self.name = spec.name
        self.mode = Mode.DISABLED
        self.brake = True
        self.homed = homed
        self.command: JointCommand | None = None
        # The torque of the last setpoint of the mode the module left, applied until the new mode's first
        # setpoint (None: nothing to carry); and whether the brake stays on until that setpoint
        self._carried_torque: float | None = None
        self._brake_until_setpoint = False
        self.hold_position = 0.0
        self.position_offset = 0.0    # set by homing
        self.feedback_seq = 0
        self._homing: HomingRequest | None = None
        self._homing_started = 0.0
        self._last_position = 0.0
        self._reaction_damped = False
        self._feedback_layout = codec.protocol.joint["FEEDBACK"]
        self._feedback_range = {name: (sig.minimum, sig.maximum)
                                for name, sig in self._feedback_layout.by_name.items()}
        self._sensor_ranges = tuple(self._feedback_range[n] for n in ("position", "velocity", "torque"))

    # Frames in ---------------------------------------------------------------
    def receive(self, d: Decoded, now: float) -> list[can.Message]:
        """Handle one decoded frame addressed to this node or broadcast; return the replies."""
        p = d.payload
        if type(p) is JointCommand and d.node == self.node:     # the cycle's frame: straight to it
            self._on_command(p, now)
            return _NO_REPLY
        common = self._common(d, now)
        if common is not None:
            return common
        p = d.payload
        if isinstance(p, JointCommand):
            self._on_command(p, now)
            return []
        if isinstance(p, SetMode):
            return [self._on_set_mode(p, now)]
        if isinstance(p, BrakeRequest):
            self._on_brake(p)
            return [self.status_frame()]
        if isinstance(p, HomingRequest):
            self._on_homing(p, now)
            return [self.status_frame()]
        return []

    def _on_command(self, c: JointCommand, now: float) -> None:
        if self.state is not _READY or c.mode != self.mode or self.mode not in ENABLED_MODES:
            self.refused += 1
            return
        lo, hi = self.params["position_lower"], self.params["position_upper"]
        if self.mode is _ACTIVE and not (lo - 0.05 <= c.position <= hi + 0.05):
            self._trip(Fault.BAD_COMMAND)
            return
        self.command = c
        self._last_command = now
        self._carried_torque = None
        if self.mode is _POST_ACTIVE:
            self.brake = c.brake
        elif self._brake_until_setpoint:
            self.brake = False
        self._brake_until_setpoint = False

    def _mode_result(self, target: Mode) -> ModeResult:
        if self.state is ModuleState.ESTOP or self.estop_latched:
            return ModeResult.OK if target in (Mode.BRAKED, Mode.DISABLED) else ModeResult.ESTOPPED
        if self.state is ModuleState.FAULT:
            return ModeResult.OK if target in (Mode.BRAKED, Mode.DISABLED) else ModeResult.FAULTED
        if self.state is ModuleState.BOOT:
            return ModeResult.ILLEGAL_TRANSITION
        if self._homing is not None and target in ENABLED_MODES and target is not self.mode:
            return ModeResult.ILLEGAL_TRANSITION
        if target in (Mode.ACTIVE, Mode.POST_ACTIVE) and not self.homed:
            return ModeResult.NOT_HOMED
        return ModeResult.OK

    def _on_set_mode(self, r: SetMode, now: float) -> can.Message:
        result = self._mode_result(r.mode)
        if result is ModeResult.OK:
            self._enter(r.mode, now)
        return self.codec.mode_ack(self.node, ModeAck(r.mode, self.mode, r.token, result))

    def _enter(self, mode: Mode, now: float) -> None:
        if mode is self.mode:
            return
        # Bumpless entry.  The host learns of the switch from the MODE_ACK and only then sends setpoints
        # of the new mode (one of the old mode is refused): a cycle in lockstep, more when the host runs
        # late.  Limp in that gap, a joint falls under gravity (OVER_VELOCITY within ~20 ms at J3/J4), so
        # a module leaving an enabled mode keeps the torque of its last setpoint, and one leaving a
        # holding mode keeps its brake on, until the new mode's first setpoint arrives.
        carried = self.command.torque if self.command is not None and self.mode in ENABLED_MODES else None
        self.mode = mode
        self.command = None
        self._last_command = now            # the watchdog starts at the switch
        self.hold_position = self._last_position
        enabled = mode in ENABLED_MODES
        self._carried_torque = carried if enabled else None
        self._brake_until_setpoint = enabled and carried is None and self.brake
        self.brake = not enabled or self._brake_until_setpoint

    def _on_brake(self, b: BrakeRequest) -> None:
        if b.engage:
            self.brake = True
            if self.mode in (Mode.PASSIVE, Mode.ACTIVE):
                self._enter(Mode.BRAKED, self._last_command)
        elif self.mode in (Mode.DISABLED, Mode.POST_ACTIVE) and self.state is ModuleState.READY:
            self.brake = False
        else:
            self.refused += 1

    def _on_homing(self, h: HomingRequest, now: float) -> None:
        if not h.start:
            self._homing = None
            return
        if self.state is not ModuleState.READY or self.mode not in (Mode.ACTIVE, Mode.POST_ACTIVE):
            self.refused += 1
            return
        self._homing = h
        self._homing_started = now
        self.homed = False

    # Faults ------------------------------------------------------------------
    def _on_fault(self, fault: Fault) -> None:
        self._homing = None
        if int(self.params["watchdog_reaction"]) == WatchdogReaction.DAMPED_HOLD and not self.estop_latched:
            self._reaction_damped = True
            self.brake = False
        else:
            self._on_safe_stop()

    def _on_safe_stop(self) -> None:
        self._homing = None
        self._reaction_damped = False
        self.mode = Mode.BRAKED
        self.brake = True
        self.command = None
        self._carried_torque = None
        self._brake_until_setpoint = False

    def _on_faults_cleared(self) -> None:
        # A cleared module waits, braked, for the host to choose a mode again.
        self._on_safe_stop()

    def _check_param(self, name: str, value: float) -> ParamStatus:
        p = self.params
        if name == "position_lower" and value >= p["position_upper"]:
            return ParamStatus.OUT_OF_RANGE
        if name == "position_upper" and value <= p["position_lower"]:
            return ParamStatus.OUT_OF_RANGE
        if name == "watchdog_reaction" and value not in (0.0, 1.0):
            return ParamStatus.OUT_OF_RANGE
        return ParamStatus.OK

    # The drive, every tick ---------------------------------------------------
    def actuate(self, now: float, s: Sensors) -> Actuation:
        """The torque and brake the module applies now, given its sensors."""
        q = s.position - self.position_offset
        self._last_position = q
        if self.state is _READY and self.mode in ENABLED_MODES:
            if now - self._last_command > self.params["watchdog_timeout"]:
                self._trip(_WATCHDOG)
            elif abs(s.velocity) > OVER_VELOCITY_FACTOR * self.params["max_velocity"]:
                self._trip(_OVER_VELOCITY)
        if self.state is _ESTOP or self.mode in _HOLDING_MODES and not self._reaction_damped:
            return Actuation(0.0, self.brake)
        if self.state is _FAULT:
            if self._reaction_damped:
                return Actuation(self._limit(-self.params["hold_damping"] * s.velocity, q, s), False)
            return Actuation(0.0, True)
        if self._homing is not None:
            return Actuation(self._homing_torque(now, q, s), False)
        return Actuation(self._limit(self._law(q, s), q, s), self.brake)

    def _law(self, q: float, s: Sensors) -> float:
        c = self.command
        kp, kd = self.params["kp"], self.params["kd"]
        if c is None:
            # Entered the mode, no setpoint yet: the carried torque, and the hold on the entry angle where
            # gains are set (ACTIVE and POST_ACTIVE; PASSIVE applies torque only).
            tau = self._carried_torque or 0.0
            if self.mode is _PASSIVE:
                return tau
            return tau + kp * (self.hold_position - q) - kd * s.velocity
        if self.mode is _PASSIVE:
            return c.torque
        return c.torque + kp * (c.position - q) + kd * (c.velocity - s.velocity)

    def _limit(self, torque: float, q: float, s: Sensors) -> float:
        """Saturate, and never push further into a limit."""
        if not math.isfinite(torque):
            self._trip(_BAD_COMMAND)
            return 0.0
        tmax = self.params["max_torque"]
        torque = _clamp(torque, -tmax, tmax)
        if (s.limit_lower or q <= self.params["position_lower"]) and torque < 0:
            torque = 0.0
        if (s.limit_upper or q >= self.params["position_upper"]) and torque > 0:
            torque = 0.0
        return torque

    def _homing_torque(self, now: float, q: float, s: Sensors) -> float:
        h = self._homing
        if s.home_switch:
            # Zero the encoder on the switch; hold there in the current mode.
            self.position_offset = s.position
            self.homed = True
            self._homing = None
            self.hold_position = 0.0
            self.command = None
            return 0.0
        if now - self._homing_started > HOMING_TIMEOUT or s.limit_lower or s.limit_upper:
            self._trip(Fault.HOMING_FAILED)
            return 0.0
        return HOMING_GAIN * (h.direction * h.speed - s.velocity)

    # Frames out --------------------------------------------------------------
    def on_sync(self, counter: int, now: float, s: Sensors) -> list[can.Message]:
        """Feedback after a SYNC (every feedback_divider-th)."""
        if self.state is _BOOT or not self._sync_due(counter):
            return _NO_REPLY
        # A real sensor saturates at its range; so does the frame. A value inside its range is its own
        # saturation (the usual case, tested inline: three calls a frame saved); NaN fails the test.
        (p_lo, p_hi), (v_lo, v_hi), (t_lo, t_hi) = self._sensor_ranges
        position = s.position - self.position_offset
        if not p_lo <= position <= p_hi:
            position = self._saturate("position", position)
        velocity = s.velocity
        if not v_lo <= velocity <= v_hi:
            velocity = self._saturate("velocity", velocity)
        torque = s.torque
        if not t_lo <= torque <= t_hi:
            torque = self._saturate("torque", torque)
        seq = self.feedback_seq
        self.feedback_seq = (seq + 1) % 32
        return [self.codec.feedback_frame(self.node, position, velocity, torque, s.limit_lower, s.limit_upper,
                                          s.home_switch, seq)]

    def _saturate(self, signal: str, value: float) -> float:
        lo, hi = self._feedback_range[signal]
        if value != value:          # NaN from a broken sensor: report the fault, send a neutral value
            self._trip(Fault.ENCODER)
            return 0.0
        return min(max(value, lo), hi)

    def status(self) -> JointStatus:
        return JointStatus(self.state, self.mode, self.faults, self.brake, self.homed, self.heartbeat_counter,
                           self.codec.protocol.version)

    def status_frame(self) -> can.Message:
        return self.codec.heartbeat(self.node, self.status())


class BaseFirmware(_Node):
    """The tracked base's controller: velocity commands, odometry, the gripper."""

    def __init__(self, codec: Codec, *, max_speed: float, max_yaw_rate: float, max_accel: float,
                 max_yaw_accel: float, watchdog_timeout: float = 0.1, heartbeat_rate: float = 10.0,
                 feedback_divider: int = 1):
        params = {"watchdog_timeout": watchdog_timeout, "feedback_divider": float(feedback_divider),
                  "heartbeat_rate": heartbeat_rate, "max_speed": max_speed, "max_yaw_rate": max_yaw_rate}
        super().__init__(codec.base_node, codec, params)
        base = codec.protocol.base
        self._feedback_cmds = frozenset({base["ODOMETRY"].cmd, base["SPEEDS"].cmd})
        self._heartbeat_cmd = base["HEARTBEAT"].cmd
        self.max_accel = max_accel
        self.max_yaw_accel = max_yaw_accel
        self.command = BaseCommand(0.0, 0.0, False)
        self.speed = 0.0
        self.yaw_rate = 0.0
        self.gripper_closed = False
        self.knob_turned = False
        self.odometry_seq = 0
        self._gripper_actions: list[GripperCommand] = []
        self._last_tick: float | None = None

    def receive(self, d: Decoded, now: float) -> list[can.Message]:
        common = self._common(d, now)
        if common is not None:
            return common
        p = d.payload
        if isinstance(p, BaseCommand):
            if self.state is ModuleState.READY:
                self.command = p
                self._last_command = now
            else:
                self.refused += 1
        elif isinstance(p, GripperCommand):
            if self.state is ModuleState.READY:
                self._gripper_actions.append(p)
            else:
                self.refused += 1
        return []

    def _on_safe_stop(self) -> None:
        self.command = BaseCommand(0.0, 0.0, False)

    def _on_fault(self, fault: Fault) -> None:
        self._on_safe_stop()

    def take_gripper_actions(self) -> list[GripperCommand]:
        actions, self._gripper_actions = self._gripper_actions, []
        return actions

    def actuate(self, now: float) -> tuple[float, float]:
        """The body speed and yaw rate the track controller drives now (ramped, limited)."""
        since = 0.0 if self._last_tick is None else now - self._last_tick
        dt = since if since > 0.0 else 0.0       # max(0.0, since), without the builtin's cost
        self._last_tick = now
        if self.state is _READY and self.command.enable and \
                now - self._last_command > self.params["watchdog_timeout"]:
            self._trip(_WATCHDOG)
        c = self.command
        want_v = want_w = 0.0
        if self.state is _READY and c.enable:
            vmax, wmax = self.params["max_speed"], self.params["max_yaw_rate"]
            want_v = _clamp(c.speed, -vmax, vmax)
            want_w = _clamp(c.yaw_rate, -wmax, wmax)
        self.speed = _ramp(self.speed, want_v, self.max_accel * dt)
        self.yaw_rate = _ramp(self.yaw_rate, want_w, self.max_yaw_accel * dt)
        if self.state is _ESTOP:
            self.speed = self.yaw_rate = 0.0          # e-stop: the tracks' brakes, at once
        return self.speed, self.yaw_rate

    def on_sync(self, counter: int, now: float, odometry: tuple[float, float, float],
                speeds: BaseSpeeds) -> list[can.Message]:
        if self.state is _BOOT or not self._sync_due(counter):
            return _NO_REPLY
        x, y, yaw = odometry
        frames = [self.codec.odometry(BaseOdometry(x, y, yaw, self.odometry_seq)), self.codec.base_speeds(speeds)]
        self.odometry_seq = (self.odometry_seq + 1) % 256
        return frames

    def status_frame(self) -> can.Message:
        return self.codec.base_heartbeat(BaseStatus(self.state, self.faults, self.gripper_closed, self.knob_turned,
                                                    self.heartbeat_counter, self.codec.protocol.version))


def _ramp(current: float, target: float, step: float) -> float:
    # min(target, current + step) and max(target, current - step), without the builtins' cost
    if target > current:
        up = current + step
        return up if up < target else target
    down = current - step
    return down if down > target else target
