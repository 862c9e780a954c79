"""Host-side driver of an ODrive axis on CAN Simple (firmware_interface.odrive_protocol).

The axis is on the motor side of the joint's gear: the driver converts (q = turns 2 pi / gear,
torque at the joint = motor N m x gear) so the loop sees SI units at the joint.  The paper's modes:

- ACTIVE, PASSIVE: CLOSED_LOOP_CONTROL in TORQUE_CONTROL, Set_Input_Torque every period;
- POST_ACTIVE: ODrive's own position cascade (POSITION_CONTROL, passthrough) with the loop's hold
  gains converted to its units (pos_gain = kp / kd, vel_gain = 2 pi kd / gear^2), the loop's hold
  torque less that PD at the reading as Torque_FF; Set_Input_Pos every `hold_every` periods (the
  axis holds by itself in between; that also feeds its watchdog);
- DISABLED, BRAKED: IDLE (disarmed); ODrive's mechanical-brake output engages whenever the axis is
  not armed.

A mode is acknowledged when a heartbeat received after the request shows the axis state it needs
(CLOSED_LOOP_CONTROL or IDLE) without an error; a switch between the armed modes is a controller-mode
change the heartbeat cannot show, acknowledged at once.  Faults are the heartbeat's Axis_Error (any
bit: FAULT, ESTOP_REQUESTED: ESTOP), mapped onto the project's Fault flags where one fits; the disarm
reason is asked for (RTR Get_Error) once.  Liveness is the heartbeat's; feedback the cyclic encoder
estimates (its own clock, not the loop's SYNC).
"""
from __future__ import annotations

import math
from typing import Any

import can

from firmware_interface import odrive_protocol as op
from firmware_interface.joint_driver import ENABLED, FrameReader, FrameReading, JointDriver
from firmware_interface.odrive_protocol import AxisError, AxisState, Cmd, ControlMode
from firmware_interface.protocol import FrameError
from firmware_interface.types import (Fault, JointCommand, JointFeedback, JointStatus, Mode, ModeResult,
                                      ModuleState)

TURN = 2.0 * math.pi
_FAULT_OF = {AxisError.WATCHDOG_TIMER_EXPIRED: Fault.WATCHDOG, AxisError.VELOCITY_LIMIT_VIOLATION: Fault.OVER_VELOCITY,
             AxisError.CURRENT_LIMIT_VIOLATION: Fault.OVER_TORQUE, AxisError.POSITION_LIMIT_VIOLATION: Fault.LIMIT,
             AxisError.MISSING_ESTIMATE: Fault.ENCODER, AxisError.ESTOP_REQUESTED: Fault.ESTOP,
             AxisError.MISSING_INPUT: Fault.BAD_COMMAND, AxisError.BAD_CONFIG: Fault.BAD_COMMAND}


def faults_of(error: int) -> Fault:
    out = Fault.NONE
    for bit, f in _FAULT_OF.items():
        if error & bit:
            out |= f
    return out


def _enum_name(enum_type, value: int) -> str:
    try:
        return enum_type(value).name
    except ValueError:
        return str(value)


