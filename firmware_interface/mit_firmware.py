"""An MIT-mode actuator's firmware, module side, as Ben Katz' motorcontrol firmware behaves.

Run by the emulator (sim/emulator.py) against the same joint physics as the project's own modules.
The quirks are the firmware's, kept on purpose (docs/modules.md, "MIT mode"):

- rest mode at power-up; FF..FC enters motor mode with every setpoint zeroed (limp until the first
  command), FF..FD returns to rest, FF..FE makes the present angle 0;
- it answers every frame addressed to it, and nothing else: no heartbeat, no periodic feedback;
  the reply carries the angle, velocity and torque *at reception* (before this period's command acts);
- a command is applied only in motor mode (in rest it is answered and ignored), saturated at the
  model's torque range; there is no watchdog: the last command stays in force while the host is silent;
- no joint limits and no fault reporting; the torque it reports is its current's (Kt i_q), not a
  link-side torque sensor's: the torque it applies;
- a power-off brake, where the module has one, is engaged in rest mode.

Time is the caller's `now`; nothing here reads a clock.
"""
from __future__ import annotations

import can

from firmware_interface.mit_protocol import (ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, ZERO_POSITION, MitCodec, MitCommand,
                                             MitRanges, special_kind)
from firmware_interface.module_firmware import FEEDBACK, Actuation, ReportOffset, Sensors

_NO_REPLY: list = []


class MitFirmware(ReportOffset):
    """One MIT actuator on the bus."""

    protocol = "mit"
    frame_kinds = frozenset({FEEDBACK})     # its reply is its feedback; it has no heartbeat

    def __init__(self, can_id: int, master_id: int, ranges: MitRanges, max_torque: float, *, brake_on_rest: bool,
                 name: str = "MIT", link_torque_sensor: bool = False):
        self.node = can_id
        self.name = name
        self.codec = MitCodec(can_id, master_id, ranges)
        self.r = ranges
        self.max_torque = max_torque          # the motor's own limit (its current limit, at the output)
        self.brake_on_rest = brake_on_rest
        # Stock firmware reports the torque it drives (its current); a torque-sensing variant its sensor's.
        self.link_torque_sensor = link_torque_sensor
        self.motor_mode = False
        self.command = MitCommand(0.0, 0.0, 0.0, 0.0, 0.0)
        self.offset = 0.0                     # set by the zero-position frame
        self.frames_in = 0
        self.ignored = 0                      # commands received in rest mode
        self.malformed = 0
        self._q = self._qd = self._tau = 0.0  # the latest sensor reading and applied torque

    def receive_ids(self) -> frozenset[int]:
        return frozenset({self.node})

    @property
    def has_brake(self) -> bool:
        return self.brake_on_rest

    def frame_kind(self, msg: can.Message) -> str:
        return FEEDBACK                       # all it sends is the reply

    def sense(self, s: Sensors) -> None:
        """The module's own sensing between ticks (the emulator calls it after each advance)."""
        self._q, self._qd = s.position, s.velocity
        if self.link_torque_sensor:
            self._tau = s.torque

    def receive_frame(self, msg: can.Message, now: float) -> list[can.Message]:
        self.frames_in += 1
        data = msg.data
        kind = special_kind(data)
        if kind == ENTER_MOTOR_MODE:
            self.motor_mode = True
            self.command = MitCommand(0.0, 0.0, 0.0, 0.0, 0.0)
        elif kind == EXIT_MOTOR_MODE:
            self.motor_mode = False
        elif kind == ZERO_POSITION:
            if not self.motor_mode:           # the firmware zeroes only at rest
                self.offset = self._q
        elif len(data) != 8:
            self.malformed += 1
            return _NO_REPLY                  # the firmware reads 8 bytes; a short frame is not a command
        elif self.motor_mode:
            self.command = self.codec.decode_command(data)
        else:
            self.ignored += 1
        q, tau = self.reported(self._q - self.offset, self._tau)
        return [self.codec.reply(q, self._qd, tau)]

    def actuate(self, now: float, s: Sensors) -> Actuation:
        self._q, self._qd = s.position, s.velocity
        if not self.motor_mode:
            if not self.link_torque_sensor:
                self._tau = 0.0
            return Actuation(0.0, self.brake_on_rest)
        c = self.command
        tau = c.torque + c.kp * (c.position - (s.position - self.offset)) + c.kd * (c.velocity - s.velocity)
        lo = max(self.r.t_min, -self.max_torque)
        hi = min(self.r.t_max, self.max_torque)
        tau = lo if tau < lo else hi if tau > hi else tau
        if not self.link_torque_sensor:
            self._tau = tau
        return Actuation(tau, False)

    def on_sync(self, counter: int, now: float, s: Sensors) -> list[can.Message]:
        self.sense(s)                         # it ignores the SYNC itself: not its protocol
        return _NO_REPLY

    def poll(self, now: float) -> list[can.Message]:
        return _NO_REPLY                      # no heartbeat

    def snapshot(self) -> dict:
        return {"protocol": "mit", "motor_mode": self.motor_mode, "frames_in": self.frames_in,
                "ignored": self.ignored, "malformed": self.malformed}
