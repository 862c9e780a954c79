"""An ODrive axis on CAN Simple, module side, as ODrive's firmware (0.6) documents its behaviour.

Run by the emulator (sim/emulator.py) against the same joint physics as the project's own modules;
the axis sits on the motor side of the joint's gear (`gear_ratio`): its units are motor turns, turns/s
and motor N m.  What it does:

- IDLE at power-up (the mechanical brake, where there is one, engaged whenever the axis is not armed);
  Set_Axis_State(CLOSED_LOOP_CONTROL) arms it (refused, procedure result INVALID_STATE, while an error
  is active), IDLE disarms;
- Set_Controller_Mode chooses torque or position control (input mode passthrough); Set_Input_Torque
  and Set_Input_Pos (position, Vel_FF, Torque_FF) set the inputs; position control is ODrive's cascade
  vel_setpoint = pos_gain (input_pos - pos) + vel_ff, torque = vel_gain (vel_setpoint - vel) + torque_ff
  (the velocity integrator at 0), gains from Set_Pos_Gain / Set_Vel_Gains;
- every frame addressed to the axis feeds its watchdog (can_simple.cpp: `axis.watchdog_feed()` before
  the command switch); armed with the watchdog enabled and nothing heard for `watchdog_timeout`, it
  latches WATCHDOG_TIMER_EXPIRED and disarms; so do Estop (ESTOP_REQUESTED) and a velocity beyond
  vel_limit x vel_limit_tolerance (VELOCITY_LIMIT_VIOLATION); Clear_Errors clears them, leaving it IDLE;
- cyclic messages on its own clock: Heartbeat (error, state, procedure result, trajectory done),
  Get_Encoder_Estimates, Get_Torques, at their configured periods; RTR requests of
  Get_Encoder_Estimates and Get_Error are answered;
- the torque is the motor's (Kt times current): it reports the torque it applies, not a link-side
  sensor's.

Time is the caller's `now`; nothing here reads a clock.
"""
from __future__ import annotations

import math

import can

from firmware_interface import odrive_protocol as op
from firmware_interface.module_firmware import FEEDBACK, HEARTBEAT, OTHER, Actuation, ReportOffset, Sensors
from firmware_interface.odrive_protocol import AxisError, AxisState, Cmd, ControlMode, ProcedureResult
from firmware_interface.protocol import FrameError

_NO_REPLY: list = []
TURN = 2.0 * math.pi