class OdriveFrameReader(FrameReader):
    """An ODrive axis' CAN Simple frames, at the joint (through the gear): its encoder estimates, torques
    and heartbeat, the host's torque and position inputs, axis-state and controller-mode requests."""

    _REQUESTS = (Cmd.GET_ENCODER_ESTIMATES, Cmd.GET_TORQUES, Cmd.GET_ERROR)

    def __init__(self, node: int, gear_ratio: float):
        self.node, self.gear = node, gear_ratio
        self.ids = frozenset(range(node << op.NODE_SHIFT, (node + 1) << op.NODE_SHIFT))

    def read(self, arbitration_id: int, data: bytes) -> FrameReading | None:
        node, cmd = op.split(arbitration_id)
        if node != self.node:
            return None
        # ODrive's own message names (Get_Encoder_Estimates), as the DBC has them
        name = "_".join(w.capitalize() for w in _enum_name(Cmd, cmd).split("_"))
        g = self.gear
        if cmd in self._REQUESTS and not data:
            return FrameReading(f"{name} (request)")       # an RTR: the axis answers with the data
        if cmd == Cmd.GET_ENCODER_ESTIMATES:
            pos, vel = op.unpack("<ff", data, name)
            return FrameReading(name, position=pos * TURN / g, velocity=vel * TURN / g)
        if cmd == Cmd.GET_TORQUES:
            _target, estimate = op.unpack("<ff", data, name)
            return FrameReading(name, torque=estimate * g)
        if cmd == Cmd.SET_INPUT_TORQUE:
            (torque,) = op.unpack("<f", data, name)
            return FrameReading(name, torque_command=torque * g)
        if cmd == Cmd.SET_INPUT_POS:
            _pos, _vel_ff, torque_ff = op.unpack("<fhh", data, name)
            return FrameReading(name, torque_command=torque_ff * 0.001 * g)
        if cmd == Cmd.HEARTBEAT:
            error, state, _result = op.unpack("<IBB", data, name)
            state_name = _enum_name(AxisState, state)
            return FrameReading(name, mode_ack=f"{state_name} (error {error:#x})" if error else state_name)
        if cmd == Cmd.SET_AXIS_STATE:
            (state,) = op.unpack("<I", data, name)
            return FrameReading(name, mode_command=_enum_name(AxisState, state))
        if cmd == Cmd.SET_CONTROLLER_MODE:
            (control,) = op.unpack("<I", data, name)
            return FrameReading(name, mode_command=_enum_name(ControlMode, control))
        if cmd == Cmd.ESTOP:
            return FrameReading(name, mode_command="ESTOP")
        return FrameReading(name)