class OdriveFirmware(ReportOffset):
    """One ODrive axis (one joint) on the bus."""

    protocol = "odrive"
    frame_kinds = frozenset({FEEDBACK, HEARTBEAT})
    _KINDS = {Cmd.HEARTBEAT: HEARTBEAT, Cmd.GET_ENCODER_ESTIMATES: FEEDBACK, Cmd.GET_TORQUES: FEEDBACK}

    def __init__(self, node: int, gear_ratio: float, max_torque: float, max_velocity: float, *,
                 heartbeat_rate_ms: int = 100, encoder_rate_ms: int = 10, torques_rate_ms: int = 0,
                 watchdog_timeout: float = 0.05, enable_watchdog: bool = True, mechanical_brake: bool = True,
                 vel_limit_tolerance: float = 1.5, name: str = "ODrive"):
        self.node = node
        self.name = name
        self.gear = gear_ratio
        self.torque_lim = max_torque / gear_ratio            # motor N m (its current limit times Kt)
        self.vel_limit = max_velocity * gear_ratio / TURN   # motor turns/s
        self.vel_limit_tolerance = vel_limit_tolerance
        self.rates = {Cmd.HEARTBEAT: heartbeat_rate_ms / 1000.0, Cmd.GET_ENCODER_ESTIMATES: encoder_rate_ms / 1000.0,
                      Cmd.GET_TORQUES: torques_rate_ms / 1000.0}
        self._due = {k: 0.0 for k, r in self.rates.items() if r > 0}
        self.watchdog_timeout = watchdog_timeout
        self.enable_watchdog = enable_watchdog
        self.mechanical_brake = mechanical_brake
        self.state = AxisState.IDLE
        self.error = AxisError.NONE
        self.disarm_reason = AxisError.NONE
        self.procedure_result = ProcedureResult.SUCCESS
        self.control_mode = ControlMode.POSITION_CONTROL      # ODrive's default
        self.input_pos = self.input_vel = self.input_torque = 0.0
        self.pos_gain = 20.0
        self.vel_gain = 0.16
        self.frames_in = 0
        self.malformed = 0
        self._last_heard = 0.0
        self._pos = self._vel = 0.0                           # motor turns, turns/s
        self._torque = 0.0                                     # motor N m applied
        self._torque_target = 0.0

    def receive_ids(self) -> frozenset[int]:
        return frozenset(range(self.node << op.NODE_SHIFT, (self.node + 1) << op.NODE_SHIFT))

    def sense(self, s: Sensors) -> None:
        self._pos, self._vel = s.position * self.gear / TURN, s.velocity * self.gear / TURN

    @property
    def has_brake(self) -> bool:
        return self.mechanical_brake

    def frame_kind(self, msg: can.Message) -> str:
        """Encoder estimates and torques are its feedback, the heartbeat its heartbeat (Get_Error: other)."""
        return self._KINDS.get(msg.arbitration_id & 0x1F, OTHER)

    def _encoder_estimates(self) -> can.Message:
        pos, _ = self.reported(self._pos, 0.0, self.gear / TURN)
        return op.encoder_estimates(self.node, pos, self._vel)

    def _torques(self) -> can.Message:
        _, torque = self.reported(0.0, self._torque, tau_scale=1.0 / self.gear)      # motor N m
        return op.torques(self.node, self._torque_target, torque)

    # Frames in ---------------------------------------------------------------------
    def receive_frame(self, msg: can.Message, now: float) -> list[can.Message]:
        self.frames_in += 1
        self._last_heard = now                                 # any frame for the axis feeds the watchdog
        cmd = msg.arbitration_id & 0x1F
        try:
            return self._command(cmd, msg, now)
        except FrameError:
            self.malformed += 1
            return _NO_REPLY

    def _command(self, cmd: int, msg: can.Message, now: float) -> list[can.Message]:
        d = msg.data
        if msg.is_remote_frame:
            if cmd == Cmd.GET_ENCODER_ESTIMATES:
                return [self._encoder_estimates()]
            if cmd == Cmd.GET_ERROR:
                return [op.get_error(self.node, int(self.error), int(self.disarm_reason))]
            if cmd == Cmd.HEARTBEAT:
                return [self._heartbeat()]
            return _NO_REPLY
        if cmd == Cmd.ESTOP:
            self._fail(AxisError.ESTOP_REQUESTED)
        elif cmd == Cmd.SET_AXIS_STATE:
            (state,) = op.unpack("<I", d, "Set_Axis_State")
            self._request_state(state)
        elif cmd == Cmd.SET_CONTROLLER_MODE:
            control, _inp = op.unpack("<II", d, "Set_Controller_Mode")
            if control in (ControlMode.TORQUE_CONTROL, ControlMode.POSITION_CONTROL, ControlMode.VELOCITY_CONTROL):
                self.control_mode = ControlMode(control)
        elif cmd == Cmd.SET_INPUT_TORQUE:
            (self.input_torque,) = op.unpack("<f", d, "Set_Input_Torque")
        elif cmd == Cmd.SET_INPUT_POS:
            pos, v, t = op.unpack("<fhh", d, "Set_Input_Pos")
            self.input_pos, self.input_vel, self.input_torque = pos, v * 0.001, t * 0.001
        elif cmd == Cmd.SET_POS_GAIN:
            (self.pos_gain,) = op.unpack("<f", d, "Set_Pos_Gain")
        elif cmd == Cmd.SET_VEL_GAINS:
            self.vel_gain, _integrator = op.unpack("<ff", d, "Set_Vel_Gains")
        elif cmd == Cmd.CLEAR_ERRORS:
            self.error = AxisError.NONE
            self.procedure_result = ProcedureResult.SUCCESS
        return _NO_REPLY

    def _request_state(self, state: int) -> None:
        if state == AxisState.CLOSED_LOOP_CONTROL:
            if self.error:
                self.procedure_result = ProcedureResult.INVALID_STATE
                return
            if self.state is not AxisState.CLOSED_LOOP_CONTROL:
                # Arming starts from where the motor is (no jump to a stale input position).
                if self.control_mode is ControlMode.POSITION_CONTROL and self.input_pos == 0.0:
                    self.input_pos = self._pos
                self.state = AxisState.CLOSED_LOOP_CONTROL
            self.procedure_result = ProcedureResult.BUSY
        elif state == AxisState.IDLE:
            self.state = AxisState.IDLE
            self.procedure_result = ProcedureResult.SUCCESS
        else:
            self.procedure_result = ProcedureResult.INVALID_STATE    # calibrations: not emulated

    def _fail(self, error: AxisError) -> None:
        self.error |= error
        if self.state is AxisState.CLOSED_LOOP_CONTROL:
            self.disarm_reason = error
            self.procedure_result = ProcedureResult.DISARMED
        self.state = AxisState.IDLE
        self._due[Cmd.HEARTBEAT] = -math.inf                  # the error is told at once

    # The drive, every tick ----------------------------------------------------------
    def actuate(self, now: float, s: Sensors) -> Actuation:
        self.sense(s)
        if self.state is AxisState.CLOSED_LOOP_CONTROL:
            if self.enable_watchdog and now - self._last_heard > self.watchdog_timeout:
                self._fail(AxisError.WATCHDOG_TIMER_EXPIRED)
            elif abs(self._vel) > self.vel_limit * self.vel_limit_tolerance:
                self._fail(AxisError.VELOCITY_LIMIT_VIOLATION)
        if self.state is not AxisState.CLOSED_LOOP_CONTROL:
            self._torque = self._torque_target = 0.0
            return Actuation(0.0, self.mechanical_brake)
        if self.control_mode is ControlMode.POSITION_CONTROL:
            vel_sp = self.pos_gain * (self.input_pos - self._pos) + self.input_vel
            t = self.vel_gain * (vel_sp - self._vel) + self.input_torque
        elif self.control_mode is ControlMode.VELOCITY_CONTROL:
            t = self.vel_gain * (self.input_vel - self._vel) + self.input_torque
        else:
            t = self.input_torque
        self._torque_target = t
        lim = self.torque_lim
        t = -lim if t < -lim else lim if t > lim else t
        self._torque = t
        return Actuation(t * self.gear, False)

    # Frames out ---------------------------------------------------------------------
    def on_sync(self, counter: int, now: float, s: Sensors) -> list[can.Message]:
        self.sense(s)                                          # not its protocol's: it ignores the SYNC
        return _NO_REPLY

    def _heartbeat(self) -> can.Message:
        return op.heartbeat(self.node, int(self.error), int(self.state), int(self.procedure_result), False)

    def poll(self, now: float) -> list[can.Message]:
        """The cyclic messages due by `now`, each on its own period."""
        out: list[can.Message] = []
        for cmd, due in self._due.items():
            if now + 1e-9 < due:
                continue
            rate = self.rates[cmd]
            # On the period's grid (a late poll sends one, not a burst), as the firmware's timers do.
            nxt = now + rate if due == -math.inf else due + rate
            while nxt <= now + 1e-9:
                nxt += rate
            self._due[cmd] = nxt
            if cmd is Cmd.HEARTBEAT:
                out.append(self._heartbeat())
            elif cmd is Cmd.GET_ENCODER_ESTIMATES:
                out.append(self._encoder_estimates())
            else:
                out.append(self._torques())
        return out

    def snapshot(self) -> dict:
        return {"protocol": "odrive", "state": self.state.name, "error": int(self.error),
                "control_mode": self.control_mode.name, "frames_in": self.frames_in}