class OdriveJoint(JointDriver):
    """One ODrive axis on the bus."""

    protocol = "odrive"

    def __init__(self, owner, node: int, name: str, index: int, *, gear_ratio: float, hold_kp: float,
                 hold_kd: float, max_velocity: float, watchdog_timeout: float, mechanical_brake: bool,
                 hold_every: int = 5):
        super().__init__(owner, node, name, index)
        self.gear = gear_ratio
        self.pos_gain = hold_kp / hold_kd                   # (turns/s) / turn
        self.vel_gain = TURN * hold_kd / gear_ratio ** 2    # motor N m / (turns/s)
        self.hold_kp, self.hold_kd = hold_kp, hold_kd
        self.max_velocity = max_velocity
        self.watchdog_timeout = watchdog_timeout
        self.mechanical_brake = mechanical_brake
        self.hold_every = max(1, hold_every)
        self.axis_state: AxisState | None = None
        self.axis_error = 0
        self.procedure_result = 0
        self.disarm_reason: int | None = None
        self._mode = Mode.DISABLED
        self._pending: Mode | None = None
        self._heartbeats = 0
        self._ack_after: int | None = None   # a heartbeat numbered above this one acknowledges
        self._ask_again = False              # a second heartbeat since the request contradicts it: lost
        self._estop = False
        self._torque = 0.0                   # joint N m, the latest Torque_Estimate x gear
        self._last_torque = 0.0              # joint N m, the last torque commanded
        self._hold_k = 0
        self._seq = 0

    def receive_ids(self) -> frozenset[int]:
        return frozenset(range(self.node << op.NODE_SHIFT, (self.node + 1) << op.NODE_SHIFT))

    def frame_reader(self) -> OdriveFrameReader:
        return OdriveFrameReader(self.node, self.gear)

    # Frames out -----------------------------------------------------------------------
    def _q_turns(self, q: float) -> float:
        return q * self.gear / TURN

    def _hold_frame(self, c: JointCommand) -> can.Message:
        fb = self.feedback
        q, qd = (c.position, 0.0) if fb is None else (fb.position, fb.velocity)
        ff = c.torque - self.hold_kp * (c.position - q) + self.hold_kd * qd
        self._last_torque = c.torque
        return op.set_input_pos(self.node, self._q_turns(c.position), 0.0, ff / self.gear)

    def cycle_frames(self, c: JointCommand) -> list[can.Message]:
        if self._faulted():
            return []                        # disarmed: nothing to command; the cyclic messages keep coming
        p = self._pending
        if p is not None:
            if self._ask_again:
                # The request did not reach the axis (a frame lost: a receiver's queue full, a bus error
                # the controller gave up on): asked again (Set_Axis_State is idempotent).
                self._ask_again = False
                self._ack_after = self._heartbeats
                extra = self.counters.extra
                extra["mode_requests_repeated"] = extra.get("mode_requests_repeated", 0) + 1
                return self._request_frames(p)
            if p is Mode.POST_ACTIVE and self.feedback is not None:
                # Arming to hold: where it is, until the acknowledgement brings the loop's hold torque.
                return [op.set_input_pos(self.node, self._q_turns(self.feedback.position), 0.0, 0.0)]
            if p in ENABLED:
                return [op.set_input_torque(self.node, 0.0)]
            return []
        mode = self._mode
        if c.mode is not mode:
            self.counters.refused += 1       # a command meant for another mode: never applied
            return []
        if mode is Mode.ACTIVE or mode is Mode.PASSIVE:
            self._last_torque = c.torque
            return [op.set_input_torque(self.node, c.torque / self.gear)]
        if mode is Mode.POST_ACTIVE:
            k = self._hold_k
            self._hold_k = k + 1
            return [self._hold_frame(c)] if k % self.hold_every == 0 else []
        return []

    def _controller_frames(self, mode: Mode) -> list[can.Message]:
        n = self.node
        if mode is Mode.POST_ACTIVE:
            fb = self.feedback
            q = 0.0 if fb is None else fb.position
            self._hold_k = 0
            # The input first, then the mode: the cascade never sees a stale position.
            return [op.set_pos_gain(n, self.pos_gain), op.set_vel_gains(n, self.vel_gain, 0.0),
                    op.set_input_pos(n, self._q_turns(q), 0.0, self._last_torque / self.gear),
                    op.set_controller_mode(n, ControlMode.POSITION_CONTROL)]
        return [op.set_input_torque(n, self._last_torque / self.gear),
                op.set_controller_mode(n, ControlMode.TORQUE_CONTROL)]

    def _request_frames(self, mode: Mode) -> list[can.Message]:
        """What asks an axis for `mode` that its heartbeat's state acknowledges: arming (its controller's
        mode and input first) or disarming."""
        if mode in ENABLED:
            return self._controller_frames(mode) + [op.set_axis_state(self.node, AxisState.CLOSED_LOOP_CONTROL)]
        return [op.set_axis_state(self.node, AxisState.IDLE)]

    def mode_frames(self, mode: Mode) -> list[can.Message]:
        now = self.owner.clock()
        if self._faulted():
            if mode in ENABLED:
                self._ack(mode, self._mode, ModeResult.ESTOPPED if self._estop else ModeResult.FAULTED, now)
                return []
            self._mode = mode                # disarmed already: what a faulted axis is
            self._ack(mode, mode, ModeResult.OK, now)
            self._renew(now)
            return []
        armed = self.axis_state is AxisState.CLOSED_LOOP_CONTROL
        if mode in ENABLED and armed and self._pending is None and self._mode in ENABLED:
            # A controller-mode change of an armed axis: effective on reception, not in any heartbeat.
            self._mode = mode
            self._ack(mode, mode, ModeResult.OK, now)
            self._renew(now)
            return self._controller_frames(mode)
        if mode not in ENABLED and not armed and self._pending is None:
            self._mode = mode
            self._ack(mode, mode, ModeResult.OK, now)
            self._renew(now)
            return []
        self._pending, self._ack_after, self._ask_again = mode, self._heartbeats, False
        return self._request_frames(mode)

    def clear_fault_frames(self, mask: Fault) -> list[can.Message]:
        # ODrive's Clear_Errors clears every error at once (there is no mask); the axis stays IDLE.
        self.disarm_reason = None
        return [op.clear_errors(self.node)]

    def estop_frames(self) -> list[can.Message]:
        self._estop = True
        self._pending = None
        self._renew(self.owner.clock())
        return [op.estop(self.node)]

    def estop_clear_frames(self) -> list[can.Message]:
        was = self._estop
        self._estop = False
        return [op.clear_errors(self.node)] if was else []

    # Frames in ------------------------------------------------------------------------
    def on_frame(self, msg: can.Message, stamp: float) -> bool:
        cmd = msg.arbitration_id & 0x1F
        if msg.is_remote_frame:
            return True                      # a request (ours, echoed, or another host's): not a reading
        try:
            if cmd == Cmd.GET_ENCODER_ESTIMATES:
                pos, vel = op.unpack("<ff", msg.data, "Get_Encoder_Estimates")
                self._seq = (self._seq + 1) & 0x1F
                self.feedback = JointFeedback(pos * TURN / self.gear, vel * TURN / self.gear, self._torque,
                                              False, False, False, self._seq, stamp)
                self.feedback_time = stamp
            elif cmd == Cmd.HEARTBEAT:
                error, state, result = op.unpack("<IBB", msg.data, "Heartbeat")
                self._on_heartbeat(error, state, result, stamp)
            elif cmd == Cmd.GET_TORQUES:
                _target, estimate = op.unpack("<ff", msg.data, "Get_Torques")
                self._torque = estimate * self.gear
            elif cmd == Cmd.GET_ERROR:
                _active, self.disarm_reason = op.unpack("<II", msg.data, "Get_Error")
            else:
                self.owner.counters.foreign_requests += 1    # a command to our axis from another sender
                return True
        except FrameError as exc:
            self._malformed(exc)
            return True
        self.counters.frames_in += 1
        return True

    def _on_heartbeat(self, error: int, state: int, result: int, stamp: float) -> None:
        self._heartbeats += 1
        self.heartbeat_time = stamp
        try:
            self.axis_state = AxisState(state)
        except ValueError:
            self.axis_state = AxisState.UNDEFINED
        self.axis_error, self.procedure_result = error, result
        if error and self.disarm_reason is None:
            # Why it disarmed, for the API: asked with each heartbeat until answered (a lost request or
            # answer is asked again, not forgotten).
            self.owner.send(op.rtr(self.node, Cmd.GET_ERROR))
        p = self._pending
        armed = self.axis_state is AxisState.CLOSED_LOOP_CONTROL
        if error:
            if p is not None:
                self._ack(p, Mode.BRAKED, ModeResult.FAULTED, stamp)
            self._pending = None
            self._mode = Mode.BRAKED
        elif p is not None and self._ack_after is not None and self._heartbeats > self._ack_after:
            if (p in ENABLED) == armed:
                self._pending = None
                self._mode = p
                self._ack(p, p, ModeResult.OK, stamp)
                self._hold_k = 0
            elif self._heartbeats > self._ack_after + 1:
                # (the first may have left the axis before the request reached it)
                self._ask_again = True
        elif p is None and self._mode in ENABLED and not armed:
            self._mode = Mode.DISABLED       # it disarmed by itself: the loop sees the drop-out
        self._renew(stamp)

    def _faulted(self) -> bool:
        return self._estop or bool(self.axis_error)

    def _renew(self, stamp: float) -> None:
        if self._estop or self.axis_error & AxisError.ESTOP_REQUESTED:
            state = ModuleState.ESTOP
        elif self.axis_error:
            state = ModuleState.FAULT
        elif self.axis_state is None:
            state = ModuleState.BOOT
        else:
            state = ModuleState.READY
        faults = faults_of(self.axis_error) | (Fault.ESTOP if self._estop else Fault.NONE)
        braked = self.mechanical_brake and self.axis_state is not AxisState.CLOSED_LOOP_CONTROL
        self.status = JointStatus(state, self._mode, faults, braked, True, self._heartbeats & 0xFF, 0, stamp)

    def module_snapshot(self) -> dict[str, Any]:
        return {"axis_state": None if self.axis_state is None else self.axis_state.name,
                "axis_error": [e.name for e in AxisError if e and self.axis_error & e],
                "disarm_reason": None if self.disarm_reason is None else
                [e.name for e in AxisError if e and self.disarm_reason & e],
                "procedure_result": self.procedure_result,
                "pending": None if self._pending is None else self._pending.name}
